"""The verdict: whether a calibration's answer can be trusted, computed from the data, in
one place for every method.

Before solving, :func:`casadical.gate.gate` asks whether the data determine the method's
model set at the start model. After solving, :func:`assess` turns a method's :class:`Solution` into a
:class:`Result`: optimality, fit against the stated noise, covariance, outliers and, for a
method that keeps relations, the test of those relations against a free fit.

Every test works in the Adjoint-error coordinates of :mod:`casadical.modelset`, on the
weighted Jacobian of the free basis restricted to the method's model set, so the same
code judges every method and no method judges itself.

Verdicts, in the order they are decided:

* ``unidentifiable``: the data determine fewer directions of the model set than generic
  data of the same kind would (too few poses, identical poses, a joint that never moves).
  Directions no data of this kind can see (the tool's orientation from positions only)
  are *unobserved*: held at their start values, listed, not a failure.
* ``not-converged``: a Gauss-Newton step in the model set would still lower the cost by
  more than ``stationarity`` times the cost, or the kept relations are broken beyond the
  model's tolerance, whatever the solver said.
* ``poor-fit``: the residuals are more than ``fit_threshold`` times the stated noise
  (``sigma_ratio``); tested on the free fit first when relations are tested, so that a
  misfit that is not the relations' fault is called what it is.
* ``relations-rejected``: the likelihood-ratio test of the kept relations against a free
  fit of the same data (F form, noise estimated from the free fit) rejects them at level
  ``alpha``; per-relation Wald tests at the free fit (Holm-corrected) name the ones the
  data reject.
* ``poor-fit`` also when held-out measurements were given and they are more than
  ``fit_threshold`` times what the model predicts for them (:func:`judge_prediction`):
  the model fits its own data but not new ones.
* ``ok`` otherwise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import chdtrc

from casadical.fitstats import SetFit, counted_chi2, free_jacobian, relation_test
from casadical.gate import MIN_REDUNDANCY, Gate
from casadical.methods import free
from casadical.metrics import per_pose_rms, pose_residuals
from casadical.modelset import coordinate_names, model_set_basis
from casadical.problem import Problem
from casadical.relations import relation_errors
from casadical.result import FitTest, PredictionTest, Result, Solution
from casadical.robust import MAX_SET_ASIDE


@dataclass(frozen=True)
class VerdictOptions:
    """Thresholds of the verdict (all documented in the README).

    Attributes
    ----------
    fit_threshold : float
        ``sigma_ratio`` above which the fit is poor: the residual RMS over the stated
        noise. 1.5 is far outside the chi-square's spread for any data set of more than a
        few poses, and inside what a noise figure that is 1.5 times too optimistic gives.
    alpha : float
        Level of the relation tests.
    outlier_z : float
        Robust (median/MAD) z-score of a pose's normalised residual above which it is
        listed as a suspected outlier ...
    outlier_floor : float
        ... provided its normalised residual is also above this many stated sigmas.
    stationarity : float
        Largest Gauss-Newton-predicted decrease of the cost, relative to the cost (at
        least 1), at which a model counts as an optimum.
    reference_poses : int
        Random poses of the start model that stand for "generic data of this kind".
    min_redundancy : float
        Equations per calibrated direction below which the data cannot check a fit
        (:data:`casadical.gate.MIN_REDUNDANCY`): the verdict is then ``unidentifiable``.
    max_set_aside : float
        Largest fraction of the rows a robust loss may set aside, of the calibration
        rows and of the held-out rows alike (:data:`casadical.robust.MAX_SET_ASIDE`).
    """

    fit_threshold: float = 1.5
    alpha: float = 0.01
    outlier_z: float = 3.5
    outlier_floor: float = 2.0
    stationarity: float = 1e-6
    reference_poses: int = 60
    min_redundancy: float = MIN_REDUNDANCY
    max_set_aside: float = MAX_SET_ASIDE


def _outliers(res: NDArray[np.float64], has_o: NDArray[np.bool_], options: VerdictOptions):
    per = per_pose_rms(res, has_o)
    med = float(np.median(per))
    mad = float(np.median(np.abs(per - med)))
    if mad <= 0:
        return per, []
    z = 0.6745 * (per - med) / mad
    return per, [int(i) for i in np.flatnonzero((z > options.outlier_z) & (per > options.outlier_floor))]


POOR_FIT_CAUSES = (
    "the stated noise is too optimistic (pass the instrument's figures: --noise-position, --noise-orientation), "
    "a declared relation is wrong, outliers, a local minimum (the start may be too far from the robot), "
    "or errors the model does not have (compliance, backlash, thermal drift)"
)


def assess(
    problem: Problem,
    solution: Solution,
    gate_: Gate,
    keeps_relations: bool,
    notes: list[str] | None = None,
    options: VerdictOptions = VerdictOptions(),
    free_fit: Solution | None = None,
) -> Result:
    """The verdict on a method's solution (see the module docstring). ``free_fit``: the
    free method's fit of the same data, against which kept relations are tested (made
    here, warm-started at the solution, when not given)."""
    robot = solution.robot
    data = problem.data
    rels = tuple(problem.relations or ()) if keeps_relations else ()
    r, J = free_jacobian(robot, problem)
    Q, R = np.linalg.qr(J)  # every test below needs only R and Q^T r
    rq = Q.T @ r
    names = coordinate_names(robot, problem.ratios, problem.couplings, problem.screw_pitch)
    T = model_set_basis(
        robot, rels if keeps_relations else None, problem.ratios, problem.couplings, problem.hold, problem.screw_pitch
    )
    fit = SetFit.of(R, T)
    chi2 = float(r @ r)
    # the fit test, the residuals and the outliers are the data's own: a robust loss'
    # weights are left out, and the rows it down-weights do not count in the fit test
    if problem.weights is None:  # the Jacobian's residuals are the data's own: no second evaluation
        chi2_fit, m, res = chi2, problem.n_residuals, r.reshape(-1, 6)
    else:
        chi2_fit, m, res = counted_chi2(robot, problem)
    dof = m - fit.rank
    sigma_ratio = float(np.sqrt(chi2_fit / dof)) if dof > 0 else float("nan")
    fit_test = FitTest(chi2_fit, dof, float(chdtrc(dof, chi2_fit)) if dof > 0 else float("nan"), sigma_ratio)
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
    converged = stationary and kept
    normres, outliers = _outliers(res, data.has_orientation, options)
    notes = list(notes or []) + list(gate_.notes)
    rel_test, free_sigma = None, float("nan")
    if keeps_relations and rels and converged:
        if free_fit is None:
            free_fit = free.solve(problem.replace(nominal=robot, relations=()))
        rel_test, free_sigma, why = relation_test(problem, chi2, rq, R, fit, free_fit, options.alpha)
        if why:
            notes.append(why)
    if not converged:
        verdict = "not-converged"
        if not stationary and not solution.least_squares:
            text = f"the {solution.method} method did not reach its fixed point"
        elif not stationary:
            text = (
                f"not an optimum: a Gauss-Newton step would still lower the cost by {decrease:.3g} "
                f"(of {0.5 * chi2:.6g})"
            )
        else:
            text = f"the kept relations are broken by up to {angle:.3g} rad and {dist:.3g} mm"
    elif rel_test is not None and free_sigma > options.fit_threshold:
        verdict = "poor-fit"
        text = (
            f"even without the relations the residuals are {free_sigma:.3g} times the stated noise "
            f"(threshold {options.fit_threshold:g}); usual causes: {POOR_FIT_CAUSES}"
        )
    elif rel_test is not None and rel_test.rejected:
        verdict = "relations-rejected"
        text = (
            f"the data reject relation{'s' if len(rel_test.rejected) > 1 else ''} {', '.join(rel_test.rejected)} "
            f"(likelihood ratio {rel_test.statistic:.4g} on {rel_test.dof} degrees of freedom, "
            f"p = {rel_test.p_value:.2g}); "
            f"drop {'them' if len(rel_test.rejected) > 1 else 'it'} from the model, or calibrate with the free method"
        )
    elif sigma_ratio > options.fit_threshold:
        verdict = "poor-fit"
        text = (
            f"the residuals are {sigma_ratio:.3g} times the stated noise (threshold {options.fit_threshold:g}); "
            f"usual causes: {POOR_FIT_CAUSES}"
        )
    else:
        verdict = "ok"
        text = f"the fit matches the stated noise (sigma ratio {sigma_ratio:.3g})"
        if sigma_ratio < 1 / options.fit_threshold:
            # not a wrong model, but a fit test that could not see errors below the noise
            text = (
                f"the residuals are {sigma_ratio:.3g} times the stated noise, well below it: the stated noise is "
                "pessimistic, so errors smaller than it would pass unseen (state the instrument's figures; "
                "covariance_scaled uses the noise the residuals show)"
            )
    if outliers:
        notes.append(f"suspected outliers: poses {', '.join(str(i) for i in outliers)} (0-based rows)")
    if solution.least_squares:
        cov = fit.covariance()
    else:
        cov = np.zeros((0, 0))
        notes.append(
            "no covariance: the projection method's model is a fixed point of step-and-project, not a "
            "least-squares optimum"
        )
    message = f"{verdict}: {text}; solver: {solution.message}"
    if notes:
        message += "; " + "; ".join(notes)
    return Result(
        solution.method,
        robot,
        verdict,
        converged,
        solution.status,
        message,
        solution.iterations,
        solution.cost_initial,
        0.5 * chi2,
        *pose_residuals(robot, data),
        normres,
        outliers,
        angle,
        dist,
        solution.time_s,
        cov,
        names if solution.least_squares else [],
        list(gate_.unobserved),
        [],
        fit_test,
        rel_test,
        rels,
        solution.multipliers,
        notes,
    )


PREDICTION_CAUSES = (
    "the robot changed between the two sets of measurements (re-mounted, warmed up, a collision), outliers among "
    "the held-out rows, the stated noise too optimistic for them, or errors the model does not have and the "
    "calibration poses hid (compliance, backlash, thermal drift)"
)


def judge_prediction(result: Result, test: PredictionTest, options: VerdictOptions = VerdictOptions()) -> Result:
    """``result`` with the held-out test attached; an ``ok`` model whose held-out rows are
    more than ``fit_threshold`` times their prediction (or of which a robust loss sets
    more than ``max_set_aside`` aside) becomes ``poor-fit``."""
    result = dataclasses.replace(result, prediction_test=test)
    too_many = len(test.set_aside) > max(1, options.max_set_aside * test.rows)
    if result.verdict != "ok" or not (too_many or not test.ratio <= options.fit_threshold):
        return result
    if too_many:
        text = f"the robust loss sets aside {len(test.set_aside)} of the {test.rows} held-out rows"
    else:
        text = (
            f"the held-out residuals are {test.ratio:.3g} times what the model and the stated noise predict "
            f"(threshold {options.fit_threshold:g}; statistic {test.statistic:.4g} on {test.dof} dof)"
        )
    own = result.message.split(": ", 1)[-1]
    message = f"poor-fit: {text}; usual causes: {PREDICTION_CAUSES}; on its own data: {own}"
    return dataclasses.replace(result, verdict="poor-fit", message=message)


def refused(problem: Problem, method: str, gate_: Gate, keeps_relations: bool, notes: list[str]) -> Result:
    """The result of a calibration the data cannot support: the start model, unchanged."""
    robot = problem.nominal
    r, _ = free_jacobian(robot, problem)
    res = r.reshape(-1, 6)
    rels = tuple(problem.relations or ()) if keeps_relations else ()
    if gate_.too_few:
        per_pose = 6 if problem.data.has_orientation.all() else 3
        text = (
            f"unidentifiable: these data give {gate_.equations} equations for the {gate_.expected} directions the "
            f"{method} method calibrates, too few to check a fit (at least {gate_.needed}: about "
            f"{-(-gate_.needed // per_pose)} poses of this kind); the model was not changed"
        )
    else:
        shown = ", ".join(gate_.unidentified[:12]) + (" ..." if len(gate_.unidentified) > 12 else "")
        text = (
            f"unidentifiable: these data determine {gate_.rank} of the {gate_.expected} directions the "
            f"{method} method calibrates; not determined: {shown}; the model was not changed"
        )
    all_notes = list(notes) + list(gate_.notes)
    if all_notes:
        text += "; " + "; ".join(all_notes)
    return Result(
        method,
        robot,
        "unidentifiable",
        False,
        "not_solved",
        text,
        0,
        0.5 * float(r @ r),
        0.5 * float(r @ r),
        *pose_residuals(robot, problem.data),
        per_pose_rms(res, problem.data.has_orientation),
        [],
        0.0,
        0.0,
        0.0,
        unobserved=list(gate_.unobserved),
        unidentified=list(gate_.unidentified),
        relations=rels,
        notes=all_notes,
    )
