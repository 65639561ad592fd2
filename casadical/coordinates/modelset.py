"""The set of models a method searches, as a subspace of the Adjoint-error coordinates.

Every method moves the robot within a set: all valid robots (free), or those that keep a
relation set (constrained, projection, explicit). At a robot of the set, its first-order
changes form a subspace of the Adjoint-error coordinates of
:func:`casadical.coordinates.jacobian.free_basis` (per joint ``rot_n1, rot_n2[, trans_n1, trans_n2]``,
the tool's six, ratios, couplings). Writing every method's set in those coordinates lets
one piece of code compute, for every method, the identifiability gate, the covariance,
the optimality test and the relation tests (:mod:`casadical.analysis.verdict`).

A twist change ``dxi`` of joint ``i`` is the Adjoint error ``eta`` with
``dxi = [eta, xi] = -ad_xi eta``; its coordinates are the least-squares solution over
the joint's moving directions (exact for a change that keeps the joint valid).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from casadical.coordinates.jacobian import StepBasis, axis_feet
from casadical.errors import CalibrationError
from casadical.kinematics.constraints import Structure, constraint_arrays, constraint_set, project_onto_relations
from casadical.kinematics.lie import (
    adjoint_from_transform,
    adjoint_of_twist,
    cross,
    invert_transform,
    normals_of,
    point_on_twist_axis,
    rotation_from_rotvec,
    rotvec_from_rotation,
    so3_hat,
    transform_from_twist,
    twist_from_transform,
)
from casadical.kinematics.model import Relation, Robot
from casadical.kinematics.relations import relation_errors
from casadical.memo import Memo, content_digest
from casadical.unknowns import TOOL_NAMES, Unknowns, screw_joints, target_columns

_MAPS: Memo[tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]] = Memo(64)


def joint_maps(robot: Robot) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    """Per joint, the map (6, n_moving) from its moving Adjoint-error coordinates to its
    twist change, and its pseudo-inverse (cached per geometry: the verdict asks often)."""
    key = robot.twists.tobytes() + "".join(robot.types).encode()

    def make() -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
        tw = robot.twists
        rot = np.array([j.rotational for j in robot.joints])
        d = np.where(rot[:, None], tw[:, 3:], tw[:, :3])
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        u1, u2 = normals_of(d)
        moment = tw[:, :3] - np.array([j.pitch for j in robot.joints])[:, None] * tw[:, 3:]
        q = cross(d, moment)  # the point of each rotational axis nearest the origin
        z = np.zeros_like(d)
        B = np.stack(  # (n, 6, 4): the moving directions of joint_error_basis
            [
                np.concatenate([cross(q, u1), u1], 1),
                np.concatenate([cross(q, u2), u2], 1),
                np.concatenate([u1, z], 1),
                np.concatenate([u2, z], 1),
            ],
            axis=2,
        )
        B[~rot, :, 0] = np.concatenate([z, u1], 1)[~rot]
        B[~rot, :, 1] = np.concatenate([z, u2], 1)[~rot]
        M = -adjoint_of_twist(tw) @ B
        maps, pinvs = [], []
        for i in range(robot.n):
            Mi = M[i] if rot[i] else M[i, :, :2]
            maps.append(Mi)
            pinvs.append(np.linalg.pinv(Mi))
        return maps, pinvs

    return _MAPS.get(key, make)


def twist_change_coordinates(robot: Robot, dtwists: NDArray[np.float64]) -> NDArray[np.float64]:
    """Joint part of the Adjoint-error coordinates of twist changes.

    Parameters
    ----------
    dtwists : ndarray, shape (n, 6, k)
        First-order changes of each joint's twist.

    Returns
    -------
    ndarray, shape (kj, k)
        ``kj = 4 r + 2 t`` rows, in :meth:`~casadical.unknowns.Unknowns.coordinate_names` order.
    """
    return np.concatenate([Mp @ dtwists[i] for i, Mp in enumerate(joint_maps(robot)[1])], axis=0)


def split_pitch_changes(robot: Robot, dtwists: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Twist changes (n, 6, k) split into the part that moves the axes and the screw
    joints' pitch changes (n_screw, k): a pitch change adds ``(w dh, 0)``."""
    maps = joint_maps(robot)[0]
    rest = dtwists.copy()
    dh = []
    for i in screw_joints(robot):
        w0 = np.r_[robot.joints[i].direction, np.zeros(3)]
        coef = np.linalg.lstsq(np.column_stack([maps[i], w0]), dtwists[i], rcond=None)[0]
        dh.append(coef[-1])
        rest[i] = dtwists[i] - np.outer(w0, coef[-1])
    return rest, (np.array(dh) if dh else np.zeros((0, dtwists.shape[2])))


def basis_coordinates(robot: Robot, basis: StepBasis, unknowns: Unknowns) -> NDArray[np.float64]:
    """Adjoint-error coordinates (k, basis.k) of each column of a step basis: the first-
    order change of the robot that a unit step of the column makes (an offset turns the
    distal joints and the tool about its axis)."""
    eta = basis.adjoint_errors()  # (n, 6, kb)
    tw = robot.twists
    dtw = -np.einsum("nab,nbk->nak", adjoint_of_twist(tw), eta)
    tool = basis.tool.copy()
    for i in np.flatnonzero(np.abs(basis.offset).sum(axis=1)):
        off = basis.offset[i]  # (kb,)
        for j in range(i + 1, robot.n):
            dtw[j] += np.outer(adjoint_of_twist(tw[i]) @ tw[j], off)
        tool += np.outer(tw[i], off)
    out = [twist_change_coordinates(robot, dtw), tool]
    if robot.targets:
        flat = basis.target.reshape(-1, basis.k)
        out.append(flat[[i for _, i, _ in target_columns(robot)]])
    if unknowns.ratios:
        out.append(basis.ratio)
    if unknowns.couplings:
        out.append(basis.coupling)
    if unknowns.compliance and robot.compliance is not None:
        out.append(basis.compliance)
    if unknowns.screw_pitch:
        out.append(basis.pitch[screw_joints(robot)])
    return np.concatenate(out, axis=0)


def held_basis(robot: Robot, basis: StepBasis, unknowns: Unknowns) -> StepBasis:
    """The part of a step basis that leaves the coordinates ``unknowns.hold`` names
    unchanged (to first order): its columns without them where that suffices,
    combinations of its columns otherwise (a constrained basis' offsets also turn the
    tool)."""
    hold = unknowns.hold
    if not hold:
        return basis
    names = unknowns.coordinate_names(robot)
    rows = [i for i, nm in enumerate(names) if nm in hold]
    M = basis_coordinates(robot, basis, unknowns)[rows]
    own = np.array([nm in hold for nm in basis.names])
    scale = np.abs(M).max(initial=0.0)
    if not np.any(np.abs(M[:, ~own]) > 1e-12 * max(scale, 1e-300)):
        return basis.without(hold)
    _, sv, Vt = np.linalg.svd(M)
    return basis.combined(Vt[int(np.sum(sv > 1e-12 * max(scale, 1e-300))) :].T)


def restore_held(robot: Robot, start: Robot, hold: frozenset[str]) -> Robot:
    """``robot`` with its held tool-orientation coordinates set back to ``start``'s
    exactly (a finite step of a combined basis turns the tool at second order). The
    data cannot see them, so the cost does not change."""
    if robot.targets and TOOL_NAMES[0] in hold:
        # with targets the tool is a gauge: set it back exactly and move the targets by the
        # same transform, which leaves every target's pose unchanged
        H = invert_transform(start.tool) @ robot.tool
        if np.array_equal(H, np.eye(4)):
            return robot
        targets = tuple(dataclasses.replace(t, offset=H @ t.offset) for t in robot.targets)
        return robot.replace(tool=start.tool.copy(), targets=targets)
    held = [a for a, nm in enumerate(TOOL_NAMES[3:]) if nm in hold]
    if not held:
        return robot
    R0 = start.tool[:3, :3]
    phi = rotvec_from_rotation(robot.tool[:3, :3] @ R0.T)
    phi[held] = 0.0
    tool = robot.tool.copy()
    tool[:3, :3] = rotation_from_rotvec(phi) @ R0
    return robot.replace(tool=tool)


def coordinates_of(robot: Robot, other: Robot, unknowns: Unknowns | None = None) -> NDArray[np.float64]:
    """First-order Adjoint-error coordinates of ``other`` relative to ``robot`` (same
    structure): what a parameter error "true minus estimate" is, in the coordinates of a
    result's covariance (``unknowns``: what it calibrated)."""
    unknowns = unknowns or Unknowns()
    dtw, dh = split_pitch_changes(robot, (other.twists - robot.twists)[:, :, None])
    out = [twist_change_coordinates(robot, dtw)[:, 0]]
    out.append(twist_from_transform(other.tool @ invert_transform(robot.tool)))
    if robot.targets:
        pairs = zip(robot.targets, other.targets)
        eps = [twist_from_transform(invert_transform(a.offset) @ b.offset) for a, b in pairs]
        out.append(np.array(eps).reshape(-1)[[i for _, i, _ in target_columns(robot)]])
    if unknowns.ratios:
        out.append(other.ratios - robot.ratios)
    if unknowns.couplings:
        out.append(np.array([other.transmission[i, j] - robot.transmission[i, j] for i, j in robot.couplings]))
    if unknowns.compliance and robot.compliance is not None:
        mine = robot.compliance.coefficients
        theirs = np.zeros_like(mine) if other.compliance is None else other.compliance.coefficients
        out.append(theirs - mine)
    if unknowns.screw_pitch:
        out.append(dh[:, 0])
    return np.concatenate(out)


def _orthonormal(A: NDArray[np.float64], tol: float = 1e-9) -> NDArray[np.float64]:
    if A.shape[1] == 0:
        return A
    U, s, _ = np.linalg.svd(A, full_matrices=False)
    return U[:, s > tol * max(s[0], 1e-300)] if s.size else A[:, :0]


def relation_tangent(
    robot: Robot, relations: Sequence[Relation], unknowns: Unknowns | None = None
) -> NDArray[np.float64]:
    """Orthonormal basis (kj [+ n_screw], d) of the joint-geometry changes (and, where
    ``unknowns.screw_pitch``, the screw pitches' changes, in the last rows) that keep
    ``relations`` to first order, at a robot that keeps them."""
    screw_pitch = unknowns is not None and unknowns.screw_pitch
    structure = Structure.of(robot, tuple(relations), screw_pitch=screw_pitch)
    cs = constraint_set(structure)
    f = constraint_arrays(structure)
    x0 = cs.x_from_twists(robot.twists)
    Jtw = f["Jtw"](x0)[0]  # (6n, n_x), column-major 6 x n
    null = np.eye(cs.n_x)
    if relations or cs.n_x:
        Jh = f["Jh"](x0)[0]
        if Jh.size:
            _, s, Vt = np.linalg.svd(Jh)
            null = Vt[int(np.sum(s > 1e-9 * max(1.0, s[0]))) :].T
    dtw = (Jtw @ null).reshape(robot.n, 6, -1)
    if not screw_pitch:
        return _orthonormal(twist_change_coordinates(robot, dtw))
    rest, dh = split_pitch_changes(robot, dtw)
    return _orthonormal(np.concatenate([twist_change_coordinates(robot, rest), dh], axis=0))


def model_set_basis(robot: Robot, relations: Sequence[Relation] | None, unknowns: Unknowns) -> NDArray[np.float64]:
    """Basis (k, d) of a method's model set at ``robot`` in Adjoint-error coordinates.

    ``relations=None`` is the free set (the identity); otherwise the relations' tangent
    space with tool, ratios and couplings free. Coordinates ``unknowns.hold`` names are
    zero on the set (held at their start values).
    """
    names = unknowns.coordinate_names(robot)
    k = len(names)
    kj, _, n_pitch = unknowns.sizes(robot)
    if relations is None:
        T = np.eye(k)
    else:
        # joint block and (last) pitch rows move with the relations; tool, ratios and
        # couplings are free
        Tg = relation_tangent(robot, relations, unknowns)
        d, free = Tg.shape[1], k - kj - n_pitch
        T = np.zeros((k, d + free))
        T[:kj, :d] = Tg[:kj]
        T[k - n_pitch :, :d] = Tg[kj:]
        T[kj : k - n_pitch, d:] = np.eye(free)
    held = [i for i, nm in enumerate(names) if nm in unknowns.hold]
    if held:
        # the part of the set on which the held coordinates stay zero
        _, s, Vt = np.linalg.svd(T[held])
        T = T @ Vt[int(np.sum(s > 1e-9)) :].T
    return _orthonormal(T)


def set_dimension(robot: Robot, relations: Sequence[Relation]) -> int:
    """Dimension of the joint geometries that keep ``relations`` (at a robot that keeps
    them)."""
    return relation_tangent(robot, relations).shape[1]


_INDEPENDENT: dict[tuple[Structure, bytes], tuple[int, ...]] = {}


def independent_relations(robot: Robot, relations: Sequence[Relation]) -> tuple[list[Relation], list[Relation]]:
    """Split ``relations`` into an independent set and the ones the others imply.

    A relation is implied when dropping it leaves the set of relation-keeping geometries
    as it is (the same dimension at ``robot``, which must keep them all); of two that
    imply each other the later one goes. Cached per structure and geometry.

    Returns
    -------
    kept, dropped : list of Relation
    """
    rels = tuple(relations)
    if len(rels) < 2:
        return list(rels), []
    key = (Structure.of(robot, rels), robot.twists.round(9).tobytes())
    if key not in _INDEPENDENT:
        full = set_dimension(robot, rels)
        keep = list(range(len(rels)))
        for k in reversed(range(len(rels))):
            if set_dimension(robot, [rels[i] for i in keep if i != k]) == full:
                keep.remove(k)
        _INDEPENDENT[key] = tuple(keep)
    keep_t = _INDEPENDENT[key]
    return [rels[i] for i in keep_t], [r for i, r in enumerate(rels) if i not in keep_t]


def placed_in_gauge(robot: Robot, nominal: Robot, hold: frozenset[str], unknowns: Unknowns) -> Robot:
    """``robot`` moved rigidly so that its held coordinates that a rigid motion changes (the
    first axes an instrument's unknown geometry leaves as a gauge) are back at ``nominal``'s:
    where a step holds them, IPOPT (the explicit method) and a projection onto the relations
    (the projection method, a restart from the free fit) move them along the flat gauge (the
    instruments' geometry follows; the cost does not change), by metres and half turns. First
    axis 1 laid on the nominal's exactly, then the turn about it (searched over the whole turn:
    half a turn reads as none to first order) and the move along it, then Gauss-Newton on all
    six, the coordinates' Jacobian by differences."""
    names = unknowns.coordinate_names(nominal)
    idx = [k for k, nm in enumerate(names) if nm in hold and not nm.startswith("tool.")]
    if not idx:
        return robot
    turn = np.where([names[k].split(".")[1].startswith("rot") for k in idx], 1000.0, 1.0)

    def moved(r, h: NDArray[np.float64]):
        return r.with_twists(r.twists @ adjoint_from_transform(h).T).replace(tool=h @ r.tool)

    def held(r) -> NDArray[np.float64]:
        return coordinates_of(nominal, r, unknowns)[idx] * turn

    if robot.joints[0].rotational and nominal.joints[0].rotational:
        # axis 1 onto the nominal's: the least rotation of its direction, then its point
        a, b = robot.twists[0, 3:], nominal.twists[0, 3:]
        v, c = np.cross(a, b), float(a @ b)
        R = np.eye(3) + so3_hat(v) + so3_hat(v) @ so3_hat(v) / (1.0 + c) if c > -1 + 1e-12 else _half_turn(a)
        h = np.eye(4)
        h[:3, :3] = R
        robot = moved(robot, h)
        h = np.eye(4)
        h[:3, 3] = point_on_twist_axis(nominal.twists[0]) - point_on_twist_axis(robot.twists[0])
        robot = moved(robot, h)
        # the turn that brings every axis nearest the start's (a half turn maps an axis that
        # meets axis 1 at a right angle onto its own line, reversed: its held coordinates,
        # about normals of it, do not see that)
        about = nominal.twists[0]
        scale = max(float(np.abs(nominal.twists[:, :3]).max()), 1.0)

        def apart(r) -> float:
            d = r.twists - nominal.twists
            return float(np.sum(d[:, 3:] ** 2) + np.sum((d[:, :3] / scale) ** 2))

        robot = min(
            (moved(robot, transform_from_twist(about * t)) for t in np.linspace(0, 2 * np.pi, 72, endpoint=False)),
            key=apart,
        )
    xi = np.zeros(6)
    for _ in range(20):
        e = held(moved(robot, transform_from_twist(xi)))
        J = np.column_stack(
            [
                (held(moved(robot, transform_from_twist(xi + s))) - held(moved(robot, transform_from_twist(xi - s))))
                / 2e-6
                for s in 1e-6 * np.eye(6)
            ]
        )
        step = -np.linalg.lstsq(J, e, rcond=None)[0]
        xi = xi + step
        if np.abs(step).max() < 1e-12:
            break
    return moved(robot, transform_from_twist(xi))


def _half_turn(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """A half turn that reverses ``a``: about a normal of it."""
    n = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
    n /= np.linalg.norm(n)
    return 2 * np.outer(n, n) - np.eye(3)


def axes_turned_to(robot: Robot, start: Robot, joints: Iterable[int]) -> Robot:
    """``robot`` with the axes of ``joints`` (0-based) turned back to ``start``'s
    directions: a rotational joint's about its axis' point nearest the tool point (the
    point the data measured barely moves), a prismatic joint's direction alone; each
    twist's length and pitch kept. The start's direction, not its reverse: a fit that
    turned an axis past a quarter turn has reversed the joint, and holding the reverse
    would write it so (one reflector a millimetre from axis 6 left it there in 2 of 10
    draws)."""
    tw = robot.twists.copy()
    feet, _ = axis_feet(robot, robot.tool[:3, 3])
    for i in joints:
        joint = robot.joints[i]
        if joint.rotational:
            w = tw[i, 3:]
            u0 = start.twists[i, 3:] / np.linalg.norm(start.twists[i, 3:])
            w_new = np.linalg.norm(w) * u0
            tw[i] = np.r_[np.cross(feet[i], w_new) + joint.pitch * w_new, w_new]
        else:
            v = tw[i, :3]
            u0 = start.twists[i, :3] / np.linalg.norm(start.twists[i, :3])
            tw[i, :3] = np.linalg.norm(v) * u0
    return robot.with_twists(tw)


START_TOLERANCE = (1e-10, 1e-8)
"""Relation errors (rad, mm) of a start below which it is not projected first."""

_PREPARED: Memo[tuple[Robot | None, tuple[Relation, ...], tuple[str, ...]]] = Memo(8)


def prepared_relations(
    model: Robot, relations: tuple[Relation, ...]
) -> tuple[Robot, tuple[Relation, ...], tuple[str, ...]]:
    """The start projected onto the relations if it breaks them, the relations reduced to
    an independent set, and what was done (notes). Remembered by content: the
    relation-keeping methods a study or a comparison runs from one start share it.

    Raises
    ------
    CalibrationError
        Where the nearest model that keeps the others breaks a relation (they cannot hold
        together between these axes).
    """

    def make() -> tuple[Robot | None, tuple[Relation, ...], tuple[str, ...]]:
        projected, kept, notes = _prepared(model, relations)
        return (projected if projected is not model else None), kept, notes

    key = content_digest((model, relations))
    projected, kept, notes = make() if key is None else _PREPARED.get(key, make)
    return (model if projected is None else projected), kept, notes


def _prepared(model: Robot, relations: tuple[Relation, ...]) -> tuple[Robot, tuple[Relation, ...], tuple[str, ...]]:
    notes = []
    errs = relation_errors(model, relations)
    worst = [e for e in errs if e.angle_rad > START_TOLERANCE[0] or e.distance_mm > START_TOLERANCE[1]]
    if worst:
        e = max(worst, key=lambda e: max(e.angle_rad * 1000.0, e.distance_mm))
        model = project_onto_relations(model, relations)
        if any(x.broken(model.relation_tolerance) for x in worst):
            notes.append(
                f"the start model breaks {', '.join(x.relation.label() for x in worst)} (up to "
                f"{np.degrees(e.angle_rad):.3g} deg, {e.distance_mm:.3g} mm in {e.relation.label()}); "
                "it was projected onto the relations first"
            )
    unreached = [e for e in relation_errors(model, relations) if e.broken(model.relation_tolerance)]
    if unreached:
        # a relation the nearest relation-keeping model does not keep cannot hold with the
        # others between these axes (parallel axes intersect only as one line): bad input
        e = max(unreached, key=lambda e: max(e.angle_rad * 1000.0, e.distance_mm))
        raise CalibrationError(
            f"relations: {', '.join(x.relation.label() for x in unreached)} cannot hold together with the other "
            f"relations between these axes: the nearest model that keeps the rest breaks "
            f"{e.relation.label()} by {np.degrees(e.angle_rad):.3g} deg and {e.distance_mm:.3g} mm"
            + (
                " (parallel axes meet only as one line: declare coaxial instead)"
                if _parallel_meet(e.relation, relations)
                else ""
            )
        )
    kept, dropped = independent_relations(model, relations)
    if dropped:
        notes.append(f"{', '.join(r.label() for r in dropped)} implied by the other relations; dropped")
    return model, tuple(kept), tuple(notes)


def _parallel_meet(rel: Relation, relations: tuple[Relation, ...]) -> bool:
    """``rel`` asks two axes the relations also declare parallel to meet."""
    if rel.kind not in ("intersecting", "concurrent"):
        return False
    parallel = [set(r.joints) for r in relations if r.kind == "parallel"]
    return any(len(set(rel.joints) & p) >= 2 for p in parallel)
