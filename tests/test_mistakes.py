"""Gross mistakes are never ``model-limited``: readings in degrees, a joint reading the other
way, swapped columns, swapped target labels and positions in metres are ``poor-fit`` naming
the mistake (each found by refitting with it undone); a fit that cannot state its accuracy
over the ranges is ``imprecise`` whatever else is true; plausible unmodelled errors stay
``model-limited``."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, save_measurements, simulate
from casadical.analysis.mistakes import PLAUSIBLE_MM, bookkeeping_mistakes, excess
from casadical.analysis.verdict import VerdictOptions
from casadical.calibration import calibrate
from casadical.problem import Problem
from tests.conftest import PROBLEMS, load_problem, one_line_error, run_cli
from tests.instruments import NOISE as TRACKER
from tests.instruments import instrument, start_model

NOISE = NoiseModel()


def _data(actual: str, n: int, seed: int):
    act = load_problem(actual)
    rng = np.random.default_rng(seed)
    return act, simulate(act, sample_configurations(act, n, rng), NOISE, rng)


def test_readings_in_degrees_through_the_command_line(tmp_path):
    """The user's path: a file in degrees that does not say so (a controller's log)
    calibrated without --joint-unit deg, the default registration on: poor-fit (exit 4),
    the unit named with its remedy, no model written; with the flag the same file is ok.
    A file that declares its unit (``# joint unit: deg``, as ``casadical simulate``
    writes) read in another is refused in one line, before any fit."""
    r = run_cli("simulate", PROBLEMS / "robot6_strict.toml", "--poses", 60, "--seed", 3, "--joint-unit", "deg",
                "--output", tmp_path / "declared.csv")  # fmt: skip
    assert r.returncode == 0, r.stderr
    lines = (tmp_path / "declared.csv").read_text().splitlines(keepends=True)
    assert lines[0].startswith("# joint unit: deg")
    declared = ("calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "declared.csv")
    one_line_error(run_cli(*declared, "--output", tmp_path / "c.toml"), "declared.csv: line 1", "--joint-unit deg")
    assert not (tmp_path / "c.toml").exists()
    (tmp_path / "deg.csv").write_text("".join(lines[1:]))  # the same readings, undeclared
    args = ("calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "deg.csv", "--output", tmp_path / "c.toml")
    r = run_cli(*args, "--json")
    out = json.loads(r.stdout)
    assert r.returncode == 4 and out["verdict"] == "poor-fit", out["message"]
    assert out["implausible"] and "more than errors a model lacks leave" in out["message"]
    assert out["mistakes"][0]["name"] == "the joint readings are in degrees, read as radians"
    assert "--joint-unit deg" in out["message"] and out["mistakes"][0]["rms_mm"] < 0.1
    assert not (tmp_path / "c.toml").exists()
    r = run_cli(*args, "--joint-unit", "deg", "--json")
    assert r.returncode == 0, r.stdout


@pytest.mark.parametrize(("nominal", "actual", "joint"), [("ur5_nominal", "ur5_actual", 4),
                                                          ("heavy6_nominal", "heavy6_rigid", 6)])  # fmt: skip
def test_a_negated_axis_in_the_model_file_is_named(nominal, actual, joint):
    act, data = _data(actual, 80, joint)
    nom = load_problem(nominal)
    tw = nom.twists.copy()
    tw[joint - 1] = -tw[joint - 1]
    res = calibrate(nom.with_twists(tw), data, "free", register=True)
    assert res.verdict == "poor-fit" and res.implausible, res.message
    # (three parallel axes: the UR5's joints 3 and 4 reversed explain the data alike, both named)
    tied = [m.name for m in res.mistakes if m.rms_mm <= 1.5 * res.mistakes[0].rms_mm]
    assert f"joint {joint}'s reading runs the other way from its axis in the model" in tied, res.message
    assert f"joint {joint}'s reading runs the other way" in res.message
    assert not any("periodic" in e.name for e in res.effects)


def test_swapped_columns_are_named_by_the_explicit_method_not_blamed_on_relations():
    """The explicit method's relation test would reject the relations: the free fit of the
    same data is beyond any unmodelled effect, so the relations are not what is wrong."""
    act, data = _data("robot6_strict", 100, 1)
    swapped = dataclasses.replace(data, motor=data.motor[:, [1, 0, 2, 3, 4, 5]])
    res = calibrate(load_problem("robot6_nominal"), swapped, "explicit")
    assert res.verdict == "poor-fit", res.message
    assert res.mistakes[0].name == "the columns of joints 1 and 2 are swapped", res.message


@pytest.mark.parametrize("method", ["free", "constrained", "projection", "explicit"])
def test_swapped_target_labels_are_named_with_their_rows(method):
    """A tracker 4 m away, three reflectors: A and B swapped in 11 of 40 poses."""
    rng = np.random.default_rng(1)
    _, data = instrument(rng)
    target = data.target.copy()
    poses = np.random.default_rng(9).choice(40, 11, replace=False)
    for p in poses:
        target[[3 * p, 3 * p + 1]] = target[[3 * p + 1, 3 * p]]
    res = calibrate(start_model(), dataclasses.replace(data, target=target), method, noise=TRACKER, register=True)
    assert res.verdict == "poor-fit", res.message
    m = res.mistakes[0]
    assert m.name == "the target labels A/B are swapped in 22 rows", res.message
    assert set(m.rows) == {int(3 * p + k) for p in poses for k in (0, 1)}
    assert m.rms_mm < 3 * TRACKER.position_mm


@pytest.mark.parametrize("robot", ["iiwa14", "ur5"])
def test_positions_in_metres_are_named_and_read_with_their_unit(tmp_path, robot):
    """A tracker file (positions only) whose positions are in metres and do not say so:
    ``poor-fit`` (exit 4) naming metres read as millimetres and ``--position-unit m``, no
    model written; with the flag, the calibration of the file in mm (the same cost, ok).
    The reverse, a file in mm read with ``--position-unit m``: named against the unit read
    (millimetres read as metres, ``--position-unit mm``)."""
    act, data = _data(f"{robot}_actual", 60, 2)
    data = dataclasses.replace(data, has_orientation=np.zeros(data.n_poses, bool))
    save_measurements(data, tmp_path / "mm.csv", orientation=False)
    save_measurements(data, tmp_path / "m.csv", orientation=False, position_unit="m")
    for f in ("mm.csv", "m.csv"):  # as a tracker exports them: no unit line
        lines = (tmp_path / f).read_text().splitlines(keepends=True)
        assert lines[1].startswith("# position unit:")
        (tmp_path / f).write_text(lines[0] + "".join(lines[2:]))

    def calibrated(f: str, *flags):
        out = tmp_path / "c.toml"
        out.unlink(missing_ok=True)
        r = run_cli("calibrate", PROBLEMS / f"{robot}_nominal.toml", tmp_path / f, *flags, "--output", out, "--json")
        return r.returncode, json.loads(r.stdout), out.exists()

    code, ref, written = calibrated("mm.csv")
    assert code == 0 and ref["verdict"] == "ok" and written, ref["message"]
    code, out, written = calibrated("m.csv")
    assert code == 4 and out["verdict"] == "poor-fit" and not written
    assert out["mistakes"][0]["name"] == "the measured positions are in metres, read as millimetres"
    assert "state their unit (--position-unit m)" in out["message"]
    code, out, written = calibrated("m.csv", "--position-unit", "m")
    assert code == 0 and out["verdict"] == "ok" and written, out["message"]
    assert out["cost_final"] == pytest.approx(ref["cost_final"], rel=1e-9)
    code, out, written = calibrated("mm.csv", "--position-unit", "m")
    assert code == 4 and out["verdict"] == "poor-fit" and not written
    assert out["mistakes"][0]["name"] == "the measured positions are in millimetres, read as metres"
    assert "state their unit (--position-unit mm)" in out["message"]


def test_no_mistake_is_named_where_none_explains_it():
    """Readings of another program beside the measured positions: beyond the bound, and no
    bookkeeping candidate explains it; the message says so and names the other causes."""
    act, data = _data("ur5_actual", 80, 5)
    other = sample_configurations(act, 80, np.random.default_rng(55))
    res = calibrate(load_problem("ur5_nominal"), dataclasses.replace(data, motor=other), "free", register=True)
    assert res.verdict in ("poor-fit", "not-converged") and res.implausible, res.message
    assert res.mistakes == [] and "none of the bookkeeping mistakes tested" in res.message


def test_plausible_unmodelled_errors_stay_model_limited_and_the_bound_is_what_decides():
    """The compliant heavy arm (2 mm RMS, within the bound) is model-limited; with the bound
    set below its excess, poor-fit, and the bound is the excess the verdict reports."""
    act = load_problem("heavy6_actual")
    rng = np.random.default_rng(7)
    data = simulate(act, sample_configurations(act, 80, rng), NoiseModel(0.025, 1e-4), rng)
    nom = load_problem("heavy6_nominal")
    res = calibrate(nom, data, "free", noise=NoiseModel(0.025, 1e-4))
    assert res.verdict == "model-limited" and not res.implausible, res.message
    exc = excess(res.residual_position_mm, res.residual_orientation_rad, NoiseModel(0.025, 1e-4))[0]
    assert 0.5 < exc < PLAUSIBLE_MM
    tight = calibrate(nom, data, "free", noise=NoiseModel(0.025, 1e-4), verdict=VerdictOptions(plausible_mm=exc / 2))
    assert tight.verdict == "poor-fit" and tight.implausible, tight.message
    # nothing to undo: every candidate's refit is worse than the data as given
    assert bookkeeping_mistakes(Problem(nominal=nom, data=data, noise=NoiseModel(0.025, 1e-4)), res.robot) == []


def test_a_model_limited_fit_measured_in_a_small_region_is_imprecise():
    """The heavy arm measured within +-0.3 rad of one configuration: its folds predict the
    region to 0.1-0.3 mm, but over the ranges the model is mm wrong (the truth below); the
    precision gate, at the noise the folds show, says so."""
    act, nom = load_problem("heavy6_actual"), load_problem("heavy6_nominal")
    rng = np.random.default_rng(1)
    centre = sample_configurations(act, 1, rng)
    motor = centre + rng.uniform(-0.3, 0.3, (100, 6))
    noise = NoiseModel(0.025, 1e-4)
    res = calibrate(nom, simulate(act, motor, noise, rng), "free", noise=noise)
    assert res.verdict == "imprecise", res.message
    p = res.precision
    assert p.noise_scale >= res.fit.sigma_ratio > 1.5 and p.model_error_mm > 0
    assert p.accuracy_mm == pytest.approx(10 * 0.025 * p.noise_scale)
    far = sample_configurations(act, 500, np.random.default_rng(2))
    truth = np.linalg.norm(act.forward_kinematics(far)[:, :3, 3] - res.robot.forward_kinematics(far)[:, :3, 3], axis=1)
    assert truth.max() > p.accuracy_mm  # the truth: the model is not accurate over the ranges
    assert res.cross_validation.position_mm["max"] < truth.max() / 3  # and the folds cannot see it


def test_the_precision_carries_the_residuals_noise():
    """A fit 1.4 times above the stated noise (within the fit threshold, ok): its predicted
    error is the stated noise's prediction scaled by the sigma ratio, as a fit of the same
    data at the residuals' noise predicts it."""
    act, nom = load_problem("robot6_strict"), load_problem("robot6_nominal")
    rng = np.random.default_rng(3)
    data = simulate(act, sample_configurations(act, 100, rng), NoiseModel(0.028, 2.8e-4), rng)
    stated = calibrate(nom, data, "free")
    assert stated.verdict == "ok" and 1.2 < stated.fit.sigma_ratio < 1.5
    own = calibrate(nom, data, "free", noise=NoiseModel(0.028, 2.8e-4))
    s = stated.fit.sigma_ratio
    assert stated.precision.noise_scale == pytest.approx(s) and own.fit.sigma_ratio == pytest.approx(s / 1.4)
    # both noise statements weigh the same residuals (1.4 apart in both parts): the
    # covariances are 1.4^2 apart, and each prediction is scaled by its own max(1, sigma)
    expected = (0.02 * s) / (0.028 * max(1.0, s / 1.4))
    assert stated.precision.p95_mm / own.precision.p95_mm == pytest.approx(expected, rel=1e-3)


def test_mistake_rows_and_the_report_file(tmp_path):
    """The JSON names the rows of swapped labels by their place in the file (comment lines
    and the header are not rows)."""
    rng = np.random.default_rng(4)
    _, data = instrument(rng, n_poses=30)
    target = data.target.copy()
    for p in (2, 5, 11, 17, 23):
        target[[3 * p + 1, 3 * p + 2]] = target[[3 * p + 2, 3 * p + 1]]
    save_measurements(dataclasses.replace(data, target=target), tmp_path / "t.csv")
    text = (tmp_path / "t.csv").read_text()
    (tmp_path / "t.csv").write_text("# tracker session 1\n" + text)
    model = tmp_path / "m.toml"
    from casadical.io import save_robot

    save_robot(start_model(), model)
    r = run_cli("calibrate", model, tmp_path / "t.csv", "--noise-position", 0.03, "--noise-orientation", 1e-3,
                "--output", tmp_path / "c.toml", "--json")  # fmt: skip
    out = json.loads(r.stdout)
    assert r.returncode == 4, out["message"]
    m = out["mistakes"][0]
    assert m["name"] == "the target labels B/C are swapped in 10 rows"
    rows = list(csv.DictReader(line for line in (tmp_path / "t.csv").read_text().splitlines() if line[:1] != "#"))
    assert sorted(m["rows"]) == sorted(3 * p + k for p in (2, 5, 11, 17, 23) for k in (1, 2))
    assert {rows[i]["target"] for i in m["rows"]} == {"B", "C"}


def test_a_robust_loss_does_not_hide_a_mistake():
    """Readings in degrees under a Cauchy loss: the loss sets every row aside, which left no
    fit test and the verdict ``imprecise``; now ``poor-fit``, the degrees named."""
    act, data = _data("robot6_strict", 50, 11)
    res = calibrate(load_problem("robot6_nominal"), dataclasses.replace(data, motor=np.degrees(data.motor)), "free",
                    loss="cauchy")  # fmt: skip
    assert res.verdict == "poor-fit" and "set aside" in res.message, res.message
    assert res.mistakes and res.mistakes[0].name == "the joint readings are in degrees, read as radians"


@pytest.mark.parametrize(("nominal", "actual"), [("ur5_nominal", "ur5_actual"), ("iiwa14_nominal", "iiwa14_actual")])
def test_mirrored_positions_are_a_mistake_not_a_mirrored_robot(tmp_path, nominal, actual):
    """A tracker file of positions only whose z runs the other way (a left-handed frame):
    a mirrored robot, its axes reversed, fits it about as well as the robot fits the file
    as it should be where it reaches it, so the residuals cannot tell. Through the command
    line's default calibration the UR5's and the iiwa's fits stop beyond the residuals'
    bound: poor-fit (exit 4), the mirror named by its refit, no model written. The crawl
    case mirrored is fitted within the bound (it was ``unvalidated``, a model to use):
    poor-fit by its reversed axes. Fails with the turn limit at a full turn, and without
    the mirror among the candidates."""
    act, data = _data(actual, 60, 4)
    data = dataclasses.replace(data, has_orientation=np.zeros(data.n_poses, bool))
    save_measurements(data, tmp_path / "right.csv")
    save_measurements(dataclasses.replace(data, position=data.position * [1.0, 1.0, -1.0]), tmp_path / "mirror.csv")
    for name, code in (("right", 0), ("mirror", 4)):
        out_model = tmp_path / f"{name}.toml"
        r = run_cli("calibrate", PROBLEMS / f"{nominal}.toml", tmp_path / f"{name}.csv", "--output", out_model,
                    "--json")  # fmt: skip
        out = json.loads(r.stdout)
        assert r.returncode == code, out["message"]
        if code:  # beyond the residuals' bound here: the mirror named by its refit
            assert out["verdict"] == "poor-fit" and not out_model.exists(), out["message"]
            assert out["mistakes"][0]["name"].startswith("the measured positions are mirrored"), out["message"]
            assert out["mistakes"][0]["rms_mm"] < 0.1
    # the crawl case mirrored: a mirrored robot fits it within the bound (2.3 mm RMS, the
    # unmodelled joint error's), and only the reversed axes show it
    from tests.test_precision import _reflector_near_axis_6

    nom, _, crawl = _reflector_near_axis_6(0, 0.0)
    res = calibrate(nom, dataclasses.replace(crawl, position=crawl.position * [1.0, 1.0, -1.0]), "free",
                    noise=NoiseModel(0.02, 2e-4))  # fmt: skip
    assert res.verdict == "poor-fit" and "are turned up to" in res.message and res.rms_position_mm < 5, res.message


def test_positions_in_metres_measured_twice_are_still_named(tmp_path):
    """Every configuration measured twice (repeats, counted as one), positions in metres:
    the repeats' second solve starts from the first fit, and its size was compared with
    that fit's, not the model's: ``ok``, the robot a thousand times small. Now poor-fit
    naming the unit, as without the repeats. Fails with the size taken against the start
    of each solve."""
    act, data = _data("iiwa14_actual", 40, 6)
    twice = simulate(act, np.vstack([data.motor, data.motor]), NOISE, np.random.default_rng(7))
    save_measurements(dataclasses.replace(twice, position=twice.position / 1000.0), tmp_path / "m.csv")
    r = run_cli("calibrate", PROBLEMS / "iiwa14_nominal.toml", tmp_path / "m.csv", "--output", tmp_path / "c.toml",
                "--json")  # fmt: skip
    out = json.loads(r.stdout)
    assert r.returncode == 4 and out["verdict"] == "poor-fit", out["message"]
    assert "repeat" in out["message"] and out["mistakes"][0]["name"].startswith("the measured positions are in metres")
