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
in-sample residuals: the ratio ``R`` of the held-out statistic to the fit's chi-square
(:func:`consistency_p_value`).

The two share the data: to first order the held-out statistic is
``chi2 + sum_f y_f^T (I - C_f)^{-1} y_f`` with ``y_f = Q_f^T r_f`` (``Q`` an orthonormal
basis of the fit's weighted Jacobian, ``Q_f`` its rows in fold ``f``, ``C_f = Q_f^T Q_f``),
so ``R - 1`` is a ratio of two quadratic forms in the same residuals, not an F ratio of
independent ones (an F reference is 5 to 12 times too wide and never rejects). Its null
distribution, for residuals that are Gaussian noise of any level about a right model, is
derived exactly (module :func:`consistency_p_value`: the eigenvalues of the folds'
``k p x k p`` covariance of ``y`` and Imhof's formula), so that its p-values are uniform.
A model that predicts new configurations worse than its residuals say (too many parameters
for the data, an effect tied to single configurations, a fit pulled by a few) fails it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import quad

from casadical.analysis.gate import MIN_REDUNDANCY
from casadical.analysis.robust import DOWNWEIGHTED
from casadical.analysis.validation import error_stats
from casadical.coordinates.jacobian import StepBasis, apply_step, free_basis, weighted_jacobian_times
from casadical.data.instruments import fitted_geometry
from casadical.data.measurements import groups_by_readings, row_poses
from casadical.data.metrics import pose_residuals, residual_unit
from casadical.errors import CalibrationError
from casadical.kinematics.model import Robot
from casadical.problem import Problem, weighted_residuals

FOLDS = 5
"""Folds of the cross-validation."""

CV_ALPHA = 1e-3
"""Level of the consistency test (held-out against in-sample)."""

TOO_FEW = "too few configurations to cross-validate"
"""How a note begins where the data are too few to cross-validate (the verdict's cue)."""


def configurations_needed(rank: int, equations_per_configuration: float, folds: int = FOLDS) -> int:
    """The fewest configurations whose folds each leave :data:`MIN_REDUNDANCY` equations a
    direction of a model set of ``rank`` directions (and every direction seen twice)."""
    e = max(equations_per_configuration, 1e-300)
    G = folds
    while G - -(-G // folds) < MIN_REDUNDANCY * rank / e or G < 2 * folds:
        G += 1
    return G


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
        The p-value of the held-out statistic's excess over the fit's chi-square
        (:func:`consistency_p_value`).
    dispersion : float
        The spread of the held-out statistic's per-configuration parts over what noise of
        its level gives (1 for noise; errors a model lacks vary between configurations):
        the held-out test counts ``dof / dispersion`` effective degrees of freedom.
    inflation : float
        The excess over its null mean (at least 1): how much more the folds' models move
        than noise of the residuals' level moves them, the factor by which errors a
        model lacks widen its parameters' spread.
    parts : ndarray, shape (G,)
        The held-out statistic per residual component of each configuration: what a new
        configuration's part is compared with (the held-out test's rank test).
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
    dispersion: float = 1.0
    inflation: float = 1.0
    parts: NDArray[np.float64] | None = None
    unit: str = "mm"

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
            "dispersion": self.dispersion,
            "inflation": self.inflation,
        }

    def line(self) -> str:
        """The accuracy in words."""
        p = self.position_mm
        out = (
            f"cross-validated ({self.folds} folds by configuration) position error RMS {p['rms']:.3g} {self.unit}, "
            f"p95 {p['p95']:.3g} {self.unit}, max {p['max']:.3g} {self.unit}"
        )
        if self.orientation_mrad is not None:
            out += f", orientation RMS {self.orientation_mrad['rms']:.3g} mrad"
        return out + f" ({self.ratio:.3g} times what the stated noise predicts)"


# Gauss-Kronrod 7/15 (QUADPACK's qk15): the Kronrod nodes on [0, 1] from the middle out,
# the 15-point weights, and the 7-point Gauss weights at the odd ones
_XK = np.array(
    [
        0.991455371120812639206854697526329,
        0.949107912342758524526189684047851,
        0.864864423359769072789712788640926,
        0.741531185599394439863864773280788,
        0.586087235467691130294144838258730,
        0.405845151377397166906606412076961,
        0.207784955007898467600689403773245,
    ]
)
_WK = np.array(
    [
        0.022935322010529224963732008058970,
        0.063092092629978553290700663189204,
        0.104790010322250183839876322541518,
        0.140653259715525918745189590510238,
        0.169004726639267902826583426598550,
        0.190350578064785409913256402421014,
        0.204432940075298892414161999234649,
    ]
)
_WK0 = 0.209482141084727828012999174891714
_WG = np.array(
    [
        0.129484966168869693270611432679082,
        0.279705391489276667901467771423780,
        0.381830050505118944950369775488975,
    ]
)
_WG0 = 0.417959183673469387755102040816327
KRONROD_NODES = np.concatenate([-_XK, [0.0], _XK[::-1]])
"""The 15 nodes of the Gauss-Kronrod rule on [-1, 1], ascending."""
KRONROD_WEIGHTS = np.concatenate([_WK, [_WK0], _WK[::-1]])
"""Their 15-point weights."""
GAUSS_WEIGHTS = np.zeros(15)
"""The embedded 7-point Gauss rule's weights on the same nodes (zero at the Kronrod-only ones)."""
GAUSS_WEIGHTS[[1, 3, 5]] = _WG
GAUSS_WEIGHTS[7] = _WG0
GAUSS_WEIGHTS[[13, 11, 9]] = _WG


def _imhof_integrand(u: NDArray[np.float64], lams: NDArray[np.float64], mult: NDArray[np.float64]):
    """Imhof's ``sin(theta(u)) / (u rho(u))`` at the points ``u`` (> 0), all at once."""
    lu = u[:, None] * lams[None, :]
    theta = 0.5 * (np.arctan(lu) @ mult)
    log_rho = 0.25 * (np.log1p(lu * lu) @ mult)
    return np.sin(theta) * np.exp(-log_rho) / u  # exp(-x): no overflow far out


def _imhof_sf(lams: NDArray[np.float64], mult: NDArray[np.float64], tol: float = 1e-11) -> float:
    """``P(sum_i lams_i chi2(mult_i) > 0)`` by Imhof's (1961) inversion formula.

    The integral over ``u`` in ``[0, inf)`` is taken on ``u = s t / (1 - t)``, ``t`` in
    ``[0, 1)`` (``s`` the weights' RMS reciprocal: where the integrand changes), by an
    adaptive Gauss-Kronrod 7/15 rule that evaluates every interval of a round in one call
    (a Python call a point cost most of a cross-validation), to ``tol`` absolute; a
    form of few degrees of freedom (a slow tail) or a round limit hands it to QUADPACK.
    """
    total_mult = float(mult.sum())
    if total_mult < 6 or not np.any(lams):
        return _imhof_sf_quad(lams, mult)
    s = 1.0 / np.sqrt(float(mult @ lams**2) / total_mult)
    lo = np.linspace(0.0, 1.0, 9)[:-1]
    width = np.full(8, 0.125)
    value = error = 0.0
    for _ in range(40):
        half = 0.5 * width
        t = (lo + half)[:, None] + half[:, None] * KRONROD_NODES[None, :]  # (intervals, 15)
        u = s * t / (1.0 - t)
        g = (_imhof_integrand(u.reshape(-1), lams, mult) * (s / (1.0 - t.reshape(-1)) ** 2)).reshape(t.shape)
        K, G = half * (g @ KRONROD_WEIGHTS), half * (g @ GAUSS_WEIGHTS)
        err = np.abs(K - G)
        if error + err.sum() <= tol:
            value += K.sum()
            return float(min(max(0.5 + value / np.pi, 0.0), 1.0))
        # intervals whose error is within their share of the tolerance are kept; the others halved
        split = err > 0.5 * tol * width
        value += K[~split].sum()
        error += err[~split].sum()
        lo = np.concatenate([lo[split], lo[split] + half[split]])
        width = np.concatenate([half[split], half[split]])
        if lo.size > 4096:
            break
    return _imhof_sf_quad(lams, mult)


def _imhof_sf_quad(lams: NDArray[np.float64], mult: NDArray[np.float64]) -> float:
    """:func:`_imhof_sf` by QUADPACK's infinite-range rule, one point at a time."""

    def integrand(u: float) -> float:
        return float(_imhof_integrand(np.array([u]), lams, mult)[0])

    val, _ = quad(integrand, 0.0, np.inf, limit=400)
    return float(min(max(0.5 + val / np.pi, 0.0), 1.0))


def consistency_p_value(C: list[NDArray[np.float64]], excess: float, m: int) -> tuple[float, float]:
    """The probability, for Gaussian residuals about a right model, that the held-out
    statistic exceeds the fit's chi-square by the fraction ``excess`` or more, and the
    excess expected then (its null mean).

    Parameters
    ----------
    C : list of ndarray, shape (p, p)
        Per fold, ``Q_f^T Q_f``: ``Q`` (M, p) an orthonormal basis of the fit's weighted
        Jacobian in the model set, ``Q_f`` its fold's rows (from each fold's normal
        equations, so that ``Q`` itself is never formed).
    excess : float
        ``R - 1`` observed: held-out statistic over the fit's chi-square, less one.
    m : int
        Degrees of freedom of the chi-square (``M - p``).

    Returns
    -------
    p_value, null_mean : float

    Notes
    -----
    ``R - 1 = y^T G y / |r|^2`` with ``y = (Q_f^T r_f)_f``, ``G = diag((I - C_f)^{-1})``
    and ``r = P e`` the residuals (``P = I - Q Q^T``). Under the null ``e`` is white, so
    ``cov(y) = Z^T P Z = diag(C_f) - [C_f][C_g]^T`` (``Z`` the folds' rows of ``Q``); with
    ``mu`` the eigenvalues of ``G^(1/2) cov(y) G^(1/2)`` (at most ``k p`` of them), the
    event ``R - 1 > t`` is ``sum_j (mu_j - t) u_j^2 - t chi2(m - k p) > 0``: a weighted sum
    of chi-squares, evaluated by Imhof's formula. Exact for a linear model; to first order
    for the fit's Jacobian.
    """
    p = C[0].shape[0]
    k = len(C)
    M = -np.vstack(C) @ np.vstack(C).T
    Gh = np.zeros((k * p, k * p))
    for f, Cf in enumerate(C):
        blk = slice(f * p, (f + 1) * p)
        M[blk, blk] += Cf
        w, V = np.linalg.eigh(np.eye(p) - Cf)
        Gh[blk, blk] = (V / np.sqrt(np.maximum(w, 1e-12))) @ V.T  # (I - C_f)^(-1/2)
    # the form lives on the m-dimensional range of P: at most m of the k p eigenvalues are
    # not zero, and the directions beyond them carry -excess alone
    mu = np.sort(np.linalg.eigvalsh(Gh @ M @ Gh))[::-1][: max(m, 0)]
    rest = m - mu.size
    lams = np.concatenate([mu - excess, [-excess] if rest > 0 else []])
    mult = np.concatenate([np.ones(mu.size), [rest] if rest > 0 else []])
    null_mean = float(mu.sum()) / max(m, 1)
    if excess <= 0:
        return 1.0, null_mean
    return _imhof_sf(lams, mult), null_mean


def configuration_groups(problem: Problem) -> NDArray[np.int_]:
    """A configuration number per row: every row at one configuration's readings (all its
    targets, all its repeats) together, so that no fold holds part of a configuration its
    other folds have seen (a leak that makes the folds too optimistic)."""
    robot = problem.nominal
    data = problem.data
    groups = groups_by_readings(data, robot.commanded(data.motor), robot.rotational, by_target=False)
    # a length's pair is one measurement: its two configurations in one fold
    for g, inst in enumerate(data.instruments):
        if inst.kind == "length":
            for a, b in np.flatnonzero(data.instrument == g).reshape(-1, 2):
                groups[groups == groups[b]] = groups[a]
    _, groups = np.unique(groups, return_inverse=True)
    return groups.reshape(-1)


def _dispersion(parts: list[tuple[NDArray[np.float64], NDArray[np.float64]]]) -> float:
    """The variance of the held-out statistic's level (its sum over its components),
    estimated from the configurations' parts, over what noise of that level gives
    (``2 level^2 / components``): a design effect, 1 for noise, at least 1."""
    s = np.sum([p[0] for p in parts], axis=0)
    d = np.sum([p[1] for p in parts], axis=0)
    live = d > 0
    s, d = s[live], d[live]
    G = s.size
    if G < 2:
        return 1.0
    level = s.sum() / d.sum()
    var = G / (G - 1) * np.sum((s - level * d) ** 2) / d.sum() ** 2
    return float(max(1.0, var / (2 * level**2 / d.sum())))


def _configuration_parts(parts: list[tuple[NDArray[np.float64], NDArray[np.float64]]]) -> NDArray[np.float64]:
    """Each configuration's part of the held-out statistic per residual component."""
    s = np.sum([p[0] for p in parts], axis=0)
    d = np.sum([p[1] for p in parts], axis=0)
    return s[d > 0] / d[d > 0]


def _empty(data) -> int:
    """Residual components that are always zero (the orientation of position-only rows, a
    contact's beyond its own) and the instruments' unknowns fitted with every model."""
    taken = sum(i.unknowns for i, rows in zip(data.instruments, data.instrument_rows()) if rows.size)
    return 6 * data.n_poses - int(data.components.sum()) + taken


def _fold_product(
    problem: Problem, robot: Robot, basis: StepBasis, rows: NDArray[np.int_], M: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The weighted free-basis Jacobian's rows (6 per pose) of some poses times ``M``, with
    the problem's cost weights, as :func:`weighted_jacobian_times` makes them for all."""
    w = problem.cost_weights
    part = Problem(
        nominal=problem.nominal,
        data=problem.data.subset(rows),
        noise=problem.noise,
        unknowns=problem.unknowns,
        relations=(),
        weights=None if w is None else w[rows],
    )
    return weighted_jacobian_times(robot, part, basis, M)


def _trained_geometry(problem: Problem, model: Robot, train: NDArray[np.int_]) -> list[NDArray[np.float64]]:
    """Each instrument's geometry fitted at ``model`` to the training rows (its held rows
    are then predicted, not fitted); an instrument without training rows keeps its fit to
    all rows."""
    data, w = problem.data, problem.cost_weights
    frames = row_poses(model, data)
    groups = data.instrument_rows()
    out = []
    for inst, rows in zip(data.instruments, groups):
        use = np.intersect1d(rows, train) if np.intersect1d(rows, train).size >= 4 else rows
        if not rows.size:
            out.append(np.zeros(0))
            continue
        try:
            out.append(fitted_geometry(inst, frames[use], None if w is None else w[use], data.position[use]))
        except CalibrationError:  # a camera whose training rows hold no whole image
            out.append(fitted_geometry(inst, frames[rows], None if w is None else w[rows], data.position[rows]))
    return out


def cross_validate(
    problem: Problem,
    robot: Robot,
    J: NDArray[np.float64] | None,
    r: NDArray[np.float64],
    T: NDArray[np.float64],
    chi2_fit: float,
    dof_fit: int,
    folds: int = FOLDS,
    seed: int = 0,
    *,
    R: NDArray[np.float64],
    rq: NDArray[np.float64],
) -> tuple[CrossValidation | None, str]:
    """The cross-validation of the fit ``robot`` (module docstring), from its weighted
    residuals ``r`` (6N) and free-basis Jacobian ``J`` (6N, k) with its triangular factor
    ``R`` and ``Q^T r`` (``rq``), the model set ``T`` (k, d) and the fit test's chi-square
    and dof; or None and why. ``J`` None: each fold's rows of it are made when the fold is
    left out (one fold's rows held at a time, each row evaluated once)."""
    groups = configuration_groups(problem)
    G = int(groups.max()) + 1 if groups.size else 0
    k = min(folds, G)
    per = int(problem.data.components.sum()) / max(G, 1)
    if k < 2 or dof_fit <= 0:
        need = configurations_needed(T.shape[1], per, folds)
        return None, f"{TOO_FEW}: {G} configurations, about {need} would do"
    fold_of = np.random.default_rng(seed).permutation(G) % k
    row_fold = fold_of[groups]
    # the model set's scaled Jacobian As = J T / s only fold by fold: its normal equations
    # come from J's triangular factor (J^T J = R^T R, J^T r = R^T Q^T r)
    RT = R @ T
    s = np.linalg.norm(RT, axis=0)
    s = np.where(s > 1e-12 * max(float(s.max(initial=0.0)), 1e-300), s, np.inf)
    RTs = RT / s
    H, g = RTs.T @ RTs, RTs.T @ rq
    w_full, V_full = np.linalg.eigh(H)
    w_live = w_full > 1e-10 * max(float(w_full.max(initial=0.0)), 1e-300)
    rank = int(np.sum(w_live))
    basis = free_basis(robot, problem)
    data, noise = problem.data, problem.noise
    counted = np.ones(data.n_poses, bool) if problem.weights is None else problem.weights >= DOWNWEIGHTED
    statistic, dof, chi2_counted = 0.0, 0, 0.0
    dps, drs, grams, parts = [], [], [], []
    for f in range(k):
        rows = np.flatnonzero(row_fold == f)
        six = (6 * rows[:, None] + np.arange(6)).reshape(-1)
        Af = _fold_product(problem, robot, basis, rows, T / s) if J is None else (J[six] @ T) / s
        rf = r[six]
        grams.append(Af.T @ Af)
        w, V = np.linalg.eigh(H - grams[-1])
        live = w > 1e-10 * max(float(w.max(initial=0.0)), 1e-300)
        equations = int(data.components.sum() - data.components[rows].sum())
        if equations < MIN_REDUNDANCY * rank:
            return None, (
                f"{TOO_FEW}: a fold of {k} leaves {equations} equations for {rank} directions (at least "
                f"{MIN_REDUNDANCY:g} per direction); {G} configurations, about "
                f"{configurations_needed(rank, per, folds)} would do"
            )
        if live.sum() < rank:
            return None, (
                f"{TOO_FEW}: the configurations left out by a fold of {k} carry directions the others do not "
                f"determine; {G} configurations, about {configurations_needed(rank, per, folds)} would do"
            )
        Vl, wl = V[:, live], w[live]
        step = -(Vl @ ((Vl.T @ (g - Af.T @ rf)) / wl))
        model = apply_step(robot, basis, T @ (step / s))
        held = data.subset(rows[counted[rows]])
        if held.n_poses == 0:
            del Af
            continue
        # a held contact is judged against its instrument as the other folds' rows put it
        geos = _trained_geometry(problem, model, np.flatnonzero(row_fold != f)) if data.contacts else None
        tool = model.forward_kinematics(held.motor, held.payload)  # once for both residuals
        res, _ = weighted_residuals(model, held, noise, poses=tool, geometries=geos)
        rr = res.reshape(-1)
        # the prediction: the stated noise plus the fold model's uncertainty, A_f C A_f^T
        keep = np.repeat(counted[rows], 6)
        # with B = A_k X, X = V_l / sqrt(w_l): (I + B B^T)^-1 rr = rr - B (I + B^T B)^-1 B^T rr,
        # from A_k's Gram matrix and products with it (B itself is never formed)
        Ak = Af if keep.all() else Af[keep]
        X = Vl / np.sqrt(wl)
        BtB = X.T @ ((grams[-1] if Ak is Af else Ak.T @ Ak) @ X)
        z = rr - Ak @ (X @ np.linalg.solve(np.eye(X.shape[1]) + BtB, X.T @ (Ak.T @ rr)))
        statistic += float(rr @ z)
        # each configuration's part of it (rows' rr z summed), with its components
        per_row = (rr * z).reshape(-1, 6).sum(axis=1)
        kept = rows[counted[rows]]
        g_of = groups[kept]
        n_comp = data.components[kept]
        parts.append((np.bincount(g_of, per_row, G), np.bincount(g_of, n_comp, G)))
        own = r[six][keep]
        chi2_counted += float(own @ own)
        dof += int(held.components.sum())
        dp, dr = pose_residuals(model, held, geos, tool)
        dps.append(dp)
        drs.append(dr[held.has_orientation])
        del Af, Ak, z  # one fold's rows at a time
    if dof == 0:
        return None, "no held-out row to evaluate"
    dp, dr = np.concatenate(dps), np.concatenate(drs) * 1e3
    ratio = float(np.sqrt(statistic / dof))
    # Q = As M is an orthonormal basis of the fit's Jacobian: Q_f^T Q_f = M^T (As_f^T As_f) M
    M = V_full[:, w_live] / np.sqrt(w_full[w_live])
    C = [M.T @ Gf @ M for Gf in grams]
    # the held-out statistic against the fit's chi-square of the same (counted) rows
    excess = statistic / max(chi2_counted, 1e-300) - 1.0
    p_value, null_mean = consistency_p_value(C, excess, int(r.size) - M.shape[1] - _empty(data))
    cv = CrossValidation(
        folds=k,
        rows=int(dp.size),
        position_mm=error_stats(dp),
        orientation_mrad=error_stats(dr) if dr.size else None,
        statistic=statistic,
        dof=dof,
        ratio=ratio,
        in_sample_ratio=float(np.sqrt(chi2_fit / dof_fit)),
        consistency_p=p_value,
        dispersion=_dispersion(parts),
        parts=_configuration_parts(parts),
        inflation=max(1.0, excess / null_mean) if null_mean > 0 else 1.0,
        unit=residual_unit(data),
    )
    return cv, ""
