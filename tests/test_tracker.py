"""Real-measurement workflow on simulated instruments that behave like a laser tracker: a
frame metres away and turned, three reflectors on the tool, readings in degrees, noise of
0.02 to 0.05 mm, a blunder."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from casadical.calibration import calibrate
from casadical.frames import registration, rigid_fit
from casadical.identifiability import target_identifiability
from casadical.io import load_measurements, save_measurements, save_robot
from casadical.io.measurements import ReadOptions
from casadical.io.models import load_robot
from casadical.lie import transform_from_twist
from casadical.measurements import NoiseModel, sample_configurations, simulate
from casadical.model import Robot, Target
from casadical.problem import Problem, cost
from casadical.validation import holdout_split, validate
from tests.conftest import load_problem, run_cli

REFLECTORS = {"A": [80.0, 0.0, 30.0], "B": [-40.0, 70.0, 50.0], "C": [-40.0, -70.0, 60.0]}
NOISE = NoiseModel(0.03, 1e-3)
METHODS = ["free", "constrained", "explicit"]


def point(name: str, p) -> Target:
    T = np.eye(4)
    T[:3, 3] = p
    return Target(name, T)


def frame(rotation_deg: float, distance_mm: float, axis=(0.3, -0.2, 1.0)) -> np.ndarray:
    a = np.array(axis, dtype=float) / np.linalg.norm(axis)
    T = transform_from_twist(np.r_[0.0, 0.0, 0.0, np.radians(rotation_deg) * a])
    T[:3, 3] = distance_mm * np.array([0.8, -0.5, -0.33]) / np.linalg.norm([0.8, -0.5, -0.33])
    return T


def instrument(rng, n_poses=40, blunder=False, base=None, robot="robot6_strict"):
    """The actual robot, seen by a tracker 4 m away turned 170 degrees, with reflectors
    mounted up to 1.5 mm off their drawing positions; its measurements."""
    actual = load_problem(robot)
    mounted = tuple(point(k, np.add(v, rng.uniform(-1.5, 1.5, 3))) for k, v in REFLECTORS.items())
    actual = actual.replace(base=frame(170.0, 4000.0) if base is None else base, targets=mounted)
    motor = sample_configurations(actual, n_poses, rng)
    data = simulate(actual, motor, NOISE, rng, targets=tuple(REFLECTORS))
    if blunder:
        position = data.position.copy()
        position[3 * 7 + 1] += 5.0 * np.array([0.6, 0.0, 0.8])
        data = dataclasses.replace(data, position=position)
    return actual, data


def start_model(name="robot6_nominal") -> Robot:
    return load_problem(name).replace(targets=tuple(point(k, v) for k, v in REFLECTORS.items()))


def target_points(robot: Robot, motor) -> np.ndarray:
    return simulate(robot, motor, targets=tuple(REFLECTORS)).position


# ------------------------------------------------------------------ registration


def test_rigid_fit_recovers_a_transform_and_refuses_a_line():
    rng = np.random.default_rng(0)
    T = frame(123.0, 2500.0)
    src = rng.normal(0, 300, (20, 3))
    dst = src @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(rigid_fit(src, dst), T, atol=1e-9)
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(Exception, match="lie on a line"):
        rigid_fit(line, line)


def test_registration_finds_the_base_within_the_noise():
    # the model is the robot itself: registration alone must find where the tracker stands
    rng = np.random.default_rng(1)
    actual, data = instrument(rng)
    B = registration(actual.replace(base=np.eye(4)), data)
    dB = np.linalg.inv(actual.base) @ B
    assert np.linalg.norm(dB[:3, 3]) < 0.03  # mm; 120 points with 0.03 mm noise
    assert np.linalg.norm(dB[:3, :3] - np.eye(3)) < 3e-5  # rad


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


@pytest.mark.parametrize("method", METHODS + ["projection"])
def test_the_same_data_in_two_frames_give_the_same_robot(method):
    rng = np.random.default_rng(4)
    _, data = instrument(rng)
    G = frame(-95.0, 7000.0, axis=(1.0, 1.0, 0.2))
    a = calibrate(start_model(), data, method, noise=NOISE, register=True)
    b = calibrate(start_model(), data.with_frame(G), method, noise=NOISE, register=True)
    motor = sample_configurations(a.robot, 300, np.random.default_rng(5))
    pa = target_points(a.robot.replace(base=np.eye(4)), motor)
    pb = target_points(b.robot.replace(base=np.eye(4)), motor)
    assert np.abs(pa - pb).max() < 1e-6
    assert np.allclose(b.robot.base, G @ a.robot.base, atol=1e-8)
    assert abs(a.cost_final - b.cost_final) < 1e-8 * a.cost_final


@pytest.mark.parametrize("angle", [60.0, 120.0, 179.0])
def test_any_rotation_of_the_tracker_reaches_the_same_optimum(angle):
    rng = np.random.default_rng(6)
    actual, data = instrument(rng, base=frame(angle, 3000.0, axis=(0.1, 1.0, -0.4)))
    truth = cost(actual.replace(base=np.eye(4)), Problem(actual, data.with_frame(np.linalg.inv(actual.base)), NOISE))
    ref = calibrate(start_model(), data, "explicit", noise=NOISE, register=True)
    # the global optimum: the truth keeps the relations, so the best relation-keeping
    # model fits at least as well
    assert ref.cost_final <= truth
    for G in (frame(angle, 1000.0), frame(-angle, 5000.0, axis=(1, 0, 0))):
        for method in ("explicit", "constrained"):
            other = calibrate(start_model(), data.with_frame(G), method, noise=NOISE, register=True)
            assert other.verdict == ref.verdict and abs(other.cost_final - ref.cost_final) < 1e-6 * ref.cost_final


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


def test_without_registration_the_frame_goes_into_the_joints():
    # the free method reaches the optimum even from 4 m and 170 degrees away; without
    # registration the model keeps its [base] and the joints absorb the tracker's frame
    rng = np.random.default_rng(7)
    actual, data = instrument(rng)
    plain = calibrate(start_model(), data, "free", noise=NOISE, register=False)
    registered = calibrate(start_model(), data, "free", noise=NOISE, register=True)
    assert plain.verdict == registered.verdict == "ok"
    assert np.array_equal(plain.robot.base, np.eye(4))
    assert np.linalg.norm(plain.robot.joints[0].moment) > 1000  # joint 1 now sits in the tracker frame
    motor = sample_configurations(actual, 100, np.random.default_rng(8))
    assert np.abs(target_points(plain.robot, motor) - target_points(registered.robot, motor)).max() < 1e-6


# ------------------------------------------------------------------------ targets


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


# ------------------------------------------------------------------- robust loss


def _held_out_rms(res, actual, rng_seed=14):
    motor = sample_configurations(actual, 300, np.random.default_rng(rng_seed))
    err = np.linalg.norm(target_points(res.robot, motor) - target_points(actual, motor), axis=1)
    return float(np.sqrt(np.mean(err**2)))


@pytest.mark.parametrize("method", ["free", "constrained", "projection", "explicit"])
def test_a_robust_loss_survives_a_blunder(method):
    rng = np.random.default_rng(15)
    actual, clean = instrument(rng)
    position = clean.position.copy()
    position[3 * 7 + 1] += 5.0 * np.array([0.6, 0.0, 0.8])
    dirty = dataclasses.replace(clean, position=position)
    base = _held_out_rms(calibrate(start_model(), clean, method, noise=NOISE, register=True), actual)
    linear = calibrate(start_model(), dirty, method, noise=NOISE, register=True)
    assert linear.verdict == "poor-fit" and 3 * 7 + 1 in linear.outliers
    assert _held_out_rms(linear, actual) > 3 * base
    for loss in ("huber", "soft_l1", "cauchy"):
        robust = calibrate(start_model(), dirty, method, noise=NOISE, register=True, loss=loss)
        assert robust.downweighted == [3 * 7 + 1], loss
        assert _held_out_rms(robust, actual) < 1.2 * base, loss
        if method != "projection":  # the others fit the clean rows as well as the clean data
            assert robust.verdict == "ok", robust.message
    with pytest.raises(Exception, match="unknown loss"):
        calibrate(start_model(), dirty, method, noise=NOISE, loss="l2")


def test_the_robust_loss_leaves_clean_data_alone():
    rng = np.random.default_rng(16)
    _, clean = instrument(rng)
    a = calibrate(start_model(), clean, "free", noise=NOISE, register=True)
    b = calibrate(start_model(), clean, "free", noise=NOISE, register=True, loss="huber")
    assert b.downweighted == [] and abs(b.cost_final - a.cost_final) < 0.02 * a.cost_final


# ------------------------------------------------------------ formats, validation


def test_degrees_rotation_vectors_and_euler_angles_read_as_quaternions(tmp_path):
    robot = load_problem("robot6_strict")
    rng = np.random.default_rng(17)
    data = simulate(robot, sample_configurations(robot, 5, rng))
    ref = tmp_path / "q.csv"
    save_measurements(data, ref)
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_matrix(data.rotation)
    deg = np.degrees(data.motor)
    forms = {
        "rotvec": (["rx", "ry", "rz"], rot.as_rotvec(degrees=True), ReadOptions("deg", None, "deg")),
        "euler": (["a", "b", "c"], rot.as_euler("ZYX", degrees=True), ReadOptions("deg", "ZYX", "deg")),
    }
    for name, (cols, values, opts) in forms.items():
        path = tmp_path / f"{name}.csv"
        header = ",".join([f"q{i + 1}" for i in range(6)] + ["x", "y", "z"] + cols)
        rows = [",".join(repr(float(v)) for v in [*deg[i], *data.position[i], *values[i]]) for i in range(5)]
        path.write_text(header + "\n" + "\n".join(rows) + "\n")
        got = load_measurements(path, 6, opts)
        assert np.allclose(got.motor, data.motor, atol=1e-12)
        assert np.allclose(got.rotation, data.rotation, atol=1e-12), name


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


# ------------------------------------------------------------------ command line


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
    assert (report / "report.md").exists() and (report / "residuals.png").exists()
    assert "Verdict: ok" in (report / "report.md").read_text()
    cal = load_robot(out)
    assert np.linalg.norm(cal.base[:3, 3]) > 3000
    r = run_cli("validate", out, csv, "--joint-unit", "deg", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["rows"] == data.n_poses
    r = run_cli("calibrate", model, csv, "--output", tmp_path / "x.toml", "--holdout", "1.5")
    assert r.returncode == 2 and "--holdout" in r.stderr and len(r.stderr.strip().splitlines()) == 1


# -------------------------------------------------------------- anisotropic noise


def test_per_axis_noise_is_weighed_in_the_measurement_frame():
    # a tracker far more precise along two axes than along the third, in its own frame
    noise = NoiseModel(position_axes_mm=(0.01, 0.015, 0.06), orientation_rad=1e-3)
    rng = np.random.default_rng(22)
    actual, _ = instrument(rng)
    motor = sample_configurations(actual, 60, rng)
    data = simulate(actual, motor, noise, rng, targets=tuple(REFLECTORS))
    e = data.position - simulate(actual, motor, targets=tuple(REFLECTORS)).position
    assert np.allclose(e.std(axis=0), [0.01, 0.015, 0.06], rtol=0.15)  # the simulation's noise
    right = calibrate(start_model(), data, "free", noise=noise, register=True)
    assert right.verdict == "ok" and abs(right.sigma_ratio - 1) < 0.15
    swapped = NoiseModel(position_axes_mm=(0.06, 0.015, 0.01), orientation_rad=1e-3)
    wrong = calibrate(start_model(), data, "free", noise=swapped, register=True)
    assert wrong.verdict == "poor-fit" and wrong.sigma_ratio > 2.5
    explicit = calibrate(start_model(), data, "explicit", noise=noise, register=True)
    constrained = calibrate(start_model(), data, "constrained", noise=noise, register=True)
    assert abs(explicit.cost_final - constrained.cost_final) < 1e-6 * constrained.cost_final


def test_per_axis_noise_weighs_better_than_one_figure():
    # over several data sets, the right weights predict held-out poses better than the
    # isotropic figure with the same mean variance
    noise = NoiseModel(position_axes_mm=(0.005, 0.005, 0.08), orientation_rad=1e-3)
    flat = NoiseModel(position_mm=noise.position_mm, orientation_rad=1e-3)
    gains = []
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        actual, _ = instrument(rng)
        data = simulate(actual, sample_configurations(actual, 30, rng), noise, rng, targets=tuple(REFLECTORS))
        a = calibrate(start_model(), data, "free", noise=noise, register=True)
        b = calibrate(start_model(), data, "free", noise=flat, register=True)
        gains.append(_held_out_rms(b, actual) / _held_out_rms(a, actual))
    assert np.median(gains) > 2.0


def test_a_robust_loss_that_sets_aside_many_rows_is_no_fit():
    # a systematic error in 40 % of the poses (a sag the model does not have): the robust
    # loss would fit the rest and call it good; it must not
    rng = np.random.default_rng(23)
    actual, data = instrument(rng)
    sag = np.isin(data.pose_groups(), np.arange(16))
    position = data.position + np.where(sag[:, None], [0.0, 0.0, -2.0], 0.0)
    bent = dataclasses.replace(data, position=position)
    res = calibrate(start_model(), bent, "free", noise=NOISE, register=True, loss="cauchy")
    assert len(res.downweighted) > 0.1 * bent.n_poses
    assert res.verdict == "poor-fit" and "set aside" in res.message
