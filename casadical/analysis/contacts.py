"""What contacts with instruments can see: generic rows of their kind, the rigid motion their
unknown geometry takes (a gauge, held at the first axes), and a length none of them fixes.

An unknown plane, sphere centre or point moves with the robot: a rigid motion of the whole
robot moves every contact with it and is absorbed by the instruments' fitted geometry. That is
a gauge, like a tracker's registration: the calibrated model keeps its first axis where the
nominal puts it, and the instruments' geometry is in that frame. A scaling of the robot about
any point maps planes to planes and a pivot to a pivot: where no instrument states a length
(a sphere's radius, a plane's known offset, a tracker row), the robot's size is not
determined, and that is no gauge: a model of the wrong size is wrong everywhere. The gate
then refuses, naming the fix.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from casadical.analysis.fitstats import free_jacobian, holds_for_rank
from casadical.analysis.mistakes import off_size, size_ratio
from casadical.coordinates.modelset import placed_in_gauge
from casadical.data.camera import hand_eye_tools
from casadical.data.instruments import (
    check_geometry,
    contacts_at,
    fitted_geometry,
    geometry_words,
    held_at_fit,
    touching,
)
from casadical.data.measurements import (
    Measurements,
    NoiseModel,
    row_poses,
    row_targets,
    sample_configurations,
    simulate,
)
from casadical.errors import CalibrationError
from casadical.kinematics.constraints import project_onto_relations
from casadical.kinematics.lie import adjoint_from_transform, rotvec_from_rotation, transform_from_twist
from casadical.kinematics.model import Robot
from casadical.methods import free
from casadical.problem import Problem, weighted_residuals
from casadical.result import Result

NO_LENGTH = (
    "the contacts state no length: a robot of another size, scaled about a point every plane passes through, "
    "touches the same planes and points, so its size is not determined; give one length: a sphere's radius (a "
    "datum sphere, a ballbar's length), two parallel planes a known distance apart, or measured poses (a tracker)"
)


def contact_reference(problem: Problem, orientation: bool, n: int) -> Measurements:
    """Generic rows of data with contacts: the data's instruments in the data's proportions,
    each touched at random configurations (a pivot is seen from every orientation, a plane
    all over) where the data put its geometry at the start (held there, its directions
    still eliminated), at the point the data's rows touch it with;
    measured poses at random configurations."""
    robot, data = problem.nominal, problem.data
    rng = np.random.default_rng(20261214)
    spread = data.instrument[(np.arange(n) * data.n_poses) // n]
    frames = row_poses(robot, data)
    points = frames[:, :3, 3]
    held = held_at_fit(
        data.instruments, contacts_at(data.instruments, data.instrument_rows(), frames, observed=data.position)
    )
    targets = row_targets(robot, data)
    parts = []
    for g in np.unique(spread):
        count = int(np.sum(spread == g))
        t = int(targets[np.flatnonzero(data.instrument == g)[0]])
        if g < 0:
            one = simulate(robot, sample_configurations(robot, count, rng))
            has = one.has_orientation & orientation
        elif held[g].kind in ("camera", "length", "distance"):
            # a camera sees what its images saw, a length bar the pairs it was put at, a
            # distance sensor the points it measured (its reach): the data's own rows, spread
            # over them (the measured cells do not enter the Jacobian)
            rows = np.flatnonzero(data.instrument == g)
            if held[g].kind == "length":
                pairs = rows.reshape(-1, 2)
                rows = pairs[np.linspace(0, len(pairs) - 1, max(count // 2, 1)).round().astype(int)].reshape(-1)
            else:
                rows = rows[np.linspace(0, rows.size - 1, max(count, 1)).round().astype(int)]
            one = dataclasses.replace(simulate(robot, data.motor[rows]), position=data.position[rows].copy())
            has = np.zeros(one.n_poses, bool)
        else:
            inst = held[g]
            tip = None if t < 0 else robot.targets[t].offset[:3, 3]
            motor = sample_configurations(robot, 4 * count, rng)
            motor = touching(robot, motor, inst, fitted_geometry(inst, points), target=tip)[:count]
            if len(motor) < max(count // 2, 1):
                # the start, far from the arm, puts the instrument where it barely reaches it
                # (the paper's robot 264 mm off, a sphere fitted above its reach): the data's
                # own configurations, spread over them, stand for its contacts
                rows = np.flatnonzero(data.instrument == g)
                motor = data.motor[rows[np.linspace(0, rows.size - 1, max(count, 1)).round().astype(int)]]
            one = simulate(robot, motor)
            has = np.zeros(one.n_poses, bool)
        parts.append((one, has, np.full(one.n_poses, g), np.full(one.n_poses, t)))
    ref = Measurements(
        np.concatenate([p[0].motor for p in parts]),
        np.concatenate([p[0].position for p in parts]),
        np.concatenate([p[0].rotation for p in parts]),
        np.concatenate([p[1] for p in parts]),
        instrument=np.concatenate([p[2] for p in parts]),
        instruments=held,
    )
    if data.uses_targets:
        ref = dataclasses.replace(ref, target=np.concatenate([p[3] for p in parts]), target_names=data.target_names)
    return ref


def _moved(robot: Robot, h: NDArray[np.float64], scale: float = 1.0) -> Robot:
    """The robot moved rigidly by ``h`` (4, 4) and scaled by ``scale`` about its origin."""
    tw = robot.twists @ adjoint_from_transform(h).T
    tw[:, :3] *= scale
    tool = h @ robot.tool
    tool[:3, 3] *= scale
    return robot.with_twists(tw, [j.pitch * scale for j in robot.joints]).replace(tool=tool)


def motion_directions(problem: Problem, robot: Robot, n: int = 40) -> NDArray[np.float64]:
    """The six rigid motions of the whole robot and its scaling, in the free basis'
    coordinates at ``robot``, shape (k, 7): each the coordinates whose first-order change of
    measured poses is the motion's (least squares over ``n`` random full poses; exact, as
    the free basis moves every axis and the tool)."""
    motor = sample_configurations(robot, n, np.random.default_rng(5))
    poses = simulate(robot, motor)
    p = problem.replace(nominal=robot, data=poses, weights=None, repeats=None)
    J = free_jacobian(robot, p)[1]
    eps = 1e-6
    cols = []
    for i in range(7):
        xi = np.zeros(6)
        if i < 6:
            xi[i] = eps * (100.0 if i < 3 else 1.0)  # mm, rad
        ahead = _moved(robot, transform_from_twist(xi), 1.0 + (eps if i == 6 else 0.0))
        back = _moved(robot, transform_from_twist(-xi), 1.0 - (eps if i == 6 else 0.0))
        dr = (
            weighted_residuals(ahead, poses, problem.noise)[0].reshape(-1)
            - weighted_residuals(back, poses, problem.noise)[0].reshape(-1)
        ) / (2 * eps)
        cols.append(np.linalg.lstsq(J, dr, rcond=None)[0])
    return np.array(cols).T


@dataclass(frozen=True)
class Limits:
    """What contacts of a set of instruments leave to the gate.

    Attributes
    ----------
    gauge : list of str
        The held coordinates that place the robot in the instruments' frame.
    open : list of str
        The coordinates of the directions no contacts of this kind determine (a length).
    n_open : int
        Their number.
    notes : list of str
        What to say of them.
    """

    gauge: list[str] = field(default_factory=list)
    open: list[str] = field(default_factory=list)
    n_open: int = 0
    notes: list[str] = field(default_factory=list)


def _null(J: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """An orthonormal basis (k, d) of the directions ``J`` does not see, at the scale of its
    columns' norms, and its largest column-scaled singular value."""
    scale = np.linalg.norm(J, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    _, s, Vt = np.linalg.svd(J / scale, full_matrices=True)
    top = float(s[0]) if s.size else 0.0
    rank = int(np.sum(s > 1e-9 * max(top, 1e-300)))
    N = Vt[rank:].T / scale[:, None]
    q = np.linalg.qr(N)[0] if N.size else N
    return q, float(np.linalg.norm(J, axis=0).max(initial=0.0))


def gauge_and_length(
    problem: Problem,
    generic: Robot,
    orientation: bool,
    n: int,
    J_kind: NDArray[np.float64],
) -> tuple[NDArray[np.float64], list[str], Limits]:
    """For data with contacts: the reference Jacobian of this kind with the rows a known
    length would add, the coordinates to hold (what no measurement of the same points sees,
    from the end: a position's orientation is the tool's; then the rigid motion the
    instruments' unknown geometry takes, from the first axes), the coordinates of the
    directions no contacts of this kind determine beyond those (a length: the robot's size),
    what to say of them, their number, and which held coordinates are the gauge. Those
    directions are open at an exact fit whatever the data (at the start, the nominal's
    misfit may seem to see them)."""
    names = problem.coordinate_names()
    gen = problem.replace(nominal=generic)
    # what no measurement of the same points sees (positions: the tool's orientation) is
    # held from the end, as for a tracker's rows: it changes no measured point
    points = simulate(generic, sample_configurations(generic, n, np.random.default_rng(20261214)))
    if not orientation:
        points = dataclasses.replace(points, has_orientation=np.zeros(points.n_poses, bool))
    J_points = free_jacobian(generic, gen.replace(data=points, weights=None, repeats=None))[1]
    first = holds_for_rank(names, J_points, problem.hold)
    ref = contact_reference(gen, orientation, n)
    J_gen = free_jacobian(generic, gen.replace(data=ref, weights=None, repeats=None))[1]
    held = problem.hold | frozenset(first)
    notes: list[str] = []
    # the directions the contacts leave open beyond those and the robot's rigid motions (its
    # scale, about the point three planes meet at): no gauge, to be determined
    null_gen, _ = _null(J_gen)
    known_open = _null(J_points)[0]
    motions = motion_directions(problem, generic)
    span = np.linalg.svd(np.column_stack([motions[:, :6], known_open]), full_matrices=False)[0]
    off = null_gen - span @ (span.T @ null_gen)
    U, sv, _ = np.linalg.svd(off, full_matrices=False)
    # (a direction beside the span has a singular value near 1; the motions' differencing
    # leaves 1e-5)
    extra = U[:, sv > 1e-3] if off.size else np.zeros((len(names), 0))
    open_names: list[str] = []
    if extra.size:
        # the robot's size about some point (planes through it, pivots) beside its place
        sized = np.linalg.svd(np.column_stack([motions, known_open]), full_matrices=False)[0]
        if np.linalg.norm(extra - sized @ (sized.T @ extra)) <= 1e-3 * np.linalg.norm(extra):
            notes.append(NO_LENGTH)
        else:
            notes.append(
                f"the contacts leave {extra.shape[1]} direction(s) open beyond the robot's place in their frame: "
                "touch more instruments, or more of each, from more orientations"
            )
    # the rows a known length adds: the directions the contacts leave open beyond the rigid
    # motion count in the reference, and the gauge is held among the rest
    weight = float(np.linalg.norm(J_gen)) / max(np.sqrt(J_gen.shape[1]), 1.0)
    rows = weight * extra.T / np.maximum(np.linalg.norm(extra, axis=0), 1e-300)[:, None]
    gauge = holds_for_rank(names, np.vstack([J_gen, rows]), held, from_start=True)
    if extra.size:
        # the open directions' coordinates among the ones left free
        free_ = np.array([nm not in held and nm not in gauge for nm in names])
        weight = np.abs(extra) * np.linalg.norm(J_points, axis=0)[:, None] * free_[:, None]
        share = weight / np.maximum(weight.max(axis=0, keepdims=True), 1e-300)
        open_names = [nm for nm, row in zip(names, share) if row.max() > 0.2]
    return np.vstack([J_kind, rows]), first + gauge, Limits(gauge, open_names, extra.shape[1], notes)


def check_contacts(robot: Robot, data: Measurements) -> None:
    """Raise :class:`~casadical.errors.CalibrationError` naming an instrument whose contact
    rows cannot fix its unknown geometry, at the start model (in its own base frame)."""
    points = row_poses(robot.replace(base=np.eye(4)), data)[:, :3, 3]
    check_geometry(data.instruments, data.instrument_rows(), points, data.position)


def geometry_note(data: Measurements, robot: Robot, weights: NDArray[np.float64] | None = None) -> str:
    """The instruments' geometry at ``robot``, fitted to the contact rows of ``data`` with
    their ``weights``, in words."""
    frames = row_poses(robot, data)
    return geometry_words(
        contacts_at(data.instruments, data.instrument_rows(), frames, weights, observed=data.position), data.instruments
    )


def _misfit(robot: Robot, data: Measurements) -> float:
    try:
        return float(np.sum(weighted_residuals(robot, data, NoiseModel())[0] ** 2))
    except CalibrationError:
        return np.inf


def camera_start(robot: Robot, data: Measurements, notes: list[str]) -> Robot:
    """The start with its tool (a camera on the flange, or the board on it) from the
    hand-eye equation where that fits the images better than the model's own tool (a tool
    stated by a ruler, tens of degrees off, is beyond where the joint fit converges); said in
    ``notes``."""
    for inst, rows in zip(data.instruments, data.instrument_rows()):
        if inst.kind != "camera" or not rows.size or inst.geometry is not None:
            continue
        sub = data.subset(rows)
        obs = sub.position
        flanges = row_poses(robot.replace(tool=np.eye(4)), sub)
        tools = hand_eye_tools(inst.camera, flanges, obs[:, 2].astype(int), obs[:, :2])
        if not tools:
            continue
        # the closed form's rotation is robust; its translation, from the images' small turns
        # of the wrist and a model tens of mm off, may be worse than the model's own
        starts = []
        for X in tools:
            turned = X.copy()
            turned[:3, 3] = robot.tool[:3, 3]
            starts += [robot.replace(tool=X), robot.replace(tool=turned)]
        candidate = min(starts, key=lambda r: _misfit(r, sub))
        if _misfit(candidate, sub) < _misfit(robot, sub):
            d = candidate.tool[:3, 3] - robot.tool[:3, 3]
            turn = np.degrees(np.linalg.norm(rotvec_from_rotation(robot.tool[:3, :3].T @ candidate.tool[:3, :3])))
            what = "camera" if inst.camera.mount == "hand" else "board"
            notes.append(
                f"the tool (the {what} on the flange) started from the hand-eye equation of the images (Park and "
                f"Martin): {np.linalg.norm(d):.1f} mm and {turn:.1f} deg from the model's, which fitted them worse"
            )
            robot = candidate
        break  # the tool is one: the first camera's
    return robot


def wants_free_start(problem: Problem, result: Result) -> bool:
    """Whether a relation-keeping fit of contacts alone failed, hides directions the start saw,
    or folded the arm (its size beyond :data:`~casadical.analysis.mistakes.SIZE_LIMIT` of the
    start's: every contact one point, which unknown planes and spheres fit at no cost): the
    cases :func:`solved_again_from_free_fit` solves once more."""
    if result.undetermined or result.verdict == "not-converged":
        return True
    return off_size(size_ratio(result.robot, problem.drawing, problem.data))


def solved_again_from_free_fit(
    problem: Problem, first: Result, solve: Callable[[Problem, list[str]], Result]
) -> Result:
    """A relation-keeping fit of contacts alone that failed or reached a geometry hiding
    directions the start saw (the arm folded so that every contact is one point fits every
    unknown plane and sphere, at a cost far below the noise's), solved once more by ``solve``
    (the method, with a note) from the free fit of ``problem`` (which the fold does not draw)
    projected onto its relations; kept where that answer converged and sees every direction."""
    try:
        restart = project_onto_relations(free.solve(problem.replace(relations=())).robot, problem.relations or ())
    except CalibrationError:
        return first
    # the projection moved the held first axes: back in the start's gauge, or every restarted
    # draw is in a gauge of its own (the paper's robot's pivot set by the projection method:
    # the calibrated tool origins 3.4 mm apart across draws, 0.31 mm from the arm's)
    restart = placed_in_gauge(restart, problem.nominal, problem.hold, problem.unknowns)
    what = (
        f"reached a geometry where {', '.join(first.undetermined)} cannot be seen"
        if first.undetermined
        else "did not converge"
        if first.verdict == "not-converged"
        else f"folded the arm ({size_ratio(first.robot, problem.drawing, problem.data):.3g} times the start's size)"
    )
    note = (
        f"the first solve {what} (cost {first.cost_final:.3g}); solved again from the free fit projected onto the "
        "relations"
    )
    second = solve(problem.replace(nominal=restart), [note])
    if wants_free_start(problem, second):
        return first
    return dataclasses.replace(
        second,
        cost_initial=first.cost_initial,
        iterations=first.iterations + second.iterations,
        time_s=first.time_s + second.time_s,
    )


def hidden_by_contacts(result: Result) -> Result:
    """A contacts-only fit that reached a geometry hiding directions the start saw
    (``result.undetermined``): another minimum, which contacts alone cannot tell from the
    arm's (the paper's robot from 264 mm off, held there and refitted as for a target on an
    axis, was given ok at 0.30 mm RMS against a predicted 0.03 mm): not-converged."""
    return dataclasses.replace(
        result,
        verdict="not-converged",
        message=f"not-converged: the fit reached a geometry where {', '.join(result.undetermined)} cannot be seen, "
        "which the start saw: another minimum, or a probe tip on a joint's axis the start puts off it, which contacts "
        "alone cannot tell apart; start from a nearer model (the tip where it is), or add measured poses; "
        + result.message,
    )
