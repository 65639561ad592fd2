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
* ``poor-fit``: the residuals are beyond what errors a model lacks produce (more than
  ``plausible_mm`` RMS above the stated noise, :mod:`casadical.analysis.mistakes`): a
  mistake in the input, which the front end then looks for by refitting.
* ``poor-fit``: the residuals are more than ``fit_threshold`` times the stated noise
  (``sigma_ratio``; the free fit's where relations are tested, so that a misfit that is
  not the relations' fault is called what it is) and some poses stand out (outliers).
* ``relations-rejected``: the likelihood-ratio test of the kept relations against a free
  fit of the same data (F form, noise estimated from the free fit: valid whatever the
  noise) rejects them at level ``alpha``; per-relation Wald tests at the free fit
  (Holm-corrected) name the ones the data reject.
* ``model-limited``: the residuals are above the stated noise and nothing else is wrong:
  residuals within the plausibility bound, no outliers, the relations pass, and the data
  can be cross-validated (:mod:`casadical.analysis.crossval`). The model is usable; its
  accuracy is the cross-validated one, the folds' consistency test says whether the
  excess is systematic (an error the model lacks) or noise-like (an optimistic noise
  figure), and the effects the residuals follow are named
  (:mod:`casadical.analysis.effects`).
* ``unvalidated``: the residuals are above the stated noise, nothing else is wrong, but the
  data are too few to cross-validate: the model is usable (and written), its accuracy on
  new poses cannot be estimated, and the message says how many configurations would.
* ``imprecise``: the predicted error over the ranges exceeds the accuracy asked for; for a
  model-limited fit too, where the prediction carries the residuals' noise and the
  cross-validated error (:mod:`casadical.analysis.precision`).
* ``poor-fit`` also when held-out measurements were given and the model predicts them
  significantly worse than its own residuals say (:func:`judge_prediction`): the model
  fits its own data but not new ones (a robot changed between sessions).
* ``ok`` otherwise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from casadical.analysis.crossval import FOLDS, TOO_FEW, CrossValidation
from casadical.analysis.gate import MIN_REDUNDANCY, Gate
from casadical.analysis.mistakes import PLAUSIBLE_MM, SIZE_LIMIT, off_size
from casadical.analysis.precision import ACCURACY_SIGMAS, PRECISION_DRAWS, PRECISION_POSES, Precision
from casadical.analysis.robust import MAX_SET_ASIDE
from casadical.analysis.validation import rank_p_value
from casadical.errors import CalibrationError
from casadical.problem import Problem
from casadical.result import Deferred, FitTest, PredictionTest, RelationTest, Result


@dataclass(frozen=True)
class VerdictOptions:
    """Thresholds of the verdict (all documented in docs/verdicts.md).

    Attributes
    ----------
    fit_threshold : float
        ``sigma_ratio`` above which the fit is poor: the residual RMS over the stated
        noise. 1.5 is far outside the chi-square's spread for any data set of more than a
        few poses, and inside what a noise figure that is 1.5 times too optimistic gives.
    alpha : float
        Level of the relation tests.
    outlier_alpha : float
        The chance that a clean data set of any size has a pose listed as a suspected
        outlier (its sum of squares beyond its chi-square's ``outlier_alpha / N`` quantile
        at the median pose's level) ...
    outlier_z : float
        Robust (median/MAD) z-score, on a log scale, beyond which a pose far above the
        median (:data:`~casadical.analysis.assess.GROSS_RATIO`) is a gross outlier ...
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
    folds : int
        Folds of the cross-validation (:mod:`casadical.analysis.crossval`); 0: none.
    cross_validate : {"always", "needed"}
        Cross-validate every fit, or only one the verdict needs it for (residuals above
        the stated noise): a study's trials, which report no accuracy line. With
        ``"always"``, a fit the verdict does not need it for is cross-validated when its
        result's ``cross_validation`` is first read (the report reads it).
    held_out_ratio : float
        How much worse than the folds' left-out configurations the held-out ones must be,
        significantly (the rank test at level ``alpha / 2``), to make a model ``poor-fit``
        (1.2: their RMS 10 % worse; without folds, the F ratio against the fit's own that a
        significant F must also exceed): the folds' level is an estimate, and huge
        held-out sets make trivial differences significant.
    plausible_mm : float
        The RMS position error beyond the stated noise (mm; orientation: the same figure in
        mrad) up to which residuals may be errors the model lacks
        (:data:`casadical.analysis.mistakes.PLAUSIBLE_MM`); beyond it the fit is
        ``poor-fit``, a mistake in the input.
    systematic_ratio : float
        The same floor for the held-out rows' systematic part (the parameter change they call
        for, against its predicted spread): 4, a change twice its spread. Errors a model
        lacks make the spread of its parameters larger than the residuals predict (about 2
        in variance on 2000 held-out poses of the same deflecting arm, where a joint
        re-zeroed by 1 mrad gives 18 on 10 poses and 119 on 2000).
    """

    fit_threshold: float = 1.5
    alpha: float = 0.01
    outlier_alpha: float = 0.01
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
    folds: int = FOLDS
    cross_validate: str = "always"
    held_out_ratio: float = 1.2
    systematic_ratio: float = 4.0
    plausible_mm: float = PLAUSIBLE_MM

    def __post_init__(self) -> None:
        if self.cross_validate not in ("always", "needed"):
            raise CalibrationError(f"cross_validate: expected always or needed, got {self.cross_validate!r}")
        if isinstance(self.folds, bool) or not isinstance(self.folds, int) or self.folds < 0 or self.folds == 1:
            raise CalibrationError(f"folds: expected 0 (none) or a whole number >= 2, got {self.folds!r}")
        if self.accuracy_mm is not None and not (np.isfinite(self.accuracy_mm) and self.accuracy_mm > 0):
            raise CalibrationError(f"accuracy: expected a length in mm > 0, got {self.accuracy_mm!r}")
        if not (np.isfinite(self.plausible_mm) and self.plausible_mm > 0):
            raise CalibrationError(f"plausible_mm: expected a length in mm > 0, got {self.plausible_mm!r}")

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
    cross_validation : CrossValidation or None
        The accuracy on new configurations (None when not made or not possible).
    cross_validation_note : str
        Why there is none, where it was needed.
    deferred_cross_validation : Deferred or None
        Where the verdict does not need it: the cross-validation, made when the result's
        is first read.
    effects : list of Effect
        Regressors that explain a significant share of the residuals
        (:mod:`casadical.analysis.effects`), for a fit above the stated noise.
    gross_outliers : list of int
        For a fit above the stated noise: poses that stand out on a log scale (blunders,
        not the spread an error the model lacks leaves).
    repeat_spread : float
        The repeats' spread about their configurations' means in units of the stated noise,
        where it is significantly above it (0 otherwise): no model of the readings explains
        it.
    excess_mm, excess_mrad : float
        The RMS position (mm) and orientation (mrad) error beyond the stated noise of the
        better of the method's fit and the free fit (:func:`casadical.analysis.mistakes.excess`).
    size_ratio : float
        The calibrated robot's size over the nominal's (:func:`casadical.analysis.mistakes.size_ratio`).
    turned_axes : dict of int to float
        Joints (0-based) whose calibrated axis is turned beyond a quarter turn from the
        model's, with the angle (:func:`casadical.analysis.mistakes.turned_axes`).
    pose_position_mm, pose_orientation_rad : ndarray, shape (N,)
        The method's per-pose residual norms (orientation NaN where not measured).
    contacts_only : bool
        Every row is a contact with an instrument: nothing measures where the arm is.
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
    loose_axes: dict[int, float] = field(default_factory=dict)
    cross_validation: CrossValidation | None = None
    cross_validation_note: str = ""
    deferred_cross_validation: Deferred | None = None
    effects: list = field(default_factory=list)
    gross_outliers: list[int] = field(default_factory=list)
    repeat_spread: float = 0.0
    excess_mm: float = 0.0
    excess_mrad: float = 0.0
    size_ratio: float = 1.0
    turned_axes: dict[int, float] = field(default_factory=dict)
    pose_position_mm: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    pose_orientation_rad: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    contacts_only: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def converged(self) -> bool:
        """At an optimum of the model set, and the kept relations hold."""
        return self.stationary and self.kept

    def implausible(self, options: VerdictOptions) -> bool:
        """The residuals are beyond what errors a model lacks produce."""
        return max(self.excess_mm, self.excess_mrad) > options.plausible_mm


POOR_FIT_CAUSES = (
    "the stated noise is too optimistic (pass the instrument's figures: --noise-position, --noise-orientation), "
    "a declared relation is wrong, outliers, a local minimum (the start may be too far from the robot), "
    "or errors the model does not have (compliance, backlash, thermal drift)"
)


def above_noise(found: Findings, options: VerdictOptions) -> float:
    """The residuals' ratio to the stated noise that decides the fit test: the free fit's
    where relations are tested (a misfit that is not the relations' fault), else the
    method's; 0 when the fit matches the noise."""
    if found.relations is not None and found.free_sigma > options.fit_threshold:
        return found.free_sigma
    if found.fit.sigma_ratio > options.fit_threshold:
        return found.fit.sigma_ratio
    return 0.0


def _beside_text(test: RelationTest | None) -> str:
    """Where the relations pass only beside the effects the residual follows, that said."""
    if test is None or not test.explained_by:
        return ""
    return (
        f"the relation test rejects the relations alone (p = {test.p_value:.2g}) but not beside "
        f"{', '.join(test.explained_by)} (p = {test.p_value_with_effects:.2g}): the misfit is that effect's, not "
        "the relations'; "
    )


def _imprecise_above(above: float, p: Precision, context: str) -> str:
    """The ``imprecise`` message of a fit above the stated noise that nothing else fails."""
    return (
        f"the model explains the data to {above:.3g} times the stated noise ({context}), but these data determine "
        f"it too poorly over the joint ranges: {p.line()}; measure more poses, spread over the ranges (casadical "
        "design chooses them), or state the accuracy you need (--accuracy)"
    )


def _kind_text(cv: CrossValidation) -> str:
    """What the folds' consistency test says of the excess."""
    if cv.consistent:
        return (
            f"the folds predict new configurations as noise of that level would (consistency p = "
            f"{cv.consistency_p:.2g})"
        )
    return (
        f"the folds predict new configurations worse than the residuals (consistency p = {cv.consistency_p:.2g}): "
        "the excess is systematic, an error the model lacks"
    )


def _effects_text(found: Findings) -> str:
    """The effects the residual follows, grouped by what would help."""
    if not found.effects:
        return ""
    parts = []
    for kind in dict.fromkeys(e.kind for e in found.effects):
        group = [e for e in found.effects if e.kind == kind]
        named = ", ".join(f"{e.name} ({100 * e.share:.0f} % of it, p = {e.p_value:.2g})" for e in group)
        parts.append(f"{named}: {group[0].hint}")
    return "; the residual follows " + "; and ".join(parts)


_NO_EFFECT = (
    "; no effect casadical tests for (gravity torques, periodic joint errors) explains the residual: the stated "
    "noise may be optimistic (state the instrument's figures), or the error has another cause (thermal drift, "
    "backlash)"
)


def _model_limited(found: Findings, ratio: float, threshold: float) -> tuple[bool, str]:
    """Whether a fit above the stated noise is limited by what the model lacks and nothing
    else: no outliers, a method that fits by least squares where the free fit matches the
    noise, and new configurations predicted as well as the residuals say."""
    cv = found.cross_validation
    if not found.least_squares and found.free_sigma <= threshold:
        return False, (
            f"the free fit of the same data matches the noise (sigma ratio {found.free_sigma:.3g}): the excess is "
            f"the {found.method} method's own, whose fixed point is no least-squares fit (the explicit method "
            "fits the same relations by least squares)"
        )
    if found.repeat_spread:
        return False, (
            f"repeated configurations disagree among themselves by {found.repeat_spread:.3g} times the stated "
            "noise, which no model of the readings explains: the robot's repeatability (state it as the noise: "
            "casadical repeatability DATA, calibrate --noise-repeatability) or rows that measure different points "
            "under one name"
        )
    if found.gross_outliers:
        return False, f"outliers (poses {', '.join(map(str, found.gross_outliers[:8]))} stand out)"
    if found.contacts_only:
        # contacts fit distances from planes and spheres: a far start's local minimum fits
        # them to a few mm with the arm 100 mm and more wrong elsewhere (the paper's robot
        # from its nominal, by the constrained method), and folds of contacts see no more
        return False, (
            "contacts alone above their noise: a local minimum or an error the model lacks, which contacts cannot "
            "tell apart (they see distances from the instruments, not where the arm is); start from a nearer "
            "model, or add measured poses"
        )
    if cv is None:
        return False, found.cross_validation_note or "no cross-validation"
    # the folds' consistency test asks whether the excess is noise of a larger level (its
    # null); an error the model lacks is systematic and rejects it, which is no fault: the
    # accuracy reported is the cross-validated one, honest for new configurations either
    # way. Mistakes (beyond the plausibility bound) were refused before.
    return True, ""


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
    if off_size(found.size_ratio):
        return "poor-fit", (
            f"the calibrated robot is {found.size_ratio:.3g} times the size of the nominal (limit {SIZE_LIMIT:g} "
            "either way): a geometric model fits a scaled robot as well as the robot, so positions in another "
            "unit than mm (or a model file's lengths in another) fit, and only the size shows it"
        )
    above = above_noise(found, options)
    if above and found.implausible(options):
        return "poor-fit", (
            f"the residuals are {above:.3g} times the stated noise, {found.excess_mm:.3g} mm RMS beyond it"
            + (f" ({found.excess_mrad:.3g} mrad in orientation)" if found.excess_mrad > found.excess_mm else "")
            + f": more than errors a model lacks leave (compliance, gear and thermal errors: a few mm at the tool; "
            f"limit {options.plausible_mm:g} mm RMS), a mistake in the input, not an unmodelled effect"
        )
    # within the bound, reversed axes are the mistake (beyond it, a symptom of the one named)
    if found.turned_axes:
        joints = ", ".join(str(i + 1) for i in found.turned_axes)
        worst = max(found.turned_axes.values())
        return "poor-fit", (
            f"the calibrated robot's {'axis' if len(found.turned_axes) == 1 else 'axes'} {joints} "
            f"{'is' if len(found.turned_axes) == 1 else 'are'} turned up to "
            f"{worst:.3g} rad from the model's (limit a quarter turn): a calibration moves an axis by milliradians, "
            "so the data are fitted by reversed joints: a joint whose reading runs the other way from its axis in "
            "the model (negate the axis in the model file, or the column), or, several reversed, measured positions "
            "mirrored (one coordinate's sign flipped: a left-handed frame)"
        )
    limited, why_not = _model_limited(found, above, options.fit_threshold) if above else (False, "")
    if above and not limited and (found.gross_outliers or found.repeat_spread):
        # outliers spoil every later test, the relations' included
        return "poor-fit", (
            f"the residuals are {above:.3g} times the stated noise (threshold {options.fit_threshold:g}) and "
            f"{why_not}; usual causes: {POOR_FIT_CAUSES}"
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
    if above and limited:
        cv = found.cross_validation
        assert cv is not None
        if found.precision is not None and not found.precision.precise:
            return "imprecise", _imprecise_above(above, found.precision, f"its accuracy on new poses of the data's "
                                                 f"region: {cv.line()}")  # fmt: skip
        return "model-limited", (
            f"the model explains the data to {above:.3g} times the stated instrument noise and no better "
            f"(threshold {options.fit_threshold:g}; {found.excess_mm:.3g} mm RMS beyond it, within what errors a "
            f"model lacks leave); nothing else is wrong (no outliers, no bookkeeping mistake"
            f"{', the relations pass at the residuals' + chr(39) + ' level' if rel_test else ''}); "
            f"{_beside_text(rel_test)}"
            f"{_kind_text(cv)}; its accuracy on new poses is the cross-validated one: {cv.line()}"
            f"{_effects_text(found) or _NO_EFFECT}"
        )
    # too few configurations to fold, and that the only reason the fit is not model-limited
    too_few = found.cross_validation is None and found.cross_validation_note.startswith(TOO_FEW)
    if above and too_few and why_not == found.cross_validation_note:
        if found.precision is not None and not found.precision.precise:
            return "imprecise", _imprecise_above(above, found.precision, "too few configurations to cross-validate")
        return "unvalidated", (
            f"the model explains the data to {above:.3g} times the stated noise ({found.excess_mm:.3g} mm RMS beyond "
            f"it) and nothing else is wrong (no outliers, no bookkeeping mistake), but its accuracy on new poses "
            f"cannot be estimated: {found.cross_validation_note.split(': ', 1)[-1]} (every fold must leave "
            f"{MIN_REDUNDANCY:g} equations a direction){_effects_text(found)}; the model is usable, its residuals "
            "the only measure of it"
        )
    if above:
        return "poor-fit", (
            f"the residuals are {above:.3g} times the stated noise (threshold {options.fit_threshold:g}) and "
            f"{why_not}{_effects_text(found)}; usual causes: {POOR_FIT_CAUSES}"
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
    """``result`` with the held-out test attached. A usable model (``ok``, ``model-limited``)
    becomes ``poor-fit`` when its held-out rows are predicted significantly worse than its
    own residuals say (the F form of :class:`~casadical.result.PredictionTest`, level
    ``alpha``) by more than ``held_out_ratio``, when they call significantly for a change
    of the model of more than ``systematic_ratio`` times its spread (the part whose power
    grows with the held-out rows), or when a robust loss sets more than
    ``max_set_aside`` of them aside."""
    cv = result.cross_validation
    if cv is not None and cv.parts is not None and test.parts is not None:
        # the held-out configurations against the folds' own, by rank: worse than them by
        # more than held_out_ratio (the folds' level is an estimate, a few % optimistic)
        test = dataclasses.replace(test, rank_p_value=rank_p_value(test.parts, cv.parts, options.held_out_ratio))
    result = dataclasses.replace(result, prediction_test=test)
    if not result.usable:
        return result
    too_many = len(test.set_aside) > max(1, options.max_set_aside * test.rows)
    # two tests of one question at level alpha together (Bonferroni): the held-out
    # configurations against the cross-validation's own by rank where there is one
    # (exact whatever the spread of what the model lacks), else by F; and the change of
    # the model they call for
    level = options.alpha / 2
    ranked = np.isfinite(test.rank_p_value)
    p_worse = test.rank_p_value if ranked else test.f_p_value
    worse = p_worse < level and (ranked or test.f_ratio > options.held_out_ratio)
    moved = test.systematic_p_value < level and test.systematic_f > options.systematic_ratio
    if not (too_many or worse or moved or not np.isfinite(test.f_ratio)):
        return result
    if too_many:
        text = f"the robust loss sets aside {len(test.set_aside)} of the {test.rows} held-out rows"
    elif moved and not worse:
        text = (
            f"the held-out residuals call for a change of the model {np.sqrt(test.systematic_f):.3g} times its "
            f"predicted spread (F = {test.systematic_f:.3g} on {test.systematic_dof} and {test.f_dof} dof, p = "
            f"{test.systematic_p_value:.2g}), though their RMS is only {np.sqrt(test.f_ratio):.3g} times what the "
            "model's own data predict: the robot is not the one calibrated"
        )
    else:
        text = (
            f"the held-out residuals are {np.sqrt(test.f_ratio):.3g} times what the model's own data predict for "
            f"new poses ("
            + (
                f"rank test of the held-out configurations against {options.held_out_ratio:g} times the "
                f"cross-validation's, p = {p_worse:.2g}"
                if ranked
                else f"F = {test.f_ratio:.3g} on {test.dof} and {test.f_dof} dof, p = {test.f_p_value:.2g}"
            )
            + f"; {test.ratio:.3g} times the stated noise's prediction)"
        )
        cv = result.cross_validation
        if cv is not None and test.rms_mm is not None:
            text += (
                f"; the held-out RMS {test.rms_mm:.3g} mm against the cross-validated {cv.position_mm['rms']:.3g} mm"
            )
    own = result.message.split(": ", 1)[-1]
    # the chance of so large a difference on an unchanged robot: the deciding test's
    # p-value, times the two tests asked (their level is alpha together)
    p_decided = min([p for p, hit in ((p_worse, worse), (test.systematic_p_value, moved)) if hit], default=1.0)
    chance = (
        ""
        if too_many
        else f"; chance alone gives a difference this large to {min(1.0, 2 * p_decided):.2g} of held-out sets of an "
        f"unchanged robot (the test's level: {options.alpha:g}; measure another set to tell)"
    )
    message = f"poor-fit: {text}{chance}; usual causes: {PREDICTION_CAUSES}; on its own data: {own}"
    return dataclasses.replace(result, verdict="poor-fit", message=message)


def refusal(problem: Problem, method: str, gate_: Gate) -> str:
    """The message of a calibration the gate refuses (verdict ``unidentifiable``)."""
    if gate_.too_few:
        per_pose = int(problem.data.components.min())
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
