"""The explicit method: agreement with the paper's methods, recovery beyond the paper's
robots, LICQ, honest statuses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from casadical import NoiseModel, sample_configurations
from casadical.calibration import calibrate
from casadical.coordinates.constrained import constrained_jacobian
from casadical.data.metrics import pose_errors
from casadical.kinematics.relations import relation_errors
from casadical.methods.explicit import ExplicitOptions, solver_for
from casadical.problem import Problem
from casadical.unknowns import Unknowns
from tests.conftest import load_problem, measured

_data = measured


def _diff(a, b, ref):
    m = sample_configurations(ref, 500, np.random.default_rng(42))
    return float(pose_errors(a, b, m).max())


PAIRS = [
    ("robot6_nominal", "robot6_strict", {}),
    ("scara_nominal", "scara_strict", {"unknowns": Unknowns(ratios=True, couplings=True)}),
]


@pytest.mark.parametrize("seed", [11, 12, 13])
@pytest.mark.parametrize(("nominal", "actual", "kw"), PAIRS)
def test_explicit_without_relations_equals_free(seed, nominal, actual, kw) -> None:
    nom, act = load_problem(nominal), load_problem(actual)
    data = _data(act, seed=seed, noise=NoiseModel())
    free = calibrate(nom, data, "free", **kw)
    exp = calibrate(nom, data, "explicit", relations=(), **kw)
    assert free.converged and exp.converged, exp.message
    assert exp.cost_final == pytest.approx(free.cost_final, rel=1e-8)
    assert _diff(free.robot, exp.robot, act) < 1e-6


@pytest.mark.parametrize("seed", [21, 22, 23])
@pytest.mark.parametrize(("nominal", "actual", "kw"), PAIRS)
def test_explicit_with_relations_equals_constrained(seed, nominal, actual, kw) -> None:
    nom, act = load_problem(nominal), load_problem(actual)
    data = _data(act, seed=seed, noise=NoiseModel())
    con = calibrate(nom, data, "constrained", **kw)
    exp = calibrate(nom, data, "explicit", **kw)
    assert con.converged and exp.converged
    assert exp.cost_final == pytest.approx(con.cost_final, rel=1e-8)
    assert _diff(con.robot, exp.robot, act) < 1e-6
    assert max(exp.relation_angle_rad, exp.relation_distance_mm) < 1e-9


@pytest.mark.parametrize(
    ("nominal", "actual", "kw"), PAIRS + [("ur5_nominal", "ur5_actual", {}), ("panda_nominal", "panda_actual", {})]
)
def test_noise_free_recovery(nominal, actual, kw) -> None:
    nom, act = load_problem(nominal), load_problem(actual)
    res = calibrate(nom, _data(act), "explicit", **kw)
    assert res.converged, res.message
    assert _diff(act, res.robot, act) < 1e-6
    for e in relation_errors(res.robot):
        assert e.angle_rad < 1e-9 and e.distance_mm < 1e-9, e


def test_actual_arm_models_keep_their_relations_and_differ_from_nominal() -> None:
    for name in ("ur5", "panda"):
        nom, act = load_problem(f"{name}_nominal"), load_problem(f"{name}_actual")
        assert act.relations == nom.relations
        assert all(e.angle_rad < 1e-9 and e.distance_mm < 1e-9 for e in relation_errors(act))
        assert _diff(nom, act, act) > 5.0  # a real calibration problem: mm, not rounding


@pytest.mark.parametrize(
    ("name", "kw", "count"),
    [
        ("robot6_nominal", {}, 21),
        ("scara_nominal", {"unknowns": Unknowns(ratios=True, couplings=True)}, 19),
        ("ur5_nominal", {}, 23),
        ("panda_nominal", {}, 25),
    ],
)
def test_licq_and_free_directions(name, kw, count) -> None:
    nom = load_problem(name)
    data = _data(nom, 30)
    problem = Problem(nominal=nom, data=data, **kw)
    solver = solver_for(problem)
    z0 = solver._start(nom)
    rank, rows = solver.constraint_row_rank(z0)
    assert rank == rows  # LICQ at the nominal model
    assert solver.n_z - rank == count
    assert constrained_jacobian(nom, data.motor, **kw).dimension == count
    res = solver.solve(problem)
    z = np.concatenate([solver.cs.x_from_twists(res.robot.twists), np.zeros(solver.n_z - solver.cs.n_x)])
    assert solver.constraint_row_rank(z)[0] == rows  # and at the solution


def test_iteration_cap_and_multipliers_are_reported() -> None:
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    data = _data(act, noise=NoiseModel())
    res = calibrate(nom, data, "explicit", options=ExplicitOptions(max_iterations=1))
    assert not res.converged and res.status == "Maximum_Iterations_Exceeded"
    res = calibrate(nom, data, "explicit")
    assert res.converged and res.status == "Solve_Succeeded"
    assert {"perpendicular(1, 2)", "perpendicular(5, 6)"} <= set(res.multipliers)
    assert all(np.isfinite(v) for v in res.multipliers.values())
    assert res.covariance.shape == (len(res.parameter_names),) * 2


def test_without_a_compiler_the_answer_is_the_same() -> None:
    nom, act = load_problem("scara_nominal"), load_problem("scara_strict")
    data = _data(act, 40, noise=NoiseModel())
    both = Unknowns(ratios=True, couplings=True)
    a = calibrate(nom, data, "explicit", unknowns=both, options=ExplicitOptions(compile=False))
    b = calibrate(nom, data, "explicit", unknowns=both, options=ExplicitOptions(compile=True))
    assert a.converged and b.converged
    assert a.cost_final == pytest.approx(b.cost_final, rel=1e-10)


def test_beyond_the_basis_rules() -> None:
    """The Panda's relations are outside the basis rules: constrained says so, explicit
    solves it."""
    from casadical import CalibrationError

    nom, act = load_problem("panda_nominal"), load_problem("panda_actual")
    data = _data(act, noise=NoiseModel())
    with pytest.raises(CalibrationError, match="explicit"):
        calibrate(nom, data, "constrained")
    res = calibrate(nom, data, "explicit")
    assert res.converged and max(res.relation_angle_rad, res.relation_distance_mm) < 1e-9
    free = calibrate(nom, data, "free")
    assert free.cost_final <= res.cost_final


def _random_related_robot(rng: np.random.Generator):
    """A random revolute robot with random relations between consecutive axes, made exact
    by projection, and a perturbed actual robot that keeps them."""
    from casadical.kinematics.constraints import project_onto_relations
    from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist
    from casadical.kinematics.model import Relation
    from tests.conftest import random_robot

    n = int(rng.integers(3, 7))
    base = random_robot(rng, ["revolute"] * n)
    rels = []
    for i in range(n - 1):
        kind = rng.choice(["none", "parallel", "perpendicular", "intersecting", "perp+intersect"])
        if kind == "perp+intersect":
            rels += [Relation("perpendicular", (i, i + 1)), Relation("intersecting", (i, i + 1))]
        elif kind != "none":
            rels.append(Relation(str(kind), (i, i + 1)))
    if not rels:
        rels.append(Relation("perpendicular", (0, 1)))
    nominal = project_onto_relations(base.replace(relations=tuple(rels)))
    tw = nominal.twists.copy()
    for i in range(n):
        eta = np.r_[rng.normal(0, 1.0, 3), rng.normal(0, 0.01, 3)]
        tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
    actual = project_onto_relations(nominal.with_twists(tw))
    return nominal, actual


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_any_relation_set_is_recovered_and_agrees_with_the_basis_rules(seed: int) -> None:
    from casadical import CalibrationError

    rng = np.random.default_rng(seed)
    nominal, actual = _random_related_robot(rng)
    data = _data(actual, 8 * nominal.n + 10, seed=seed % 997)
    exp = calibrate(nominal, data, "explicit", options=ExplicitOptions(compile=False))
    assert exp.converged, exp.message
    assert _diff(actual, exp.robot, actual) < 1e-6
    assert max(exp.relation_angle_rad, exp.relation_distance_mm) < 1e-9
    noisy = _data(actual, 8 * nominal.n + 10, seed=seed % 997, noise=NoiseModel())
    try:
        con = calibrate(nominal, noisy, "constrained")
    except CalibrationError as err:
        assert "explicit" in str(err)
        return
    exp = calibrate(nominal, noisy, "explicit", options=ExplicitOptions(compile=False))
    assert con.converged and exp.converged
    assert exp.cost_final == pytest.approx(con.cost_final, rel=1e-9)
    assert max(con.relation_angle_rad, con.relation_distance_mm) < 1e-9
