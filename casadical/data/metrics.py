"""The paper's error metric and residual statistics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.data.instruments import contacts_at
from casadical.data.measurements import Measurements, NoiseModel, row_poses
from casadical.kinematics.lie import rotvec_from_rotation
from casadical.kinematics.model import Robot

TOOL_POINTS_MM = np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100]], dtype=float)
"""Points of the tool frame (mm) whose displacement is the paper's error."""


def pose_errors(actual: Robot, model: Robot, motor: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-pose error: the largest distance, over :data:`TOOL_POINTS_MM`, between the
    images of the tool points under ``actual`` and under ``model``.

    Parameters
    ----------
    motor : ndarray, shape (N, n)

    Returns
    -------
    ndarray, shape (N,), mm
    """
    return tool_point_errors(actual.forward_kinematics(motor), model, motor)


def tool_point_errors(reference: NDArray[np.float64], model: Robot, motor: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`pose_errors` against reference tool poses computed once (a study verifies
    every method's model against the same actual poses).

    Parameters
    ----------
    reference : ndarray, shape (N, 4, 4)
        The actual robot's tool poses at ``motor``.
    motor : ndarray, shape (N, n)

    Returns
    -------
    ndarray, shape (N,), mm
    """
    d = tool_points(reference) - tool_points(model.forward_kinematics(motor))
    return np.linalg.norm(d, axis=-1).max(axis=1)


def tool_points(poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """The images of :data:`TOOL_POINTS_MM` under tool poses (N, 4, 4), shape (N, 4, 3), mm."""
    return (poses[:, None, :3, :3] @ TOOL_POINTS_MM[None, :, :, None])[..., 0] + poses[:, None, :3, 3]


@dataclass(frozen=True)
class ResidualStats:
    """How far a model is from measured poses."""

    poses: int
    rms_position_mm: float
    max_position_mm: float
    rms_orientation_rad: float
    max_orientation_rad: float


def pose_residuals(
    model: Robot,
    data: Measurements,
    geometries: list[NDArray[np.float64]] | None = None,
    poses: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Position (mm) and orientation (rad) residual norms per pose, model minus measured;
    the orientation is NaN for position-only rows. A contact row's position residual is
    its distance from its instrument's geometry (fitted to its rows at this model, or
    ``geometries``), mm. ``poses``: the model's tool poses at the rows, (N, 4, 4), where
    known."""
    g = row_poses(model, data, poses)
    dp = np.linalg.norm(g[:, :3, 3] - data.position, axis=1)
    dr = np.linalg.norm(rotvec_from_rotation(g[:, :3, :3] @ np.swapaxes(data.rotation, 1, 2)), axis=1)
    if data.contacts:
        groups = data.instrument_rows()
        for c in contacts_at(data.instruments, groups, g, geometries=geometries, observed=data.position):
            dp[c.rows] = np.linalg.norm(c.residuals, axis=1) * data.instruments[c.index].noise_mm
            if c.partners is not None:
                dp[c.partners] = dp[c.rows]  # a pair's distance error, shown on both its rows
    return dp, np.where(data.has_orientation, dr, np.nan)


def residual_unit(data: Measurements) -> str:
    """The unit of the data's position residuals: mm, px where every row is a camera's (a
    pixel's distance), or both."""
    cams = data.camera_rows()
    return "mm" if not cams.any() else "px" if cams.all() else "mm (px on the camera's rows)"


def residual_stats(model: Robot, data: Measurements) -> ResidualStats:
    """RMS and max of the position and orientation residuals (orientation over the rows
    that have one; 0 when none do)."""
    dp, dr = pose_residuals(model, data)
    o = dr[data.has_orientation]
    return ResidualStats(
        data.n_poses,
        float(np.sqrt(np.mean(dp**2))),
        float(dp.max()),
        float(np.sqrt(np.mean(o**2))) if o.size else 0.0,
        float(o.max()) if o.size else 0.0,
    )


def normalized_residuals(model: Robot, data: Measurements, noise: NoiseModel) -> NDArray[np.float64]:
    """Per pose, the RMS of its residual components in units of the stated noise
    (position over ``sigma_p``, orientation over ``sigma_o``), shape (N,)."""
    g = row_poses(model, data)
    dp = (g[:, :3, 3] - data.position) @ noise.position_whitening().T
    phi = rotvec_from_rotation(g[:, :3, :3] @ np.swapaxes(data.rotation, 1, 2)) @ noise.orientation_whitening().T
    phi = np.where(data.has_orientation[:, None], phi, 0.0)
    r = np.concatenate([dp, phi], axis=1)
    if data.contacts:
        for c in contacts_at(data.instruments, data.instrument_rows(), g, observed=data.position):
            r[c.rows] = 0.0
            r[c.rows, : c.residuals.shape[1]] = c.residuals
            if c.partners is not None:
                r[c.partners] = 0.0
    return per_pose_rms(r, data.components)


def per_pose_rms(
    weighted: NDArray[np.float64], components: NDArray[np.bool_] | NDArray[np.int_]
) -> NDArray[np.float64]:
    """Per pose, the RMS of its weighted residuals (N, 6) over its ``components``
    (:attr:`~casadical.data.measurements.Measurements.components`; or, as booleans, whether
    a pose has an orientation: 6 components, or 3 for a position-only pose)."""
    k = np.where(components, 6.0, 3.0) if np.asarray(components).dtype == bool else np.asarray(components, float)
    return np.sqrt(np.sum(weighted * weighted, axis=1) / np.maximum(k, 1.0))  # a pair's second row: none
