"""Monte Carlo studies that compare calibration methods (the paper's Fig. 4 and Fig. 6).

``load_study`` reads a description, ``run_study`` runs (or resumes) its trials and writes
their rows as they finish, ``write_outputs`` turns the rows into ``summary.json``, the
figure, the report and the predicted accuracy.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from casadical.io.files import write_text_atomic
from casadical.study.analysis import median_times_ms, report_markdown, summary, verdicts
from casadical.study.config import StudyConfig, load_study
from casadical.study.runner import run_study
from casadical.study.trial import Row, run_trial


@contextmanager
def plain_text() -> Iterator[None]:
    """Figures whose labels are the study's names as written: a ``$`` in a model's name is
    a dollar sign, not the start of mathtext (``s$\\sqrt{$`` failed after every trial)."""
    import matplotlib

    with matplotlib.rc_context({"text.parse_math": False}):
        yield


def write_outputs(
    config: StudyConfig, rows: list[Row], output: str | Path, wall_s: float | None = None, predict_accuracy: bool = True
) -> dict[str, Any]:
    """Summary, verdicts, prediction, figure and report of a study's rows; returns the
    summary (``summary[model][method]``)."""
    from casadical.study.plots import study_figure
    from casadical.study.prediction import predict

    out = Path(output)
    summ = summary(rows, config)
    if config.pose_sets:
        return _design_outputs(config, rows, out, wall_s, predict_accuracy, summ)
    vs = verdicts(rows, config)
    pred = predict(config) if predict_accuracy else None
    write_text_atomic(out / "summary.json", json.dumps(summ, indent=2))
    write_text_atomic(
        out / "claims.json",
        json.dumps(
            [
                {
                    "claim": v.claim,
                    "statement": v.statement,
                    "supported": v.supported,
                    "paper_claims_it": v.paper_claims_it,
                    "evidence": [p.as_dict() for p in v.evidence],
                }
                for v in vs
            ],
            indent=2,
        ),
    )
    if pred is not None:
        write_text_atomic(out / "prediction.json", json.dumps(pred, indent=2))
    with plain_text():
        study_figure(rows, config, out, pred)
    trials = len({r.trial for r in rows})
    write_text_atomic(
        out / "report.md", report_markdown(config, summ, vs, trials, wall_s, pred, "figure.png", median_times_ms(rows))
    )
    return summ


def _design_outputs(
    config: StudyConfig, rows: list[Row], out: Path, wall_s: float | None, predict_accuracy: bool, summ: dict
) -> dict[str, Any]:
    """The outputs of a pose-design study: the summary, the paired comparisons (in
    ``claims.json``), the prediction, the figure and the report."""
    from casadical.study.design_analysis import comparisons, design_figure, design_report, prediction, term_comparisons

    comp = comparisons(rows, config)
    terms = term_comparisons(rows, config)
    pred = prediction(config) if predict_accuracy else None
    write_text_atomic(out / "summary.json", json.dumps(summ, indent=2))
    write_text_atomic(out / "claims.json", json.dumps(comp | ({"terms": terms} if terms else {}), indent=2))
    if pred is not None:
        write_text_atomic(out / "prediction.json", json.dumps(pred, indent=2))
    with plain_text():
        design_figure(rows, config, out)
    trials = len({r.trial for r in rows})
    head = report_markdown(config, summ, [], trials, wall_s, None, "figure.png", median_times_ms(rows))
    head = head.split("## The paper's claims")[0].replace(
        f"{config.calibration_poses} calibration and", f"the pose sets {', '.join(config.pose_sets)} to calibrate, and"
    )
    write_text_atomic(out / "report.md", head + "\n".join(design_report(config, comp, pred, summ, terms)) + "\n")
    return summ


__all__ = ["Row", "StudyConfig", "load_study", "run_study", "run_trial", "write_outputs"]
