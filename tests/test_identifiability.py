"""Identifiability: Jacobian against finite differences, ranks against theory, kernels,
constrained counts, degenerate data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from casadical.analysis import identifiability as idf
from casadical.coordinates.constrained import constrained_jacobian
from casadical.coordinates.jacobian import cumulative_adjoints, joint_error_basis, weighted
from casadical.data.measurements import NoiseModel, sample_configurations, simulate
from casadical.io import save_measurements
from casadical.kinematics.lie import (
    adjoint_from_transform,
    invert_transform,
    transform_from_twist,
    twist_from_transform,
)
from casadical.kinematics.model import product_of_exponentials
from casadical.unknowns import Unknowns
from tests.conftest import PROBLEMS, load_problem, random_robot, run_cli

NOISE = NoiseModel()


def _perturbed(robot, p, params):
    """Apply a parameter vector to a robot exactly (Adjoint updates, tool on the left)."""
    tw = robot.twists.copy()
    tool = robot.tool.copy()
    C = robot.transmission.copy()
    q_off = np.zeros(robot.n)
    for k, par in enumerate(params):
        if par.kind in ("adjoint", "kernel"):
            B, _ = joint_error_basis(robot.joints[par.joint])
            j = k - 6 * par.joint
            tw[par.joint] = adjoint_from_transform(transform_from_twist(B[:, j] * p[k])) @ tw[par.joint]
        elif par.kind == "tool":
            e = np.zeros(6)
            e[k - 6 * robot.n] = p[k]
            tool = transform_from_twist(e) @ tool
        elif par.kind == "ratio":
            C[par.joint, par.joint] += p[k]
        elif par.kind == "offset":
            q_off[par.joint] += p[k]
    return robot.with_twists(tw).replace(tool=tool, transmission=C), q_off


@pytest.mark.parametrize("name", ["robot6_strict", "scara_strict"])
def test_jacobian_matches_finite_differences(name: str) -> None:
    r = load_problem(name)
    m = sample_configurations(r, 5, np.random.default_rng(1))
    A, params = idf.calibration_jacobian(r, m, Unknowns(offsets=True, ratios=True))
    g0 = r.forward_kinematics(m)
    h = 1e-6
    for k in range(A.shape[1]):
        p = np.zeros(A.shape[1])
        cols = []
        for sgn in (1, -1):
            p[k] = sgn * h
            rp, off = _perturbed(r, p, params)
            g = product_of_exponentials(rp.twists, rp.joint_values(m) + off, rp.tool)
            cols.append(twist_from_transform(g @ invert_transform(g0)))
        fd = ((cols[0] - cols[1]) / (2 * h)).reshape(-1)
        assert np.allclose(fd, A[:, k], atol=1e-6 * max(1.0, np.abs(A[:, k]).max())), params[k].name


def _rank(robot, motor, **kw):
    A, params = idf.calibration_jacobian(robot, motor, Unknowns(**kw))
    return idf.rank_report(weighted(A, robot.forward_kinematics(motor), NOISE), params, motor.shape[0])


PAPER_RANKS = [  # the counts the README lists
    ("robot6", {}, 30),
    ("robot6", {"offsets": True}, 30),
    ("robot6", {"ratios": True}, 36),
    ("scara", {}, 20),
    ("scara", {"ratios": True, "couplings": True}, 25),
]


@pytest.mark.parametrize("model", ["nominal", "strict", "relax"])
@pytest.mark.parametrize(("robot", "kw", "rank"), PAPER_RANKS)
@pytest.mark.parametrize("strategy", ["random", "eq16"])
def test_paper_ranks(model: str, robot: str, kw: dict, rank: int, strategy: str) -> None:
    r = load_problem(f"{robot}_{model}")
    m = sample_configurations(r, 100, np.random.default_rng(0)) if strategy == "random" else idf.eq16_configurations(r)
    rep = _rank(r, m, **kw)
    assert rep.rank == rank == idf.expected_rank(r, Unknowns(**kw).replace(offsets=False))
    assert rep.singular_values[rank - 1] > 1e-4 * rep.singular_values[0]  # a clear gap, not a tolerance call


def test_kernel_is_the_sum_of_joint_kernels_and_offsets_depend_on_adjoints() -> None:
    r = load_problem("robot6_strict")
    m = sample_configurations(r, 100, np.random.default_rng(2))
    A, params = idf.calibration_jacobian(r, m)
    rep = _rank(r, m)
    assert rep.kernel_dim == 12  # 2r + 4t
    assert np.abs(A @ rep.kernel).max() < 1e-8 * np.abs(A).max()
    kernel_cols = [k for k, p in enumerate(params) if p.kind == "kernel"]
    assert len(kernel_cols) == 12 and np.abs(A[:, kernel_cols]).max() < 1e-9 * np.abs(A).max()
    rep = _rank(r, m, offsets=True)
    for i in range(6):
        assert f"offset{i + 1}" in rep.unidentifiable
        assert rep.combinations[f"offset{i + 1}"]  # a combination of identifiable columns


def test_eq7_holds_to_machine_precision() -> None:
    """l_i = (Q_i + ... + Q_n + Q_Gamma) xi_i (eq. 7), in raw Adjoint components."""
    r = load_problem("robot6_relax")
    m = sample_configurations(r, 20, np.random.default_rng(3))
    P, _ = cumulative_adjoints(r, m)
    for i in range(r.n):
        lhs = P[i] @ r.twists[i]
        rhs = sum((P[k] - P[k + 1]) @ r.twists[i] for k in range(i, r.n)) + P[r.n] @ r.twists[i]
        assert np.abs(lhs - rhs).max() < 1e-9


@pytest.mark.parametrize(
    ("name", "kw", "count"),
    [
        ("robot6_nominal", {}, 21),
        ("robot6_strict", {}, 21),
        ("scara_nominal", {"ratios": True, "couplings": True}, 19),
        ("scara_strict", {"ratios": True, "couplings": True}, 19),
    ],
)
@pytest.mark.parametrize("strategy", ["random", "eq16"])
def test_constrained_counts(name: str, kw: dict, count: int, strategy: str) -> None:
    r = load_problem(name)
    m = sample_configurations(r, 100, np.random.default_rng(4)) if strategy == "random" else idf.eq16_configurations(r)
    cj = constrained_jacobian(r, m, Unknowns(**kw))
    assert cj.dimension == count and cj.constraint_rank == cj.constraint_rows  # LICQ
    rep = idf.rank_report(
        weighted(cj.A, r.forward_kinematics(m), NOISE),
        [idf.Parameter(str(k), "adjoint") for k in range(cj.A.shape[1])],
        m.shape[0],
    )
    assert rep.rank == count


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), ratios=st.booleans(), coupling=st.booleans())
def test_random_robots_have_rank_4r_2t_6(seed: int, ratios: bool, coupling: bool) -> None:
    """4r + 2t + 6, plus one per ratio and one per transmission coupling (pitch).

    A coupling of a prismatic joint with another prismatic joint's motor, with no
    rotational joint between them, is left out: it moves the tool along a fixed direction
    in proportion to the other motor, which that joint's own ratio and direction errors
    already span (seed 6412 drew one: rank 22 of 23, with the code before and after the
    move of the Jacobian)."""
    rng = np.random.default_rng(seed)
    r = random_robot(rng)
    if coupling and r.n > 1:  # a coupling term like eq. 46's h r4: joint i moves with motor j
        C = r.transmission.copy()
        i, j = rng.choice(r.n, size=2, replace=False)
        lo, hi = sorted((int(i), int(j)))
        assume(any(r.joints[k].rotational for k in range(lo, hi + 1)))
        C[i, j] = rng.uniform(0.1, 2.0)
        r = r.replace(transmission=C)
    m = sample_configurations(r, 60, rng)
    rep = _rank(r, m, ratios=ratios, couplings=coupling)
    rr = sum(j.rotational for j in r.joints)
    assert rep.rank == 4 * rr + 2 * (r.n - rr) + 6 + (r.n if ratios else 0) + len(r.couplings)
    assert rep.rank == idf.expected_rank(r, Unknowns(ratios=ratios, couplings=coupling))


def test_still_joint_is_named(tmp_path: Path) -> None:
    r = load_problem("robot6_strict")
    m = sample_configurations(r, 50, np.random.default_rng(5))
    m[:, 2] = 0.0
    path = tmp_path / "still.csv"
    save_measurements(simulate(r, m), path)
    out = run_cli("identify", str(PROBLEMS / "robot6_strict.toml"), "--data", str(path), "--json")
    rep = json.loads(out.stdout)
    assert any("joint 3 never moves" in n for n in rep["notes"])
    assert rep["rank"] < rep["expected"]
    assert {"J3.rot_n1", "J3.rot_n2", "J3.trans_n1", "J3.trans_n2"} <= set(rep["unidentifiable"])


def test_observability_indices_on_a_known_spectrum() -> None:
    ind = idf.observability_indices(np.array([4.0, 2.0, 1.0]), 4)
    assert ind["O1"] == pytest.approx(2.0 / 2.0) and ind["O2"] == 4.0
    assert ind["O3"] == 1.0 and ind["O4"] == 0.25 and ind["log_det"] == pytest.approx(2 * np.log(8.0))


def test_too_few_and_identical_poses_are_named() -> None:
    r = load_problem("robot6_strict")
    m = sample_configurations(r, 3, np.random.default_rng(6))
    A, _ = idf.calibration_jacobian(r, m)
    notes = idf.degenerate_data_notes(r, m, A.shape[1])
    assert any("too few poses: 3 poses give 18 equations for 42 parameters" in n for n in notes)
    same = np.repeat(m[:1], 20, axis=0)
    notes = idf.degenerate_data_notes(r, same, A.shape[1])
    assert "all poses are the same configuration" in notes
    assert sum("never moves" in n for n in notes) == 6
    rep = _rank(r, same)
    assert rep.rank == 6 and len(rep.unidentifiable) == 30 - 6  # one pose pins 6 directions only


@pytest.mark.parametrize(("name", "free", "constrained"), [("ur5_nominal", 30, 23), ("panda_nominal", 34, 25)])
@pytest.mark.parametrize("strategy", ["random", "eq16"])
def test_arm_ranks(name: str, free: int, constrained: int, strategy: str) -> None:
    r = load_problem(name)
    m = sample_configurations(r, 100, np.random.default_rng(7)) if strategy == "random" else idf.eq16_configurations(r)
    assert _rank(r, m).rank == free == idf.expected_rank(r)
    cj = constrained_jacobian(r, m)
    rep = idf.rank_report(
        weighted(cj.A, r.forward_kinematics(m), NOISE),
        [idf.Parameter(str(k), "adjoint") for k in range(cj.A.shape[1])],
        m.shape[0],
    )
    assert rep.rank == cj.dimension == constrained
