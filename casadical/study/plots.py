"""The study figure: one panel for the nominal model, one per actual model, as in the
paper's Fig. 4 and Fig. 6, with the methods' histograms overlaid and the predicted
(Cramer-Rao) distributions as dashed outlines."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

from casadical.io.files import atomic_target

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from casadical.study.config import StudyConfig  # noqa: E402
from casadical.study.trial import Row  # noqa: E402

COLORS = {
    "nominal": "#555555",
    "free": "#1f77b4",
    "constrained": "#2ca02c",
    "projection": "#d62728",
    "explicit": "#9467bd",
}


def _values(rows: list[Row], model: str, method: str) -> np.ndarray:
    return np.array([r.max_mm for r in rows if r.model == model and r.method == method])


def study_figure(
    rows: list[Row], config: StudyConfig, output: Path, prediction: dict[str, Any] | None = None
) -> list[Path]:
    """Write the figure as PNG and PDF; returns the paths."""
    models = list(config.actual)
    fig, axes = plt.subplots(1, 1 + len(models), figsize=(5.2 * (1 + len(models)), 4.2))
    letters = "abcdefgh"
    ax = axes[0]
    for m, style in zip(models, ("-", "--", ":")):
        v = _values(rows, m, "nominal")
        ax.hist(
            v,
            bins=30,
            histtype="step",
            lw=1.8,
            ls=style,
            color=COLORS["nominal"],
            label=f"{m} actual (median {np.median(v):.4g})",
        )
    ax.set_title(f"({letters[0]}) nominal model")
    ax.set_xlabel("per-trial max error (mm)")
    ax.set_ylabel("trials")
    ax.legend(fontsize=8)
    for i, m in enumerate(models, start=1):
        ax = axes[i]
        vals = {meth: _values(rows, m, meth) for meth in config.methods}
        allv = np.concatenate([v for v in vals.values() if v.size])
        hi = float(np.percentile(allv, 99.5)) if allv.size else 1.0
        bins = np.linspace(0, hi * 1.05, 45)
        beyond: list[tuple[str, int]] = []
        for meth, v in vals.items():
            if not v.size:
                continue
            ls = "--" if meth == "explicit" else "-"
            if np.any(v > bins[-1]):  # counted beside the axes, not piled into the last bin
                beyond.append((meth, int(np.sum(v > bins[-1]))))
            v = v[v <= bins[-1]]
            ax.hist(
                v,
                bins=bins,
                histtype="step",
                lw=1.6,
                ls=ls,
                color=COLORS[meth],
                label=f"{meth} (median {np.median(v):.3g})",
            )
            if meth in ("free", "constrained") or (meth == "explicit" and "constrained" not in vals):
                ax.hist(v, bins=bins, histtype="stepfilled", alpha=0.12, color=COLORS[meth])
        for k, (meth, count) in enumerate(beyond):
            ax.annotate(
                f"{count} beyond {bins[-1]:.3g} mm \u2192",
                xy=(1.0, 0.42 - 0.07 * k),
                xycoords="axes fraction",
                ha="right",
                fontsize=7,
                color=COLORS[meth],
            )
        if prediction:
            for meth, pr in prediction["models"].get(m, {}).items():
                if meth == "explicit" and "constrained" in vals:  # the same prediction, drawn once
                    continue
                p = np.array(pr["max_mm"])
                p = p[p <= bins[-1]]
                w = np.full(p.size, len(vals[meth]) / len(pr["max_mm"]))
                ax.hist(
                    p,
                    bins=bins,
                    weights=w,
                    histtype="step",
                    lw=1.0,
                    ls=":",
                    color=COLORS[meth],
                    label=f"{meth} predicted (median {pr['median_max_mm']:.3g})",
                )
        ax.set_title(f"({letters[i]}) {m} model")
        ax.set_xlabel("per-trial max error (mm)")
        ax.legend(fontsize=7)
    fig.suptitle(f"{config.title}: {len({r.trial for r in rows})} trials")
    return save_figure(fig, output)


def save_figure(fig: Any, output: Path) -> list[Path]:
    """``figure.png`` and ``figure.pdf`` of a study, written atomically; the figure closed."""
    fig.tight_layout()
    paths = [output / "figure.png", output / "figure.pdf"]
    for p in paths:
        with atomic_target(p) as tmp:
            fig.savefig(tmp, dpi=130, format=p.suffix[1:])
    plt.close(fig)
    return paths
