"""Statistics, prediction and figure of a pose-design study (a study with ``pose_sets``):
designed against random pose sets of the same size, paired by trial (the same actual
robot and verification poses; the designed set fixed, its noise drawn anew)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from casadical.study.analysis import paired
from casadical.study.config import StudyConfig
from casadical.study.trial import Row, designed_configurations, trial_data

PREDICTED_SETS = {"free": False, "constrained": True, "explicit": True}
"""Methods whose estimate is the maximum-likelihood model of a set (and whether it is the
relation-keeping one): they have a Cramer-Rao prediction."""


def _sets(config: StudyConfig) -> tuple[list[int], list[str]]:
    sizes = sorted({int(s.split(":")[1]) for s in config.pose_sets})
    kinds = sorted({s.split(":")[0] for s in config.pose_sets if not s.startswith("random")})
    return sizes, kinds


def comparisons(rows: list[Row], config: StudyConfig) -> dict[str, Any]:
    """Per model, method and size: each criterion against random (paired Wilcoxon), and the
    fewest designed poses that reach the accuracy of the largest random set."""
    sizes, kinds = _sets(config)
    out: dict[str, Any] = {}
    for model in config.actual:
        out[model] = {}
        for method in config.methods:
            entry: dict[str, Any] = {"paired": [], "match_largest_random": {}}
            for k in sizes:
                for kind in kinds:
                    a, b = f"{method}@{kind}:{k}", f"{method}@random:{k}"
                    if a in config.labels and b in config.labels:
                        entry["paired"].append(paired(rows, model, a, b).as_dict() | {"poses": k, "criterion": kind})
            randoms = [k for k in sizes if f"random:{k}" in config.pose_sets]
            if randoms:
                big = max(randoms)
                target = _median(rows, model, f"{method}@random:{big}")
                for kind in kinds:
                    reached = [
                        k
                        for k in sizes
                        if f"{kind}:{k}" in config.pose_sets and _median(rows, model, f"{method}@{kind}:{k}") <= target
                    ]
                    entry["match_largest_random"][kind] = {
                        "random_poses": big,
                        "random_median_max_mm": target,
                        "fewest_designed_poses": min(reached) if reached else None,
                    }
            out[model][method] = entry
    return out


def _median(rows: list[Row], model: str, label: str) -> float:
    v = [r.max_mm for r in rows if r.model == model and r.method == label]
    return float(np.median(v)) if v else float("nan")


def prediction(config: StudyConfig, samples: int = 200) -> dict[str, Any]:
    """The Cramer-Rao prediction of the median per-trial max error of every designed set,
    at the actual robot, for the methods that have one (the verification poses of trial
    0), and of every random set (pooled over the first trials' poses)."""
    from casadical.design import design_space, predicted_metric
    from casadical.study.prediction import predict

    nominal, actuals = config.robots()
    out: dict[str, Any] = {}
    # a random set is drawn anew each trial: the Fig. 4 prediction, pooled over the first
    # trials' poses, for every predictable method (with the terms it calibrates)
    random = {
        ps: predict(dataclasses.replace(config, pose_sets=(), calibration_poses=int(ps.partition(":")[2])))
        for ps in config.pose_sets
        if ps.startswith("random:")
    }
    for k_model, (label, actual) in enumerate(actuals.items()):
        out[label] = {}
        for ps, pred in random.items():
            for method, p in pred["models"][label].items():
                out[label][f"{method}@{ps}"] = {"median_mm": p["median_max_mm"], "bias_max_mm": p["bias_max_mm"]}
        _, verify = trial_data(config, 0, k_model, actual, nominal)
        for method in config.methods:
            if method not in PREDICTED_SETS:
                continue
            constrained = PREDICTED_SETS[method] and bool(nominal.relations)
            for pose_set in config.pose_sets:
                kind, _, size = pose_set.partition(":")
                if kind == "random":
                    continue
                motor = designed_configurations(config, kind, int(size), method, nominal)
                space = design_space(
                    actual.replace(relations=nominal.relations),
                    motor,
                    noise=config.noise,
                    constrained=constrained,
                    unknowns=config.unknowns,
                )
                p = predicted_metric(space, np.arange(motor.shape[0]), verify, samples=samples)
                out[label][f"{method}@{pose_set}"] = p
    return out


def design_figure(rows: list[Row], config: StudyConfig, output: Path) -> list[Path]:
    """Median per-trial max error against the number of poses, random and each criterion,
    per method (interquartile range as bars)."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import ScalarFormatter

    from casadical.study.plots import save_figure  # sets the Agg backend

    sizes, kinds = _sets(config)
    models = list(config.actual)
    if not kinds:
        return _methods_figure(rows, config, output, sizes)
    fig, axes = plt.subplots(len(models), len(config.methods), figsize=(5.2 * len(config.methods), 4 * len(models)))
    axes = np.atleast_2d(axes).reshape(len(models), len(config.methods))
    colors = {"random": "0.3", "d": "#1b9e77", "a": "#d95f02", "e": "#7570b3", "o1": "#66a61e", "metric": "#e7298a"}
    for i, model in enumerate(models):
        for j, method in enumerate(config.methods):
            ax = axes[i, j]
            for n, kind in enumerate(["random", *kinds]):
                pts = _quartiles(rows, model, method, kind, sizes)
                if pts is None:
                    continue
                k, lo, med, hi = pts
                shift = 1 + 0.02 * (n - len(kinds) / 2)  # side by side, not on top of each other
                ax.errorbar(
                    k * shift,
                    med,
                    yerr=[med - lo, hi - med],
                    fmt="o-" if kind != "random" else "s--",
                    color=colors.get(kind, "k"),
                    capsize=3,
                    lw=1.2,
                    label="random" if kind == "random" else f"{kind}-optimal",
                )
            _log_axes(ax, sizes)
            ax.yaxis.set_minor_formatter(ScalarFormatter())
            ax.tick_params(axis="y", which="minor", labelsize=7)
            ax.set_xlabel("calibration poses")
            ax.set_ylabel("per-trial max error (mm), median and IQR")
            ax.set_title(f"{model}, {method} method")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
    fig.suptitle(f"{config.title}: {len({r.trial for r in rows})} trials")
    return save_figure(fig, output)


def term_comparisons(rows: list[Row], config: StudyConfig) -> list[dict[str, Any]]:
    """Per model and pose set, every method that calibrates more terms (``free+compliance``)
    against the same method without them (``free``), paired by trial (Wilcoxon)."""
    out = []
    for model in config.actual:
        for pose_set in config.pose_sets:
            for entry in config.methods:
                base = entry.split("+")[0]
                if entry == base or base not in config.methods:
                    continue
                a, b = f"{entry}@{pose_set}", f"{base}@{pose_set}"
                out.append(paired(rows, model, a, b).as_dict() | {"pose_set": pose_set})
    return out


def design_report(
    config: StudyConfig, comp: dict[str, Any], pred: dict[str, Any] | None, summ: dict, terms: list | None = None
) -> list[str]:
    """Markdown lines: the paired comparisons (designed against random sets; more terms
    against fewer) and the prediction against the Monte Carlo."""
    lines: list[str] = []
    if terms:
        lines += ["## More terms against fewer", ""]
        lines.append(
            "Paired by trial: the same data calibrated with the terms and without. Negative differences: the terms "
            "make the model more accurate."
        )
        lines += [
            "",
            "| model | pose set | with | without | median(with - without) mm | relative | with wins | Wilcoxon p |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for p in terms:
            lines.append(
                f"| {p['model']} | {p['pose_set']} | {p['a'].split('@')[0]} | {p['b'].split('@')[0]} | "
                f"{p['median_difference_mm']:.4g} | {p['relative_median_difference']:+.1%} | {p['a_wins']:.1%} | "
                f"{p['p_value']:.2g} |"
            )
        lines.append("")
    if not any(e["paired"] for by in comp.values() for e in by.values()):
        return lines + _prediction_lines(pred, summ)
    lines += ["## Designed against random pose sets", ""]
    lines.append(
        "Paired by trial: the same actual robot and verification poses; a designed set is fixed and its noise "
        "drawn anew, a random set drawn anew. Negative differences: the designed set is more accurate."
    )
    lines += [
        "",
        "| model | method | poses | criterion | median(designed - random) mm | relative | designed wins | Wilcoxon p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for model, by in comp.items():
        for method, e in by.items():
            for p in e["paired"]:
                lines.append(
                    f"| {model} | {method} | {p['poses']} | {p['criterion']} | {p['median_difference_mm']:.4g} | "
                    f"{p['relative_median_difference']:+.1%} | {p['a_wins']:.1%} | {p['p_value']:.2g} |"
                )
    lines += ["", "Fewest designed poses whose median error reaches the largest random set's:", ""]
    for model, by in comp.items():
        for method, e in by.items():
            for kind, m in e["match_largest_random"].items():
                got = m["fewest_designed_poses"]
                lines.append(
                    f"- {model}, {method}, {kind}: "
                    + (f"{got} poses" if got else "none of the sizes run")
                    + f" (random {m['random_poses']}: median {m['random_median_max_mm']:.4g} mm)"
                )
    return lines + _prediction_lines(pred, summ)


def _prediction_lines(pred: dict[str, Any] | None, summ: dict) -> list[str]:
    if not pred:
        return []
    lines = ["", "## Predicted (Cramer-Rao, at the actual robot) against Monte Carlo medians", ""]
    lines += ["| model | set | predicted median (mm) | Monte Carlo median (mm) | ratio |", "|---|---|---|---|---|"]
    for model, by in pred.items():
        for label, p in by.items():
            mc = summ[model][label]["median_max_mm"]
            lines.append(f"| {model} | {label} | {p['median_mm']:.4g} | {mc:.4g} | {mc / p['median_mm']:.3f} |")
    return lines


def _quartiles(rows: list[Row], model: str, method: str, kind: str, sizes: list[int]):
    """Sizes run and the per-trial max error's quartiles there (arrays), or None."""
    pts = []
    for k in sizes:
        v = [r.max_mm for r in rows if r.model == model and r.method == f"{method}@{kind}:{k}"]
        if v:
            pts.append((k, *np.percentile(v, [25, 50, 75])))
    return tuple(map(np.array, zip(*pts))) if pts else None


def _log_axes(ax: Any, sizes: list[int]) -> None:
    """Both axes logarithmic, the sizes run as plain ticks."""
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(sizes)
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_major_formatter(ScalarFormatter())


def _methods_figure(rows: list[Row], config: StudyConfig, output: Path, sizes: list[int]) -> list[Path]:
    """Random pose sets only: per actual model, every method's median per-trial max error
    (interquartile range as bars) against the number of poses, on one log scale."""
    import matplotlib.pyplot as plt

    from casadical.study.plots import save_figure  # sets the Agg backend

    models = list(config.actual)
    fig, axes = plt.subplots(1, len(models), figsize=(6.5 * len(models), 4.8), sharey=True, squeeze=False)
    for ax, model in zip(axes[0], models):
        for n, method in enumerate(config.methods):
            pts = _quartiles(rows, model, method, "random", sizes)
            if pts is None:
                continue
            k, lo, med, hi = pts
            shift = 1 + 0.025 * (n - len(config.methods) / 2)  # side by side
            ax.errorbar(k * shift, med, yerr=[med - lo, hi - med], fmt="o-" if "+" in method else "s--",
                        capsize=3, lw=1.2, label=method)  # fmt: skip
        _log_axes(ax, sizes)
        ax.set_xlabel("calibration poses (random)")
        ax.set_title(f"{model} actual robot")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0, 0].set_ylabel("per-trial max error (mm), median and IQR")
    fig.suptitle(f"{config.title}: {len({r.trial for r in rows})} trials")
    return save_figure(fig, output)
