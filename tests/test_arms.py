"""Arms beyond the paper's two robots: the KUKA iiwa, whose concurrent groups share axes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations
from casadical.analysis.identifiability import expected_rank
from casadical.calibration import calibrate
from casadical.coordinates.constrained import constrained_jacobian
from casadical.coordinates.modelset import joint_maps
from casadical.data.metrics import pose_errors
from casadical.kinematics.relations import relation_errors, relation_rows
from tests.conftest import PROBLEMS, load_problem, measured, run_cli


def _independent_count(robot) -> int:
    """Free count minus the rank of every relation's residual rows, differentiated by
    central differences and mapped to the Adjoint-error coordinates: an independent
    computation of the constrained count (no constraint set involved)."""
    maps = joint_maps(robot)[0]
    cols = np.cumsum([0] + [m.shape[1] for m in maps])
    rows = []
    tw0 = robot.twists
    for rel in robot.relations:
        h = relation_rows(robot, rel)
        G = np.zeros((h(tw0).size, cols[-1]))
        for j in range(robot.n):
            Gj = np.zeros((G.shape[0], 6))
            for a in range(6):
                tp, tm = tw0.copy(), tw0.copy()
                tp[j, a] += 1e-5
                tm[j, a] -= 1e-5
                Gj[:, a] = (h(tp) - h(tm)) / 2e-5
            G[:, cols[j] : cols[j + 1]] = Gj @ maps[j]
        rows.append(G)
    G = np.vstack(rows)
    norms = np.linalg.norm(G, axis=1)
    G = G[norms > 1e-8 * norms.max()]  # rows with no first-order effect hold only differencing noise
    s = np.linalg.svd(G / np.linalg.norm(G, axis=1, keepdims=True), compute_uv=False)
    return expected_rank(robot) - int(np.sum(s > 1e-6 * s[0]))  # the gap: 0.5 against 1e-9


def test_iiwa_shoulder_elbow_and_wrist_share_axes_and_count_19() -> None:
    nom = load_problem("iiwa14_nominal")
    groups = ["concurrent(1, 2, 3)", "concurrent(3, 4, 5)", "concurrent(5, 6, 7)"]
    assert [r.label() for r in nom.relations][:3] == groups
    assert expected_rank(nom) == 34
    motor = sample_configurations(nom, 100, np.random.default_rng(0))
    cj = constrained_jacobian(nom, motor)
    assert cj.dimension == 19 and cj.constraint_rank == cj.constraint_rows  # LICQ
    assert _independent_count(nom) == 19  # 34 free minus 15 independent relation rows
    out = run_cli("identify", PROBLEMS / "iiwa14_nominal.toml", "--constrained", "--json")
    assert json.loads(out.stdout)["rank"] == 19, out.stderr


def test_iiwa_is_recovered_by_the_explicit_method() -> None:
    nom, act = load_problem("iiwa14_nominal"), load_problem("iiwa14_actual")
    assert act.relations == nom.relations
    assert all(e.angle_rad < 1e-12 and e.distance_mm < 1e-9 for e in relation_errors(act))
    verify = sample_configurations(act, 300, np.random.default_rng(1))
    assert pose_errors(act, nom, verify).max() > 10.0  # a real calibration problem
    res = calibrate(nom, measured(act, 100), "explicit")
    assert res.verdict == "ok" and pose_errors(act, res.robot, verify).max() < 1e-6
    assert res.relation_angle_rad < 1e-9 and res.relation_distance_mm < 1e-6
    noisy = calibrate(nom, measured(act, 100, seed=3, noise=NoiseModel()), "explicit")
    assert noisy.verdict == "ok" and noisy.relations_test.dof == 15


# the tolerances at which each file's geometry is read: exact models at the file's own,
# the relax models at their deliberate breakage (0.006 degree, 0.04 mm; SCARA 0.018 degree)
DETECTION = {
    **{f"{r}_{m}": (1e-6, 1e-4) for r in ("robot6", "scara") for m in ("nominal", "strict")},
    "robot6_relax": (2e-4, 0.1),
    "scara_relax": (5e-4, 0.1),
    **{f"{r}_{m}": (1e-6, 1e-4) for r in ("ur5", "panda", "iiwa14") for m in ("nominal", "actual")},
}


def _dimension(robot, relations) -> int:
    motor = sample_configurations(robot, 60, np.random.default_rng(0))
    return constrained_jacobian(robot.replace(relations=tuple(relations)), motor).dimension


@pytest.mark.parametrize("name", sorted(DETECTION))
def test_relations_found_from_the_geometry(name) -> None:
    """Every declared relation is found (or implied); the set is independent; the actual
    models give exactly the declared constrained rank. Idealised nominal tables keep more
    than their files declare (the 6-DoF's axes 1 and 4 always meet, say): there the
    found set can only constrain more."""
    from casadical.analysis.detection import detect_relations
    from casadical.coordinates.modelset import independent_relations
    from casadical.kinematics.constraints import project_onto_relations

    robot = load_problem(name)
    kept, implied = detect_relations(robot, *DETECTION[name])
    labels = {r.label() for r in kept + implied}
    exact = project_onto_relations(robot.replace(relations=tuple(kept)))
    assert independent_relations(exact, kept)[1] == []  # none implied by the others
    declared = _dimension(project_onto_relations(robot), robot.relations)
    found = _dimension(exact, kept)
    both = _dimension(exact, tuple(kept) + robot.relations)
    assert both == found  # the declared relations add nothing: all found or implied
    if name.endswith("nominal") and name != "iiwa14_nominal" and not name.startswith("scara"):
        assert found <= declared
    else:
        assert found == declared, (sorted(labels), found, declared)
