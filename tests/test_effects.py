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


def _effects(nom, data):
    """The effects (every one, alpha 1) the free fit's residuals follow, with the fit's
    problem, weighted residuals, Jacobian, model set and dof."""
    robot = calibrate(nom, data, "free").robot
    problem = Problem(nominal=robot, data=data)
    r, J = free_jacobian(robot, problem)
    T = model_set_basis(robot, None, problem.unknowns)
    dof = problem.n_residuals - np.linalg.matrix_rank(J @ T)
    return effects.residual_effects(problem, robot, J, r, T, dof, alpha=1.0), problem, robot, r, J, T, dof


def _first_p(seed: int, poses: int = 40) -> float:
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    rng = np.random.default_rng(seed)
    data = simulate(act, sample_configurations(act, poses, rng), NoiseModel(0.04, 4e-4), rng)
    found = _effects(nom, data)[0]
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


def test_the_first_effects_p_value_is_the_f_test_on_what_is_left():
    """Exact algebra: the first effect named on the UR5 with a periodic error of joint 2 has
    the p-value of the F test of its columns beyond the model, computed here by least
    squares in the residuals' whitened metric: ``(d / q) / ((chi2 - d) / (dof - q))`` on
    ``q`` and ``dof - q`` degrees of freedom, times the number of effects tested (Holm's
    first step). The degrees of freedom left unreduced by the effect's columns, or another
    multiplicity, change it and fail."""
    from scipy.special import fdtrc

    nom, act = load_problem("ur5_nominal"), load_problem("ur5_actual")
    rng = np.random.default_rng(2)
    motor = sample_configurations(act, 100, rng)
    q = motor.copy()
    q[:, 1] += 1e-4 * np.sin(motor[:, 1])
    import dataclasses

    data = dataclasses.replace(simulate(act, q, NoiseModel(), rng), motor=motor)
    found, problem, robot, r, J, T, dof = _effects(nom, data)
    assert found and 1e-200 < found[0].p_value < 0.5, found  # a p-value the dof can move
    # the reference, by least squares
    N = data.n_poses
    cols = effects._columns(problem, robot)
    W = effects._residual_whitening(r.reshape(N, 6))
    rw = (r.reshape(N, 6) @ W.T).reshape(-1)
    A = np.einsum("ab,nbk->nak", W, J.reshape(N, 6, -1)).reshape(6 * N, -1) @ T
    E = cols[(found[0].name, found[0].kind, found[0].joint)]
    E = np.einsum("ab,nbk->nak", W, E.reshape(N, 6, -1)).reshape(6 * N, -1)
    left = rw - A @ np.linalg.lstsq(A, rw, rcond=None)[0]
    both = np.column_stack([A, E])
    rest = rw - both @ np.linalg.lstsq(both, rw, rcond=None)[0]
    chi2, d, qe = left @ left, left @ left - rest @ rest, E.shape[1]
    F = (d / qe) / ((chi2 - d) / (dof - qe))
    assert np.isclose(found[0].p_value, min(1.0, len(cols) * fdtrc(qe, dof - qe, F)), rtol=1e-6, atol=1e-300)
    assert np.isclose(found[0].share, d / chi2, rtol=1e-6)
