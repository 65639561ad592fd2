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

import numpy as np
from numpy.typing import NDArray

from casadical.coordinates.jacobian import StepBasis, cumulative_adjoints, twist_jacobian
from casadical.data.metrics import tool_points
from casadical.kinematics.lie import so3_hat
from casadical.kinematics.model import Robot

_DRAWS_PER_BLOCK = 64
"""Draws evaluated together: bounds the (points, 3, draws) block to a few MB."""


def tool_point_jacobian(
    robot: Robot, motor: NDArray[np.float64], basis: StepBasis
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The tool points' positions and their derivatives with respect to ``delta``.

    Parameters
    ----------
    motor : ndarray, shape (N, n)

    Returns
    -------
    points : ndarray, shape (N, 4, 3), mm
        The images of :data:`~casadical.data.metrics.TOOL_POINTS_MM`, in the measurement frame
        (the robot's ``base``, as :meth:`~casadical.kinematics.model.Robot.forward_kinematics`).
    D : ndarray, shape (N, 4, 3, k)
    """
    P, poses = cumulative_adjoints(robot, motor)
    J = twist_jacobian(robot, motor, P, basis)  # (N, 6, k)
    points = tool_points(poses)
    # a spatial twist (v, w) moves a point p by v + w x p = v - p^ w
    D = J[:, None, :3, :] - so3_hat(points) @ J[:, None, 3:, :]
    B = robot.base  # into the measurement frame, where forward_kinematics puts the poses
    return points @ B[:3, :3].T + B[:3, 3], B[:3, :3] @ D


def sampled_max_errors(
    robot: Robot,
    motor: NDArray[np.float64],
    basis: StepBasis,
    factor: NDArray[np.float64],
    draws: NDArray[np.float64],
    reference: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The paper's metric (max over poses and tool points, mm) of ``robot`` moved by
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
        (None: the robot is the actual one).

    Returns
    -------
    ndarray, shape (S,)
    """
    points, D = tool_point_jacobian(robot, motor, basis)
    A = D.reshape(-1, D.shape[-1]) @ factor  # (N * 4 * 3, r)
    bias = np.zeros(A.shape[0])
    if reference is not None:
        bias = (points - tool_points(reference)).reshape(-1)
    out = np.empty(draws.shape[1])
    for s in range(0, draws.shape[1], _DRAWS_PER_BLOCK):
        block = slice(s, min(draws.shape[1], s + _DRAWS_PER_BLOCK))
        moved = (A @ draws[:, block] + bias[:, None]).reshape(-1, 3, block.stop - block.start)
        out[block] = np.sqrt(np.einsum("pas,pas->ps", moved, moved)).max(axis=0)
    return out
