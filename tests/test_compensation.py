"""What reaches the controller, against ground truth: a program compensated with the
calibrated model of the deflecting heavy arm lands, on the actual arm, within the
calibration's predicted accuracy; offsets-only fits; the accuracy of each form; every
output read back."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, simulate
from casadical.calibration import calibrate
from casadical.compensation import compensate, offsets_fit, offsets_of, with_offsets
from casadical.io import save_measurements, save_robot
from casadical.io.measurements import load_configurations, save_configurations
from casadical.unknowns import Unknowns
from tests.conftest import PROBLEMS, load_problem, one_line_error, run_cli

NOM, ACT = load_problem("heavy6_nominal"), load_problem("heavy6_actual")


@pytest.fixture(scope="module")
def calibrated():
    rng = np.random.default_rng(0)
    data = simulate(ACT, sample_configurations(ACT, 100, rng), NoiseModel(), rng)
    return calibrate(NOM, data, "free", unknowns=Unknowns(compliance=True)), data


def _inner(n: int, seed: int) -> np.ndarray:
    """Program readings a little inside the ranges (a program near a limit may need the
    correction to cross it: its own test)."""
    r = NOM.ranges
    span = r[:, 1] - r[:, 0]
    lo, hi = r[:, 0] + 0.1 * span, r[:, 1] - 0.1 * span
    return np.random.default_rng(seed).uniform(lo, hi, (n, NOM.n))


def test_a_compensated_program_lands_within_the_predicted_accuracy(calibrated):
    """200 programmed poses (the nominal model's at the program's readings): uncorrected,
    the actual arm misses them by the nominal error (tens of mm); corrected with the
    calibrated model (geometry and compliance), by no more than the calibration's
    predicted largest error over the ranges (its 95th percentile), every row reached."""
    res, _ = calibrated
    prog = _inner(200, 1)
    desired = NOM.forward_kinematics(prog)
    miss = np.linalg.norm(ACT.forward_kinematics(prog)[:, :3, 3] - desired[:, :3, 3], axis=1)
    assert miss.mean() > 10
    c = compensate(res.robot, prog, desired)
    # every row is reached but those near the wrist's singularity (joint 5 near zero),
    # where joints 4 and 6 would trade large opposite turns: named with the joint and turn
    wrist = np.abs(np.sin(prog[:, 4])) < 0.2
    assert np.all(c.reached | wrist), [r for r, w in zip(c.reasons, wrist) if r and not w]
    for i in np.flatnonzero(~c.reached):
        assert "singularity" in c.reasons[i] and "would turn joint" in c.reasons[i] or "would turn" in c.reasons[i]
    land = np.linalg.norm(ACT.forward_kinematics(c.motor)[:, :3, 3] - desired[:, :3, 3], axis=1)
    assert land[c.reached].max() < res.precision.p95_mm, (land.max(), res.precision.p95_mm)
    # the program's branch: the minimum-norm correction, no joint turned more than 10 mrad
    # per mm (a mrad counted as a mm) of the error removed
    largest = np.abs(c.correction[c.reached]).max(axis=1)
    removed = c.nominal_error_mm[c.reached]
    assert np.median(largest) < 0.1 and np.all(largest < 0.01 * (removed + 1e3 * 0.1) + 1e-3)
    assert c.residual_mm[c.reached].max() < 1e-6
    # the geometric model alone leaves the deflection: millimetres
    geo = compensate(res.robot.replace(compliance=None), prog, desired)
    land_geo = np.linalg.norm(ACT.forward_kinematics(geo.motor)[:, :3, 3] - desired[:, :3, 3], axis=1)
    both = c.reached & geo.reached
    assert land_geo[both].mean() > 20 * land[both].mean()


def test_rows_that_cannot_be_reached_are_named_and_kept(calibrated):
    res, _ = calibrated
    prog = _inner(3, 2)
    desired = NOM.forward_kinematics(prog)
    desired[1, :3, 3] += [10_000.0, 0, 0]  # 10 m out of reach
    edge = prog[2].copy()
    edge[1] = NOM.ranges[1, 0]  # joint 2 at its limit
    prog[2] = edge
    desired[2] = NOM.forward_kinematics(edge)
    desired[2, 2, 3] -= 30.0  # 30 mm lower: beyond the limit
    c = compensate(res.robot, prog, desired)
    assert c.reached.tolist() == [True, False, False]
    # 10 m away: out of reach, not blamed on the limit a joint ran into on the way
    assert "out of reach" in c.reasons[1] and "limit is in the way" not in c.reasons[1], c.reasons[1]
    assert "limit is in the way (joint 2" in c.reasons[2], c.reasons[2]
    assert np.array_equal(c.motor[1:], prog[1:])  # left as programmed


def test_position_only_programs_leave_the_orientation_free(calibrated):
    res, _ = calibrated
    prog = _inner(20, 3)
    desired = NOM.forward_kinematics(prog)
    c = compensate(res.robot, prog, desired, orientation=False)
    assert c.complete
    land = res.robot.forward_kinematics(c.motor)
    assert np.abs(land[:, :3, 3] - desired[:, :3, 3]).max() < 1e-6


def test_offsets_of_a_model_match_offsets_of_its_data(calibrated):
    """The offsets-only approximation of the calibrated model, and offsets fitted to the
    calibration data themselves, predict held-out poses alike (within 3 %), and far worse
    than the full model: the geometry the offsets cannot take."""
    res, data = calibrated
    held = simulate(ACT, sample_configurations(ACT, 100, np.random.default_rng(4)))
    of_model = offsets_of(res.robot, NOM)
    of_data = offsets_fit(NOM, data, register=False)

    def rms(robot):
        return float(np.sqrt(np.mean(np.sum((robot.forward_kinematics(held.motor)[:, :3, 3] - held.position) ** 2, 1))))

    a, b = rms(of_model.robot), rms(of_data.robot)
    assert abs(a - b) < 0.03 * b, (a, b)
    assert rms(res.robot) < 0.02 * a
    assert "joint1" in of_model.tied  # joint 1's axis is the base's vertical


def test_with_offsets_is_reading_plus_offset():
    delta = np.array([0.01, -0.02, 0.005, 0.03, -0.01, 0.02])
    q = sample_configurations(NOM, 30, np.random.default_rng(5))
    a = with_offsets(NOM, delta).forward_kinematics(q)
    b = NOM.forward_kinematics(q + delta)
    assert np.abs(a - b).max() < 1e-9


def test_commands_and_their_outputs_round_trip(tmp_path, calibrated):
    res, data = calibrated
    save_robot(res.robot, tmp_path / "c.toml", "Calibrated by casadical (free) from the test's data.")
    prog = _inner(30, 6)
    save_configurations(prog, tmp_path / "prog.csv")
    r = run_cli("compensate", tmp_path / "c.toml", tmp_path / "prog.csv", "--nominal", PROBLEMS / "heavy6_nominal.toml",
                "--output", tmp_path / "out.csv", "--json")  # fmt: skip
    out = json.loads(r.stdout)
    assert r.returncode == 0 and out["reached"] == 30, r.stderr
    corrected = load_configurations(tmp_path / "out.csv", 6)
    land = ACT.forward_kinematics(corrected)[:, :3, 3]
    assert np.abs(land - NOM.forward_kinematics(prog)[:, :3, 3]).max() < res.precision.p95_mm
    # desired poses as a measurement file, one of them out of reach: status 10, the row named
    poses = simulate(NOM, prog)
    poses = type(poses)(poses.motor, poses.position + np.isin(np.arange(30), [4])[:, None] * 5000.0, poses.rotation,
                        poses.has_orientation)  # fmt: skip
    save_measurements(poses, tmp_path / "poses.csv")
    r = run_cli("compensate", tmp_path / "c.toml", tmp_path / "poses.csv", "--output", tmp_path / "o2.csv", "--json")
    assert r.returncode == 10 and list(json.loads(r.stdout)["not_reached"]) == ["4"], r.stdout
    one_line_error(run_cli("compensate", tmp_path / "c.toml", tmp_path / "prog.csv", "--output", tmp_path / "x.csv"),
                   "--nominal")  # fmt: skip
    for suffix in (".toml", ".json", ".yaml"):
        r = run_cli(
            "offsets", PROBLEMS / "heavy6_nominal.toml", tmp_path / "c.toml", "--output", tmp_path / f"o{suffix}"
        )
        assert r.returncode == 0, r.stderr
    doc = tomllib.loads((tmp_path / "o.toml").read_text())
    assert doc["offsets"] == json.loads((tmp_path / "o.json").read_text())["offsets"]
    import yaml

    assert yaml.safe_load((tmp_path / "o.yaml").read_text())["offsets"] == doc["offsets"]
    assert doc["units"]["lengths"] == "mm" and set(doc["tool"]) >= {"kuka_abc_deg", "abb_quaternion_wxyz"}
    one_line_error(run_cli("offsets", PROBLEMS / "heavy6_nominal.toml", tmp_path / "c.toml", "--output",
                           tmp_path / "o.txt"), "expected .toml, .yaml or .json")  # fmt: skip


def test_the_accuracy_of_each_form(tmp_path, calibrated):
    """nominal > offsets > the compliance model's geometry alone > the geometry fitted to it
    (what a URDF holds) > geometry and compliance, on held-out poses."""
    res, _ = calibrated
    save_robot(res.robot, tmp_path / "c.toml", "Calibrated by casadical (free) from the test's data.")
    save_measurements(simulate(ACT, sample_configurations(ACT, 60, np.random.default_rng(7))), tmp_path / "h.csv")
    r = run_cli("forms", PROBLEMS / "heavy6_nominal.toml", tmp_path / "c.toml", tmp_path / "h.csv", "--json")
    rms = [v["position_mm"]["rms"] for v in json.loads(r.stdout).values()]
    assert len(rms) == 5 and rms == sorted(rms, reverse=True), rms
    assert rms[-1] < 0.1


def test_the_report_has_the_accuracy_of_each_form(tmp_path, calibrated):
    """``calibrate --validate --report``: the same five forms in the JSON and the report, in
    the order of their accuracy, the compensated form at the calibration's accuracy, and the
    URDF's row (the geometry fitted to the compliance model over the data's region) at a
    geometric calibration's own held-out figure (before: the compliance model's geometry
    alone, 2-3 times worse)."""
    _, data = calibrated
    save_measurements(data, tmp_path / "d.csv")
    save_measurements(simulate(ACT, sample_configurations(ACT, 60, np.random.default_rng(7))), tmp_path / "h.csv")
    out = ["--report", tmp_path / "rep", "--output", tmp_path / "c.toml", "--json"]
    r = run_cli("calibrate", PROBLEMS / "heavy6_nominal.toml", tmp_path / "d.csv", "--compliance", "--validate",
                tmp_path / "h.csv", *out)  # fmt: skip
    assert r.returncode == 0, r.stderr
    forms = json.loads(r.stdout)["forms"]
    rms = [v["position_mm"]["rms"] for v in forms.values()]
    assert len(rms) == 5 and rms == sorted(rms, reverse=True) and rms[-1] < 0.1, forms
    r = run_cli("calibrate", PROBLEMS / "heavy6_nominal.toml", tmp_path / "d.csv", "--validate", tmp_path / "h.csv",
                "--output", tmp_path / "g.toml", "--json")  # fmt: skip
    geometric = json.loads(r.stdout)["forms"]["geometry (URDF, DH)"]["position_mm"]["rms"]
    urdf = forms["geometry fitted to it (URDF, DH)"]["position_mm"]["rms"]
    assert abs(urdf - geometric) < 0.02 * geometric, (urdf, geometric)
    assert forms["geometry of the compliance model, without it"]["position_mm"]["rms"] > 1.5 * geometric
    text = (tmp_path / "rep" / "report.md").read_text()
    table = text[text.index("## What reaches the controller") :].split("\n## ")[0]
    assert all(f"| {name} | {v['position_mm']['rms']:.4g} |" in table for name, v in forms.items()), table


def _ur5_registered(tmp_path):
    """The README's tracker workflow on the UR5: data 4 m from the base and turned 170
    degrees, calibrated through the command line's default registration."""
    from tests.instruments import frame

    nom, act = load_problem("ur5_nominal"), load_problem("ur5_actual")
    T = frame(170.0, 4000.0)
    rng = np.random.default_rng(1)
    save_measurements(simulate(act.replace(base=T), sample_configurations(act, 100, rng), NoiseModel(), rng),
                      tmp_path / "d.csv")  # fmt: skip
    r = run_cli("calibrate", PROBLEMS / "ur5_nominal.toml", tmp_path / "d.csv", "--output", tmp_path / "c.toml")
    assert r.returncode == 0, r.stdout + r.stderr
    from casadical.io import load_robot

    return nom, act, T, load_robot(tmp_path / "c.toml")


def test_a_registered_calibration_compensates_in_the_robots_frame(tmp_path):
    """The program's poses are in the robot's base frame, not the tracker's: the registration
    in the calibrated file's [base] is left out (before, 0 of 200 rows: 'would miss by
    853 mm'). The reached rows land on the actual arm (seen from the calibrated robot's
    frame) within 0.05 mm median and 0.2 mm max; every row away from the limits and the
    singularities (elbow straight, wrist aligned) but a few is reached; the rest are named."""
    nom, act, T, cal = _ur5_registered(tmp_path)
    prog = sample_configurations(nom, 200, np.random.default_rng(2))
    save_configurations(prog, tmp_path / "prog.csv")
    r = run_cli("compensate", tmp_path / "c.toml", tmp_path / "prog.csv", "--nominal", PROBLEMS / "ur5_nominal.toml",
                "--output", tmp_path / "out.csv", "--json")  # fmt: skip
    out = json.loads(r.stdout)
    assert r.returncode in (0, 10) and out["nominal_error_mm"]["max"] < 100, out["nominal_error_mm"]
    rows = load_configurations(tmp_path / "out.csv", 6)
    reached = np.ones(200, bool)
    reached[[int(k) for k in out["not_reached"]]] = False
    seen = act.replace(base=np.linalg.inv(cal.base) @ T)  # the actual arm in the calibrated robot's frame
    land = np.linalg.norm(seen.forward_kinematics(rows)[:, :3, 3] - nom.forward_kinematics(prog)[:, :3, 3], axis=1)
    assert np.median(land[reached]) < 0.05 and land[reached].max() < 0.2, (np.median(land[reached]), land.max())
    lo, hi = nom.ranges[:, 0], nom.ranges[:, 1]
    away = (np.minimum(prog - lo, hi - prog).min(axis=1) > 0.3) & (np.abs(np.sin(prog[:, 2])) > 0.3)
    away &= np.abs(np.sin(prog[:, 4])) > 0.3
    assert reached[away].mean() > 0.85, reached[away].mean()
    kinds = ("joint limit", "singularity", "out of reach")
    assert all(any(k in why for k in kinds) for why in out["not_reached"].values()), out["not_reached"]
    # the truth: a row named out of reach or singular cannot be reached by the actual arm near
    # its program's readings either (an independent solver, scipy's LM, on the actual arm)
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    want = nom.forward_kinematics(prog)

    def miss(q, k):
        g = seen.forward_kinematics(q)
        turn = Rotation.from_matrix(g[:3, :3] @ want[k, :3, :3].T).as_rotvec()
        return np.r_[g[:3, 3] - want[k, :3, 3], 1e3 * turn]

    named = [int(k) for k, why in out["not_reached"].items() if "joint limit" not in why]
    assert named
    for k in named:
        s = least_squares(miss, prog[k], args=(k,), method="lm", xtol=1e-15, ftol=1e-15)
        assert np.linalg.norm(s.fun) > 1e-3 or np.abs(s.x - prog[k]).max() > 0.3, (k, out["not_reached"][str(k)])


def test_program_files_read_like_measurement_files_and_keep_their_unit(tmp_path):
    """A pose program with a comment line first is read as the file says (before: the
    nominal's poses, 44.6 mm off, every row 'reached'); a program in degrees is written back
    in degrees and says so; bad programs are refused in one line."""
    nom, act, T, cal = _ur5_registered(tmp_path)
    prog = sample_configurations(nom, 20, np.random.default_rng(3))
    poses = simulate(nom, prog)
    save_measurements(poses, tmp_path / "p.csv")
    (tmp_path / "p.csv").write_text("# cell 3, program 12\n" + (tmp_path / "p.csv").read_text())
    r = run_cli("compensate", tmp_path / "c.toml", tmp_path / "p.csv", "--output", tmp_path / "o.csv", "--json")
    assert r.returncode in (0, 10), r.stderr
    rows = load_configurations(tmp_path / "o.csv", 6)
    ok = np.array([str(i) not in json.loads(r.stdout)["not_reached"] for i in range(20)])
    got = cal.replace(base=np.eye(4)).forward_kinematics(rows[ok])[:, :3, 3]
    assert np.abs(got - poses.position[ok]).max() < 1e-5
    # degrees in, degrees out
    deg = tmp_path / "deg.csv"
    deg.write_text("q1,q2,q3,q4,q5,q6\n" + "\n".join(",".join(repr(float(v)) for v in np.degrees(q)) for q in prog))
    r = run_cli("compensate", tmp_path / "c.toml", deg, "--nominal", PROBLEMS / "ur5_nominal.toml", "--joint-unit",
                "deg", "--output", tmp_path / "od.csv", "--json")  # fmt: skip
    assert json.loads(r.stdout)["joint_unit"] == "deg"
    text = (tmp_path / "od.csv").read_text()
    assert "# joint unit: deg" in text
    back = load_configurations(tmp_path / "od.csv", 6, "deg")
    assert np.abs(back - prog).max() < 1.0  # corrections, not a factor 57
    # refused in one line, before any work
    (tmp_path / "seven.csv").write_text("q1,q2,q3,q4,q5,q6,q7\n" + "0,0,0,0,0,0,0\n")
    (tmp_path / "payload.csv").write_text("q1,q2,q3,q4,q5,q6,payload\n" + "0,0,0,0,0,0,200\n")
    (tmp_path / "empty.csv").write_text("# nothing\n")
    nominal = ("--nominal", PROBLEMS / "ur5_nominal.toml")
    for name, words in (("seven.csv", "7 joint columns"), ("payload.csv", "payload"), ("empty.csv", "empty program")):
        one_line_error(run_cli("compensate", tmp_path / "c.toml", tmp_path / name, *nominal, "--output",
                               tmp_path / "x.csv"), name, words)  # fmt: skip
    one_line_error(run_cli("compensate", tmp_path / "c.toml", deg, *nominal, "--output", tmp_path / "x.toml"),
                   "is a CSV")  # fmt: skip


def test_a_reflector_calibrated_arm_compensates_its_tcp(tmp_path):
    """Calibrated with three reflectors (the tool held, the reflectors' offsets calibrated);
    a program of the TCP target's poses (a target column naming one target) is compensated
    for that target: the reflector lands where the program says on the actual arm."""
    from casadical.kinematics.model import Target
    from tests.instruments import NOISE as TRACKER
    from tests.instruments import instrument, start_model

    rng = np.random.default_rng(5)
    actual, data = instrument(rng)
    res = calibrate(start_model(), data, "free", noise=TRACKER, register=True)
    save_robot(res.robot, tmp_path / "c.toml")
    prog = sample_configurations(actual, 20, np.random.default_rng(6))
    nominal_a = start_model().replace(base=np.eye(4))
    want = simulate(nominal_a, prog, targets=("A",))
    save_measurements(want, tmp_path / "tcp.csv")
    r = run_cli("compensate", tmp_path / "c.toml", tmp_path / "tcp.csv", "--position-only", "--output",
                tmp_path / "o.csv", "--json")  # fmt: skip
    out = json.loads(r.stdout)
    # (the 6-DoF robot's nominal is 274 mm off: a row near a limit may need to cross it)
    assert r.returncode in (0, 10) and out["reached"] >= 18, out
    assert all("joint limit" in why for why in out["not_reached"].values()), out
    rows = load_configurations(tmp_path / "o.csv", 6)
    ok = np.array([str(i) not in out["not_reached"] for i in range(20)])
    seen = actual.replace(base=np.linalg.inv(res.robot.base) @ actual.base)
    land = simulate(seen, rows, targets=("A",)).position
    assert np.abs(land - want.position)[ok].max() < 0.1
    assert isinstance(res.robot.targets[0], Target)


def test_offsets_of_a_registered_calibration_hold_no_arbitrary_value(tmp_path):
    """The UR5 calibrated through the default registration: the offsets are fitted in the
    robot's frame (the registration out of the file's base), joint 1's offset, a turn of the
    base (and joint 6's, a turn of the tool), is held at the nominal's zero with the base
    (tool) correction carrying it (before: 0.630
    rad with a base turned 143 degrees), the tied list names the joints, the offsets are no
    worse than none on what they were fitted to, and the file names its units."""
    import dataclasses

    import yaml

    nom, act, T, cal = _ur5_registered(tmp_path)
    named = nom.replace(joints=tuple(dataclasses.replace(j, name=f"j{i + 1}: {{offset: 99}}") for i, j in
                                     enumerate(nom.joints)))  # fmt: skip
    save_robot(named, tmp_path / "named.toml")
    for suffix in (".yaml", ".toml", ".json"):
        r = run_cli("offsets", tmp_path / "named.toml", tmp_path / "c.toml", "--output", tmp_path / f"o{suffix}",
                    "--json")  # fmt: skip
        assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    # joint 1's offset is a turn of the base about its axis, joint 6's a turn of the tool
    tied = ["j1: {offset: 99}", "j6: {offset: 99}"]
    assert out["tied"] == tied and all(out["offsets"][k] == 0.0 for k in tied)
    assert out["rms_mm"] <= out["nominal_rms_mm"] + 1e-9
    assert np.linalg.norm(out["base"]["xyz_mm"]) < 100  # a correction, not the tracker 4 m away
    doc = yaml.safe_load((tmp_path / "o.yaml").read_text())
    assert list(doc["offsets"]) == [f"j{i}: {{offset: 99}}" for i in range(1, 7)]  # quoted, not injected
    assert doc["offsets"] == out["offsets"] and doc["units"]["offsets"].startswith("rad")
    # the controller conventions agree with the matrix
    from scipy.spatial.transform import Rotation

    M = np.array(doc["tool"]["matrix"])
    A, B, C = doc["tool"]["kuka_abc_deg"]
    assert np.allclose(Rotation.from_euler("ZYX", [A, B, C], degrees=True).as_matrix(), M[:3, :3], atol=1e-12)
    w, x, y, z = doc["tool"]["abb_quaternion_wxyz"]
    assert np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), M[:3, :3], atol=1e-12)
    W, P, R = doc["tool"]["fanuc_wpr_deg"]
    Rx, Ry, Rz = (Rotation.from_euler(a, v, degrees=True).as_matrix() for a, v in (("x", W), ("y", P), ("z", R)))
    assert np.allclose(Rz @ Ry @ Rx, M[:3, :3], atol=1e-12)
    # too few poses to determine 18 unknowns: refused (before: "off by 6e-14 mm RMS")
    save_measurements(simulate(act, sample_configurations(act, 2, np.random.default_rng(1))), tmp_path / "two.csv")
    one_line_error(run_cli("offsets", PROBLEMS / "ur5_nominal.toml", tmp_path / "two.csv", "--output",
                           tmp_path / "t.toml"), "12 equations for 18 unknowns")  # fmt: skip
    one_line_error(run_cli("offsets", PROBLEMS / "ur5_nominal.toml", tmp_path / "c.toml", "--no-register", "--output",
                           tmp_path / "t.toml"), "--no-register")  # fmt: skip


def test_a_scara_program_of_full_poses_is_refused_with_the_remedy():
    """Four joints move a SCARA's tool in four directions: a program of full poses cannot be
    reached (before: rows 'out of reach ... 1.7e-13 mm from the pose'); refused, naming
    --position-only; positions are compensated."""
    from casadical.errors import CalibrationError

    nom, act = load_problem("scara_nominal"), load_problem("scara_strict")
    prog = sample_configurations(nom, 10, np.random.default_rng(1))
    with pytest.raises(CalibrationError, match="4 directions.*--position-only"):
        compensate(act, prog, nominal=nom)
    c = compensate(act, prog, nominal=nom, orientation=False)
    assert c.reached.sum() >= 8, c.reasons


def test_forms_register_another_sessions_file(tmp_path, calibrated):
    """A held-out file of another session (the instrument 3 m away and turned): without
    --register every form is metres off (before: 2379 mm, exit 0); with it the forms are
    the same figures as on the calibration's own frame."""
    from casadical.kinematics.lie import rotation_from_rotvec

    res, _ = calibrated
    save_robot(res.robot, tmp_path / "c.toml")
    held = simulate(ACT, sample_configurations(ACT, 60, np.random.default_rng(7)))
    save_measurements(held, tmp_path / "h.csv")
    T = np.eye(4)
    T[:3, :3] = rotation_from_rotvec([0.1, -0.3, 0.2])
    T[:3, 3] = [3000.0, -800.0, 400.0]
    save_measurements(held.with_frame(T), tmp_path / "other.csv")
    args = ("forms", PROBLEMS / "heavy6_nominal.toml", tmp_path / "c.toml")
    same = json.loads(run_cli(*args, tmp_path / "h.csv", "--json").stdout)
    moved = json.loads(run_cli(*args, tmp_path / "other.csv", "--json").stdout)
    fixed = json.loads(run_cli(*args, tmp_path / "other.csv", "--register", "--json").stdout)
    comp = "geometry and compliance (compensation)"
    assert moved[comp]["position_mm"]["rms"] > 100
    assert fixed[comp]["position_mm"]["rms"] < 2 * same[comp]["position_mm"]["rms"] + 0.01


def _rot(axis: int, deg: float) -> np.ndarray:
    """A rotation about x, y or z by ``deg`` degrees, written out (an independent reference)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def test_programs_in_joint_names_and_controller_conventions(tmp_path):
    """A program whose columns are the joints' names (a controller's log) is read and written
    back with those names and its unit; desired poses given as KUKA A,B,C (Rz(A) Ry(B) Rx(C),
    degrees) or Fanuc W,P,R (Rz(R) Ry(P) Rx(W), degrees) are reached as the controller means
    them."""
    import dataclasses

    from casadical.io.measurements import load_measurements

    names = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
    nom = load_problem("ur5_nominal")
    nom = nom.replace(joints=tuple(dataclasses.replace(j, name=n) for j, n in zip(nom.joints, names)))
    save_robot(nom, tmp_path / "named.toml")
    act = load_problem("ur5_actual")
    cal = calibrate(nom, simulate(act, sample_configurations(act, 60, np.random.default_rng(8))), "free")
    save_robot(cal.robot.replace(joints=tuple(dataclasses.replace(j, name=n) for j, n in zip(cal.robot.joints, names))),
               tmp_path / "c.toml")  # fmt: skip
    prog = _inner_of(nom, 12, 9)
    text = ",".join(names) + "\n" + "\n".join(",".join(repr(float(v)) for v in np.degrees(q)) for q in prog)
    (tmp_path / "named.csv").write_text("# a controller's log\n" + text + "\n")
    r = run_cli("compensate", tmp_path / "c.toml", tmp_path / "named.csv", "--nominal", tmp_path / "named.toml",
                "--joint-unit", "deg", "--output", tmp_path / "o.csv", "--json")  # fmt: skip
    assert r.returncode in (0, 10), r.stderr
    body = [ln for ln in (tmp_path / "o.csv").read_text().splitlines() if not ln.startswith("#")]
    assert body[0].split(",")[:6] == list(names)
    back = load_configurations(tmp_path / "o.csv", 6, "deg", joints=names)
    assert np.abs(back - prog).max() < 1.0  # degrees read back as degrees: corrections, not a factor 57
    # a measurement file with named joint columns reads as one with q1..qn
    poses = simulate(nom, prog)
    save_measurements(poses, tmp_path / "q.csv")
    lines = (tmp_path / "q.csv").read_text().splitlines()
    lines[0] = lines[0].replace("q1,q2,q3,q4,q5,q6", ",".join(names))
    (tmp_path / "n.csv").write_text("\n".join(lines) + "\n")
    assert np.array_equal(load_measurements(tmp_path / "n.csv", 6, joints=names).motor, poses.motor)
    swapped = ",".join((names[1], names[0], *names[2:]))  # names out of the model's order: refused
    (tmp_path / "swapped.csv").write_text(swapped + "\n" + text.split("\n", 1)[1] + "\n")
    one_line_error(run_cli("compensate", tmp_path / "c.toml", tmp_path / "swapped.csv", "--nominal",
                           tmp_path / "named.toml", "--output", tmp_path / "x.csv"), "joint columns")  # fmt: skip
    # the controllers' own Cartesian conventions
    want = nom.forward_kinematics(prog)
    rng = np.random.default_rng(10)
    abc = rng.uniform([-180, -80, -180], [180, 80, 180], (12, 3))
    for cols, R in (("A,B,C", lambda a: _rot(2, a[0]) @ _rot(1, a[1]) @ _rot(0, a[2])),
                    ("W,P,R", lambda a: _rot(2, a[2]) @ _rot(1, a[1]) @ _rot(0, a[0]))):  # fmt: skip
        rows = []
        for k in range(12):
            a = abc[k]
            want[k, :3, :3] = R(a)  # the pose the controller means by those angles
            rows.append(",".join(repr(float(v)) for v in [*prog[k], *nom.forward_kinematics(prog[k])[:3, 3], *a]))
        f = tmp_path / f"{cols[0]}.csv"
        f.write_text("q1,q2,q3,q4,q5,q6,x,y,z," + cols + "\n" + "\n".join(rows) + "\n")
        data = load_measurements(f, 6)
        assert np.abs(data.rotation - want[:, :3, :3]).max() < 1e-12, cols
    one_line_error(run_cli("compensate", tmp_path / "c.toml", tmp_path / "A.csv", "--euler", "zyx", "--output",
                           tmp_path / "x.csv"), "KUKA")  # fmt: skip


def _inner_of(robot, n: int, seed: int) -> np.ndarray:
    r = robot.ranges
    span = r[:, 1] - r[:, 0]
    return np.random.default_rng(seed).uniform(r[:, 0] + 0.1 * span, r[:, 1] - 0.1 * span, (n, robot.n))


def test_a_model_calibrated_in_a_region_keeps_it_and_its_forms_are_fitted_there(tmp_path):
    """A calibration of a heavy arm measured within +-0.4 rad of one configuration writes the
    readings its data covered ([region]); ``offsets`` of that file are fitted there by
    default (before: over the full ranges, worse than the nominal in the region) and are no
    worse than none on held-out poses of the region; ``compensate`` names rows beyond the
    region as extrapolated; a file whose region is malformed is refused in one line."""
    from casadical.io import load_robot

    rng = np.random.default_rng(21)
    centre = _inner(1, 22)[0]
    motor = centre + rng.uniform(-0.4, 0.4, (80, 6))
    save_measurements(simulate(ACT, motor, NoiseModel(), rng), tmp_path / "d.csv")
    r = run_cli("calibrate", PROBLEMS / "heavy6_nominal.toml", tmp_path / "d.csv", "--output", tmp_path / "c.toml",
                "--save-anyway")  # fmt: skip
    cal = load_robot(tmp_path / "c.toml")
    assert np.allclose(cal.region, [motor.min(axis=0), motor.max(axis=0)])
    held = centre + rng.uniform(-0.4, 0.4, (60, 6))
    save_measurements(simulate(ACT, held), tmp_path / "h.csv")  # the calibration's instrument frame
    r = run_cli("offsets", PROBLEMS / "heavy6_nominal.toml", tmp_path / "c.toml", "--output", tmp_path / "o.json",
                "--json")  # fmt: skip
    assert (
        r.returncode == 0
        and "region its data covered"
        in run_cli(
            "offsets", PROBLEMS / "heavy6_nominal.toml", tmp_path / "c.toml", "--output", tmp_path / "o2.json"
        ).stdout
    )
    r = run_cli("forms", PROBLEMS / "heavy6_nominal.toml", tmp_path / "c.toml", tmp_path / "h.csv", "--json")
    rows = {k: v["position_mm"]["rms"] for k, v in json.loads(r.stdout).items()}
    assert rows["offsets (with tool and base)"] <= rows["nominal (base and tool fitted)"], rows
    full = offsets_of(cal.replace(region=None), NOM)  # over the ranges: the old default
    in_region = offsets_of(cal, NOM)
    from casadical.analysis.validation import validate

    seen = ACT.replace(base=np.linalg.inv(cal.base) @ ACT.base)  # the actual arm in the robot's frame
    held_data = simulate(seen, held)
    err = [validate(f.robot, held_data).as_dict()["position_mm"]["rms"] for f in (full, in_region)]
    assert err[1] < err[0], err
    # compensation beyond the region: named
    far = np.r_[centre + rng.uniform(-0.1, 0.1, (3, 6)), _inner(3, 23)]
    save_configurations(far, tmp_path / "far.csv")
    r = run_cli("compensate", tmp_path / "c.toml", tmp_path / "far.csv", "--nominal", PROBLEMS / "heavy6_nominal.toml",
                "--output", tmp_path / "fo.csv", "--json")  # fmt: skip
    out = json.loads(r.stdout)
    lo, hi = cal.region
    outside = np.any((far < lo) | (far > hi), axis=1)
    assert set(out["beyond_region"]) >= set(np.flatnonzero(outside[3:]) + 3) and not set(out["beyond_region"]) & {
        0,
        1,
        2,
    }
    text = (tmp_path / "c.toml").read_text()
    (tmp_path / "bad.toml").write_text(text.replace("[region]", "[region]\nextra = 1"))
    one_line_error(run_cli("show", tmp_path / "bad.toml"), "bad.toml", "region")
