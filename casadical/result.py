"""What a method hands back (:class:`Solution`) and what a calibration returns
(:class:`Result`: the solution with its verdict)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from casadical.kinematics.model import Robot
from casadical.unknowns import Unknowns

Verdict = Literal["ok", "unidentifiable", "imprecise", "poor-fit", "relations-rejected", "not-converged"]
VERDICTS: tuple[str, ...] = (
    "ok",
    "model-limited",
    "unvalidated",
    "unidentifiable",
    "imprecise",
    "poor-fit",
    "relations-rejected",
    "not-converged",
)
"""Every verdict a result can carry, in the order summaries list them."""


class Deferred:
    """A value made when it is first read, once (a result's cross-validation, where the
    verdict does not need it: a caller that never reads it does not pay for it).

    Parameters
    ----------
    make : callable
        Makes the value, without arguments; dropped once it has (with what it holds).
    """

    def __init__(self, make: Callable[[], Any]) -> None:
        self._make: Callable[[], Any] | None = make
        self._value: Any = None
        self._lock = threading.Lock()

    def __call__(self) -> Any:
        """The value (made now if it has not been)."""
        with self._lock:
            if self._make is not None:
                self._value, self._make = self._make(), None
            return self._value

    def __reduce__(self) -> tuple[Any, tuple[Any]]:
        return _made, (self(),)  # pickled as its value


def _made(value: Any) -> Any:
    return value


@dataclass(frozen=True, eq=False, kw_only=True)
class Solution:
    """A method's raw outcome: where its solver stopped and what it said. No method
    decides on its own that it succeeded; :mod:`casadical.analysis.verdict` does.

    Attributes
    ----------
    method : str
    robot : Robot
    solver_converged : bool
        The solver's own stopping rule was met.
    status : str
        The solver's status (``"converged"``, ``"max_iterations"``, ``"stopped"`` by a
        stopping rule of the caller's, IPOPT's return status).
    message : str
    iterations : int
    cost_initial, cost_final : float
        ``0.5 * sum |r|^2`` of the weighted residuals at the start and the end.
    time_s : float
    multipliers : dict of str to float
        Lagrange multipliers of the constraint rows (explicit method only).
    least_squares : bool
        False when the model is not a least-squares optimum over its model set (the
        projection method's fixed point): no covariance is reported then.
    """

    method: str
    robot: Robot
    solver_converged: bool
    status: str
    message: str
    iterations: int
    cost_initial: float
    cost_final: float
    time_s: float
    multipliers: dict[str, float] = field(default_factory=dict)
    least_squares: bool = True


@dataclass(frozen=True, kw_only=True)
class FitTest:
    """The final cost against its expectation under the stated noise.

    ``chi2 = sum |r|^2`` (twice the cost), ``dof = m - p`` (residuals minus identified
    parameters), ``p_value = P(chi2_dof > chi2)``, ``sigma_ratio = sqrt(chi2 / dof)``: the
    a-posteriori noise over the stated noise.
    """

    chi2: float
    dof: int
    p_value: float
    sigma_ratio: float

    def as_dict(self) -> dict[str, float]:
        return {"chi2": self.chi2, "dof": self.dof, "p_value": self.p_value, "sigma_ratio": self.sigma_ratio}


@dataclass(frozen=True, kw_only=True)
class RelationTest:
    """Do the data accept the relations the method kept?

    ``statistic`` is the likelihood-ratio statistic ``2 (cost_kept - cost_free)`` against a
    free fit of the same data, on ``dof`` degrees of freedom (the difference of the
    identified dimensions). ``p_value`` is its F-test form, with the noise estimated from
    the free fit (valid when the stated noise is wrong); ``chi2_p_value`` trusts the stated
    noise. When it rejects (``p_value`` below ``alpha``), ``per_relation`` holds, for each
    relation, its own test at the free fit (Wald statistic, degrees of freedom, p-value, and
    the p-value Holm-adjusted over the relations), and ``rejected`` the relations whose own
    adjusted p-value is below ``alpha``: it may be empty while the set is rejected
    (:attr:`jointly_only`), for the relations' statistics are correlated and do not add up
    to the joint one. Where the free fit is above the noise and follows an effect
    (:mod:`casadical.analysis.effects`), the test is made again with that effect in both
    models (``p_value_with_effects``); if it then passes, the misfit is the effect's, not
    the relations', and ``explained_by`` names it.
    """

    statistic: float
    dof: int
    p_value: float
    chi2_p_value: float
    per_relation: dict[str, tuple[float, int, float, float]]
    rejected: list[str]
    alpha: float = 0.01
    explained_by: tuple[str, ...] = ()
    p_value_with_effects: float = float("nan")

    @property
    def rejects(self) -> bool:
        """The data reject the kept relations as a set, and no effect the residual follows
        explains the rejection (:attr:`explained_by`)."""
        return bool(self.p_value < self.alpha) and not self.explained_by

    @property
    def jointly_only(self) -> bool:
        """The set is rejected while no single relation's own test rejects it."""
        return self.rejects and not self.rejected

    def as_dict(self) -> dict[str, Any]:
        return {
            "statistic": self.statistic,
            "dof": self.dof,
            "p_value": self.p_value,
            "chi2_p_value": self.chi2_p_value,
            "alpha": self.alpha,
            "rejects": self.rejects,
            "rejected": list(self.rejected),
            "explained_by": list(self.explained_by),
            "p_value_with_effects": self.p_value_with_effects,
            "per_relation": {
                k: {"statistic": s, "dof": d, "p_value": p, "p_adjusted": a}
                for k, (s, d, p, a) in self.per_relation.items()
            },
        }

    def line(self) -> str:
        """The test in words: statistic, dof, p-value, the relations rejected."""
        out = f"statistic {self.statistic:.4g} on {self.dof} dof, p = {self.p_value:.3g}; "
        if self.jointly_only:
            k = min(self.per_relation, key=lambda k: self.per_relation[k][3], default=None)
            best = f"; smallest Holm-adjusted p {self.per_relation[k][3]:.2g}, {k}" if k else ""
            return out + f"rejected as a set, no relation on its own{best}"
        return out + f"rejected: {', '.join(self.rejected) or 'none'}"


@dataclass(frozen=True, kw_only=True)
class PredictionTest:
    """Do held-out measurements agree with what the calibrated model predicts?

    Each held-out residual is predicted to spread by the stated noise plus the model's own
    uncertainty at that pose (``J C J^T``, ``C`` the result's covariance), so
    ``statistic = r^T (I + J C J^T)^-1 r`` (weighted residuals ``r``) is chi-square on
    ``dof`` (the residuals counted) when the model is right and the noise is as stated.
    ``ratio = sqrt(statistic / dof)`` is to the prediction what ``sigma_ratio`` is to the
    fit; ``set_aside`` are held-out rows (0-based) a robust loss leaves out of the test;
    ``rms_mm`` is the RMS distance of the held-out positions from the model's (rows
    counted). ``f_ratio = (statistic / dof) / (reference / f_dof)`` compares the held-out
    rows with what the model's own data predict for new poses, whatever the stated noise
    (the reference: the cross-validation's held-out statistic, or the fit test's chi-square
    without one): ``F(dof, f_dof)``-distributed for a model that predicts the held-out poses
    as it predicts its own left-out configurations, with p-value ``f_p_value``. The
    statistic splits into the held-out rows' own least-squares residual and
    ``systematic``: the parameter change those rows call for against its spread,
    chi-square on ``systematic_dof`` (the directions they determine); its F form
    ``systematic_f`` (p-value ``systematic_p_value``) is the test of a changed robot whose
    power grows with the held-out rows, where the whole statistic's ratio is diluted by
    them. ``parts`` are the statistic per residual component of each held-out
    configuration; ``rank_p_value`` the one-sided rank test (Mann-Whitney) of them against
    the cross-validation's own (:attr:`CrossValidation.parts`): exact whatever the spread
    of the errors a model lacks over its configurations.
    """

    statistic: float
    dof: int
    p_value: float
    ratio: float
    rows: int
    set_aside: list[int] = field(default_factory=list)
    with_covariance: bool = True
    rms_mm: float | None = None
    f_ratio: float = float("nan")
    f_dof: int = 0
    f_p_value: float = float("nan")
    systematic: float = 0.0
    systematic_dof: int = 0
    systematic_f: float = float("nan")
    systematic_p_value: float = 1.0
    parts: NDArray[np.float64] | None = None
    rank_p_value: float = float("nan")

    def as_dict(self) -> dict[str, Any]:
        return {
            "rms_mm": self.rms_mm,
            "rank_p_value": self.rank_p_value,
            "f_ratio": self.f_ratio,
            "f_dof": self.f_dof,
            "f_p_value": self.f_p_value,
            "systematic": self.systematic,
            "systematic_dof": self.systematic_dof,
            "systematic_f": self.systematic_f,
            "systematic_p_value": self.systematic_p_value,
            "statistic": self.statistic,
            "dof": self.dof,
            "p_value": self.p_value,
            "ratio": self.ratio,
            "rows": self.rows,
            "set_aside": list(self.set_aside),
            "with_covariance": self.with_covariance,
        }

    def line(self) -> str:
        """The test in words."""
        out = (
            f"held-out residuals {self.ratio:.3g} times the prediction (statistic {self.statistic:.4g} on "
            f"{self.dof} dof, p = {self.p_value:.3g}) over {self.rows} rows"
        )
        if self.set_aside:
            out += f"; rows {', '.join(map(str, self.set_aside))} set aside by the robust loss"
        if not self.with_covariance:
            out += "; the noise alone (this method has no covariance)"
        return out


@dataclass(frozen=True, eq=False, kw_only=True)
class Result:
    """Outcome of a calibration, with its verdict.

    Attributes
    ----------
    method : str
    robot : Robot
        The calibrated model (the start model when the verdict is ``unidentifiable``).
    verdict : {"ok", "model-limited", "unidentifiable", "imprecise", "poor-fit", "relations-rejected", "not-converged"}
        Whether the answer can be trusted; ``message`` says why in words.
    converged : bool
        The model passed casadical's own optimality test: a Gauss-Newton step in the
        method's model set would lower the cost by less than ``1e-6`` of it, and the kept
        relations hold within the model's tolerance. Not the solver's claim (``status``).
    status : str
        The solver's own status.
    message : str
    iterations : int
    cost_initial, cost_final : float
    residual_position_mm, residual_orientation_rad : ndarray, shape (N,)
        Per-pose residual norms at the end (orientation NaN for position-only poses).
    normalized_residuals : ndarray, shape (N,)
        Per pose, the RMS of its weighted residuals (in units of the stated noise).
    outliers : list of int
        Poses (0-based rows) whose normalised residual stands out (robust z-score).
    relation_angle_rad, relation_distance_mm : float
        Largest angle and largest distance by which the kept relations are broken.
    time_s : float
    covariance : ndarray, shape (k, k)
        Covariance of the parameters under the *stated* noise, in the Adjoint-error
        coordinates named by ``parameter_names`` (the same for every method); singular
        where the model set or the data leave directions fixed. Empty for the projection
        method.
    parameter_names : list of str
    unobserved : list of str
        Parameters the kind of measurement cannot see (held at their start values).
    unidentified : list of str
        Parameters these data do not determine (verdict ``unidentifiable``).
    fit : FitTest or None
    relations_test : RelationTest or None
        None for a method that keeps no relation.
    relations : tuple of Relation
        The relations the method kept (after dropping redundant ones).
    multipliers : dict of str to float
    notes : list of str
        What the front end did on the way (relations dropped, start projected, ...).
    downweighted : list of int
        Rows (0-based) the robust loss down-weighted (final weight below 0.5).
    loss : str
        The loss the fit minimised (``"linear"``: least squares).
    residual_unit : str
        The unit of the position residuals: mm, or px for a camera's rows.
    prediction_test : PredictionTest or None
        The test on held-out measurements, when ``calibrate`` was given some
        (``validation=``); a model that fails it is ``poor-fit``.
    unknowns : Unknowns
        What the fit solved for (it names the coordinates of ``covariance``) and held.
    precision : Precision or None
        How accurate the data make the model over the joint ranges, predicted from the
        covariance (:mod:`casadical.analysis.precision`); None when nothing was fitted.
    undetermined : list of str
        Coordinates the data do not see at the solution's geometry; the front end holds
        them and solves again (they are then listed in ``unobserved``).
    loose_axes : dict of int to float
        Joints (0-based) whose axis direction the data determine worse than
        :data:`~casadical.analysis.precision.LOOSE_AXIS_RAD`, and that standard deviation
        (rad, at the residuals' noise); the front end turns them back to the start's
        directions, holds them and solves again where the method can hold them.
    cross_validation : CrossValidation or None
        The accuracy on new configurations, from the data's own folds
        (:mod:`casadical.analysis.crossval`); None where the data are too few (the message
        says so) or it was not asked for. Where the verdict did not need it (residuals at
        the stated noise) it is made when first read (a property over the field
        ``_cross_validation``: a value, None, or a :class:`Deferred`).
    effects : list of Effect
        For a fit above the stated noise: what its residuals follow
        (:mod:`casadical.analysis.effects`).
    implausible : bool
        The residuals are beyond what errors a model lacks produce
        (:data:`casadical.analysis.mistakes.PLAUSIBLE_MM`): a mistake in the input.
    mistakes : list of Mistake
        For such a fit, the bookkeeping mistakes whose correction the data bear out
        (:mod:`casadical.analysis.mistakes`), best first.
    compliance : ComplianceReport or None
        With ``Unknowns(compliance=True)``: the coefficients, the deflections over the
        data and the nested test against the fit without compliance
        (:mod:`casadical.analysis.compliance`).
    """

    method: str
    robot: Robot
    verdict: str
    converged: bool
    status: str
    message: str
    iterations: int
    cost_initial: float
    cost_final: float
    residual_position_mm: NDArray[np.float64]
    residual_orientation_rad: NDArray[np.float64]
    normalized_residuals: NDArray[np.float64]
    outliers: list[int]
    relation_angle_rad: float
    relation_distance_mm: float
    time_s: float
    covariance: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    parameter_names: list[str] = field(default_factory=list)
    unobserved: list[str] = field(default_factory=list)
    unidentified: list[str] = field(default_factory=list)
    fit: FitTest | None = None
    relations_test: RelationTest | None = None
    relations: tuple = ()
    multipliers: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    downweighted: list[int] = field(default_factory=list)
    loss: str = "linear"
    residual_unit: str = "mm"
    prediction_test: PredictionTest | None = None
    unknowns: Unknowns = field(default_factory=Unknowns)
    precision: Any = None
    undetermined: list[str] = field(default_factory=list)
    loose_axes: dict[int, float] = field(default_factory=dict)
    _cross_validation: Any = field(default=None, repr=False)
    effects: list = field(default_factory=list)
    implausible: bool = False
    mistakes: list = field(default_factory=list)
    compliance: Any = None

    def _finite(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return x[np.isfinite(x)]

    @property
    def cross_validation(self) -> Any:
        """The cross-validation (made now where it was deferred)."""
        v = self._cross_validation
        return v() if isinstance(v, Deferred) else v

    @property
    def ok(self) -> bool:
        """True only for verdict ``ok``."""
        return self.verdict == "ok"

    @property
    def sigma_ratio(self) -> float:
        """A-posteriori noise over the stated noise (NaN when not computed)."""
        return self.fit.sigma_ratio if self.fit is not None else float("nan")

    @property
    def covariance_scaled(self) -> NDArray[np.float64]:
        """The covariance scaled by the noise the residuals show, ``sigma_ratio^2``
        times :attr:`covariance`: the one to use when the stated noise is doubtful."""
        if self.fit is None or not np.isfinite(self.fit.sigma_ratio):
            return self.covariance
        return self.covariance * self.fit.sigma_ratio**2

    @property
    def rms_position_mm(self) -> float:
        """RMS of the per-pose position residuals."""
        return float(np.sqrt(np.mean(self.residual_position_mm**2)))

    @property
    def rms_position_kept_mm(self) -> float:
        """RMS of the position residuals of the rows the robust loss did not down-weight
        (all rows where it down-weighted none)."""
        keep = np.ones(self.residual_position_mm.size, bool)
        keep[[i for i in self.downweighted if 0 <= i < keep.size]] = False
        return float(np.sqrt(np.mean(self.residual_position_mm[keep] ** 2))) if keep.any() else 0.0

    @property
    def max_position_mm(self) -> float:
        """Largest per-pose position residual."""
        return float(np.max(self.residual_position_mm))

    @property
    def rms_orientation_rad(self) -> float:
        """RMS of the per-pose orientation residuals (poses with an orientation)."""
        o = self._finite(self.residual_orientation_rad)
        return float(np.sqrt(np.mean(o**2))) if o.size else 0.0

    @property
    def max_orientation_rad(self) -> float:
        """Largest per-pose orientation residual."""
        o = self._finite(self.residual_orientation_rad)
        return float(o.max()) if o.size else 0.0

    def standard_deviations(self, scaled: bool = False) -> dict[str, float]:
        """Standard deviation of each parameter (``scaled``: by the estimated noise)."""
        c = self.covariance_scaled if scaled else self.covariance
        return dict(zip(self.parameter_names, np.sqrt(np.clip(np.diag(c), 0, None)).tolist()))

    def summary(self) -> dict[str, Any]:
        """The JSON-ready summary that ``casadical calibrate --json`` prints."""
        out: dict[str, Any] = {
            "method": self.method,
            "verdict": self.verdict,
            "converged": self.converged,
            "status": self.status,
            "message": self.message,
            "iterations": self.iterations,
            "cost_initial": self.cost_initial,
            "cost_final": self.cost_final,
            "rms_position_mm": self.rms_position_mm,
            "max_position_mm": self.max_position_mm,
            "residual_unit": self.residual_unit,
            "rms_orientation_rad": self.rms_orientation_rad,
            "max_orientation_rad": self.max_orientation_rad,
            "relation_angle_rad": self.relation_angle_rad,
            "relation_distance_mm": self.relation_distance_mm,
            "relations": [r.label() for r in self.relations],
            "time_s": self.time_s,
            "parameters": len(self.parameter_names),
            "unobserved": list(self.unobserved),
            "unidentified": list(self.unidentified),
            "fit": self.fit.as_dict() if self.fit else None,
            "outliers": list(self.outliers),
            "loss": self.loss,
            "downweighted": list(self.downweighted),
            "notes": list(self.notes),
            "multipliers": self.multipliers,
            "standard_deviations": self.standard_deviations(),
            "standard_deviations_scaled": self.standard_deviations(scaled=True),
        }
        if self.relations_test is not None:
            out["relations_test"] = self.relations_test.as_dict()
        if self.prediction_test is not None:
            out["prediction_test"] = self.prediction_test.as_dict()
        if self.precision is not None:
            out["precision"] = self.precision.as_dict()
        if self.compliance is not None:
            out["compliance"] = self.compliance.as_dict()
        out["cross_validation"] = None if self.cross_validation is None else self.cross_validation.as_dict()
        out["effects"] = [e.as_dict() for e in self.effects]
        out["implausible"] = self.implausible
        out["mistakes"] = [m.as_dict() for m in self.mistakes]
        return out

    @property
    def usable(self) -> bool:
        """The model can be used: ``ok``, ``model-limited`` (its accuracy is the
        cross-validated one) or ``unvalidated`` (too few configurations to say)."""
        return self.verdict in ("ok", "model-limited", "unvalidated")
