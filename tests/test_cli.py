"""The command line's behaviour in one place: exit statuses, one-line errors, JSON on stdout,
outputs checked before the work and written only for a trusted verdict, and each command end
to end on files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from casadical import NoiseModel, load_robot, save_measurements, save_robot
from casadical.io.measurements import load_configurations
from tests.conftest import (
    PROBLEMS,
    load_problem,
    max_error,
    measured,
    one_line_error,
    run_cli,
)
from tests.instruments import instrument, start_model

NOMINAL = PROBLEMS / "robot6_nominal.toml"
NOM, ACT, RELAX = (load_problem(f"robot6_{m}") for m in ("nominal", "strict", "relax"))


def test_cli_error_is_one_line(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(
        '[tool]\ntranslation = [0, 0, 0]\n[[joints]]\ntype = "revolute"\ntwist = [0, 0, 0, 0, 0, 1]\n'
        '[[relations]]\nkind = "parallel"\njoints = [1, 9]\n'
    )
    out = run_cli("show", str(p))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "joint 9 does not exist" in lines[0] and "Traceback" not in out.stderr


def test_cli_arguments_are_validated(tmp_path) -> None:
    robot = PROBLEMS / "robot6_strict.toml"
    one_line_error(run_cli("simulate", robot, "--seed", "-1", "--output", tmp_path / "x.csv"), "--seed")
    one_line_error(run_cli("simulate", robot, "--poses", "10000000000", "--output", tmp_path / "x.csv"), "--poses")
    one_line_error(run_cli("verify", robot, robot, "--poses", "1.5"), "whole number")
    one_line_error(run_cli("identify", robot, "--noise-position", "0"), "--noise-position")
    assert not (tmp_path / "x.csv").exists()
    help_text = run_cli("calibrate", "--help").stdout
    assert "0.02)" in help_text and "(default: free)" in help_text


def test_cli_output_into_a_missing_folder_or_onto_a_folder(tmp_path) -> None:
    save_measurements(measured(load_problem("robot6_strict"), 30, seed=1, noise=NoiseModel()), tmp_path / "d.csv")
    for out in (tmp_path / "missing" / "c.toml", tmp_path):
        r = run_cli("calibrate", NOMINAL, tmp_path / "d.csv", "--output", out)
        one_line_error(r)
    one_line_error(run_cli("simulate", PROBLEMS / "robot6_strict.toml", "--output", tmp_path / "no" / "x.csv"))


def test_cli_exit_status_and_output_follow_the_verdict(tmp_path) -> None:
    import json

    from casadical.cli.common import EXIT_STATUS
    from casadical.io import save_measurements
    from tests.conftest import PROBLEMS, run_cli

    nominal = PROBLEMS / "robot6_nominal.toml"
    out = tmp_path / "cal.toml"
    out.write_text("# an earlier calibration\n")
    noisy = measured(ACT, 60, seed=1, noise=NoiseModel(0.1, 0.001))
    blunders = dataclasses.replace(noisy, position=noisy.position + np.isin(np.arange(60), [5, 17, 40])[:, None] * 30.0)
    cases = {
        "ok": (measured(ACT, 60, seed=1, noise=NoiseModel()), "explicit"),
        "unidentifiable": (measured(ACT, 3, seed=1, noise=NoiseModel()), "free"),
        "relations-rejected": (measured(RELAX, 60, seed=1, noise=NoiseModel()), "explicit"),
        "model-limited": (noisy, "free"),
        "poor-fit": (blunders, "free"),
    }
    for verdict, (data, method) in cases.items():
        save_measurements(data, tmp_path / "d.csv")
        r = run_cli("calibrate", nominal, tmp_path / "d.csv", "--method", method, "--output", out, "--json")
        rep = json.loads(r.stdout)
        assert rep["verdict"] == verdict and r.returncode == EXIT_STATUS[verdict], r.stderr
        for key in ("unobserved", "unidentified", "fit", "outliers"):
            assert key in rep
        assert set(rep["fit"] or {}) >= ({"chi2", "dof", "p_value", "sigma_ratio"} if rep["fit"] else set())
        assert ("relations_test" in rep) == (method != "free" and verdict != "unidentifiable")
        if verdict not in ("ok", "model-limited"):  # a failing run leaves the earlier file as it was
            assert out.read_text() == "# an earlier calibration\n" and rep["output"] is None
        else:  # a usable model is written
            assert f"verdict {verdict}" in out.read_text()
            out.write_text("# an earlier calibration\n")
        if verdict == "model-limited":
            assert rep["cross_validation"]["position_mm"]["rms"] > 0.1
    r = run_cli("calibrate", nominal, tmp_path / "d.csv", "--output", out, "--save-anyway")
    assert r.returncode == EXIT_STATUS["poor-fit"] and "verdict poor-fit" in out.read_text()
    assert set(EXIT_STATUS.values()) == {0, 3, 4, 5, 6, 7, 8, 11}  # 10 is compensate's (rows not reached)


def test_cli_checks_the_output_before_solving(tmp_path) -> None:
    from casadical.io import save_measurements
    from tests.conftest import PROBLEMS, run_cli

    save_measurements(measured(ACT, 60, seed=1, noise=NoiseModel()), tmp_path / "d.csv")
    r = run_cli("calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "d.csv", "--output", tmp_path / "no" / "c")
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_residuals_per_pose(tmp_path) -> None:
    import json

    from casadical.io import save_measurements
    from tests.conftest import PROBLEMS, run_cli

    data = measured(ACT, 20, seed=1, noise=NoiseModel())
    data.position[7] += [5.0, 0, 0]  # a 5 mm blunder
    save_measurements(data, tmp_path / "d.csv")
    r = run_cli("residuals", PROBLEMS / "robot6_strict.toml", tmp_path / "d.csv", "--per-pose", "--json")
    per = json.loads(r.stdout)["per_pose"]
    assert len(per) == 20 and max(per, key=lambda p: p["normalized"])["pose"] == 7
    assert per[7]["normalized"] == pytest.approx(np.sqrt((250**2 + 2) / 6), rel=0.05)
    assert np.median([p["normalized"] for p in per]) < 1.5


def test_cli_verify_and_residuals(tmp_path: Path) -> None:
    out = run_cli(
        "verify",
        str(PROBLEMS / "robot6_nominal.toml"),
        str(PROBLEMS / "robot6_strict.toml"),
        "--poses",
        "500",
        "--seed",
        "1",
        "--json",
    )
    rep = json.loads(out.stdout)
    assert rep["poses"] == 500 and 200 < rep["max_mm"] < 300
    out = run_cli("verify", str(PROBLEMS / "robot6_strict.toml"), str(PROBLEMS / "robot6_strict.toml"), "--json")
    assert json.loads(out.stdout)["max_mm"] == 0.0
    csv = tmp_path / "d.csv"
    run_cli("simulate", str(PROBLEMS / "scara_strict.toml"), "--poses", "30", "--seed", "4", "--output", str(csv))
    rep = json.loads(run_cli("residuals", str(PROBLEMS / "scara_strict.toml"), str(csv), "--json").stdout)
    assert rep["poses"] == 30 and 0.005 < rep["rms_position_mm"] < 0.08


def test_cli_identify_keys() -> None:
    out = run_cli(
        "identify",
        str(PROBLEMS / "scara_strict.toml"),
        "--constrained",
        "--ratios",
        "--couplings",
        "--strategy",
        "eq16",
        "--json",
    )
    rep = json.loads(out.stdout)
    assert rep["rank"] == rep["expected"] == 19 and rep["kernel_dim"] == 0
    assert set(rep["indices"]) >= {"O1", "O2", "O3", "O4", "log_det"} and rep["condition_number"] > 1


def test_cli_calibrate_json(tmp_path: Path) -> None:
    act = load_robot(PROBLEMS / "scara_strict.toml")
    save_measurements(measured(act, noise=NoiseModel()), tmp_path / "d.csv")
    out = run_cli(
        "calibrate",
        str(PROBLEMS / "scara_nominal.toml"),
        str(tmp_path / "d.csv"),
        "--method",
        "constrained",
        "--ratios",
        "--couplings",
        "--output",
        str(tmp_path / "c.toml"),
        "--json",
    )
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    for key in (
        "method",
        "converged",
        "iterations",
        "cost_initial",
        "cost_final",
        "rms_position_mm",
        "rms_orientation_rad",
        "relation_angle_rad",
        "relation_distance_mm",
        "verdict",
        "time_s",
    ):
        assert key in rep
    assert rep["converged"] and rep["verdict"] == "ok"
    assert rep["relation_angle_rad"] < 1e-9 and rep["relation_distance_mm"] < 1e-9
    back = load_robot(tmp_path / "c.toml")
    assert max_error(act, back) < 0.2


def test_cli_explicit_relations_none(tmp_path: Path) -> None:
    act = load_problem("robot6_strict")
    save_measurements(measured(act, noise=NoiseModel()), tmp_path / "d.csv")
    outs = {}
    for extra in ([], ["--relations", "none"]):
        out = run_cli(
            "calibrate",
            str(PROBLEMS / "robot6_nominal.toml"),
            str(tmp_path / "d.csv"),
            "--method",
            "explicit",
            *extra,
            "--output",
            str(tmp_path / "c.toml"),
            "--json",
        )
        assert out.returncode == 0, out.stderr
        outs[bool(extra)] = json.loads(out.stdout)
    assert outs[True]["cost_final"] < outs[False]["cost_final"]
    assert outs[True]["relations"] == [] and len(outs[False]["relations"]) == 6
    assert max(outs[False]["relation_angle_rad"], outs[False]["relation_distance_mm"]) < 1e-9


def test_design_on_the_command_line(tmp_path):
    out = tmp_path / "poses.csv"
    robot = PROBLEMS / "robot6_nominal.toml"
    r = run_cli("design", robot, "--poses", "20", "--candidates", "800", "--output", out, "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["rank"] == rep["dimension"] == 30 and rep["value"] > rep["random_value"]
    assert rep["predicted"]["median_mm"] < rep["random_predicted"]["median_mm"]
    assert set(rep["indices"]) == {"O1", "O2", "O3", "O4", "log_det"}
    assert load_configurations(out, 6).shape == (20, 6)
    assert "warning" not in rep  # 120 equations for 30 directions
    data = tmp_path / "data.csv"
    r = run_cli("simulate", PROBLEMS / "robot6_strict.toml", "--configurations", out, "--output", data)
    assert r.returncode == 0, r.stderr
    r = run_cli("calibrate", robot, data, "--output", tmp_path / "c.toml", "--no-register")
    assert r.returncode == 0, r.stderr
    curve = tmp_path / "curve.png"
    r = run_cli("design", robot, "--poses", "12", "--candidates", "300", "--output", out, "--curve", curve)
    assert r.returncode == 0 and curve.stat().st_size > 10_000, r.stderr
    # fewer poses than calibrate accepts: said, with the number to design
    r = run_cli("design", robot, "--poses", "8", "--candidates", "300", "--output", out, "--json")
    assert r.returncode == 0 and "design at least 10 poses" in json.loads(r.stdout)["warning"], r.stdout
    r = run_cli("design", robot, "--poses", "10", "--criterion", "x", "--output", out)
    assert r.returncode == 2 and "criterion" in r.stderr


def test_tracker_workflow_on_the_command_line(tmp_path):
    rng = np.random.default_rng(21)
    actual, data = instrument(rng, n_poses=40, blunder=True)
    model = tmp_path / "nominal.toml"
    save_robot(start_model(), model)
    csv = tmp_path / "data.csv"
    save_measurements(data, csv, orientation=False, joint_unit="deg")
    out = tmp_path / "cal.toml"
    report = tmp_path / "report"
    args = ["calibrate", model, csv, "--joint-unit", "deg", "--noise-position", "0.03", "--output", out]
    r = run_cli(*args, "--holdout", "0.25", "--loss", "cauchy", "--report", report, "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    v = rep["validation"]
    for model_name in ("nominal", "calibrated"):
        assert set(v[model_name]) >= {"poses", "position_mm", "orientation_mrad", "distance_mm"}
        assert set(v[model_name]["position_mm"]) == {"mean", "rms", "std", "p95", "max"}
        assert set(v[model_name]["distance_mm"]) == {"mean", "rms", "max", "pairs"}
    assert v["nominal"]["poses"] == v["calibrated"]["poses"] == 10
    assert v["calibrated"]["position_mm"]["rms"] < 0.1 < v["nominal"]["position_mm"]["rms"]
    # each form with the reflectors on it: the geometry is the calibrated model itself
    forms = {k: f["position_mm"]["rms"] for k, f in rep["forms"].items()}
    assert list(forms) == ["nominal (base and tool fitted)", "offsets (with tool and base)", "geometry (URDF, DH)"]
    assert forms["geometry (URDF, DH)"] == v["calibrated"]["position_mm"]["rms"] < forms["offsets (with tool and base)"]
    assert (report / "report.md").exists() and (report / "residuals.png").exists()
    assert "Verdict: ok" in (report / "report.md").read_text()
    cal = load_robot(out)
    assert np.linalg.norm(cal.base[:3, 3]) > 3000
    r = run_cli("validate", out, csv, "--joint-unit", "deg", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["rows"] == data.n_poses
    r = run_cli("calibrate", model, csv, "--output", tmp_path / "x.toml", "--holdout", "1.5")
    assert r.returncode == 2 and "--holdout" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_relations_can_be_dropped_by_name(tmp_path):
    """The message names a relation to drop; the command line drops it by that name, before
    the solve; a name the model does not declare is refused with the declared ones."""
    import json as _json

    r = run_cli("simulate", PROBLEMS / "robot6_strict.toml", "--poses", 60, "--seed", 2, "--output", tmp_path / "d.csv")
    assert r.returncode == 0
    args = ("calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "d.csv", "--method", "explicit", "--output",
            tmp_path / "c.toml", "--json")  # fmt: skip
    full = _json.loads(run_cli(*args).stdout)
    assert "parallel(2, 3)" in full["relations"]
    out = _json.loads(run_cli(*args, "--drop-relation", "parallel(2, 3)").stdout)
    assert "parallel(2, 3)" not in out["relations"] and len(out["relations"]) < len(full["relations"])
    bad = run_cli(*args, "--drop-relation", "parallel(1, 6)")
    assert bad.returncode == 2 and "not a declared relation" in bad.stderr and "parallel(2, 3)" in bad.stderr


def test_validate_says_when_the_frames_differ(tmp_path):
    """A calibrated model without its registration (as a URDF holds it) validated against
    the instrument's measurements: positions metres off, distances exact; the output says
    the frames differ and names --register (before: 857 mm and no hint); a model that is
    wrong in itself gets no such hint."""
    from casadical import NoiseModel, sample_configurations, simulate
    from casadical.io import save_measurements, save_robot
    from tests.instruments import frame

    act = load_problem("ur5_actual")
    rng = np.random.default_rng(2)
    save_measurements(simulate(act.replace(base=frame(170.0, 4000.0)), sample_configurations(act, 30, rng),
                               NoiseModel(), rng), tmp_path / "d.csv")  # fmt: skip
    save_robot(act, tmp_path / "frameless.toml")
    r = run_cli("validate", tmp_path / "frameless.toml", tmp_path / "d.csv")
    assert r.returncode == 0 and "--register fits the frame first" in r.stdout, r.stdout
    r = run_cli("validate", tmp_path / "frameless.toml", tmp_path / "d.csv", "--register")
    assert "--register fits" not in r.stdout and float(r.stdout.split("rms ")[1].split(",")[0]) < 0.1, r.stdout
    save_measurements(simulate(act, sample_configurations(act, 30, rng), NoiseModel(), rng), tmp_path / "same.csv")
    r = run_cli("validate", PROBLEMS / "ur5_nominal.toml", tmp_path / "same.csv")
    assert "--register fits" not in r.stdout, r.stdout


def test_the_parsers_choices_are_the_librarys():
    """The command line offers its choices before importing the numerics; each equals the
    library's own (a method added to the registry and not to the parser fails here)."""
    from casadical.analysis.precision import ACCURACY_SIGMAS
    from casadical.analysis.robust import LOSSES
    from casadical.cli import choices
    from casadical.data.measurements import POSITION_UNITS
    from casadical.design import CRITERIA
    from casadical.io.measurements import MAX_POSES
    from casadical.methods import REGISTRY
    from casadical.unknowns import Unknowns

    assert choices.METHODS == tuple(REGISTRY)
    assert choices.LOSSES == LOSSES and choices.CRITERIA == CRITERIA
    assert choices.ACCURACY_SIGMAS == ACCURACY_SIGMAS and choices.MAX_POSES == MAX_POSES
    assert choices.UNKNOWN_FLAGS == Unknowns.FLAGS
    assert choices.POSITION_UNITS == tuple(POSITION_UNITS)


def test_the_command_line_imports_only_what_the_command_uses():
    """``import casadical.cli`` and ``casadical --help`` import no numerics; ``show``
    imports numpy but neither CasADi nor the solver's scipy.optimize."""
    import subprocess
    import sys

    probe = (
        "import sys, contextlib, io\n"
        "from casadical.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    status = main(sys.argv[1:]) if len(sys.argv) > 1 else 0\n"
        "print(sorted(m for m in ('numpy', 'casadi', 'scipy.optimize') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
    show = [sys.executable, "-c", probe, "show", str(PROBLEMS / "robot6_nominal.toml")]
    out = subprocess.run(show, capture_output=True, text=True, check=True).stdout
    assert "'casadi'" not in out and "'scipy.optimize'" not in out and "'numpy'" in out, out


def test_help_states_every_positional_each_default_once_the_statuses_and_the_version(capsys):
    from casadical.cli import build_parser, main
    from casadical.cli.common import EXIT_STATUS

    parser = build_parser()
    top = parser.format_help()
    assert all(f"{code} {verdict}" in " ".join(top.split()) for verdict, code in EXIT_STATUS.items())
    commands = parser._subparsers._group_actions[0].choices
    for name, command in commands.items():
        text = command.format_help()
        assert "(default: None)" not in text and "(default: False)" not in text, name
        formatter = command._get_formatter()
        for action in command._actions:
            if action.help:
                assert formatter._expand_help(action).lower().count("default") <= 1, (name, action.dest)
            if not action.option_strings:
                assert action.help, (name, action.dest)
    assert "(default: 0)" in commands["simulate"].format_help()  # a zero default is a default
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0 and capsys.readouterr().out.startswith("casadical ")
