"""The prediction test on held-out measurements: its distribution by simulation, the
verdict it gives a robot that changed between sessions, reflectors and a robust loss, bad
input, and the command line."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from casadical.analysis.validation import prediction_test, validate
from casadical.calibration import calibrate
from casadical.data.measurements import NoiseModel, sample_configurations, simulate
from casadical.errors import CalibrationError
from casadical.io import save_measurements, save_robot
from casadical.kinematics.lie import rotation_from_rotvec
from tests.conftest import load_problem, run_cli
from tests.instruments import NOISE as TRACKER_NOISE
from tests.instruments import REFLECTORS, instrument, start_model

NOISE = NoiseModel()
METHODS = ["free", "constrained", "projection", "explicit"]


def _sessions(seed: int, n_fit: int = 60, n_held: int = 20, bump: float = 0.0):
    """Calibration data and held-out data of the strict 6-DoF robot; ``bump``: joint 2's
    zero moved by that many rad between the two sessions (the held-out data are read
    against the old zero)."""
    actual = load_problem("robot6_strict")
    rng = np.random.default_rng(seed)
    data = simulate(actual, sample_configurations(actual, n_fit, rng), NOISE, rng)
    q = sample_configurations(actual, n_held, rng)
    moved = q.copy()
    moved[:, 1] += bump
    held = dataclasses.replace(simulate(actual, moved, NOISE, rng), motor=q)
    return data, held


def test_the_prediction_test_has_its_distribution():
    # few calibration poses (12), so that the model's own uncertainty is a large part of
    # the held-out residuals: the statistic over its dof averages 1 only with the
    # covariance as computed; without it (the noise alone) or with 100 times it, it does
    # not. The free fit is the constrained fit's relation-test reference, as in a study.
    nominal = load_problem("robot6_nominal")
    stats = {m: {0.0: [], 1.0: [], 100.0: []} for m in ("free", "constrained")}
    for k in range(100):
        data, held = _sessions(1000 + k, n_fit=12, n_held=10)
        fits = {"free": calibrate(nominal, data, "free")}
        fits["constrained"] = calibrate(nominal, data, "constrained", reference=fits["free"])
        for method, res in fits.items():
            # every draw counts, also the 1 % the relation test rejects by chance and the fits
            # 12 poses determine too poorly for the default accuracy (imprecise: the point here)
            assert res.converged and res.verdict in ("ok", "relations-rejected", "imprecise"), res.message
            for f, values in stats[method].items():
                test = prediction_test(res.robot, f * res.covariance if f else None, held, NOISE)
                assert test.dof == 60 and test.rows == 10
                values.append(test.statistic / test.dof)
    for method, by_factor in stats.items():
        mean = {f: float(np.mean(v)) for f, v in by_factor.items()}
        se = float(np.std(by_factor[1.0], ddof=1) / np.sqrt(len(by_factor[1.0])))
        print(f"{method}: statistic/dof by covariance factor {mean}, standard error {se:.3f}")  # the README's figures
        assert abs(mean[1.0] - 1.0) < 3 * se, (method, mean, se)
        assert mean[0.0] > 1.0 + 10 * se and mean[100.0] < 1.0 - 10 * se, (method, mean, se)


@pytest.mark.parametrize("method", METHODS)
def test_a_robot_that_changed_between_sessions_is_not_ok(method):
    nominal = load_problem("robot6_nominal")
    data, held = _sessions(7)
    _, bumped = _sessions(7, bump=5e-4)  # the same calibration data; 0.5 mrad on joint 2
    alone = calibrate(nominal, data, method)
    assert alone.verdict == "ok" and alone.prediction_test is None
    clean = calibrate(nominal, data, method, validation=held)
    t = clean.prediction_test
    assert clean.verdict == "ok", clean.message
    assert t.ratio < 1.3 and t.with_covariance == (method != "projection")
    assert np.allclose(clean.robot.twists, alone.robot.twists)  # the test changes no model
    moved = calibrate(nominal, data, method, validation=bumped)
    rms = validate(alone.robot, bumped).position_mm["rms"]
    print(f"{method}: held-out rms {rms:.3g} mm, ratio {moved.prediction_test.ratio:.3g}")  # the README's figures
    assert moved.verdict == "poor-fit" and moved.prediction_test.ratio > 3
    assert (
        moved.message.startswith("poor-fit: the held-out residuals are") and "on its own data: the fit" in moved.message
    )
    assert moved.summary()["prediction_test"]["ratio"] == moved.prediction_test.ratio


def test_a_verdict_other_than_ok_is_kept_with_the_test():
    nominal = load_problem("robot6_nominal")
    actual = load_problem("robot6_relax")
    rng = np.random.default_rng(3)
    data = simulate(actual, sample_configurations(actual, 60, rng), NOISE, rng)
    held = simulate(actual, sample_configurations(actual, 20, rng), NOISE, rng)
    res = calibrate(nominal, data, "constrained", validation=held)
    assert res.verdict == "relations-rejected" and res.prediction_test.ratio > 1.5


def test_held_out_reflectors_in_the_trackers_frame():
    # a tracker 4 m away, three reflectors, positions only; held-out poses of the same
    # session pass, with reflector B knocked 0.3 mm between the sessions they do not, and
    # a blunder among them is set aside by a robust loss (and fails plain least squares)
    rng = np.random.default_rng(31)
    actual, data = instrument(rng, n_poses=40)
    motor = sample_configurations(actual, 15, rng)
    held = simulate(actual, motor, TRACKER_NOISE, rng, targets=tuple(REFLECTORS))
    knocked = list(actual.targets)
    T = knocked[1].offset.copy()
    T[:3, 3] += [0.3, 0.0, 0.0]
    knocked[1] = dataclasses.replace(knocked[1], offset=T)
    other = simulate(actual.replace(targets=tuple(knocked)), motor, TRACKER_NOISE, rng, targets=tuple(REFLECTORS))
    for method in ("free", "explicit"):
        ok = calibrate(start_model(), data, method, noise=TRACKER_NOISE, register=True, validation=held)
        assert ok.verdict == "ok" and ok.prediction_test.dof == 3 * held.n_poses, ok.message
        bad = calibrate(start_model(), data, method, noise=TRACKER_NOISE, register=True, validation=other)
        assert bad.verdict == "poor-fit" and bad.prediction_test.ratio > 1.5, bad.message
    position = held.position.copy()
    position[5] += [3.0, 0.0, -1.0]
    blunder = dataclasses.replace(held, position=position)
    linear = calibrate(start_model(), data, "free", noise=TRACKER_NOISE, register=True, validation=blunder)
    assert linear.verdict == "poor-fit" and linear.prediction_test.set_aside == []
    robust = calibrate(
        start_model(), data, "free", noise=TRACKER_NOISE, register=True, validation=blunder, loss="cauchy"
    )
    assert robust.verdict == "ok" and robust.prediction_test.set_aside == [5], robust.message
    assert robust.prediction_test.dof == 3 * (held.n_poses - 1)


def test_bad_held_out_data_are_named():
    nominal = load_problem("robot6_nominal")
    data, held = _sessions(5, n_fit=20, n_held=3)
    with pytest.raises(CalibrationError, match=r"^validation: 5 joint readings per pose, the model has 6"):
        calibrate(nominal, data, validation=dataclasses.replace(held, motor=held.motor[:, :5]))
    position = held.position.copy()
    position[1, 2] = np.nan
    with pytest.raises(CalibrationError, match=r"^validation\.position: contains NaN"):
        calibrate(nominal, data, validation=dataclasses.replace(held, position=position))
    rng = np.random.default_rng(4)
    actual, tracked = instrument(rng, n_poses=20)
    only_a = simulate(actual, sample_configurations(actual, 3, rng), TRACKER_NOISE, rng, targets=("A",))
    with pytest.raises(CalibrationError, match=r"^validation: target B, C is not in the calibration data"):
        calibrate(start_model(), only_a, noise=TRACKER_NOISE, register=True, validation=tracked)
    with pytest.raises(CalibrationError, match=r"^validation: name targets in both"):
        calibrate(start_model(), tracked, noise=TRACKER_NOISE, register=True, validation=held)


def test_the_command_line_fails_a_model_its_held_out_poses_reject(tmp_path):
    data, bumped = _sessions(9, bump=5e-4)
    model = tmp_path / "nominal.toml"
    save_robot(load_problem("robot6_nominal"), model)
    files = {}
    for name, d in (("data", data), ("held", bumped)):
        files[name] = tmp_path / f"{name}.csv"
        save_measurements(d, files[name])
    out = tmp_path / "cal.toml"
    r = run_cli("calibrate", model, files["data"], "--validate", files["held"], "--output", out, "--no-register")
    assert r.returncode == 4, r.stderr
    assert "prediction test: held-out residuals" in r.stdout and not out.exists()
    r = run_cli("calibrate", model, files["data"], "--validate", files["held"], "--output", out, "--json")
    rep = json.loads(r.stdout)
    assert r.returncode == 4 and rep["verdict"] == "poor-fit" and rep["prediction_test"]["ratio"] > 3
    r = run_cli("calibrate", model, files["data"], "--output", out)
    assert r.returncode == 0 and out.exists(), r.stdout


def test_held_out_orientations_are_not_judged_when_positions_calibrated():
    # positions only calibrate no tool orientation (held at the start, 2 mrad off here):
    # the held-out orientations are left out of the test, not blamed on the robot
    nominal = load_problem("robot6_nominal")
    tilted = nominal.tool @ np.block([[rotation_from_rotvec([2e-3, 0.0, 0.0]), np.zeros((3, 1))], [np.zeros(4)]])
    tilted[3, 3] = 1.0
    data, held = _sessions(8)
    positions = dataclasses.replace(data, has_orientation=np.zeros(data.n_poses, bool))
    res = calibrate(nominal.replace(tool=tilted), positions, "free", validation=held)
    assert res.verdict == "ok" and res.prediction_test.dof == 3 * held.n_poses, res.message
    assert any("leaves the held-out orientations out" in n for n in res.notes)
    res = calibrate(nominal.replace(tool=tilted), data, "free", validation=held)  # full poses see the tilt
    assert res.verdict == "ok" and res.prediction_test.dof == 6 * held.n_poses, res.message


def test_held_out_rows_that_repeat_calibration_rows_are_noted():
    nominal = load_problem("robot6_nominal")
    data, held = _sessions(6, n_fit=30, n_held=10)
    same = calibrate(nominal, data, "free", validation=data)
    assert any(n.startswith("30 of the 30 held-out rows repeat calibration rows") for n in same.notes)
    four = data.subset(slice(0, 4))
    mixed = dataclasses.replace(
        held,
        motor=np.concatenate([four.motor, held.motor]),
        position=np.concatenate([four.position, held.position]),
        rotation=np.concatenate([four.rotation, held.rotation]),
        has_orientation=np.concatenate([four.has_orientation, held.has_orientation]),
        target=None,
    )
    mixed = calibrate(nominal, data, "free", validation=mixed)
    assert any(n.startswith("4 of the 14 held-out rows repeat") for n in mixed.notes), mixed.notes
    assert not any("repeat" in n for n in calibrate(nominal, data, "free", validation=held).notes)
