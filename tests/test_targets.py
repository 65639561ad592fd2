"""Targets on the tool (a tracker's reflectors): several per pose calibrated together, what they
determine of the tool frame, home-defined points, the target column and the model file."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from casadical.analysis.identifiability import target_identifiability
from casadical.analysis.validation import holdout_split, validate
from casadical.calibration import calibrate
from casadical.data.measurements import NoiseModel, sample_configurations, simulate
from casadical.io import load_measurements, save_measurements, save_robot
from casadical.io.measurements import ReadOptions
from casadical.io.models import load_robot
from casadical.kinematics.lie import transform_from_twist
from casadical.kinematics.model import Target
from tests.instruments import NOISE, REFLECTORS, frame, instrument, point, start_model, target_points

METHODS = ["free", "constrained", "explicit"]


@pytest.mark.parametrize("method", METHODS + ["projection"])
def test_tracker_calibration_recovers_the_robot(method):
    rng = np.random.default_rng(2)
    actual, data = instrument(rng)
    res = calibrate(start_model(), data, method, noise=NOISE, register=True)
    assert res.verdict == "ok", res.message
    # the composite the data determine: every reflector over the joint ranges, in the
    # tracker's frame (the base, the joints and the offsets together)
    motor = sample_configurations(actual, 300, np.random.default_rng(3))
    err = np.linalg.norm(target_points(res.robot, motor) - target_points(actual, motor), axis=1)
    # within the noise: with 39 parameters fitted to 360 residuals the prediction error is
    # about sigma sqrt(3 p / m) = 0.017 mm rms; projection is not the optimum (paper Fig. 4)
    sigma = NOISE.position_mm * {"projection": 10.0}.get(method, 1.0)
    assert np.sqrt(np.mean(err**2)) < sigma and err.max() < 3 * sigma
    # the reflectors' geometry is the drawing's up to the mounting errors, and the true one
    # within the noise: their distances are free of any frame
    got = np.array([t.offset[:3, 3] for t in res.robot.targets])
    true = np.array([t.offset[:3, 3] for t in actual.targets])
    for i, j in ((0, 1), (0, 2), (1, 2)):
        assert abs(np.linalg.norm(got[i] - got[j]) - np.linalg.norm(true[i] - true[j])) < 0.03
    assert np.array_equal(res.robot.tool, start_model().tool)  # the tool is the gauge
    assert any("tool frame is held" in n for n in res.notes)
    assert any("registered the measurement frame" in n for n in res.notes)


def test_the_relation_test_with_targets_has_its_distribution():
    # 9 relation directions of the 6-DoF robot: 2 (cost_kept - cost_free) ~ chi2(9) when
    # the robot keeps the relations, also with three reflectors and a far, turned frame
    stats = []
    for s in range(80):
        _, data = instrument(np.random.default_rng(1000 + s))
        res = calibrate(start_model(), data, "constrained", noise=NOISE, register=True)
        assert res.relations_test.dof == 9
        stats.append(res.relations_test.statistic)
    assert abs(np.mean(stats) - 9.0) < 3 * np.sqrt(18.0 / 80)
    assert 0.5 * 18.0 < np.var(stats) < 2.0 * 18.0


def test_targets_decide_what_the_tool_frame_shows():
    robot = start_model("robot6_strict")
    motor = sample_configurations(robot, 50, np.random.default_rng(8))
    one = target_identifiability(robot, motor, ("A",), NOISE)
    three = target_identifiability(robot, motor, ("A", "B", "C"), NOISE)
    assert one.tool_directions == 3 and three.tool_directions == 6
    assert one.rank == one.columns == 24 + 3 and three.rank == three.columns == 24 + 9
    line = robot.replace(targets=(point("P", [0, 0, 50]), point("Q", [0, 0, 100]), point("R", [0, 0, 150])))
    assert target_identifiability(line, motor, ("P", "Q", "R"), NOISE).tool_directions == 5


def test_one_reflector_calibrates_with_its_offset():
    rng = np.random.default_rng(9)
    actual, data = instrument(rng)
    only_a = data.subset(np.flatnonzero(data.target == 0))
    res = calibrate(start_model(), only_a, "free", noise=NOISE, register=True)
    assert res.verdict == "ok", res.message
    motor = sample_configurations(actual, 200, np.random.default_rng(10))
    pa = simulate(res.robot, motor, targets=("A",)).position
    err = np.linalg.norm(pa - simulate(actual, motor, targets=("A",)).position, axis=1)
    assert np.sqrt(np.mean(err**2)) < NOISE.position_mm and err.max() < 3 * NOISE.position_mm


def test_stacking_three_reflectors_under_one_tool_is_not_reported_good():
    rng = np.random.default_rng(11)
    _, data = instrument(rng)
    stacked = dataclasses.replace(data, target=np.full(data.n_poses, -1), target_names=())
    res = calibrate(start_model(), stacked, "free", noise=NOISE, register=True)
    assert res.verdict == "poor-fit" and res.sigma_ratio > 10


def test_mixed_rows_and_unknown_targets_are_named():
    rng = np.random.default_rng(12)
    _, data = instrument(rng, n_poses=10)
    mixed = dataclasses.replace(data, target=np.where(np.arange(data.n_poses) == 0, -1, data.target))
    with pytest.raises(Exception, match="some rows name a target and some do not"):
        calibrate(start_model(), mixed, "free", noise=NOISE)
    renamed = dataclasses.replace(data, target_names=("A", "B", "Z"))
    with pytest.raises(Exception, match="target 'Z'"):
        calibrate(start_model(), renamed, "free", noise=NOISE)


def test_a_target_given_at_home_is_evaluated_on_each_model(tmp_path):
    # a new tool point measured at home (all readings zero) in the tracker's frame
    rng = np.random.default_rng(13)
    actual, data = instrument(rng)
    cal = calibrate(start_model(), data, "free", noise=NOISE, register=True).robot
    probe = np.array([25.0, -35.0, 140.0])
    truth = actual.replace(targets=(point("P", probe),))
    home = simulate(truth, np.zeros((1, 6)), targets=("P",)).position[0]
    motor = sample_configurations(actual, 30, rng)
    measured = simulate(truth, motor, NoiseModel(0.03, 1e-3), rng, targets=("P",))
    with_home = cal.replace(targets=(Target("P", np.eye(4), False, home),))
    path = tmp_path / "m.toml"
    save_robot(with_home, path)
    loaded = load_robot(path)
    assert np.allclose(loaded.targets[0].home, home)
    err = validate(loaded, measured).position_mm["rms"]
    assert err < 0.1  # the calibrated model's own frame fixes the offset
    # the true offset on the truth's tool is wrong on the calibrated model, whose tool frame
    # is another one (a gauge): only the home position carries over
    wrong = cal.replace(targets=(point("P", probe),))
    assert validate(wrong, measured).position_mm["rms"] > 10 * err


def test_target_column_round_trip(tmp_path):
    rng = np.random.default_rng(18)
    _, data = instrument(rng, n_poses=4)
    path = tmp_path / "t.csv"
    save_measurements(data, path, orientation=False, joint_unit="deg", comment="a tracker")
    got = load_measurements(path, 6, ReadOptions("deg"))
    assert got.target_names == ("A", "B", "C") and np.array_equal(got.target, data.target)
    assert np.allclose(got.motor, data.motor, atol=1e-12) and not got.has_orientation.any()
    assert list(got.pose_groups()) == [k // 3 for k in range(12)]


def test_model_file_base_and_targets(tmp_path):
    robot = start_model().replace(
        base=frame(170.0, 4000.0), targets=(point("A", [1, 2, 3]), Target("F", frame(30.0, 50.0), True))
    )
    path = tmp_path / "m.toml"
    save_robot(robot, path)
    back = load_robot(path)
    assert np.allclose(back.base, robot.base, atol=1e-9)
    assert [t.name for t in back.targets] == ["A", "F"] and back.targets[1].frame
    assert np.allclose(back.targets[1].offset, robot.targets[1].offset, atol=1e-12)
    bad = path.read_text().replace('name = "F"', 'name = "A"')
    path.write_text(bad)
    with pytest.raises(Exception, match=r"targets\[1\].name.*declared twice"):
        load_robot(path)


def test_distance_error_needs_no_registration():
    rng = np.random.default_rng(19)
    actual, data = instrument(rng, n_poses=15)
    right = validate(actual, data)
    wrong = validate(actual.replace(base=np.eye(4)), data)
    assert wrong.position_mm["rms"] > 1000 and right.position_mm["rms"] < 0.1
    for k in ("mean", "rms", "max", "pairs"):
        assert wrong.distance_mm[k] == pytest.approx(right.distance_mm[k], rel=1e-9)
    assert right.distance_mm["pairs"] == 3 * 15 * 14 // 2 and right.poses == 15 and right.rows == 45
    # the distance error of a perfect model is the noise of a difference: sqrt(2) sigma per axis
    assert 0.5 * NOISE.position_mm < right.distance_mm["rms"] < 2.0 * NOISE.position_mm


def test_holdout_keeps_the_targets_of_a_pose_together():
    rng = np.random.default_rng(20)
    _, data = instrument(rng, n_poses=20)
    fit, held = holdout_split(data, 0.25, np.random.default_rng(0))
    groups = data.pose_groups()
    assert set(groups[fit]).isdisjoint(groups[held]) and len(set(groups[held])) == 5
    assert fit.size + held.size == data.n_poses


@pytest.mark.parametrize("home_noise", [0.0, 0.03])
def test_test_points_given_at_home_are_carried_with_the_calibrated_reflectors(home_noise):
    """The small-arm protocol: three reflectors calibrated, two test points measured only at
    home and in the held-out poses. Every home measurement was taken in a frame 0.25 mm and
    0.2 mrad off the calibration session's (the tracker settled): the calibrated reflectors
    sit that rigid motion away from their home measurements, and a test point taken at its
    home measurement misses by it (0.5 mm at the robot, the frame being 4 m away). Carried
    with the reflectors' rigid home correction, the test points are where the actual ones
    are over the joint ranges: exact home measurements to the reflectors' own accuracy,
    noisy ones (0.03 mm) to that and their noise; their held-out rows are validated but not
    in the prediction test."""
    rng = np.random.default_rng(21)
    actual, data = instrument(rng)
    tests = {"T1": [30.0, 40.0, 150.0], "T2": [-50.0, 20.0, 120.0]}
    truth = actual.replace(targets=actual.targets + tuple(point(k, v) for k, v in tests.items()))
    names = (*REFLECTORS, *tests)
    shift = transform_from_twist(np.r_[0.15, -0.1, 0.17, 1e-4, -1.5e-4, 0.5e-4])  # the home session's frame
    noise = NoiseModel(home_noise, 1e-3) if home_noise else None
    homes = np.array([simulate(truth, np.zeros((1, 6)), noise, rng, targets=(nm,)).position[0] for nm in names])
    homes = homes @ shift[:3, :3].T + shift[:3, 3]
    start = start_model().replace(targets=tuple(Target(nm, np.eye(4), False, h) for nm, h in zip(names, homes)))
    held = simulate(truth, sample_configurations(actual, 30, rng), NOISE, rng, targets=tuple(tests))
    res = calibrate(start, data, "free", noise=NOISE, register=True, validation=held)
    assert res.verdict == "ok", res.message
    assert any("test points T1, T2, given by their home position, are carried" in n for n in res.notes)
    over = sample_configurations(actual, 300, np.random.default_rng(4))

    def error(model, names):
        return np.linalg.norm(
            simulate(model, over, targets=names).position - simulate(truth, over, targets=names).position, axis=1
        )

    carried, reflectors = error(res.robot, tuple(tests)), error(res.robot, tuple(REFLECTORS))
    # the same test points at their home measurement on the calibrated model: the shift
    missed = error(res.robot.replace(targets=res.robot.targets[:3] + start.targets[3:]), tuple(tests))
    assert np.median(missed) > 0.4
    if home_noise:
        assert np.median(carried) < np.median(missed) / 3 and carried.max() < 0.2, (carried, missed)
    else:
        assert np.median(carried) < 1.5 * np.median(reflectors) and carried.max() < 0.1, (carried, reflectors)
    assert validate(res.robot, held).position_mm["rms"] < 0.15
    assert res.prediction_test is None  # every held-out row is a test point's
    # a target neither calibrated nor given at home has no offset: refused
    other = start.replace(targets=start.targets[:3] + (point("T1", tests["T1"]), point("T2", tests["T2"])))
    with pytest.raises(Exception, match="target T1, T2 is not in the calibration data"):
        calibrate(other, data, "free", noise=NOISE, register=True, validation=held)
    # nor is a home-defined test point when no calibrated target was given at home: there
    # is nothing to carry it with
    drawn = start.replace(targets=start_model().targets + start.targets[3:])
    with pytest.raises(Exception, match="target T1, T2 is not in the calibration data"):
        calibrate(drawn, data, "free", noise=NOISE, register=True, validation=held)


def test_an_orientation_given_for_a_point_target_is_refused(tmp_path):
    """Reflector rows that also carry quaternions (a tracker exporting a made-up
    orientation): refused in one line naming the file and the target, in the library
    too (before: fitted, 4 560 times the noise, `model-limited` and written)."""
    import dataclasses

    from casadical.errors import CalibrationError
    from casadical.io import save_measurements, save_robot
    from tests.conftest import one_line_error, run_cli

    _, data = instrument(np.random.default_rng(2))
    rot = np.broadcast_to(np.eye(3), (data.n_poses, 3, 3)).copy()
    bad = dataclasses.replace(data, rotation=rot, has_orientation=np.ones(data.n_poses, bool))
    save_measurements(bad, tmp_path / "d.csv")
    save_robot(start_model(), tmp_path / "m.toml")
    one_line_error(run_cli("calibrate", tmp_path / "m.toml", tmp_path / "d.csv", "--output", tmp_path / "c.toml"),
                   "d.csv", "point target 'A'")  # fmt: skip
    with pytest.raises(CalibrationError, match="point target"):
        calibrate(start_model(), bad, "free", noise=NOISE, register=True)
