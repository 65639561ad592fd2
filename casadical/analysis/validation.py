"""Validation statistics of a model on measurements (held-out or from another file).

Position and orientation errors are taken per measured row (each target of each pose),
model minus measured, in the measurement frame: they depend on the model's ``base``
(its registration). The distance error (after ISO 9283's distance accuracy) needs no
registration: for pairs of rows that measured the same target, the measured distance
between the two positions against the model's.

:func:`prediction_test` judges held-out measurements against what a calibration result
predicts for them: the stated noise plus the result's own uncertainty at those poses.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import chdtrc, fdtrc

from casadical.analysis.robust import DOWNWEIGHTED, Loss
from casadical.coordinates.jacobian import free_basis, weighted_jacobian
from casadical.data.measurements import Measurements, NoiseModel, groups_by_readings, row_poses
from casadical.data.metrics import pose_residuals
from casadical.errors import CalibrationError
from casadical.kinematics.model import Robot
from casadical.problem import Problem
from casadical.result import PredictionTest, Result
from casadical.unknowns import Unknowns

MAX_PAIRS = 200_000
"""Most pairs the distance error uses; beyond it a seeded random sample of pairs."""


def error_stats(x: NDArray[np.float64]) -> dict[str, float]:
    """Mean, rms, std, 95th percentile and max of errors ``x`` (N,), NaN for none."""
    if x.size == 0:
        return {
            "mean": float("nan"),
            "rms": float("nan"),
            "std": float("nan"),
            "p95": float("nan"),
            "max": float("nan"),
        }
    return {
        "mean": float(x.mean()),
        "rms": float(np.sqrt(np.mean(x * x))),
        "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
        "p95": float(np.percentile(x, 95)),
        "max": float(x.max()),
    }


def _pairs(data: Measurements, rng: np.random.Generator) -> tuple[NDArray[np.int_], NDArray[np.int_]]:
    """Pairs of rows (i < j) that measured the same target, at most :data:`MAX_PAIRS`: all
    of them where they are fewer, else a seeded sample drawn without forming them all
    (2 000 000 rows have 2e12 pairs)."""
    groups = [np.flatnonzero(data.target == t) for t in np.unique(data.target)]
    sizes = np.array([g.size * (g.size - 1) // 2 for g in groups], dtype=float)
    if sizes.sum() <= MAX_PAIRS:
        first, second = [], []
        for rows in groups:
            i, j = np.triu_indices(rows.size, 1)
            first.append(rows[i])
            second.append(rows[j])
        return np.concatenate(first), np.concatenate(second)
    # a sample: per pair, a target in proportion to its pairs, then two of its rows
    which = rng.choice(len(groups), MAX_PAIRS, p=sizes / sizes.sum())
    a, b = np.empty(MAX_PAIRS, int), np.empty(MAX_PAIRS, int)
    for t in np.unique(which):
        rows, k = groups[t], np.flatnonzero(which == t)
        i = rng.integers(0, rows.size, k.size)
        j = (i + rng.integers(1, rows.size, k.size)) % rows.size  # never i itself
        a[k], b[k] = rows[np.minimum(i, j)], rows[np.maximum(i, j)]
    return a, b


@dataclass(frozen=True)
class Validation:
    """How well a model predicts measurements.

    Attributes
    ----------
    poses, rows : int
        Distinct poses (configurations), and measured rows (a pose per target).
    position_mm : dict
        ``mean, rms, std, p95, max`` of the rows' position errors, mm.
    orientation_mrad : dict or None
        The same for the orientation errors (rows with an orientation), mrad.
    distance_mm : dict
        ``mean, rms, max`` of the distance errors and the number of ``pairs``.
    position_errors_mm : ndarray, shape (rows,)
    """

    poses: int
    rows: int
    position_mm: dict[str, float]
    orientation_mrad: dict[str, float] | None
    distance_mm: dict[str, float]
    position_errors_mm: NDArray[np.float64]

    def as_dict(self) -> dict[str, Any]:
        """The JSON object of ``casadical validate``."""
        return {
            "poses": self.poses,
            "rows": self.rows,
            "position_mm": self.position_mm,
            "orientation_mrad": self.orientation_mrad,
            "distance_mm": self.distance_mm,
        }

    def lines(self) -> list[str]:
        """The statistics as text."""
        p = self.position_mm
        out = [
            f"{self.poses} poses ({self.rows} rows): position error mean {p['mean']:.4g}, rms {p['rms']:.4g}, "
            f"std {p['std']:.4g}, p95 {p['p95']:.4g}, max {p['max']:.4g} mm"
        ]
        if self.orientation_mrad is not None:
            o = self.orientation_mrad
            out.append(
                f"  orientation error mean {o['mean']:.4g}, rms {o['rms']:.4g}, std {o['std']:.4g}, "
                f"p95 {o['p95']:.4g}, max {o['max']:.4g} mrad"
            )
        d = self.distance_mm
        out.append(
            f"  distance error (pairs of poses, no registration) mean {d['mean']:.4g}, rms {d['rms']:.4g}, "
            f"max {d['max']:.4g} mm over {d['pairs']} pairs"
        )
        return out


def validate(model: Robot, data: Measurements, seed: int = 0) -> Validation:
    """Validation statistics of ``model`` (with its base and targets) on ``data``."""
    dp, dr = pose_residuals(model, data)
    o = dr[data.has_orientation] * 1e3
    g = row_poses(model, data)
    a, b = _pairs(data, np.random.default_rng(seed))
    measured = np.linalg.norm(data.position[a] - data.position[b], axis=1)
    modelled = np.linalg.norm(g[a, :3, 3] - g[b, :3, 3], axis=1)
    e = np.abs(measured - modelled)
    distance = {
        "mean": float(e.mean()) if e.size else float("nan"),
        "rms": float(np.sqrt(np.mean(e * e))) if e.size else float("nan"),
        "max": float(e.max()) if e.size else float("nan"),
        "pairs": int(e.size),
    }
    return Validation(
        int(np.unique(data.pose_groups()).size),
        data.n_poses,
        error_stats(dp),
        error_stats(o) if o.size else None,
        distance,
        dp,
    )


def holdout_split(
    data: Measurements, fraction: float, rng: np.random.Generator
) -> tuple[NDArray[np.int_], NDArray[np.int_]]:
    """Rows to calibrate with and rows held out: whole poses (all targets of a pose
    together), ``round(fraction * poses)`` of them, at least one on each side.

    Returns
    -------
    fit, held : ndarray of int
        Row indices.
    """
    groups = data.pose_groups()
    n = int(groups.max()) + 1
    k = int(round(fraction * n))
    if not 0 < fraction < 1 or k < 1 or k >= n:
        raise CalibrationError(f"--holdout: a fraction of {fraction} of {n} poses leaves no pose on one side")
    held_poses = rng.choice(n, k, replace=False)
    held = np.isin(groups, held_poses)
    return np.flatnonzero(~held), np.flatnonzero(held)


def repeated_rows(data: Measurements, held: Measurements) -> int:
    """Rows of ``held`` that repeat a row of ``data``: the same joint readings (to 1e-9)
    and the same target. A held-out set of repeats is no independent check."""

    def keys(d: Measurements) -> list[tuple]:
        names = [d.target_names[t] if t >= 0 else None for t in d.target]
        return [(tuple(np.round(m, 9)), name) for m, name in zip(d.motor, names)]

    seen = set(keys(data))
    return sum(k in seen for k in keys(held))


def prediction_test(
    robot: Robot,
    covariance: NDArray[np.float64] | None,
    data: Measurements,
    noise: NoiseModel,
    *,
    unknowns: Unknowns | None = None,
    loss: str | Loss = "linear",
) -> PredictionTest:
    """Test held-out measurements against a calibrated model's prediction.

    A held-out weighted residual ``r`` (model minus measured, in units of the stated
    noise) of a model whose parameters have covariance ``C`` is, to first order,
    ``N(0, I + J C J^T)`` with ``J`` the weighted free-basis Jacobian at those poses: the
    noise of the new measurement plus the model's error there. The statistic
    ``r^T (I + J C J^T)^-1 r`` is computed with ``C = L L^T`` as
    ``r^T r - b^T (I + A^T A)^-1 b``, ``A = J L``, ``b = A^T r``: no matrix of the size
    of the data. With a robust loss, rows the loss would down-weight are set aside.

    Parameters
    ----------
    robot : Robot
        The calibrated model, in the frame of ``data``.
    covariance : ndarray, shape (k, k), or None
        The result's covariance in its Adjoint-error coordinates (``Result.covariance``);
        None or empty: the noise alone.
    data : Measurements
        The held-out measurements.
    noise : NoiseModel
    unknowns : Unknowns, optional
        What the calibration calibrated (it sets the coordinates of ``covariance``).
    loss : str or Loss
        The calibration's robust loss.

    Returns
    -------
    PredictionTest
    """
    loss = Loss.of(loss)
    unknowns = (unknowns or Unknowns()).replace(hold=frozenset())  # the covariance spans every coordinate
    problem = Problem(nominal=robot, data=data, noise=noise, unknowns=unknowns)
    basis = free_basis(robot, problem)
    r, J = weighted_jacobian(robot, problem, basis)
    components = 3 + 3 * data.has_orientation.astype(int)
    counted = np.ones(data.n_poses, bool)
    if loss.robust:
        counted = loss.weights(r.reshape(-1, 6), components) >= DOWNWEIGHTED
    keep = np.repeat(counted, 6)
    r, J = r[keep], J[keep]
    dof = int(components[counted].sum())
    statistic = float(r @ r)
    systematic, systematic_dof = 0.0, 0
    kept = data.subset(np.flatnonzero(counted))  # the rows the test counts
    z = r  # (I + J C J^T)^-1 r: r^T z is the statistic, row by row
    with_covariance = covariance is not None and np.size(covariance) > 0
    if with_covariance:
        C = np.asarray(covariance, dtype=float)
        if C.shape != (basis.k, basis.k):
            raise CalibrationError(
                f"covariance: shape {C.shape}, expected ({basis.k}, {basis.k}) for this model's coordinates"
            )
        e, V = np.linalg.eigh(0.5 * (C + C.T))
        live = e > 1e-12 * max(float(e.max(initial=0.0)), 1e-300)
        A = J @ (V[:, live] * np.sqrt(e[live]))
        # in the eigenbasis of A^T A (mu): the statistic is the residual of the held-out
        # rows' own least-squares fit of a parameter change, plus that change's distance
        # from zero against its spread, sum (v_i^T b)^2 / (mu_i (mu_i + 1)): the part a
        # changed robot shows in, chi-square on the directions the rows determine
        mu, W = np.linalg.eigh(A.T @ A)
        c = W.T @ (A.T @ r)
        seen = mu > 1e-9 * max(float(mu.max(initial=0.0)), 1e-300)
        statistic -= float(np.sum(c**2 / (1.0 + mu)))
        z = r - A @ (W @ (c / (1.0 + mu)))
        # the parameter change the rows call for, with each repeated configuration counted
        # once: its repeats share what the model lacks there, which noise-like weighting
        # would count ten times over ten repeats (25 % of same-session sets poor-fit)
        once = np.repeat(1.0 / np.sqrt(_repeat_counts(robot, kept)), 6)
        if np.any(once < 1.0):
            mu, W = np.linalg.eigh((A * once[:, None]).T @ (A * once[:, None]))
            c = W.T @ ((A * once[:, None]).T @ (r * once))
            seen = mu > 1e-9 * max(float(mu.max(initial=0.0)), 1e-300)
        systematic = float(np.sum(c[seen] ** 2 / (mu[seen] * (mu[seen] + 1.0))))
        systematic_dof = int(seen.sum())
    ratio = float(np.sqrt(statistic / dof)) if dof else float("nan")
    parts = configuration_parts(robot, kept, (r * z).reshape(-1, 6).sum(axis=1))
    g = row_poses(robot, data)
    err = np.linalg.norm(g[:, :3, 3] - data.position, axis=1)[counted]
    return PredictionTest(
        statistic=statistic,
        dof=dof,
        p_value=float(chdtrc(dof, statistic)) if dof else float("nan"),
        ratio=ratio,
        rows=data.n_poses,
        set_aside=[int(i) for i in np.flatnonzero(~counted)],
        with_covariance=with_covariance,
        rms_mm=float(np.sqrt(np.mean(err**2))) if err.size else float("nan"),
        systematic=systematic,
        systematic_dof=systematic_dof,
        parts=parts,
    )


def _repeat_counts(robot: Robot, data: Measurements) -> NDArray[np.float64]:
    """Per row, how many rows repeat its configuration and target (1 for a row of its own)."""
    if data.n_poses == 0:
        return np.ones(0)
    groups = groups_by_readings(data, robot.commanded(data.motor), robot.rotational)
    return np.bincount(groups)[groups].astype(float)


def configuration_parts(robot: Robot, data: Measurements, per_row: NDArray[np.float64]) -> NDArray[np.float64]:
    """A statistic's part per residual component of each configuration of ``data`` (the
    rows of every target and every repeat of one configuration together), from its part
    per row ``per_row`` (N,)."""
    if data.n_poses == 0:
        return np.zeros(0)
    groups = groups_by_readings(data, robot.commanded(data.motor), robot.rotational, by_target=False)
    components = 3 + 3 * data.has_orientation.astype(int)
    return np.bincount(groups, per_row) / np.bincount(groups, components)


def rank_p_value(held: NDArray[np.float64], reference: NDArray[np.float64], ratio: float = 1.0) -> float:
    """One-sided p-value that ``held`` configurations' parts are larger than ``ratio``
    times the ``reference``'s (the Mann-Whitney rank test): exact under exchangeable
    configurations at ``ratio`` 1, whatever the distribution of a part; ``ratio`` above
    1 tests for parts worse than the reference by more than that factor."""
    if held.size == 0 or reference.size == 0:
        return float("nan")
    from scipy.stats import mannwhitneyu

    return float(mannwhitneyu(held, ratio * reference, alternative="greater").pvalue)


def held_out_test(
    result: Result,
    data: Measurements,
    held: Measurements,
    noise: NoiseModel,
    *,
    loss: str | Loss = "linear",
    frame_dof: int = 0,
) -> tuple[PredictionTest, list[str]]:
    """:func:`prediction_test` of a calibration ``result`` (fitted to ``data``) on
    ``held``, all in the calibration's base frame (``frame_dof``: degrees of freedom a
    registration of ``held`` of its own took), and notes on what it could not judge:
    held-out orientations when the data left the tool's orientation unobserved (they are
    left out), held-out rows that repeat calibration rows."""
    notes = []
    if held.has_orientation.any() and any(u.startswith("tool.w") for u in result.unobserved):
        # the model cannot predict what its data did not determine
        held = dataclasses.replace(held, has_orientation=np.zeros(held.n_poses, bool))
        notes.append(
            "the prediction test leaves the held-out orientations out: the calibration data (positions only) do "
            "not determine the tool's orientation"
        )
    repeats = repeated_rows(data, held)
    if repeats:
        notes.append(
            f"{repeats} of the {held.n_poses} held-out rows repeat calibration rows (the same joint readings): the "
            "prediction test is no independent check of them"
        )
    test = prediction_test(
        result.robot,
        result.covariance,
        held,
        noise,
        unknowns=result.unknowns,
        loss=loss,
    )
    if frame_dof:
        test = dataclasses.replace(test, dof=max(test.dof - frame_dof, 1))
    fit, cv = result.fit, result.cross_validation
    if fit is not None and fit.dof > 0 and test.dof > 0:
        # against what the model's own data say of new poses, not the stated noise: the
        # cross-validation's held-out statistic where there is one (errors a model lacks
        # make new poses worse than its residuals), else the fit's; the whole statistic,
        # and its systematic part alone, which does not dilute
        ref, ref_dof = (cv.statistic, cv.dof) if cv is not None else (fit.chi2, fit.dof)
        s2 = max(ref / ref_dof, 1e-300)
        # the reference is an estimate: where errors a model lacks vary between
        # configurations, both levels have fewer effective degrees of freedom than
        # components (the folds' dispersion), and the parameters a set of held-out rows
        # calls for spread wider than noise of that level makes them (the folds' inflation)
        phi = cv.dispersion if cv is not None else 1.0
        kappa = cv.inflation if cv is not None else 1.0
        nu_ref, nu_test = ref_dof / phi, test.dof / phi
        f = (test.statistic / test.dof) / s2
        fs = (test.systematic / test.systematic_dof) / s2 / kappa if test.systematic_dof else float("nan")
        test = dataclasses.replace(
            test,
            f_ratio=f,
            f_dof=ref_dof,
            f_p_value=float(fdtrc(nu_test, nu_ref, f)),
            systematic_f=fs,
            systematic_p_value=float(fdtrc(test.systematic_dof / phi, nu_ref, fs)) if test.systematic_dof else 1.0,
        )
    return test, notes
