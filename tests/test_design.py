"""Pose design: the rank-r updates against direct algebra, full rank on every robot, the
criterion against random sets, the constrained and position-only information against the
identifiability counts, and the predicted error against a Monte Carlo run."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from casadical.analysis.identifiability import expected_rank
from casadical.calibration import calibrate
from casadical.coordinates.constrained import constrained_jacobian
from casadical.data.measurements import NoiseModel, sample_configurations, simulate
from casadical.data.metrics import pose_errors
from casadical.design import (
    _add,
    _gains,
    candidates,
    criterion_value,
    describe,
    design_space,
    information,
    predicted_metric,
    select,
)
from casadical.errors import CalibrationError
from casadical.unknowns import Unknowns
from tests.conftest import PROBLEMS, load_problem, one_line_error, run_cli

ALL = sorted(p.stem for p in PROBLEMS.glob("*.toml"))


def space_of(name, n=600, seed=0, **kw):
    robot = load_problem(name)
    scara = name.startswith("scara")
    kw.setdefault("unknowns", Unknowns(ratios=scara, couplings=scara))
    return design_space(robot, candidates(robot, n, np.random.default_rng(seed)), **kw)


def test_rank_r_updates_are_the_direct_algebra():
    sp = space_of("robot6_strict", n=50)
    B, Q = sp.blocks, sp.Q
    M = information(sp, np.arange(10))
    Minv = np.linalg.inv(M)
    for crit in ("d", "a", "metric"):
        g = _gains(B, Minv, crit, Q)
        direct = [criterion_value(M + B[c].T @ B[c], crit, Q) - criterion_value(M, crit, Q) for c in range(50)]
        assert np.allclose(g, direct, rtol=1e-8, atol=1e-10), crit
    assert np.allclose(_add(Minv, B[20]), np.linalg.inv(M + B[20].T @ B[20]), rtol=1e-9, atol=1e-12)
    assert np.allclose(_add(_add(Minv, B[20]), B[20], -1.0), Minv, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("name", ALL)
def test_a_design_has_full_rank_on_every_robot(name):
    sp = space_of(name)
    d = sp.blocks.shape[2]
    k = -(-d // sp.blocks.shape[1]) + 2
    chosen = describe(sp, select(sp, k, "d"), "d")
    assert chosen.rank == chosen.dimension == d


@pytest.mark.parametrize("name", ["robot6_nominal", "scara_nominal"])
def test_d_optimal_beats_the_best_of_100_random_sets(name):
    sp = space_of(name, n=1000)
    rng = np.random.default_rng(1)
    for k in (15, 30):
        best = max(criterion_value(information(sp, rng.choice(1000, k, replace=False)), "d", sp.Q) for _ in range(100))
        got = describe(sp, select(sp, k, "d"), "d").value
        assert got > best + 1.0, (k, got, best)  # log det: a factor e in the determinant at least
    for crit in ("a", "e", "metric"):
        best = max(
            criterion_value(information(sp, rng.choice(1000, 30, replace=False)), crit, sp.Q) for _ in range(100)
        )
        assert describe(sp, select(sp, 30, crit), crit).value > best, crit


def test_exchange_improves_on_greedy():
    sp = space_of("robot6_nominal", n=1000)
    greedy = criterion_value(information(sp, select(sp, 20, "d", exchange=False)), "d", sp.Q)
    full = criterion_value(information(sp, select(sp, 20, "d")), "d", sp.Q)
    assert full >= greedy


def test_constrained_and_position_only_information_have_the_identifiability_counts():
    robot = load_problem("robot6_strict")
    motor = sample_configurations(robot, 300, np.random.default_rng(2))
    sp = design_space(robot, motor, constrained=True)
    assert sp.blocks.shape[2] == constrained_jacobian(robot, motor, relations=robot.relations).dimension
    assert describe(sp, select(sp, 12, "d"), "d").rank == sp.blocks.shape[2]
    ur5 = load_problem("ur5_actual")  # generic geometry: positions see 4r + 2t + 3
    sp = design_space(ur5, sample_configurations(ur5, 300, np.random.default_rng(3)), position_only=True)
    assert sp.blocks.shape[1] == 3 and sp.blocks.shape[2] == expected_rank(ur5) - 3
    assert sorted(sp.hold) == ["tool.wx", "tool.wy", "tool.wz"]
    assert describe(sp, select(sp, 12, "d"), "d").rank == sp.blocks.shape[2]


def test_the_predicted_error_matches_a_monte_carlo_run():
    # the designed set fixed, the noise drawn anew: the median of the paper's metric
    actual = load_problem("robot6_strict")
    nominal = load_problem("robot6_nominal")
    cand = candidates(nominal, 1500, np.random.default_rng(4))
    idx = select(design_space(nominal, cand), 20, "d")
    verify = sample_configurations(nominal, 300, np.random.default_rng(5))
    predicted = predicted_metric(design_space(actual, cand[idx]), np.arange(20), verify, samples=300)["median_mm"]
    rng = np.random.default_rng(6)
    errors = []
    for _ in range(60):
        data = simulate(actual, cand[idx], NoiseModel(), rng)
        errors.append(pose_errors(actual, calibrate(nominal, data, "free").robot, verify).max())
    ratio = np.median(errors) / predicted
    assert 0.8 < ratio < 1.25, ratio


def test_first_order_metric_draws_equal_the_exact_metric_of_each_moved_model():
    """sampled_max_errors against apply_step + forward kinematics per draw: a SCARA with
    ratios, couplings and a prismatic joint, and the 6-DoF robot 3 m away and turned
    (non-identity base), with a bias against a different actual robot."""
    from casadical.analysis.accuracy import sampled_max_errors
    from casadical.analysis.fitstats import free_jacobian
    from casadical.coordinates.jacobian import apply_step, free_basis
    from casadical.data.metrics import tool_point_errors
    from casadical.kinematics.lie import transform_from_twist
    from casadical.problem import Problem

    rng = np.random.default_rng(3)
    cases = [
        (
            load_problem("scara_nominal"),
            load_problem("scara_strict"),
            {"unknowns": Unknowns(ratios=True, couplings=True)},
        ),
        (load_problem("robot6_nominal"), load_problem("robot6_relax"), {}),
    ]
    base = transform_from_twist(np.array([3000.0, -500, 800, 0.3, -2.0, 1.0]))
    cases.append((cases[1][0].replace(base=base), cases[1][1].replace(base=base), {}))
    for robot, actual, kw in cases:
        verify = sample_configurations(robot, 40, rng)
        problem = Problem(nominal=robot, data=simulate(robot, verify), **kw)
        basis = free_basis(robot, problem)
        # the covariance 30 poses at the default noise give, three times over
        data = simulate(robot, sample_configurations(robot, 30, rng))
        J = free_jacobian(robot, Problem(nominal=robot, data=data, **kw))[1]
        w, V = np.linalg.eigh(np.linalg.pinv(J.T @ J))
        L = 3 * V * np.sqrt(np.clip(w, 0, None))
        draws = rng.standard_normal((basis.k, 25))
        for reference in (None, actual.forward_kinematics(verify)):
            got = sampled_max_errors(robot, verify, basis, L, draws, reference)
            truth = robot.forward_kinematics(verify) if reference is None else reference
            want = [tool_point_errors(truth, apply_step(robot, basis, L @ z), verify).max() for z in draws.T]
            assert np.allclose(got, want, rtol=2e-3, atol=1e-9), (robot.name, np.max(np.abs(got / want - 1)))


def test_margin_keeps_clear_of_the_limits():
    robot = load_problem("robot6_nominal")
    q = candidates(robot, 500, np.random.default_rng(7), margin=0.1)
    r = robot.ranges
    span = r[:, 1] - r[:, 0]
    assert np.all(q >= r[:, 0] + 0.1 * span - 1e-12) and np.all(q <= r[:, 1] - 0.1 * span + 1e-12)
    with pytest.raises(Exception, match="margin"):
        candidates(robot, 5, np.random.default_rng(0), margin=0.6)


def _design_study(tmp_path, pose_sets: str) -> object:
    from casadical.study import load_study

    f = tmp_path / "study.toml"
    f.write_text(
        f"""
name = "mini-design"
nominal = "{PROBLEMS / "robot6_nominal.toml"}"
methods = ["free", "constrained"]
verification_poses = 50
trials = 3
seed = 11
pose_sets = {pose_sets}
[design]
candidates = 400
[actual]
strict = "{PROBLEMS / "robot6_strict.toml"}"
"""
    )
    return load_study(f)


def test_a_design_study_fixes_the_designed_poses_and_redraws_the_noise(tmp_path):
    from casadical.study import run_trial, write_outputs
    from casadical.study.trial import _pose_set_data, designed_configurations

    config = _design_study(tmp_path, '["random:12", "d:12"]')
    assert config.labels == ("free@random:12", "constrained@random:12", "free@d:12", "constrained@d:12")
    rows = run_trial(config, 0) + run_trial(config, 1)
    assert {r.method for r in rows} == {"nominal", *config.labels} and len(rows) == 2 * 5
    nominal, actuals = config.robots()
    a = _pose_set_data(config, 0, 0, actuals["strict"], nominal, "d:12", "free")
    b = _pose_set_data(config, 1, 0, actuals["strict"], nominal, "d:12", "free")
    assert np.array_equal(a.motor, b.motor) and not np.array_equal(a.position, b.position)
    assert np.array_equal(a.motor, designed_configurations(config, "d", 12, "free", nominal))
    c = _pose_set_data(config, 0, 0, actuals["strict"], nominal, "random:12", "free")
    d = _pose_set_data(config, 1, 0, actuals["strict"], nominal, "random:12", "free")
    assert not np.array_equal(c.motor, d.motor)
    out = tmp_path / "out"
    out.mkdir()
    write_outputs(config, rows, out, predict_accuracy=False)
    comp = json.loads((out / "claims.json").read_text())
    assert comp["strict"]["free"]["paired"][0]["trials"] == 2
    assert "Designed against random" in (out / "report.md").read_text() and (out / "figure.png").exists()


def test_bad_pose_sets_are_named(tmp_path):
    with pytest.raises(Exception, match="pose_sets"):
        _design_study(tmp_path, '["best:12"]')
    with pytest.raises(Exception, match="repeated"):
        _design_study(tmp_path, '["d:12", "d:12"]')


def test_long_designs_show_progress_and_too_large_ones_are_refused_first(monkeypatch):
    """Every pose of every phase is reported (the phases in order, the selection the same
    as without the callback); poses times candidates beyond the bound, and candidates
    beyond the machine's memory, are refused with what they would need, before any work."""
    from casadical import design as dsg
    from tests.conftest import one_line_error, run_cli

    sp = space_of("robot6_nominal", n=300)
    calls = []
    index = select(sp, 12, "d", progress=lambda phase, done, total: calls.append((phase, done, total)))
    assert np.array_equal(index, select(sp, 12, "d"))
    assert calls[:12] == [("choosing", k, 12) for k in range(1, 13)]
    passes = [c[0] for c in calls[12:]]
    assert passes and passes[0] == "exchange pass 1" and len(passes) % 12 == 0
    assert all(c[1] == (i % 12) + 1 for i, c in enumerate(calls[12:]))
    nominal = PROBLEMS / "robot6_nominal.toml"
    r = run_cli("design", nominal, "--poses", "20000", "--candidates", "40000", "--output", "x.csv")
    one_line_error(r, "8e+08 pose-candidate pairs", "h at 10 us a pair")
    monkeypatch.setattr(dsg, "_physical_memory", lambda: 10**9)
    with pytest.raises(dsg.CalibrationError, match=r"need about 8.4 GB"):
        dsg.check_size(1_000_000, 10, 42)


def test_design_keeps_to_the_workspace_it_is_given(tmp_path):
    """The UR5 with its +-2 pi ranges: ``--ranges`` (degrees) and ``--floor`` keep every
    designed pose in the sub-ranges with the tool and every joint above the floor (before:
    the shoulder at up to +-250 degrees, the arm through the table); a named model's poses carry
    its joint names; a sub-range outside a joint's range is refused in one line."""
    import dataclasses

    from casadical.io import load_robot, save_robot
    from casadical.io.measurements import load_configurations

    nom = load_robot(PROBLEMS / "ur5_nominal.toml")
    names = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
    named = nom.replace(joints=tuple(dataclasses.replace(j, name=n) for j, n in zip(nom.joints, names)))
    save_robot(named, tmp_path / "ur5.toml")
    ranges = "-90:90,-180:0,-150:150,-,-,-"
    r = run_cli("design", tmp_path / "ur5.toml", "--poses", "20", "--candidates", "300", f"--ranges={ranges}",
                "--joint-unit", "deg", "--floor", "0", "--output", tmp_path / "p.csv")  # fmt: skip
    assert r.returncode == 0, r.stderr
    header = [ln for ln in (tmp_path / "p.csv").read_text().splitlines() if not ln.startswith("#")][0]
    assert header.split(",") == list(names)
    q = load_configurations(tmp_path / "p.csv", 6, "deg", joints=names)  # written in --joint-unit
    deg = np.degrees(q)
    assert np.all((deg[:, 0] >= -90) & (deg[:, 0] <= 90) & (deg[:, 1] >= -180) & (deg[:, 1] <= 0))
    assert np.all(np.abs(deg[:, 2]) <= 150)
    assert np.all(named.forward_kinematics(q)[:, 2, 3] > 0)  # the tool above the table
    for k in range(1, 6):  # every moving joint above it too (its axis point, carried)
        sub = named.replace(joints=named.joints[:k], tool=np.eye(4), transmission=np.eye(k), relations=())
        w, v = named.twists[k, 3:], named.twists[k, :3]
        a = np.r_[np.cross(w, v) / (w @ w), 1.0]
        assert np.all((sub.forward_kinematics(q[:, :k]) @ a)[:, 2] > 0)
    one_line_error(run_cli("design", tmp_path / "ur5.toml", "--poses", "5", "--ranges=-400:0,-,-,-,-,-",
                           "--joint-unit", "deg", "--output", tmp_path / "x.csv"), "--ranges", "joint 1")  # fmt: skip


PROBE_TOML = """
[[instrument]]
name = "table"
kind = "plane"
noise_mm = 0.01

[[instrument]]
name = "wall"
kind = "plane"

[[instrument]]
name = "side"
kind = "plane"

[[instrument]]
name = "datum sphere"
kind = "sphere"
radius = 25.0
"""


def _probe_set(robot):
    """Three planes facing z, x and y through the middle of the arm's workspace and a datum
    sphere (radius 25 mm) near it: ``(Instrument, geometry)`` pairs, the geometry as a
    ``--geometry`` gives it (a sphere's centre)."""
    from casadical.io.instruments import load_instruments

    p = robot.forward_kinematics(sample_configurations(robot, 400, np.random.default_rng(11)))[:, :3, 3]
    c = p.mean(axis=0)
    near = p[np.argmin(np.linalg.norm(p - c, axis=1))]
    geometry = [np.r_[0, 0, 1.0, c[2]], np.r_[1.0, 0, 0, c[0]], np.r_[0, 1.0, 0, c[1]], near - [0, 0, 25.0]]
    return load_instruments, geometry


def _ur5_probe_space(tmp_path):
    """The UR5 (nominal, actual), the probe set's instruments read from a file, each with
    its geometry (a sphere's radius appended), the geometry as ``--geometry`` gives it, and
    the contact design space of 2000 candidates on the nominal."""
    from casadical.design import contact_design_space

    nom, act = load_problem("ur5_nominal"), load_problem("ur5_actual")
    load_instruments, geometry = _probe_set(act)
    path = tmp_path / "probe.toml"
    path.write_text(PROBE_TOML)
    insts = load_instruments(path)
    placed = [(i, np.r_[g, 25.0] if i.kind == "sphere" else g) for i, g in zip(insts, geometry)]
    space = contact_design_space(nom, candidates(nom, 2000, np.random.default_rng(0)), placed)
    return nom, act, insts, placed, geometry, space


def test_contacts_designed_beat_random_ones_and_touch_their_instruments(tmp_path):
    """A touch probe's contacts designed on the UR5's nominal (three unknown planes and a datum
    sphere where they roughly are): every candidate touches its instrument within the joints'
    ranges; the designed 60 (at least 6 an instrument, which the criterion alone does not keep)
    beat 60 random contacts in the criterion and the predicted error; contacts at them on the
    actual arm (43 mm from the nominal) calibrate it exactly; the file names each row's
    instrument, and too few contacts for the geometry they fit are warned of."""
    from casadical.data.frames import rigid_fit
    from casadical.data.instruments import contact_residuals, touching
    from casadical.data.measurements import contact_rows
    from casadical.design import contact_floors
    from casadical.io.measurements import load_configurations

    nom, act, insts, placed, geometry, space = _ur5_probe_space(tmp_path)
    data = space.problem.data
    points = nom.forward_kinematics(space.motor)[:, :3, 3]
    for g, (inst, geo) in enumerate(placed):
        rows = data.instrument == g
        assert rows.sum() > 40 and np.abs(contact_residuals(inst, geo, points[rows])[0]).max() < 1e-8
    groups, floors = contact_floors(space)
    assert floors.tolist() == [6, 6, 6, 6]  # three plane numbers, a centre's three, each twice
    assert np.bincount(groups[select(space, 60, "d")], minlength=4).min() < 6  # the criterion alone
    index = select(space, 60, "d", groups=groups, floors=floors)
    assert np.bincount(groups[index], minlength=4).min() >= 6
    rnd = np.random.default_rng(1).choice(space.motor.shape[0], 60, replace=False)
    verify = sample_configurations(nom, 500, np.random.default_rng(2))
    assert describe(space, index, "d").value > describe(space, rnd, "d").value
    designed, random = (predicted_metric(space, i, verify)["median_mm"] for i in (index, rnd))
    assert designed < 0.8 * random, (designed, random)
    # the arm itself touches the instruments near the designed configurations
    chosen = [
        touching(act, space.motor[index][data.instrument[index] == g], inst, geo)
        for g, (inst, geo) in enumerate(placed)
    ]
    res = calibrate(nom, contact_rows(insts, chosen), "free")
    assert res.verdict in ("ok", "imprecise"), res.message
    q = sample_configurations(act, 300, np.random.default_rng(5))
    pa, pm = act.forward_kinematics(q)[:, :3, 3], res.robot.forward_kinematics(q)[:, :3, 3]
    T = rigid_fit(pm, pa)
    assert np.linalg.norm(pm @ T[:3, :3].T + T[:3, 3] - pa, axis=1).max() < 1e-6
    # through the command line: the chosen rows with their instruments
    out = tmp_path / "contacts.csv"
    flags = [
        f"--geometry={n}={','.join(map(str, g))}" for n, g in zip(("table", "wall", "side", "datum sphere"), geometry)
    ]
    r = run_cli(
        "design",
        PROBLEMS / "ur5_nominal.toml",
        "--instruments",
        tmp_path / "probe.toml",
        *flags,
        "--poses",
        "60",
        "--output",
        out,
    )
    assert r.returncode == 0, r.stderr
    lines = [x for x in out.read_text().splitlines() if not x.startswith("#")]
    assert lines[0].endswith(",instrument") and len(lines) == 61
    assert {x.rsplit(",", 1)[1] for x in lines[1:]} <= {"table", "wall", "side", "datum sphere"}
    assert load_configurations(out, 6).shape == (60, 6)


def test_a_contact_design_names_what_it_lacks(tmp_path):
    """Bad input to a contact design: an unknown instrument without ``--geometry``, a name not
    in the file, a plane given three numbers, ``--geometry`` without ``--instruments``, a plane
    out of the arm's reach (it was a traceback): one line each, naming it, and no file
    written."""
    path = tmp_path / "probe.toml"
    path.write_text(PROBE_TOML)
    out = tmp_path / "c.csv"
    base = ["design", PROBLEMS / "ur5_nominal.toml", "--poses", "30", "--output", out]
    g = ["--geometry=table=0,0,1,95", "--geometry=wall=1,0,0,1", "--geometry=side=0,1,0,27"]
    one_line_error(run_cli(*base, "--instruments", path, *g), "datum sphere", "roughly")
    one_line_error(run_cli(*base, "--instruments", path, *g, "--geometry=roof=0,0,1,9"), "roof", "no such instrument")
    one_line_error(run_cli(*base, "--instruments", path, "--geometry=table=0,0,1"), "table", "takes 4")
    one_line_error(run_cli(*base, "--geometry=table=0,0,1,95"), "--geometry", "--instruments")
    # a plane no candidate reaches (5 m up): named, not a traceback
    far = ["--geometry=table=0,0,1,5000", *g[1:], "--geometry=datum sphere=6,-30,104"]
    one_line_error(run_cli(*base, "--instruments", path, *far), "table", "reach")
    assert not out.exists()


def test_designed_contacts_are_predicted_closer_than_random_ones_and_the_prediction_holds(tmp_path):
    """Sixty D-optimal contacts against sixty random ones (each instrument at least six) from
    each of 16 pools of 1500 of the 2000 candidates, the arm touching them with 0.01 mm noise
    (one draw a pool, the same for both sets), the free method from the UR5's nominal 43 mm
    off. Every fit reaches the arm as ``ok`` or ``imprecise``, its measured 95th-percentile
    error over the ranges within its predicted one (at most 1.04 of it in 32 pools; 1.25
    allowed), and the designed sets' median predicted error is below the random sets'
    (0.61 against 0.72 mm here, 0.64 against 0.84 over 16 other pools). Their measured
    errors are not reliably smaller: these fits are imprecise (predicted 0.4 to 2.5 mm), one
    noise draw decides a set's error, and the designed set was the closer in 11 of these 16
    pools and 7 of the other 16 (a test on one designed set, the whole pool's, passed or
    failed with the picks a rounding change moved)."""
    from casadical.data.frames import rigid_fit
    from casadical.data.instruments import touching
    from casadical.data.measurements import contact_rows
    from casadical.design import contact_floors

    nom, act, insts, placed, _, space = _ur5_probe_space(tmp_path)
    q = sample_configurations(act, 300, np.random.default_rng(5))
    pa = act.forward_kinematics(q)[:, :3, 3]

    def fit(motor, which, k):
        noisy = np.random.default_rng(1000 + k)
        rows = [touching(act, motor[which == g], i, geo, rng=noisy) for g, (i, geo) in enumerate(placed)]
        res = calibrate(nom, contact_rows(insts, rows), "free")
        assert res.verdict in ("ok", "imprecise"), res.message
        pm = res.robot.forward_kinematics(q)[:, :3, 3]
        T = rigid_fit(pm, pa)
        e = np.linalg.norm(pm @ T[:3, :3].T + T[:3, 3] - pa, axis=1)
        assert np.percentile(e, 95) <= 1.25 * res.precision.p95_mm, (k, np.percentile(e, 95), res.precision)
        return res.precision.p95_mm

    predicted = {"designed": [], "random": []}
    for k in range(16):
        rng = np.random.default_rng(300 + k)
        keep = np.sort(rng.choice(len(space.motor), 1500, replace=False))
        pool = dataclasses.replace(
            space,
            motor=space.motor[keep],
            blocks=space.blocks[keep],
            problem=space.problem.replace(data=space.problem.data.subset(keep)),
        )
        which = pool.problem.data.instrument
        groups, floors = contact_floors(pool)
        designed = select(pool, 60, "d", groups=groups, floors=floors)
        random = rng.choice(len(keep), 60, replace=False)
        while np.bincount(which[random], minlength=4).min() < 6:
            random = rng.choice(len(keep), 60, replace=False)
        predicted["designed"].append(fit(pool.motor[designed], which[designed], k))
        predicted["random"].append(fit(pool.motor[random], which[random], k))
    assert np.median(predicted["designed"]) < np.median(predicted["random"]), predicted


def test_designed_poses_are_written_in_the_users_unit_and_read_back_only_in_it(tmp_path):
    """``--joint-unit deg``: the designed poses are written in degrees (the file goes to a
    controller that takes degrees; it was rad whatever the flag), the file says so in a
    comment line, ``simulate --configurations`` reads it in that unit and a reader told
    another unit refuses it in one line naming the file, the line and the fix. The SCARA's
    prismatic joint stays in mm; an undeclared file is read as before (rad)."""
    from casadical.io import load_measurements, load_robot
    from casadical.io.measurements import load_configurations

    for name, rot in (("robot6_nominal", (True,) * 6), ("scara_nominal", None)):
        nom = load_robot(PROBLEMS / f"{name}.toml")
        rot = tuple(j.rotational for j in nom.joints)
        out = {u: tmp_path / f"{name}_{u}.csv" for u in ("rad", "deg")}
        for u, f in out.items():
            r = run_cli("design", PROBLEMS / f"{name}.toml", "--poses", "12", "--candidates", "200", "--joint-unit", u,
                        "--output", f)  # fmt: skip
            assert r.returncode == 0, r.stderr
        rad = load_configurations(out["rad"], nom.n, "rad", rot)
        deg = load_configurations(out["deg"], nom.n, "deg", rot)
        np.testing.assert_allclose(deg, rad, rtol=1e-13, atol=1e-13)  # the same poses, the same seed
        lines = out["deg"].read_text().splitlines()
        cells = np.array([[float(c) for c in ln.split(",")] for ln in lines[3:]])  # a comment, the unit, the header
        np.testing.assert_allclose(cells[:, list(rot)], np.degrees(rad[:, list(rot)]), rtol=1e-13)
        np.testing.assert_allclose(cells[:, [not x for x in rot]], rad[:, [not x for x in rot]], rtol=1e-13)
        assert lines[1] == "# joint unit: deg (prismatic joints: mm)" and lines[2].startswith("q1,")
        assert np.any(np.abs(cells[:, list(rot)]) > 2 * np.pi)  # degrees indeed
        again = run_cli("design", PROBLEMS / f"{name}.toml", "--poses", "12", "--candidate-file", out["deg"],
                        "--output", tmp_path / "again.csv")  # fmt: skip
        one_line_error(again, str(out["deg"]), "line 2", "--joint-unit deg")
        assert not (tmp_path / "again.csv").exists()
        # simulate reads the file in its declared unit and writes in its own --joint-unit
        meas = tmp_path / f"{name}_measured.csv"
        r = run_cli("simulate", PROBLEMS / f"{name}.toml", "--configurations", out["deg"], "--noise-position", "0",
                    "--noise-orientation", "0", "--output", meas)  # fmt: skip
        assert r.returncode == 0, r.stderr
        data = load_measurements(meas, nom.n)
        np.testing.assert_allclose(data.motor, rad, atol=1e-12)
        np.testing.assert_allclose(data.position, nom.forward_kinematics(rad)[:, :3, 3], atol=1e-9)
    # a file without the comment line (written before it, or by hand) is read as rad
    plain = tmp_path / "plain.csv"
    plain.write_text("q1,q2,q3,q4,q5,q6\n" + ",".join(["0.5"] * 6) + "\n")
    np.testing.assert_allclose(load_configurations(plain, 6, None), 0.5)
    np.testing.assert_allclose(load_configurations(plain, 6, "deg"), np.radians(0.5))
    # a bad cell past comment lines is named by its line in the file (data rows were counted)
    plain.write_text("# a comment\n# joint unit: rad\nq1,q2,q3,q4,q5,q6\n" + ",".join(["0.5"] * 5) + ",x\n")
    with pytest.raises(CalibrationError, match=r"plain.csv: line 4\b"):
        load_configurations(plain, 6)


def test_design_says_when_positions_of_the_point_cannot_see_the_last_axis(tmp_path):
    """Positions only of a point on axis 6 (the paper's robot's tool origin, the UR5's
    flange centre) or 1 mm off it: refused in one line that says why and what to measure
    (it said "widen the ranges"); 5 mm off, designed with a warning naming the distance
    (calibrate would hold that axis at the start's); 100 mm off, or full poses, nothing."""
    from casadical.io import load_robot, save_robot
    from casadical.kinematics.lie import transform_from_twist

    for name in ("robot6_nominal", "ur5_nominal"):
        r = run_cli("design", PROBLEMS / f"{name}.toml", "--poses", "30", "--candidates", "300", "--position-only",
                    "--output", tmp_path / "p.csv")  # fmt: skip
        one_line_error(r, "the tool origin on axis 6", "--targets", "full poses")
        assert not (tmp_path / "p.csv").exists()
    nom = load_robot(PROBLEMS / "robot6_nominal.toml")
    w = nom.twists[5, 3:] / np.linalg.norm(nom.twists[5, 3:])
    normal = np.cross(w, [0.0, 1.0, 0.0] if abs(w[1]) < 0.9 else [1.0, 0.0, 0.0])
    normal /= np.linalg.norm(normal)
    save_robot(nom.replace(tool=transform_from_twist(np.r_[normal, 0, 0, 0]) @ nom.tool), tmp_path / "m1.toml")
    r = run_cli("design", tmp_path / "m1.toml", "--poses", "30", "--candidates", "300", "--position-only",
                "--output", tmp_path / "p1.csv")  # fmt: skip
    one_line_error(r, "the tool origin 1 mm from axis 6", "--targets")  # its information 1e-12 of the rest
    for lever, warned in ((5.0, True), (100.0, False)):
        save_robot(
            nom.replace(tool=transform_from_twist(np.r_[lever * normal, 0, 0, 0]) @ nom.tool), tmp_path / "m.toml"
        )
        r = run_cli("design", tmp_path / "m.toml", "--poses", "30", "--candidates", "300", "--position-only",
                    "--output", tmp_path / f"p{lever:g}.csv", "--json")  # fmt: skip
        assert r.returncode == 0, r.stderr
        rep = json.loads(r.stdout)
        assert ("within 10 mm of axis 6: the tool origin (5 mm)" in rep.get("warning", "")) == warned, rep
    r = run_cli("design", PROBLEMS / "robot6_nominal.toml", "--poses", "30", "--candidates", "300", "--json",
                "--output", tmp_path / "full.csv")  # fmt: skip
    assert r.returncode == 0 and "warning" not in json.loads(r.stdout), r.stderr
