"""The fair baseline: what a robot does uncalibrated, its nominal joints with the base, the
tool and the targets fitted to the data by one joint least-squares fit. Every figure a
calibration is compared with (``validation.nominal``, ``forms``, the report) is this one.

Fitting the frame and the tool in turn (a registration, then the tool, again) creeps
along the valley where they trade against each other: on a UR10 it stopped at 2.42 mm
where the joint fit reaches 1.085 mm.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from casadical.data.frames import registration
from casadical.data.measurements import Measurements, NoiseModel
from casadical.kinematics.lie import transform_from_twist
from casadical.kinematics.model import Robot
from casadical.problem import weighted_residuals

ROTATION_SCALE_MM = 1000.0
"""A radian of the base or tool weighs like this many mm in the solver's steps (an arm's
reach): the coordinates come out of one order."""


def fair_baseline(nominal: Robot, data: Measurements, noise: NoiseModel | None = None, register: bool = True) -> Robot:
    """The nominal model with its base, tool and the targets' offsets fitted to ``data``
    (weighted least squares, every joint held; from the closed-form registration).

    Parameters
    ----------
    nominal : Robot
        The nominal model (its ``[base]`` the start where ``register`` is False).
    data : Measurements
        Measurements in the instrument's frame.
    noise : NoiseModel, optional
        The weights (the default noise otherwise).
    register : bool
        Start from the closed-form registration (True), or from the model's own base.

    Returns
    -------
    Robot
        With the fitted base, tool and targets (the tool held where targets are fitted:
        they and the tool are one motion).
    """
    noise = noise or NoiseModel()
    start = nominal.replace(base=registration(nominal.replace(base=np.eye(4)), data) if register else nominal.base)
    start = start.resolved()
    named = (
        sorted({data.target_names[k] for k in np.unique(data.target[data.target >= 0])}) if data.uses_targets else []
    )
    index = start.target_index(tuple(named)) if named else {}
    sizes = [6 if start.targets[index[nm]].frame else 3 for nm in named]
    # base (6) and tool (6, held with targets) and each target's offset (3, or 6 for a frame)
    n_tool = 0 if named else 6
    scale = np.r_[np.full(3, 1.0), np.full(3, ROTATION_SCALE_MM), np.ones(n_tool)]
    if n_tool:
        scale[9:] = ROTATION_SCALE_MM
    for s in sizes:
        scale = np.r_[scale, np.ones(3), np.full(s - 3, ROTATION_SCALE_MM)]

    def model(y: NDArray[np.float64]) -> Robot:
        x = y / scale
        base = start.base @ transform_from_twist(x[:6])
        tool = start.tool @ transform_from_twist(x[6:12]) if n_tool else start.tool
        targets = list(start.targets)
        k = 6 + n_tool
        for nm, s in zip(named, sizes):
            t = targets[index[nm]]
            d = np.eye(4)
            d[:3, 3] = x[k : k + 3]
            if s == 6:
                d = transform_from_twist(np.r_[x[k : k + 3], x[k + 3 : k + 6]])
            targets[index[nm]] = dataclasses.replace(t, offset=t.offset @ d)
            k += s
        return start.replace(base=base, tool=tool, targets=tuple(targets))

    def residuals(y: NDArray[np.float64]) -> NDArray[np.float64]:
        return weighted_residuals(model(y), data, noise)[0].reshape(-1)

    sol = least_squares(residuals, np.zeros(scale.size), method="lm", xtol=1e-12, ftol=1e-12)
    return model(sol.x)
