"""Verdicts: no calibration reports success it has not earned.

Every degenerate case gets a verdict other than ``ok`` (or, where a method copes, a model
within 0.1 mm of the truth); good data get ``ok``; the relation tests reject relations the
robot breaks and keep the ones it has, at their stated size; the covariance is checked
against the spread of the estimates over many noise draws.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from scipy.stats import binom

from casadical import CalibrationError, NoiseModel, sample_configurations, simulate
from casadical.analysis.assess import assess
from casadical.analysis.gate import gate
from casadical.calibration import calibrate
from casadical.coordinates.modelset import coordinates_of
from casadical.data.measurements import Measurements
from casadical.data.metrics import pose_errors
from casadical.kinematics.lie import adjoint_from_transform, rotation_from_rotvec, transform_from_twist
from casadical.kinematics.model import Relation
from casadical.kinematics.relations import relation_errors
from casadical.methods import REGISTRY, free
from casadical.problem import Problem
from casadical.unknowns import Unknowns
from tests.conftest import load_problem, measured

METHODS = sorted(REGISTRY)
NOM, ACT, RELAX = (load_problem(f"robot6_{m}") for m in ("nominal", "strict", "relax"))


def _verify(actual, model) -> float:
    motor = sample_configurations(actual, 300, np.random.default_rng(99))
    return float(pose_errors(actual, model, motor).max())


def _honest(res, actual) -> None:
    """The rule every case obeys: ``ok`` only for a model within 0.1 mm of the truth."""
    if res.verdict == "ok":
        assert _verify(actual, res.robot) < 0.1, res.message


# ------------------------------------------------------------------ degenerate data


def _still(joint: int, value: float) -> Measurements:
    m = measured(ACT, 100, seed=1).motor.copy()
    m[:, joint] = value
    return simulate(ACT, m, NoiseModel(), np.random.default_rng(2))


DEGENERATE = {
    "one pose": lambda: measured(ACT, 1, seed=1, noise=NoiseModel()),
    "two poses": lambda: measured(ACT, 2, seed=1, noise=NoiseModel()),
    "identical poses": lambda: measured(ACT, 100, seed=1, noise=NoiseModel()).subset(np.zeros(100, int)),
    "joint 6 still": lambda: _still(5, 0.3),
    "joint 2 still": lambda: _still(1, -0.2),
}


@pytest.mark.parametrize("case", sorted(DEGENERATE))
@pytest.mark.parametrize("method", METHODS)
def test_data_that_cannot_determine_the_model_are_refused(case, method) -> None:
    data = DEGENERATE[case]()
    res = calibrate(NOM, data, method)
    assert res.verdict == "unidentifiable" and not res.converged, res.message
    assert res.unidentified and "unidentifiable" in res.message
    assert np.array_equal(res.robot.twists, NOM.twists)  # nothing moved
    assert res.covariance.size == 0  # no standard deviations that look better than good data's
    if "still" in case:
        j = case.split()[1]
        assert any(name.startswith(f"J{j}.") for name in res.unidentified), res.unidentified
        assert f"joint {j} never moves" in res.message


@pytest.mark.parametrize("method", METHODS)
def test_too_few_equations_to_check_a_fit_are_refused(method) -> None:
    """A model set the data determine, but with fewer than two equations per direction:
    the fit would follow the poses (4 poses left a 21-direction fit 30 mm wrong with a
    sigma ratio of 0.1, 5 poses a 30-direction one 2.4 mm wrong with no fit test at all).
    Refused below the bound, judged at it."""
    dims = {"free": 30, "constrained": 21, "explicit": 21, "projection": 21}
    short = -(-2 * dims[method] // 6) - 1  # one pose below two equations per direction
    for n in (4, 5, short):
        data = measured(ACT, n, seed=1, noise=NoiseModel())
        res = calibrate(NOM, data, method)
        assert res.verdict == "unidentifiable" and np.array_equal(res.robot.twists, NOM.twists), (n, res.message)
        assert res.covariance.size == 0
        if 6 * n >= dims[method]:  # enough equations for the rank: refused for redundancy
            assert f"{6 * n} equations for the {dims[method]} directions" in res.message, res.message
            assert "too few to check a fit" in res.message
        else:  # 4 poses for the free method: fewer equations than directions, a rank deficiency
            assert "too few to check a fit" not in res.message and res.unidentified
    # at the bound (10 poses free, 7 constrained) the fit is judged, and the precision gate
    # lets an "ok" model through only within the accuracy (10 times the 0.02 mm noise)
    for seed in (1, 2, 3):
        res = calibrate(NOM, measured(ACT, short + 1, seed=seed, noise=NoiseModel()), method)
        assert "too few to check a fit" not in res.message and res.verdict != "unidentifiable"
        if res.verdict == "ok":
            assert _verify(ACT, res.robot) < res.precision.accuracy_mm == pytest.approx(0.2), res.message


# ------------------------------------------------------------ starts and relations


def _far_start(seed: int = 3):
    rng = np.random.default_rng(seed)
    tw = NOM.twists.copy()
    for i in range(NOM.n):  # 200 mm and about 1 rad off per joint
        eta = np.r_[rng.normal(0, 200, 3), rng.normal(0, 1.0, 3) / np.sqrt(3)]
        tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
    return NOM.with_twists(tw)


def _frame(degrees: float) -> np.ndarray:
    """A measurement frame 3.4 m away, turned by ``degrees``."""
    axis = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    T = np.eye(4)
    T[:3, :3] = rotation_from_rotvec(np.deg2rad(degrees) * axis)
    T[:3, 3] = [3000.0, -1500.0, 500.0]
    return T


def _in_frame(data: Measurements, degrees: float) -> Measurements:
    return data.with_frame(_frame(degrees))


@pytest.mark.parametrize("method", METHODS)
def test_far_starts_are_solved_or_refused(method) -> None:
    data = measured(ACT, 100, seed=1, noise=NoiseModel())
    far = calibrate(_far_start(), data, method)
    assert "projected onto the relations first" in far.message or method == "free"
    _honest(far, ACT)
    assert far.verdict == "ok" or method == "projection", far.message
    for degrees in (60, 170):  # data in a measurement frame the model does not know
        res = calibrate(NOM, _in_frame(data, degrees), method)
        # without registration the joints absorb the frame (a rigid motion keeps every
        # relation): the model is judged against the actual robot seen from that frame
        _honest(res, ACT.replace(base=_frame(degrees)))
        assert res.verdict == "ok" or method == "projection", res.message


def test_a_start_that_breaks_its_relations_is_projected_every_time() -> None:
    data = measured(ACT, 100, seed=4, noise=NoiseModel())
    assert calibrate(ACT, data, "constrained").verdict == "ok"  # the structure is now cached
    tw = ACT.twists.copy()
    tw[2] = adjoint_from_transform(transform_from_twist([0, 0, 5.0, 0.02, 0, 0])) @ tw[2]
    broken = ACT.with_twists(tw)
    assert any(e.broken(ACT.relation_tolerance) for e in relation_errors(broken))
    for method in ("constrained", "explicit", "projection"):
        res = calibrate(broken, data, method)
        assert "projected onto the relations first" in res.message, res.message
        assert res.relation_angle_rad < 1e-9 and res.relation_distance_mm < 1e-6
        _honest(res, ACT)


def _tilted_axis3(degrees: float = 0.01):
    """The strict robot with axis 3 tilted out of its declared parallel to axis 2."""
    tw = ACT.twists.copy()
    j = ACT.joints[2]
    u = np.cross(j.direction, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    point = np.cross(j.direction, j.moment)  # tilt about a normal through the axis
    eta = np.r_[np.cross(point, u), u] * np.deg2rad(degrees)
    tw[2] = adjoint_from_transform(transform_from_twist(eta)) @ tw[2]
    return ACT.with_twists(tw)


@pytest.mark.parametrize("method", ["constrained", "explicit", "projection"])
def test_a_relation_the_data_contradict_is_named(method) -> None:
    actual = _tilted_axis3()
    assert relation_errors(actual)[1].angle_rad == pytest.approx(np.deg2rad(0.01), rel=1e-3)
    res = calibrate(NOM, measured(actual, 100, seed=5, noise=NoiseModel()), method)
    assert res.verdict == "relations-rejected", res.message
    assert res.relations_test.rejected == ["parallel(2, 3)"], res.relations_test.per_relation
    assert "parallel(2, 3)" in res.message and "free method" in res.message
    assert calibrate(NOM, measured(actual, 100, seed=5, noise=NoiseModel()), "free").verdict == "ok"


@pytest.mark.parametrize("method", ["explicit", "projection"])
def test_a_relation_the_robot_does_not_have_is_named(method) -> None:
    """Axes 1 and 6 meet at home in the nominal model, not in the actual robot."""
    false = NOM.replace(relations=NOM.relations + (Relation("intersecting", (0, 5)),))
    assert relation_errors(false)[-1].distance_mm < 1e-9 < relation_errors(ACT, false.relations)[-1].distance_mm
    res = calibrate(false, measured(ACT, 100, seed=1, noise=NoiseModel()), method)
    assert res.verdict == "relations-rejected" and res.relations_test.rejected == ["intersecting(1, 6)"]


def test_the_relations_passed_are_the_ones_checked_and_measured() -> None:
    data = measured(RELAX, 100, seed=6, noise=NoiseModel())
    kept = (Relation("parallel", (1, 2)),)
    res = calibrate(NOM, data, "explicit", relations=kept)
    assert res.relations == kept and set(res.relations_test.per_relation) <= {"parallel(2, 3)"}
    assert res.relation_angle_rad < 1e-9  # the one kept, not the broken declared ones
    assert relation_errors(res.robot)[0].angle_rad > 1e-6  # perpendicular(1, 2), not kept
    con = calibrate(NOM, data, "constrained", relations=kept)
    assert con.cost_final == pytest.approx(res.cost_final, rel=1e-8)


def test_redundant_relations_are_dropped_with_a_note() -> None:
    nom, act = load_problem("ur5_nominal"), load_problem("ur5_actual")
    data = measured(act, 100, seed=7, noise=NoiseModel())
    extra = nom.relations + (Relation("perpendicular", (0, 2)), Relation("perpendicular", (2, 4)), nom.relations[0])
    for method in ("explicit", "constrained"):
        base = calibrate(nom, data, method)
        red = calibrate(nom, data, method, relations=extra)
        assert "perpendicular(1, 3), perpendicular(3, 5)" in red.message and "implied by the other" in red.message
        assert red.relations == nom.relations
        assert red.cost_final == pytest.approx(base.cost_final, rel=1e-9) and red.verdict == base.verdict == "ok"


# --------------------------------------------------------------------- convergence


def test_ipopt_statuses_are_judged_by_the_point() -> None:
    data = measured(ACT, 100, seed=8, noise=NoiseModel())
    problem = Problem(nominal=NOM, data=data)
    g = gate(problem, True)
    sol = REGISTRY["explicit"](problem)
    small = dataclasses.replace(sol, solver_converged=False, status="Search_Direction_Becomes_Too_Small")
    res = assess(problem, small, g, True)
    assert res.converged and res.verdict == "ok" and res.status == "Search_Direction_Becomes_Too_Small"
    # an "acceptable" point that is not an optimum (0.01 mm and 0.01 mrad off) is not success
    tw = sol.robot.twists.copy()
    tw[3] = adjoint_from_transform(transform_from_twist([0.01, 0, 0, 0, 1e-5, 0])) @ tw[3]
    off = dataclasses.replace(sol, robot=sol.robot.with_twists(tw), status="Solved_To_Acceptable_Level")
    res = assess(problem, off, g, True)
    assert not res.converged and res.verdict == "not-converged" and "not an optimum" in res.message


def test_the_projection_method_returns_its_fixed_point() -> None:
    nom, relax = load_problem("scara_nominal"), load_problem("scara_relax")
    data = measured(relax, 100, seed=1, noise=NoiseModel())
    both = Unknowns(ratios=True, couplings=True)
    res = calibrate(nom, data, "projection", unknowns=both)
    assert res.converged and "fixed point" in res.message
    # one more step-and-project from the returned model changes nothing
    again = REGISTRY["projection"](Problem(nominal=res.robot, data=data, unknowns=both))
    assert again.cost_final == pytest.approx(res.cost_final, rel=1e-7)
    assert res.covariance.size == 0 and "no covariance" in res.message


# ---------------------------------------------------------------- position-only data


@pytest.mark.parametrize("method", METHODS)
def test_position_only_data_leave_the_tool_orientation_alone(method) -> None:
    d = measured(ACT, 100, seed=2, noise=NoiseModel())
    po = Measurements(d.motor, d.position, d.rotation, np.zeros(d.n_poses, bool))
    res = calibrate(NOM, po, method)
    assert res.unobserved == ["tool.wx", "tool.wy", "tool.wz"]
    assert np.abs(res.robot.tool[:3, :3] - NOM.tool[:3, :3]).max() < 1e-12, method
    assert "held at their start values" in res.message
    _honest(res, ACT)
    if method != "projection":
        assert res.verdict == "ok", res.message
        m = sample_configurations(ACT, 200, np.random.default_rng(1))
        err = res.robot.forward_kinematics(m)[:, :3, 3] - ACT.forward_kinematics(m)[:, :3, 3]
        assert np.abs(err).max() < 0.1


# -------------------------------------------------------- statistics, by simulation


@pytest.fixture(scope="module")
def strict_fits():
    """120 noise draws of the strict robot (50 poses), free and explicit; 100 constrained."""
    out: dict[str, list] = {"free": [], "explicit": [], "constrained": []}
    for seed in range(120):
        data = measured(ACT, 50, seed=1000 + seed, noise=NoiseModel())
        out["free"].append(calibrate(NOM, data, "free"))
        # the free fit of the same data is the relation test's reference, as in a study
        for method in ("explicit",) + (("constrained",) if seed < 100 else ()):
            out[method].append(calibrate(NOM, data, method, reference=out["free"][-1]))
    return out


def test_good_data_are_ok(strict_fits) -> None:
    for method, fits in strict_fits.items():
        ok = [r for r in fits if r.verdict == "ok"]
        assert len(ok) >= 0.98 * len(fits), (method, [r.message for r in fits if r.verdict != "ok"][:3])
        # 50 poses: sigma_ratio's spread is about 0.045, so 10 % is two of them
        assert np.mean([abs(r.sigma_ratio - 1) < 0.1 for r in ok]) >= 0.95
        assert abs(np.mean([r.sigma_ratio for r in ok]) - 1) < 0.02


def test_true_relations_are_kept_at_the_tests_size(strict_fits) -> None:
    """Under the null the test rejects at its level and its statistic has the mean of its
    degrees of freedom: reported one degree of freedom off, the mean misses by 1, 3.4 of
    its standard errors over the 220 fits; the binomial bound on the rejections at 1 % is
    the 99.9 % quantile."""
    lr, dof = [], []
    for method in ("explicit", "constrained"):
        fits = strict_fits[method]
        rejected = [r for r in fits if r.relations_test.p_value < 0.01]
        assert len(rejected) <= binom.ppf(0.999, len(fits), 0.01), (method, len(rejected))
        # the p-value is uniform under the null: about a tenth below 0.1
        assert 0.03 < np.mean([r.relations_test.p_value < 0.1 for r in fits]) < 0.2
        lr += [r.relations_test.statistic for r in fits]
        dof += [r.relations_test.dof for r in fits]
    assert set(dof) == {9}
    se = np.sqrt(2 * 9 / len(lr))
    print(f"relation test under the null: mean statistic {np.mean(lr):.3f} on 9 dof, standard error {se:.3f}")
    assert abs(np.mean(lr) - 9) < 2 * se, np.mean(lr)


def test_the_relation_test_estimates_the_noise_from_the_free_fit() -> None:
    """Data of 0.02 mm stated as 0.1 mm (a pessimistic noise) and axis 3 tilted 0.002
    degree out of its parallel: the F form, with the noise the free fit shows, rejects;
    the chi-square with the stated noise would not see it."""
    data = measured(_tilted_axis3(0.002), 200, seed=9, noise=NoiseModel())
    res = calibrate(NOM, data, "explicit", noise=NoiseModel(0.1, 0.001))
    t = res.relations_test
    assert t.p_value < 1e-6 and t.chi2_p_value > 0.5, (t.p_value, t.chi2_p_value)
    assert res.verdict == "relations-rejected" and t.rejected == ["parallel(2, 3)"], res.message


def _whitened(res, actual) -> float:
    """(true - estimate) whitened by the reported covariance, on its identified directions."""
    delta = coordinates_of(res.robot, actual)
    w, V = np.linalg.eigh(res.covariance)
    keep = w > 1e-12 * w.max()
    return float(np.sum((V[:, keep].T @ delta) ** 2 / w[keep]))


def _chi2_mean(fits, actual, scale: float = 1.0, scaled: bool = False):
    vals = []
    for r in fits:
        cov = r.covariance_scaled if scaled else r.covariance
        vals.append(_whitened(dataclasses.replace(r, covariance=cov * scale), actual))
    dim = int(np.sum(np.linalg.eigvalsh(fits[0].covariance) > 1e-12 * np.abs(fits[0].covariance).max()))
    return float(np.mean(vals)), dim


@pytest.mark.parametrize(("method", "dim"), [("free", 30), ("explicit", 21)])
def test_covariance_matches_the_spread_of_the_estimates(strict_fits, method, dim) -> None:
    mean, d = _chi2_mean(strict_fits[method], ACT)
    assert d == dim
    assert abs(mean - dim) < 0.1 * dim, mean
    # a covariance 100 times too large (or 4 times too small) fails this test
    assert _chi2_mean(strict_fits[method], ACT, scale=100.0)[0] < 0.5 * dim
    assert _chi2_mean(strict_fits[method], ACT, scale=0.25)[0] > 2 * dim


def test_scaled_covariance_corrects_a_wrong_stated_noise() -> None:
    """Data twice as noisy as stated: the stated-noise covariance is 4 times too small,
    the one scaled by the residuals is right, and the fit test says so; free and explicit
    fits of the same 100 data sets (the free fit is the explicit one's relation-test
    reference, as in a study)."""
    free, explicit = [], []
    for seed in range(100):
        data = measured(ACT, 50, seed=5000 + seed, noise=NoiseModel(0.04, 0.0004))
        free.append(calibrate(NOM, data, "free"))
        explicit.append(calibrate(NOM, data, "explicit", reference=free[-1]))
    for fits, dim in ((free, 30), (explicit, 21)):
        # a right model under an optimistic noise: usable at the accuracy the data show; the
        # relation test (F form, the noise from the free fit) rejects true relations at its
        # level, 1 % (at most 5 of 100: the binomial's 0.999 quantile is 5)
        assert all(1.7 < r.sigma_ratio < 2.3 for r in fits)
        verdicts = [r.verdict for r in fits]
        assert verdicts.count("model-limited") + verdicts.count("relations-rejected") == 100
        assert verdicts.count("relations-rejected") <= (5 if dim == 21 else 0)
        assert "noise may be optimistic" in fits[0].message
        mean, _ = _chi2_mean(fits, ACT, scaled=True)
        assert abs(mean - dim) < 0.1 * dim, (dim, mean)
        assert _chi2_mean(fits, ACT)[0] > 3 * dim


def test_a_pessimistic_stated_noise_is_said_to_be_one() -> None:
    # data at 0.02 mm stated as 0.1 mm: the model is right (ok), but the message must not
    # say the fit matches the noise, since errors below 0.1 mm could not be seen
    data = measured(ACT, 60, seed=41, noise=NoiseModel())
    for stated, says in ((NoiseModel(), "the fit matches the stated noise"), (NoiseModel(0.1, 0.001), "pessimistic")):
        res = calibrate(NOM, data, "free", noise=stated)
        assert res.verdict == "ok" and says in res.message, res.message
    assert res.sigma_ratio < 0.3


def test_relax_robots_reject_the_relations_they_break() -> None:
    for name, kw in (("robot6", {}), ("scara", {"unknowns": Unknowns(ratios=True, couplings=True)})):
        nom, relax = load_problem(f"{name}_nominal"), load_problem(f"{name}_relax")
        broken = {e.relation.label() for e in relation_errors(relax) if e.broken(relax.relation_tolerance)}
        data = measured(relax, 100, seed=3, noise=NoiseModel())
        for method in ("constrained", "explicit"):
            res = calibrate(nom, data, method, **kw)
            assert res.verdict == "relations-rejected", res.message
            assert res.relations_test.rejected and set(res.relations_test.rejected) <= broken
        assert calibrate(nom, data, "free", **kw).verdict == "ok"


def test_the_free_fit_used_by_the_relation_test_is_the_free_optimum() -> None:
    data = measured(RELAX, 100, seed=9, noise=NoiseModel())
    res = calibrate(NOM, data, "explicit")
    fr = free.solve(Problem(nominal=NOM, data=data, relations=()))
    lr = 2 * (res.cost_final - fr.cost_final)
    assert res.relations_test.statistic == pytest.approx(lr, rel=1e-6)
    assert res.relations_test.dof == 9


# ------------------------------------------------------------------- command line


def test_a_blunder_is_listed_as_an_outlier() -> None:
    data = measured(ACT, 60, seed=2, noise=NoiseModel())
    data.position[11] += [0.0, 5.0, 0.0]
    res = calibrate(NOM, data, "free")
    assert res.outliers == [11] and res.verdict == "poor-fit"
    assert res.normalized_residuals[11] > 20 * np.median(res.normalized_residuals)
    clean = calibrate(NOM, measured(ACT, 60, seed=2, noise=NoiseModel()), "free")
    assert clean.outliers == [] and clean.verdict == "ok"


def test_per_relation_statistic_equals_refitting_with_that_relation_alone() -> None:
    """The Wald statistic of one relation at the free fit against the likelihood ratio of
    an actual refit that keeps only that relation (explicit method, uncompiled)."""
    from casadical.analysis.fitstats import SetFit, free_jacobian, wald
    from casadical.coordinates.modelset import model_set_basis
    from casadical.kinematics.constraints import project_onto_relations
    from casadical.methods.explicit import ExplicitOptions

    data = measured(ACT, 100, seed=1, noise=NoiseModel())
    problem = Problem(nominal=NOM, data=data)
    fit = free.solve(problem.replace(relations=()))
    _, J = free_jacobian(fit.robot, problem)
    cov = SetFit.of(np.linalg.qr(J)[1], model_set_basis(fit.robot, None, Unknowns())).covariance()
    for rel, dof in zip(NOM.relations, (1, 2, 1, 1, 1, 3)):
        stat, q = wald(fit.robot, cov, rel)
        start = project_onto_relations(fit.robot, (rel,))
        refit = REGISTRY["explicit"](problem.replace(nominal=start, relations=(rel,)), ExplicitOptions(compile=False))
        assert q == dof
        assert stat == pytest.approx(2 * (refit.cost_final - fit.cost_final), rel=1e-3, abs=1e-3), rel


# ----------------------------------------------------------- relations at the edges


@pytest.mark.parametrize("method", ["constrained", "projection", "explicit"])
def test_a_relation_that_cannot_hold_is_refused_not_called_implied(method) -> None:
    """intersecting(2, 3) beside parallel(2, 3), the axes 570 mm apart: parallel axes meet
    only as one line, so no model keeps both. It used to be dropped as implied and the
    written model broke it by 574 mm; now it is a one-line error. coaxial(2, 3), which
    can hold, is reached by the projection and rejected by the data, and the constrained
    method no longer crashes on the coaxial pair's common point."""
    data = measured(ACT, 100, seed=1, noise=NoiseModel())
    meet = NOM.replace(relations=NOM.relations + (Relation("intersecting", (1, 2)),))
    with pytest.raises(CalibrationError, match=r"intersecting\(2, 3\) cannot hold together.*570 mm.*coaxial"):
        calibrate(meet, data, method)
    coax = NOM.replace(relations=NOM.relations + (Relation("coaxial", (1, 2)),))
    res = calibrate(coax, data, method)
    assert res.verdict == "relations-rejected" and "coaxial(2, 3)" in res.relations_test.rejected, res.message


def test_a_set_rejected_with_no_relation_rejected_alone_says_so() -> None:
    """An error spread over several relations (a tenth of the relax robot's, seed 1): the
    joint test rejects, no relation's own Holm-adjusted test does. The rule before named
    the relation with the smallest p-value all the same."""
    actual = ACT.with_twists(ACT.twists + 0.12 * (RELAX.twists - ACT.twists))
    res = calibrate(NOM, measured(actual, 100, seed=1, noise=NoiseModel()), "explicit")
    t = res.relations_test
    assert res.verdict == "relations-rejected" and t.rejects and t.jointly_only and t.rejected == [], res.message
    adjusted = sorted(v[3] for v in t.per_relation.values())
    assert min(adjusted) >= t.alpha and all(v[3] >= v[2] for v in t.per_relation.values())
    assert "as a set" in res.message and "none of them on its own" in res.message
    assert "Holm-adjusted over 6" in res.message


def test_a_fit_significantly_above_the_noise_says_so_under_the_threshold() -> None:
    """Noise 1.29 times the stated figure: sigma ratio below 1.5 (ok), fit test p = 1e-21:
    the message says the residuals are significantly more than the stated noise explains,
    with the p-value, instead of that the fit matches the noise."""
    res = calibrate(NOM, measured(ACT, 100, seed=1, noise=NoiseModel(0.025, 0.00025)), "free")
    assert res.verdict == "ok" and 1.2 < res.sigma_ratio < 1.5 and res.fit.p_value < 1e-10
    assert "significantly more than it explains" in res.message and f"p = {res.fit.p_value:.2g}" in res.message
    good = calibrate(NOM, measured(ACT, 100, seed=1, noise=NoiseModel()), "free")
    assert "matches the stated noise" in good.message and good.fit.p_value > 0.01


def test_readings_in_degrees_are_warned_about_for_small_motions() -> None:
    """Joint 1's readings in degrees, 3.2 to 4.5 (a motion of a degree and a half about 4
    degrees): within a quarter of its +-pi range, but beyond pi."""
    data = measured(ACT, 30, seed=2, noise=NoiseModel())
    motor = data.motor.copy()
    motor[:, 0] = np.linspace(3.2, 4.5, 30)
    with pytest.warns(UserWarning, match=r"joint 1 \(up to 4.5\) reads beyond pi.*degrees"):
        calibrate(NOM, dataclasses.replace(data, motor=motor), "free")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # readings in radians: no warning
        calibrate(NOM, data, "free")


def test_directions_a_target_on_an_axis_cannot_see_are_held_and_listed() -> None:
    """One reflector exactly on the actual robot's axis 6: its position does not see axis
    6's direction (a tilt about the point leaves it on the axis). The direction is named as
    not determined, held at the start's (the fit found it loose on its way and stopped
    there), the fit test does not count the two directions, and the free method converges.
    Before the watch, the front end held the axis' two translations at the start instead,
    which fixed the direction by the start's foot of the axis: as arbitrary, and unsaid."""
    from tests.instruments import point

    j6 = ACT.joints[5]
    on_axis = np.cross(j6.direction, j6.moment) + 30 * j6.direction
    on_axis += j6.direction * np.dot(ACT.tool[:3, 3] - on_axis, j6.direction)
    offset = (np.linalg.inv(ACT.tool) @ np.r_[on_axis, 1.0])[:3]
    actual = ACT.replace(targets=(point("A", offset),))
    rng = np.random.default_rng(1)
    data = simulate(actual, sample_configurations(actual, 60, rng), NoiseModel(0.02), rng, targets=("A",))
    res = calibrate(NOM.replace(targets=(point("A", offset),)), data, "free", noise=NoiseModel(0.02))
    assert res.verdict == "ok" and {"J6.rot_n1", "J6.rot_n2"} <= res.unknowns.hold, res.message
    assert res.fit.dof == 60 * 3 - (24 + 3 - 2) and "axis 6's direction is not determined by these data" in res.message
    w = res.robot.twists[5, 3:]
    assert w @ NOM.twists[5, 3:] > 1 - 1e-12 and res.converged
