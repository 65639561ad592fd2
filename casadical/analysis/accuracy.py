"""First-order accuracy of a model: how the paper's tool points move per parameter, and
the distribution of the paper's error metric for a covariance of the parameters.

The metric of a model is the largest distance, over verification poses and the four tool
points of :data:`~casadical.data.metrics.TOOL_POINTS_MM`, between its tool points and the
actual robot's. For a model ``center + delta`` (a step in a basis), to first order each
point moves by ``D delta`` with ``D = [I, -p^] J_twist`` (``J_twist`` the spatial error
twist of the tool frame per parameter, ``p`` the point). Drawing ``delta`` from a
covariance and taking the metric of ``bias + D delta`` predicts the metric's distribution
in one matrix product for all draws, instead of one forward kinematics per draw; the
linearisation is of the order of the covariance itself (errors of 0.1 mm on arms of a
metre: relative effects near 1e-4), the order the Cramer-Rao bound is exact to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.coordinates.jacobian import StepBasis, cumulative_adjoints, twist_jacobian
from casadical.data.measurements import Measurements
from casadical.data.metrics import TOOL_POINTS_MM, tool_points
from casadical.kinematics.lie import adjoint_from_transform, so3_hat
from casadical.kinematics.model import Robot

_DRAWS_PER_BLOCK = 64
"""Draws evaluated together: bounds the (points, 3, draws) block to a few MB."""


@dataclass(frozen=True, eq=False)
class Points:
    """Points a model's accuracy is judged at: each in the frame of the tool or of one of
    its targets.

    Attributes
    ----------
    target : ndarray of int, shape (P,)
        The frame of each point: an index into the robot's targets, -1 for the tool.
    xyz : ndarray, shape (P, 3)
        Each point in that frame, mm.
    label : str
        What they are, in words.
    """

    target: NDArray[np.int_]
    xyz: NDArray[np.float64]
    label: str

    @staticmethod
    def paper() -> Points:
        """The paper's four tool points (:data:`~casadical.data.metrics.TOOL_POINTS_MM`)."""
        return Points(np.full(len(TOOL_POINTS_MM), -1), TOOL_POINTS_MM, "the paper's four tool points")

    @staticmethod
    def measured(robot: Robot, data: Measurements) -> Points:
        """What the data measure: the paper's tool points where a row has an orientation,
        the tool origin for positions only; with targets, each target's origin (a
        frame's four points)."""
        if not data.uses_targets:
            if data.has_orientation.any():
                return Points.paper()
            return Points(np.array([-1]), np.zeros((1, 3)), "the tool origin")
        target, xyz = [], []
        for k, t in enumerate(robot.targets):
            pts = TOOL_POINTS_MM if t.frame else np.zeros((1, 3))
            target += [k] * len(pts)
            xyz.append(pts)
        names = ", ".join(t.name for t in robot.targets)
        return Points(np.array(target), np.concatenate(xyz), f"the targets {names}")


def tool_point_jacobian(
    robot: Robot, motor: NDArray[np.float64], basis: StepBasis, points: Points | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points' positions and their derivatives with respect to ``delta``.

    Parameters
    ----------
    motor : ndarray, shape (N, n)
    basis : StepBasis
    points : Points, optional
        The paper's four tool points by default.

    Returns
    -------
    points : ndarray, shape (N, P, 3), mm
        Their images in the measurement frame (the robot's ``base``, as
        :meth:`~casadical.kinematics.model.Robot.forward_kinematics`).
    D : ndarray, shape (N, P, 3, k)
    """
    P, poses = cumulative_adjoints(robot, motor)
    J = twist_jacobian(robot, motor, P, basis)  # (N, 6, k)
    if points is None or not np.any(points.target >= 0):
        xyz = tool_points(poses) if points is None else _moved(poses, points.xyz)
        # a spatial twist (v, w) moves a point p by v + w x p = v - p^ w
        D = J[:, None, :3, :] - so3_hat(xyz) @ J[:, None, 3:, :]
    else:
        X = robot.target_offsets()[points.target]  # (P, 4, 4): index -1 is the tool itself
        frames = poses[:, None] @ X[None]  # (N, P, 4, 4)
        xyz = (frames[..., :3, :3] @ points.xyz[None, :, :, None])[..., 0] + frames[..., :3, 3]
        Jp = np.repeat(J[:, None], len(points.target), axis=1)  # (N, P, 6, k)
        on = points.target >= 0
        # a target's right update moves its frame by the spatial twist Ad(g X) eps
        Jp[:, on] += adjoint_from_transform(frames[:, on]) @ basis.target[points.target[on]][None]
        D = Jp[..., :3, :] - so3_hat(xyz) @ Jp[..., 3:, :]
    B = robot.base  # into the measurement frame, where forward_kinematics puts the poses
    return xyz @ B[:3, :3].T + B[:3, 3], B[:3, :3] @ D


def _moved(poses: NDArray[np.float64], xyz: NDArray[np.float64]) -> NDArray[np.float64]:
    """Points of the tool frame (P, 3) under tool poses (N, 4, 4), shape (N, P, 3)."""
    return (poses[:, None, :3, :3] @ xyz[None, :, :, None])[..., 0] + poses[:, None, :3, 3]


def sampled_max_errors(
    robot: Robot,
    motor: NDArray[np.float64],
    basis: StepBasis,
    factor: NDArray[np.float64],
    draws: NDArray[np.float64],
    reference: NDArray[np.float64] | None = None,
    points: Points | None = None,
) -> NDArray[np.float64]:
    """The paper's metric (max over poses and points, mm) of ``robot`` moved by
    ``factor @ draws[:, s]`` for every draw ``s``, to first order.

    Parameters
    ----------
    motor : ndarray, shape (N, n)
        Verification configurations.
    factor : ndarray, shape (k, r)
        A factor of the parameters' covariance, ``C = factor @ factor.T``.
    draws : ndarray, shape (r, S)
        Standard normal draws.
    reference : ndarray, shape (N, 4, 4), optional
        The actual robot's tool poses at ``motor``; the bias ``robot - actual`` is added
        (None: the robot is the actual one; with the paper's tool points only).
    points : Points, optional
        The points to judge (the paper's four tool points by default).

    Returns
    -------
    ndarray, shape (S,)
    """
    xyz, D = tool_point_jacobian(robot, motor, basis, points)
    A = D.reshape(-1, D.shape[-1]) @ factor  # (N * 4 * 3, r)
    bias = np.zeros(A.shape[0])
    if reference is not None:
        bias = (xyz - tool_points(reference)).reshape(-1)
    out = np.empty(draws.shape[1])
    for s in range(0, draws.shape[1], _DRAWS_PER_BLOCK):
        block = slice(s, min(draws.shape[1], s + _DRAWS_PER_BLOCK))
        moved = (A @ draws[:, block] + bias[:, None]).reshape(-1, 3, block.stop - block.start)
        out[block] = np.sqrt(np.einsum("pas,pas->ps", moved, moved)).max(axis=0)
    return out
