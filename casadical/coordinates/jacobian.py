"""The calibration Jacobian of the Adjoint-error model, shared by identifiability, the
methods and the verdict.

The calibration Jacobian maps parameter errors to the spatial error twist
``(delta g g^-1)^vee`` of each pose (paper eq. 2-5, 35), with the cumulative Adjoints
``P_k = Ad(exp(xi_1 q_1) ... exp(xi_k q_k))``: the Adjoint error of joint ``i`` enters as
``Q_i = P_{i-1} - P_i``, the tool as ``P_n``, an offset as ``P_{i-1} xi_i``.

A :class:`StepBasis` says how a parameter vector ``delta`` moves a robot: for each joint
the rotation ``omega_i`` (about a pivot ``c_i``) and translation ``t_i`` it applies, plus
tool, ratio, coupling and offset parts. The joint's Adjoint error is
``eta_i = (c_i x omega_i + t_i, omega_i)`` to first order, and the update is
``xi_i <- Ad(exp((t_i, 0))) Ad(exp((c_i x omega_i, omega_i))) xi_i``: a rotation about the
pivot, then a translation, so that joints given the same rotation and translation move
rigidly together and keep their relations exactly.

The free basis (:func:`free_basis`) defines the *Adjoint-error coordinates* every result's
covariance is written in: per joint the two rotations about normals through its axis and
(rotational joints) the two translations along them, the tool's left update, the ratios
and the couplings.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from casadical.coordinates.kernels import NEAR_PI, hooks_of, kernel_for, packed_rows, parameters
from casadical.data.instruments import contacts_at
from casadical.data.measurements import Measurements, NoiseModel
from casadical.kinematics.lie import (
    adjoint_from_transform,
    cross,
    joint_exponentials,
    joint_exponentials_batch_last,
    normals_of,
    so3_hat,
    so3_left_jacobian_inv,
    transform_from_twist,
)
from casadical.kinematics.model import Joint, Robot
from casadical.problem import Problem, row_poses, row_targets, weighted_residuals
from casadical.unknowns import Column


def joint_error_basis(joint: Joint) -> tuple[NDArray[np.float64], list[str]]:
    """Basis of a joint's Adjoint error ``eta``: columns that move the axis first.

    Returns
    -------
    B : ndarray, shape (6, 6)
        Revolute and screw: rotations about two normals through the axis, translations
        along them, then the kernel ``xi`` and ``(omega, 0)``. Prismatic: rotations about
        two normals, then the kernel (three translations and the rotation about the axis).
    names : list of str
    """
    d = joint.direction / np.linalg.norm(joint.direction)
    u1, u2 = normals_of(d)
    z = np.zeros(3)
    if joint.rotational:
        q = cross(d, joint.moment)  # point on the axis
        cols = [
            np.r_[cross(q, u1), u1],
            np.r_[cross(q, u2), u2],
            np.r_[u1, z],
            np.r_[u2, z],
            joint.twist / np.linalg.norm(joint.twist[3:]),
            np.r_[d, z],
        ]
        names = ["rot_n1", "rot_n2", "trans_n1", "trans_n2", "rot_axis", "trans_axis"]
    else:
        cols = [np.r_[z, u1], np.r_[z, u2], np.r_[1.0, 0, 0, z], np.r_[0, 1.0, 0, z], np.r_[0, 0, 1.0, z], np.r_[z, d]]
        names = ["rot_n1", "rot_n2", "trans_x", "trans_y", "trans_z", "rot_axis"]
    return np.array(cols).T, names


def n_moving(joint: Joint) -> int:
    """Adjoint directions that move a joint's axis: 4 (revolute, screw) or 2 (prismatic)."""
    return 4 if joint.rotational else 2


def cumulative_adjoints(
    robot: Robot, motor: NDArray[np.float64], payload: NDArray[np.float64] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``P_k`` for k = 0..n, shape (n+1, N, 6, 6), and the poses, (N, 4, 4).

    ``P`` is a view of a pose-major (N, 6, n+1, 6) array: the rows of every ``P_k`` of a
    pose side by side, so that :func:`twist_jacobian`'s sum over joints is one matrix
    product without a copy. At the deflected joint values of a robot with a compliance
    (``payload``: kg per row).
    """
    q = robot.joint_values(motor, payload)
    N = q.shape[0]
    exps = joint_exponentials(robot.twists, q)  # (N, n, 4, 4)
    g = np.empty((robot.n + 1, N, 4, 4))
    g[0] = np.eye(4)
    for i in range(robot.n):
        np.matmul(g[i], exps[:, i], out=g[i + 1])
    P = np.empty((N, 6, robot.n + 1, 6)).transpose(2, 0, 1, 3)
    adjoint_from_transform(g, out=P)
    return P, g[-1] @ robot.tool


def tool_point_weighting(poses: NDArray[np.float64], noise: NoiseModel) -> NDArray[np.float64]:
    """Per-pose 6x6 maps from the spatial error twist to the weighted residual at the tool
    origin, ``[(dv + domega x p) / sigma_p, domega / sigma_o]``, shape (N, 6, 6)."""
    N = poses.shape[0]
    W = np.zeros((N, 6, 6))
    S = noise.position_whitening()
    W[:, :3, :3] = S
    W[:, :3, 3:] = -S @ so3_hat(poses[:, :3, 3])
    W[:, 3:, 3:] = noise.orientation_whitening()
    return W


def weighted(
    A: NDArray[np.float64],
    poses: NDArray[np.float64],
    noise: NoiseModel,
    has_orientation: NDArray[np.bool_] | None = None,
) -> NDArray[np.float64]:
    """Apply :func:`tool_point_weighting` to the rows of a Jacobian; rows of the
    orientation of position-only poses are zeroed."""
    N = poses.shape[0]
    W = tool_point_weighting(poses, noise)
    if has_orientation is not None:
        W[~has_orientation, 3:, :] = 0.0
    return np.einsum("nab,nbm->nam", W, A.reshape(N, 6, -1)).reshape(6 * N, -1)


@dataclass(frozen=True, eq=False)
class StepBasis:
    """How a parameter vector ``delta`` (length k) changes a robot.

    Attributes
    ----------
    rot, trans : ndarray, shape (n, 3, k)
        Rotation and translation of each joint's axis per unit of each parameter.
    pivot : ndarray, shape (n, 3)
        The point each joint's rotation is about.
    tool : ndarray, shape (6, k)
        Left update ``G <- exp(eta^) G``.
    ratio : ndarray, shape (n, k)
    coupling : ndarray, shape (c, k)
        Changes of the transmission's coupling terms (``robot.couplings`` order).
    offset : ndarray, shape (n, k)
        Joint offsets, absorbed into the geometry (the distal chain rotates about the axis).
    pitch : ndarray, shape (n, k)
        Changes of the screw joints' pitches (mm/rad): the twist gains ``(w dh, 0)``.
    target : ndarray, shape (t, 6, k)
        Right updates of the targets' offsets, ``X <- X exp(eps^)`` (in the target's
        own frame: a point moves by its translation part).
    compliance : ndarray, shape (m, k)
        Changes of the compliance coefficients (``robot.compliance.terms`` order).
    names : list of str
    """

    rot: NDArray[np.float64]
    trans: NDArray[np.float64]
    pivot: NDArray[np.float64]
    tool: NDArray[np.float64]
    ratio: NDArray[np.float64]
    coupling: NDArray[np.float64]
    offset: NDArray[np.float64]
    names: list[str]
    pitch: NDArray[np.float64] | None = None
    target: NDArray[np.float64] | None = None
    compliance: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if self.pitch is None:
            object.__setattr__(self, "pitch", np.zeros_like(self.offset))
        if self.target is None:
            object.__setattr__(self, "target", np.zeros((0, 6, self.offset.shape[1])))
        if self.compliance is None:
            object.__setattr__(self, "compliance", np.zeros((0, self.offset.shape[1])))

    @property
    def k(self) -> int:
        """Number of parameters."""
        return len(self.names)

    @staticmethod
    def empty(robot: Robot, k: int, pivot: NDArray[np.float64]) -> StepBasis:
        n = robot.n
        return StepBasis(
            np.zeros((n, 3, k)),
            np.zeros((n, 3, k)),
            pivot,
            np.zeros((6, k)),
            np.zeros((n, k)),
            np.zeros((len(robot.couplings), k)),
            np.zeros((n, k)),
            [""] * k,
            target=np.zeros((len(robot.targets), 6, k)),
            compliance=np.zeros((0 if robot.compliance is None else len(robot.compliance.terms), k)),
        )

    def without(self, names: frozenset[str]) -> StepBasis:
        """The basis without the columns named in ``names`` (parameters held fixed)."""
        keep = [c for c, nm in enumerate(self.names) if nm not in names]
        if len(keep) == self.k:
            return self
        return StepBasis(
            self.rot[:, :, keep],
            self.trans[:, :, keep],
            self.pivot,
            self.tool[:, keep],
            self.ratio[:, keep],
            self.coupling[:, keep],
            self.offset[:, keep],
            [self.names[c] for c in keep],
            self.pitch[:, keep],
            self.target[:, :, keep],
            self.compliance[:, keep],
        )

    def combined(self, N: NDArray[np.float64]) -> StepBasis:
        """The basis whose columns are the combinations ``N`` (k, k') of these."""
        return StepBasis(
            self.rot @ N,
            self.trans @ N,
            self.pivot,
            self.tool @ N,
            self.ratio @ N,
            self.coupling @ N,
            self.offset @ N,
            [f"combination{c + 1}" for c in range(N.shape[1])],
            self.pitch @ N,
            self.target @ N,
            self.compliance @ N,
        )

    def adjoint_errors(self) -> NDArray[np.float64]:
        """``eta_i`` per unit parameter, shape (n, 6, k)."""
        v = np.einsum("nab,nbk->nak", so3_hat(self.pivot), self.rot) + self.trans
        return np.concatenate([v, self.rot], axis=1)


def fill_tail(basis: StepBasis, start: int, cols: list[Column]) -> None:
    """Write :meth:`~casadical.unknowns.Unknowns.tail_columns` into a basis from column
    ``start`` on."""
    target = {
        "tool": basis.tool,
        "ratio": basis.ratio,
        "coupling": basis.coupling,
        "offset": basis.offset,
        "pitch": basis.pitch,
        "compliance": basis.compliance,
    }
    flat_target = basis.target.reshape(-1, basis.k)  # a view: row 6 t + a
    for c, (kind, i, name) in enumerate(cols, start=start):
        (flat_target if kind == "target" else target[kind])[i, c] = 1.0
        basis.names[c] = name


def axis_points(robot: Robot) -> NDArray[np.float64]:
    """Point of each axis nearest the origin (the origin for prismatic joints), (n, 3)."""
    tw = robot.twists
    w = tw[:, 3:]
    ww = np.einsum("ij,ij->i", w, w)
    rot = np.array([j.rotational for j in robot.joints])
    # cross(w, v - h w) = cross(w, v): the pitch does not move the line
    return np.where(rot[:, None], cross(w, tw[:, :3]) / np.where(rot, ww, 1.0)[:, None], 0.0)


TIP_NEAR_MM = 10.0
"""An axis that passes this near the tool point sees its tilt about the point through a lever
this short: a direction positions barely determine (its information goes with the lever's
square), whose valley the free method's steps follow in the chart of :func:`tip_pivots`."""


def axis_feet(
    robot: Robot, point: NDArray[np.float64], pivots: NDArray[np.float64] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The point of each rotational joint's axis nearest ``point`` (3,), (n, 3), and which
    joints are rotational, (n,); a prismatic joint's entry is its ``pivots`` row (those
    points on the axes, (n, 3); :func:`axis_points` where None)."""
    pivots = axis_points(robot) if pivots is None else pivots
    w = robot.twists[:, 3:]
    norm = np.linalg.norm(w, axis=1)
    rot = np.array([j.rotational for j in robot.joints]) & (norm > 0)
    u = w / np.where(rot, norm, 1.0)[:, None]
    feet = pivots + u * np.einsum("ij,ij->i", u, point - pivots)[:, None]
    return np.where(rot[:, None], feet, pivots), rot


def tip_pivots(
    robot: Robot, pivots: NDArray[np.float64] | None = None, keep: NDArray[np.bool_] | None = None
) -> NDArray[np.float64]:
    """:func:`axis_points` (or ``pivots``, (n, 3), those points), but for a rotational joint whose axis passes within
    :data:`TIP_NEAR_MM` of the tool point (at home) the axis' point nearest the tool point:
    tilting such an axis about that point barely moves the tool point, a direction the data
    scarcely see, which the step then takes as one rotation (a straight line of the chart)
    rather than a rotation and a translation that part at the first step's length. Joints
    marked in ``keep`` (n,) keep their points (a held coordinate's values are of that chart)."""
    pivots = axis_points(robot) if pivots is None else pivots.copy()
    foot, rot = axis_feet(robot, robot.tool[:3, 3], pivots)
    near = rot & (np.linalg.norm(robot.tool[:3, 3] - foot, axis=1) < TIP_NEAR_MM)
    if keep is not None:
        near &= ~keep
    pivots[near] = foot[near]
    return pivots


def apply_step(robot: Robot, basis: StepBasis, delta: NDArray[np.float64]) -> Robot:
    """The robot after the step ``delta``: valid joints by construction."""
    n = robot.n
    # Ad(exp((t, 0))) Ad(exp((c x w, w))) xi: the rotation R = exp(w^) about the pivot c
    # (translation (I - R) c), then the translation t, on xi = (v, omega); the joints'
    # rotations and the tool's update in one exponential
    xi = np.zeros((n + 1, 6))
    xi[:n, 3:] = basis.rot @ delta
    xi[n] = basis.tool @ delta
    E = transform_from_twist(xi)
    R = E[:n, :3, :3]
    t = basis.trans @ delta
    old = robot.twists
    omega = np.einsum("nab,nb->na", R, old[:, 3:])
    p = basis.pivot - np.einsum("nab,nb->na", R, basis.pivot) + t
    tw = np.concatenate([np.einsum("nab,nb->na", R, old[:, :3]) + cross(p, omega), omega], 1)
    tool = E[n] @ robot.tool
    C = robot.transmission
    dr = basis.ratio @ delta
    dc = basis.coupling @ delta
    if dr.any() or dc.any():
        C = C.copy()
        C[np.diag_indices(n)] += dr
        for (i, j), d in zip(robot.couplings, dc):
            C[i, j] += d
    off = basis.offset @ delta
    for i in np.flatnonzero(off):
        g = transform_from_twist(tw[i] * off[i])
        tw[i + 1 :] = tw[i + 1 :] @ adjoint_from_transform(g).T
        tool = g @ tool
    pitches = np.array([j.pitch for j in robot.joints]) + basis.pitch @ delta
    # remove rounding drift of the per-joint invariants: unit direction, and for rotational
    # joints omega . v = pitch (where a pitch step lands too)
    rot = np.array([j.rotational for j in robot.joints])
    w, v = tw[:, 3:], tw[:, :3]
    w /= np.where(rot, np.sqrt(np.einsum("ij,ij->i", w, w)), 1.0)[:, None]
    v += np.where(rot, pitches - np.einsum("ij,ij->i", v, w), 0.0)[:, None] * w
    v /= np.where(rot, 1.0, np.sqrt(np.einsum("ij,ij->i", v, v)))[:, None]
    out = robot.with_twists(tw, pitches, tool=tool, transmission=C)
    if robot.compliance is not None and basis.compliance.size:
        dc = basis.compliance @ delta
        if dc.any():
            out = out.replace(compliance=robot.compliance.replace(coefficients=robot.compliance.coefficients + dc))
    if robot.targets:
        eps = basis.target @ delta  # (t, 6)
        targets = tuple(
            dataclasses.replace(t, offset=t.offset @ transform_from_twist(e)) if e.any() else t
            for t, e in zip(robot.targets, eps)
        )
        out = out.replace(targets=targets)
    return out


Block = tuple[slice, NDArray[np.float64], NDArray[np.float64]]
"""Poses (a slice), their weighted residuals (6m,) and Jacobian rows (6m, k)."""

CHUNK_POSES = 2048
"""Poses per block of :func:`weighted_jacobian`: the memory beyond its result stays that of
one block, whatever the number of poses."""


class _NearPiError(Exception):
    """A row's rotation is near pi: the compiled kernels hand it to the numpy ones."""


class _LastBlock(threading.local):
    """The last single block the compiled kernels made in this thread, and what it was
    made from (the tests of a fit evaluate its Jacobian where the solver's last step
    did, or a warm-started free fit's first: once, not twice); and the kernel's own
    output beneath it, before the basis' hooks (the gate's free basis and the solver's
    first, which moves the pivots of axes near the tool point, read the same kernel call)."""

    inputs: tuple | None = None
    block: Block | None = None
    raw_inputs: tuple | None = None
    raw: tuple | None = None


_LAST = _LastBlock()


def forget_last_block() -> None:
    """Drop the kept blocks and their inputs (as a calibration returns: up to a block of
    poses' Jacobian, a few MB, is not held between calls)."""
    _LAST.inputs = _LAST.block = _LAST.raw_inputs = _LAST.raw = None


def _same_inputs(a: tuple | None, b: tuple) -> bool:
    """Whether the kernel's inputs ``a`` and ``b`` are the same: the robot and kernel
    objects themselves (their structure), every array it reads by value."""
    if a is None or a[0] is not b[0] or a[1] is not b[1]:
        return False
    return all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a[2:], b[2:]))


def _kept(inputs: tuple) -> tuple:
    """``inputs`` with their arrays copied (a caller may edit its own in place)."""
    return tuple(x.copy() if isinstance(x, np.ndarray) else x for x in inputs)


def _kernel_chunks(robot: Robot, problem: Problem, kernel, pg, D, Q) -> Iterator[tuple]:
    """The kernel's chunks ``(rows, residuals, raw Jacobian)``, checked for rotations near
    pi; a single chunk (every row) is kept, read-only, for the next call of the same inputs."""
    raw_inputs = (robot, kernel, pg, D, Q)
    if _same_inputs(_LAST.raw_inputs, raw_inputs):
        assert _LAST.raw is not None
        yield _LAST.raw
        return
    # the rows' angles, to hand rotations near pi to the numpy kernels (module kernels)
    unweigh = 1.0 / np.sqrt(np.where(D[13] > 0, D[13], 1.0))
    So_inv = np.linalg.inv(problem.noise.orientation_whitening())
    for chunk in kernel.chunks(pg, D, Q):
        rows, rr, _ = chunk
        angle = (rr[:, 3:] @ So_inv.T) * unweigh[rows, None]
        if np.any(np.einsum("ij,ij->i", angle, angle) > NEAR_PI**2):
            raise _NearPiError()
        if rows.start == 0 and rows.stop == problem.data.n_poses:  # every row in one chunk: kept
            for a in chunk[1:]:
                a.flags.writeable = False
            _LAST.raw_inputs, _LAST.raw = _kept(raw_inputs), chunk
        yield chunk


def _compiled_blocks(robot: Robot, problem: Problem, basis: StepBasis, kernel) -> Iterator[Block]:
    data = problem.data
    n = robot.n
    H = hooks_of(robot, basis)
    D = packed_rows(robot, problem)
    Q = np.ascontiguousarray(robot.joint_values(data.motor, data.payload).T)
    pg = parameters(robot, problem)
    payload = np.zeros(0) if data.payload is None else data.payload
    # the first five are the raw chunk's inputs (_kernel_chunks)
    inputs = (robot, kernel, pg, D, Q, H, basis.ratio, basis.coupling, basis.compliance, data.motor, payload)
    if _same_inputs(_LAST.inputs, inputs):
        assert _LAST.block is not None
        yield _LAST.block
        return
    for rows, rr, Jh in _kernel_chunks(robot, problem, kernel, pg, D, Q):
        J = (Jh.reshape(-1, Jh.shape[-1]) @ H).reshape(-1, 6, basis.k)
        # ratios, couplings, compliance change a joint value by a reading or a torque: per
        # pose (offsets are in H)
        rate = joint_value_rates(
            robot, data.motor[rows], basis, None if data.payload is None else data.payload[rows], offsets=False
        )
        if rate is not None:
            J += np.einsum("nai,nik->nak", Jh[:, :, 6 * n + 6 : 7 * n + 6], rate)
        block = rows, rr.reshape(-1), J.reshape(-1, basis.k)
        if rows.start == 0 and rows.stop == data.n_poses:  # every row in one block: kept
            for a in block[1:]:
                a.flags.writeable = False  # shared with the next caller of the same inputs
            # the kernel's inputs are those its raw chunk was kept under (copied there)
            _LAST.inputs, _LAST.block = _LAST.raw_inputs + _kept(inputs[5:]), block
        yield block


def _numpy_blocks(robot: Robot, problem: Problem, basis: StepBasis) -> Iterator[Block]:
    data = problem.data
    N = data.n_poses
    weights = problem.cost_weights
    if N <= CHUNK_POSES:
        yield slice(0, N), *_weighted_block(robot, data, problem.noise, weights, basis)
        return
    for start in range(0, N, CHUNK_POSES):
        rows = slice(start, min(N, start + CHUNK_POSES))
        w = None if weights is None else weights[rows]
        yield rows, *_weighted_block(robot, data.subset(rows), problem.noise, w, basis)


def _fold(robot: Robot, problem: Problem, basis: StepBasis, fold):
    """``fold(blocks)`` over the compiled kernels' blocks where they are built (the numpy
    kernels' where not, or where a row's rotation is near pi); with contact rows, over one
    block of every row, their instruments' geometry eliminated (:func:`contact_block`)."""
    if problem.data.contacts:
        return fold(iter([contact_block(robot, problem, basis)]))
    return _fold_poses(robot, problem, basis, fold)


def contact_block(robot: Robot, problem: Problem, basis: StepBasis) -> Block:
    """Every row's weighted residuals and Jacobian, a contact row's in its first
    components: the derivative of its residual with respect to the measured point times
    the point's Jacobian (a position row's, unweighted), and the directions of each unknown
    instrument geometry projected out of its rows (variable projection: the Gauss-Newton
    step and the covariance of the robot's parameters with the geometry fitted at every
    model, ``J_g <- (I - Q_g Q_g^T) J_g`` for ``Q_g`` an orthonormal basis of the rows'
    derivatives with respect to the geometry)."""
    data = problem.data
    N = data.n_poses
    r, J = _fold_poses(robot, problem, basis, _assembled(N, basis.k))
    r, J = r.reshape(N, 6), J.reshape(N, 6, basis.k)
    frames = row_poses(robot, data)
    S_inv = np.linalg.inv(problem.noise.position_whitening())
    groups = data.instrument_rows()
    for c in contacts_at(data.instruments, groups, frames, problem.cost_weights, observed=data.position):
        m = c.residuals.shape[1]
        if c.by_frame:
            # a camera's pixels move with the whole frame: its spatial twist's Jacobian (the
            # weights are in the contact's derivative)
            Jt = frame_twist_jacobian(robot, data.subset(c.rows), basis)
            Jrow = np.einsum("nca,nak->nck", c.point_derivative, Jt)
        else:
            Jp = np.einsum("ab,nbk->nak", S_inv, J[c.rows, :3])  # sqrt(w) dp/d delta
            if c.partners is not None:
                # a length: the pair's two points move apart (the first row's weight for both)
                Jq = np.einsum("ab,nbk->nak", S_inv, J[c.partners, :3])
                w = problem.cost_weights
                if w is not None:
                    Jq = Jq * np.sqrt(w[c.rows] / np.where(w[c.partners] > 0, w[c.partners], 1.0))[:, None, None]
                Jp = Jp - Jq
                r[c.partners] = 0.0
                J[c.partners] = 0.0
            Jrow = np.einsum("nca,nak->nck", c.point_derivative, Jp)
        r[c.rows] = 0.0
        r[c.rows, :m] = c.residuals
        J[c.rows] = 0.0
        J[c.rows, :m] = Jrow
        if c.parameter_derivative.shape[2]:
            A = c.parameter_derivative.reshape(-1, c.parameter_derivative.shape[2])
            U, sv, _ = np.linalg.svd(A, full_matrices=False)
            Q = U[:, sv > 1e-12 * max(float(sv.max(initial=0.0)), 1e-300)]
            Jg = J[c.rows, :m].reshape(-1, basis.k)
            J[c.rows, :m] = (Jg - Q @ (Q.T @ Jg)).reshape(-1, m, basis.k)
    return slice(0, N), r.reshape(-1), J.reshape(6 * N, basis.k)


def frame_twist_jacobian(robot: Robot, data: Measurements, basis: StepBasis) -> NDArray[np.float64]:
    """The spatial twist of each row's measured frame (the tool's, or its target's) per unit
    ``delta``, (N, 6, k), unweighted."""
    P, poses = cumulative_adjoints(robot, data.motor, data.payload)
    J = twist_jacobian(robot, data.motor, P, basis, data.payload)
    if basis.target.size and basis.target.any():
        idx = row_targets(robot, data)
        on = idx >= 0
        J[on] += adjoint_from_transform(row_poses(robot, data, poses)[on]) @ basis.target[idx[on]]
    return J


def _fold_poses(robot: Robot, problem: Problem, basis: StepBasis, fold):
    kernel = kernel_for(robot, problem.data.n_poses)
    if kernel is not None:
        try:
            return fold(_compiled_blocks(robot, problem, basis, kernel))
        except _NearPiError:
            pass
    return fold(_numpy_blocks(robot, problem, basis))


def weighted_jacobian(
    robot: Robot, problem: Problem, basis: StepBasis
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted residuals (6N,) and their Jacobian (6N, k) with respect to ``delta``: the
    compiled kernel's (:mod:`casadical.coordinates.kernels`) where it is built, the numpy
    reference's (:func:`numpy_weighted_jacobian`) otherwise."""
    return _fold(robot, problem, basis, _assembled(problem.data.n_poses, basis.k))


def _assembled(N: int, k: int):
    """A fold that writes the blocks' residuals (6N,) and Jacobian rows (6N, k) into whole
    arrays."""

    def assemble(blocks: Iterator[Block]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        r = np.empty(6 * N)
        J = np.empty((6 * N, k))
        for rows, rb, Jb in blocks:
            r[6 * rows.start : 6 * rows.stop], J[6 * rows.start : 6 * rows.stop] = rb, Jb
        return r, J

    return assemble


def weighted_jacobian_times(
    robot: Robot, problem: Problem, basis: StepBasis, M: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``J M`` (6N, d) for a matrix ``M`` (k, d), block by block: the Jacobian itself is
    never held beyond one block (a model set's columns, ``d`` below ``k``)."""
    N = problem.data.n_poses

    def product(blocks: Iterator[Block]) -> NDArray[np.float64]:
        out = np.empty((6 * N, M.shape[1]))
        for rows, _, Jb in blocks:
            np.matmul(Jb, M, out=out[6 * rows.start : 6 * rows.stop])
        return out

    return _fold(robot, problem, basis, product)


def weighted_triangular(
    robot: Robot, problem: Problem, basis: StepBasis
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Weighted residuals (6N,), and ``R`` (k, k) and ``Q^T r`` (k,) of their Jacobian
    ``J = Q R``, by a tall-skinny QR over the kernels' blocks: the memory beyond the
    residuals is one block's, whatever the number of poses (``J^T J = R^T R`` and
    ``J^T r = R^T Q^T r``: every Gauss-Newton and Levenberg-Marquardt step is the same)."""
    N = problem.data.n_poses

    def factor(blocks: Iterator[Block]):
        r = np.empty(6 * N)

        def kept(blocks: Iterator[Block]) -> Iterator[tuple[NDArray[np.float64], NDArray[np.float64]]]:
            for rows, rb, Jb in blocks:
                r[6 * rows.start : 6 * rows.stop] = rb
                yield Jb, rb

        return r, *triangular_factor(kept(blocks), basis.k)

    return _fold(robot, problem, basis, factor)


def triangular_factor(
    blocks: Iterable[tuple[NDArray[np.float64], NDArray[np.float64]]], k: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``R`` (k, k) and ``Q^T r`` (k,) of the rows ``(J, r)`` given block by block, by a
    tall-skinny QR: the factor of ``[J r]`` holds both, and only ``k + 1`` of its rows are
    carried from one block to the next (``Q`` is never formed)."""
    top = np.zeros((0, k + 1))
    for Jb, rb in blocks:
        top = np.linalg.qr(np.vstack([top, np.column_stack([Jb, rb])]), mode="r")[: k + 1]
    top = np.vstack([top, np.zeros((max(0, k + 1 - top.shape[0]), k + 1))])
    return np.triu(top[:k, :k]), top[:k, k].copy()


def weighted_normal_equations(
    robot: Robot, problem: Problem, basis: StepBasis
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Weighted residuals (6N,), ``J^T J`` (k, k) and ``J^T r`` (k,), summed over the
    kernels' blocks: what a Levenberg-Marquardt step needs, with the memory beyond the
    residuals of one block."""
    N, k = problem.data.n_poses, basis.k

    def accumulate(blocks: Iterator[Block]):
        r = np.empty(6 * N)
        A, g = np.zeros((k, k)), np.zeros(k)
        for rows, rb, Jb in blocks:
            r[6 * rows.start : 6 * rows.stop] = rb
            A += Jb.T @ Jb
            g += Jb.T @ rb
        return r, A, g

    return _fold(robot, problem, basis, accumulate)


def weighted_jacobian_transpose(
    robot: Robot, problem: Problem, basis: StepBasis, v: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``J^T v`` (k,) for a vector ``v`` (6N,) of the rows, block by block."""

    def product(blocks: Iterator[Block]) -> NDArray[np.float64]:
        out = np.zeros(basis.k)
        for rows, _, Jb in blocks:
            out += Jb.T @ v[6 * rows.start : 6 * rows.stop]
        return out

    return _fold(robot, problem, basis, product)


def numpy_weighted_jacobian(
    robot: Robot, problem: Problem, basis: StepBasis
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted residuals (6N,) and their Jacobian (6N, k) with respect to ``delta``, in
    numpy (the reference the compiled kernels are tested against), assembled in blocks of
    :data:`CHUNK_POSES` poses."""
    return _assembled(problem.data.n_poses, basis.k)(_numpy_blocks(robot, problem, basis))


def twist_jacobian(
    robot: Robot,
    motor: NDArray[np.float64],
    P: NDArray[np.float64],
    basis: StepBasis,
    payload: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The spatial error twist of the tool frame per unit ``delta``, (N, 6, k), from the
    cumulative Adjoints ``P`` of :func:`cumulative_adjoints` (targets not included).

    A compliance coefficient moves its joint by the term's gravity torque; the torques'
    own change with the geometry (a coefficient times a torque's derivative, a millionth
    of the columns) is left out: the residuals are exact, so the fit is too."""
    c = _adjoint_steps(robot, basis)
    n = robot.n
    # P_0 .. P_n side by side, (6N, 6(n+1)): the sum is one matrix product (a view of
    # cumulative_adjoints' storage, copied only if P comes from elsewhere)
    N = motor.shape[0]
    side = P.transpose(1, 2, 0, 3).reshape(6 * N, 6 * (n + 1))
    J = (side @ c.reshape(6 * (n + 1), basis.k)).reshape(N, 6, basis.k)
    q_rate = joint_value_rates(robot, motor, basis, payload)
    if q_rate is not None:
        l = (P[:-1] @ robot.twists[:, None, :, None])[..., 0]  # (n, N, 6): P_{i-1} xi_i
        J += np.einsum("ina,nik->nak", l, q_rate)
    if basis.pitch.any():
        # a pitch step adds (w dh, 0) to the twist, which commutes with it: P_{i-1} (w, 0) q_i
        q = robot.joint_values(motor, payload)
        w0 = np.concatenate([robot.twists[:, 3:], np.zeros((robot.n, 3))], 1)
        lp = (P[:-1] @ w0[:, None, :, None])[..., 0]  # (n, N, 6)
        J += np.einsum("nia,in,nk->iak", lp, q, basis.pitch)
    return J


def _adjoint_steps(robot: Robot, basis: StepBasis) -> NDArray[np.float64]:
    """``c_k`` (n+1, 6, k) with ``sum_i (P_{i-1} - P_i) eta_i + P_n eta_tool = sum_k P_k c_k``:
    ``c_0 = eta_1``, ``c_k = eta_{k+1} - eta_k``, ``c_n = eta_tool - eta_n`` (no (n, N, 6, k)
    intermediate)."""
    eta = basis.adjoint_errors()  # (n, 6, k)
    n = robot.n
    c = np.empty((n + 1, 6, basis.k))
    c[0] = eta[0]
    c[1:n] = eta[1:] - eta[:-1]
    c[n] = basis.tool - eta[n - 1]
    return c


def tool_origin_jacobian(
    robot: Robot, motor: NDArray[np.float64], basis: StepBasis, payload: NDArray[np.float64] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The tool origin's displacement and the tool frame's rotation per unit ``delta``,
    (N, 6, k) (:func:`twist_jacobian`'s spatial twist ``(v, w)`` moved to the origin
    ``o``: ``(v + w x o, w)``), and the tool poses (N, 4, 4).

    With ``A_v = sum_k R_k c_k^v + (p_k - o)^ R_k c_k^w`` and ``A_w = sum_k R_k c_k^w``
    for the cumulative transforms ``(R_k, p_k)``, half the Adjoints' entries are written
    and no twist is moved after; a basis that changes joint values (ratios, couplings,
    offsets, compliance, pitch) takes :func:`twist_jacobian`'s Adjoints."""
    if joint_value_rates(robot, motor, basis, payload) is not None or basis.pitch.any():
        P, poses = cumulative_adjoints(robot, motor, payload)
        J = twist_jacobian(robot, motor, P, basis, payload)
        v, w = J[:, :3], J[:, 3:]
        o = poses[:, None, :3, 3]  # (N, 1, 3): v + w x o = v - o x w, per column
        return np.concatenate([v - cross(o, w.transpose(0, 2, 1)).transpose(0, 2, 1), w], axis=1), poses
    q = robot.joint_values(motor, payload)
    N, n = q.shape[0], robot.n
    # every array with the poses last, so that numpy's loops run over them, not over 3 entries
    E = joint_exponentials_batch_last(robot.twists, q)  # (n, 4, 4, N)
    G = np.empty((n + 1, 3, 4, N))  # the cumulative transforms' top rows
    G[0] = np.eye(4)[:3, :, None]
    for i in range(n):
        # [R p] E = [R E_R, R E_p + p]
        G[i + 1] = np.einsum("abn,bcn->acn", G[i, :, :3], E[i, :3])
        G[i + 1, :, 3] += G[i, :, 3]
    tool = robot.tool
    o = np.einsum("abn,b->an", G[n, :, :3], tool[:3, 3]) + G[n, :, 3]  # the tool origin, (3, N)
    R = G[:, :, :3]  # (n+1, a, b, N)
    d = G[:, :, 3] - o[None]  # p_k - o, (n+1, 3, N)
    # S[part, k, b, a]: R_k[a, b] and ((p_k - o)^ R_k)[a, b], a pose per column
    S = np.empty((2, n + 1, 3, 3, N))
    S[0] = R.transpose(0, 2, 1, 3)
    dx, dy, dz = (d[:, i, None] for i in range(3))
    S[1, :, :, 0] = dy * R[:, 2] - dz * R[:, 1]
    S[1, :, :, 1] = dz * R[:, 0] - dx * R[:, 2]
    S[1, :, :, 2] = dx * R[:, 1] - dy * R[:, 0]
    c = _adjoint_steps(robot, basis)  # (n+1, 6, k)
    Cv = np.concatenate([c[:, :3], c[:, 3:]], axis=0).reshape(6 * (n + 1), basis.k)  # S's rows: v parts, w parts
    Cw = c[:, 3:].reshape(3 * (n + 1), basis.k)
    A = np.empty((N, 6, basis.k))
    for a in range(3):
        A[:, a] = S[:, :, :, a].reshape(6 * (n + 1), N).T @ Cv
        A[:, 3 + a] = S[0, :, :, a].reshape(3 * (n + 1), N).T @ Cw
    poses = np.zeros((N, 4, 4))
    poses[:, :3] = np.einsum("abn,bc->nac", G[n, :, :3], tool[:3])
    poses[:, :3, 3] += G[n, :, 3].T
    poses[:, 3, 3] = 1.0
    return A, poses


def joint_value_rates(
    robot: Robot,
    motor: NDArray[np.float64],
    basis: StepBasis,
    payload: NDArray[np.float64] | None = None,
    offsets: bool = True,
) -> NDArray[np.float64] | None:
    """``dq_i / d delta`` per pose, (N, n, k), of the terms that change joint values (ratios
    and couplings by a reading, offsets by one, compliance coefficients by a gravity
    torque), or None when the basis has none."""
    live = bool(basis.compliance.size and basis.compliance.any())
    if not (basis.ratio.any() or basis.coupling.any() or (offsets and basis.offset.any()) or live):
        return None
    q_rate = motor[:, :, None] * basis.ratio[None]
    if offsets:
        q_rate = q_rate + basis.offset[None]
    for (i, j), row in zip(robot.couplings, basis.coupling):
        q_rate[:, i] += motor[:, j, None] * row
    if live:
        tau = robot.gravity_torques(robot.commanded(motor), payload)  # (N, m)
        for c, t in enumerate(robot.compliance.terms):
            q_rate[:, t.joint] += tau[:, c, None] * basis.compliance[c]
    return q_rate


def _weighted_block(
    robot: Robot, data: Measurements, noise: NoiseModel, weights: NDArray[np.float64] | None, basis: StepBasis
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    P, poses = cumulative_adjoints(robot, data.motor, data.payload)
    r, phi = weighted_residuals(robot, data, noise, poses)
    if data.uses_targets:
        poses = row_poses(robot, data, poses)  # the measured points' frames
    J = twist_jacobian(robot, data.motor, P, basis, data.payload)
    if basis.target.size and basis.target.any():
        # a target's right update moves its frame by the spatial twist Ad(g X) eps
        idx = row_targets(robot, data)
        on = idx >= 0
        J[on] += adjoint_from_transform(poses[on]) @ basis.target[idx[on]]
    W = tool_point_weighting(poses, noise)
    # exact derivative of log(R R_meas^T) under a left perturbation of R
    W[:, 3:, 3:] = noise.orientation_whitening() @ so3_left_jacobian_inv(phi)
    W[~data.has_orientation, 3:, :] = 0.0
    if weights is not None:
        w = np.sqrt(weights)
        W *= w[:, None, None]
        r = r * w[:, None]
    return r.reshape(-1), (W @ J).reshape(-1, basis.k)


def free_basis(robot: Robot, problem: Problem, offsets: tuple[int, ...] = ()) -> StepBasis:
    """The free method's basis at ``robot`` (``offsets``: joints whose offset is added)."""
    rot_cols, trans_joints, trans_cols, names = _free_columns(robot.types)
    u = np.stack(normals_of(np.array([j.direction for j in robot.joints])), 1)  # (n, 2, 3)
    tail = problem.unknowns.tail_columns(robot, offsets)
    b = StepBasis.empty(robot, len(names) + len(tail), axis_points(robot))
    b.rot[np.arange(robot.n)[:, None], :, rot_cols] = u
    b.trans[trans_joints[:, None], :, trans_cols] = u[trans_joints]
    b.names[: len(names)] = names
    fill_tail(b, len(names), tail)
    return b


@lru_cache(maxsize=256)
def _free_columns(
    types: tuple[str, ...],
) -> tuple[NDArray[np.int_], NDArray[np.int_], NDArray[np.int_], tuple[str, ...]]:
    """The free basis' joint columns: per joint two rotations about the normals, then for a
    rotational joint two translations along them; (n, 2) and (rotational joints, 2)
    column indices, the rotational joints, and the names."""
    rot_cols: list[list[int]] = []
    trans_joints: list[int] = []
    trans_cols: list[list[int]] = []
    names: list[str] = []
    for i, t in enumerate(types):
        rot_cols.append([len(names), len(names) + 1])
        names += [f"J{i + 1}.rot_n1", f"J{i + 1}.rot_n2"]
        if t != "prismatic":
            trans_joints.append(i)
            trans_cols.append([len(names), len(names) + 1])
            names += [f"J{i + 1}.trans_n1", f"J{i + 1}.trans_n2"]
    arrays = (
        np.array(rot_cols, dtype=int).reshape(-1, 2),
        np.array(trans_joints, dtype=int),
        np.array(trans_cols, dtype=int).reshape(-1, 2),
    )
    for a in arrays:  # shared by every call (cached): read-only
        a.flags.writeable = False
    return (*arrays, tuple(names))
