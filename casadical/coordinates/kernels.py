"""The calibration Jacobian from one symbolic model, compiled.

The per-pose model is written once in CasADi (:func:`pose_residual`): the forward
kinematics of the joints' twists at the joint values, the tool, the row's target, and the
weighted residual against the measured pose, with a hook for every first-order change a
calibration makes: each joint's Adjoint error ``eta_i`` (its twist becomes
``Ad(exp(eta_i)) xi_i``), the tool's left update, a change of each joint value (an offset;
a ratio or a coupling is one times a reading, a compliance coefficient one times a gravity
torque), of each screw joint's pitch, and of each target's offset. The joint values
themselves (transmission and deflection) come in per row. The hooks enter as ``I + eps^``
beside each factor, exact to first order, so the derivative CasADi generates at
``eps = 0`` is the calibration Jacobian and the value is the residual. A step basis (the
free one, a constrained one, what a robust loss or the hold leave) is a linear map onto
the hooks (:func:`hooks_of`), applied outside by one matrix product, so one compiled
function per robot structure serves every method, every basis and every data set. The
explicit method builds its IPOPT problem on the same :func:`pose_residual`, with the
deflection of a compliance (:func:`deflection`) inside its forward kinematics.

The function is compiled with the C compiler in the background once a structure has been
calibrated a few times in a process, or at once by a study (:func:`ensure`), cached on
disk like the explicit solver's, and used from then on; until then, and without a compiler, the
numpy kernels of :mod:`casadical.coordinates.jacobian` answer, to which the compiled ones
agree to 1e-9 (``tests/test_kernels.py``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from casadical.kinematics import symbolic
from casadical.kinematics.arrayfn import ArrayFunction
from casadical.kinematics.lie import _NEAR_PI as NEAR_PI_
from casadical.kinematics.model import Robot
from casadical.problem import Problem, row_targets

_THIS = sys.modules[__name__]

ASK_BEFORE_BUILDING = 3
"""Calibrations of one structure, in one process, before its kernel is built (a one-off
calibration is as fast in numpy, and a command-line run leaves no compiler behind; a study
calibrates thousands of times)."""

NEAR_PI = NEAR_PI_
"""Rotation residuals beyond this angle (rad) are left to the numpy kernels."""

KERNEL_NAME = "casadical_kernel"

CHUNK = 2048
"""Poses per call of the mapped kernel: the memory beyond the result stays one chunk's."""


@dataclass(frozen=True)
class Layout:
    """What fixes a kernel's shape: the joints' kinds and the targets' kinds."""

    rotational: tuple[bool, ...]
    screw: tuple[bool, ...]
    frames: tuple[bool, ...]  # per target: True for a frame

    @staticmethod
    def of(robot: Robot) -> Layout:
        return Layout(
            tuple(j.rotational for j in robot.joints),
            tuple(j.type == "screw" for j in robot.joints),
            tuple(t.frame for t in robot.targets),
        )

    @property
    def n(self) -> int:
        return len(self.rotational)

    @property
    def hooks(self) -> int:
        """Columns of the kernel's Jacobian: 6 per joint, 6 for the tool, one joint value
        per joint, one pitch per screw joint, 6 per target."""
        return 7 * self.n + 6 + sum(self.screw) + 6 * len(self.frames)


def _exp_unit(xi: ca.SX, q: ca.SX, rotational: bool) -> ca.SX:
    """``exp(xi^ q)`` for a twist with unit omega (revolute, screw) or omega = 0."""
    v, w = xi[0:3], xi[3:6]
    if not rotational:
        return ca.vertcat(ca.horzcat(ca.SX.eye(3), v * q), ca.DM([[0, 0, 0, 1]]))
    W = symbolic.so3_hat(w)
    R = ca.SX.eye(3) + ca.sin(q) * W + (1 - ca.cos(q)) * (W @ W)
    p = (ca.SX.eye(3) - R) @ ca.cross(w, v) + w * ca.dot(w, v) * q
    return ca.vertcat(ca.horzcat(R, p), ca.DM([[0, 0, 0, 1]]))


def small_rotvec(M: ca.SX) -> ca.SX:
    """Rotation vector of a rotation below :data:`NEAR_PI` (a residual), smooth at 0.

    Within 0.01 rad of pi it turns into ``s`` itself, bounded (the explicit method's IPOPT
    walks through there from far starts, and the true logarithm's flip would stall it);
    beyond :data:`NEAR_PI` the weighted Jacobian is the numpy kernels' (the logarithm).
    """
    s = symbolic.so3_vee(M)
    n2 = ca.sumsqr(s)
    sin_t = ca.sqrt(ca.if_else(n2 > 0, n2, 1.0))
    cos_t = (ca.trace(M) - 1) / 2
    theta = ca.atan2(ca.if_else(n2 > 0, sin_t, 0.0), cos_t)
    small = n2 < 1e-4
    ratio = ca.if_else(small, 1 + n2 / 6 + 3 * n2 * n2 / 40, theta / ca.if_else(small, 1.0, sin_t))
    return ratio * s


def deflection(
    rotational: tuple[bool, ...],
    twists: ca.SX,
    q: ca.SX,
    tool: ca.SX,
    terms: tuple[tuple[int, str, int | None], ...],
    coefficients: ca.SX,
    gravity: ca.SX,
    payload_point: ca.SX,
    payload: ca.SX,
) -> ca.SX:
    """Each joint's deflection under gravity (n) at commanded joint values ``q``: the
    symbolic form of :func:`casadical.kinematics.compliance.deflections` (terms as
    ``(joint, point, partner)``, the partner axis of an axis point as
    :func:`~casadical.kinematics.compliance.axis_partner` chose it on the start model,
    gravity a unit 3-vector, the payload point in the tool frame, mm,
    the row's payload mass, kg), so that a compliance is a few lines of the one model."""
    n = len(rotational)
    g = [ca.SX.eye(4)]
    for i in range(n):
        g.append(g[-1] @ _exp_unit(twists[:, i], q[i], rotational[i]))
    end = g[n] @ tool
    F = 9.80665 * gravity
    dq = [ca.SX(0) for _ in range(n)]
    for c, (j, point, partner) in enumerate(terms):
        R, p0 = g[j][0:3, 0:3], g[j][0:3, 3]
        w = R @ twists[3:6, j]
        v = R @ twists[0:3, j] + ca.cross(p0, w)
        if point == "tool":
            p = end[0:3, 3]
        elif point == "payload":
            p = end[0:3, 0:3] @ payload_point + end[0:3, 3]
        else:
            k = int(point[1:]) - 1
            w1 = twists[3:6, k]
            a = ca.cross(w1, twists[0:3, k]) / ca.sumsqr(w1)
            if partner is not None:  # the foot of the common normal with the partner axis
                w2 = twists[3:6, partner]
                a2 = ca.cross(w2, twists[0:3, partner]) / ca.sumsqr(w2)
                nn = ca.cross(w1, w2)
                a = a + ca.dot(ca.cross(a2 - a, w2), nn) / ca.sumsqr(nn) * w1
            p = g[k][0:3, 0:3] @ a + g[k][0:3, 3]
        tau = ca.dot(v + ca.cross(w, p), F)
        if rotational[j]:
            tau = tau / 1000.0
        if point == "payload":
            tau = tau * payload
        dq[j] = dq[j] + coefficients[c] * tau
    return ca.vertcat(*dq)


def pose_residual(
    rotational: tuple[bool, ...],
    twists: ca.SX,
    q: ca.SX,
    tool: ca.SX,
    target: ca.SX | None,
    data: tuple[ca.SX, ca.SX, ca.SX, ca.SX],
    whitening: tuple[ca.SX, ca.SX],
    joint_update: list[ca.SX] | None = None,
) -> ca.SX:
    """The weighted residual (6) of one measured row: ``g = prod exp(xi_i q_i) G``, times
    the row's target frame, against the measured position and rotation.

    Parameters
    ----------
    rotational : tuple of bool
        Per joint: revolute or screw (True), prismatic (False).
    twists : SX, 6 x n
        Unit twists ``(v, omega)``.
    q : SX, n
        Joint values.
    tool : SX, 4 x 4
    target : SX, 4 x 4, or None
        The row's target frame in the tool frame.
    data : (position, rotation, mask, weight)
        Measured position (3), rotation (3 x 3), 1 where an orientation is measured, and
        the row's weight of the cost.
    whitening : (S, So)
        Position and orientation whitening (3 x 3 each).
    joint_update : list of SX, optional
        Per joint a 4 x 4 ``U_i``: the joint's factor becomes ``U_i exp(xi_i q_i) U_i^-1``
        (an Adjoint error of the axis).
    """
    pm, Rm, mask, weight = data
    S, So = whitening
    g = tool
    for i in range(len(rotational) - 1, -1, -1):
        E = _exp_unit(twists[:, i], q[i], rotational[i])
        if joint_update is not None:
            U, U_inv = joint_update[i]
            E = U @ E @ U_inv
        g = E @ g
    if target is not None:
        g = g @ target
    return ca.sqrt(weight) * ca.vertcat(S @ (g[0:3, 3] - pm), (So @ small_rotvec(g[0:3, 0:3] @ Rm.T)) * mask)


def _first_order(e: ca.SX) -> tuple[ca.SX, ca.SX]:
    """``I + e^`` and ``I - e^``: exact to first order at ``e = 0``."""
    E = symbolic.se3_hat(e)
    return ca.SX.eye(4) + E, ca.SX.eye(4) - E


def kernel_function(layout: Layout) -> ca.Function:
    """``kernel(pg, d, q) -> (r, J)`` per row: the weighted residual (6) and its derivative
    (6 x hooks) with respect to the hooks of the module docstring, at zero.

    ``pg``: twists (6 n, column-major), tool (16), position and orientation whitening
    (9 each, column-major), the targets' offsets (16 each). ``d``: measured position (3), rotation (9,
    column-major), orientation mask, weight, target one-hot. ``q``: the row's joint values
    (the transmission's and a compliance's work, done outside: they change no shape).
    """
    n, nt = layout.n, len(layout.frames)
    screws = [i for i, s in enumerate(layout.screw) if s]
    eps = ca.SX.sym("eps", layout.hooks)
    pg = ca.SX.sym("pg", 6 * n + 16 + 18 + 16 * nt)
    d = ca.SX.sym("d", 14 + nt)
    qv = ca.SX.sym("q", n)
    o = 6 * n
    twists = ca.reshape(pg[:o], 6, n)
    G = ca.reshape(pg[o : o + 16], 4, 4)
    o += 16
    S, So = ca.reshape(pg[o : o + 9], 3, 3), ca.reshape(pg[o + 9 : o + 18], 3, 3)
    o += 18
    pm, Rm, mask, weight = d[0:3], ca.reshape(d[3:12], 3, 3), d[12], d[13]
    # the hooks
    eta = [eps[6 * i : 6 * i + 6] for i in range(n)]
    e_tool = eps[6 * n : 6 * n + 6]
    dq = eps[6 * n + 6 : 7 * n + 6]
    dh = eps[7 * n + 6 : 7 * n + 6 + len(screws)]
    e_target = eps[7 * n + 6 + len(screws) :]
    cols = []
    for i in range(n):
        xi = twists[:, i]
        if i in screws:  # a pitch change adds (w dh, 0) to the twist
            xi = ca.vertcat(xi[0:3] + xi[3:6] * dh[screws.index(i)], xi[3:6])
        cols.append(xi)
    q = qv + dq
    tool = _first_order(e_tool)[0] @ G
    target = None
    if nt:
        target = ca.SX.zeros(4, 4)
        for t in range(nt):
            X = ca.reshape(pg[o + 16 * t : o + 16 * t + 16], 4, 4)
            target += d[14 + t] * (X @ _first_order(e_target[6 * t : 6 * t + 6])[0])
    r = pose_residual(
        layout.rotational,
        ca.horzcat(*cols),
        q,
        tool,
        target,
        (pm, Rm, mask, weight),
        (S, So),
        [_first_order(e) for e in eta],
    )
    zero = ca.DM.zeros(layout.hooks)
    J = ca.substitute(ca.jacobian(r, eps), eps, zero)
    return ca.Function(KERNEL_NAME, [pg, d, qv], [ca.substitute(r, eps, zero), J])


def hooks_of(robot: Robot, basis, motor: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """The linear map (hooks x k) from a step basis' ``delta`` to the kernel's hooks, for
    the parts that do not depend on the pose: Adjoint errors, tool, offsets, pitches,
    targets (ratios, couplings and compliance, a reading or a torque times a joint value's
    hook, are applied per pose by :func:`~casadical.coordinates.jacobian.weighted_jacobian`)."""
    n = robot.n
    k = basis.k
    layout = Layout.of(robot)
    screws = [i for i, s in enumerate(layout.screw) if s]
    out = np.zeros((layout.hooks, k))
    out[: 6 * n] = basis.adjoint_errors().reshape(6 * n, k)
    out[6 * n : 6 * n + 6] = basis.tool
    out[6 * n + 6 : 7 * n + 6] = basis.offset
    if screws:
        out[7 * n + 6 : 7 * n + 6 + len(screws)] = basis.pitch[screws]
    if robot.targets:
        out[7 * n + 6 + len(screws) :] = basis.target.reshape(-1, k)
    return out


class Kernel:
    """A structure's compiled kernel and the maps of it over a number of rows."""

    def __init__(self, layout: Layout, fn: ca.Function) -> None:
        self.layout = layout
        self._fn = fn
        self._maps: dict[int, ArrayFunction] = {}
        self._lock = threading.Lock()

    def _mapped(self, rows: int) -> ArrayFunction:
        with self._lock:
            if rows not in self._maps:
                if len(self._maps) > 16:
                    self._maps.clear()
                self._maps[rows] = ArrayFunction(self._fn.map(rows, [True, False, False], [False, False]))
            return self._maps[rows]

    def chunks(
        self, pg: NDArray[np.float64], D: NDArray[np.float64], Q: NDArray[np.float64]
    ) -> Iterator[tuple[slice, NDArray, NDArray]]:
        """Per block of at most :data:`CHUNK` rows of ``D`` (d x N) and their joint values
        ``Q`` (n x N): the rows, their residuals (rows, 6) and hook Jacobians (rows, 6,
        hooks)."""
        N, K = D.shape[1], self.layout.hooks
        for s in range(0, N, CHUNK):
            e = min(N, s + CHUNK)
            rr, JJ = self._mapped(e - s)(pg, D[:, s:e], Q[:, s:e])
            yield slice(s, e), rr.T, JJ.reshape(6, e - s, K).transpose(1, 0, 2)


def parameters(robot: Robot, problem: Problem) -> NDArray[np.float64]:
    """The kernel's global parameters for ``robot`` and the problem's noise."""
    return np.concatenate(
        [
            robot.twists.reshape(-1),
            robot.tool.T.reshape(-1),
            problem.noise.position_whitening().T.reshape(-1),
            problem.noise.orientation_whitening().T.reshape(-1),
            *(t.offset.T.reshape(-1) for t in robot.resolved().targets),
        ]
    )


_PACKED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def packed_rows(robot: Robot, problem: Problem) -> NDArray[np.float64]:
    """The problem's rows as the kernel reads them, (d, N), packed once per problem."""
    cached = _PACKED.get(problem)
    if cached is not None:
        return cached
    data = problem.data
    w = problem.cost_weights
    cols = [
        data.position,
        np.swapaxes(data.rotation, 1, 2).reshape(data.n_poses, 9),
        data.has_orientation.astype(float),
        np.ones(data.n_poses) if w is None else w,
    ]
    if robot.targets:
        cols.append(np.eye(len(robot.targets))[row_targets(robot, data)])
    D = np.ascontiguousarray(np.column_stack(cols).T)
    _PACKED[problem] = D
    return D


_KERNELS: dict[Layout, Kernel | Path | None] = {}
_ASKED: dict[Layout, int] = {}
_LOCK = threading.Lock()
_WHAT = "the calibration kernel"


@lru_cache(maxsize=64)
def _identity(layout: Layout) -> bytes:
    """What generates a layout's C source: the layout and the code that writes the model
    (a cheap cache key: looking a kernel up does not generate it)."""
    code = b"".join(Path(m.__file__).read_bytes() for m in (symbolic, _THIS))
    return repr(layout).encode() + code


def _numpy_only() -> bool:
    from casadical.coordinates.compiled import compiler_available

    return bool(os.environ.get("CASADICAL_NUMPY_KERNELS")) or not compiler_available()


def wanted(robot: Robot) -> None:
    """Count a calibration of ``robot``'s structure (the front end calls this once a call)."""
    layout = Layout.of(robot)
    with _LOCK:
        _ASKED[layout] = _ASKED.get(layout, 0) + 1


def kernel_for(robot: Robot, rows: int = 0) -> Kernel | None:
    """The compiled kernel of ``robot``'s structure if it is built (in this process or in
    the cache on disk), else None (the caller uses the numpy kernels). A build starts in
    the background once the structure has been :func:`wanted` :data:`ASK_BEFORE_BUILDING`
    times, or for a problem of many rows."""
    from casadical.coordinates.compiled import cached, compiled_or_building

    layout = Layout.of(robot)
    have = _KERNELS.get(layout)
    if isinstance(have, Kernel):  # the common case, without a lock
        return None if os.environ.get("CASADICAL_NUMPY_KERNELS") else have
    if _numpy_only():
        return None
    with _LOCK:
        have = _KERNELS.get(layout)
        if isinstance(have, Kernel):
            return have
        if have is None and layout in _KERNELS:
            return None  # the build failed: numpy for good
        fn = cached([KERNEL_NAME], _identity(layout)) if not isinstance(have, Path) or have.exists() else None
        if fn is not None:
            _KERNELS[layout] = kernel = Kernel(layout, fn[0])
            return kernel
        if isinstance(have, Path) or (_ASKED.get(layout, 0) < ASK_BEFORE_BUILDING and rows < 2000):
            return None  # building, or not asked for enough
        try:
            built, lib = compiled_or_building(
                [kernel_function(layout)], identity=_identity(layout), adjoint=False, what=_WHAT
            )
        except (OSError, subprocess.CalledProcessError):
            _KERNELS[layout] = None
            return None
        _KERNELS[layout] = lib if built is None else Kernel(layout, built[0])
        return None if built is None else _KERNELS[layout]


def ensure(robot: Robot) -> Kernel | None:
    """The compiled kernel of ``robot``'s structure, built now (in the foreground) if it is
    not cached: a study calls this before its trials, so that every trial, in every worker,
    uses the same kernels (the rows do not depend on when a background build finished)."""
    from casadical.coordinates.compiled import compiled

    if _numpy_only():
        return None
    layout = Layout.of(robot)
    with _LOCK:
        have = _KERNELS.get(layout)
        if isinstance(have, Kernel):
            return have
        try:
            fn = compiled([kernel_function(layout)], identity=_identity(layout), adjoint=False, what=_WHAT)
        except (OSError, subprocess.CalledProcessError):
            _KERNELS[layout] = None
            return None
        _KERNELS[layout] = kernel = Kernel(layout, fn[0])
        return kernel
