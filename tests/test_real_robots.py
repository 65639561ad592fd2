"""The surfaces a real robot's workflow meets: repeatability from repeats against the
simulated spread, the noise it implies, another session's held-out file, the fair
baseline, instrument exports' rounded matrices, relation warnings once, and a method's
own limit's exit status."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, save_measurements, simulate
from casadical.data.repeatability import repeatability
from casadical.errors import CalibrationError
from casadical.io import RelationWarning, load_robot, save_robot
from casadical.kinematics.lie import rotation_from_rotvec
from tests.conftest import PROBLEMS, load_problem, one_line_error, run_cli

ACT = load_problem("robot6_strict")


def _repeated(spread_mm: float, configurations: int = 40, repeats: int = 6, seed: int = 0):
    rng = np.random.default_rng(seed)
    motor = np.repeat(sample_configurations(ACT, configurations, rng), repeats, axis=0)
    return simulate(ACT, motor, NoiseModel(spread_mm, 1e-4), rng)


def test_repeatability_is_the_simulated_spread():
    """Pooled per-axis spread within 10 % of the simulated one (240 repeats: 200 dof per
    axis, the estimate's sd 5 %), ISO RP as its definition computes it by hand."""
    data = _repeated(0.05)
    rep = repeatability(data)
    t = rep.targets[0]
    assert t.configurations == 40 and t.repeats == 240
    assert np.all(np.abs(t.std_mm / 0.05 - 1) < 0.1), t.std_mm
    assert abs(rep.noise_position_mm / 0.05 - 1) < 0.06
    assert abs(rep.noise_orientation_rad / 1e-4 - 1) < 0.1
    x = data.position[:6]
    l = np.linalg.norm(x - x.mean(axis=0), axis=1)
    assert t.rp_mm[0] == pytest.approx(l.mean() + 3 * l.std(ddof=1), rel=1e-12)
    with pytest.raises(CalibrationError, match="no configuration is measured twice"):
        repeatability(simulate(ACT, sample_configurations(ACT, 20, np.random.default_rng(1))))


def test_repeatability_command_and_noise_from_it(tmp_path):
    save_measurements(_repeated(0.08), tmp_path / "r.csv")
    r = run_cli("repeatability", tmp_path / "r.csv", "--json")
    out = json.loads(r.stdout)
    assert r.returncode == 0 and {"median", "max"} <= set(out["targets"][0]["rp_mm"])
    assert set(out["targets"][0]["std_mm"]) == {"x", "y", "z"}
    stated = run_cli("calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "r.csv", "--output", tmp_path / "a.toml",
                     "--json")  # fmt: skip
    assert json.loads(stated.stdout)["verdict"] == "poor-fit"  # repeats 4 times the stated noise
    own = run_cli("calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "r.csv", "--output", tmp_path / "b.toml",
                  "--noise-repeatability", "--json")  # fmt: skip
    assert json.loads(own.stdout)["verdict"] == "ok", own.stdout
    save_measurements(simulate(ACT, sample_configurations(ACT, 20, np.random.default_rng(2))), tmp_path / "s.csv")
    one_line_error(run_cli("repeatability", tmp_path / "s.csv"), "s.csv", "no configuration is measured twice")


def test_another_session_is_registered_on_its_own(tmp_path):
    """A held-out file of another session (the tracker 3 m away and turned): refused as
    the calibration's frame's, accepted and tested with --validate-register."""
    rng = np.random.default_rng(3)
    save_measurements(simulate(ACT, sample_configurations(ACT, 60, rng), NoiseModel(), rng), tmp_path / "a.csv")
    T = np.eye(4)
    T[:3, :3] = rotation_from_rotvec([0.2, -0.1, 0.4])
    T[:3, 3] = [3000.0, 1000.0, -200.0]
    other = simulate(ACT, sample_configurations(ACT, 40, rng), NoiseModel(), rng).with_frame(T)
    save_measurements(other, tmp_path / "b.csv")
    args = ("calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "a.csv", "--output", tmp_path / "c.toml",
            "--validate", tmp_path / "b.csv", "--json")  # fmt: skip
    same_frame = json.loads(run_cli(*args).stdout)
    assert same_frame["verdict"] == "poor-fit"
    r = run_cli(*args, "--validate-register")
    out = json.loads(r.stdout)
    assert out["verdict"] == "ok", out["message"]
    assert out["prediction_test"]["f_p_value"] > 1e-3 and out["validation"]["calibrated"]["position_mm"]["rms"] < 0.05
    one_line_error(run_cli("calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "a.csv", "--output",
                           tmp_path / "c.toml", "--validate-register"), "--validate-register")  # fmt: skip


def test_the_fair_baseline_fits_base_tool_and_targets(tmp_path):
    """validation.nominal: the nominal joints with base and tool fitted; against the nominal
    as it stands (a tool 20 mm off) it is far closer, and says what it is."""
    rng = np.random.default_rng(4)
    tool = np.eye(4)
    tool[:3, 3] = [20.0, 0, 0]
    actual = ACT.replace(tool=ACT.tool @ tool)
    save_measurements(simulate(actual, sample_configurations(ACT, 60, rng), NoiseModel(), rng), tmp_path / "a.csv")
    save_measurements(simulate(actual, sample_configurations(ACT, 30, rng), NoiseModel(), rng), tmp_path / "v.csv")
    out = json.loads(
        run_cli(
            "calibrate",
            PROBLEMS / "robot6_strict.toml",
            tmp_path / "a.csv",
            "--output",
            tmp_path / "c.toml",
            "--validate",
            tmp_path / "v.csv",
            "--json",
        ).stdout  # fmt: skip
    )
    v = out["validation"]
    assert v["nominal"]["position_mm"]["rms"] < 0.1  # the joints are the actual's: base and tool suffice
    assert "base, the tool and the targets' offsets fitted" in v["nominal_is"]


def test_a_rounded_matrix_is_made_a_rotation_with_a_warning(tmp_path):
    text = (PROBLEMS / "ur5_actual.toml").read_text()
    R = rotation_from_rotvec([0.3, -0.2, 0.1])
    rows = [[f"{x:.7f}" for x in r] + ["10.0"] for r in R]
    table = "\n[tool]\nmatrix = [" + ", ".join("[" + ", ".join(r) + "]" for r in rows) + ", [0, 0, 0, 1]]\n"
    head, _, rest = text.partition("[tool]")
    rest = rest.split("\n[", 1)[1]
    (tmp_path / "m.toml").write_text(head + table + "\n[" + rest)
    with pytest.warns(UserWarning, match="nearest rotation"):
        robot = load_robot(tmp_path / "m.toml")
    assert np.abs(robot.tool[:3, :3].T @ robot.tool[:3, :3] - np.eye(3)).max() < 1e-14
    bad = rows[0][:2] + ["0.5"] + rows[0][3:]
    table = "\n[tool]\nmatrix = [[" + ", ".join(bad) + "], " + ", ".join("[" + ", ".join(r) + "]" for r in rows[1:])
    (tmp_path / "b.toml").write_text(head + table + ", [0, 0, 0, 1]]\n\n[" + rest)
    one_line_error(run_cli("show", tmp_path / "b.toml"), "tool.matrix", "not a rigid transform")


def test_broken_relations_warn_once_and_not_for_a_free_calibration(tmp_path):
    relax = load_problem("robot6_relax")
    save_robot(relax, tmp_path / "r.toml")
    with pytest.warns(RelationWarning) as caught:
        load_robot(tmp_path / "r.toml")
    assert len(caught) == 1 and "breaks" in str(caught[0].message)
    save_robot(relax, tmp_path / "f.toml", "Calibrated by casadical (free) from a and b.")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RelationWarning)
        load_robot(tmp_path / "f.toml")


def test_a_method_limit_has_its_own_exit_status(tmp_path):
    from casadical.cli import METHOD_LIMIT_STATUS

    panda = load_problem("panda_actual")
    save_measurements(simulate(panda, sample_configurations(panda, 40, np.random.default_rng(5))), tmp_path / "p.csv")
    r = run_cli("calibrate", PROBLEMS / "panda_nominal.toml", tmp_path / "p.csv", "--method", "constrained",
                "--output", tmp_path / "c.toml")  # fmt: skip
    assert r.returncode == METHOD_LIMIT_STATUS == 9 and "the method cannot" in r.stderr, r.stderr
    assert "--method explicit" in r.stderr


def test_a_few_blunder_groups_do_not_decide_the_repeatability(tmp_path):
    """40 configurations measured 6 times at 0.05 mm, two of them with one repeat 1 mm off
    (a blunder): the spread, the noise it implies and RP are the simulated ones (within 10
    %; the blunders alone would double the noise figure), the two configurations are named
    with their rows; with the noise taken from the repeats, calibrate's repeat test passes
    and names the same rows."""
    import dataclasses

    data = _repeated(0.05)
    position = data.position.copy()
    position[6 * 3 + 2] += [1.0, 0.0, 0.0]
    position[6 * 17 + 4] += [0.0, -0.7, 0.7]
    bad = dataclasses.replace(data, position=position)
    rep = repeatability(bad)
    assert abs(rep.noise_position_mm / 0.05 - 1) < 0.1, rep.noise_position_mm
    assert sorted(map(sorted, rep.blunders)) == [list(range(18, 24)), list(range(102, 108))]
    clean = repeatability(data)
    assert abs(rep.rp_mm["median"] / clean.rp_mm["median"] - 1) < 0.1
    out = rep.as_dict()
    assert set(out["rp_mm"]) == {"median", "max", "per_target"}
    save_measurements(bad, tmp_path / "r.csv")
    r = run_cli("calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "r.csv", "--output", tmp_path / "b.toml",
                "--noise-repeatability", "--json")  # fmt: skip
    msg = json.loads(r.stdout)["message"] + " ".join(json.loads(r.stdout)["notes"])
    assert "disagree among themselves" not in msg, msg
    assert "blunders" in msg and "18" in msg.split("blunders")[0], msg
    # the robust pooling keeps its level (0.1 % family-wise): on 100 clean sets of repeats at
    # most 2 name a group (measured: 1 of 200)
    assert sum(bool(repeatability(_repeated(0.05, seed=s)).blunders) for s in range(100)) <= 2
