"""Distances the instrument measures row by row: a wire-draw sensor (or laser distance meter)
from a fixed pivot, and the distance between two poses measured per pair: each row's (or
pair's) own distance cell, against the robot's true parameters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from casadical import sample_configurations
from casadical.calibration import calibrate
from casadical.data.instruments import Instrument
from casadical.data.measurements import Measurements, simulate_distances
from casadical.errors import CalibrationError
from casadical.io.instruments import load_instruments
from casadical.io.measurements import ReadOptions, load_measurements, save_measurements
from tests.conftest import load_problem, one_line_error, run_cli
from tests.test_instruments import PAIRS, _predicted_variance, aligned_error

WIRE = Instrument("wire", "distance", 0.02)
PAIRED = Instrument("interferometer", "length", 0.005)


def wire_data(actual, poses: int = 300, rng=None, seed: int = 1):
    """A wire sensor's distances at random configurations, its pivot 300 mm below their
    points' centre; the pivot."""
    motor = sample_configurations(actual, poses, np.random.default_rng(seed))
    pivot = actual.forward_kinematics(motor)[:, :3, 3].mean(axis=0) - [0.0, 0.0, 300.0]
    return simulate_distances(actual, motor, WIRE, pivot, rng), pivot


def pair_data(actual, pairs: int = 150, rng=None, seed: int = 1):
    """Distances measured between the tool origins of pairs of random configurations."""
    return simulate_distances(
        actual, sample_configurations(actual, 2 * pairs, np.random.default_rng(seed)), PAIRED, rng=rng
    )


@pytest.mark.parametrize(
    ("robot", "method"),
    [
        ("ur5", "free"),
        ("ur5", "constrained"),
        ("ur5", "projection"),
        ("ur5", "explicit"),
        ("robot6", "free"),
        ("robot6", "explicit"),
    ],
)
@pytest.mark.parametrize("kind", ["wire", "pairs"])
def test_measured_distances_recover_the_robot(robot, method, kind):
    """Noise-free distances from an unknown pivot (300 rows), or between pairs of poses (150
    pairs), each row's (pair's) own: every method recovers the UR5 (43 mm off) and the paper's
    robot (264 mm off) to 1e-6 mm at the tool origin over the ranges, its place a gauge and
    the tool's orientation unseen; the notes say what the rows were."""
    nom, act = (load_problem(x) for x in PAIRS[robot])
    data = wire_data(act)[0] if kind == "wire" else pair_data(act)
    res = calibrate(nom, data, method)
    assert res.verdict in ("ok", "imprecise"), res.message
    assert aligned_error(act, res.robot) < 1e-6
    assert {"tool.wx", "tool.wy", "tool.wz"} <= set(res.unobserved)
    said = "; ".join(res.notes)
    assert (
        "each row its measured distance, pivot fitted" if kind == "wire" else "150 pairs, each its measured distance"
    ) in said


def test_a_known_pivot_fixes_the_translation_a_fitted_one_leaves():
    """The pivot given (its centre in the instruments file): distances from it still leave
    the robot's turn about it, but not its translation: three coordinates fewer held than
    with the pivot fitted, the arm recovered about the pivot."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data, pivot = wire_data(act)
    fitted = calibrate(nom, data, "free")
    known = Instrument("wire", "distance", 0.02, geometry=tuple(pivot))
    given = calibrate(nom, dataclasses.replace(data, instruments=(known,)), "free")
    assert given.verdict in ("ok", "imprecise"), given.message
    assert len(given.unobserved) == len(fitted.unobserved) - 3
    assert aligned_error(act, given.robot) < 1e-6
    q = sample_configurations(act, 200, np.random.default_rng(4))
    reach = np.linalg.norm(given.robot.forward_kinematics(q)[:, :3, 3] - pivot, axis=1)
    assert np.abs(reach - np.linalg.norm(act.forward_kinematics(q)[:, :3, 3] - pivot, axis=1)).max() < 1e-6


def test_a_wire_sensors_covariance_and_fit_test_match_a_monte_carlo_spread():
    """40 noisy sets (0.02 mm on each distance, 150 rows): the spread of the calibrated tool
    origin at test configurations against the covariance's prediction (within 30 %: 40
    draws), and the mean chi-square per degree of freedom against 1 (within 3 %), the dof
    the rows less the parameters seen less the pivot's three."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    test_q = sample_configurations(act, 8, np.random.default_rng(21))
    points, predicted, ratios = [], None, []
    for k in range(40):
        res = calibrate(nom, wire_data(act, 150, np.random.default_rng(100 + k))[0], "free")
        assert res.verdict in ("ok", "imprecise"), res.message
        ratios.append(res.fit.chi2 / res.fit.dof)
        points.append(res.robot.forward_kinematics(test_q)[:, :3, 3])
        if predicted is None:
            predicted = _predicted_variance(res, test_q)
            assert res.fit.dof == 150 - 3 - (len(res.parameter_names) - len(res.unobserved))
    spread = np.var(np.array(points), axis=0, ddof=1).sum(axis=1)
    assert np.mean(spread) == pytest.approx(np.mean(predicted), rel=0.3)
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.03)


ENTRIES = (
    '[[instrument]]\nname = "wire"\nkind = "distance"\nnoise_mm = 0.02\n'
    '[[instrument]]\nname = "interferometer"\nkind = "length"\nnoise_mm = 0.005\n'
)


def test_distances_through_the_command_line_and_refused_in_one_line(tmp_path):
    """A file of a wire sensor's rows and measured pairs together (readings in degrees, a
    comment line, a distance column): read back as written, calibrated through the command
    line's defaults and by the explicit method; a missing, empty, non-numeric, negative or
    misplaced distance cell is one line's error naming the file's line."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    wire, _ = wire_data(act, 200, np.random.default_rng(7))
    pairs = pair_data(act, 100, np.random.default_rng(8))
    data = Measurements(
        np.r_[wire.motor, pairs.motor],
        np.r_[wire.position, pairs.position],
        np.r_[wire.rotation, pairs.rotation],
        np.r_[wire.has_orientation, pairs.has_orientation],
        instrument=np.r_[wire.instrument, pairs.instrument + 1],
        instruments=(WIRE, PAIRED),
    )
    toml = tmp_path / "instruments.toml"
    toml.write_text(ENTRIES)
    assert [i.measures_distance for i in load_instruments(toml)] == [True, True]
    csv = tmp_path / "distances.csv"
    save_measurements(data, csv, orientation=False, joint_unit="deg", comment="a wire sensor and an interferometer")
    back = load_measurements(csv, 6, ReadOptions(joint_unit="deg"), instruments=load_instruments(toml))
    assert np.array_equal(back.position, data.position) and np.array_equal(back.instrument, data.instrument)
    out = tmp_path / "calibrated.toml"
    tail = ("--instruments", toml, "--joint-unit", "deg", "--output", out)
    run = run_cli("calibrate", "problems/ur5_nominal.toml", csv, *tail)
    assert run.returncode == 0, run.stderr
    assert "verdict" in run.stdout and "100 pairs, each its measured distance" in run.stdout, run.stdout
    run = run_cli("calibrate", "problems/ur5_nominal.toml", csv, *tail, "--method", "explicit")
    assert run.returncode == 0 and "explicit: verdict" in run.stdout, run.stdout + run.stderr
    lines = csv.read_text().splitlines()
    first = next(k for k, line in enumerate(lines) if ",wire," in line)
    pair = next(k for k, line in enumerate(lines) if ",interferometer," in line)

    def broken(k: int, cell: str, name: str) -> str:
        edited = list(lines)
        cells = edited[k].split(",")
        cells[-1] = cell
        edited[k] = ",".join(cells)
        path = tmp_path / f"{name}.csv"
        path.write_text("\n".join(edited) + "\n")
        return str(path)

    for cell, said in (
        ("", "is not a number"),
        ("far", "is not a number"),
        ("-3", "not a positive"),
        ("nan", "is not finite"),
    ):
        one_line_error(run_cli("calibrate", "problems/ur5_nominal.toml", broken(first, cell, "bad"), *tail), said)
    one_line_error(
        run_cli("calibrate", "problems/ur5_nominal.toml", broken(pair + 1, "12.5", "second"), *tail),
        "second row of a pair",
    )
    assert next(x for x in lines if not x.startswith("#")).split(",")[-1] == "distance"
    without = tmp_path / "without.csv"
    without.write_text("\n".join(x if x.startswith("#") else x.rsplit(",", 1)[0] for x in lines) + "\n")
    one_line_error(run_cli("calibrate", "problems/ur5_nominal.toml", without, *tail), "needs a distance column")


def test_a_distance_sensor_needs_four_rows_and_its_rows_their_distances():
    """Three distances leave the pivot's mirror image: an unknown pivot with three rows is
    refused naming the instrument; a wire row without its distance (the library's own rows)
    is refused too."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    data, _ = wire_data(act, 3)
    with pytest.raises(CalibrationError, match="'wire'.*at least 4"):
        calibrate(nom, data, "free")
    with pytest.raises(CalibrationError, match="its rows state no distance"):
        simulate_distances(act, data.motor, Instrument("plane", "plane", 0.01), np.zeros(3))


def test_a_wire_sensors_poses_designed_beat_random_ones(tmp_path):
    """Eighty rows of a wire sensor designed on the UR5's nominal (its pivot where it roughly
    is) for the error over the ranges against eighty random ones of the same 2000
    candidates: a smaller predicted error, and the arm (43 mm from the nominal) calibrated
    from them with 0.02 mm noise, the pivot 6 mm from where it was placed, closer to the truth
    (median over 20 draws; measured over 30: 0.31 mm against 0.38-0.40 for two random sets,
    the prediction 0.75 against 1.21; D-optimal rows gave 0.49, worse than random: the pivot's
    three numbers take what D-optimality weighs most); through the command line the designed
    configurations are written with the instrument's name."""
    from casadical.design import candidates, contact_design_space, contact_floors, predicted_metric, select
    from casadical.io.measurements import load_configurations

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    cand = candidates(nom, 2000, np.random.default_rng(0))
    pivot = nom.forward_kinematics(cand)[:, :3, 3].mean(axis=0) - [0.0, 0.0, 300.0]
    space = contact_design_space(nom, cand, [(WIRE, pivot)])
    groups, floors = contact_floors(space)
    assert floors.tolist() == [6]
    index = select(space, 80, "metric", groups=groups, floors=floors)
    rnd = np.random.default_rng(1).choice(space.motor.shape[0], 80, replace=False)
    verify = sample_configurations(nom, 500, np.random.default_rng(2))
    designed, random = (predicted_metric(space, i, verify)["median_mm"] for i in (index, rnd))
    assert designed < 0.8 * random, (designed, random)
    errors = {}
    for label, idx in (("designed", index), ("random", rnd)):
        errs = []
        for k in range(20):
            data = simulate_distances(
                act, space.motor[idx], WIRE, pivot + [5.0, -3.0, 2.0], np.random.default_rng(40 + k)
            )
            res = calibrate(nom, data, "free")
            assert res.verdict in ("ok", "imprecise"), res.message
            errs.append(aligned_error(act, res.robot))
        errors[label] = float(np.median(errs))
    assert errors["designed"] < errors["random"], errors
    toml = tmp_path / "wire.toml"
    toml.write_text('[[instrument]]\nname = "wire"\nkind = "distance"\nnoise_mm = 0.02\n')
    out = tmp_path / "poses.csv"
    geometry = "--geometry=wire=" + ",".join(f"{x:.3f}" for x in pivot)
    args = ("--poses", 60, "--candidates", 1000, "--criterion", "metric", "--instruments", toml, geometry)
    run = run_cli("design", "problems/ur5_nominal.toml", *args, "--output", out)
    assert run.returncode == 0, run.stderr
    lines = [x for x in out.read_text().splitlines() if not x.startswith("#")]
    assert (
        load_configurations(out, 6).shape == (60, 6) and lines[0].endswith(",instrument") and lines[1].endswith(",wire")
    )


def test_rows_of_two_instruments_or_pairs_from_one_reference_pose_are_not_repeats():
    """A wire sensor and an interferometer read at the same configurations, and an
    interferometer's pairs all from one reference pose (their first rows' readings equal):
    no row is another's repeat (before, the shared readings were counted as 200 repeated
    configurations, each by its mean, and the explicit method rejected the relations); every
    pair and row counts in the fit test, and the arm is recovered."""
    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    wire, _ = wire_data(act, 120, seed=3)
    both = Measurements(
        np.r_[wire.motor, wire.motor],
        np.r_[wire.position, simulate_distances(act, wire.motor, PAIRED).position],
        np.r_[wire.rotation, wire.rotation],
        np.r_[wire.has_orientation, wire.has_orientation],
        instrument=np.r_[wire.instrument, wire.instrument + 1],
        instruments=(WIRE, PAIRED),
    )
    reference = wire.motor[0]
    motor = np.empty((2 * 100, 6))
    motor[0::2] = reference
    motor[1::2] = sample_configurations(act, 100, np.random.default_rng(9))
    fan = simulate_distances(act, motor, PAIRED)
    for data, components in ((both, 120 + 60), (fan, 100)):
        res = calibrate(nom, data, "free")
        assert res.verdict in ("ok", "imprecise"), res.message
        assert not any("repeat a configuration" in n for n in res.notes), res.notes
        assert res.fit.dof == components - (3 if data is both else 0) - (len(res.parameter_names) - len(res.unobserved))
        assert aligned_error(act, res.robot) < 1e-6


@pytest.mark.parametrize("length_mm", [None, 400.0])
def test_a_lengths_pairs_designed_beat_random_ones(tmp_path, length_mm):
    """Sixty pairs of an interferometer (each pair's distance measured) or of a 400 mm scale
    bar (its two nests touched in turn), designed on the UR5's nominal for the error over the
    ranges, against sixty random pairs of the same candidates (each candidate with another,
    the bar's second end moved until it is 400 mm from the first): a smaller predicted error,
    and the arm (43 mm from the nominal) calibrated from them with 0.005 mm noise closer to the
    truth (median RMS over the ranges of 10 draws); through the command line the pairs are
    written in turn, the bar's two ends 400 mm apart on the nominal."""
    from casadical.data.frames import rigid_fit
    from casadical.data.instruments import touching_rows
    from casadical.data.measurements import contact_rows
    from casadical.design import candidates, contact_design_space, contact_floors, predicted_metric, select
    from casadical.io.measurements import load_configurations

    nom, act = (load_problem(x) for x in PAIRS["ur5"])
    inst = Instrument("bar", "length", 0.005, radius=length_mm)
    space = contact_design_space(nom, candidates(nom, 2000, np.random.default_rng(0)), [(inst, np.zeros(0))])
    a, b = nom.forward_kinematics(space.motor)[:, :3, 3], nom.forward_kinematics(space.partner)[:, :3, 3]
    if length_mm is not None:
        assert np.allclose(np.linalg.norm(a - b, axis=1), length_mm, atol=1e-6)
    groups, floors = contact_floors(space)
    index = select(space, 60, "metric", groups=groups, floors=floors)
    rnd = np.random.default_rng(1).choice(space.motor.shape[0], 60, replace=False)
    verify = sample_configurations(nom, 500, np.random.default_rng(2))
    designed, random = (predicted_metric(space, i, verify)["median_mm"] for i in (index, rnd))
    assert designed < 0.8 * random, (designed, random)
    q = sample_configurations(act, 300, np.random.default_rng(5))
    pa = act.forward_kinematics(q)[:, :3, 3]
    errors = {}
    for label, idx in (("designed", index), ("random", rnd)):
        errs = []
        for k in range(10):
            rng = np.random.default_rng(40 + k)
            first, second = space.motor[idx], space.partner[idx]
            if length_mm is None:
                data = simulate_distances(act, np.stack([first, second], 1).reshape(-1, 6), inst, rng=rng)
            else:
                # the actual arm in the bar's far nest: length_mm from its first point, with noise
                p = act.forward_kinematics(first)[:, :3, 3]
                end = Instrument("far end", "sphere", inst.noise_mm, radius=length_mm)
                second, ok = touching_rows(act, second, end, np.c_[p, np.full(len(p), length_mm)], rng=rng)
                data = contact_rows([inst], [np.stack([first[ok], second[ok]], 1).reshape(-1, 6)])
            res = calibrate(nom, data, "free")
            assert res.verdict in ("ok", "imprecise"), res.message
            pm = res.robot.forward_kinematics(q)[:, :3, 3]
            T = rigid_fit(pm, pa)
            errs.append(float(np.sqrt(np.mean(np.sum((pm @ T[:3, :3].T + T[:3, 3] - pa) ** 2, axis=1)))))
        errors[label] = float(np.median(errs))
    assert errors["designed"] < errors["random"], errors
    toml = tmp_path / "bar.toml"
    toml.write_text(
        '[[instrument]]\nname = "bar"\nkind = "length"\nnoise_mm = 0.005\n'
        + ("" if length_mm is None else f"length_mm = {length_mm}\n")
    )
    out = tmp_path / "pairs.csv"
    args = ("--poses", 40, "--candidates", 500, "--criterion", "metric", "--instruments", toml)
    run = run_cli("design", "problems/ur5_nominal.toml", *args, "--output", out)
    assert run.returncode == 0, run.stderr
    motor = load_configurations(out, 6)
    lines = [x for x in out.read_text().splitlines() if not x.startswith("#")]
    assert motor.shape == (80, 6) and lines[0].endswith(",instrument") and all(x.endswith(",bar") for x in lines[1:])
    if length_mm is not None:
        p = nom.forward_kinematics(motor)[:, :3, 3]
        assert np.allclose(np.linalg.norm(p[0::2] - p[1::2], axis=1), length_mm, atol=1e-6)
    refused = run_cli("design", "problems/ur5_nominal.toml", *args, "--geometry=bar=1,2,3", "--output", out)
    one_line_error(refused, "a length has no place to give")


def test_distances_are_read_in_the_files_position_unit(tmp_path):
    """A wire sensor's distances written in centimetres and read so are the distances in
    mm; read in mm the declared file is refused."""
    act = load_problem("ur5_actual")
    data, _ = wire_data(act, poses=20)
    f = tmp_path / "cm.csv"
    save_measurements(data, f, position_unit="cm")
    written = [float(line.rsplit(",", 1)[1]) for line in f.read_text().splitlines()[3:]]
    np.testing.assert_allclose(written, data.position[:, 0] / 10.0, rtol=1e-15)
    back = load_measurements(f, 6, ReadOptions(position_unit="cm"), instruments=(WIRE,))
    np.testing.assert_allclose(back.position, data.position, rtol=1e-14)
    with pytest.raises(CalibrationError, match="give --position-unit cm"):
        load_measurements(f, 6, instruments=(WIRE,))
