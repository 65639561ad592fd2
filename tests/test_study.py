"""Studies: determinism across workers, resume after a kill, Dask, verdicts from data."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from casadical import CalibrationError
from casadical.study import load_study, run_study, write_outputs
from casadical.study.analysis import spread_dof, spread_ratio_range, summary, verdicts
from casadical.study.folder import ROWS_FILE, _check, read_rows
from casadical.study.trial import Row
from tests.conftest import PROBLEMS, run_cli

STUDY = f"""
name = "mini"
nominal = "{PROBLEMS / "robot6_nominal.toml"}"
methods = ["free", "constrained", "projection", "explicit"]
calibration_poses = 40
verification_poses = 50
trials = 6
seed = 3
claims = ["strict_constrained_best"]
[actual]
strict = "{PROBLEMS / "robot6_strict.toml"}"
relax = "{PROBLEMS / "robot6_relax.toml"}"
"""


@pytest.fixture
def study_file(tmp_path: Path) -> Path:
    p = tmp_path / "mini.toml"
    p.write_text(STUDY)
    return p


@pytest.fixture(scope="module")
def one_worker_rows(tmp_path_factory: pytest.TempPathFactory) -> list[Row]:
    """The study's 6 trials by one worker: what every other way of running it must give."""
    tmp = tmp_path_factory.mktemp("reference")
    (tmp / "mini.toml").write_text(STUDY)
    return run_study(load_study(tmp / "mini.toml"), tmp / "w1", workers=1)


def _strip(rows: list[Row]) -> list[tuple]:
    return [(r.trial, r.model, r.method, r.max_mm, r.mean_mm, r.converged, r.iterations, r.cost) for r in rows]


def test_one_and_two_workers_give_the_same_rows(study_file: Path, tmp_path: Path, one_worker_rows) -> None:
    cfg = load_study(study_file)
    a = one_worker_rows
    b = run_study(cfg, tmp_path / "w2", workers=2)
    assert len(a) == 6 * 2 * 5 and _strip(a) == _strip(b)
    (tmp_path / "w1").mkdir()
    sa = write_outputs(cfg, a, tmp_path / "w1", predict_accuracy=False)
    sb = summary(b, cfg)
    assert sa == sb
    assert (tmp_path / "w1" / "summary.json").read_text() == json.dumps(sb, indent=2)
    assert sa["strict"]["free"]["trials"] == 6 and "median_max_mm" in sa["relax"]["explicit"]
    # every fit's verdict is recorded: the relax robot breaks the relations the methods keep
    assert {r.verdict for r in a if r.model == "relax" and r.method == "explicit"} == {"relations-rejected"}
    assert sa["relax"]["explicit"]["verdicts"] == {"relations-rejected": 1.0}
    assert sum(sa["strict"]["free"]["verdicts"].values()) == pytest.approx(1.0)
    for name in ("figure.png", "figure.pdf", "report.md", "claims.json"):
        assert (tmp_path / "w1" / name).stat().st_size > 0


def test_resume_after_kill_gives_the_uninterrupted_rows(study_file: Path, tmp_path: Path, one_worker_rows) -> None:
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "casadical.cli",
        "study",
        str(study_file),
        "--trials",
        "6",
        "--workers",
        "1",
        "--output",
        str(out),
        "--no-prediction",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline:
        if len(read_rows(out / ROWS_FILE)) >= 3 * 10:  # three trials on disk
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = read_rows(out / ROWS_FILE)
    assert 0 < len({r.trial for r in partial}) < 6
    with (out / ROWS_FILE).open("a") as f:  # a row cut short by the kill
        f.write("9,strict,free,0.1")
    done = run_cli(*cmd[3:], "--resume")
    assert done.returncode == 0, done.stderr
    final = read_rows(out / ROWS_FILE)
    assert _strip(final) == _strip(one_worker_rows)
    assert len({r.key() for r in final}) == len(final)  # none twice


def test_output_is_not_overwritten(study_file: Path, tmp_path: Path) -> None:
    cfg = load_study(study_file).with_trials(1)
    run_study(cfg, tmp_path / "o", workers=1)
    with pytest.raises(CalibrationError, match="--resume"):
        run_study(cfg, tmp_path / "o", workers=1)
    other = replace(cfg, seed=99)
    with pytest.raises(CalibrationError, match="different study"):
        run_study(other, tmp_path / "o", workers=1, resume=True)


def test_dask_local_cluster_gives_the_same_rows(study_file: Path, tmp_path: Path, one_worker_rows) -> None:
    distributed = pytest.importorskip("dask.distributed")
    cfg = load_study(study_file).with_trials(4)
    # a trial's rows do not depend on how many trials the study has
    local = [r for r in one_worker_rows if r.trial < 4]
    # Dask's defaults: several threads per worker, BLAS left as it is (casadical pins it)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None) as cluster:
        dask_rows = run_study(cfg, tmp_path / "dask", scheduler=cluster.scheduler_address)
    assert _strip(dask_rows) == _strip(local)


def _rows(values: dict[tuple[str, str], list[float]]) -> list[Row]:
    out = []
    for (model, method), vs in values.items():
        for t, v in enumerate(vs):
            out.append(Row(t, model, method, v, v / 2, True, 1, 0.0, 0.0))
    return out


def test_verdicts_come_from_the_data(study_file: Path) -> None:
    cfg = load_study(study_file)
    n = 30
    good = {
        ("strict", "nominal"): [270.0] * n,
        ("relax", "nominal"): [270.0] * n,
        ("strict", "free"): [0.03 + 0.001 * i for i in range(n)],
        ("strict", "constrained"): [0.02 + 0.001 * i for i in range(n)],
        ("strict", "explicit"): [0.02 + 0.001 * i for i in range(n)],
        ("strict", "projection"): [0.05 + 0.001 * i for i in range(n)],
        ("relax", "free"): [0.03 + 0.001 * i for i in range(n)],
        ("relax", "constrained"): [0.2 + 0.001 * i for i in range(n)],
        ("relax", "explicit"): [0.2 + 0.001 * i for i in range(n)],
        ("relax", "projection"): [0.4 + 0.001 * i for i in range(n)],
    }
    v = {x.claim: x.supported for x in verdicts(_rows(good), cfg)}
    assert v == {
        "calibration_reduces_error": True,
        "strict_constrained_best": True,
        "relax_free_better_than_constrained": True,
        "projection_worst": True,
        "constrained_projection_nearly_same": False,
    }
    flipped = dict(good)
    flipped[("strict", "projection")] = [0.01 + 0.001 * i for i in range(n)]
    flipped[("relax", "constrained")] = [0.02 + 0.001 * i for i in range(n)]
    v = {x.claim: x.supported for x in verdicts(_rows(flipped), cfg)}
    assert not v["strict_constrained_best"] and not v["projection_worst"]
    assert not v["relax_free_better_than_constrained"]


def test_bad_study_file_is_named(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(STUDY.replace('"explicit"]', '"magic"]'))
    with pytest.raises(CalibrationError, match=r"bad.toml: methods: unknown method 'magic'"):
        load_study(p)
    p.write_text(STUDY.replace("robot6_relax.toml", "nope.toml"))
    with pytest.raises(CalibrationError, match=r"bad.toml: actual.relax: no such model file"):
        load_study(p)


def test_cli_study_writes_everything(study_file: Path, tmp_path: Path) -> None:
    out = run_cli(
        "study", str(study_file), "--trials", "2", "--workers", "1", "--output", str(tmp_path / "s"), "--json"
    )
    assert out.returncode == 0, out.stderr
    summ = json.loads(out.stdout)
    assert summ["strict"]["constrained"]["trials"] == 2
    assert (tmp_path / "s" / "prediction.json").exists()
    assert "Predicted accuracy" in (tmp_path / "s" / "report.md").read_text()
    # the "wrote in" line names every file the study wrote, and only those; the next line what to do next
    named = next(ln for ln in out.stderr.splitlines() if "wrote in" in ln).split(": ", 1)[1].split(", ")
    on_disk = sorted(p.name for p in (tmp_path / "s").iterdir())
    assert sorted(named) == on_disk, (named, on_disk)
    assert "next: open" in out.stderr and "report.md" in out.stderr.splitlines()[-1]


def test_resume_refuses_rows_the_study_would_not_write(study_file: Path, tmp_path: Path) -> None:
    """A row edited by hand (the first and the last recorded trial are run again and
    compared), a plausible duplicate ahead of the real row, a figure that is not a number,
    a trial numbered -1 (before: ValueError) and another study's rows under this study's
    state file: refused, the rows left as they were; the untouched rows resume. Every row
    carries a check of the study's fingerprint and its text, so an edit by hand of any row
    (a middle trial's max tripled: before, folded into the summary, only the first and last
    trials being run again) is refused with its line named; edits that forge the check
    still meet the guards behind it."""
    cfg = load_study(study_file).with_trials(2)
    run_study(cfg, tmp_path / "ref", workers=1)
    good = (tmp_path / "ref" / ROWS_FILE).read_text().splitlines(keepends=True)
    state = (tmp_path / "ref" / "study.json").read_text()
    other = tmp_path / "other"
    run_study(replace(cfg, seed=99), other, workers=1)
    foreign = (other / ROWS_FILE).read_text().splitlines(keepends=True)

    fingerprint = cfg.fingerprint()

    def edited(line: str, factor: float, checked: bool = True) -> str:
        """The line with its max multiplied, its check made anew (an edit that forges it,
        for the guards behind the check) or left (an edit by hand)."""
        p = line.rstrip("\n").split(",")[:-1]
        p[3] = repr(float(p[3]) * factor)
        content = ",".join(p)
        return f"{content},{_check(fingerprint, content) if checked else line.rstrip().rsplit(',', 1)[1]}\n"

    k = next(i for i, line in enumerate(good) if line.startswith("1,strict,free,"))
    middle = next(i for i, line in enumerate(good) if line.startswith("0,relax,constrained,"))
    cases = {
        "by hand": (good[:k] + [edited(good[k], 1.01, False)] + good[k + 1 :], "line.* check does not match"),
        "middle row": (good[:middle] + [edited(good[middle], 3.0, False)] + good[middle + 1 :], "check does not"),
        "edited": (good[:k] + [edited(good[k], 1.01)] + good[k + 1 :], "is not what this study gives"),
        "duplicate": (good[:1] + [edited(good[k], 0.99)] + good[1:], "appears twice with different figures"),
        "nan": (good[:k] + [edited(good[k], float("nan"))] + good[k + 1 :], "not a number"),
        "foreign": (foreign, "check does not match"),
        "trial -1": (good[:k] + ["-1" + good[k][1:]] + good[k + 1 :], "is not a row of this study"),
    }
    for name, (lines, words) in cases.items():
        out = tmp_path / name
        out.mkdir()
        (out / ROWS_FILE).write_text("".join(lines))
        (out / "study.json").write_text(state)
        with pytest.raises(CalibrationError, match=words):
            run_study(cfg.with_trials(3), out, workers=1, resume=True)
        assert (out / ROWS_FILE).read_text() == "".join(lines), name
    # an identical duplicate is the row once, and the study resumes
    out = tmp_path / "same"
    out.mkdir()
    (out / ROWS_FILE).write_text("".join(good + good[1:3]))
    (out / "study.json").write_text(state)
    rows = run_study(cfg.with_trials(3), out, workers=1, resume=True)
    assert len(rows) == 3 * 2 * 5 and len({r.key() for r in rows}) == len(rows)
    # saved again with Windows line ends (an editor, a spreadsheet): the same rows, resumed
    out = tmp_path / "crlf"
    out.mkdir()
    (out / ROWS_FILE).write_bytes("".join(good).replace("\n", "\r\n").encode())
    (out / "study.json").write_text(state)
    again = run_study(cfg.with_trials(3), out, workers=1, resume=True)
    assert [replace(r, time_s=0.0) for r in again] == [replace(r, time_s=0.0) for r in rows]


def test_the_summary_counts_every_verdict(study_file: Path) -> None:
    """Each method's verdict shares sum to one, model-limited and any verdict the summary does
    not know included (a verdict added later must not vanish from the recorded shares)."""
    cfg = load_study(study_file)
    rows = [
        Row(t, model, method, 0.1, 0.05, True, 1, 0.0, 0.0, verdict)
        for t, verdict in enumerate(["ok", "model-limited", "model-limited", "surprise"])
        for model in ("strict", "relax")
        for method in ("nominal", "free", "constrained", "projection", "explicit")
    ]
    s = summary(rows, cfg)
    assert s["strict"]["free"]["verdicts"] == {"ok": 0.25, "model-limited": 0.5, "surprise": 0.25}
    assert all(sum(s[m][k]["verdicts"].values()) == pytest.approx(1.0) for m in s for k in s[m] if k != "nominal")


def test_a_model_name_with_dollars_is_drawn_as_written(tmp_path: Path, one_worker_rows) -> None:
    """An [actual] key such as ``s$\\sqrt{$`` is a name, not mathtext: the figure is drawn
    (before: matplotlib's ParseSyntaxException after every trial had run)."""
    name = "s$\\sqrt{$"
    text = STUDY.replace("strict = ", '"s$\\\\sqrt{$" = ').replace('"strict_constrained_best"', "")
    (tmp_path / "d.toml").write_text(text)
    cfg = load_study(tmp_path / "d.toml")
    assert name in cfg.actual
    rows = [replace(r, model=name) if r.model == "strict" else r for r in one_worker_rows]
    out = tmp_path / "out"
    out.mkdir()
    write_outputs(cfg, rows, out, predict_accuracy=False)
    assert (out / "figure.png").stat().st_size > 0 and name in (out / "report.md").read_text()


def test_a_study_name_is_a_folder_not_a_path(tmp_path: Path) -> None:
    """``name = "../../escaped"`` would put the default output outside ``study-out/``:
    refused in one line, naming the key (the output root stays empty)."""
    for bad in ("../../escaped", "a/b", "..", "x\\n"):
        (tmp_path / "s.toml").write_text(STUDY.replace('name = "mini"', f"name = {json.dumps(bad)}"))
        with pytest.raises(CalibrationError, match="name"):
            load_study(tmp_path / "s.toml")
    assert not (tmp_path.parent / "escaped").exists()


def test_an_output_that_is_a_file_is_refused_in_one_line(study_file: Path, tmp_path: Path) -> None:
    """``--output`` onto a file, or into one: one line naming it, the file kept as it was."""
    from tests.conftest import one_line_error

    f = tmp_path / "afile"
    f.write_text("kept")
    one_line_error(run_cli("study", study_file, "--output", f, "--trials", "1"), "afile", "is a file")
    one_line_error(run_cli("study", study_file, "--output", f / "sub", "--trials", "1"), "cannot create")
    assert f.read_text() == "kept"


ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("study", ["fig4", "fig6", "arms/ur5", "arms/panda", "arms/iiwa14", "compliance"])
def test_every_recorded_study_runs_a_trial_through_the_command_line(study: str, tmp_path: Path) -> None:
    """Each recorded study (but the designed-pose ones, a minute a trial) runs one trial with
    its prediction as the docs say to run it: the compliance study had stopped with "reference:
    it solved for the geometry only" (the rigid arm's free+compliance fit keeps no compliance,
    and was handed on as the compliance fits' reference) and then in the prediction (a
    compliance asked of that model)."""
    out = tmp_path / "out"
    r = run_cli("study", ROOT / "studies" / study, "--trials", "1", "--output", out)
    assert r.returncode == 0, r.stderr
    config = load_study(ROOT / "studies" / study)
    rows = read_rows(out / ROWS_FILE)
    labels = len(config.robots()[1])
    assert len(rows) == labels * (1 + len(config.methods) * max(1, len(config.pose_sets or ())))
    assert (out / "prediction.json").exists() and (out / "report.md").exists()


@pytest.mark.parametrize("variances", [[25.0, 2.0, 0.5, 0.5, 0.1], [1.0] * 6])
def test_spread_ratio_range_covers_a_right_prediction_as_often_as_stated(variances):
    # Monte Carlo of the studies' check: draws of a Gaussian point set whose covariance has
    # these eigenvalues (one dominant direction, or six equal), the spread's RMS over the
    # predicted RMS; the 95 % range must hold it in 95 % of runs (4 sd of 4000 runs: 1.4 %).
    # A prediction from a covariance 4 times the true one halves the ratio: out of the range
    # in nearly every run.
    lam = np.array(variances)
    draws, runs = 30, 4000
    x = np.random.default_rng(3).normal(size=(runs, draws, lam.size)) * np.sqrt(lam)
    ratio = np.sqrt(x.var(axis=1, ddof=1).sum(axis=1) / lam.sum())
    lo, hi = spread_ratio_range(lam, draws)
    assert abs(np.mean((ratio >= lo) & (ratio <= hi)) - 0.95) < 0.014
    assert np.mean((ratio / 2 >= lo) & (ratio / 2 <= hi)) < 0.05
    assert spread_dof(lam, draws) == pytest.approx(29 * lam.sum() ** 2 / np.sum(lam**2))
