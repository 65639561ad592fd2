"""Statistics of a study's rows: the summary, paired comparisons, the paper's claims."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from casadical.result import VERDICTS
from casadical.study.config import StudyConfig
from casadical.study.trial import Row

SIGNIFICANCE = 0.01
"""Wilcoxon p-value below which a paired difference counts as shown."""

NEARLY_SAME = 0.10
"""Relative size of the median paired difference under which two methods count as nearly
the same."""


def _series(rows: list[Row], model: str, method: str) -> dict[int, float]:
    return {r.trial: r.max_mm for r in rows if r.model == model and r.method == method}


def summary(rows: list[Row], config: StudyConfig) -> dict[str, dict[str, dict[str, float]]]:
    """``summary[model][method]``: statistics of the per-trial max and mean errors (mm)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for model in config.actual:
        out[model] = {}
        for method in ("nominal", *config.labels):
            sel = [r for r in rows if r.model == model and r.method == method]
            if not sel:
                continue
            mx = np.array([r.max_mm for r in sel])
            mn = np.array([r.mean_mm for r in sel])
            out[model][method] = {
                "trials": len(sel),
                "median_max_mm": float(np.median(mx)),
                "mean_max_mm": float(np.mean(mx)),
                "p90_max_mm": float(np.percentile(mx, 90)),
                "median_mean_mm": float(np.median(mn)),
                "mean_mean_mm": float(np.mean(mn)),
                "converged_fraction": float(np.mean([r.converged for r in sel])),
            }
            if method != "nominal":
                # every verdict the rows hold, the known ones first: none dropped from the sum
                names = VERDICTS + tuple(sorted({r.verdict for r in sel} - set(VERDICTS)))
                share = {v: float(np.mean([r.verdict == v for r in sel])) for v in names}
                out[model][method]["verdicts"] = {v: f for v, f in share.items() if f > 0}
    return out


@dataclass(frozen=True)
class Paired:
    """A paired comparison of method ``a`` against ``b`` on the same trials (per-trial max
    error): positive differences mean ``a`` is worse."""

    model: str
    a: str
    b: str
    trials: int
    median_difference_mm: float
    relative_median_difference: float
    a_wins: float  # fraction of trials where a has the smaller error
    p_value: float

    def as_dict(self) -> dict[str, Any]:
        return self.__dict__.copy()


def paired(rows: list[Row], model: str, a: str, b: str) -> Paired:
    """Median of ``a - b``, ``a``'s win rate, and the two-sided Wilcoxon signed-rank p-value."""
    sa, sb = _series(rows, model, a), _series(rows, model, b)
    trials = sorted(set(sa) & set(sb))
    xa = np.array([sa[t] for t in trials])
    xb = np.array([sb[t] for t in trials])
    d = xa - xb
    if len(trials) < 2 or np.all(d == 0):
        p = 1.0
    else:
        from scipy.stats import wilcoxon  # here: scipy.stats costs a study's workers 0.7 s of import

        p = float(wilcoxon(xa, xb, zero_method="zsplit").pvalue)
    med = float(np.median(d)) if d.size else math.nan
    return Paired(
        model,
        a,
        b,
        len(trials),
        med,
        med / float(np.median(xb)) if d.size else math.nan,
        float(np.mean(xa < xb)) if d.size else math.nan,
        p,
    )


@dataclass(frozen=True)
class Verdict:
    """One of the paper's claims, tested on the run's data."""

    claim: str
    statement: str
    supported: bool
    evidence: list[Paired]
    paper_claims_it: bool


def _better(p: Paired) -> bool:
    """``a`` better than ``b``: a smaller median paired error, significantly."""
    return p.median_difference_mm < 0 and p.p_value < SIGNIFICANCE


def verdicts(rows: list[Row], config: StudyConfig) -> list[Verdict]:
    """Each claim with the paired statistics that decide it, computed from the rows."""
    methods = [m for m in config.methods]
    models = list(config.actual)
    out = []

    def add(claim: str, statement: str, evidence: list[Paired], ok: bool) -> None:
        out.append(Verdict(claim, statement, ok, evidence, claim in config.claims))

    ev = [paired(rows, mo, m, "nominal") for mo in models for m in methods]
    add(
        "calibration_reduces_error",
        "Calibration reduces the error greatly (every method's median error is "
        "below 1% of the nominal model's, in every trial pair significantly)",
        ev,
        all(_better(p) and p.relative_median_difference < -0.99 for p in ev),
    )
    # the relation-keeping least-squares fit: the constrained method, or where its basis
    # rules do not reach (a Panda, an iiwa) the explicit method, which finds the same optimum
    kept = "constrained" if "constrained" in methods else "explicit" if "explicit" in methods else None
    named = "constrained" if kept == "constrained" else "constrained (explicit)"
    if "strict" in models and kept:
        others = [m for m in methods if m not in ("constrained", "explicit")]
        ev = [paired(rows, "strict", kept, m) for m in others]
        add(
            "strict_constrained_best",
            f"Strict model: the {named} method is the best",
            ev,
            bool(ev) and all(_better(p) for p in ev),
        )
    if "relax" in models and kept and "free" in methods:
        ev = [paired(rows, "relax", "free", kept)]
        add(
            "relax_free_better_than_constrained",
            f"Relax model: the free method is better than the {named} method",
            ev,
            _better(ev[0]),
        )
    if "projection" in methods:
        others = [m for m in methods if m != "projection"]
        ev = [paired(rows, mo, m, "projection") for mo in models for m in others]
        add(
            "projection_worst",
            "The projection method is always the worst",
            ev,
            bool(ev) and all(_better(p) for p in ev),
        )
    if kept and "projection" in methods:
        ev = [paired(rows, mo, "projection", kept) for mo in models]
        add(
            "constrained_projection_nearly_same",
            f"{named.capitalize()} and projection methods perform nearly the same "
            f"(median paired difference within {NEARLY_SAME:.0%})",
            ev,
            all(abs(p.relative_median_difference) < NEARLY_SAME for p in ev),
        )
    return out


def spread_dof(variances: np.ndarray, draws: int) -> float:
    """Degrees of freedom of a Monte Carlo spread's square: the sum of the sample variances
    of ``draws`` draws of a Gaussian vector whose covariance has the eigenvalues
    ``variances`` (k,) is a weighted sum of chi-squares, taken as one chi-square of the same
    mean and variance (Satterthwaite): ``(draws - 1) (sum l)^2 / sum l^2``. One dominant
    direction leaves about ``draws - 1`` of them, however many directions there are."""
    lam = np.clip(np.asarray(variances, dtype=float), 0.0, None)
    total = float(lam.sum())
    return (draws - 1) * total**2 / float(np.sum(lam**2)) if total > 0 else math.nan


def spread_ratio_range(variances: np.ndarray, draws: int, level: float = 0.95) -> tuple[float, float]:
    """Where a Monte Carlo spread (the RMS of ``draws`` draws' sample standard deviations)
    over its predicted RMS falls with probability ``level`` when the prediction is right:
    ``sqrt(chi2_d(p) / d)`` at the two tails, ``d`` of :func:`spread_dof`. A ratio outside
    says the covariance is not the draws'; a range wider than a target says the draws are
    too few to tell."""
    from scipy.stats import chi2  # here: scipy.stats costs a study's workers 0.7 s of import

    d = spread_dof(variances, draws)
    if not np.isfinite(d):
        return math.nan, math.nan
    tail = (1.0 - level) / 2.0
    return float(np.sqrt(chi2.ppf(tail, d) / d)), float(np.sqrt(chi2.ppf(1.0 - tail, d) / d))


def median_times_ms(rows: list[Row]) -> dict[tuple[str, str], float]:
    """Median solve time per (model, method), ms: kept out of the summary, which must not
    depend on the machine or the number of workers."""
    keys = {(r.model, r.method) for r in rows}
    return {k: float(np.median([r.time_s for r in rows if (r.model, r.method) == k]) * 1000) for k in keys}


def report_markdown(
    config: StudyConfig,
    summ: dict[str, Any],
    verdict_list: list[Verdict],
    trials: int,
    wall_s: float | None,
    prediction: dict[str, Any] | None,
    figure: str,
    times: dict[tuple[str, str], float] | None = None,
) -> str:
    """The study's report: summary table, each claim's verdict with its statistics."""
    lines = [f"# {config.title}: {trials} trials", ""]
    if wall_s is not None:
        lines.append(f"Wall time of this run: {wall_s:.1f} s.")
    lines += [
        f"Study: `{config.source}`; methods: {', '.join(config.methods)}; {config.calibration_poses} "
        f"calibration and {config.verification_poses} verification poses per trial; noise "
        f"{config.noise_position_mm} mm, {config.noise_orientation_rad} rad.",
        "",
        f"![errors]({figure})",
        "",
        "Per-trial error: the largest distance over the verification poses and the tool points "
        "(0,0,0), (100,0,0), (0,100,0), (0,0,100) mm between the actual and the calibrated model.",
        "",
        "| model | method | median max (mm) | mean max (mm) | p90 max (mm) | median mean (mm) | converged | "
        "verdicts | median time (ms) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for model, by in summ.items():
        for method, s in by.items():
            verdicts = ", ".join(f"{v} {f:.3f}" for v, f in s.get("verdicts", {}).items()) or "-"
            lines.append(
                f"| {model} | {method} | {s['median_max_mm']:.4g} | {s['mean_max_mm']:.4g} | "
                f"{s['p90_max_mm']:.4g} | {s['median_mean_mm']:.4g} | {s['converged_fraction']:.3f} | "
                f"{verdicts} | {(times or {}).get((model, method), float('nan')):.3g} |"
            )
    lines += [
        "",
        "## The paper's claims",
        "",
        f"A method is better than another when the median of the paired differences of the per-trial "
        f"max error is negative and the two-sided Wilcoxon signed-rank test gives p < {SIGNIFICANCE}.",
        "",
    ]
    for v in verdict_list:
        tag = "" if v.paper_claims_it else " (not claimed by the paper for this robot; shown for comparison)"
        lines.append(f"### {v.statement}{tag}")
        lines.append("")
        lines.append(f"**{'Supported' if v.supported else 'Not supported'}** by this run.")
        lines.append("")
        lines.append("| model | a | b | median(a - b) mm | relative | a wins | Wilcoxon p |")
        lines.append("|---|---|---|---|---|---|---|")
        for p in v.evidence:
            lines.append(
                f"| {p.model} | {p.a} | {p.b} | {p.median_difference_mm:.4g} | "
                f"{p.relative_median_difference:+.1%} | {p.a_wins:.1%} | {p.p_value:.2g} |"
            )
        lines.append("")
    if prediction:
        lines += [
            "## Predicted accuracy (Cramer-Rao)",
            "",
            prediction["explanation"],
            "",
            "| model | method | predicted median max (mm) | Monte Carlo median max (mm) | ratio |",
            "|---|---|---|---|---|",
        ]
        for model, by in prediction["models"].items():
            for method, pr in by.items():
                mc = summ[model][method]["median_max_mm"]
                lines.append(
                    f"| {model} | {method} | {pr['median_max_mm']:.4g} | {mc:.4g} | {mc / pr['median_max_mm']:.3f} |"
                )
        lines.append("")
    return "\n".join(lines)
