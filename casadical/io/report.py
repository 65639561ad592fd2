"""The calibration report: ``report.md`` and its figures (``calibrate --report DIR``).

Figures (PNG): the per-pose position (and orientation) residuals before and after as bars,
their histograms, and the residuals after calibration against each joint's reading, where
a trend or a step shows what the model leaves out (compliance grows with the load on a
joint, backlash flips sign with the direction of motion).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from casadical.data.instruments import contact_offsets, contacts_at  # noqa: E402
from casadical.data.measurements import Measurements, NoiseModel, row_poses  # noqa: E402
from casadical.data.metrics import pose_residuals, residual_unit  # noqa: E402
from casadical.io.files import atomic_target, write_text_atomic  # noqa: E402
from casadical.kinematics.model import Robot  # noqa: E402
from casadical.result import Result  # noqa: E402

BEFORE, AFTER = "#d95f02", "#1b9e77"


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path


def _bars(ax: Any, before: np.ndarray, after: np.ndarray, unit: str, what: str, marks: list[int], start: str) -> None:
    x = np.arange(before.size)
    ax.bar(x - 0.2, before, 0.4, color=BEFORE, label=f"{start} (rms {np.sqrt(np.mean(before**2)):.3g})")
    ax.bar(x + 0.2, after, 0.4, color=AFTER, label=f"calibrated (rms {np.sqrt(np.mean(after**2)):.3g})")
    ax.set_yscale("log")
    for m in marks:
        ax.annotate("outlier", (m, after[m]), xytext=(0, 8), textcoords="offset points", ha="center", fontsize=7)
    ax.xaxis.get_major_locator().set_params(integer=True)  # rows are whole numbers
    ax.set_xlabel("row (a pose at one target)")
    ax.set_ylabel(f"{what} error ({unit}, log scale)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the bars, never on them


def residual_figures(
    folder: Path, registered: Robot, result: Result, data: Measurements, held: Measurements | None
) -> list[Path]:
    """Bars and histograms of the residuals before and after, and residuals against each
    joint's reading; returns the files written."""
    paths = []
    dp0, dr0 = pose_residuals(registered, data)
    dp1, dr1 = pose_residuals(result.robot, data)
    orient = bool(data.has_orientation.any())
    # contacts: the distances from the instruments, fitted to the nominal as to the calibration
    start = "nominal, its instruments fitted" if data.contacts else "nominal, registered"
    sets = [("calibration data", dp0, dp1, dr0, dr1, data, result.outliers)]
    if held is not None:
        h0, r0 = pose_residuals(registered, held)
        h1, r1 = pose_residuals(result.robot, held)
        sets.append(("held-out data", h0, h1, r0, r1, held, []))
    rows = len(sets) * (2 if orient else 1)
    fig, axes = plt.subplots(rows, 1, figsize=(12, 3.2 * rows), squeeze=False)
    k = 0
    unit = residual_unit(data)
    unit = "mm, px on a camera's rows" if unit.startswith("mm (") else unit
    for title, b, a, ob, oa, d, marks in sets:
        _bars(axes[k, 0], b, a, unit, "position", marks, start)
        axes[k, 0].set_title(f"Position error per row, {title}")
        k += 1
        if orient:
            m = d.has_orientation
            _bars(axes[k, 0], ob[m] * 1e3, oa[m] * 1e3, "mrad", "orientation", [], start)
            axes[k, 0].set_title(f"Orientation error per row, {title}")
            k += 1
    paths.append(_save(fig, folder / "residuals.png"))

    fig, axes = plt.subplots(1, len(sets), figsize=(5.5 * len(sets), 3.6), squeeze=False)
    for ax, (title, b, a, *_rest) in zip(axes[0], sets):
        both = np.concatenate([b, a])
        both = both[both > 0]
        bins = np.logspace(np.log10(both.min() * 0.9), np.log10(both.max() * 1.1), 40)
        ax.hist(b, bins=bins, color=BEFORE, alpha=0.7, label=start)
        ax.hist(a, bins=bins, color=AFTER, alpha=0.7, label="calibrated")
        ax.set_xscale("log")
        ax.set_xlabel(f"position error ({unit}, log scale)")
        ax.set_ylabel("rows")
        ax.set_title(f"Position errors, {title}")
        ax.legend(fontsize=8)
    paths.append(_save(fig, folder / "histogram.png"))

    shown = ~data.camera_rows()  # a camera's residuals are pixels, not a tool displacement
    if not shown.any():
        return paths
    n = data.n_joints
    cols = min(n, 3)
    r = int(np.ceil(n / cols))
    fig, axes = plt.subplots(r, cols, figsize=(4.2 * cols, 3.0 * r), squeeze=False)
    # in the robot's base frame (the tracker's axes mean nothing to the joints); the rows
    # the verdict or the loss set apart are drawn at the edge, so they do not set the scale
    frames = row_poses(result.robot, data)
    points = frames[:, :3, 3]
    e = points - data.position
    groups = data.instrument_rows()
    for c in contacts_at(data.instruments, groups, frames, observed=data.position) if data.contacts else []:
        e[c.rows] = contact_offsets(c, data.instruments[c.index])  # from the instrument, not the origin
    e = e @ result.robot.base[:3, :3]
    apart = np.zeros(data.n_poses, bool)
    apart[list(result.outliers) + list(result.downweighted)] = True
    e, apart, x_all = e[shown], apart[shown], data.motor[shown]
    lim = 1.3 * float(np.abs(e[~apart]).max()) if (~apart).any() else float(np.abs(e).max())
    for i in range(r * cols):
        ax = axes[i // cols, i % cols]
        if i >= n:
            ax.axis("off")
            continue
        unit = "deg" if result.robot.joints[i].rotational else "mm"
        x = np.degrees(x_all[:, i]) if unit == "deg" else x_all[:, i]
        for a, c in zip(range(3), ("#1f77b4", "#ff7f0e", "#2ca02c")):
            ax.plot(x[~apart], e[~apart, a], ".", ms=3, color=c, label="xyz"[a])
        if apart.any():
            clipped = np.clip(e[apart], -lim, lim).ravel()
            ax.plot(np.repeat(x[apart], 3), clipped, "x", color="crimson", ms=5, label="outlier (clipped)")
        ax.set_ylim(-lim, lim)
        ax.axhline(0, color="0.5", lw=0.5)
        ax.set_xlabel(f"reading q{i + 1} ({unit})")
        ax.set_ylabel("residual after (mm, base axes)")
        if i == 0:
            ax.legend(fontsize=7, title="component", title_fontsize=7)
    fig.suptitle("Residuals after calibration against each joint's reading (a trend: an unmodelled effect)")
    paths.append(_save(fig, folder / "residuals_vs_joints.png"))
    return paths


def _table(rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    return out + ["| " + " | ".join(r) + " |" for r in rows[1:]]


def report_text(
    nominal: Robot,
    result: Result,
    data: Measurements,
    validation: dict | None,
    noise: NoiseModel,
    figures: list[str],
    forms: dict | None = None,
    changes: dict | None = None,
) -> str:
    """The Markdown of the report (``forms``: the held-out validation of each form the
    result can reach a controller in, by name; ``changes``: the per-joint changes in the
    model's own convention, as ``calibrate --json`` gives them)."""
    lines = [f"# Calibration report: {nominal.name or 'robot'}", ""]
    lines += [f"**Verdict: {result.verdict}.** {result.message}", ""]
    lines += [
        f"- Method: {result.method}; loss: {result.loss}; {result.iterations} iterations, "
        f"{result.time_s * 1e3:.1f} ms.",
        f"- Data: {data.n_poses} rows at {int(np.unique(data.pose_groups()).size)} poses"
        + (f", targets {', '.join(data.target_names)}" if data.uses_targets else ", the tool origin")
        + ("" if data.sees_orientation else ", positions only")
        + f"; stated noise {noise.position_mm:g} mm, {noise.orientation_rad:g} rad.",
        f"- Residuals after: position rms {result.rms_position_mm:.4g} {result.residual_unit} "
        f"(max {result.max_position_mm:.4g}"
        + (
            f"; {result.rms_position_kept_mm:.4g} mm without the {len(result.downweighted)} down-weighted row(s))"
            if result.downweighted
            else ")"
        )
        + (f", orientation rms {result.rms_orientation_rad * 1e3:.4g} mrad." if data.has_orientation.any() else "."),
    ]
    if result.fit is not None:
        f = result.fit
        lines.append(
            f"- Fit test: chi2 {f.chi2:.4g} on {f.dof} dof, p = {f.p_value:.3g}, sigma ratio {f.sigma_ratio:.3g} "
            "(1 when the residuals match the stated noise)."
        )
    if result.relations_test is not None:
        lines.append(f"- Relation test: {result.relations_test.line()}.")
    if result.prediction_test is not None:
        lines.append(
            f"- Prediction test: {result.prediction_test.line()} (1 when the held-out rows are as close as the stated "
            "noise and the model's own uncertainty there predict)."
        )
    if result.precision is not None:
        lines.append(
            f"- Precision: {result.precision.line()} (the covariance's prediction; `ok` needs the 95th "
            "percentile within the accuracy asked)."
        )
    if result.outliers:
        lines.append(f"- Suspected outliers (rows): {', '.join(map(str, result.outliers))}.")
    if result.downweighted:
        lines.append(f"- Down-weighted by the robust loss (rows): {', '.join(map(str, result.downweighted))}.")
    lines += ["", "## What the data determined", ""]
    lines.append(f"- {len(result.parameter_names)} parameters in Adjoint-error coordinates.")
    lines.append(f"- Unobserved (held at the start): {', '.join(result.unobserved) or 'none'}.")
    lines.append(f"- Unidentified: {', '.join(result.unidentified) or 'none'}.")
    for note in result.notes:
        lines.append(f"- Note: {note}")
    if validation is not None:
        lines += ["", "## Validation on held-out poses", ""]
        rows = [["model", "poses", "mean mm", "rms mm", "std mm", "p95 mm", "max mm", "distance rms mm"]]
        for name, v in validation.items():
            p = v.position_mm
            rows.append(
                [name, str(v.poses)]
                + [f"{p[k]:.4g}" for k in ("mean", "rms", "std", "p95", "max")]
                + [f"{v.distance_mm['rms']:.4g}"]
            )
        lines += _table(rows)
    if forms:
        lines += ["", "## What reaches the controller", ""]
        lines.append("Held-out position error of each way the calibration can reach the robot.")
        lines.append("")
        rows = [["form", "rms mm", "p95 mm", "max mm"]]
        rows += [[k, *(f"{v.position_mm[s]:.4g}" for s in ("rms", "p95", "max"))] for k, v in forms.items()]
        lines += _table(rows)
    if changes and changes.get("joints"):
        from casadical.io.changes import FORMS

        lines += ["", f"## What changed, per joint: {FORMS[changes['form']]}", ""]
        lines.append(
            "The calibrated model in the nominal file's own convention, in its own base frame, with standard "
            "deviations under the stated noise (mm, rad; an axis' components are unitless); parameters that "
            "did not change are left out."
        )
        lines.append("")
        rows = [["joint", "parameter", "nominal", "calibrated", "change", "std"]]
        for c in changes["joints"]:
            if abs(c["change"]) > 1e-12 or (c["std"] or 0) > 1e-12:
                std = "-" if c["std"] is None else f"{c['std']:.3g}"
                rows.append(
                    [c["joint"], f"{c['parameter']} ({c['unit']})", f"{c['nominal']:.6g}", f"{c['calibrated']:.6g}",
                     f"{c['change']:.4g}", std]
                )  # fmt: skip
        lines += _table(rows)
    lines += ["", "## Figures", ""] + [f"![{Path(f).stem}]({Path(f).name})" for f in figures]
    sd = result.standard_deviations()
    sds = result.standard_deviations(scaled=True)
    if sd:
        lines += ["", "## Parameters", ""]
        lines.append(
            "Standard deviations in Adjoint-error coordinates (mm for translations, rad for rotations), under "
            "the stated noise and under the noise the residuals show."
        )
        lines.append("")
        rows = [["parameter", "std (stated noise)", "std (estimated noise)"]]
        rows += [[k, f"{sd[k]:.3g}", f"{sds[k]:.3g}"] for k in sd]
        lines += _table(rows)
    return "\n".join(lines) + "\n"


def write_report(
    folder: Path,
    nominal: Robot,
    registered: Robot,
    result: Result,
    data: Measurements,
    held: Measurements | None,
    validation: dict | None,
    noise: NoiseModel,
    forms: dict | None = None,
    changes: dict | None = None,
) -> list[Path]:
    """Write ``report.md`` and the figures into ``folder`` (created if missing), whole or
    not at all: everything is made in a temporary folder beside it and moved in at the end,
    so an interrupt (Ctrl-C, SIGTERM) or a failure while drawing leaves ``folder`` as it
    was, never new figures without their report."""
    import shutil
    import tempfile

    folder.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name[:40]}.", dir=folder.parent))
    try:
        figures = residual_figures(staging, registered, result, data, held)
        md = staging / "report.md"
        write_text_atomic(
            md, report_text(nominal, result, data, validation, noise, [str(f) for f in figures], forms, changes)
        )
        written = []
        for f in [*figures, md]:  # the report last: it names the figures
            os.replace(f, folder / f.name)
            written.append(folder / f.name)
        return [written[-1], *written[:-1]]
    finally:
        shutil.rmtree(staging, ignore_errors=True)
