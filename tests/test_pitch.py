"""Screw joints whose pitch is calibrated: Wu et al.'s count, recovery, and the SCARA's
two descriptions of its ball-screw spline giving one calibrated model."""

from __future__ import annotations

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations
from casadical.analysis.identifiability import calibration_jacobian, expected_rank, rank_report
from casadical.calibration import calibrate
from casadical.coordinates.jacobian import weighted
from casadical.data.metrics import pose_errors
from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist
from casadical.kinematics.model import Joint
from casadical.unknowns import Unknowns
from tests.conftest import load_problem, measured, random_robot

TYPES = [
    ["screw"],
    ["revolute", "screw", "prismatic", "screw", "revolute"],
    ["screw", "screw", "revolute", "prismatic"],
]


@pytest.mark.parametrize("types", TYPES)
def test_a_free_pitch_adds_one_direction_per_screw(types) -> None:
    """5h + 4r + 2t + 6: the rank of the calibration Jacobian with pitch columns."""
    robot = random_robot(np.random.default_rng(len(types)), types)
    motor = sample_configurations(robot, 60, np.random.default_rng(1))
    A, params = calibration_jacobian(robot, motor, Unknowns(screw_pitch=True))
    rep = rank_report(weighted(A, robot.forward_kinematics(motor), NoiseModel()), params, 60)
    h = types.count("screw")
    assert rep.rank == expected_rank(robot, Unknowns(screw_pitch=True)) == expected_rank(robot) + h
    assert not [p for p in rep.unidentifiable if p.endswith(".pitch")]


def _pitch_changed(nominal, rng):
    tw, pitch = nominal.twists.copy(), [j.pitch for j in nominal.joints]
    for i in range(nominal.n):
        eta = np.r_[rng.normal(0, 2, 3), rng.normal(0, 0.02, 3)]
        tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
    for i, j in enumerate(nominal.joints):
        if j.type == "screw":
            tw[i, :3] += 0.3 * tw[i, 3:]
            pitch[i] += 0.3
    return nominal.with_twists(tw, pitch)


@pytest.mark.parametrize("method", ["free", "explicit"])
def test_a_changed_pitch_is_recovered(method) -> None:
    rng = np.random.default_rng(3)
    nominal = random_robot(rng, TYPES[1])
    actual = _pitch_changed(nominal, rng)
    data = measured(actual, 60, seed=2)
    res = calibrate(
        nominal, data, method, unknowns=Unknowns(screw_pitch=True), relations=() if method == "explicit" else None
    )
    verify = sample_configurations(actual, 200, np.random.default_rng(4))
    assert res.verdict == "ok" and pose_errors(actual, res.robot, verify).max() < 1e-6
    assert [j.pitch for j in res.robot.joints] == pytest.approx([j.pitch for j in actual.joints], abs=1e-9)
    assert "J2.pitch" in res.parameter_names
    # held fixed, the same data cannot be fitted: the verdict says the model lacks something
    held = calibrate(nominal, data, method, relations=() if method == "explicit" else None)
    assert held.verdict == "model-limited" and held.sigma_ratio > 10


def _as_screw(robot):
    """The SCARA with its ball-screw spline as a screw joint 4 (pitch = coupling / ratio
    along the prismatic axis) instead of a coupling of the prismatic joint 3."""
    C = robot.transmission.copy()
    ((i, j),) = robot.couplings
    v3, w4 = robot.joints[i].direction, robot.joints[j].direction
    h = C[i, j] / C[j, j] * float(v3 @ w4)
    joint = robot.joints[j]
    screw = Joint("screw", joint.twist + np.r_[h * w4, 0, 0, 0], joint.range, h, joint.name)
    C[i, j] = 0.0
    return robot.replace(joints=robot.joints[:j] + (screw,) + robot.joints[j + 1 :], transmission=C)


def test_both_descriptions_of_the_scara_screw_calibrate_to_one_model() -> None:
    nom, act = load_problem("scara_nominal"), load_problem("scara_strict")
    verify = sample_configurations(act, 300, np.random.default_rng(5))
    assert pose_errors(act, _as_screw(act), verify).max() < 1e-9  # the same robot
    data = measured(act, 100, seed=6, noise=NoiseModel())
    coupled = calibrate(nom, data, "explicit", unknowns=Unknowns(ratios=True, couplings=True))
    screw = calibrate(_as_screw(nom), data, "explicit", unknowns=Unknowns(ratios=True, screw_pitch=True))
    assert coupled.verdict == screw.verdict == "ok"
    assert screw.cost_final == pytest.approx(coupled.cost_final, rel=1e-8)
    assert pose_errors(coupled.robot, screw.robot, verify).max() < 1e-6
    r4 = screw.robot.transmission[3, 3]
    assert screw.robot.joints[3].pitch * r4 == pytest.approx(coupled.robot.transmission[2, 3], rel=1e-6)
    # the paper's constrained basis takes the free pitch as well, and finds the same optimum
    basis = calibrate(_as_screw(nom), data, "constrained", unknowns=Unknowns(ratios=True, screw_pitch=True))
    assert basis.verdict == "ok" and basis.cost_final == pytest.approx(screw.cost_final, rel=1e-8)
