"""The paper's robots in problems/: relations, projection, numpy against CasADi."""

from __future__ import annotations

import tomllib

import casadi as ca
import numpy as np
import pytest

from casadical.kinematics.constraints import project_onto_relations
from casadical.kinematics.relations import joint_errors, relation_errors
from casadical.kinematics.symbolic import forward_kinematics_function
from tests.conftest import PAPER_FILES, PROBLEMS, load_problem


@pytest.mark.parametrize("name", ["robot6_strict", "scara_strict", "robot6_nominal", "scara_nominal"])
def test_strict_and_nominal_files_keep_their_relations(name: str) -> None:
    r = load_problem(name)
    assert r.relations
    for e in relation_errors(r):
        assert e.angle_rad < 1e-9 and e.distance_mm < 1e-9, e
    for j in joint_errors(r):
        assert j.norm_error < 1e-9 and j.pitch_error_mm < 1e-9


@pytest.mark.parametrize("name", ["robot6_relax", "scara_relax"])
def test_relax_files_visibly_break_them(name: str) -> None:
    r = load_problem(name)
    assert any(e.broken(r.relation_tolerance) for e in relation_errors(r))


@pytest.mark.parametrize("name", ["robot6_strict", "scara_strict"])
def test_projection_of_printed_column_reproduces_the_file(name: str) -> None:
    r = load_problem(name)
    doc = tomllib.loads((PROBLEMS / f"{name}.toml").read_text())
    printed = np.array(doc["source"]["printed_twists"])
    if name.startswith("scara"):  # the file holds joint 4 decomposed (eq. 46)
        w = printed[3, 3:] / np.linalg.norm(printed[3, 3:])
        printed[3, :3] -= (printed[3, :3] @ w) * w
    start = r.with_twists(printed)
    p = project_onto_relations(start, target=printed)
    assert np.abs(p.twists - r.twists).max() < 1e-9
    # the change is small (the README quotes these bounds)
    assert np.abs(r.twists[:, 3:] - printed[:, 3:]).max() < 1e-4
    if name == "robot6_strict":
        assert np.abs(r.twists[:, :3] - printed[:, :3]).max() < 0.0202
        assert np.abs(r.twists[:, 3:] - printed[:, 3:]).max() < 6.9e-5


def test_projection_is_idempotent_on_exact_models() -> None:
    r = load_problem("robot6_strict")
    assert np.abs(project_onto_relations(r).twists - r.twists).max() < 1e-10


@pytest.mark.parametrize("name", PAPER_FILES)
def test_numpy_and_casadi_forward_kinematics_agree(name: str) -> None:
    r = load_problem(name)
    f = forward_kinematics_function(r.n).map(1000)
    rng = np.random.default_rng(0)
    q = rng.uniform(r.ranges[:, 0], r.ranges[:, 1], size=(1000, r.n))
    motor = q / r.ratios
    T = np.array(f(motor.T, ca.DM(r.twists.T), ca.DM(r.tool), ca.DM(r.transmission)))
    T = T.reshape(4, 1000, 4).transpose(1, 0, 2)  # map stacks the 4x4 results side by side
    ref = r.forward_kinematics(motor)
    assert np.abs(T[:, :3, 3] - ref[:, :3, 3]).max() < 1e-9
    assert np.abs(T[:, :3, :3] - ref[:, :3, :3]).max() < 1e-12
