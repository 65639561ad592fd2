"""The calibration front end: validate, dispatch by method name, return a Result."""

from __future__ import annotations

from typing import Any

import numpy as np

from casadical.errors import CalibrationError
from casadical.measurements import Measurements, NoiseModel
from casadical.methods import REGISTRY
from casadical.methods.adjoint import Options
from casadical.model import Relation, Robot
from casadical.problem import Problem
from casadical.result import Result


def calibrate(
    model: Robot,
    measurements: Measurements,
    method: str = "free",
    *,
    noise: NoiseModel | None = None,
    ratios: bool = False,
    pitch: bool = False,
    offsets: bool = False,
    relations: tuple[Relation, ...] | None = None,
    options: Any = None,
) -> Result:
    """Calibrate ``model`` against ``measurements``.

    Parameters
    ----------
    model : Robot
        The nominal model to start from; its declared relations are the ones the
        constrained, projection and explicit methods keep (unless ``relations`` is given).
    measurements : Measurements
    method : {"free", "constrained", "projection", "explicit"}
    noise : NoiseModel, optional
        Standard deviations that weigh the residuals (default 0.02 mm, 0.0002 rad).
    ratios : bool
        Also calibrate the reduction ratios (eq. 33-37).
    pitch : bool
        Also calibrate the transmission's coupling terms: the pitch of a screw joint
        decomposed as in eq. 44-46.
    offsets : bool
        Also calibrate joint offsets where the data identify them beside the rest
        (free method).
    relations : tuple of Relation, optional
        Override the relations to keep; ``()`` keeps only the per-joint constraints.
    options : method options, optional

    Returns
    -------
    Result
    """
    methods = REGISTRY
    if method not in methods:
        raise CalibrationError(f"method: unknown method {method!r} (expected one of: {', '.join(methods)})")
    if not isinstance(model, Robot):
        raise CalibrationError(f"model: expected a Robot, got {type(model).__name__}")
    if not isinstance(measurements, Measurements):
        raise CalibrationError(f"measurements: expected Measurements, got {type(measurements).__name__}")
    if measurements.n_poses < 1:
        raise CalibrationError("measurements: no poses")
    for name, arr in (
        ("motor", measurements.motor),
        ("position", measurements.position),
        ("rotation", measurements.rotation),
    ):
        if not np.all(np.isfinite(arr)):
            raise CalibrationError(f"measurements.{name}: contains NaN or inf")
    if offsets and method != "free":
        raise CalibrationError(f"offsets: only the free method calibrates joint offsets, not {method!r}")
    problem = Problem(model, measurements, noise or NoiseModel(), ratios, pitch, offsets, relations)
    if options is None:
        return methods[method](problem)
    return methods[method](problem, options)


__all__ = ["Options", "calibrate"]
