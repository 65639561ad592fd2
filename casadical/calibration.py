"""The calibration front end: validate every argument up front, register the frame,
prepare the relations and the start, build the :class:`~casadical.problem.Problem` once,
ask the data what they determine, dispatch to the method's record, reweigh for a robust
loss, and return a :class:`~casadical.result.Result` with its verdict."""

from __future__ import annotations

import dataclasses
import logging
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.special import chdtrc

from casadical.analysis.assess import assess, refused
from casadical.analysis.compliance import fit_with_compliance
from casadical.analysis.contacts import (
    camera_start,
    check_contacts,
    geometry_note,
    hidden_by_contacts,
    solved_again_from_free_fit,
    wants_free_start,
)
from casadical.analysis.fitstats import projected_promise
from casadical.analysis.gate import Gate, LooseAxisWatch, gate, held_loose_axes, held_unseen
from casadical.analysis.mistakes import diagnose, too_many_set_aside
from casadical.analysis.robust import DOWNWEIGHTED, Loss
from casadical.analysis.validation import held_out_test
from casadical.analysis.verdict import VerdictOptions, judge_prediction
from casadical.coordinates import kernels
from casadical.coordinates.jacobian import forget_last_block
from casadical.coordinates.modelset import prepared_relations
from casadical.data.frames import in_base_frame, registration
from casadical.data.instruments import contacts_note
from casadical.data.measurements import REPEAT_TOLERANCE, Measurements, NoiseModel, readings_warnings, repeat_groups
from casadical.data.metrics import residual_unit
from casadical.data.repeatability import COPY_SPREAD, robust_spread
from casadical.errors import CalibrationError
from casadical.kinematics.lie import invert_transform, rotvec_from_rotation
from casadical.kinematics.model import Relation, Robot
from casadical.kinematics.relations import validate_relations
from casadical.memo import digests_held
from casadical.methods import Method, free
from casadical.methods import method as method_record
from casadical.methods.lm import Options
from casadical.problem import LARGE_POSES, Problem, Repeats, cost, weighted_residuals
from casadical.result import Result, Solution
from casadical.threads import single_blas_thread
from casadical.unknowns import Unknowns

LOG = logging.getLogger("casadical")


def calibrate(
    model: Robot,
    measurements: Measurements,
    method: str = "free",
    *,
    noise: NoiseModel | None = None,
    unknowns: Unknowns | None = None,
    relations: tuple[Relation, ...] | None = None,
    options: Any = None,
    verdict: VerdictOptions | None = None,
    reference: Result | None = None,
    register: bool = False,
    loss: str | Loss = "linear",
    validation: Measurements | None = None,
    validation_register: bool = False,
) -> Result:
    """Calibrate ``model`` against ``measurements``, and say whether to trust the answer.

    Parameters
    ----------
    model : Robot
        The nominal model to start from; its declared relations are the ones the
        constrained, projection and explicit methods keep (unless ``relations`` is given).
        A start that breaks them is projected onto them first (the message says so).
    measurements : Measurements
    method : {"free", "constrained", "projection", "explicit"}
        A name of :data:`casadical.methods.REGISTRY`.
    noise : NoiseModel, optional
        Standard deviations that weigh the residuals (default 0.02 mm, 0.0002 rad); the
        fit test compares the residuals with them.
    unknowns : Unknowns, optional
        What to calibrate beside the axes, the tool and the targets: reduction ratios,
        transmission couplings (a decomposed screw's pitch, eq. 44-46), screw pitches,
        joint offsets (free method). The method must be able to (its record says).
    relations : tuple of Relation, optional
        Override the relations to keep; ``()`` keeps only the per-joint constraints.
        Relations implied by the others are dropped (the notes say which).
    options : method options, optional
        The method's own options class (:attr:`casadical.methods.Method.options`).
    verdict : VerdictOptions, optional
        Thresholds of the verdict.
    reference : Result, optional
        The free method's result on the same data and noise (a study has it already): the
        relation test uses it instead of fitting the free model again. It is checked to be
        a free fit of these data.
    register : bool
        First register the measurement frame to the model (closed form, see
        :mod:`casadical.data.frames`) and return the calibrated model in that base frame,
        with the registration in ``robot.base``. Off by default: the measurements are
        taken to be in the model's own ``base`` frame (as simulated data are); the command
        line registers unless ``--no-register``.
    loss : str or Loss
        Robust loss (scipy.optimize.least_squares' names; a name takes the default scale,
        3 sigma), by iteratively reweighted least squares around the method;
        ``result.downweighted`` lists the rows it down-weights.
    validation : Measurements, optional
        Held-out measurements, in the frame of ``measurements``: the result's
        ``prediction_test`` compares them with what the calibrated model and its
        covariance predict, and an ``ok`` model that fails it is ``poor-fit``.
    validation_register : bool
        The held-out measurements are another session's (the instrument moved): their
        frame is registered on its own to the calibrated model, and the prediction test
        counts the six degrees of freedom of that frame out.

    Returns
    -------
    Result
        Always returned, also when the data cannot support the calibration: check
        ``result.verdict`` (``"ok"`` only when every test passed). For verdict
        ``"unidentifiable"`` the model is the start model, unchanged, and
        ``result.unidentified`` names what the data do not determine.

    Raises
    ------
    CalibrationError
        For bad input, before any work: an unknown method, options of another method, an
        unknown the method cannot calibrate, data that do not fit the model, relations
        that contradict each other, a method that cannot keep the relations.
    """
    unknowns = Unknowns() if unknowns is None else unknowns
    if not isinstance(unknowns, Unknowns):
        raise CalibrationError(f"unknowns: expected Unknowns, got {type(unknowns).__name__}")
    kw = dict(
        noise=noise,
        relations=relations,
        options=options,
        verdict=verdict,
        register=register,
        loss=loss,
        validation_register=validation_register,
    )
    # a calibration's problems are its own: their digests are kept for its memos
    try:
        with digests_held():
            if not unknowns.compliance:
                return _calibrate(model, measurements, method, unknowns, reference, validation, **kw)
            method_record(method).check(unknowns, options)
            _check_inputs(model, measurements, validation, validation_register)

            def fit(m: Robot, u: Unknowns, ref: Result | None) -> Result:
                return _calibrate(m, measurements, method, u, ref, validation, **kw)

            alpha = (verdict or VerdictOptions()).alpha
            return fit_with_compliance(model, measurements, unknowns, reference, fit, alpha)
    finally:
        forget_last_block()  # the solver's last block served the tests; not held beyond the call


def _calibrate(
    model: Robot,
    measurements: Measurements,
    method: str,
    unknowns: Unknowns,
    reference: Result | None,
    validation: Measurements | None,
    *,
    noise: NoiseModel | None,
    relations: tuple[Relation, ...] | None,
    options: Any,
    verdict: VerdictOptions | None,
    register: bool,
    loss: str | Loss,
    validation_register: bool,
) -> Result:
    record = method_record(method)
    record.check(unknowns, options, measurements.contacts)
    _check_inputs(model, measurements, validation, validation_register)
    loss = Loss.of(loss)
    rels = _relations(model, relations)
    if record.needs_relations and not rels:
        raise CalibrationError(f"method {record.name}: the model declares no relations to keep (use method='free')")
    vopts = verdict or VerdictOptions()
    # contacts carry their own geometry: the measurement frame is registered on the
    # measured poses, and without any the model's own base frame is the instruments'
    register = register and not measurements.contacts_only
    with single_blas_thread():
        framed = in_base_frame(model, measurements, register)
        noise = (noise or NoiseModel()).rotated(framed.base[:3, :3].T)  # per-axis noise follows the data
        held_out = None if validation is None or validation_register else framed.held_out(validation)
        if isinstance(reference, Result):
            reference = dataclasses.replace(reference, robot=reference.robot.replace(base=np.eye(4)))
        keeps = record.keeps_relations and bool(rels)
        start, notes = framed.robot, []
        if measurements.contacts and not any(nm.startswith("tool.") for nm in unknowns.hold):
            start = camera_start(start, framed.data, notes)
        if keeps:
            start, rels, said = prepared_relations(start, rels)
            notes += said
        problem = Problem(
            nominal=start,
            given=framed.robot,
            data=framed.data,
            noise=noise,
            unknowns=unknowns.holding(framed.held),
            relations=rels,
            repeats=_repeats(start, framed.data),
        )
        _warn_outside_ranges(problem)
        kernels.wanted(start)
        g = gate(problem, keeps, vopts.reference_poses, vopts.min_redundancy)
        if g.unidentified or g.too_few:
            result = refused(problem, record.name, g, keeps, notes)
        else:
            problem = problem.replace(unknowns=problem.unknowns.holding(g.hold))
            contacts_only = problem.data.contacts_only

            def again(p: Problem, gate_: Gate, first: Result | Solution) -> Result:
                second = _solve(p.replace(nominal=first.robot), record, options, vopts, gate_, keeps, notes)
                return dataclasses.replace(
                    second,
                    cost_initial=first.cost_initial,
                    iterations=first.iterations + second.iterations,
                    time_s=first.time_s + second.time_s,
                )

            # a fit that may hold axes is watched: a walk along a loose axis' valley stops
            # where the axis is found, to hold it there (kept where the held fit is worth
            # writing; a wrong fit's mistake is said, not mended: it goes on unheld)
            may_hold = record.holds_axes and not keeps and not contacts_only

            def worth(r: Result) -> bool:  # a model worth writing
                return r.usable or r.verdict == "imprecise"

            first, watch, result = None, LooseAxisWatch(problem), None
            if may_hold and record.watched:
                first = _run(problem, record, dataclasses.replace(options or Options(), stop_when=watch))
            if first is not None and first.status == "stopped" and watch.found:
                p, h, restart = held_loose_axes(problem, g, watch.found, first.robot)
                result = again(p, h, dataclasses.replace(first, robot=restart))
                if worth(result):
                    problem, g = p, h
                else:
                    tried = dataclasses.replace(first, iterations=result.iterations, time_s=result.time_s)
                    result = again(problem, g, tried)
            if result is None:
                ref = _free_reference(problem, reference)
                result = _solve(problem, record, options, vopts, g, keeps, notes, ref, first)

            if contacts_only and keeps and wants_free_start(problem, result):

                def solve(p: Problem, said: list[str]) -> Result:
                    return _solve(p, record, options, vopts, g, True, notes + said)

                result = solved_again_from_free_fit(problem, result, solve)
            if result.undetermined and contacts_only:
                result = hidden_by_contacts(result)
            elif result.undetermined:
                problem, g = held_unseen(problem, g, result.undetermined)
                result = again(problem, g, result)
            # a model worth writing whose free axes are loose (the relations of a kept set
            # would break if one turned alone; a wrong fit's mistake is said, not mended)
            if result.loose_axes and may_hold and worth(result):
                problem, g, restart = held_loose_axes(problem, g, result.loose_axes, result.robot)
                result = again(problem, g, dataclasses.replace(result, robot=restart))
            if problem.repeats is not None:
                problem, g = _weigh_repeats(problem, g, result.robot)
                result = again(problem, g, result)
        front: list[str] = []
        if register:
            front.append(_registration_note(framed.base))
        if measurements.contacts:
            front.append(contacts_note(framed.data.instruments, framed.data.instrument_rows()))
        if framed.held:
            front.append(
                "the tool frame is held at its start value: beside the targets' offsets it is not identifiable, "
                "and the offsets carry its error"
            )
        carried = framed.carried(validation) if validation is not None else ()
        if carried:
            front.append(
                f"test points {', '.join(carried)}, given by their home position, are carried with the calibrated "
                "targets' rigid home correction; their held-out rows are validated but left out of the prediction "
                "test (no calibrated offset to predict)"
            )
        downweighted: list[int] = []
        if loss.robust and result.verdict != "unidentifiable":

            def run(start: Robot, weights: np.ndarray) -> Result:
                return _solve(problem.replace(nominal=start, weights=weights), record, options, vopts, g, keeps, notes)

            result, downweighted, rounds = _reweighted(result, problem, run, loss)
            front.append(
                f"robust loss {loss.name} (scale {loss.scale:g} sigma) by {rounds} reweighting rounds; "
                + (f"rows {', '.join(map(str, downweighted))} down-weighted" if downweighted else "none down-weighted")
            )
            down, rows = len(downweighted), framed.data.n_poses
            result = too_many_set_aside(result, down, rows, vopts.max_set_aside, vopts.plausible_mm, problem.noise)
        if result.implausible:  # residuals no unmodelled effect leaves: look for the mistake
            result = diagnose(result, problem, vopts.plausible_mm)
        session = framed.held_out(validation) if validation is not None and validation_register else None
        if session is not None and session.n_poses and result.verdict != "unidentifiable":
            # another session: its own frame, registered to the calibrated model
            T = registration(result.robot, session)
            held_out = session.with_frame(invert_transform(T))
            front.append(
                "the held-out measurements were registered on their own (another session): the prediction test "
                "leaves their frame's 6 degrees of freedom out"
            )
        if held_out is not None and held_out.n_poses and result.verdict != "unidentifiable":
            test, held_notes = held_out_test(
                result, framed.data, held_out, noise, loss=loss, frame_dof=6 if validation_register else 0
            )
            front += held_notes
            result = judge_prediction(result, test, vopts)
        if measurements.contacts and result.verdict != "unidentifiable":
            front += [n for n in [geometry_note(framed.data, result.robot, problem.cost_weights)] if n]
        # where the model holds: the readings its data covered
        region = np.array([measurements.motor.min(axis=0), measurements.motor.max(axis=0)])
        return dataclasses.replace(
            result,
            robot=framed.calibrated(result.robot).replace(region=region),
            notes=front + list(result.notes),
            downweighted=downweighted,
            loss=loss.name,
            residual_unit=residual_unit(measurements),
        )


def _repeats(robot: Robot, data: Measurements) -> Repeats | None:
    """The repeated configurations of the data, or None where every row is one of its own."""
    group = repeat_groups(robot, data)
    count = np.bincount(group)
    return Repeats(group, count) if count.size < data.n_poses else None


def _weigh_repeats(problem: Problem, g: Gate, robot: Robot) -> tuple[Problem, Gate]:
    """The repeats' spread about their configurations' means, from the residuals of a fit
    (in units of the stated noise: the repeatability), and the problem that counts each
    configuration with its mean's variance."""
    rep = problem.repeats
    assert rep is not None
    rows, _ = weighted_residuals(robot, problem.data, problem.noise)
    dev = rows - rep.means(rows)[rep.group]
    components = problem.data.components
    # per configuration: its sum of squares on (R - 1) of its rows' components; the spread
    # pooled without the configurations that stand out (blunders: named, not pooled)
    ss = np.bincount(rep.group, np.sum(dev * dev, axis=1), rep.configurations)
    comp = np.bincount(rep.group, components, rep.configurations)
    per = comp / np.maximum(rep.count, 1)
    gdof = np.where(rep.count > 1, comp - per, 0.0)
    s2, bad = robust_spread(ss, gdof)
    dof = float(gdof[~bad].sum())
    if dof <= 0:
        s2 = 1.0
    p_more = float(chdtrc(dof, s2 * dof)) if dof > 0 else 1.0
    excess = p_more < 0.01
    n, G = problem.data.n_poses, rep.configurations
    note = (
        f"{n - G} of the {n} rows repeat a configuration (the same target at joint values within "
        f"{REPEAT_TOLERANCE[0]:g} rad, {REPEAT_TOLERANCE[1]:g} mm): counted as {G} configurations, each by its mean; "
        + (
            f"the repeats spread {np.sqrt(s2):.3g} times the stated noise about their means"
            if np.sqrt(s2) > 2 * COPY_SPREAD
            else "the repeats are copies of one another (they spread by rounding alone): rows entered more than once, "
            "not the robot measured again"
        )
        + (
            f", significantly more than it (p = {p_more:.2g}): the robot's repeatability or a misread (a target "
            "column left out), not the instrument, limits a measurement; the fit test counts every row at the "
            "stated noise"
            if excess
            else " (what of the stated noise the repeats share counts once)"
        )
        + (
            f"; configurations {', '.join(str(int(g)) for g in np.flatnonzero(bad)[:8])} (rows "
            f"{', '.join(str(int(i)) for i in np.flatnonzero(bad[rep.group])[:12])}) spread far beyond the others' "
            "and are left out of it: blunders"
            if bad.any()
            else ""
        )
    )
    return problem.replace(repeats=dataclasses.replace(rep, spread=s2, excess=excess)), dataclasses.replace(
        g, notes=list(g.notes) + [note]
    )


def _check_inputs(
    model: Robot, measurements: Measurements, validation: Measurements | None, registered: bool = False
) -> None:
    if not isinstance(model, Robot):
        raise CalibrationError(f"model: expected a Robot, got {type(model).__name__}")
    if not isinstance(measurements, Measurements):
        raise CalibrationError(f"measurements: expected Measurements, got {type(measurements).__name__}")
    if measurements.n_poses < 1:
        raise CalibrationError("measurements: no poses")
    if measurements.n_joints != model.n:
        raise CalibrationError(
            f"measurements: {measurements.n_joints} joint readings per pose, the model has {model.n} joints"
        )
    for label, given in (("measurements", measurements), ("validation", validation)):
        if given is None:
            continue
        if not isinstance(given, Measurements) or given.n_poses < 1:
            raise CalibrationError(f"{label}: expected Measurements with at least one pose")
        for name in ("motor", "position", "rotation"):
            if not np.all(np.isfinite(getattr(given, name))):
                raise CalibrationError(f"{label}.{name}: contains NaN or inf")
    if measurements.contacts:
        check_contacts(model, measurements)
    if validation is not None and validation.contacts:
        raise CalibrationError("validation: contact rows cannot be held out yet; validate on measured poses")
    if validation is not None and registered and np.unique(validation.pose_groups()).size < 3:
        raise CalibrationError(
            "validation_register: the held-out data have fewer than 3 poses: their own registration (6 directions) "
            "would absorb them whole and any model would look exact; give at least 3 poses, better many"
        )


def _relations(model: Robot, relations: tuple[Relation, ...] | None) -> tuple[Relation, ...]:
    """The relations to keep (the model's unless given), checked against the model."""
    rels = tuple(model.relations if relations is None else relations)
    for k, rel in enumerate(rels):
        if not isinstance(rel, Relation):
            raise CalibrationError(f"relations[{k}]: expected a Relation, got {type(rel).__name__}")
    validate_relations(model.replace(relations=rels))
    return rels


def _warn_outside_ranges(problem: Problem) -> None:
    for message in readings_warnings(problem.nominal, problem.data):
        warnings.warn(message, stacklevel=4)


def _free_reference(problem: Problem, reference: Result | None) -> Solution | None:
    if reference is None:
        return None
    if not isinstance(reference, Result) or reference.method != "free" or reference.robot.n != problem.nominal.n:
        raise CalibrationError("reference: expected the free method's Result on the same data")
    if reference.unknowns.flags != problem.unknowns.flags:
        raise CalibrationError(
            f"reference: it solved for {', '.join(reference.unknowns.flags) or 'the geometry only'}, this calibration "
            f"for {', '.join(problem.unknowns.flags) or 'the geometry only'}"
        )
    if reference.verdict in ("unidentifiable", "not-converged"):
        return None
    c = cost(reference.robot, problem)
    if abs(c - reference.cost_final) > 1e-9 * max(c, 1.0):
        raise CalibrationError("reference: its cost on these data differs from its own; it is a fit of other data")
    return Solution(
        method="free",
        robot=reference.robot,
        solver_converged=True,
        status=reference.status,
        message=reference.message,
        iterations=reference.iterations,
        cost_initial=reference.cost_initial,
        cost_final=reference.cost_final,
        time_s=reference.time_s,
    )


def _run(problem: Problem, record: Method, options: Any) -> Solution:
    """The method's solution (long work says what it is doing)."""
    if problem.data.n_poses >= LARGE_POSES:
        LOG.info("solving %d poses by the %s method", problem.data.n_poses, record.name)
    return record(problem, options)


def _solve(
    problem: Problem,
    record: Method,
    options: Any,
    vopts: VerdictOptions,
    g: Gate,
    keeps: bool,
    notes: list[str],
    reference: Solution | None = None,
    solution: Solution | None = None,
) -> Result:
    """Solve by the method (or take its ``solution``), judge the answer and, where a
    relation-keeping fit fails from a local minimum, restart it once."""

    def run(p: Problem) -> Solution:
        return _run(p, record, options)

    solution = run(problem) if solution is None else solution
    if not keeps:
        return assess(problem, solution, g, keeps, notes, vopts)
    free_fit = reference or free.solve(problem.replace(nominal=solution.robot, relations=()))
    result = assess(problem, solution, g, keeps, notes, vopts, free_fit)
    # a solver that ran out of iterations is not re-run, nor a fit the data determine too poorly
    if result.verdict in ("ok", "not-converged", "imprecise"):
        return result
    # a relation-keeping fit that fails may sit in a local minimum that the free method
    # (which converges from far starts) escapes: where the free fit projected onto the
    # relations promises a clearly lower cost, start once more from there and keep the
    # better of the two
    best_free = free_fit
    if result.fit is None or free_fit.cost_final > 0.5 * result.fit.dof * vopts.fit_threshold**2:
        free_start = free.solve(problem.replace(relations=()))
        best_free = min((free_fit, free_start), key=lambda s: s.cost_final)
    try:
        restart, promise = projected_promise(problem, best_free.robot)
    except CalibrationError:
        return result
    second = None
    # the projection method's fixed point is by design above the set's optimum (the promise),
    # and it is the projected free fit to first order: from there the method returns where
    # it was, so it restarts only from a start the noise can tell apart from its answer
    near = not record.least_squares and _gap(solution.robot, restart, problem) < problem.noise.position_mm
    if promise < solution.cost_final - max(1e-3 * solution.cost_final, 1.0) and not near:
        second = run(problem.replace(nominal=restart))
    if second is not None and second.cost_final < solution.cost_final * (1 - 1e-6):
        first = solution
        solution = dataclasses.replace(
            second,
            cost_initial=first.cost_initial,
            iterations=first.iterations + second.iterations,
            time_s=first.time_s + second.time_s,
        )
        notes = notes + [
            f"the first solve stopped at a local minimum (cost {first.cost_final:.6g}); restarted from the free "
            "fit projected onto the relations"
        ]
    elif best_free is free_fit:
        return result
    return assess(problem, solution, g, keeps, notes, vopts, best_free)


def _gap(a: Robot, b: Robot, problem: Problem) -> float:
    """The largest distance between two models' poses (tool origins) at the data's
    configurations, mm."""
    motor = problem.data.motor
    return float(
        np.linalg.norm(a.forward_kinematics(motor)[:, :3, 3] - b.forward_kinematics(motor)[:, :3, 3], axis=1).max()
    )


def _reweighted(
    first: Result, problem: Problem, run: Callable[[Robot, np.ndarray], Result], loss: Loss
) -> tuple[Result, list[int], int]:
    """Iteratively reweighted least squares from the linear fit: the robust fit, the rows it
    down-weights, and the number of rounds."""
    data = problem.data
    components = data.components
    result, weights, rounds = first, None, 0
    while rounds < 50:
        rounds += 1
        r, _ = weighted_residuals(result.robot, data, problem.noise)
        new = loss.weights(r, components)
        if weights is not None and np.max(np.abs(new - weights)) < 1e-4:
            break
        weights = new
        result = run(result.robot, weights)
        if result.verdict == "unidentifiable":
            break
    result = dataclasses.replace(
        result, cost_initial=first.cost_initial, iterations=first.iterations + result.iterations
    )
    down = [int(i) for i in np.flatnonzero(weights < DOWNWEIGHTED)] if weights is not None else []
    return result, down, rounds


def _registration_note(base: np.ndarray) -> str:
    angle = float(np.degrees(np.linalg.norm(rotvec_from_rotation(base[:3, :3]))))
    return (
        f"registered the measurement frame: the robot's base is {np.linalg.norm(base[:3, 3]):.1f} mm from its "
        f"origin, turned {angle:.1f} deg ([base] in the calibrated model)"
    )


__all__ = ["Options", "calibrate"]
