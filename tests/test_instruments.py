"""Contacts with instruments beside the tracker (planes, spheres, fixed points), against
ground truth: simulated arms touching simulated instruments whose geometry the calibration
does not know. Noise-free recovery by every method that takes contacts, on two robots (one
whose nominal is hundreds of mm off); what a set of instruments cannot see (the robot's place,
a gauge held at the first axes; its size without a known length, refused); the Jacobian
against finite differences of the eliminated residual; the covariance and the fit test
against a Monte Carlo spread; a mixed file; bad input."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, simulate
from casadical.analysis.contacts import NO_LENGTH
from casadical.calibration import calibrate
from casadical.coordinates.jacobian import apply_step, free_basis, weighted_jacobian
from casadical.data.frames import rigid_fit
from casadical.data.instruments import Instrument, touching
from casadical.data.measurements import Measurements, simulate_contacts
from casadical.errors import CalibrationError
from casadical.io.measurements import save_measurements
from casadical.methods.lm import Options
from casadical.problem import Problem, weighted_residuals
from tests.conftest import load_problem, one_line_error, run_cli

PAIRS = {"ur5": ("ur5_nominal", "ur5_actual"), "robot6": ("robot6_nominal", "robot6_strict")}


def instruments_about(actual, kinds: str, noise: float = 0.01, rng=None):
    """Instruments placed about the middle of the arm's workspace: unknown planes facing z, x
    and y through its mean tool point, a datum sphere of known radius 25 mm (centre unknown)
    and a pivot point, each through a tool point the arm reaches."""
    p = actual.forward_kinematics(sample_configurations(actual, 400, np.random.default_rng(11)))[:, :3, 3]
    c = p.mean(axis=0)
    reached = p[np.argsort(np.linalg.norm(p - c, axis=1))[:10]]  # reachable points near the middle
    normals = iter([np.r_[0, 0, 1.0], np.r_[1.0, 0, 0], np.r_[0, 1.0, 0]])
    out = []
    for k, kind in enumerate(kinds.split(",")):
        if kind == "plane":
            n = next(normals)
            out.append((Instrument(f"plane{k}", "plane", noise), np.r_[n, n @ c]))
        elif kind == "sphere":
            out.append(
                (Instrument(f"sphere{k}", "sphere", noise, radius=25.0), np.r_[reached[k] + [0, 0, -25.0], 25.0])
            )
        else:
            out.append((Instrument(f"point{k}", "point", noise), reached[k]))
    return out


def contact_data(actual, placed, per: int = 40, rng=None, seed: int = 3) -> Measurements:
    """``per`` contact rows of each instrument (:func:`simulate_contacts`)."""
    return simulate_contacts(actual, placed, per, np.random.default_rng(seed), rng)


def aligned_error(actual, model, n: int = 500) -> float:
    """The largest tool-origin error over the ranges after the best rigid motion: the
    robot's place in the instruments' frame is a gauge the contacts do not fix."""
    q = sample_configurations(actual, n, np.random.default_rng(5))
    pa, pm = actual.forward_kinematics(q)[:, :3, 3], model.forward_kinematics(q)[:, :3, 3]
    T = rigid_fit(pm, pa)
    return float(np.linalg.norm(pm @ T[:3, :3].T + T[:3, 3] - pa, axis=1).max())


@pytest.mark.parametrize(
    ("robot", "method"),
    [("ur5", "free"), ("ur5", "constrained"), ("ur5", "projection"), ("robot6", "free")],
)
def test_noise_free_contacts_recover_the_robot(robot, method):
    """Three unknown planes, a sphere of known radius and a pivot, touched 40 times each:
    every method that takes contacts recovers the arm to 1e-6 mm over its ranges (up to the
    rigid motion the instruments' unknown geometry takes), with the gauge held at the first
    axes and the tool's orientation (no contact sees it) held at its start; the paper's
    robot from a nominal 264 mm off."""
    nom, act = (load_problem(x) for x in PAIRS[robot])
    data = contact_data(act, instruments_about(act, "plane,plane,plane,sphere,point"))
    res = calibrate(nom, data, method)
    assert res.verdict in ("ok", "imprecise"), res.message
    assert aligned_error(act, res.robot) < 1e-6
    assert {"tool.wx", "tool.wy", "tool.wz", "J1.rot_n1", "J1.rot_n2", "J1.trans_n1", "J1.trans_n2"} <= set(
        res.unobserved
    )
    said = "; ".join(res.notes)
    assert "contacts: plane0 (plane, 40 rows" in said and "radius 25 mm given" in said


@pytest.mark.parametrize("kinds", ["plane,plane,plane", "point", "plane"])
def test_contacts_without_a_length_are_refused_by_name(kinds):
    """Unknown planes and pivots map onto themselves under a scaling of the robot: no data of
    theirs fix its size, which is no gauge (a model of the wrong size is wrong everywhere: the
    three planes' exact fit was 960 mm off before this refusal): unidentifiable, with the
    fix named."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    res = calibrate(nom, contact_data(act, instruments_about(act, kinds)), "free")
    assert res.verdict == "unidentifiable", res.message
    assert NO_LENGTH in res.message
    assert res.robot is not None and aligned_error(act, res.robot) == pytest.approx(aligned_error(act, nom))


def test_known_planes_state_a_length_only_two_parallel_ones_apart():
    """A known plane (a fixture measured once in the robot's frame) keeps a scaling about a
    point on it: still no length, refused; two parallel known planes 100 mm apart state one,
    and the arm is recovered."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    placed = instruments_about(act, "plane,plane,plane")
    inst, geo = placed[0]
    placed[0] = (dataclasses.replace(inst, geometry=tuple(geo)), geo)
    res = calibrate(nom, contact_data(act, placed), "free")
    assert res.verdict == "unidentifiable" and NO_LENGTH in res.message, res.message
    top = np.r_[geo[:3], geo[3] + 100.0]
    placed.append((Instrument("top", "plane", 0.01, geometry=tuple(top)), top))
    # the length through a 100 mm lever: a long valley the solver takes 116 iterations along
    # (the crawl of issue 36), beyond the default 100
    res = calibrate(nom, contact_data(act, placed), "free", options=Options(max_iterations=300))
    assert res.verdict in ("ok", "imprecise"), res.message
    assert aligned_error(act, res.robot) < 1e-6


def test_a_contacts_fit_from_a_far_start_is_good_only_where_it_is_exact():
    """The paper's robot from its nominal 264 mm off, by the constrained method: a local
    minimum is possible from so far (measured: poor-fit, 61 times the noise); whatever the
    method reaches, a verdict of ok or imprecise only for the recovered arm."""
    nom, act = (load_problem(x) for x in PAIRS["robot6"])
    data = contact_data(act, instruments_about(act, "plane,plane,plane,sphere,point"))
    for method in ("constrained", "projection"):
        res = calibrate(nom, data, method)
        if res.verdict in ("ok", "imprecise"):
            assert aligned_error(act, res.robot) < 1e-6, (method, res.message)
        else:
            assert res.verdict in ("poor-fit", "not-converged"), res.message


def test_the_jacobian_is_the_eliminated_residuals_derivative_at_an_exact_fit():
    """At the true arm (every contact exact) the Jacobian with the instruments' geometry
    projected out is the derivative of the residuals with the geometry fitted at every model
    (variable projection), by central differences to 1e-6; away from it the gradient still is."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data = contact_data(act, instruments_about(act, "plane,plane,sphere,point"), per=15)
    for robot, tol in ((act, 1e-6), (nom, None)):
        problem = Problem(nominal=robot, data=data)
        B = free_basis(robot, problem)
        r, J = weighted_jacobian(robot, problem, B)
        h = 1e-6
        fd = np.column_stack(
            [
                (
                    weighted_residuals(apply_step(robot, B, h * e), data, problem.noise)[0].reshape(-1)
                    - weighted_residuals(apply_step(robot, B, -h * e), data, problem.noise)[0].reshape(-1)
                )
                / (2 * h)
                for e in np.eye(B.k)
            ]
        )
        if tol is not None:
            assert np.abs(J - fd).max() < tol * np.abs(fd).max()
        g, g_fd = J.T @ r, fd.T @ r
        assert np.abs(g - g_fd).max() < 1e-6 * max(np.abs(g_fd).max(), 1.0)


def test_the_covariance_and_the_fit_test_match_a_monte_carlo_spread():
    """60 noisy contact sets (0.01 mm) of the same configurations: the spread of the calibrated
    tool origin at test configurations against the covariance's prediction (within 20 %),
    and the mean chi-square per degree of freedom against 1 (within 3 %: the instruments'
    13 unknowns taken off the degrees of freedom, 5 % of them)."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    placed = instruments_about(act, "plane,plane,plane,sphere,point")
    clean = contact_data(act, placed)
    test_q = sample_configurations(act, 8, np.random.default_rng(21))
    points, predicted, ratios = [], None, []
    for k in range(60):
        rng = np.random.default_rng(100 + k)
        noisy = _with_noise(act, clean, placed, rng)
        res = calibrate(nom, noisy, "free")
        assert res.verdict in ("ok", "imprecise"), res.message
        ratios.append(res.fit.chi2 / res.fit.dof)
        points.append(res.robot.forward_kinematics(test_q)[:, :3, 3])
        if predicted is None:
            predicted = _predicted_variance(res, test_q)
    spread = np.var(np.array(points), axis=0, ddof=1).sum(axis=1)  # (8,) mm^2
    assert np.mean(spread) == pytest.approx(np.mean(predicted), rel=0.2)
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.03)


def _with_noise(actual, clean: Measurements, placed, rng) -> Measurements:
    """The clean rows' configurations moved by each instrument's noise along its residual."""
    motor = clean.motor.copy()
    for g, (inst, geo) in enumerate(placed):
        rows = np.flatnonzero(clean.instrument == g)
        motor[rows] = touching(actual, clean.motor[rows], inst, geo, rng=rng)
    return dataclasses.replace(clean, motor=motor)


def _predicted_variance(res, q: np.ndarray) -> np.ndarray:
    """Each test configuration's tool-origin variance (mm^2) from the result's covariance."""
    robot = res.robot.replace(base=np.eye(4))
    rows = simulate(robot, q)
    rows = dataclasses.replace(rows, has_orientation=np.zeros(len(q), bool))
    problem = Problem(nominal=robot, data=rows, noise=NoiseModel(1.0, 1.0), unknowns=res.unknowns)
    J = weighted_jacobian(robot, problem, free_basis(robot, problem))[1].reshape(len(q), 6, -1)[:, :3]
    return np.einsum("nak,kl,nal->n", J, res.covariance, J)


def test_a_file_mixing_tracker_positions_and_contacts_registers_on_the_positions():
    """Tracker positions in a frame metres away beside plane contacts: the frame registered on
    the positions, the instruments fitted beside, the arm recovered exactly (the tracker's
    positions fix the size and the place)."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    contacts = contact_data(act, instruments_about(act, "plane,plane"), per=30)
    tracker = simulate(act, sample_configurations(act, 30, np.random.default_rng(4)))
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T[:3, 3] = [3000.0, -1500.0, 200.0]
    tracker = dataclasses.replace(tracker.with_frame(T), has_orientation=np.zeros(30, bool))
    N = tracker.n_poses + contacts.n_poses
    mixed = Measurements(
        np.concatenate([tracker.motor, contacts.motor]),
        np.concatenate([tracker.position, contacts.position]),
        np.concatenate([tracker.rotation, contacts.rotation]),
        np.zeros(N, bool),
        instrument=np.r_[np.full(tracker.n_poses, -1), contacts.instrument],
        instruments=contacts.instruments,
    )
    res = calibrate(nom, mixed, "free", register=True)
    assert res.verdict in ("ok", "imprecise"), res.message
    assert any("registered the measurement frame" in x for x in res.notes)
    q = sample_configurations(act, 300, np.random.default_rng(8))
    err = np.linalg.norm(res.robot.forward_kinematics(q)[:, :3, 3] - (T @ act.forward_kinematics(q))[:, :3, 3], axis=1)
    assert err.max() < 1e-6


def test_bad_contacts_are_refused_in_one_line_before_any_work():
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    placed = instruments_about(act, "plane,sphere")
    data = contact_data(act, placed, per=20)
    one = dataclasses.replace(data, instrument=np.r_[0, np.ones(data.n_poses - 1, int)])
    with pytest.raises(CalibrationError, match="instrument 'plane0': 1 contact rows; an unknown plane needs at"):
        calibrate(nom, one, "free")
    q = data.motor.copy()
    q[:20] = q[0]  # the plane touched 20 times at one place
    with pytest.raises(CalibrationError, match="instrument 'plane0': the contacts lie on a line"):
        calibrate(nom, dataclasses.replace(data, motor=q), "free")
    bad = data.motor.copy()
    bad[3, 2] = np.nan
    with pytest.raises(CalibrationError, match="measurements.motor: contains NaN"):
        calibrate(nom, dataclasses.replace(data, motor=bad), "free")
    with pytest.raises(CalibrationError, match="measurements.instrument"):
        dataclasses.replace(data, instrument=np.full(data.n_poses, 5))
    with pytest.raises(CalibrationError, match="kind 'cylinder'"):
        Instrument("c", "cylinder")


INSTRUMENTS_TOML = """
# the touch probe's fixtures
[[instrument]]
name = "plane0"
kind = "plane"
noise_mm = 0.01

[[instrument]]
name = "plane1"
kind = "plane"

[[instrument]]
name = "plane2"
kind = "plane"

[[instrument]]
name = "sphere3"
kind = "sphere"
radius = 25.0

[[instrument]]
name = "point4"
kind = "point"
"""


def test_the_command_line_calibrates_a_contacts_file_with_its_instruments_file(tmp_path):
    """A touch probe's file as a user writes it (a comment line, joint columns and the
    instrument column only, 0.01 mm noise) and an instruments file: exit 0, the fit at the
    stated noise, the instruments' geometry said, the arm recovered to the noise's level."""
    from casadical.io import load_robot, save_measurements

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    placed = instruments_about(act, "plane,plane,plane,sphere,point")
    data = contact_data(act, placed, rng=np.random.default_rng(1))
    save_measurements(data, tmp_path / "probe.csv", orientation=False, comment="touch probe, session 1")
    lines = (tmp_path / "probe.csv").read_text().splitlines()
    assert lines[1].startswith("# joint unit: rad") and lines[2] == "# position unit: mm"
    assert lines[3] == "q1,q2,q3,q4,q5,q6,instrument"
    (tmp_path / "fixtures.toml").write_text(INSTRUMENTS_TOML)
    r = run_cli(
        "calibrate",
        "problems/ur5_nominal.toml",
        tmp_path / "probe.csv",
        "--instruments",
        tmp_path / "fixtures.toml",
        "--output",
        tmp_path / "ur5.toml",
    )
    assert r.returncode == 0, r.stderr
    assert "verdict ok" in r.stdout and "instruments at the calibrated model" in r.stdout
    assert "place the robot in the instruments' frame" in r.stdout
    assert aligned_error(act, load_robot(tmp_path / "ur5.toml")) < 0.1


@pytest.mark.parametrize(
    ("csv", "toml", "words"),
    [
        ("q1,q2,q3,q4,q5,q6,instrument\n0,0,0,0,0,0,wall\n", INSTRUMENTS_TOML, ("line 2, column instrument: 'wall'",)),
        (
            "q1,q2,q3,q4,q5,q6,x,y,z,instrument\n0,0,0,0,0,0,1,2,3,plane0\n",
            INSTRUMENTS_TOML,
            ("line 2, column x: a contact row (instrument 'plane0') has no measured pose",),
        ),
        ("q1,q2,q3,q4,q5,q6,instrument\n0,0,0,0,0,0,plane0\n", None, ("give their file (--instruments)",)),
        ("q1,q2,q3,q4,q5,q6,instrument\n0,0,0,0,0,0,\n", INSTRUMENTS_TOML, ("line 2, column instrument: empty",)),
        ("q1,q2,q3,q4,q5,q6,instrument\n0,0,nan,0,0,0,plane0\n", INSTRUMENTS_TOML, ("line 2, column q3", "not finite")),
        (
            "q1,q2,q3,q4,q5,q6,instrument\n0,0,0,0,0,0,plane0\n",
            '[[instrument]]\nname="plane0"\nkind="cone"\n',
            ("instrument 'plane0': kind 'cone'",),
        ),
        (
            "q1,q2,q3,q4,q5,q6,instrument\n0,0,0,0,0,0,plane0\n",
            '[[instrument]]\nname="plane0"\nkind="plane"\nnormal=[0,0,1]\n',
            ("a known plane needs both normal and offset",),
        ),
        (
            "q1,q2,q3,q4,q5,q6,instrument\n0,0,0,0,0,0,plane0\n",
            '[[instrument]]\nname="plane0"\nkind="plane"\nradius=3\n',
            ("a plane has no radius",),
        ),
        (
            "q1,q2,q3,q4,q5,q6,instrument\n0,0,0,0,0,0,plane0\n",
            '[[instrument]]\nname="plane0"\nkind="plane"\nsize=3\n',
            ("unknown key 'size'",),
        ),
        (
            "q1,q2,q3,q4,q5,q6,instrument\n" + "0,0,0,0,0,0,plane0\n" * 30,
            INSTRUMENTS_TOML,
            ("instrument 'plane0': the contacts lie on a line",),
        ),
    ],
)
def test_bad_contact_files_are_one_line_errors(tmp_path, csv, toml, words):
    (tmp_path / "m.csv").write_text(csv)
    args = ["calibrate", "problems/ur5_nominal.toml", tmp_path / "m.csv", "--output", tmp_path / "o.toml"]
    if toml is not None:
        (tmp_path / "i.toml").write_text(toml)
        args += ["--instruments", tmp_path / "i.toml"]
    r = run_cli(*args)
    one_line_error(r, *words)
    assert not (tmp_path / "o.toml").exists()


def test_a_mixed_file_round_trips():
    """Poses and contacts in one file: saved and read back to the same rows."""
    import tempfile
    from pathlib import Path

    from casadical.io import load_measurements, save_measurements

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    placed = instruments_about(act, "plane,point")
    contacts = contact_data(act, placed, per=5)
    poses = simulate(act, sample_configurations(act, 4, np.random.default_rng(2)))
    N = poses.n_poses + contacts.n_poses
    mixed = Measurements(
        np.concatenate([poses.motor, contacts.motor]),
        np.concatenate([poses.position, contacts.position]),
        np.concatenate([poses.rotation, contacts.rotation]),
        np.r_[np.ones(4, bool), np.zeros(contacts.n_poses, bool)],
        instrument=np.r_[np.full(4, -1), contacts.instrument],
        instruments=contacts.instruments,
    )
    with tempfile.TemporaryDirectory() as tmp:
        save_measurements(mixed, Path(tmp) / "m.csv")
        back = load_measurements(Path(tmp) / "m.csv", 6, instruments=contacts.instruments)
    assert back.n_poses == N and np.array_equal(back.instrument, mixed.instrument)
    assert np.allclose(back.motor, mixed.motor, atol=0) and np.allclose(back.position[:4], mixed.position[:4])
    assert np.array_equal(back.has_orientation, mixed.has_orientation)


def test_contacts_alone_above_their_noise_are_poor_fit_not_model_limited():
    """Contacts of an arm whose joints 2 and 3 turn 3 mrad more than their readings say (a
    periodic error the model lacks): residuals above the noise, which contacts cannot tell
    from a far start's local minimum; the verdict is poor-fit and says why, never
    model-limited (the rule a tracker's rows earn)."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data = contact_data(act, instruments_about(act, "plane,plane,plane,sphere,point"))
    q = data.motor.copy()
    q[:, 1] -= 3e-3 * np.sin(q[:, 1])
    q[:, 2] -= 2e-3 * np.cos(2 * q[:, 2])
    res = calibrate(nom, dataclasses.replace(data, motor=q), "free")
    assert res.fit.sigma_ratio > 3, res.message
    assert res.verdict == "poor-fit", res.message
    assert "contacts alone above their noise" in res.message


def test_a_contacts_fit_that_hides_what_the_start_saw_is_not_converged():
    """The probe tip on the actual arm's axis 6, the nominal's 2 mm off it: the fit reaches a
    geometry where a direction the start saw cannot be seen. Contacts alone cannot tell such
    a geometry from another minimum (the paper's robot from 264 mm off once reached one, 122
    mm wrong, given ok at 0.30 mm RMS against a predicted 0.03 mm, before the axes' normals
    were made stable): not-converged, and why, by the free and the constrained method
    (without the rule this draw is imprecise)."""
    from casadical.kinematics.lie import point_on_twist_axis

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    w, c = act.twists[5, 3:], point_on_twist_axis(act.twists[5])
    tool = act.tool.copy()
    tool[:3, 3] = c + w * np.dot(act.tool[:3, 3] - c, w)
    act = act.replace(tool=tool)
    placed = instruments_about(act, "plane,plane,plane,sphere")
    noisy = _with_noise(act, contact_data(act, placed), placed, np.random.default_rng(100))
    for method in ("free", "constrained"):
        res = calibrate(nom, noisy, method)
        assert res.verdict == "not-converged", res.message
        assert "cannot be seen, which the start saw" in res.message and res.undetermined[0].startswith("J6.")


def test_the_constrained_method_reaches_the_paper_robot_from_264_mm_on_contacts():
    """Three unknown planes and a sphere, noisy, from the paper's robot's nominal 264 mm off:
    the constrained method reaches the arm (0.02-0.19 mm over the ranges in 12 draws, and
    every one imprecise or ok); before the axes' normals were made stable (a nominal axis
    along a coordinate axis had its normals swapped by a fit's 1e-8 move), it stopped in
    other minima, 122 mm wrong."""
    nom, act = (load_problem(x) for x in PAIRS["robot6"])
    placed = instruments_about(act, "plane,plane,plane,sphere")
    clean = contact_data(act, placed)
    for seed in (100, 101, 102):
        res = calibrate(nom, _with_noise(act, clean, placed, np.random.default_rng(seed)), "constrained")
        assert res.verdict in ("ok", "imprecise"), res.message
        assert aligned_error(act, res.robot) < 0.5


@pytest.mark.parametrize("method", ["explicit"])
def test_noise_free_contacts_recover_the_robot_by_the_explicit_method(method):
    """The instruments' unknown geometry as IPOPT's variables beside the robot's: the same
    exact recovery as the methods that eliminate it (1e-6 mm), the gauge placed back where
    they hold it (the first axes at their start)."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data = contact_data(act, instruments_about(act, "plane,plane,plane,sphere,point"))
    res = calibrate(nom, data, method)
    assert res.verdict in ("ok", "imprecise"), res.message
    assert aligned_error(act, res.robot) < 1e-6
    assert np.abs(res.robot.twists[0] - nom.twists[0]).max() < 1e-6  # axis 1 where the nominal has it


def test_a_contacts_offset_is_its_residual_as_a_vector():
    """What the report draws for a contact: the point minus its nearest point of the
    instrument, whose length is the contact's distance (pose_residuals) and which, added
    back, lands on the instrument (a plane's offset along its normal, a sphere's along its
    radius, a pivot's whole)."""
    from casadical.data.instruments import contact_offsets, contact_residuals, contacts_at
    from casadical.data.metrics import pose_residuals

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    placed = instruments_about(act, "plane,sphere,point")
    data = contact_data(act, placed, per=10)
    points = nom.forward_kinematics(data.motor)[:, :3, 3]
    dp, _ = pose_residuals(nom, data)
    for c in contacts_at(data.instruments, data.instrument_rows(), points):
        inst = data.instruments[c.index]
        off = contact_offsets(c, inst)
        assert np.allclose(np.linalg.norm(off, axis=1), dp[c.rows], rtol=1e-12)
        back = contact_residuals(inst, c.geometry, points[c.rows] - off)[0]
        assert np.abs(back).max() < 1e-9


def test_contacts_read_in_the_wrong_unit_are_refused_with_the_unit_named(tmp_path):
    """A probe's readings in degrees read as radians (the default): a degenerate robot fits
    the contacts whatever the mistake (one with joints 1 and 6 swapped was named before), so
    no mistake is named; the fit is refused, nothing written, the unit and columns to check
    named."""
    from casadical.io import save_measurements

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data = contact_data(act, instruments_about(act, "plane,plane,plane,sphere,point"))
    save_measurements(data, tmp_path / "probe.csv", orientation=False, joint_unit="deg")
    # as a probe's own log writes it: the unit undeclared (a declared one is refused before any fit)
    text = (tmp_path / "probe.csv").read_text()
    (tmp_path / "probe.csv").write_text(text.split("\n", 1)[1])
    (tmp_path / "fixtures.toml").write_text(INSTRUMENTS_TOML)
    args = [
        "calibrate",
        "problems/ur5_nominal.toml",
        tmp_path / "probe.csv",
        "--instruments",
        tmp_path / "fixtures.toml",
    ]
    r = run_cli(*args, "--output", tmp_path / "ur5.toml")
    assert r.returncode not in (0, 2), r.stdout
    assert not (tmp_path / "ur5.toml").exists()
    assert "check the readings' unit (--joint-unit)" in r.stdout
    assert "the data point to a mistake" not in r.stdout


def test_a_known_plane_is_read_in_the_tracker_frame_of_a_mixed_file():
    """A plane known in the tracker's frame (measured there), touched beside the tracker's
    positions: moved into the robot's base frame with the registration, the arm recovered
    exactly; the same plane given in the robot's base frame instead is off by the tracker's
    placement and the fit is poor."""
    from casadical.data.instruments import moved_geometry

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    placed = instruments_about(act, "plane,plane")
    contacts = contact_data(act, placed, per=30)
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T[:3, 3] = [3000.0, -1500.0, 200.0]
    tracker = simulate(act, sample_configurations(act, 30, np.random.default_rng(4))).with_frame(T)
    tracker = dataclasses.replace(tracker, has_orientation=np.zeros(30, bool))

    def mixed(geometry):
        inst = dataclasses.replace(contacts.instruments[0], geometry=tuple(geometry))
        return Measurements(
            np.concatenate([tracker.motor, contacts.motor]),
            np.concatenate([tracker.position, contacts.position]),
            np.concatenate([tracker.rotation, contacts.rotation]),
            np.zeros(tracker.n_poses + contacts.n_poses, bool),
            instrument=np.r_[np.full(30, -1), contacts.instrument],
            instruments=(inst,) + contacts.instruments[1:],
        )

    geo = placed[0][1]
    res = calibrate(nom, mixed(moved_geometry("plane", geo, T)), "free", register=True)
    assert res.verdict in ("ok", "imprecise"), res.message
    q = sample_configurations(act, 300, np.random.default_rng(8))
    err = np.linalg.norm(res.robot.forward_kinematics(q)[:, :3, 3] - (T @ act.forward_kinematics(q))[:, :3, 3], axis=1)
    assert err.max() < 1e-6
    wrong = calibrate(nom, mixed(geo), "free", register=True)
    assert wrong.verdict not in ("ok", "imprecise", "model-limited"), wrong.message


def _bar_data(actual, pairs: int = 80, rng=None, length: float = 400.0):
    from casadical.data.measurements import simulate_lengths

    bar = Instrument("bar", "length", 0.005, radius=length)
    return simulate_lengths(actual, bar, pairs, np.random.default_rng(3), rng)


@pytest.mark.parametrize(
    ("robot", "method"),
    [("ur5", "free"), ("ur5", "constrained"), ("ur5", "projection"), ("ur5", "explicit"), ("robot6", "free")],
)
def test_a_length_bar_between_pairs_of_poses_recovers_the_robot(robot, method):
    """A 400 mm bar put at 80 places, its two nests touched in turn (pairs of rows): the
    distance between the pair's tool points is its length; noise-free, every method that
    takes it recovers the arm to 1e-6 mm over the ranges, the robot's whole place a gauge
    (held at the first axes) and the tool's orientation unseen (held); the paper's robot
    from its nominal 264 mm off. The explicit method's term is the pair (both configurations'
    rows in one function)."""
    nom, act = (load_problem(x) for x in PAIRS[robot])
    res = calibrate(nom, _bar_data(act), method)
    assert res.verdict in ("ok", "imprecise"), res.message
    assert aligned_error(act, res.robot) < 1e-6
    assert {"tool.wx", "J1.rot_n1", "J1.trans_n1", "J2.rot_n1"} <= set(res.unobserved)
    assert "bar (length, 160 rows, noise 0.005 mm, 80 pairs, length 400 mm)" in "; ".join(res.notes)


def test_a_length_bars_covariance_and_fit_test_match_a_monte_carlo_spread():
    """40 noisy bar sets (0.005 mm along each pair's distance): the spread of the calibrated
    tool origin at test configurations against the covariance's prediction (within 30 %: 40
    draws), and the mean chi-square per degree of freedom against 1 (within 3 %: one
    component per pair, none on its second row)."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    test_q = sample_configurations(act, 8, np.random.default_rng(21))
    points, predicted, ratios = [], None, []
    for k in range(40):
        res = calibrate(nom, _bar_data(act, rng=np.random.default_rng(100 + k)), "free")
        assert res.verdict in ("ok", "imprecise"), res.message
        ratios.append(res.fit.chi2 / res.fit.dof)
        points.append(res.robot.forward_kinematics(test_q)[:, :3, 3])
        if predicted is None:
            predicted = _predicted_variance(res, test_q)
            assert res.fit.dof == 80 - (len(res.parameter_names) - len(res.unobserved))
    spread = np.var(np.array(points), axis=0, ddof=1).sum(axis=1)
    assert np.mean(spread) == pytest.approx(np.mean(predicted), rel=0.3)
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.03)


def test_a_length_bar_file_through_the_command_line(tmp_path):
    """The bar's rows in a contacts file (readings in degrees, a comment line), its length in
    the instruments file: calibrated through the command line's defaults and by the explicit
    method; an odd number of its rows is refused in one line."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data = _bar_data(act, rng=np.random.default_rng(5))
    csv = tmp_path / "bar.csv"
    save_measurements(data, csv, orientation=False, joint_unit="deg", comment="a 400 mm scale bar, nests A then B")
    toml = tmp_path / "bar.toml"
    toml.write_text('[[instrument]]\nname = "bar"\nkind = "length"\nlength_mm = 400.0\nnoise_mm = 0.005\n')
    out = tmp_path / "calibrated.toml"
    tail = ("--instruments", toml, "--joint-unit", "deg", "--output", out)
    run = run_cli("calibrate", "problems/ur5_nominal.toml", csv, *tail)
    assert run.returncode == 0, run.stderr
    assert "verdict" in run.stdout and "80 pairs, length 400 mm" in run.stdout, run.stdout
    run = run_cli("calibrate", "problems/ur5_nominal.toml", csv, *tail, "--method", "explicit")
    assert run.returncode == 0 and "explicit: verdict" in run.stdout, run.stdout + run.stderr
    odd = tmp_path / "odd.csv"
    odd.write_text("\n".join(csv.read_text().splitlines()[:-1]) + "\n")
    one_line_error(run_cli("calibrate", "problems/ur5_nominal.toml", odd, *tail), "a length's rows come in pairs")


def test_an_explicit_solve_whose_iterates_leave_the_numbers_is_not_converged(monkeypatch):
    """IPOPT stopping with an invalid number (measured on the paper's robot from 264 mm off, a
    ballbar and a datum sphere: the 18th draw of the instruments study, whose free reference
    solve then raised a LinAlgError on the returned model), injected here as IPOPT's answer:
    on a tracker's positions the start returned, not-converged, said; on contacts alone,
    where a relation-keeping fit that fails is solved again from the free fit projected onto
    the relations, that second solve's answer (IPOPT answering again), the failure said."""
    from casadical.methods import explicit

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    tracker = simulate(act, sample_configurations(act, 30, np.random.default_rng(2)))
    contacts = contact_data(act, instruments_about(act, "plane,plane,plane,sphere"), per=20)
    for data, breaks in ((tracker, 10**6), (contacts, 1)):
        solver = explicit.solver_for(Problem(nominal=nom, data=data))
        broken = _BrokenFirst(solver, breaks)
        monkeypatch.setattr(solver, "solver", broken)
        res = calibrate(nom, data, "explicit")
        if data is tracker:
            assert res.verdict == "not-converged", res.message
            assert "non-finite" in res.message
        else:
            assert broken.calls > 1, res.message
            assert res.verdict in ("ok", "imprecise"), res.message
            assert "solved again from the free fit" in res.message and aligned_error(act, res.robot) < 1e-6


class _BrokenFirst:
    """IPOPT answering with non-finite numbers ``breaks`` times, then as itself."""

    def __init__(self, solver, breaks: int):
        self.real, self.solver, self.breaks, self.calls = solver.solver, solver, breaks, 0

    def __call__(self, **kw):
        self.calls += 1
        if self.calls > self.breaks:
            return self.real(**kw)
        return {"x": np.full(self.solver.n_z, np.nan), "f": 0.0, "lam_g": np.zeros(self.solver.n_h)}

    def stats(self):
        if self.calls > self.breaks:
            return self.real.stats()
        return {"return_status": "Invalid_Number_Detected", "iter_count": 7}


@pytest.mark.parametrize("robot", ["ur5", "robot6"])
def test_an_explicit_fit_drifted_along_the_gauge_is_placed_back(robot):
    """IPOPT lets the robot drift along the gauge the instruments' unknown geometry leaves
    (measured: one draw of the paper's robot with a ballbar placed 2.9 m from the others, a
    half turn about axis 1, which first-order coordinates read as none): a calibrated model
    turned by half a turn about axis 1, moved 500 mm along it and tilted, is put back where the
    held first axes say, to 1e-6 mm at the tool. The paper's robot's axis 2 meets axis 1 at a
    right angle: the half turn maps it onto its own line, reversed, which its held
    coordinates do not see (a length bar's explicit fit was put 2.9 m off before the turn was
    chosen by every axis)."""
    from casadical.coordinates.modelset import placed_in_gauge
    from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist

    nom, act = (load_problem(x) for x in PAIRS[robot])
    data = contact_data(act, instruments_about(act, "plane,plane,plane,sphere"), per=20)
    res = calibrate(nom, data, "constrained")
    h = transform_from_twist(np.r_[0.0, 0.0, 500.0, 0.0, 0.0, np.pi]) @ transform_from_twist(
        np.r_[3.0, -2.0, 1.0, 0.01, -0.02, 0.0]
    )
    r = res.robot.replace(base=np.eye(4))
    drifted = r.with_twists(r.twists @ adjoint_from_transform(h).T).replace(tool=h @ r.tool)
    back = placed_in_gauge(drifted, nom, frozenset(res.unobserved), res.unknowns)
    q = sample_configurations(act, 50, np.random.default_rng(9))
    assert np.abs(back.forward_kinematics(q)[:, :3, 3] - r.forward_kinematics(q)[:, :3, 3]).max() < 1e-6


def test_a_length_bars_explicit_fit_from_far_is_in_the_free_fits_gauge():
    """The paper's robot from its nominal 264 mm off, a 400 mm bar at 80 places, the draw of
    the instruments study whose explicit fit was ok but put half a turn about axis 1 away,
    2.9 m at the tool: now in the gauge of the free method's fit (its first axes held)."""
    from casadical.data.measurements import simulate_lengths

    nom, act = (load_problem(x) for x in PAIRS["robot6"])
    bar = Instrument("scale bar", "length", 0.005, radius=400.0)
    data = simulate_lengths(act, bar, 80, np.random.default_rng(7), np.random.default_rng(1012))
    explicit, free = calibrate(nom, data, "explicit"), calibrate(nom, data, "free")
    assert explicit.verdict == "ok", explicit.message
    q = sample_configurations(act, 50, np.random.default_rng(9))
    gap = explicit.robot.forward_kinematics(q)[:, :3, 3] - free.robot.forward_kinematics(q)[:, :3, 3]
    assert np.abs(gap).max() < 1.0


def _probe_study_set(act):
    """The instruments study's probe set: three unknown planes through the workspace's middle
    and a datum sphere beside it, 40 contacts each, noise-free."""
    p = act.forward_kinematics(sample_configurations(act, 400, np.random.default_rng(11)))[:, :3, 3]
    c = p.mean(axis=0)
    near = p[np.argmin(np.linalg.norm(p - c, axis=1))]
    placed = [(Instrument(f"plane {a}", "plane", 0.01), np.r_[n, n @ c]) for a, n in zip("zxy", np.eye(3)[[2, 0, 1]])]
    placed.append((Instrument("datum sphere", "sphere", 0.01, radius=25.0), np.r_[near - [0, 0, 25.0], 25.0]))
    return placed, contact_data(act, placed, seed=7)


def test_a_relation_keeping_fit_of_contacts_that_folds_the_arm_is_solved_again_from_the_free_fit():
    """The instruments study's probe set, noisy, from the paper's robot's nominal 264 mm off,
    by the constrained method with a first Gauss-Newton step unbounded (``first_radius=inf``,
    the only start before contacts got a first trust radius): it folds the arm to a point that
    fits every unknown plane and the sphere (cost 4e-12, 932 mm wrong; in every one of 30
    draws). Solved again from the free fit projected onto the relations it reaches the arm in
    the draws measured here (all of 1000-1011), and says so; without the second solve it is
    not-converged, or poor-fit where the fold is what the size check sees (draw 1006: 3e-7 of
    the nominal's size), which asks for the second solve too. Before the axes' normals were
    kept under a fit's tilt it reached the arm in 1 of 8 (the start's axis 2, tilted 7
    microradians, had its normals swapped, the held gauge no longer held the move along axis
    1, and the second solve drifted 563 m along it, said not-converged)."""
    from casadical.methods.lm import Options

    nom, act = (load_problem(x) for x in PAIRS["robot6"])
    placed, clean = _probe_study_set(act)
    for seed in (1005, 1000, 1003, 1006):
        noisy = _with_noise(act, clean, placed, np.random.default_rng(seed))
        res = calibrate(nom, noisy, "constrained", options=Options(first_radius=np.inf))
        assert res.verdict == "imprecise", res.message
        assert aligned_error(act, res.robot) < 0.5
        assert "solved again from the free fit" in res.message, res.message


def test_contacts_from_far_reach_the_arm_without_a_second_solve():
    """The same set and draws by the command line's defaults: the first trust radius keeps
    the constrained fit out of the fold, and it reaches the arm directly (11 iterations where
    the fold and the second solve took 40 to 70); the explicit method, the relations'
    curvature in its Hessian, does too (it was not-converged in 23 of 30 draws)."""
    nom, act = (load_problem(x) for x in PAIRS["robot6"])
    placed, clean = _probe_study_set(act)
    for seed, methods in (
        (1005, ("constrained", "explicit")),
        (1000, ("constrained", "explicit")),
        (1006, ("constrained",)),
    ):
        noisy = _with_noise(act, clean, placed, np.random.default_rng(seed))
        for method in methods:
            res = calibrate(nom, noisy, method)
            assert res.verdict == "imprecise", (method, res.message)
            assert aligned_error(act, res.robot) < 0.5, method
            assert "solved again" not in res.message and res.iterations < 20, (res.iterations, res.message)


def test_an_instrument_the_start_cannot_reach_is_judged_not_a_crash():
    """A datum sphere touched three times only (its centre fitted from three contacts, at the
    nominal 264 mm off, lies where the nominal barely reaches: the gate's reference contacts
    with it came out empty and ``calibrate`` raised a ValueError): a verdict, with what the
    data lack said."""
    nom, act = (load_problem(x) for x in PAIRS["robot6"])
    placed, clean = _probe_study_set(act)
    sphere = np.flatnonzero(clean.instrument == 3)
    keep = np.r_[np.flatnonzero(clean.instrument != 3), sphere[:3]]
    res = calibrate(nom, clean.subset(keep), "free")
    assert res.verdict == "unidentifiable", res.message
    assert "no length" in res.message


@pytest.mark.parametrize("robot", ["ur5", "robot6"])
def test_step_and_project_stays_in_the_gauge_and_reaches_its_fixed_point(robot):
    """A pivot touched 80 times and a datum sphere 80 times, 0.01 mm: a projection moves the
    held first axes, and where the instruments' unknown geometry takes the robot's place
    step-and-project walked along that gauge without end (measured on the UR5, 43 mm off: 59
    mm at the tool over 900 iterations, the residuals changing by 7e-5 of the noise at every
    one, so the 100-iteration limit ended every draw not-converged). Put back in the gauge
    after each projection, it reaches its fixed point with the first axis where the nominal
    has it. From the paper's robot's nominal (264 mm off) it cycles between two models and is
    solved again from the free fit projected onto the relations: that start is put back in the
    gauge too (measured: before, each restarted draw had a gauge of its own, the calibrated
    tool origins 3.4 mm apart across draws)."""
    nom, act = (load_problem(x) for x in PAIRS[robot])
    rng = np.random.default_rng(1000)
    placed = instruments_about(act, "point,sphere")
    clean = contact_data(act, placed, per=80)
    motor = clean.motor.copy()
    for g, (inst, geo) in enumerate(placed):
        rows = np.flatnonzero(clean.instrument == g)
        motor[rows] = touching(act, clean.motor[rows], inst, geo, rng=rng)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = calibrate(nom, dataclasses.replace(clean, motor=motor), "projection")
    assert res.converged and res.verdict != "not-converged", res.message
    restarted = any("solved again" in n for n in res.notes)
    assert restarted if robot == "robot6" else res.iterations < 50
    assert np.abs(res.robot.twists[0] - nom.twists[0]).max() < 1e-6
