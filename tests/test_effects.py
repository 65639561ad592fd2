"""The effects the residuals are said to follow keep their level: under residuals that
follow none (noise above the stated figure about a right model), the first effect's
Holm-adjusted p-value is at least uniform, so an effect is named at most at ``alpha``; and
the selection names the effect that is there."""

from __future__ import annotations

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, simulate
from casadical.analysis import effects
from casadical.analysis.fitstats import free_jacobian
from casadical.calibration import calibrate
from casadical.coordinates.modelset import model_set_basis
from casadical.problem import Problem
from tests.conftest import load_problem


def _first_p(seed: int, poses: int = 40) -> float:
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    rng = np.random.default_rng(seed)
    data = simulate(act, sample_configurations(act, poses, rng), NoiseModel(0.04, 4e-4), rng)
    robot = calibrate(nom, data, "free").robot
    problem = Problem(nominal=robot, data=data)
    r, J = free_jacobian(robot, problem)
    T = model_set_basis(robot, None, problem.unknowns)
    dof = problem.n_residuals - np.linalg.matrix_rank(J @ T)
    found = effects.residual_effects(problem, robot, J, r, T, dof, alpha=1.0)
    return found[0].p_value if found else 1.0


def test_no_effect_is_named_beyond_its_level(monkeypatch):
    """The share floor off (it hides the test's own level): over 120 data sets the first
    effect's adjusted p-value is below 0.1 in at most 10 % of them (plus 3 binomial sd).
    Without the multiplicity adjustment the smallest of a dozen p-values is below 0.1 in
    most data sets, and the test fails."""
    monkeypatch.setattr(effects, "MIN_SHARE", 0.0)
    p = np.array([_first_p(8000 + k) for k in range(120)])
    assert np.mean(p < 0.1) <= 0.1 + 3 * np.sqrt(0.09 / 120), np.sort(p)[:20]
    assert np.mean(p < 0.01) <= 0.01 + 3 * np.sqrt(0.0099 / 120)


@pytest.mark.parametrize("joint", [2, 3])
def test_a_periodic_error_is_named_for_its_joint(joint):
    nom, act = load_problem("ur5_nominal"), load_problem("ur5_actual")
    rng = np.random.default_rng(joint)
    motor = sample_configurations(act, 100, rng)
    q = motor.copy()
    q[:, joint - 1] += 1e-3 * np.sin(motor[:, joint - 1])
    data = simulate(act, q, NoiseModel(), rng)
    import dataclasses

    res = calibrate(nom, dataclasses.replace(data, motor=motor), "free")
    assert res.verdict == "model-limited", res.message
    assert res.effects and res.effects[0].joint == joint and res.effects[0].kind == "periodic", res.message


def test_noise_stronger_along_one_axis_is_not_an_effect():
    """An instrument three times noisier along x than stated (30 poses, a right model, 120
    data sets): an effect is named at most at the 1 % level (4 of 120, its binomial 3 sd);
    without whitening by the residuals' own per-axis spread 6 of 120 named a joint's angle."""
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    noise = NoiseModel(position_axes_mm=(0.06, 0.02, 0.02), orientation_rad=2e-4)
    named = 0
    for k in range(120):
        rng = np.random.default_rng(9000 + k)
        named += bool(calibrate(nom, simulate(act, sample_configurations(act, 30, rng), noise, rng), "free").effects)
    assert named <= 4, named
