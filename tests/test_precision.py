"""The precision gate: data that determine the model only barely (a configuration re-read
with encoder jitter, a joint that hardly moves, a small region, the fewest poses a fit can
be checked with) are not ``ok``, every ``ok`` is within the accuracy of the truth, and the
covariance's prediction of the error over the ranges matches the truth by simulation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, save_measurements, simulate
from casadical.analysis.verdict import VerdictOptions
from casadical.calibration import calibrate
from tests.conftest import PROBLEMS, load_problem, max_error, run_cli

NOM, ACT = load_problem("robot6_nominal"), load_problem("robot6_strict")
NOISE = NoiseModel(0.02, 0.0002)
ACCURACY = 10 * NOISE.position_mm  # the default: 10 times the stated position noise


def _edge(case: str, seed: int):
    """The data of the issue's edge cases, of the strict 6-DoF robot."""
    rng = np.random.default_rng(seed)
    if case == "re-read":  # one configuration read 100 times with +-1e-3 rad of jitter
        motor = sample_configurations(NOM, 1, rng)[0] + rng.uniform(-1e-3, 1e-3, (100, 6))
    elif case == "joint 3 barely moves":  # +-1e-4 rad, the others over their ranges
        motor = sample_configurations(NOM, 100, rng)
        motor[:, 2] = 0.3 + rng.uniform(-1e-4, 1e-4, 100)
    elif case == "small region":  # every joint within +-0.05 rad of one configuration
        motor = sample_configurations(NOM, 1, rng)[0] + rng.uniform(-0.05, 0.05, (100, 6))
    elif case == "the bound":  # 10 poses: two equations per direction of the free set
        motor = sample_configurations(NOM, 10, rng)
    else:
        motor = sample_configurations(NOM, 100, rng)
    return simulate(ACT, motor, NOISE, rng)


EDGES = ["re-read", "joint 3 barely moves", "small region", "the bound"]


@pytest.mark.parametrize("case", EDGES)
@pytest.mark.parametrize("method", ["free", "explicit"])
def test_no_edge_case_is_ok_beyond_the_accuracy_of_the_truth(case, method):
    verdicts = []
    for seed in range(3):
        res = calibrate(NOM, _edge(case, seed), method, noise=NOISE)
        verdicts.append(res.verdict)
        assert (res.precision is None) == (res.verdict == "unidentifiable")
        if res.verdict == "ok":
            assert max_error(ACT, res.robot) <= ACCURACY, (case, seed, res.message)
            assert res.precision.p95_mm <= ACCURACY
    if case in ("re-read", "small region"):  # 50 mm to 5 mm wrong: never ok
        assert not {"ok", "poor-fit"} & set(verdicts), verdicts
    if case == "re-read":  # one configuration within 1e-3 rad: its repeats are one
        assert verdicts == ["unidentifiable"] * 3, verdicts


def test_imprecise_says_how_far_and_names_what_the_data_barely_see():
    res = calibrate(NOM, _edge("small region", 0), "explicit", noise=NOISE)
    assert res.verdict == "imprecise" and not res.precision.precise
    assert res.precision.median_mm > ACCURACY and res.precision.weak
    assert f"accuracy of {ACCURACY:.3g} mm" in res.message and "casadical design" in res.message
    assert "times worse per pose than by poses spread over the joint ranges" in res.message
    # the directions named are the ones the data barely see: joint 3 barely moves there
    still = calibrate(NOM, _edge("joint 3 barely moves", 0), "explicit", noise=NOISE)
    assert still.verdict == "imprecise" and any(n.startswith("J3.") for n in still.precision.weak), still.message
    # an accuracy the user states decides: the same data are ok for a loose enough one
    loose = calibrate(NOM, _edge("small region", 0), "explicit", noise=NOISE, verdict=VerdictOptions(accuracy_mm=50))
    assert loose.verdict == "ok" and loose.precision.accuracy_mm == 50


def test_good_data_are_precise_with_a_wide_margin():
    for method in ("free", "explicit"):
        res = calibrate(NOM, _edge("good", 1), method, noise=NOISE)
        assert res.verdict == "ok" and res.precision.p95_mm < 0.25 * ACCURACY, res.precision
        assert res.precision.points == "the paper's four tool points" and not res.precision.weak


def test_the_predicted_error_is_the_true_error_by_simulation():
    """Over 60 draws of 30 poses the true largest error over the ranges (500 random poses,
    as many as the prediction takes) is below the predicted 95th percentile in about 95 % of
    the fits (100 draws each: 92 % at 15 poses, 95 % at 30, 97 % at 100), and the median
    true error is the predicted median to 20 %. Mistakes it catches: the covariance times 4 (the
    true errors fall below the prediction far more often, the medians differ by a factor
    of 2), the prediction at the tool origin only (the tool points a tool length away
    carry the orientation's error)."""
    true, med, p95 = [], [], []
    for seed in range(60):
        rng = np.random.default_rng(500 + seed)
        data = simulate(ACT, sample_configurations(NOM, 30, rng), NOISE, rng)
        res = calibrate(NOM, data, "free", noise=NOISE, verdict=VerdictOptions(accuracy_mm=100))
        true.append(max_error(ACT, res.robot, seed=seed))
        med.append(res.precision.median_mm)
        p95.append(res.precision.p95_mm)
    true, med, p95 = map(np.array, (true, med, p95))
    below = float(np.mean(true <= p95))
    ratio = float(np.median(true) / np.median(med))
    print(f"true error below the predicted p95 in {below:.0%} of the fits; median true / predicted {ratio:.3f}")
    assert 0.85 <= below <= 1.0 and abs(ratio - 1) < 0.2, (below, ratio)


def test_the_command_line_refuses_an_imprecise_model_and_takes_an_accuracy(tmp_path):
    data = tmp_path / "d.csv"
    save_measurements(_edge("small region", 1), data)
    model = PROBLEMS / "robot6_nominal.toml"
    r = run_cli("calibrate", model, data, "--method", "explicit", "--output", tmp_path / "c.toml", "--json")
    out = json.loads(r.stdout)
    assert r.returncode == 7 and out["verdict"] == "imprecise" and out["output"] is None, r.stderr
    assert out["precision"]["p95_mm"] > out["precision"]["accuracy_mm"] == pytest.approx(0.2)
    assert not (tmp_path / "c.toml").exists()
    r = run_cli("calibrate", model, data, "--output", tmp_path / "c.toml", "--accuracy", "1e6")
    assert r.returncode == 0 and "precision: predicted largest error" in r.stdout, r.stdout
    r = run_cli("calibrate", model, data, "--output", tmp_path / "c.toml", "--accuracy", "0")
    assert r.returncode == 2 and "--accuracy" in r.stderr


def _reflector_near_axis_6(seed: int, lever_mm: float):
    """The crawl case: the actual arm a revolute perturbation of the nominal (axes turned
    about 1 mrad, moved about 1 mm, the tool 2 mm), its readings with an unmodelled periodic
    error of 3 mrad, 21 random configurations, positions only at 0.02 mm; one reflector
    ``lever_mm`` from axis 6 (0: where the nominal puts the tool, on the axis)."""
    import dataclasses

    from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist

    w = NOM.twists[5, 3:] / np.linalg.norm(NOM.twists[5, 3:])
    normal = np.cross(w, [0.0, 1.0, 0.0] if abs(w[1]) < 0.9 else [1.0, 0.0, 0.0])
    nominal = NOM.replace(
        tool=transform_from_twist(np.r_[lever_mm * normal / np.linalg.norm(normal), 0, 0, 0]) @ NOM.tool
    )
    rng = np.random.default_rng(seed)
    tw = nominal.twists.copy()
    for i in range(nominal.n):
        tw[i] = (
            adjoint_from_transform(transform_from_twist(np.r_[rng.normal(0, 0.6, 3), rng.normal(0, 6e-4, 3)])) @ tw[i]
        )
    tool = transform_from_twist(np.r_[rng.normal(0, 1.2, 3), rng.normal(0, 1e-3, 3)]) @ nominal.tool
    actual = nominal.with_twists(tw).replace(tool=tool)
    motor = sample_configurations(actual, 21, rng)
    true_q = motor + 3e-3 * (np.sin(motor + rng.uniform(0, 2 * np.pi, 6)) + np.sin(2 * motor))
    data = simulate(actual, true_q, NOISE, rng)
    return nominal, actual, dataclasses.replace(data, motor=motor, has_orientation=np.zeros(data.n_poses, bool))


def test_an_axis_the_measured_point_barely_sees_is_held_at_the_start_and_named():
    """One reflector a millimetre from axis 6, positions only, an unmodelled joint error
    (the crawl case): the free method alone puts axis 6 wherever the residuals push it,
    0.13 to 1.1 rad from the actual axis in ten draws, while the precision, the measured
    point's, calls it precise, and a tool mounted elsewhere would inherit it. ``calibrate``
    now names the axis with its standard deviation at the residuals' noise, turns it back
    to the start's direction and holds it there (the start is within 2 mrad of the actual
    axis here), every draw; the relation-keeping fit (axis 6 within 0.03 rad), a reflector
    100 mm from the axis (within 0.05 rad) and 60 full poses get no such note. Fails with
    the covariance unscaled by the residuals' noise (0.01 rad: no note, the axis left
    where the free fit put it) and with the bound ten times looser; with the watch off the
    fits take up to 40 iterations."""
    import warnings

    from casadical.methods.lm import Options
    from casadical.unknowns import Unknowns

    held6 = frozenset({"J6.rot_n1", "J6.rot_n2"})
    tight_options = Options(max_iterations=2000, step_tolerance=1e-14, cost_tolerance=1e-14)

    from casadical.methods import REGISTRY
    from casadical.problem import Problem

    def axis6(r):
        return r.twists[5, 3:] / np.linalg.norm(r.twists[5, 3:])

    def loose(res):
        return [n for n in res.notes if "direction is determined only to" in n]

    for seed in range(10):
        nominal, actual, data = _reflector_near_axis_6(seed, 0.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            raw = REGISTRY["free"](Problem(nominal=nominal, data=data, noise=NOISE))
            free = calibrate(nominal, data, "free", noise=NOISE)
            kept = calibrate(nominal, data, "constrained", noise=NOISE)
        off = np.arccos(min(1.0, abs(axis6(raw.robot) @ axis6(actual))))
        assert off > 0.1  # the danger is real: the method alone puts the axis that far off
        said = loose(free)
        assert len(said) == 1 and said[0].startswith("axis 6's direction"), free.notes
        sd = float(said[0].split("determined only to ")[1].split(" rad")[0])
        assert 0.1 < sd and off < 3 * sd  # the stated looseness is of the error's size
        start_off = np.arccos(min(1.0, abs(axis6(nominal) @ axis6(actual))))
        assert start_off < 2e-3 and axis6(free.robot) @ axis6(nominal) > 1 - 1e-12  # held at the start's, not reversed
        assert free.verdict == "unvalidated" and free.loose_axes == {}  # the second solve's axis is held
        # found loose on the way and held there: no walk along its valley (34 to 38 steps
        # alone), and the optimum of a tight solve that holds it from the start
        tight = calibrate(nominal, data, "free", noise=NOISE, unknowns=Unknowns(hold=held6), options=tight_options)
        assert free.iterations <= 15 and abs(free.cost_final / tight.cost_final - 1) < 1e-9
        assert np.arccos(min(1.0, abs(axis6(kept.robot) @ axis6(actual)))) < 0.05 and not loose(kept)
        nominal, actual, data = _reflector_near_axis_6(seed, 100.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            far = calibrate(nominal, data, "free", noise=NOISE)
        assert not loose(far) and np.arccos(min(1.0, abs(axis6(far.robot) @ axis6(actual)))) < 0.05
    full = calibrate(NOM, simulate(ACT, sample_configurations(ACT, 60, np.random.default_rng(3)), NOISE,
                                   np.random.default_rng(4)), "free")  # fmt: skip
    assert full.verdict == "ok" and not loose(full)


def test_axes_turned_back_keep_their_point_nearest_the_tool_and_their_twist_form():
    """:func:`axes_turned_to` on the UR5 (revolute) and the SCARA (a prismatic joint):
    each named axis gets the start's direction exactly (not its reverse, one axis turned
    2.5 rad), through the point of its own axis
    nearest the tool point (a revolute twist stays a unit line: ``|w| = 1``, ``w.v = 0``);
    the other joints are untouched. Seeded round trip against the turned model."""
    from casadical.coordinates.modelset import axes_turned_to
    from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist

    for name in ("ur5_nominal", "scara_nominal"):
        start = load_problem(name)
        rng = np.random.default_rng(11)
        tw = start.twists.copy()
        for i in range(start.n):
            tw[i] = (
                adjoint_from_transform(transform_from_twist(np.r_[rng.normal(0, 5, 3), rng.normal(0, 0.3, 3)])) @ tw[i]
            )
        # one axis past a quarter turn (2.5 rad): turned back, not held reversed
        tw[2] = adjoint_from_transform(transform_from_twist(np.r_[0.0, 0.0, 0.0, 2.5, 0.0, 0.0])) @ tw[2]
        turned = start.with_twists(tw)
        joints = list(range(0, start.n, 2)) + [2]
        back = axes_turned_to(turned, start, joints)
        tip = turned.tool[:3, 3]
        for i, j in enumerate(start.joints):
            if i not in joints:
                np.testing.assert_array_equal(back.twists[i], turned.twists[i])
                continue
            k = slice(3, 6) if j.rotational else slice(0, 3)
            d0, d1 = start.twists[i, k], back.twists[i, k]
            assert abs(d0 @ d1 / np.linalg.norm(d0) / np.linalg.norm(d1) - 1) < 1e-14
            if j.rotational:
                w, v = back.twists[i, 3:], back.twists[i, :3]
                assert abs(w @ w - 1) < 1e-12 and abs(w @ v) < 1e-9
                w0, v0 = turned.twists[i, 3:], turned.twists[i, :3]
                q0 = np.cross(w0, v0)  # the turned axis' point nearest the origin (|w0| = 1)
                foot = q0 + w0 * (w0 @ (tip - q0))
                np.testing.assert_allclose(np.cross(foot, w), v, atol=1e-9)  # the foot is on the new axis


def test_a_wrong_fit_is_not_mended_by_holding_the_axis_it_found_loose():
    """The crawl case with its readings in degrees read as radians: the watched fit finds
    axes loose on its way (every one, at residuals of half a metre), and the fit held there
    is poor-fit, so it goes on unheld from where it stopped; the verdict names the
    mistake, and no axis is held. Fails with the held fit kept whatever its verdict."""
    import dataclasses
    import warnings

    nominal, _, data = _reflector_near_axis_6(0, 0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = calibrate(nominal, dataclasses.replace(data, motor=np.degrees(data.motor)), "free", noise=NOISE)
    assert res.verdict == "poor-fit" and not any(".rot_n" in h for h in res.unknowns.hold), res.message
    assert res.mistakes[0].name == "the joint readings are in degrees, read as radians"
    assert "turned back to the start's and held" not in res.message


def test_the_prediction_draws_numpys_percentiles_from_the_seeded_stream():
    """The prediction's quantiles are numpy's linear percentiles (exact algebra on one
    sort), and its configurations and draws the seeded stream's, in that order, the same
    remembered arrays for every fit of a model and read-only."""
    from casadical.analysis.precision import _percentiles, _samples

    rng = np.random.default_rng(8)
    for n in (1, 2, 5, 100, 137):
        x = rng.exponential(size=n)
        assert np.allclose(_percentiles(x, (50.0, 95.0, 0.0, 100.0)), np.percentile(x, [50, 95, 0, 100]), rtol=1e-14)
    fresh = np.random.default_rng(3)
    motor, normal = _samples(NOM, 40, 7, 11, 3)
    assert np.array_equal(motor, sample_configurations(NOM, 40, fresh))
    assert np.array_equal(normal, fresh.standard_normal((7, 11)))
    again = _samples(NOM, 40, 7, 11, 3)
    assert again[0] is motor and again[1] is normal and not motor.flags.writeable
    other = _samples(
        NOM.replace(joints=NOM.joints[:5] + (NOM.joints[5].__class__("revolute", NOM.joints[5].twist, (0.0, 0.1)),)),
        40,
        7,
        11,
        3,
    )
    assert not np.array_equal(other[0], motor)  # other ranges: other configurations
