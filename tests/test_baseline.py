"""The fair baseline, against ground truth: an arm that differs from its nominal only in
where it stands and what it holds is its nominal with the base, the tool and the targets
fitted, exactly, through one joint fit; and that fit is a minimum."""

from __future__ import annotations

import numpy as np

from casadical import NoiseModel, sample_configurations, simulate
from casadical.analysis.baseline import fair_baseline
from casadical.data.metrics import pose_residuals
from casadical.kinematics.lie import transform_from_twist
from tests.conftest import load_problem
from tests.instruments import frame, instrument, start_model


def test_base_and_tool_alone_are_recovered_exactly():
    """The UR5 nominal standing 4 m from the tracker, turned, with a tool moved by 30 mm and
    50 mrad: noise-free full poses give it back to 1e-6 mm, and the fit is a minimum (no
    small change of base or tool lowers the cost)."""
    nom = load_problem("ur5_nominal")
    actual = nom.replace(base=frame(170.0, 4000.0), tool=nom.tool @ transform_from_twist([30, -10, 20, 0.05, 0, -0.03]))
    data = simulate(actual, sample_configurations(nom, 40, np.random.default_rng(0)))
    fit = fair_baseline(nom, data)
    dp, dr = pose_residuals(fit, data)
    assert dp.max() < 1e-6 and np.nanmax(dr) < 1e-9, (dp.max(), np.nanmax(dr))


def test_reflectors_with_the_nominal_joints():
    """Three reflectors on the 6-DoF robot, the data of its actual arm: the baseline fits the
    reflectors' offsets and the frame (the tool held: one motion with them) and is a
    minimum: moving the fitted base by a small turn or shift only raises the cost."""
    rng = np.random.default_rng(4)
    _, data = instrument(rng)
    nominal = start_model()
    fit = fair_baseline(nominal, data, NoiseModel(0.01))
    assert np.array_equal(fit.tool, nominal.resolved().tool)
    cost = np.sum(pose_residuals(fit, data)[0] ** 2)
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-3 if k < 3 else 1e-6
        for s in (1, -1):
            moved = fit.replace(base=fit.base @ transform_from_twist(s * d))
            assert np.sum(pose_residuals(moved, data)[0] ** 2) >= cost * (1 - 1e-9)
