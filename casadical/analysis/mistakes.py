"""Gross mistakes, which a ``model-limited`` verdict must never stamp: residuals beyond what
errors a model lacks produce, and the bookkeeping mistakes behind most of them, each one
checked by refitting the free model with it undone.

Errors a geometric model lacks (joint compliance, gear and encoder errors, thermal drift)
leave real arms a few millimetres at the tool at most: the heavy 165 kg-class arm of
``problems/heavy6_actual.toml``, whose joint 2 deflects 1.5 mrad RMS, leaves 2 mm RMS.
Residuals of centimetres or metres are a mistake in the input: readings in degrees read as
radians, a joint whose reading runs the other way, two joints' columns swapped, targets'
labels swapped in some rows, lengths in another unit. :data:`PLAUSIBLE_MM` is the bound
(:attr:`~casadical.analysis.verdict.VerdictOptions.plausible_mm`); beyond it the verdict is
``poor-fit``, and :func:`diagnose` names the mistake the data point to: the one whose
correction, refitted by the free method (which converges from far starts) on the same
rows, brings the residuals within the bound and :data:`GAIN` times below the fit's. A
candidate is never named from a pattern of the residuals alone.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from casadical.data.frames import registration
from casadical.data.measurements import POSITION_UNITS, Measurements, NoiseModel, row_poses
from casadical.data.metrics import pose_residuals
from casadical.errors import CalibrationError
from casadical.kinematics.lie import invert_transform
from casadical.kinematics.model import Robot
from casadical.kinematics.relations import relation_errors
from casadical.methods import free
from casadical.methods.lm import Options
from casadical.problem import Problem
from casadical.result import Result

PLAUSIBLE_MM = 5.0
"""The largest RMS position error beyond the stated noise (mm; orientation: the same figure
in mrad, an error at a 1 m arm) that errors a model lacks are taken to leave."""

GAIN = 3.0
"""A correction is named when its refit's residuals are this many times smaller (RMS)."""

SIZE_LIMIT = 2.0
"""The largest ratio (either way) of the calibrated robot's size to the nominal's
(:func:`size_ratio`) a calibration may reach: a real arm is its drawing within millimetres,
while positions in another unit make the free method's robot that unit's factor larger or
smaller, fitting them as well (a geometric model fits a scaled robot as well as the robot),
so that only the size shows the mistake."""

MAX_CONFIGURATIONS = 200
"""Configurations the candidate refits use at most (a seeded subset): enough to tell a
mistake of centimetres from one of millimetres, at a bounded cost on any file."""

REFIT = Options(max_iterations=60)
"""The candidates' refits: a wrong candidate need not converge to be refuted."""


AMBIGUOUS = 1.5
"""Other corrections whose refit is within this factor of the best one's are named beside
it: the data cannot tell them apart."""


def excess(dp_mm: NDArray[np.float64], dr_rad: NDArray[np.float64], noise: NoiseModel) -> tuple[float, float]:
    """The RMS position error (mm) and orientation error (mrad) beyond what the stated
    noise explains, from per-pose residual norms (orientation NaN where not measured)."""
    sp, so = noise.position_mm, noise.orientation_rad
    p = float(np.sqrt(max(np.mean(dp_mm**2) - 3 * sp**2, 0.0))) if dp_mm.size else 0.0
    o = dr_rad[np.isfinite(dr_rad)]
    r = float(np.sqrt(max(np.mean(o**2) - 3 * so**2, 0.0))) * 1e3 if o.size else 0.0
    return p, r


def size_ratio(robot: Robot, nominal: Robot, data: Measurements, points: MeasuredPoints | None = None) -> float:
    """The RMS distance of ``robot``'s measured points (tool origin or targets) from their
    centroid at the data's configurations, over the same for ``nominal`` (``points``:
    both models' points at the rows, where known)."""

    def spread(x: NDArray[np.float64]) -> float:
        return float(np.sqrt(np.mean(np.sum((x - x.mean(axis=0)) ** 2, axis=1))))

    x, x0 = points or measured_points(robot, nominal, data)
    ref = spread(x0)
    return spread(x) / ref if ref > 0 else 1.0


MeasuredPoints = tuple[NDArray[np.float64], NDArray[np.float64]]
"""A fitted model's measured points at the data's rows and its drawing's, (N, 3) each."""


def measured_points(
    robot: Robot, drawing: Robot, data: Measurements, tool_poses: NDArray[np.float64] | None = None
) -> MeasuredPoints:
    """``robot``'s and ``drawing``'s measured points (the tool origin, or each row's
    target) at the data's rows: what :func:`size_ratio` and :func:`turned_axes` compare
    (``tool_poses``: ``robot``'s tool poses there, where known)."""
    return row_poses(robot, data, tool_poses)[:, :3, 3], row_poses(drawing, data)[:, :3, 3]


TURN_LIMIT = np.pi / 2
"""The largest angle (rad) between a calibrated joint axis and the drawing's a calibration
may reach: a real axis is its drawing's within milliradians, while a joint whose reading
runs the other way is fitted exactly by its axis reversed, and positions mirrored (one
coordinate's sign flipped: a left-handed frame) by a mirrored robot, its axes reversed
(the crawl case mirrored: ``unvalidated`` at 2.3 mm RMS, axes 2 to 5 reversed), so that
only the directions show the mistake."""


def turned_axes(
    robot: Robot, drawing: Robot, data: Measurements, points: MeasuredPoints | None = None
) -> dict[int, float]:
    """The joints (0-based) whose axis in ``robot`` is turned more than :data:`TURN_LIMIT`
    from ``drawing``'s, with the angle (rad), once ``robot`` is turned as a whole onto the
    drawing (the rotation that best maps its measured points at the data's configurations
    onto the drawing's: a measurement frame the fit absorbed, unregistered, turns every
    axis alike). None where the drawing breaks one of its own relations by more than a
    tenth of a radian: a start made far on purpose says nothing of the robot's directions.
    ``points``: both models' measured points at the rows, where known (:func:`measured_points`)."""
    # a dozen rows spread over the file fix the rotation (a whole file's kinematics twice
    # was 3 % of a fig4 trial, where the points are not known already)
    some = np.unique(np.linspace(0, data.n_poses - 1, min(data.n_poses, 12)).astype(int))
    if points is None:
        x, x0 = measured_points(robot, drawing, data.subset(some))
    else:
        x, x0 = points[0][some], points[1][some]
    U, sv, Vt = np.linalg.svd((x0 - x0.mean(axis=0)).T @ (x - x.mean(axis=0)))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt  # a rotation: a mirror is not undone
    if not sv[1] > 1e-9 * sv[0]:  # points on a line leave the turn about it open: none taken
        R = np.eye(3)
    out: dict[int, float] = {}
    for i, (j, j0) in enumerate(zip(robot.joints, drawing.joints)):
        u, u0 = R @ j.direction, j0.direction
        cos = float(u @ u0) / max(float(np.linalg.norm(u) * np.linalg.norm(u0)), 1e-300)
        angle = float(np.arccos(np.clip(cos, -1.0, 1.0)))
        if angle > TURN_LIMIT:
            out[i] = angle
    if out and any(e.angle_rad > 0.1 for e in relation_errors(drawing)):
        return {}
    return out


def off_size(ratio: float) -> bool:
    """A size ratio beyond :data:`SIZE_LIMIT` either way."""
    return not (1 / SIZE_LIMIT <= ratio <= SIZE_LIMIT)


@dataclass(frozen=True)
class Mistake:
    """A bookkeeping mistake the data point to.

    Attributes
    ----------
    name : str
        What is wrong, in words.
    remedy : str
        What to do about it.
    rms_mm : float
        The position residuals' RMS of the free refit with it undone.
    before_mm : float
        The same for the refit of the data as given.
    rows : tuple of int
        The rows it concerns (0-based), where it is not every row.
    """

    name: str
    remedy: str
    rms_mm: float
    before_mm: float
    rows: tuple[int, ...] = ()

    def line(self) -> str:
        rows = ""
        if self.rows:
            shown = ", ".join(map(str, self.rows[:12])) + (" ..." if len(self.rows) > 12 else "")
            rows = f" (rows {shown})"
        return (
            f"{self.name}{rows}: with that undone the free fit's residuals are {self.rms_mm:.3g} mm RMS instead of "
            f"{self.before_mm:.3g} mm; {self.remedy}"
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "remedy": self.remedy,
            "rms_mm": self.rms_mm,
            "before_mm": self.before_mm,
            "rows": list(self.rows),
        }


def _reframed(robot: Robot, data: Measurements) -> Measurements:
    """``data`` moved into the frame that registers ``robot`` to them: a correction changes
    where the data put the robot's base, and the free method starts near it then."""
    try:
        return data.with_frame(invert_transform(registration(robot, data)))
    except CalibrationError:  # degenerate points (a robot that never moves): as they are
        return data


def _candidates(robot: Robot, data: Measurements) -> Iterator[tuple[str, str, Measurements, float]]:
    """(name, remedy, corrected data, the corrected positions' unit in the given one) of
    every bookkeeping mistake tested but target labels (:func:`_relabelled`, which needs a
    fit)."""
    rot = np.array([j.rotational for j in robot.joints])
    if rot.any():
        for factor, read, unit in ((np.pi / 180, "degrees", "deg"), (180 / np.pi, "radians", "rad")):
            motor = data.motor.copy()
            motor[:, rot] *= factor
            yield (
                f"the joint readings are in {read}, read as {'radians' if unit == 'deg' else 'degrees'}",
                f"state their unit (--joint-unit {unit})",
                dataclasses.replace(data, motor=motor),
                1.0,
            )
    for j in range(robot.n):
        if np.ptp(data.motor[:, j]) == 0:
            continue
        motor = data.motor.copy()
        motor[:, j] *= -1
        yield (
            f"joint {j + 1}'s reading runs the other way from its axis in the model",
            f"negate joint {j + 1}'s axis in the model file (or its column)",
            dataclasses.replace(data, motor=motor),
            1.0,
        )
    for i, j in itertools.combinations(range(robot.n), 2):
        if robot.joints[i].rotational != robot.joints[j].rotational:
            continue
        motor = data.motor.copy()
        motor[:, [i, j]] = motor[:, [j, i]]
        yield (
            f"the columns of joints {i + 1} and {j + 1} are swapped",
            f"swap columns q{i + 1} and q{j + 1} of the measurement file",
            dataclasses.replace(data, motor=motor),
            1.0,
        )
    # a left-handed frame: one coordinate flipped (any mirror is one and a rotation, which
    # the registration takes); a mirrored robot fits the file as given only locally
    yield (
        "the measured positions are mirrored (a left-handed frame: one coordinate's sign flipped)",
        "flip the sign of one coordinate of the measured positions (the tracker's frame is left-handed)",
        dataclasses.replace(data, position=data.position * np.array([1.0, 1.0, -1.0])),
        1.0,
    )
    # the positions' unit mistaken: every other unit the reader knows, named against the
    # one the positions were read in
    read, read_name = POSITION_UNITS[data.position_unit]
    lengths = ~data.camera_rows()  # a camera row's cells are a pixel and a board point
    for code, (per_unit, name) in POSITION_UNITS.items():
        if code == data.position_unit:
            continue
        factor = per_unit / read
        position = data.position.copy()
        position[lengths] *= factor
        yield (
            f"the measured positions are in {name}, read as {read_name}",
            f"state their unit (--position-unit {code})",
            dataclasses.replace(data, position=position, position_unit=code),
            factor,
        )


def _relabelled(robot: Robot, data: Measurements) -> NDArray[np.int_] | None:
    """Each row's target, assigned per configuration to the targets ``robot`` puts nearest
    the rows' measured points (one row a target); None without two targets a pose."""
    if not data.uses_targets or len(data.target_names) < 2:
        return None
    groups = data.pose_groups()
    k = len(data.target_names)
    predicted = np.stack(
        [row_poses(robot, dataclasses.replace(data, target=np.full(data.n_poses, t)))[:, :3, 3] for t in range(k)],
        axis=1,
    )  # (N, k, 3)
    order = np.argsort(groups, kind="stable")
    bounds = np.flatnonzero(np.diff(groups[order])) + 1
    target = data.target.copy()
    for rows in np.split(order, bounds):
        if rows.size < 2:
            continue
        labels = data.target[rows]
        if np.unique(labels).size != rows.size:
            continue  # repeats within a configuration: no assignment to make
        cost = np.sum((data.position[rows, None, :] - predicted[rows][:, labels, :]) ** 2, axis=2)
        _, col = linear_sum_assignment(cost)
        target[rows] = labels[col]
    return target


def _rms(robot: Robot, data: Measurements) -> float:
    dp, _ = pose_residuals(robot, data)
    return float(np.sqrt(np.mean(dp**2)))


def _subset(data: Measurements, seed: int = 0) -> NDArray[np.int_]:
    """The rows of at most :data:`MAX_CONFIGURATIONS` configurations (seeded)."""
    groups = data.pose_groups()
    G = int(groups.max()) + 1
    if G <= MAX_CONFIGURATIONS:
        return np.arange(data.n_poses)
    keep = np.random.default_rng(seed).choice(G, MAX_CONFIGURATIONS, replace=False)
    return np.flatnonzero(np.isin(groups, keep))


def bookkeeping_mistakes(problem: Problem, fitted: Robot, plausible_mm: float = PLAUSIBLE_MM) -> list[Mistake]:
    """The mistakes (module docstring) whose correction brings the free fit of
    ``problem``'s data within ``plausible_mm`` and :data:`GAIN` times below the free fit
    of the data as given; best first. ``fitted``: the calibration's model, from which
    target labels are reassigned."""
    rows = _subset(problem.data)
    data = problem.data.subset(rows)
    base = problem.replace(data=data, relations=(), weights=None, repeats=None)
    start = problem.nominal

    def refit(corrected: Measurements) -> tuple[float, Robot, Measurements]:
        moved = _reframed(start, corrected)
        try:
            robot = free.solve(base.replace(data=moved), REFIT).robot
        except (CalibrationError, np.linalg.LinAlgError, FloatingPointError):
            return float("inf"), start, moved
        return _rms(robot, moved), robot, moved

    before = refit(data)[0]
    rms_given = min(before, _rms(fitted, data))
    sized = off_size(size_ratio(fitted, start, data))
    found: list[Mistake] = []

    def judge(name: str, remedy: str, rms: float, which: tuple[int, ...] = ()) -> None:
        within = excess(np.full(1, rms), np.full(1, np.nan), problem.noise)[0] <= plausible_mm
        if within and rms * GAIN <= rms_given:
            found.append(Mistake(name, remedy, rms, rms_given, which))

    with np.errstate(all="ignore"):
        for name, remedy, corrected, unit in _candidates(start, data):
            rms, robot, moved = refit(corrected)
            if unit == 1.0:
                # a correction whose refit reverses axes is none (a mirror with joint 2
                # negated fitted within the bound, the UR5's axes 2 to 5 reversed)
                if not turned_axes(robot, start, moved):
                    judge(name, remedy, rms)
            elif sized and not off_size(size_ratio(robot, start, moved)):
                # a scaled robot fits scaled positions as well: the unit shows in the size only
                within = excess(np.full(1, rms), np.full(1, np.nan), problem.noise)[0] <= plausible_mm
                if within:
                    found.append(Mistake(name, remedy, rms, rms_given))
        target, robot, moved, rms = data.target, fitted, data, float("inf")
        for _ in range(3):  # reassign, refit, until the labels settle
            new = _relabelled(robot, dataclasses.replace(moved, target=target))
            if new is None or np.array_equal(new, target):
                break
            target = new
            rms, robot, moved = refit(dataclasses.replace(data, target=target))
        changed = np.flatnonzero(target != data.target)
        if changed.size and np.isfinite(rms):
            names = data.target_names
            swaps = zip(data.target[changed], target[changed])
            pairs = sorted({"/".join(sorted((names[a], names[b]))) for a, b in swaps})
            judge(
                f"the target labels {', '.join(pairs)} are swapped in {changed.size} rows",
                "correct the target column of those rows",
                rms,
                which=tuple(int(r) for r in rows[changed]),
            )
    return sorted(found, key=lambda m: m.rms_mm)


def diagnose(result: Result, problem: Problem, plausible_mm: float = PLAUSIBLE_MM) -> Result:
    """``result`` (a fit beyond :data:`PLAUSIBLE_MM`) with the bookkeeping mistakes the data
    point to named in its message and listed in ``mistakes``."""
    data = problem.data
    if data.contacts_only:
        # contacts are fitted to their noise by degenerate robots whatever the mistake (one
        # with joints 1 and 6 swapped fitted readings in degrees to 1e-11 mm): no mistake named
        text = (
            "; contacts alone cannot tell a bookkeeping mistake apart (a degenerate robot fits them whatever the "
            "mistake): check the readings' unit (--joint-unit) and the joint columns' order"
        )
        head, sep, tail = result.message.partition("; solver: ")
        return dataclasses.replace(result, message=head + text + sep + tail)
    found = bookkeeping_mistakes(problem, result.robot, plausible_mm)
    if found:
        text = "; the data point to a mistake: " + found[0].line()
        alike = [m.name for m in found[1:4] if m.rms_mm <= AMBIGUOUS * found[0].rms_mm]
        if alike:
            text += f" (or, which these data cannot tell apart: {'; '.join(alike)})"
    else:
        text = (
            "; none of the bookkeeping mistakes tested (readings in degrees or radians, a joint reading the other "
            "way, two joints' columns swapped, target labels swapped, positions mirrored or in another unit) "
            "explains it on its own: check that the model file is this robot's, and the start (a local minimum)"
        )
    head, sep, tail = result.message.partition("; solver: ")
    verdict = result.verdict
    if found and verdict != "poor-fit":  # an optimum of mistaken data is no calibration either
        # implausible by its residuals, or (residuals small: contacts a collapsed robot fits) by its size
        why = (
            f"the residuals are {result.rms_position_mm:.3g} mm RMS, more than errors a model lacks leave (limit "
            f"{plausible_mm:g} mm RMS beyond the noise)"
            if result.rms_position_mm > plausible_mm
            else "the calibrated robot's size is off the nominal's by more than a factor 2"
        )
        verdict, head = "poor-fit", f"poor-fit: {why}, a mistake in the input ({head})"
    return dataclasses.replace(result, verdict=verdict, mistakes=found, message=head + text + sep + tail)


def too_many_set_aside(
    result: Result, down: int, rows: int, limit: float, plausible_mm: float, noise: NoiseModel
) -> Result:
    """A robust fit that fits only part of the data is no fit of the data, whatever its
    own verdict (a loss that sets every row aside leaves no fit test); where all its rows
    together are beyond the plausibility bound, the front end then looks for the mistake.
    ``down`` of ``rows`` rows were set aside; ``limit``: the largest share that may be
    (:attr:`~casadical.analysis.verdict.VerdictOptions.max_set_aside`)."""
    if result.verdict in ("unidentifiable", "not-converged") or down <= max(1, limit * rows):
        return result
    if result.verdict == "poor-fit":  # wrong already: the rows set aside are said beside why
        head, sep, tail = result.message.partition("; solver: ")
        said = f"{head}; the robust loss set aside {down} of {rows} rows"
        return dataclasses.replace(result, message=said + sep + tail)
    text = (
        f"poor-fit: the robust loss set aside {down} of {rows} rows (more than {limit:.0%}); a blunder is "
        "a few rows, this many is a model the data do not fit: compliance, a wrong relation, a wrong target, "
        "or readings in the wrong unit"
    )
    implausible = max(excess(result.residual_position_mm, result.residual_orientation_rad, noise)) > plausible_mm
    return dataclasses.replace(
        result,
        verdict="poor-fit",
        message=f"{text}; the fit of the rows it kept: {result.message}",
        implausible=result.implausible or implausible,
    )
