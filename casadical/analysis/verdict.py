"""The verdict: whether a calibration's answer can be trusted, computed from the data, in
one place for every method.

Before solving, :func:`casadical.analysis.gate.gate` asks whether the data determine the
method's model set at the start model. After solving, :func:`casadical.analysis.assess.examine`
puts the solution to its tests; this module words the verdict from what they found
(:func:`decide`), and from the held-out test (:func:`judge_prediction`). The thresholds are
:class:`VerdictOptions`.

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
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from casadical.analysis.gate import MIN_REDUNDANCY, Gate
from casadical.analysis.precision import ACCURACY_SIGMAS, PRECISION_DRAWS, PRECISION_POSES, Precision
from casadical.analysis.robust import MAX_SET_ASIDE
from casadical.errors import CalibrationError
from casadical.problem import Problem
from casadical.result import FitTest, PredictionTest, RelationTest, Result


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
        (:data:`casadical.analysis.gate.MIN_REDUNDANCY`): the verdict is then ``unidentifiable``.
    max_set_aside : float
        Largest fraction of the rows a robust loss may set aside, of the calibration
        rows and of the held-out rows alike (:data:`casadical.analysis.robust.MAX_SET_ASIDE`).
    accuracy_mm : float or None
        The accuracy asked for: the largest error over the joint ranges the model may be
        predicted to have (95th percentile, :mod:`casadical.analysis.precision`) and be
        ``ok``; None: ``accuracy_sigmas`` times the stated position noise.
    accuracy_sigmas : float
        The default accuracy in units of the stated position noise.
    precision_poses, precision_draws : int
        Configurations and covariance draws of the predicted error.
    """

    fit_threshold: float = 1.5
    alpha: float = 0.01
    outlier_z: float = 3.5
    outlier_floor: float = 2.0
    stationarity: float = 1e-6
    reference_poses: int = 60
    min_redundancy: float = MIN_REDUNDANCY
    max_set_aside: float = MAX_SET_ASIDE
    accuracy_mm: float | None = None
    accuracy_sigmas: float = ACCURACY_SIGMAS
    precision_poses: int = PRECISION_POSES
    precision_draws: int = PRECISION_DRAWS

    def __post_init__(self) -> None:
        if self.accuracy_mm is not None and not (np.isfinite(self.accuracy_mm) and self.accuracy_mm > 0):
            raise CalibrationError(f"accuracy: expected a length in mm > 0, got {self.accuracy_mm!r}")

    def accuracy(self, noise_mm: float) -> float:
        """The accuracy asked for, in mm, for a stated position noise ``noise_mm``."""
        return self.accuracy_mm if self.accuracy_mm is not None else self.accuracy_sigmas * noise_mm


@dataclass(frozen=True, kw_only=True)
class Findings:
    """What the tests found of one solution, before it is worded as a verdict.

    Attributes
    ----------
    method : str
    least_squares : bool
        The solution is meant to be a least-squares optimum (not the projection method's
        fixed point).
    stationary : bool
        A Gauss-Newton step in the model set would lower the cost by at most
        ``stationarity`` of it (for the projection method: its own fixed-point test).
    decrease : float
        That step's predicted decrease of the cost.
    kept : bool
        The kept relations hold within the model's tolerance.
    relation_angle_rad, relation_distance_mm : float
        How far the kept relations are broken.
    chi2 : float
        ``sum |r|^2`` of the weighted residuals the method minimised.
    fit : FitTest
        The data's own fit test (a robust loss' set-aside rows left out).
    relations : RelationTest or None
        The relation test, for a method that keeps relations and converged.
    free_sigma : float
        The free fit's sigma ratio (NaN without a relation test).
    covariance : ndarray, shape (k, k)
        ``(J^T J)^+`` on the model set under the stated noise (empty for the projection
        method).
    residuals : ndarray, shape (N, 6)
        The data's own weighted residuals.
    normalized_residuals : ndarray, shape (N,)
    outliers : list of int
    precision : Precision or None
        The predicted error over the joint ranges (None where the answer has no model set
        to draw from).
    undetermined : list of str
        Coordinates to hold because the data do not see them at the solution's geometry
        (a target on a joint's axis), though they did at the start: empty when the data
        determine the whole model set there.
    notes : list of str
    """

    method: str
    least_squares: bool
    stationary: bool
    decrease: float
    kept: bool
    relation_angle_rad: float
    relation_distance_mm: float
    chi2: float
    fit: FitTest
    relations: RelationTest | None
    free_sigma: float
    covariance: NDArray[np.float64]
    residuals: NDArray[np.float64]
    normalized_residuals: NDArray[np.float64]
    outliers: list[int]
    precision: Precision | None = None
    undetermined: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def converged(self) -> bool:
        """At an optimum of the model set, and the kept relations hold."""
        return self.stationary and self.kept


POOR_FIT_CAUSES = (
    "the stated noise is too optimistic (pass the instrument's figures: --noise-position, --noise-orientation), "
    "a declared relation is wrong, outliers, a local minimum (the start may be too far from the robot), "
    "or errors the model does not have (compliance, backlash, thermal drift)"
)


def decide(found: Findings, options: VerdictOptions = VerdictOptions()) -> tuple[str, str]:
    """The verdict and its reason in words, from what the tests found, in the order of the
    module docstring."""
    sigma_ratio = found.fit.sigma_ratio
    rel_test = found.relations
    if not found.converged:
        if not found.stationary and not found.least_squares:
            return "not-converged", f"the {found.method} method did not reach its fixed point"
        if not found.stationary:
            return "not-converged", (
                f"not an optimum: a Gauss-Newton step would still lower the cost by {found.decrease:.3g} "
                f"(of {0.5 * found.chi2:.6g})"
            )
        return "not-converged", (
            f"the kept relations are broken by up to {found.relation_angle_rad:.3g} rad and "
            f"{found.relation_distance_mm:.3g} mm"
        )
    if rel_test is not None and found.free_sigma > options.fit_threshold:
        return "poor-fit", (
            f"even without the relations the residuals are {found.free_sigma:.3g} times the stated noise "
            f"(threshold {options.fit_threshold:g}); usual causes: {POOR_FIT_CAUSES}"
        )
    if rel_test is not None and rel_test.rejects:
        joint = (
            f"likelihood ratio {rel_test.statistic:.4g} on {rel_test.dof} degrees of freedom, "
            f"p = {rel_test.p_value:.2g}"
        )
        if rel_test.jointly_only:
            k = min(rel_test.per_relation, key=lambda k: rel_test.per_relation[k][3], default=None)
            nearest = (
                f"; the smallest of their own tests is {k}'s (p = {rel_test.per_relation[k][2]:.2g}, "
                f"{rel_test.per_relation[k][3]:.2g} Holm-adjusted over {len(rel_test.per_relation)})"
                if k
                else ""
            )
            return "relations-rejected", (
                f"the data reject the kept relations as a set ({joint}) while none of them on its own{nearest}; "
                "a small error shared by several relations, or one too small to show alone: calibrate with the "
                "free method, or test the relations one by one"
            )
        several = len(rel_test.rejected) > 1
        return "relations-rejected", (
            f"the data reject relation{'s' if several else ''} {', '.join(rel_test.rejected)} ({joint}; "
            f"each by its own test, Holm-adjusted); "
            f"drop {'them' if several else 'it'} from the model, or calibrate with the free method"
        )
    if sigma_ratio > options.fit_threshold:
        return "poor-fit", (
            f"the residuals are {sigma_ratio:.3g} times the stated noise (threshold {options.fit_threshold:g}); "
            f"usual causes: {POOR_FIT_CAUSES}"
        )
    p = found.precision
    if p is not None and not p.precise:
        weak = ""
        if p.weak:
            shown = ", ".join(p.weak[:8]) + (" ..." if len(p.weak) > 8 else "")
            weak = (
                f"; {shown} are determined {1 / max(p.weakest, 1e-300):.3g} times worse per pose than by poses "
                "spread over the joint ranges"
            )
        return "imprecise", (
            f"these data determine the model too poorly for an accuracy of {p.accuracy_mm:.3g} mm over the joint "
            f"ranges: its predicted largest error there is {p.median_mm:.3g} mm (median; 95th percentile "
            f"{p.p95_mm:.3g} mm) at {p.points}{weak}; measure more poses, spread over the ranges (casadical "
            "design chooses them), or state the accuracy you need (--accuracy)"
        )
    if sigma_ratio < 1 / options.fit_threshold:
        # not a wrong model, but a fit test that could not see errors below the noise
        return "ok", (
            f"the residuals are {sigma_ratio:.3g} times the stated noise, well below it: the stated noise is "
            "pessimistic, so errors smaller than it would pass unseen (state the instrument's figures; "
            "covariance_scaled uses the noise the residuals show)"
        )
    if found.fit.p_value < options.alpha:
        # within the threshold, yet more than the stated noise explains: the p-value says so
        return "ok", (
            f"the residuals are {sigma_ratio:.3g} times the stated noise, significantly more than it explains "
            f"(fit test p = {found.fit.p_value:.2g}): the stated noise is optimistic, or the model lacks an effect "
            "the data show; the covariance under the stated noise is too small (covariance_scaled is not; the "
            "precision uses it)"
        )
    return "ok", f"the fit matches the stated noise (sigma ratio {sigma_ratio:.3g})"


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


def refusal(problem: Problem, method: str, gate_: Gate) -> str:
    """The message of a calibration the gate refuses (verdict ``unidentifiable``)."""
    if gate_.too_few:
        per_pose = 6 if problem.data.has_orientation.all() else 3
        return (
            f"unidentifiable: these data give {gate_.equations} equations for the {gate_.expected} directions the "
            f"{method} method calibrates, too few to check a fit (at least {gate_.needed}: about "
            f"{-(-gate_.needed // per_pose)} poses of this kind); the model was not changed"
        )
    shown = ", ".join(gate_.unidentified[:12]) + (" ..." if len(gate_.unidentified) > 12 else "")
    return (
        f"unidentifiable: these data determine {gate_.rank} of the {gate_.expected} directions the "
        f"{method} method calibrates; not determined: {shown}; the model was not changed"
    )
