"""The paper's methods on the same cases: exact recovery, agreement, relations, honesty."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from casadical import CalibrationError, NoiseModel, sample_configurations
from casadical.calibration import calibrate
from casadical.io import save_measurements
from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist
from casadical.kinematics.model import Relation
from casadical.kinematics.relations import relation_errors
from casadical.methods import REGISTRY
from casadical.methods.lm import Options
from casadical.unknowns import Unknowns
from tests.conftest import PROBLEMS, load_problem, max_error, measured, random_robot, run_cli

SCARA_UNKNOWNS = Unknowns(ratios=True, couplings=True)

PAPER_METHODS = ["free", "constrained", "projection"]


_data = measured


CASES = [  # (nominal, actual, calibrate options, methods that must recover it)
    ("robot6_nominal", "robot6_strict", {}, PAPER_METHODS),
    ("robot6_nominal", "robot6_relax", {}, ["free"]),
    ("scara_nominal", "scara_strict", {"unknowns": SCARA_UNKNOWNS}, PAPER_METHODS),
    ("scara_nominal", "scara_relax", {"unknowns": SCARA_UNKNOWNS}, ["free"]),
]


@pytest.mark.parametrize(("nominal", "actual", "kw", "methods"), CASES)
def test_exact_recovery_from_noise_free_data(nominal, actual, kw, methods) -> None:
    nom, act = load_problem(nominal), load_problem(actual)
    data = _data(act)
    for m in methods:
        res = calibrate(nom, data, m, **kw)
        assert res.converged, (m, res.message)
        assert max_error(act, res.robot) < 1e-6, m
        if m != "free":
            assert max(res.relation_angle_rad, res.relation_distance_mm) < 1e-9, m


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize(
    ("nominal", "actual", "kw"),
    [
        ("robot6_nominal", "robot6_strict", {}),
        ("scara_nominal", "scara_strict", {"unknowns": SCARA_UNKNOWNS}),
    ],
)
def test_noisy_data_orders_the_costs(seed, nominal, actual, kw) -> None:
    """Theory: the free optimum is below every constrained one; the constrained method's
    is the optimum on the constraint set, so the projection method's is not below it."""
    nom, act = load_problem(nominal), load_problem(actual)
    data = _data(act, seed=seed, noise=NoiseModel())
    res = {m: calibrate(nom, data, m, **kw) for m in PAPER_METHODS}
    assert all(r.converged for r in res.values())
    assert res["free"].cost_final <= res["constrained"].cost_final * (1 + 1e-12)
    assert res["constrained"].cost_final <= res["projection"].cost_final * (1 + 1e-9)
    for m in ("constrained", "projection"):
        for e in relation_errors(res[m].robot):
            assert e.angle_rad < 1e-9 and e.distance_mm < 1e-9
    # calibration helps a lot: the nominal model is hundreds of mm off
    assert max(max_error(act, r.robot) for r in res.values()) < 0.5


def test_graded_starts() -> None:
    """From the actual model itself nothing moves; from a perturbed start it comes back."""
    act = load_problem("robot6_strict")
    data = _data(act)
    res = calibrate(act, data, "constrained")
    assert res.converged and res.iterations <= 2 and res.cost_final < 1e-18
    rng = np.random.default_rng(4)
    tw = act.twists.copy()
    for i in range(act.n):  # a random Adjoint error of 2 mm and 0.02 rad per joint
        eta = np.r_[rng.normal(0, 2, 3), rng.normal(0, 0.02, 3)]
        tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
    res = calibrate(act.with_twists(tw), data, "free")
    assert res.converged and max_error(act, res.robot) < 1e-6


def test_non_convergence_is_reported() -> None:
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    res = calibrate(nom, _data(act), "free", options=Options(max_iterations=1))
    assert not res.converged and res.status == "max_iterations" and "limit" in res.message


def test_result_fields_and_covariance() -> None:
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    res = calibrate(nom, _data(act, noise=NoiseModel()), "free")
    assert res.covariance.shape == (30, 30) and len(res.parameter_names) == 30
    assert np.allclose(res.covariance, res.covariance.T) and np.all(np.linalg.eigvalsh(res.covariance) > 0)
    assert res.residual_position_mm.shape == (100,) and 0.01 < res.rms_position_mm < 0.06
    assert res.cost_initial > 1e6 > res.cost_final > 0


def test_offsets_are_not_calibrated_beside_adjoint_errors() -> None:
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    res = calibrate(nom, _data(act), "free", unknowns=Unknowns(offsets=True))
    assert "offsets 1, 2, 3, 4, 5, 6 depend on the Adjoint errors" in res.message
    assert max_error(act, res.robot) < 1e-6


def test_constrained_rules_pivot_about_their_own_axes() -> None:
    """intersecting(1, 2) with parallel(2, 3): joints 2 and 3 turn together about the point
    where axes 1 and 2 meet, so the intersection is kept (about the origin it was not), and
    the constrained method finds the explicit method's optimum."""
    rng = np.random.default_rng(5)
    base = random_robot(rng, ["revolute"] * 3)
    tw = base.twists.copy()
    c = np.array([200.0, 50.0, 30.0])  # axes 1 and 2 meet here, away from the origin
    tw[0] = np.r_[np.cross(c, tw[0, 3:]), tw[0, 3:]]
    tw[1] = np.r_[np.cross(c, tw[1, 3:]), tw[1, 3:]]
    tw[2] = np.r_[np.cross(c + [100.0, 0, 0], tw[1, 3:]), tw[1, 3:]]  # axis 3 parallel to 2
    robot = base.with_twists(tw).replace(relations=(Relation("intersecting", (0, 1)), Relation("parallel", (1, 2))))
    data = _data(robot, 30, noise=NoiseModel())
    con, exp = calibrate(robot, data, "constrained"), calibrate(robot, data, "explicit")
    assert con.converged and con.cost_final == pytest.approx(exp.cost_final, rel=1e-8)
    assert con.relation_angle_rad < 1e-9 and con.relation_distance_mm < 1e-6


@pytest.mark.parametrize(("arm", "relation"), [("iiwa14", "concurrent(3, 4, 5)"), ("panda", "intersecting(1, 2)")])
def test_constrained_rules_name_the_one_relation_they_cannot_keep(arm, relation) -> None:
    nom = load_problem(f"{arm}_nominal")
    with pytest.raises(CalibrationError, match=rf"cannot keep relation {re.escape(relation)}; .*--method explicit"):
        calibrate(nom, _data(load_problem(f"{arm}_actual"), 40), "constrained")


def test_front_end_validates() -> None:
    nom = load_problem("robot6_nominal")
    with pytest.raises(CalibrationError, match="unknown method 'magic'"):
        calibrate(nom, _data(nom, 10), "magic")
    with pytest.raises(CalibrationError, match="6 joints"):
        calibrate(nom, _data(load_problem("scara_nominal"), 10), "free")
    with pytest.raises(CalibrationError, match="no coupling"):
        calibrate(nom, _data(nom, 10), "free", unknowns=Unknowns(couplings=True))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_free_method_recovers_random_robots(seed: int) -> None:
    rng = np.random.default_rng(seed)
    nom = random_robot(rng)
    tw = nom.twists.copy()
    for i in range(nom.n):
        eta = np.r_[rng.normal(0, 2, 3), rng.normal(0, 0.02, 3)]
        tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
    tool = transform_from_twist(np.r_[rng.normal(0, 2, 3), rng.normal(0, 0.02, 3)]) @ nom.tool
    act = nom.with_twists(tw).replace(tool=tool)
    res = calibrate(nom, _data(act, 12 * nom.n + 12, seed=seed % 1000), "free")
    assert res.converged
    assert max_error(act, res.robot) < 1e-6 * max(1.0, np.abs(act.twists).max() / 100)


def test_position_only_data(tmp_path: Path) -> None:
    """A laser tracker sees positions only: positions are calibrated, the tool's
    orientation is reported unobserved, free and explicit (no relations) still agree."""
    from casadical.data.measurements import Measurements

    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    d = _data(act, noise=NoiseModel())
    po = Measurements(d.motor, d.position, d.rotation, np.zeros(d.n_poses, bool))
    free = calibrate(nom, po, "free")
    exp = calibrate(nom, po, "explicit", relations=())
    assert free.converged and exp.converged
    assert exp.cost_final == pytest.approx(free.cost_final, rel=1e-7)
    assert np.isnan(free.residual_orientation_rad).all() and free.rms_orientation_rad == 0.0
    m = sample_configurations(act, 200, np.random.default_rng(1))
    assert np.abs(free.robot.forward_kinematics(m)[:, :3, 3] - act.forward_kinematics(m)[:, :3, 3]).max() < 0.1
    save_measurements(po, tmp_path / "po.csv")
    out = run_cli("identify", PROBLEMS / "robot6_strict.toml", "--data", tmp_path / "po.csv", "--json")
    rep = json.loads(out.stdout)
    assert rep["rank"] == 27 and set(rep["unidentifiable"]) == {"tool.wx", "tool.wy", "tool.wz"}
    assert any("position-only" in n for n in rep["notes"])


@pytest.mark.parametrize("method", sorted(REGISTRY))
@pytest.mark.parametrize(
    ("nominal", "actual", "kw"),
    [
        ("robot6_nominal", "robot6_strict", {}),
        ("scara_nominal", "scara_strict", {"unknowns": SCARA_UNKNOWNS}),
    ],
)
def test_every_registered_method_on_the_canonical_cases(method, nominal, actual, kw) -> None:
    """Every method in the registry: exact recovery from noise-free data of a robot that
    keeps its relations, and the uniform result (cost at the truth is the noise floor)."""
    nom, act = load_problem(nominal), load_problem(actual)
    res = calibrate(nom, _data(act), method, **kw)
    assert res.method == method and res.converged, res.message
    assert max_error(act, res.robot) < 1e-6 and res.cost_final < 1e-12 < res.cost_initial
    assert res.residual_position_mm.shape == (100,) and res.max_position_mm < 1e-6
    assert res.time_s > 0 and len(res.parameter_names) == res.covariance.shape[0]
    noisy = _data(act, seed=5, noise=NoiseModel())
    res = calibrate(nom, noisy, method, **kw)
    # at the optimum 0.5 * chi^2 is about (6N - parameters) / 2 = 285 for 100 poses
    assert res.converged and 200 < res.cost_final < 400


def test_positions_only_with_an_error_the_model_lacks_no_longer_crawl():
    """The crawl of issue 36 (the benchmark's case: the paper's robot perturbed, its readings
    with a 3 mrad periodic error, 21 configurations, positions only), its two worst draws:
    64 and 88 free iterations before the steps tilted axis 6 about the tool point's foot (a
    direction the data barely see, exactly unseen at the nominal's tip on the axis); now
    within 40 (measured 31 and 36; the issue's target is 15), at the cost of a tight
    reference solve to 1e-9."""
    from casadical.data.measurements import simulate

    nominal = load_problem("robot6_nominal")
    for seed in (4, 5):
        rng = np.random.default_rng(seed)
        tw = nominal.twists.copy()
        for i in range(nominal.n):
            eta = np.r_[rng.normal(0, 0.6, 3), rng.normal(0, 6e-4, 3)]
            tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
        tool = transform_from_twist(np.r_[rng.normal(0, 1.2, 3), rng.normal(0, 1e-3, 3)]) @ nominal.tool
        actual = nominal.with_twists(tw).replace(tool=tool)
        motor = sample_configurations(actual, 21, rng)
        phase = rng.uniform(0, 2 * np.pi, nominal.n)
        data = simulate(actual, motor + 3e-3 * (np.sin(motor + phase) + np.sin(2 * motor)), NoiseModel(), rng)
        data = dataclasses.replace(data, motor=motor, has_orientation=np.zeros(data.n_poses, bool))
        res = calibrate(nominal, data, "free")
        tight = calibrate(nominal, data, "free", options=Options(2000, 1e-14, 1e-14))
        assert res.converged and res.iterations <= 40, res.iterations
        assert res.cost_final == pytest.approx(tight.cost_final, rel=1e-9)
