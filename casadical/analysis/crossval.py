"""How accurate a calibrated model is on poses it has not seen, from its own data: k-fold
cross-validation over whole configurations.

The configurations (a pose measured at several targets, or repeated, is one) are dealt
into ``k`` folds by a seeded permutation. Each fold is left out in turn and the model
refitted to the others in the method's model set, from the full fit, by one Gauss-Newton
step: the normal equations of the other folds are the full ones minus the fold's, so a
fold costs a small factorisation, not a solve (to second order in the fold's influence,
the refitted optimum; ``tests/test_crossval.py`` compares it with refits by the method).
The refitted model is then evaluated exactly on the fold: position and orientation
errors, and its weighted residuals against what the model's own uncertainty there and the
stated noise predict (:func:`casadical.analysis.validation.prediction_test`'s statistic).

Two numbers come out: the accuracy on new poses (the errors' RMS, 95th percentile and
maximum, as ``casadical validate`` words them), and whether it is consistent with the
in-sample residuals: the F test of the held-out statistic per degree of freedom against the
fit's chi-square per degree of freedom, ``F(dof_cv, dof_fit)`` when the residuals are what
the model's error is (noise or not). A model that predicts new configurations much worse
than its residuals say (too many parameters for the data, an effect tied to single
configurations) fails it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import fdtrc

from casadical.analysis.gate import MIN_REDUNDANCY
from casadical.analysis.robust import DOWNWEIGHTED
from casadical.analysis.validation import error_stats
from casadical.coordinates.jacobian import apply_step, free_basis
from casadical.data.metrics import pose_residuals
from casadical.kinematics.model import Robot
from casadical.problem import Problem, weighted_residuals

FOLDS = 5
"""Folds of the cross-validation."""

CV_ALPHA = 1e-3
"""Level of the consistency test (held-out against in-sample)."""


@dataclass(frozen=True)
class CrossValidation:
    """The cross-validated accuracy of a calibration.

    Attributes
    ----------
    folds : int
    rows : int
        Held-out rows evaluated (a robust loss' set-aside rows left out).
    position_mm : dict
        ``mean, rms, std, p95, max`` of the held-out position errors, mm.
    orientation_mrad : dict or None
        The same for the orientation errors, mrad (rows with an orientation).
    statistic : float
        The held-out weighted residuals against their prediction (model uncertainty plus
        stated noise), summed over the folds.
    dof : int
        The residual components counted.
    ratio : float
        ``sqrt(statistic / dof)``: the held-out residuals over what the stated noise and
        the model's uncertainty predict (1 for a model that is right at the stated noise).
    in_sample_ratio : float
        The fit's sigma ratio.
    consistency_p : float
        The F test's p-value of the held-out ratio against the in-sample one.
    """

    folds: int
    rows: int
    position_mm: dict[str, float]
    orientation_mrad: dict[str, float] | None
    statistic: float
    dof: int
    ratio: float
    in_sample_ratio: float
    consistency_p: float

    @property
    def consistent(self) -> bool:
        """New configurations are predicted as well as the residuals say (level :data:`CV_ALPHA`)."""
        return self.consistency_p >= CV_ALPHA

    def as_dict(self) -> dict[str, Any]:
        return {
            "folds": self.folds,
            "rows": self.rows,
            "position_mm": self.position_mm,
            "orientation_mrad": self.orientation_mrad,
            "statistic": self.statistic,
            "dof": self.dof,
            "ratio": self.ratio,
            "in_sample_ratio": self.in_sample_ratio,
            "consistency_p": self.consistency_p,
            "consistent": self.consistent,
        }

    def line(self) -> str:
        """The accuracy in words."""
        p = self.position_mm
        out = (
            f"cross-validated ({self.folds} folds by configuration) position error RMS {p['rms']:.3g} mm, "
            f"p95 {p['p95']:.3g} mm, max {p['max']:.3g} mm"
        )
        if self.orientation_mrad is not None:
            out += f", orientation RMS {self.orientation_mrad['rms']:.3g} mrad"
        return out + f" ({self.ratio:.3g} times what the stated noise predicts)"


def configuration_groups(problem: Problem) -> NDArray[np.int_]:
    """A configuration number per row: repeats and the targets of one pose together."""
    if problem.repeats is not None:
        return problem.repeats.group
    return problem.data.pose_groups()


def cross_validate(
    problem: Problem,
    robot: Robot,
    J: NDArray[np.float64],
    r: NDArray[np.float64],
    T: NDArray[np.float64],
    chi2_fit: float,
    dof_fit: int,
    folds: int = FOLDS,
    seed: int = 0,
) -> tuple[CrossValidation | None, str]:
    """The cross-validation of the fit ``robot`` (module docstring), from its weighted
    residuals ``r`` (6N) and free-basis Jacobian ``J`` (6N, k), the model set ``T`` (k, d)
    and the fit test's chi-square and dof; or None and why."""
    groups = configuration_groups(problem)
    G = int(groups.max()) + 1 if groups.size else 0
    k = min(folds, G)
    if k < 2 or dof_fit <= 0:
        return None, f"too few configurations ({G}) to cross-validate"
    fold_of = np.random.default_rng(seed).permutation(G) % k
    row_fold = fold_of[groups]
    A = J @ T
    s = np.linalg.norm(A, axis=0)
    s = np.where(s > 1e-12 * max(float(s.max(initial=0.0)), 1e-300), s, np.inf)
    As = A / s
    H, g = As.T @ As, As.T @ r
    w_full = np.linalg.eigvalsh(H)
    rank = int(np.sum(w_full > 1e-10 * max(float(w_full.max(initial=0.0)), 1e-300)))
    basis = free_basis(robot, problem)
    data, noise = problem.data, problem.noise
    counted = np.ones(data.n_poses, bool) if problem.weights is None else problem.weights >= DOWNWEIGHTED
    statistic, dof = 0.0, 0
    dps, drs = [], []
    for f in range(k):
        rows = np.flatnonzero(row_fold == f)
        six = (6 * rows[:, None] + np.arange(6)).reshape(-1)
        Af, rf = As[six], r[six]
        w, V = np.linalg.eigh(H - Af.T @ Af)
        live = w > 1e-10 * max(float(w.max(initial=0.0)), 1e-300)
        equations = 3 * (data.n_poses - rows.size) + 3 * (data.has_orientation.sum() - data.has_orientation[rows].sum())
        if equations < MIN_REDUNDANCY * rank:
            return None, (
                f"too few configurations to cross-validate: a fold of {k} leaves {equations} equations for "
                f"{rank} directions (at least {MIN_REDUNDANCY:g} per direction)"
            )
        if live.sum() < rank:
            return None, (
                f"the configurations left out by a fold of {k} carry directions the others do not determine: "
                "too few configurations to cross-validate"
            )
        Vl, wl = V[:, live], w[live]
        step = -(Vl @ ((Vl.T @ (g - Af.T @ rf)) / wl))
        model = apply_step(robot, basis, T @ (step / s))
        held = data.subset(rows[counted[rows]])
        if held.n_poses == 0:
            continue
        res, _ = weighted_residuals(model, held, noise)
        rr = res.reshape(-1)
        # the prediction: the stated noise plus the fold model's uncertainty, A_f C A_f^T
        keep = np.repeat(counted[rows], 6)
        B = Af[keep] @ (Vl / np.sqrt(wl))
        b = B.T @ rr
        statistic += float(rr @ rr) - float(b @ np.linalg.solve(np.eye(B.shape[1]) + B.T @ B, b))
        dof += int(3 * held.n_poses + 3 * held.has_orientation.sum())
        dp, dr = pose_residuals(model, held)
        dps.append(dp)
        drs.append(dr[held.has_orientation])
    if dof == 0:
        return None, "no held-out row to evaluate"
    dp, dr = np.concatenate(dps), np.concatenate(drs) * 1e3
    ratio = float(np.sqrt(statistic / dof))
    F = (statistic / dof) / max(chi2_fit / dof_fit, 1e-300)
    cv = CrossValidation(
        folds=k,
        rows=int(dp.size),
        position_mm=error_stats(dp),
        orientation_mrad=error_stats(dr) if dr.size else None,
        statistic=statistic,
        dof=dof,
        ratio=ratio,
        in_sample_ratio=float(np.sqrt(chi2_fit / dof_fit)),
        consistency_p=float(fdtrc(dof, dof_fit, F)),
    )
    return cv, ""
