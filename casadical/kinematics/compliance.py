"""Joint compliance under gravity: the lumped model of joint deflection.

A joint ``j`` that deflects turns by ``dq_j = sum_t c_t tau_t(q)`` beyond its commanded
value, the sum over its terms ``t``: the gravity torque ``tau_t`` about joint ``j``'s
(calibrated) axis of a unit mass (1 kg) at a point beyond it, times a lumped coefficient
``c_t`` (rad per N m; mm per N for a prismatic joint, whose "torque" is the force along
it). The mass points are defined from the geometry, so that they move with the model:

* ``J<m>``: a point of joint ``m``'s axis where the arm carries mass, carried by the
  joints before ``m`` (it must lie beyond ``j``: ``m > j``, and ``m`` rotational): at home,
  the foot of the common normal with the next rotational axis not parallel to it (the
  last earlier one where every later axis is parallel; the point nearest the origin where
  none is), so that a spherical wrist's points are its centre, an elbow's the elbow, and
  no point depends on where the base frame is (:func:`axis_partner`);
* ``tool``: the tool frame's origin;
* ``payload``: the payload point (in the tool frame), times the row's payload mass (kg,
  the measurements' ``payload`` column), so that data taken with two payloads separate
  compliance from geometry.

The torque of a force ``F`` at a point ``p`` about a joint of spatial twist ``(v, w)`` is
the virtual work ``F . (v + w x p)`` (the point's velocity per unit joint motion), with
``F = m g_0 g_hat`` and ``g_hat`` the gravity direction in the base frame. Torques are
taken at the commanded joint values: the deflection's own effect on the torque is of
second order (a mrad changes a torque by a thousandth of itself).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from casadical.errors import CalibrationError
from casadical.kinematics.lie import adjoint_from_transform, joint_exponentials

STANDARD_GRAVITY = 9.80665
"""m/s^2: the force on a unit mass, N/kg."""

_POINT = re.compile(r"^(?:J(\d+)|tool|payload)$")


@dataclass(frozen=True)
class Term:
    """One lumped term: the joint that deflects (0-based) and the mass point's name."""

    joint: int
    point: str

    @property
    def name(self) -> str:
        """``C<joint>.<point>``, 1-based: the coordinate's name."""
        return f"C{self.joint + 1}.{self.point}"


@dataclass(frozen=True, eq=False)
class Compliance:
    """A robot's joint compliance under gravity (module docstring).

    Attributes
    ----------
    terms : tuple of Term
    coefficients : ndarray, shape (m,)
        One per term: rad/(N m) for a rotational joint, mm/N for a prismatic one.
    gravity : ndarray, shape (3,)
        Unit direction of gravity in the robot's base frame (default ``-z``).
    payload_point : ndarray, shape (3,)
        The payload's centre of mass in the tool frame, mm.
    """

    terms: tuple[Term, ...]
    coefficients: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    gravity: NDArray[np.float64] = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    payload_point: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=float).reshape(-1)
        if c.size == 0:
            c = np.zeros(len(self.terms))
        if c.shape != (len(self.terms),):
            raise CalibrationError(f"compliance: {c.size} coefficients for {len(self.terms)} terms")
        if not np.all(np.isfinite(c)):
            raise CalibrationError("compliance: a coefficient is not finite")
        g = np.asarray(self.gravity, dtype=float).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) == 0:
            raise CalibrationError(f"compliance.gravity: expected a non-zero 3-vector, got {self.gravity!r}")
        pp = np.asarray(self.payload_point, dtype=float).reshape(-1)
        if pp.shape != (3,) or not np.all(np.isfinite(pp)):
            raise CalibrationError(f"compliance.payload_point: expected 3 finite numbers, got {self.payload_point!r}")
        names = [t.name for t in self.terms]
        if len(set(names)) != len(names):
            raise CalibrationError(f"compliance: repeated terms in {names}")
        object.__setattr__(self, "coefficients", c)
        object.__setattr__(self, "gravity", g / np.linalg.norm(g))
        object.__setattr__(self, "payload_point", pp)

    @property
    def names(self) -> list[str]:
        """The terms' coordinate names, ``C<joint>.<point>``."""
        return [t.name for t in self.terms]

    @property
    def joints(self) -> list[int]:
        """The joints that deflect (0-based, ascending)."""
        return sorted({t.joint for t in self.terms})

    def replace(self, **changes: object) -> Compliance:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def check(self, rotational: tuple[bool, ...]) -> None:
        """Raise :class:`CalibrationError` for a term the robot cannot have."""
        n = len(rotational)
        for t in self.terms:
            where = f"compliance term {t.name}"
            if not 0 <= t.joint < n:
                raise CalibrationError(f"{where}: the robot has joints 1 to {n}")
            m = _POINT.match(t.point)
            if m is None:
                raise CalibrationError(f"{where}: mass point {t.point!r} is not J<m>, tool or payload")
            if m.group(1) is not None:
                k = int(m.group(1)) - 1
                if not t.joint < k < n:
                    raise CalibrationError(
                        f"{where}: the axis point of joint {k + 1} must lie beyond joint {t.joint + 1} "
                        f"(joints {t.joint + 2} to {n})"
                    )
                if not rotational[k]:
                    raise CalibrationError(f"{where}: joint {k + 1} is prismatic and has no axis point")


PARALLEL_SIN = 0.1
"""Two axes whose directions' cross product is shorter than this (about 6 degrees) are
parallel for the choice of :func:`axis_partner` (a structure: real arms' axes are parallel
or far from it)."""


def axis_partner(twists: NDArray[np.float64], rotational: tuple[bool, ...], k: int) -> int | None:
    """The axis whose common normal with axis ``k`` places ``J<k+1>``'s mass point: the
    first later rotational axis not parallel to it, else the last earlier one, else None
    (the point nearest the origin)."""
    w = np.asarray(twists, dtype=float)[:, 3:]
    u = w[k] / np.linalg.norm(w[k])

    def apart(m: int) -> bool:
        return bool(rotational[m] and np.linalg.norm(np.cross(u, w[m] / np.linalg.norm(w[m]))) > PARALLEL_SIN)

    later = [m for m in range(k + 1, len(w)) if apart(m)]
    if later:
        return later[0]
    earlier = [m for m in range(k) if apart(m)]
    return earlier[-1] if earlier else None


def axis_point_at_home(twist: NDArray[np.float64], partner: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """The point of a rotational joint's axis (twist ``(v, w)``) at the foot of its common
    normal with the ``partner`` axis, or nearest the origin (``w x v / |w|^2``) without one."""
    w, v = twist[3:], twist[:3]
    p = np.cross(w, v) / float(w @ w)
    if partner is None:
        return p
    w2 = partner[3:]
    p2 = np.cross(w2, partner[:3]) / float(w2 @ w2)
    n = np.cross(w, w2)
    return p + (np.cross(p2 - p, w2) @ n) / float(n @ n) * w


def gravity_torques(
    twists: ArrayLike,
    rotational: tuple[bool, ...],
    tool: ArrayLike,
    q: ArrayLike,
    compliance: Compliance,
    payload: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Each term's gravity torque at the joint values ``q``, (N, m).

    Parameters
    ----------
    twists : array_like, shape (n, 6)
    rotational : tuple of bool
    tool : array_like, shape (4, 4)
    q : array_like, shape (N, n)
        Commanded joint values.
    compliance : Compliance
    payload : array_like, shape (N,), optional
        Payload mass per row, kg (0 without).

    Returns
    -------
    ndarray, shape (N, m)
        N m for a rotational joint's terms (per kg at the point), N for a prismatic one's.
    """
    xi = np.asarray(twists, dtype=float)
    qq = np.atleast_2d(np.asarray(q, dtype=float))
    N, n = qq.shape
    exps = joint_exponentials(xi, qq)
    g = np.empty((n + 1, N, 4, 4))
    g[0] = np.eye(4)
    for i in range(n):
        np.matmul(g[i], exps[:, i], out=g[i + 1])
    F = STANDARD_GRAVITY * compliance.gravity
    out = np.empty((N, len(compliance.terms)))
    end = g[n] @ np.asarray(tool, dtype=float)
    for c, t in enumerate(compliance.terms):
        s = adjoint_from_transform(g[t.joint]) @ xi[t.joint]  # (N, 6): the joint's spatial twist
        if t.point == "tool":
            p = end[:, :3, 3]
        elif t.point == "payload":
            p = end[:, :3, :3] @ compliance.payload_point + end[:, :3, 3]
        else:
            k = int(t.point[1:]) - 1
            m = axis_partner(xi, rotational, k)
            a = axis_point_at_home(xi[k], None if m is None else xi[m])
            p = g[k][:, :3, :3] @ a + g[k][:, :3, 3]
        tau = (s[:, :3] + np.cross(s[:, 3:], p)) @ F
        out[:, c] = tau / 1000.0 if rotational[t.joint] else tau  # N mm -> N m
        if t.point == "payload":
            out[:, c] *= 0.0 if payload is None else np.asarray(payload, dtype=float)
    return out


def deflections(
    twists: ArrayLike,
    rotational: tuple[bool, ...],
    tool: ArrayLike,
    q: ArrayLike,
    compliance: Compliance,
    payload: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Each joint's deflection ``dq`` at the joint values ``q``, (N, n): rad, or mm for a
    prismatic joint."""
    tau = gravity_torques(twists, rotational, tool, q, compliance, payload)
    qq = np.atleast_2d(np.asarray(q, dtype=float))
    out = np.zeros_like(qq)
    for c, t in enumerate(compliance.terms):
        out[:, t.joint] += compliance.coefficients[c] * tau[:, c]
    return out


def lumped(
    twists: ArrayLike,
    rotational: tuple[bool, ...],
    tool: ArrayLike,
    configurations: ArrayLike,
    gravity: ArrayLike = (0.0, 0.0, -1.0),
    payload: bool = False,
) -> Compliance:
    """The default lumped model: every joint whose gravity torque varies over the sampled
    ``configurations`` (joint values, (N, n)) deflects, with a term for the tool (and the
    payload point if ``payload``) and for each rotational joint's axis point beyond it,
    those only whose torque is not a combination of the ones before it and of a constant
    over the samples: a dependent term's coefficient would be no parameter (the same joint
    motion), and a constant torque is a joint offset, which the geometry takes (the payload
    term is kept: data with several payloads separate it). A joint whose axis is parallel
    to gravity feels no torque and gets no term."""
    xi = np.asarray(twists, dtype=float)
    q = np.atleast_2d(np.asarray(configurations, dtype=float))
    n = xi.shape[0]
    candidates = []
    for j in range(n):
        points = ["tool"] + (["payload"] if payload else []) + [f"J{k + 1}" for k in range(j + 1, n) if rotational[k]]
        candidates += [Term(j, p) for p in points]
    probe = Compliance(tuple(candidates), gravity=np.asarray(gravity, dtype=float))
    tau = gravity_torques(xi, rotational, tool, q, probe, np.ones(q.shape[0]))
    spread = np.ptp(tau, axis=0)
    keep = []
    for j in range(n):
        # a hundredth of the largest spread: an axis within a degree of gravity's
        live = [c for c, t in enumerate(candidates) if t.joint == j and spread[c] > 1e-2 * spread.max()]
        basis = np.ones((q.shape[0], 1)) / np.sqrt(q.shape[0])
        for c in live:
            if candidates[c].point == "payload":
                # its torque is the tool's at a unit payload: the data's several payloads
                # tell them apart, not the configurations
                keep.append(candidates[c])
                continue
            col = tau[:, c] - basis @ (basis.T @ tau[:, c])
            col -= basis @ (basis.T @ col)
            if np.linalg.norm(col) > 1e-6 * np.linalg.norm(tau[:, c]):
                keep.append(candidates[c])
                basis = np.column_stack([basis, col / np.linalg.norm(col)])
    return Compliance(tuple(keep), gravity=probe.gravity)


def default_compliance(
    twists: ArrayLike,
    rotational: tuple[bool, ...],
    tool: ArrayLike,
    ranges: ArrayLike,
    gravity: ArrayLike = (0.0, 0.0, -1.0),
    payload: bool = False,
) -> Compliance:
    """:func:`lumped` over 500 joint values drawn uniformly in ``ranges`` (n, 2), seeded:
    the same terms every time for the same robot."""
    xi, G, r = (np.asarray(a, dtype=float) for a in (twists, tool, ranges))
    g = np.asarray(gravity, dtype=float)
    return _default(xi.tobytes(), G.tobytes(), r.tobytes(), g.tobytes(), tuple(rotational), payload, xi.shape[0])


@lru_cache(maxsize=64)
def _default(
    xi: bytes, G: bytes, r: bytes, g: bytes, rotational: tuple[bool, ...], payload: bool, n: int
) -> Compliance:
    """:func:`default_compliance`, cached by geometry: a study asks for it in every trial."""
    ranges = np.frombuffer(r).reshape(n, 2)
    q = np.random.default_rng(0).uniform(ranges[:, 0], ranges[:, 1], size=(500, n))
    twists, tool = np.frombuffer(xi).reshape(n, 6), np.frombuffer(G).reshape(4, 4)
    return lumped(twists, rotational, tool, q, np.frombuffer(g), payload)
