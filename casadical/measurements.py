"""Measured (or simulated) tool poses, sampling of configurations, and the noise model.

A :class:`Measurements` holds, for N poses, the motor readings the controller reports and
the measured tool position (mm) and orientation. Laser trackers measure position only:
such rows have ``has_orientation = False`` and count for position only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.errors import CalibrationError
from casadical.lie import rotation_from_rotvec
from casadical.model import Robot


@dataclass(frozen=True, eq=False)
class Measurements:
    """Tool poses measured at known motor readings.

    Attributes
    ----------
    motor : ndarray, shape (N, n)
        Motor readings (rad, or mm for a prismatic joint without transmission).
    position : ndarray, shape (N, 3)
        Measured tool origin, mm.
    rotation : ndarray, shape (N, 3, 3)
        Measured tool orientation (identity where ``has_orientation`` is False).
    has_orientation : ndarray of bool, shape (N,)
    """

    motor: NDArray[np.float64]
    position: NDArray[np.float64]
    rotation: NDArray[np.float64]
    has_orientation: NDArray[np.bool_]

    def __post_init__(self) -> None:
        N = self.motor.shape[0]
        shapes = {
            "position": (self.position.shape, (N, 3)),
            "rotation": (self.rotation.shape, (N, 3, 3)),
            "has_orientation": (self.has_orientation.shape, (N,)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise CalibrationError(f"measurements.{name}: shape {got}, expected {want}")

    @property
    def n_poses(self) -> int:
        """Number of poses N."""
        return self.motor.shape[0]

    @property
    def n_joints(self) -> int:
        """Number of joint readings per pose."""
        return self.motor.shape[1]

    @staticmethod
    def from_poses(motor: NDArray[np.float64], poses: NDArray[np.float64]) -> Measurements:
        """Full-pose measurements from transforms of shape (N, 4, 4)."""
        N = poses.shape[0]
        return Measurements(
            np.asarray(motor, dtype=float).reshape(N, -1),
            poses[:, :3, 3].copy(),
            poses[:, :3, :3].copy(),
            np.ones(N, dtype=bool),
        )

    def subset(self, index: NDArray[np.int_] | slice) -> Measurements:
        """The measurements of some poses."""
        return Measurements(
            self.motor[index],
            self.position[index],
            self.rotation[index],
            self.has_orientation[index],
        )


def sample_configurations(robot: Robot, n_poses: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """Motor readings for joint values drawn uniformly in the joint ranges.

    The reading of each joint is its value divided by the nominal reduction ratio (the
    diagonal of the transmission), as for the paper's SCARA.

    Returns
    -------
    ndarray, shape (n_poses, n)
    """
    r = robot.ranges
    q = rng.uniform(r[:, 0], r[:, 1], size=(n_poses, robot.n))
    return q / robot.ratios


@dataclass(frozen=True)
class NoiseModel:
    """Gaussian measurement noise: ``p + N(0, s_p^2 I)``, ``R exp(N(0, s_o^2 I)^)``.

    Attributes
    ----------
    position_mm : float
        Standard deviation of each position component, mm.
    orientation_rad : float
        Standard deviation of each component of the body-side rotation vector, rad.
    """

    position_mm: float = 0.02
    orientation_rad: float = 0.0002

    def __post_init__(self) -> None:
        for name in ("position_mm", "orientation_rad"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise CalibrationError(f"noise {name}: expected a finite value >= 0, got {v}")


def simulate(
    robot: Robot,
    motor: NDArray[np.float64],
    noise: NoiseModel | None = None,
    rng: np.random.Generator | None = None,
) -> Measurements:
    """Measurements of ``robot`` at the given motor readings, with optional noise."""
    poses = robot.forward_kinematics(np.atleast_2d(motor))
    m = Measurements.from_poses(np.atleast_2d(motor), poses)
    if noise is None or (noise.position_mm == 0 and noise.orientation_rad == 0):
        return m
    if rng is None:
        raise CalibrationError("simulate: noise needs a random generator (rng)")
    N = m.n_poses
    dp = rng.normal(0.0, noise.position_mm, size=(N, 3))
    dr = rng.normal(0.0, noise.orientation_rad, size=(N, 3))
    return Measurements(m.motor, m.position + dp, m.rotation @ rotation_from_rotvec(dr), m.has_orientation)
