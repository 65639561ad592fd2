"""Suspected outliers keep their rate at any number of rows: against Gaussian residuals,
clean data sets of 100 or 20 000 poses have a pose listed about as often as
``outlier_alpha`` says; a blunder is still listed among 100 000 poses."""

from __future__ import annotations

import numpy as np
import pytest

from casadical.analysis.assess import _outliers
from casadical.analysis.verdict import VerdictOptions


@pytest.mark.parametrize(("poses", "sets"), [(100, 600), (20_000, 60)])
def test_clean_poses_are_suspected_at_the_stated_rate(poses, sets):
    """The share of clean sets with a suspected pose is within 3 binomial sd of 1 %
    (before: a fixed robust z of 3.5 listed 53 of 100 000 poses; at 20 000 poses every set
    had some)."""
    rng = np.random.default_rng(poses)
    opts = VerdictOptions()
    hit = 0
    for k in range(sets):
        full = k % 2 == 0
        r = rng.normal(size=(poses, 6)) * 1.7  # the residuals' own level, not the stated one
        if not full:
            r[:, 3:] = 0.0
        hit += bool(_outliers(r, np.full(poses, full), opts)[1])
    a = opts.outlier_alpha
    assert hit / sets <= a + 3 * np.sqrt(a * (1 - a) / sets) + 1 / sets, hit


def test_a_blunder_among_many_poses_is_still_suspected():
    rng = np.random.default_rng(1)
    r = rng.normal(size=(100_000, 6))
    r[17] += 8.0  # one pose 8 sigma off in every component
    assert _outliers(r, np.ones(100_000, bool), VerdictOptions())[1] == [17]
