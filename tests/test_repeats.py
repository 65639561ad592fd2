"""Repeats: rows that measure one configuration several times count as one configuration.
A file passed twice gives the answer of the file once; independent repeats at the stated
noise count as the measurements they are; repeats that spread beyond the stated noise are
said to, and the fit test sees it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, save_measurements, simulate
from casadical.calibration import calibrate
from casadical.data.measurements import Measurements, repeat_groups
from tests.conftest import PROBLEMS, load_problem, max_error, measured, run_cli

NOM, ACT = load_problem("robot6_nominal"), load_problem("robot6_strict")


def _twice(d: Measurements, jitter: float = 0.0, seed: int = 0) -> Measurements:
    """The same rows twice (readings jittered by up to ``jitter`` rad the second time)."""
    extra = np.random.default_rng(seed).uniform(-jitter, jitter, d.motor.shape) if jitter else 0.0
    return Measurements(
        np.concatenate([d.motor, d.motor + extra]),
        np.concatenate([d.position] * 2),
        np.concatenate([d.rotation] * 2),
        np.concatenate([d.has_orientation] * 2),
        np.concatenate([d.target] * 2),
        d.target_names,
    )


def test_repeated_configurations_are_grouped_within_the_tolerance():
    d = measured(ACT, 20, 0)
    g = repeat_groups(ACT, _twice(d, jitter=1e-5))
    assert g.max() == 19 and np.array_equal(g[:20], g[20:]) and np.array_equal(g[:20], np.arange(20))
    assert repeat_groups(ACT, _twice(d, jitter=0.05)).max() == 39  # 0.05 rad apart: other configurations
    # the same readings at two targets are one pose, not a repeat
    two = dataclasses.replace(_twice(d), target=np.repeat([0, 1], 20), target_names=("A", "B"))
    assert repeat_groups(ACT, two).max() == 39


@pytest.mark.parametrize("method", ["free", "explicit"])
def test_a_file_passed_twice_gives_the_answer_of_the_file_once(method):
    """The same verdict, fit and relation tests, standard deviations and model. Counted as
    independent rows (the rule before), the standard deviations shrank by the square root
    of 2 and the true relations were rejected in 15 of 40 draws."""
    for seed, jitter, rel in ((0, 0.0, 1e-6), (1, 0.0, 1e-6), (2, 1e-6, 1e-3)):
        # the last: the second copy's readings jittered by up to 1e-6 rad (an encoder's count)
        d = measured(ACT, 30, seed, NoiseModel())
        once, twice = calibrate(NOM, d, method), calibrate(NOM, _twice(d, jitter, seed), method)
        assert once.verdict == twice.verdict and twice.fit.dof == once.fit.dof
        assert twice.sigma_ratio == pytest.approx(once.sigma_ratio, rel=rel)
        a, b = once.standard_deviations(), twice.standard_deviations()
        assert max(abs(b[k] / a[k] - 1) for k in a) < rel, (a, b)
        assert max_error(once.robot, twice.robot) < (1e-3 if jitter else 1e-6)
        if method == "explicit":
            # the file once takes its free optimum as solved, twice by the own equations' step;
            # the jittered copy moves each row by about 1e-3 mm, 0.05 of the noise
            p_rel = 3e-2 if jitter else 1e-3
            assert twice.relations_test.p_value == pytest.approx(once.relations_test.p_value, rel=p_rel)
        said = " ".join(twice.notes)
        assert "30 of the 60 rows repeat a configuration" in said
        if not jitter:  # copies: said so, and no configuration named a blunder by its rounding
            assert "copies of one another" in said and "blunders" not in said, said


@pytest.mark.parametrize("name", ["robot6", "ur5"])
def test_copies_of_rows_are_said_to_be_copies_not_blunders(name):
    """Every row three times over (a file pasted thrice): the repeats' deviations are rounding
    (1e-16 of a millimetre), whose ratios to one another the blunder test read as spreads far
    beyond the others' and named a third of the configurations blunders. The note says they
    are copies, and names none."""
    nom, act = load_problem(f"{name}_nominal"), load_problem(f"{name}_actual" if name == "ur5" else "robot6_strict")
    for seed in range(3):
        d = measured(act, 30, seed, NoiseModel())
        res = calibrate(nom, d.subset(np.repeat(np.arange(d.n_poses), 3)), "free")
        said = " ".join(res.notes)
        assert res.verdict == "ok" and "60 of the 90 rows repeat a configuration" in said, said
        assert "copies of one another" in said and "blunders" not in said, said


def test_the_relation_test_keeps_its_size_on_a_file_passed_twice():
    p = []
    for seed in range(40):
        d = measured(ACT, 30, 100 + seed, NoiseModel())
        p.append(calibrate(NOM, _twice(d), "explicit").relations_test.p_value)
    rejected = int(np.sum(np.array(p) < 0.01))
    print(f"true relations rejected in {rejected} of 40 draws at level 1 %")
    assert rejected <= 2  # binomial(40, 0.01): P(more than 2) = 0.8 %


def test_independent_repeats_count_as_the_measurements_they_are():
    """Three independent measurements of each of 30 configurations at the stated noise: the
    repeats spread as the noise does, and the standard deviations are those of 90 rows,
    1/sqrt(3) of one measurement per configuration's."""
    ratios = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        motor = sample_configurations(ACT, 30, rng)
        thrice = simulate(ACT, np.repeat(motor, 3, axis=0), NoiseModel(), rng)
        once = simulate(ACT, motor, NoiseModel(), rng)
        a, b = calibrate(NOM, once, "free"), calibrate(NOM, thrice, "free")
        assert b.verdict == "ok" and abs(b.sigma_ratio - 1) < 0.15 and b.fit.dof == a.fit.dof
        sa, sb = a.standard_deviations(), b.standard_deviations()
        ratios.append(float(np.median([sb[k] / sa[k] for k in sa])))
    assert abs(np.mean(ratios) - 1 / np.sqrt(3)) < 0.05, ratios


def test_repeats_that_spread_beyond_the_stated_noise_are_said_to():
    """The robot's repeatability (0.1 mm, five times the stated noise) shows in the repeats:
    the note says so, and the fit test, on every row at the stated noise, fails."""
    rng = np.random.default_rng(3)
    motor = np.repeat(sample_configurations(ACT, 30, rng), 4, axis=0)
    data = simulate(ACT, motor, NoiseModel(0.1, 0.001), rng)
    res = calibrate(NOM, data, "free")
    assert res.verdict == "poor-fit" and 4 < res.sigma_ratio < 6, res.message
    assert any("significantly more than it" in n and "repeatability" in n for n in res.notes), res.notes


def test_the_command_line_says_it_counted_configurations(tmp_path):
    d = measured(ACT, 30, 5, NoiseModel())
    save_measurements(_twice(d), tmp_path / "twice.csv")
    r = run_cli(
        "calibrate", PROBLEMS / "robot6_nominal.toml", tmp_path / "twice.csv", "--output", tmp_path / "c.toml", "--json"
    )
    out = json.loads(r.stdout)
    assert r.returncode == 0 and out["fit"]["dof"] == 30 * 6 - 30, r.stderr
    assert any("counted as 30 configurations" in n for n in out["notes"])
