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
