"""Real-robot verdicts against ground truth: simulated arms with the non-geometric error
real arms have (a gravity-torque joint deflection of 0.5 to 2 mrad, a periodic joint
error), calibrated with the geometric model. The cross-validated accuracy against the
truth over the joint ranges and against refits by the method; the model-limited verdict
and the ones that must stay (outliers, false relations, a robot changed between
sessions); the effects the residual follows; the held-out test at every size."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, simulate
from casadical.analysis.crossval import FOLDS, configuration_groups
from casadical.analysis.validation import rank_p_value
from casadical.analysis.verdict import VerdictOptions
from casadical.calibration import calibrate
from casadical.data.metrics import pose_residuals
from casadical.problem import Problem
from tests.conftest import load_problem

NOISE = NoiseModel()


def compliant(scale: float = 0.4):
    """The heavy arm with its compliance scaled: joint 2 deflects about 0.6 mrad RMS."""
    act = load_problem("heavy6_actual")
    return load_problem("heavy6_nominal"), act.replace(
        compliance=act.compliance.replace(coefficients=scale * act.compliance.coefficients)
    )


def periodic(motor: np.ndarray, amplitude: float = 1e-3) -> np.ndarray:
    """Joint values of an arm whose joints 2 and 3 turn by ``amplitude sin(q)`` and
    ``amplitude cos(2 q)`` more than their readings say (gear eccentricity)."""
    q = motor.copy()
    q[:, 1] += amplitude * np.sin(motor[:, 1])
    q[:, 2] += 0.7 * amplitude * np.cos(2 * motor[:, 2])
    return q


def periodic_data(actual, motor, rng):
    data = simulate(actual, periodic(motor), NOISE, rng)
    return dataclasses.replace(data, motor=motor)


def true_rms(actual, model, joint_error=None, n: int = 2000) -> float:
    """RMS over the joint ranges of the model's position error against the actual arm's
    measured positions (the noise included, as a new measurement would have it)."""
    motor = sample_configurations(actual, n, np.random.default_rng(77))
    truth = actual.forward_kinematics(motor if joint_error is None else joint_error(motor))[:, :3, 3]
    e2 = np.sum((model.forward_kinematics(motor)[:, :3, 3] - truth) ** 2, axis=1)
    return float(np.sqrt(np.mean(e2) + 3 * NOISE.position_mm**2))


@pytest.mark.parametrize("method", ["free", "explicit"])
def test_gravity_deflection_is_model_limited_and_its_accuracy_is_the_truth(method):
    """The verdict is model-limited, the cross-validated accuracy within 20 % of the true
    one over the ranges, and the residual named as following joint 2's gravity torque."""
    nom, act = compliant()
    rng = np.random.default_rng(1)
    data = simulate(act, sample_configurations(act, 100, rng), NOISE, rng)
    res = calibrate(nom, data, method)
    assert res.verdict == "model-limited", res.message
    cv = res.cross_validation.position_mm["rms"]
    truth = true_rms(act, res.robot)
    assert abs(cv - truth) < 0.2 * truth, (cv, truth)
    assert res.effects[0].name == "joint 2's gravity torque" and "compliance model would help" in res.message
    # a periodic error of joint 2 overlaps its gravity torque: not named for the same residual
    assert all(e.kind == "gravity" for e in res.effects), [e.name for e in res.effects]
    assert "accuracy on new poses is the cross-validated one" in res.message


def test_a_periodic_joint_error_is_model_limited_and_named():
    nom, act = load_problem("ur5_nominal"), load_problem("ur5_actual")
    rng = np.random.default_rng(2)
    data = periodic_data(act, sample_configurations(act, 100, rng), rng)
    res = calibrate(nom, data, "free")
    assert res.verdict == "model-limited", res.message
    cv = res.cross_validation.position_mm["rms"]
    truth = true_rms(act, res.robot, periodic)
    assert abs(cv - truth) < 0.2 * truth, (cv, truth)
    named = {e.name for e in res.effects}
    assert "joint 2's angle (once and twice a turn)" in named, res.message


def test_the_one_step_refit_is_the_method_refit():
    """Each fold's model from the full fit's normal equations against the method refitted
    to the other folds from the nominal model: the same held-out errors to 2 %."""
    nom, act = compliant()
    rng = np.random.default_rng(3)
    data = simulate(act, sample_configurations(act, 60, rng), NOISE, rng)
    res = calibrate(nom, data, "free")
    groups = configuration_groups(Problem(nominal=nom, data=data))
    G = int(groups.max()) + 1
    fold = (np.random.default_rng(0).permutation(G) % FOLDS)[groups]
    errors = []
    for f in range(FOLDS):
        train, held = data.subset(np.flatnonzero(fold != f)), data.subset(np.flatnonzero(fold == f))
        errors.append(pose_residuals(calibrate(nom, train, "free").robot, held)[0])
    refit = float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
    assert abs(res.cross_validation.position_mm["rms"] - refit) < 0.02 * refit


def _p_values(nominal, actual, poses, sets, position_only=False, seed=500):
    nom, act = load_problem(nominal), load_problem(actual)
    out = []
    for k in range(sets):
        rng = np.random.default_rng(seed + k)
        data = simulate(act, sample_configurations(act, poses, rng), NOISE, rng)
        if position_only:
            data = dataclasses.replace(data, has_orientation=np.zeros(poses, bool))
        out.append(calibrate(nom, data, "free").cross_validation.consistency_p)
    return np.array(out)


@pytest.mark.parametrize(("poses", "sets", "position_only"), [(30, 120, True), (50, 120, False), (200, 60, False)])
def test_the_consistency_test_has_uniform_p_values_under_a_right_model(poses, sets, position_only):
    """Right model, right noise: the p-values of the folds' consistency test are uniform, at
    several pose counts (the shares below 0.1, 0.5 and 0.9 within 3.5 binomial standard
    deviations, both sides). An F reference that treats the held-out statistic and the
    chi-square as independent (what the code did) puts every p-value between 0.3 and 0.6
    and fails the 0.1 and 0.9 shares; a null of the wrong width fails one of them."""
    p = _p_values("robot6_nominal", "robot6_strict", poses, sets, position_only)
    for q in (0.1, 0.5, 0.9):
        sd = np.sqrt(q * (1 - q) / sets)
        assert abs(np.mean(p < q) - q) < 3.5 * sd, (q, np.mean(p < q), np.sort(p))


@pytest.mark.parametrize(("a", "b"), [(2, 600), (5, 100), (6, 6), (30, 420), (40, 40), (150, 420), (100, 10)])
def test_imhofs_integral_is_the_f_distributions_tail(a, b):
    """The consistency p-value's integral against an exact reference: ``chi2(a) / a -
    t chi2(b) / b > 0`` is ``F(a, b) > t``, from p near 1 down to 1e-12, to 1e-12. Dropping
    the half in Imhof's angle or the interval map's Jacobian fails every pair; the middle
    Gauss weight 10 % off (the error estimate stops the refinement early) fails three."""
    from scipy.stats import f as f_dist

    from casadical.analysis.crossval import _imhof_sf

    for t in (0.3, 0.8, 1.0, 1.3, 2.0, 3.0, 5.0):
        lams, mult = np.array([1.0 / a, -t / b]), np.array([a, b], float)
        assert abs(_imhof_sf(lams, mult) - f_dist.sf(t, a, b)) < 1e-12, t


def test_the_consistency_test_sees_a_systematic_excess():
    """Power: a deflecting arm's excess over the noise is systematic, and the test says so
    (p below 1e-3 in most data sets), while the verdict stays model-limited: the accuracy
    reported is the cross-validated one, honest for new configurations either way."""
    nom, act = compliant()
    rejected = 0
    for k in range(8):
        rng = np.random.default_rng(900 + k)
        res = calibrate(nom, simulate(act, sample_configurations(act, 100, rng), NOISE, rng), "free")
        assert res.verdict == "model-limited", res.message
        rejected += res.cross_validation.consistency_p < 1e-3
        assert ("the excess is systematic" in res.message) == (res.cross_validation.consistency_p < 1e-3)
    assert rejected >= 5


def test_outliers_and_false_relations_keep_their_verdicts():
    nom, act = compliant()
    rng = np.random.default_rng(4)
    data = simulate(act, sample_configurations(act, 100, rng), NOISE, rng)
    bad = np.isin(np.arange(100), [7, 31, 64])
    blunders = dataclasses.replace(data, position=data.position + bad[:, None] * np.array([6.0, -5.0, 3.0]))
    res = calibrate(nom, blunders, "free")
    assert res.verdict == "poor-fit" and "stand out" in res.message, res.message
    named = res.message.split("outliers (poses ")[1].split(" stand out")[0].split(", ")
    assert set(map(int, named)) <= {7, 31, 64}
    # a relax arm (relations broken like the paper's) with the same deflection
    relax = load_problem("heavy6_actual")
    tw = relax.twists.copy()
    tw[2, 3:] = tw[2, 3:] + np.array([0.0, 0.0, 2e-3])  # joint 3 tilted off parallel(2, 3) by 2 mrad
    tw[2, 3:] /= np.linalg.norm(tw[2, 3:])
    tw[2, :3] -= (tw[2, :3] @ tw[2, 3:]) * tw[2, 3:]
    tilted = act.with_twists(tw)
    data = simulate(tilted, sample_configurations(act, 100, rng), NOISE, rng)
    res = calibrate(nom, data, "explicit")
    assert res.verdict == "relations-rejected" and "parallel(2, 3)" in res.message, res.message


@pytest.mark.parametrize("held_out", [10, 100, 300, 2000])
def test_a_robot_changed_between_sessions_is_poor_fit_at_every_held_out_size(held_out):
    """Calibrated on one session of the deflecting arm (model-limited); held-out poses of
    a second session after joint 2 was re-zeroed by 1 mrad: poor-fit at every size, while
    poses of the same session are not."""
    nom, act = compliant()
    rng = np.random.default_rng(5)
    data = simulate(act, sample_configurations(act, 100, rng), NOISE, rng)
    motor = sample_configurations(act, held_out, rng)
    same = simulate(act, motor, NOISE, rng)
    shifted = motor.copy()
    shifted[:, 1] += 1e-3
    moved = dataclasses.replace(simulate(act, shifted, NOISE, rng), motor=motor)
    ok = calibrate(nom, data, "free", validation=same)
    assert ok.verdict == "model-limited", ok.message
    changed = calibrate(nom, data, "free", validation=moved)
    assert changed.verdict == "poor-fit" and "held-out residuals" in changed.message, changed.message
    # how often chance alone gives it: the deciding p-value, twice (two tests)
    p = min(changed.prediction_test.systematic_p_value, changed.prediction_test.rank_p_value)
    assert f"chance alone gives a difference this large to {min(1.0, 2 * p):.2g} of held-out sets" in changed.message
    assert changed.prediction_test.systematic_p_value < 1e-6  # effective dof: the folds' dispersion


def test_too_few_configurations_to_cross_validate_are_said_to_be(tmp_path):
    """11 configurations of the deflecting arm: nothing is wrong but the folds cannot be
    made; the verdict says so (``unvalidated``, exit 11, the model written), no accuracy
    figure, and how many configurations would do (before: ``poor-fit``)."""
    from casadical.analysis.crossval import configurations_needed
    from casadical.io import save_measurements
    from tests.conftest import PROBLEMS, run_cli

    nom, act = compliant()
    rng = np.random.default_rng(6)
    data = simulate(act, sample_configurations(act, 11, rng), NOISE, rng)
    res = calibrate(nom, data, "free", verdict=VerdictOptions(accuracy_mm=100.0))
    assert res.cross_validation is None
    assert res.verdict == "unvalidated" and "cannot be estimated" in res.message, res.message
    need = int(res.message.split("about ")[1].split(" ")[0])
    assert need == configurations_needed(30, 6.0) and need > 11
    # enough configurations by that count: the folds are made
    more = simulate(act, sample_configurations(act, need, rng), NOISE, rng)
    assert calibrate(nom, more, "free").cross_validation is not None
    save_measurements(data, tmp_path / "d.csv")
    r = run_cli("calibrate", PROBLEMS / "heavy6_nominal.toml", tmp_path / "d.csv", "--no-register",
                "--accuracy", 100, "--output", tmp_path / "c.toml")  # fmt: skip
    assert r.returncode == 11 and (tmp_path / "c.toml").exists(), r.stdout + r.stderr


def test_a_projection_fixed_point_above_the_noise_is_the_methods_fault_not_the_models():
    """On the strict Panda the projection method's fixed point fits about a fifth of the
    data sets worse than the stated noise while the free fit of the same data matches it:
    that is the method's bias, reported as ``poor-fit`` naming the method, never as a
    model-limited model whose accuracy is what the robot can get."""
    nom, act = load_problem("panda_nominal"), load_problem("panda_actual")
    seen = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        data = simulate(act, sample_configurations(act, 100, rng), NOISE, rng)
        res = calibrate(nom, data, "projection")
        if res.fit.sigma_ratio <= 1.5:
            continue
        seen += 1
        assert res.verdict == "poor-fit" and "the projection method's own" in res.message, res.message
        free = calibrate(nom, data, "free")
        assert free.verdict == "ok" and free.fit.sigma_ratio < 1.5
        if seen == 2:
            break
    assert seen == 2


def test_same_session_held_out_poses_of_a_model_limited_fit_keep_the_tests_level():
    """The deflecting arm, model-limited, 150 calibrations each with 30 held-out poses of
    the same session: poor-fit at most 6 times (the 1 % level's binomial 0.9995 quantile;
    the F reference with the components as degrees of freedom gave 5-30 %), and the rank
    test of the held-out configurations against the cross-validation's has uniform
    p-values: the shares below 0.1 and 0.5 within 3.5 binomial sd of them, both sides.
    (The verdict tests the held-out parts against ``held_out_ratio`` times the folds':
    their level is an estimate, some 6 % optimistic on this arm.)"""
    nom, act = compliant()
    poor, p = 0, []
    for k in range(150):
        rng = np.random.default_rng(3000 + k)
        data = simulate(act, sample_configurations(act, 100, rng), NOISE, rng)
        held = simulate(act, sample_configurations(act, 30, rng), NOISE, rng)
        res = calibrate(nom, data, "free", validation=held)
        poor += res.verdict == "poor-fit"
        p.append(rank_p_value(res.prediction_test.parts, res.cross_validation.parts))
    assert poor <= 6, poor
    p = np.array(p)
    for level in (0.1, 0.5):
        sd = np.sqrt(level * (1 - level) / p.size)
        assert abs(np.mean(p < level) - level) < 3.5 * sd, (level, np.mean(p < level), np.sort(p))


def test_a_deflection_seen_in_a_small_region_is_not_blamed_on_the_relations():
    """The deflecting arm measured within +-0.5 rad of one configuration: a deflection
    there looks like tilted axes, and the explicit method's relation test rejects the arm's
    true relations in 2 of these 6 data sets (the issue's 4 of 6 with other sets). Tested
    again beside the effect the residual follows (joint 2's gravity torque), the relations
    pass in all but one, and where they pass the message says why. (A relation that is
    really broken in deflecting data stays rejected: the test above.)"""
    nom, act = compliant(1.0)
    rejected = 0
    for k in range(6):
        rng = np.random.default_rng(60 + k)
        motor = sample_configurations(act, 1, rng) + rng.uniform(-0.5, 0.5, (100, 6))
        res = calibrate(nom, simulate(act, motor, NOISE, rng), "explicit", verdict=VerdictOptions(accuracy_mm=1e3))
        t = res.relations_test
        rejected += res.verdict == "relations-rejected"
        if t.explained_by:
            assert res.verdict == "model-limited" and "not beside joint 2's gravity torque" in res.message
            assert t.p_value < 0.01 <= t.p_value_with_effects
    assert rejected <= 1


def test_folds_keep_a_configuration_whole_across_reflectors_and_repeats():
    """The deflecting heavy arm seen by three reflectors, each of 24 configurations measured
    10 times: every row of a configuration (all reflectors, all repeats) lands in one fold,
    and the cross-validated RMS is within 15 % of refits by the method on those folds
    (measured: to 0.1 %). Folds formed per reflector leaked a configuration's other
    reflectors into the training folds: RMS 1.67 mm against 2.20 mm honest."""
    from tests.instruments import REFLECTORS, point

    rng = np.random.default_rng(0)
    act = load_problem("heavy6_actual")
    act = act.replace(targets=tuple(point(k, np.add(v, rng.uniform(-1.5, 1.5, 3))) for k, v in REFLECTORS.items()))
    start = load_problem("heavy6_nominal").replace(targets=tuple(point(k, v) for k, v in REFLECTORS.items()))
    motor = np.repeat(sample_configurations(act, 24, rng), 10, axis=0)
    motor = motor + rng.normal(0, 1e-6, motor.shape)  # encoder jitter of the repeats
    noise = NoiseModel(0.01, 1e-4)
    data = simulate(act, motor, noise, rng, targets=tuple(REFLECTORS))
    res = calibrate(start, data, "free", noise=noise)
    groups = configuration_groups(Problem(nominal=start, data=data))
    # an independent grouping: the readings rounded to a mrad, whatever the reflector
    _, own = np.unique(np.round(data.motor / 1e-3), axis=0, return_inverse=True)
    assert int(groups.max()) + 1 == 24 and all(np.unique(groups[own.ravel() == g]).size == 1 for g in range(24))
    fold = (np.random.default_rng(0).permutation(24) % FOLDS)[groups]
    errors = []
    for f in range(FOLDS):
        train, held = data.subset(np.flatnonzero(fold != f)), data.subset(np.flatnonzero(fold == f))
        errors.append(pose_residuals(calibrate(start, train, "free", noise=noise).robot, held)[0])
    honest = float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
    assert abs(res.cross_validation.position_mm["rms"] - honest) < 0.15 * honest, (res.cross_validation, honest)


def test_held_out_repeats_count_each_configuration_once():
    """Held-out sets of 30 configurations measured 10 times each (the same session of the
    deflecting arm): the parameter change they call for is judged with each configuration
    counted once, so at most 2 of 20 sets are poor-fit (counted as 300 independent rows:
    5 of 20, the systematic F's median 2.9); the same sets after joint 2 was re-zeroed by
    1 mrad are poor-fit every time."""
    nom, act = compliant()
    poor = 0
    for k in range(20):
        rng = np.random.default_rng(4000 + k)
        data = simulate(act, sample_configurations(act, 100, rng), NOISE, rng)
        motor = np.repeat(sample_configurations(act, 30, rng), 10, axis=0)
        poor += calibrate(nom, data, "free", validation=simulate(act, motor, NOISE, rng)).verdict == "poor-fit"
        if k < 3:
            shifted = motor.copy()
            shifted[:, 1] += 1e-3
            moved = dataclasses.replace(simulate(act, shifted, NOISE, rng), motor=motor)
            assert calibrate(nom, data, "free", validation=moved).verdict == "poor-fit"
    assert poor <= 2, poor


@pytest.mark.parametrize("weighted", [False, True])
def test_the_folds_rows_made_fold_by_fold_are_the_held_jacobians(weighted):
    """Cross-validation from each fold's Jacobian rows made when the fold is left out (the
    verdict's default, no Jacobian held) against the rows of the whole Jacobian: the same
    numbers to 1e-9, with cost weights (a robust loss' and repeats') and positions-only rows."""
    from casadical.analysis.crossval import cross_validate
    from casadical.analysis.fitstats import free_jacobian, triangular
    from casadical.coordinates.modelset import model_set_basis

    nom, act = compliant()
    rng = np.random.default_rng(8)
    data = simulate(act, sample_configurations(act, 90, rng), NOISE, rng)
    data = dataclasses.replace(data, has_orientation=np.arange(90) % 3 > 0)
    w = rng.uniform(0.2, 1.0, 90) if weighted else None
    problem = Problem(nominal=nom, data=data, weights=w)
    robot = calibrate(nom, data, "free").robot
    r, J = free_jacobian(robot, problem)
    R, rq = triangular(J, r)
    T = model_set_basis(robot, None, problem.unknowns)
    dof = problem.n_residuals - T.shape[1]
    args = (r, T, float(r @ r), dof)
    held, _ = cross_validate(problem, robot, J, *args, R=R, rq=rq)
    made, _ = cross_validate(problem, robot, None, *args, R=R, rq=rq)
    assert held is not None and made is not None
    for key in ("statistic", "ratio", "consistency_p", "inflation"):
        assert getattr(made, key) == pytest.approx(getattr(held, key), rel=1e-9, abs=1e-12)
    assert made.position_mm == pytest.approx(held.position_mm, rel=1e-9)


@pytest.mark.parametrize("method", ["free", "explicit"])
def test_the_verdict_of_many_poses_without_a_held_jacobian_is_the_verdict_with_one(monkeypatch, method):
    """Beyond a block of poses the verdict's tests take R block by block and make the
    Jacobian only where a test reads it; on a model-limited fit (effects and the folds'
    rows read) that path, forced here at 100 poses, gives the held path's result."""
    import casadical.analysis.assess as assess

    nom, act = compliant()
    rng = np.random.default_rng(1)
    data = simulate(act, sample_configurations(act, 100, rng), NOISE, rng)
    held = calibrate(nom, data, method)
    monkeypatch.setattr(assess, "CHUNK_POSES", 10)
    made = calibrate(nom, data, method)
    assert held.verdict == made.verdict == "model-limited", made.message
    assert made.message == held.message
    assert [e.name for e in made.effects] == [e.name for e in held.effects]
    for key in ("statistic", "ratio", "consistency_p"):
        a, b = getattr(made.cross_validation, key), getattr(held.cross_validation, key)
        assert a == pytest.approx(b, rel=1e-8), key
    assert np.allclose(made.covariance, held.covariance, rtol=1e-8, atol=1e-14)


def test_a_cross_validation_the_verdict_does_not_need_is_made_when_read_and_is_the_same(monkeypatch):
    """A fit at the stated noise is cross-validated when its result's cross_validation is
    first read, once, to the last digit what it is at once (after other work in between,
    and with the Jacobian made again fold by fold beyond the poses whose Jacobian it
    keeps); pickled, it travels as its value. A model-limited fit's is made at once."""
    import pickle

    import casadical.analysis.assess as assess
    from casadical.analysis.crossval import cross_validate
    from casadical.result import Deferred

    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    rng = np.random.default_rng(11)
    for poses in (60, assess.DEFERRED_JACOBIAN_POSES + 40):
        data = simulate(act, sample_configurations(act, poses, rng), NOISE, rng)
        made: list[bool] = []
        real = cross_validate

        def spy(*a, made=made, real=real, **k):
            made.append(a[2] is None)  # the Jacobian not kept: made fold by fold
            return real(*a, **k)

        assess.cross_validate = spy
        try:
            res = calibrate(nom, data, "free")
            assert res.verdict == "ok" and made == []
            assert isinstance(res._cross_validation, Deferred)
            calibrate(nom, simulate(act, sample_configurations(act, 50, rng), NOISE, rng), "explicit")
            cv = res.cross_validation
            assert made == [poses > assess.DEFERRED_JACOBIAN_POSES]
            assert res.cross_validation is cv and len(made) == 1  # made once
            # made at once, by a verdict that asks for it where it is needed
            at_once = calibrate(nom, data, "free", verdict=VerdictOptions(fit_threshold=0.5))
            assert at_once.verdict != "ok" and not isinstance(at_once._cross_validation, Deferred)
        finally:
            assess.cross_validate = real
        same = at_once.cross_validation
        for key in ("statistic", "ratio", "consistency_p", "dispersion"):
            assert getattr(cv, key) == pytest.approx(getattr(same, key), rel=1e-10, abs=0), key
        assert cv.position_mm == pytest.approx(same.position_mm, rel=1e-10)
        if poses <= assess.DEFERRED_JACOBIAN_POSES:  # the same Jacobian, the same numbers exactly
            assert cv.as_dict() == same.as_dict()
        back = pickle.loads(pickle.dumps(calibrate(nom, data, "free")))
        assert not isinstance(back._cross_validation, Deferred) and back.cross_validation.as_dict() == cv.as_dict()
    # beyond DEFERRED_POSES, at once: a large fit's data are not kept alive by its result
    monkeypatch.setattr(assess, "DEFERRED_POSES", 50)
    res = calibrate(nom, data, "free")
    assert res.verdict == "ok" and not isinstance(res._cross_validation, Deferred)
    assert res.cross_validation.as_dict() == same.as_dict()  # made at once, as by the verdict
