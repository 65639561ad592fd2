"""Figures a command writes beside its table (the calibration report's own are in
:mod:`casadical.io.report`, a study's in :mod:`casadical.study.plots`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from casadical.io.files import atomic_target


def design_curve_figure(table: list[dict[str, Any]], path: str | Path, criterion: str) -> None:
    """The predicted error metric against the number of poses, designed and random
    (median and 90th percentile), written atomically to ``path`` (PNG).

    Parameters
    ----------
    table : list of dict
        Per pose count ``poses``, ``designed`` and optionally ``random``, each with
        ``median_mm`` and ``p90_mm``.
    path : str or Path
    criterion : str
        The design criterion, for the title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for key, color in (("designed", "#1b9e77"), ("random", "#d95f02")):
        pts = [(t["poses"], t[key]["median_mm"], t[key]["p90_mm"]) for t in table if key in t]
        if pts:
            k, med, p90 = map(np.array, zip(*pts))
            ax.plot(k, med, "o-", color=color, label=f"{key} (median)")
            ax.plot(k, p90, "--", color=color, alpha=0.7, label=f"{key} (90th percentile)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks([t["poses"] for t in table])
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.set_xlabel("poses measured")
    ax.set_ylabel("predicted error metric (mm)")
    ax.set_title(f"How many poses are enough ({criterion}-optimal against random)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
