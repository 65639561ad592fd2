"""The compiled kernels against the numpy reference: the same residuals and calibration
Jacobians to 1e-9 (relative to the largest entry) on every robot in problems/, in the free
and the constrained basis, with ratios, couplings, a screw's pitch, offsets, targets,
positions only, weights and a far measurement frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, simulate
from casadical.calibration import calibrate
from casadical.coordinates import kernels
from casadical.coordinates.compiled import compiled
from casadical.coordinates.jacobian import free_basis, numpy_weighted_jacobian, weighted_jacobian
from casadical.coordinates.kernels import Layout, kernel_for
from casadical.kinematics.compliance import Compliance, Term
from casadical.methods.constrained import constrained_basis
from casadical.problem import Problem
from casadical.unknowns import TOOL_NAMES, Unknowns
from tests.conftest import PROBLEMS, load_problem, measured
from tests.instruments import point

FILES = sorted(p.stem for p in PROBLEMS.glob("*.toml"))


@pytest.fixture(autouse=True)
def _built_now(monkeypatch):
    """Build each structure's kernel at once (in the foreground), not after a few asks."""

    def now(robot, rows=0):
        layout = Layout.of(robot)
        if layout not in kernels._KERNELS or not isinstance(kernels._KERNELS[layout], kernels.Kernel):
            kernels._KERNELS[layout] = kernels.Kernel(layout, compiled([kernels.kernel_function(layout)])[0])
        return kernels._KERNELS[layout]

    monkeypatch.setattr("casadical.coordinates.jacobian.kernel_for", now)


def _agree(robot, problem, basis) -> float:
    r0, J0 = numpy_weighted_jacobian(robot, problem, basis)
    r1, J1 = weighted_jacobian(robot, problem, basis)
    assert r0.shape == r1.shape and J0.shape == J1.shape
    scale = max(1.0, float(np.abs(J0).max()))
    return max(float(np.abs(r1 - r0).max()), float(np.abs(J1 - J0).max()) / scale)


@pytest.mark.parametrize("name", FILES)
def test_the_compiled_jacobian_is_the_numpy_one(name):
    robot = load_problem(name)
    rng = np.random.default_rng(3)
    data = simulate(robot, sample_configurations(robot, 40, rng), NoiseModel(), rng)
    flags = {"ratios": True, "couplings": bool(robot.couplings), "screw_pitch": "screw" in robot.types}
    problem = Problem(nominal=robot, data=data, unknowns=Unknowns(**flags))
    assert _agree(robot, problem, free_basis(robot, problem, offsets=(0, 2))) < 1e-9
    weighted = problem.replace(weights=rng.uniform(0.1, 1.0, data.n_poses))
    assert _agree(robot, weighted, free_basis(robot, weighted)) < 1e-9
    position_only = problem.replace(data=dataclasses.replace(data, has_orientation=np.arange(40) % 3 == 0))
    assert _agree(robot, position_only, free_basis(robot, position_only)) < 1e-9
    if robot.relations and name.startswith(("robot6", "scara", "ur5")) and "relax" not in name:
        assert _agree(robot, problem, constrained_basis(robot, problem)) < 1e-9


def test_a_compliance_with_payloads_agrees():
    """The deflection comes in as joint values, its coefficients' columns per pose."""
    robot = load_problem("heavy6_actual")
    c = robot.compliance
    robot = robot.replace(compliance=Compliance((*c.terms, Term(2, "payload")), np.r_[c.coefficients, 2e-5]))
    rng = np.random.default_rng(6)
    data = simulate(robot, sample_configurations(robot, 30, rng), NoiseModel(), rng, payload=rng.uniform(0, 150, 30))
    problem = Problem(nominal=robot, data=data, unknowns=Unknowns(compliance=True))
    assert _agree(robot, problem, free_basis(robot, problem)) < 1e-9
    assert _agree(robot, problem, constrained_basis(robot, problem)) < 1e-9


def test_targets_and_a_far_base_agree():
    robot = load_problem("robot6_strict")
    frame = np.eye(4)
    frame[:3, 3] = [3000.0, -1500.0, 500.0]
    targets = (point("A", [80.0, 0, 30]), dataclasses.replace(point("B", [-40.0, 70, 50]), frame=True))
    actual = robot.replace(targets=targets, base=frame)
    rng = np.random.default_rng(5)
    data = simulate(actual, sample_configurations(actual, 30, rng), NoiseModel(), rng, targets=("A", "B"))
    model = actual.replace(base=np.eye(4))
    problem = Problem(nominal=model, data=data.with_frame(np.linalg.inv(frame)), unknowns=Unknowns(hold=TOOL_NAMES))
    assert _agree(model, problem, free_basis(model, problem)) < 1e-9


def test_a_structure_is_compiled_only_once_it_is_asked_for_again(monkeypatch, tmp_path):
    """A one-off calibration answers in numpy and starts no compiler; the kernel is built
    from the third calibration of a structure, or for a problem of many rows; once in the
    cache, a new process uses it from its first call."""
    monkeypatch.undo()
    monkeypatch.setenv("CASADICAL_CACHE", str(tmp_path))
    monkeypatch.setattr(kernels, "_KERNELS", {})
    monkeypatch.setattr(kernels, "_ASKED", {})
    started = []

    def building(fns, **kw):
        started.append(kw["what"])
        return None, tmp_path / "never.so"

    monkeypatch.setattr("casadical.coordinates.compiled.compiled_or_building", building)
    robot = load_problem("robot6_nominal")
    calibrate(robot, measured(load_problem("robot6_strict"), 20), "free")
    assert not started and kernels._ASKED == {Layout.of(robot): 1}
    kernels.wanted(robot)
    assert kernel_for(robot) is None and kernel_for(robot) is None and not started
    kernels.wanted(robot)
    assert kernel_for(robot) is None and started == ["the calibration kernel"]
    assert kernel_for(robot) is None and len(started) == 1  # building: not started again
    scara = load_problem("scara_nominal")
    assert kernel_for(scara, 1999) is None and len(started) == 1
    assert kernel_for(scara, 2000) is None and len(started) == 2
    # built into the cache (by a study, say): a fresh process finds it at its first call
    assert kernels.ensure(scara) is not None
    monkeypatch.setattr(kernels, "_KERNELS", {})
    monkeypatch.setattr(kernels, "_ASKED", {})
    assert isinstance(kernel_for(scara), kernels.Kernel) and len(started) == 2


def test_anisotropic_noise_reaches_the_compiled_kernel():
    """Per-axis position and orientation noise along turned axes: the compiled residuals
    and Jacobian are the numpy ones."""
    robot = load_problem("robot6_strict")
    axes = tuple(np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0].reshape(-1))
    noise = NoiseModel(position_axes_mm=(0.01, 0.02, 0.05), orientation_axes_rad=(1e-4, 3e-4, 2e-3), axes=axes)
    rng = np.random.default_rng(4)
    data = simulate(robot, sample_configurations(robot, 40, rng), noise, rng)
    problem = Problem(nominal=robot, data=data, noise=noise)
    assert _agree(robot, problem, free_basis(robot, problem)) < 1e-9


@pytest.mark.parametrize("numpy_path", [False, True])
def test_the_blocked_normal_equations_and_factor_are_the_full_jacobians(monkeypatch, numpy_path):
    """Over several blocks of poses (the block size lowered to 7), the normal equations the
    solver sums, the triangular factor the gate and the tests take and ``J^T v`` equal the
    full Jacobian's, on the compiled kernels and on the numpy ones, with a robust loss'
    weights and a held column."""
    import casadical.analysis.fitstats as fitstats
    import casadical.coordinates.jacobian as jac
    from casadical.analysis.fitstats import triangular

    monkeypatch.setattr(jac, "CHUNK_POSES", 7)
    monkeypatch.setattr(fitstats, "CHUNK_POSES", 7)
    monkeypatch.setattr(kernels, "CHUNK", 7)
    if numpy_path:
        monkeypatch.setenv("CASADICAL_NUMPY_KERNELS", "1")
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    rng = np.random.default_rng(3)
    data = simulate(act, sample_configurations(act, 40, rng), NoiseModel(), rng)
    weights = rng.uniform(0.2, 1.0, data.n_poses)
    problem = Problem(nominal=nom, data=data, weights=weights)
    basis = free_basis(nom, problem)
    r, J = jac.weighted_jacobian(nom, problem, basis)
    r2, A, g = jac.weighted_normal_equations(nom, problem, basis)
    r3, R, qtr = jac.weighted_triangular(nom, problem, basis)
    assert np.array_equal(r, r2) and np.array_equal(r, r3)
    scale = np.abs(J.T @ J).max()
    assert np.abs(A - J.T @ J).max() < 1e-12 * scale and np.abs(g - J.T @ r).max() < 1e-12 * np.abs(J.T @ r).max()
    assert np.abs(R.T @ R - J.T @ J).max() < 1e-10 * scale
    assert np.abs(R.T @ qtr - J.T @ r).max() < 1e-10 * np.abs(J.T @ r).max()
    R2, q2 = triangular(J, r)  # the tests' factor of a held Jacobian, block by block
    assert np.abs(R2.T @ R2 - J.T @ J).max() < 1e-10 * scale
    assert np.abs(R2.T @ q2 - J.T @ r).max() < 1e-10 * np.abs(J.T @ r).max()
    v = rng.normal(size=r.size)
    assert np.allclose(jac.weighted_jacobian_transpose(nom, problem, basis, v), J.T @ v, rtol=1e-12, atol=1e-9)


def test_the_same_inputs_give_the_last_block_and_any_change_makes_it_again():
    """The block the compiled kernels made last is handed out again for the same inputs
    (the tests of a fit at the solver's last model) and made again when anything the
    kernel reads differs: a step of the model, another basis, data edited in place."""
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    rng = np.random.default_rng(4)
    data = simulate(act, sample_configurations(act, 30, rng), NoiseModel(), rng)
    problem = Problem(nominal=nom, data=data)
    basis = free_basis(nom, problem)
    r1, J1 = weighted_jacobian(nom, problem, basis)
    r2, J2 = weighted_jacobian(nom, problem, free_basis(nom, problem))  # an equal basis: handed out again
    assert np.array_equal(r1, r2) and np.array_equal(J1, J2)
    ref_r, ref_J = numpy_weighted_jacobian(nom, problem, basis)
    assert np.abs(J2 - ref_J).max() < 1e-9 * np.abs(ref_J).max()
    # another pivot, another chart: made again
    moved = dataclasses.replace(basis, pivot=basis.pivot + 10.0)
    _, J3 = weighted_jacobian(nom, problem, moved)
    assert np.abs(J3 - numpy_weighted_jacobian(nom, problem, moved)[1]).max() < 1e-9 * np.abs(ref_J).max()
    assert not np.allclose(J3, J1)
    weighted_jacobian(nom, problem, basis)
    # the data edited in place after a block was made (a problem packs its rows once: a new
    # problem of the same data object): not the old block
    data.position[3] += 1.0
    fresh = Problem(nominal=nom, data=data)
    r4, _ = weighted_jacobian(nom, fresh, basis)
    assert not np.array_equal(r4, r1)
    assert np.abs(r4 - numpy_weighted_jacobian(nom, fresh, basis)[0]).max() < 1e-9 * np.abs(ref_r).max()
    # a step of the model: made again
    from casadical.coordinates.jacobian import apply_step

    stepped = apply_step(nom, basis, 1e-3 * np.ones(basis.k))
    r5, _ = weighted_jacobian(stepped, fresh, basis)
    assert np.abs(r5 - numpy_weighted_jacobian(stepped, fresh, basis)[0]).max() < 1e-9 * np.abs(ref_r).max()
    assert not np.allclose(r5, r4)


def test_another_basis_at_the_same_model_reads_the_same_kernel_call(monkeypatch):
    """The gate's free basis and the free method's first (pivots moved to the tool point)
    at the start model: one kernel call, each basis' own Jacobian (the numpy reference's);
    a free calibration of a fresh problem then calls the kernel once a model it evaluates:
    the gate's model is the solver's first, the tests' its last."""
    import casadical.coordinates.jacobian as jac
    from casadical.coordinates.jacobian import tip_pivots

    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    data = measured(act, 30, seed=6)
    problem = Problem(nominal=nom, data=data)
    calls = []
    real = kernels.Kernel.chunks

    def counted(self, *a):
        calls.append(1)
        yield from real(self, *a)

    monkeypatch.setattr(kernels.Kernel, "chunks", counted)
    jac.forget_last_block()
    gate_basis = free_basis(nom, problem)
    moved = free_basis(nom, problem)
    moved.pivot[:] = tip_pivots(nom, moved.pivot) + np.array([0.0, 0.0, 40.0])  # another chart
    _, J1 = weighted_jacobian(nom, problem, gate_basis)
    _, J2 = weighted_jacobian(nom, problem, moved)
    assert len(calls) == 1
    for b, J in ((gate_basis, J1), (moved, J2)):
        ref = numpy_weighted_jacobian(nom, problem, b)[1]
        assert np.abs(J - ref).max() < 1e-9 * np.abs(ref).max()
    assert np.abs(J1 - J2).max() > 1e-3 * np.abs(J1).max()  # the other chart's columns, not the first's
    calibrate(nom, data, "free")  # the spread poses' reference, made once per process
    calls.clear()
    res = calibrate(nom, data, "free")
    assert res.verdict == "ok" and len(calls) == res.iterations + 1


def test_a_calibration_does_not_hold_the_last_block_beyond_the_call():
    """The block the solver's last step made serves the tests of that fit, then is
    dropped: up to a block of poses' Jacobian is not held between calls."""
    import casadical.coordinates.jacobian as jac

    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    data = measured(act, 40, seed=5)
    weighted_jacobian(nom, Problem(nominal=nom, data=data), free_basis(nom, Problem(nominal=nom, data=data)))
    assert jac._LAST.block is not None
    res = calibrate(nom, data, "free")
    assert res.verdict == "ok" and jac._LAST.block is None and jac._LAST.inputs is None


@pytest.mark.parametrize("name", ["robot6_strict", "scara_strict", "ur5_actual"])
def test_the_tool_origin_rows_are_the_adjoints_twist_moved_to_the_origin(name):
    """The precision's rows (the tool origin's displacement and the frame's rotation per
    unit step) from the cumulative transforms alone equal the spatial twist of the
    cumulative Adjoints moved to the tool origin, ``(v + w x o, w)``, to rounding: a
    revolute arm, a SCARA's prismatic joint, and (through the Adjoints) a basis with ratio
    columns; the tool poses are the forward kinematics'."""
    from casadical.coordinates.jacobian import cumulative_adjoints, tool_origin_jacobian, twist_jacobian
    from casadical.kinematics.lie import so3_hat

    robot = load_problem(name)
    rng = np.random.default_rng(9)
    motor = sample_configurations(robot, 60, rng)
    data = simulate(robot, motor, NoiseModel(), rng)
    for unknowns in (Unknowns(), Unknowns(ratios=True)):
        basis = free_basis(robot, Problem(nominal=robot, data=data, unknowns=unknowns))
        A, poses = tool_origin_jacobian(robot, motor, basis)
        P, g = cumulative_adjoints(robot, motor)
        J = twist_jacobian(robot, motor, P, basis)
        ref = np.concatenate([J[:, :3] - so3_hat(g[:, :3, 3]) @ J[:, 3:], J[:, 3:]], axis=1)
        assert np.abs(A - ref).max() < 1e-12 * np.abs(ref).max()
        assert np.abs(poses - robot.forward_kinematics(motor)).max() < 1e-9
