"""The tests a method's answer is put to, and the :class:`~casadical.result.Result` they
make: optimality, the fit against the stated noise, the covariance, outliers and, for a
method that keeps relations, the test of those relations against a free fit.

Every test works in the Adjoint-error coordinates of :mod:`casadical.coordinates.modelset`,
on the weighted Jacobian of the free basis restricted to the method's model set, so the
same code judges every method and no method judges itself. :func:`examine` computes the
tests into :class:`Findings`; :func:`casadical.analysis.verdict.decide` words the verdict
from them.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray
from scipy.special import chdtrc, chdtri

from casadical.analysis.crossval import cross_validate
from casadical.analysis.effects import relations_beside_effects, residual_effects
from casadical.analysis.fitstats import Own, SetFit, free_jacobian, free_triangular, relation_test, triangular
from casadical.analysis.gate import Gate, holds_for_rank, unseen_holds
from casadical.analysis.mistakes import excess, measured_points, off_size, size_ratio, turned_axes
from casadical.analysis.precision import loose_axes, loose_axis_words, predicted_precision
from casadical.analysis.verdict import Findings, VerdictOptions, above_noise, decide, refusal
from casadical.coordinates.jacobian import CHUNK_POSES
from casadical.coordinates.modelset import model_set_basis
from casadical.data.metrics import per_pose_rms, pose_residuals
from casadical.kinematics.model import Robot
from casadical.kinematics.relations import relation_errors
from casadical.methods import free
from casadical.problem import Problem
from casadical.result import Deferred, FitTest, Result, Solution
from casadical.threads import single_blas_thread


def _outliers(res: NDArray[np.float64], components: NDArray[np.int_], options: VerdictOptions):
    """Per-pose normalised residuals, and the poses suspected as outliers: each pose's sum
    of squares against its chi-square (its 3 or 6 components, a contact's own) at the
    residuals' own level (the
    median pose's, robust to the outliers themselves), beyond the quantile that clean
    poses pass with probability ``outlier_alpha`` over all N rows together: the rate of a
    false suspicion is the same for 100 poses as for 100 000 (a fixed robust z-score named
    53 of 100 000 clean poses)."""
    per = per_pose_rms(res, components)
    if per.size == 0:
        return per, []
    # the quantiles of the few distinct component counts (3, 6, a contact's 1), each once:
    # scipy's inverse per row cost more than the rest of the test
    kinds, which = np.unique(components, return_inverse=True)
    kinds = kinds.astype(float)
    s = per**2 * components  # each pose's sum of squares
    level = float(np.median(s / chdtri(kinds, 0.5)[which]))  # the residuals' variance per component
    if level <= 0:
        return per, []
    limit = chdtri(kinds, options.outlier_alpha / per.size)[which]  # chi-square upper quantiles
    return per, [int(i) for i in np.flatnonzero((s / level > limit) & (per > options.outlier_floor))]


def _residuals_and_checks(
    robot: Robot, problem: Problem
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, dict[int, float]]:
    """The fit's position and orientation residual norms per pose, its size over the
    drawing's and its axes turned from the drawing's, on one evaluation of its kinematics
    at the rows (not held beyond this call: 0.18 KB a pose at the verdict's peak)."""
    data = problem.data
    tool = robot.forward_kinematics(data.motor, data.payload)
    dp, dr = pose_residuals(robot, data, poses=tool)
    points = measured_points(robot, problem.drawing, data, tool)
    size = size_ratio(robot, problem.drawing, data, points)
    # contacts fit degenerate robots in their instruments' gauge: their directions say nothing
    turned = {} if data.contacts_only else turned_axes(robot, problem.drawing, data, points)
    return dp, dr, size, turned


DEFERRED_POSES = CHUNK_POSES
"""Up to this many poses a cross-validation the verdict does not need is made when read
(the result holds the fit's problem until then); beyond, at once, as a large fit's data
are not kept alive by its result."""

DEFERRED_JACOBIAN_POSES = 256
"""Up to this many poses a deferred cross-validation keeps the fit's Jacobian (at most
about 0.7 MB); beyond, it makes each fold's rows again when it is read."""

GROSS_RATIO = 10.0
"""A gross outlier's residual over the median pose's, beside standing out on a log scale:
errors a model lacks leave the worst of 100 poses 3.5 to 7 times the median (gravity
deflection and periodic joint errors, 80 simulated data sets), a blunder of a few mm more."""


def _gross_outliers(per: NDArray[np.float64], options: VerdictOptions) -> list[int]:
    """Poses whose normalised residual stands out on a log scale (robust z-score of its
    logarithm above ``outlier_z``) and is :data:`GROSS_RATIO` times the median pose's:
    where errors the model lacks leave residuals well above the noise, their spread is
    multiplicative and heavy-tailed, a blunder's is beyond it."""
    lp = np.log(np.maximum(per, 1e-300))
    med = float(np.median(lp))
    mad = float(np.median(np.abs(lp - med)))
    if mad <= 0:
        return []
    z = 0.6745 * (lp - med) / mad
    big = (per > GROSS_RATIO * np.exp(med)) & (per > options.outlier_floor)
    return [int(i) for i in np.flatnonzero((z > options.outlier_z) & big)]


def examine(
    problem: Problem,
    solution: Solution,
    keeps_relations: bool,
    options: VerdictOptions | None = None,
    free_fit: Solution | None = None,
    gate_: Gate | None = None,
) -> Findings:
    """Put a method's solution to every test (see the module docstring). ``free_fit``:
    the free method's fit of the same data, against which kept relations are tested (made
    here, warm-started at the solution, when not given); ``gate_``: what the gate found
    at the start (the weak directions the precision names)."""
    options = options or VerdictOptions()
    robot = solution.robot
    data = problem.data
    rels = tuple(problem.relations or ()) if keeps_relations else ()
    # every test needs only R and Q^T r, taken block by block beyond a block of poses; the
    # Jacobian itself is then made where a test reads its rows (the effects behind
    # residuals above the noise; cross-validation fold by fold), and held for a few poses,
    # where that is cheaper than making it again
    held: list[NDArray[np.float64]] = []
    if problem.data.n_poses <= CHUNK_POSES:
        r, J = free_jacobian(robot, problem)
        R, rq = triangular(J, r)
        held.append(J)
    else:
        r, R, rq = free_triangular(robot, problem)

    def jacobian() -> NDArray[np.float64]:
        if not held:
            held.append(free_jacobian(robot, problem)[1])
        return held[0]

    T = model_set_basis(robot, rels if keeps_relations else None, problem.unknowns)
    fit = SetFit.of(R, T)
    chi2 = float(r @ r)
    # the fit test, the residuals and the outliers are the data's own: a robust loss'
    # weights are left out and the rows it down-weights do not count in the fit test, and
    # the rows of a repeated configuration count as their mean
    own = None
    if problem.cost_weights is None:  # the Jacobian's residuals are the data's own: no second evaluation
        chi2_fit, m, res = chi2, problem.n_residuals, r.reshape(-1, 6)
    else:
        own = Own.of(robot, problem)
        chi2_fit, m, res = own.chi2, own.m, own.rows
    dof = m - fit.rank
    sigma_ratio = float(np.sqrt(chi2_fit / dof)) if dof > 0 else float("nan")
    fit_test = FitTest(
        chi2=chi2_fit,
        dof=dof,
        p_value=float(chdtrc(dof, chi2_fit)) if dof > 0 else float("nan"),
        sigma_ratio=sigma_ratio,
    )
    decrease = fit.predicted_decrease(rq)
    errs = relation_errors(robot, rels)
    angle = max((e.angle_rad for e in errs), default=0.0)
    dist = max((e.distance_mm for e in errs), default=0.0)
    tol = problem.nominal.relation_tolerance
    # a least-squares method must stop at an optimum of its set; the projection method
    # at its own fixed point, which is not one (its distance from the optimum shows in
    # the relation test's statistic instead)
    if solution.least_squares:
        stationary = decrease <= options.stationarity * max(0.5 * chi2, 1.0)
    else:
        stationary = solution.solver_converged
    kept = angle <= tol[0] and dist <= tol[1]
    normres, outliers = _outliers(res, data.components, options)
    dp, dr, size, turned = _residuals_and_checks(robot, problem)
    exc_mm, exc_mrad = excess(dp, dr, problem.noise)
    notes: list[str] = []
    rel_test, free_sigma = None, float("nan")
    if keeps_relations and rels and stationary and kept:
        if free_fit is None:
            free_fit = free.solve(problem.replace(nominal=robot, relations=()))
        rel_test, free_sigma, why = relation_test(problem, chi2, rq, R, fit, free_fit, options.alpha, own, T)
        if why:
            notes.append(why)
        if rel_test is not None and rel_test.rejects and free_sigma > options.fit_threshold:
            # an effect the free fit's residual follows may be what the relations are blamed for
            T_free = model_set_basis(robot, None, problem.unknowns)
            rel_test = relations_beside_effects(problem, robot, jacobian(), r, T, T_free, rel_test, options.alpha)
        free_mm, free_mrad = excess(*pose_residuals(free_fit.robot, data), problem.noise)
        exc_mm, exc_mrad = min(exc_mm, free_mm), min(exc_mrad, free_mrad)
    if outliers:
        notes.append(f"suspected outliers: poses {', '.join(str(i) for i in outliers)} (0-based rows)")
    # the residuals above the stated noise: where they come from, and how accurate the
    # model is on new configurations (always, unless a study asks only where needed)
    above = sigma_ratio > options.fit_threshold or free_sigma > options.fit_threshold
    # a rejected relation set decides the verdict: what the residuals follow is the relations
    needed = above and stationary and not (rel_test is not None and rel_test.rejects)
    effects = residual_effects(problem, robot, jacobian(), r, T, dof, options.alpha) if needed else []
    cv, cv_note, later = None, "", None
    wanted = options.cross_validate == "always"
    if options.folds and stationary and (needed or (wanted and data.n_poses > DEFERRED_POSES)):
        cv, cv_note = cross_validate(
            problem, robot, held[0] if held else None, r, T, chi2_fit, dof, options.folds, R=R, rq=rq
        )
    elif options.folds and stationary and wanted:
        # the verdict does not need it: made when the result's cross_validation is read
        later = _deferred_cross_validation(
            problem, robot, held[0] if held and data.n_poses <= DEFERRED_JACOBIAN_POSES else None, r, T,
            chi2_fit, dof, options.folds, R, rq,
        )  # fmt: skip
    if not solution.least_squares:
        notes.append(
            "no covariance: the projection method's model is a fixed point of step-and-project, not a "
            "least-squares optimum"
        )
    # how accurate these data make the model over the ranges: the set's covariance (also for
    # the projection method, whose own answer has none), scaled up by the residuals' noise
    scale = max(1.0, sigma_ratio) if np.isfinite(sigma_ratio) else 1.0
    accuracy, model_error = options.accuracy(problem.noise.position_mm), 0.0
    if above and max(exc_mm, exc_mrad) <= options.plausible_mm:
        # a model-limited fit: judged at the noise its folds show (its residuals' where there
        # are too few to fold), with what it cannot remove
        if cv is not None:
            scale = max(scale, cv.ratio)
            model_error = cv.position_mm["p95"]
        if options.accuracy_mm is None:
            accuracy *= scale
    precision = predicted_precision(
        robot,
        problem,
        fit.covariance(),
        accuracy_mm=accuracy,
        noise_scale=scale,
        poses=options.precision_poses,
        draws=options.precision_draws,
    )
    precision = dataclasses.replace(precision, model_error_mm=model_error)
    if gate_ is not None:
        precision = dataclasses.replace(precision, weak=list(gate_.weak), weakest=gate_.weakest)
    # the precision is the measured points'; an axis they barely see is not, and a tool
    # elsewhere inherits it (the front end holds it at the start's where the method can)
    loose = loose_axes(problem.coordinate_names(), fit.covariance(), scale) if solution.least_squares else {}
    for i, sd in loose.items():
        notes.append(
            f"{loose_axis_words(i, sd)}: the measured points barely see it, and a tool mounted elsewhere would "
            "inherit that error; measure a point farther from the axis, or keep the joint relations (the constrained "
            "or explicit method)"
        )
    # directions these data do not see at the solution (a target point on a joint's axis):
    # the covariance's pseudo-inverse would call them exactly known, so they are named to
    # be held
    if fit.rank < T.shape[1]:
        undetermined = holds_for_rank(problem.coordinate_names(), R, problem.hold)
    else:
        undetermined = unseen_holds(problem, robot, T, R, gate_)
    return Findings(
        method=solution.method,
        least_squares=solution.least_squares,
        stationary=bool(stationary),
        decrease=decrease,
        kept=bool(kept),
        relation_angle_rad=angle,
        relation_distance_mm=dist,
        chi2=chi2,
        fit=fit_test,
        relations=rel_test,
        free_sigma=free_sigma,
        covariance=fit.covariance() if solution.least_squares else np.zeros((0, 0)),
        residuals=res,
        normalized_residuals=normres,
        outliers=outliers,
        precision=precision,
        undetermined=undetermined,
        loose_axes=loose,
        cross_validation=cv,
        cross_validation_note=cv_note,
        deferred_cross_validation=later,
        effects=effects,
        gross_outliers=_gross_outliers(normres, options) if above else [],
        repeat_spread=float(np.sqrt(problem.repeats.spread)) if problem.repeats and problem.repeats.excess else 0.0,
        excess_mm=exc_mm,
        excess_mrad=exc_mrad,
        size_ratio=size,
        turned_axes=turned,
        pose_position_mm=dp,
        pose_orientation_rad=dr,
        contacts_only=data.contacts_only,
        notes=notes,
    )


def _deferred_cross_validation(problem, robot, J, r, T, chi2_fit, dof, folds, R, rq) -> Deferred:  # noqa: PLR0913
    """:func:`~casadical.analysis.crossval.cross_validate` when first read, on one BLAS
    thread as at once (the same numbers to the last digit)."""

    def make():
        with single_blas_thread():
            return cross_validate(problem, robot, J, r, T, chi2_fit, dof, folds, R=R, rq=rq)[0]

    return Deferred(make)


def assess(
    problem: Problem,
    solution: Solution,
    gate_: Gate,
    keeps_relations: bool,
    notes: list[str] | None = None,
    options: VerdictOptions | None = None,
    free_fit: Solution | None = None,
) -> Result:
    """The :class:`Result` of a method's solution: :func:`examine`, then the verdict
    :func:`~casadical.analysis.verdict.decide` words from the findings."""
    options = options or VerdictOptions()
    found = examine(problem, solution, keeps_relations, options, free_fit, gate_)
    all_notes = list(notes or []) + list(gate_.notes) + found.notes
    verdict, text = decide(found, options)
    message = f"{verdict}: {text}; solver: {solution.message}"
    if all_notes:
        message += "; " + "; ".join(all_notes)
    robot = solution.robot
    above = above_noise(found, options) > 0
    return Result(
        method=solution.method,
        robot=robot,
        verdict=verdict,
        converged=found.converged,
        status=solution.status,
        message=message,
        iterations=solution.iterations,
        cost_initial=solution.cost_initial,
        cost_final=0.5 * found.chi2,
        residual_position_mm=found.pose_position_mm,
        residual_orientation_rad=found.pose_orientation_rad,
        normalized_residuals=found.normalized_residuals,
        outliers=found.outliers,
        relation_angle_rad=found.relation_angle_rad,
        relation_distance_mm=found.relation_distance_mm,
        time_s=solution.time_s,
        covariance=found.covariance,
        parameter_names=problem.coordinate_names() if solution.least_squares else [],
        unobserved=list(gate_.unobserved),
        fit=found.fit,
        relations_test=found.relations,
        relations=tuple(problem.relations or ()) if keeps_relations else (),
        multipliers=solution.multipliers,
        notes=all_notes,
        unknowns=problem.unknowns,
        precision=found.precision,
        undetermined=found.undetermined,
        loose_axes=dict(found.loose_axes),
        _cross_validation=found.cross_validation or found.deferred_cross_validation,
        effects=list(found.effects),
        implausible=bool((above and found.implausible(options)) or off_size(found.size_ratio) or found.turned_axes),
    )


def refused(problem: Problem, method: str, gate_: Gate, keeps_relations: bool, notes: list[str]) -> Result:
    """The result of a calibration the data cannot support: the start model, unchanged."""
    robot = problem.nominal
    r, _ = free_jacobian(robot, problem)
    res = r.reshape(-1, 6)
    all_notes = list(notes) + list(gate_.notes)
    text = refusal(problem, method, gate_)
    if all_notes:
        text += "; " + "; ".join(all_notes)
    dp, dr = pose_residuals(robot, problem.data)
    return Result(
        method=method,
        robot=robot,
        verdict="unidentifiable",
        converged=False,
        status="not_solved",
        message=text,
        iterations=0,
        cost_initial=0.5 * float(r @ r),
        cost_final=0.5 * float(r @ r),
        residual_position_mm=dp,
        residual_orientation_rad=dr,
        normalized_residuals=per_pose_rms(res, problem.data.components),
        outliers=[],
        relation_angle_rad=0.0,
        relation_distance_mm=0.0,
        time_s=0.0,
        unobserved=list(gate_.unobserved),
        unidentified=list(gate_.unidentified),
        relations=tuple(problem.relations or ()) if keeps_relations else (),
        notes=all_notes,
        unknowns=problem.unknowns,
    )
