"""The calibration problem as plain data, and the cost every method minimises.

Cost (the negative log-likelihood under Gaussian noise): for each pose, the residual
moved to the tool origin, position divided by ``sigma_p`` and orientation by ``sigma_o``,

.. math:: r_k = \\left[\\frac{p_k(\\text{model}) - p_k}{\\sigma_p},\\;
          \\frac{\\log(R_k(\\text{model}) R_k^T)^\\vee}{\\sigma_o}\\right],
          \\qquad \\text{cost} = \\tfrac12 \\sum_k |r_k|^2,

the negative log-likelihood under the noise model; position-only poses contribute their
position part only.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from casadical.data.instruments import contacts_at
from casadical.data.measurements import Measurements, NoiseModel, oriented_point_rows, row_poses, row_targets
from casadical.errors import CalibrationError
from casadical.kinematics.lie import rotvec_from_rotation
from casadical.kinematics.model import Relation, Robot
from casadical.unknowns import Unknowns

LARGE_POSES = 10_000
"""From this many poses long work says what it is doing (INFO, ``casadical`` logger): the
front end each solve it starts, the explicit method when IPOPT starts iterating."""

__all__ = ["Problem", "cost", "row_poses", "row_targets", "weighted_residuals"]


@dataclass(frozen=True, eq=False)
class Repeats:
    """Rows that measure one configuration several times (the same target at readings
    equal within :data:`~casadical.data.measurements.REPEAT_TOLERANCE`), counted as what
    they are: one configuration, whose mean carries its model error.

    A measurement's stated noise (variance 1 in the weighted residuals) splits into the part
    repeats share, ``tau^2 = max(0, 1 - s^2)``, and the part that averages out over repeats,
    ``s^2``, the pooled spread of the repeats about their mean (the repeatability, in units
    of the stated noise). The mean of a configuration's ``R`` rows then has variance
    ``v = tau^2 + s^2 / R``, and each of its rows weighs ``1 / (R v)`` in the cost: a file
    passed twice (``s = 0``) counts as the file once, independent repeats at the stated noise
    (``s = 1``) as the rows they are. Repeats that spread significantly more than the stated
    noise (``excess``) break it themselves: their rows then count as independent rows at the
    stated noise, as they would without grouping, and the fit test says what they show.

    Attributes
    ----------
    group : ndarray of int, shape (N,)
        Each row's configuration, numbered 0 to G - 1.
    count : ndarray of int, shape (G,)
        Rows per configuration.
    spread : float
        ``s^2``; 1 until it is estimated from the residuals of a fit.
    excess : bool
        ``s^2`` is significantly above 1.
    """

    group: NDArray[np.int_]
    count: NDArray[np.int_]
    spread: float = 1.0
    excess: bool = False

    @property
    def configurations(self) -> int:
        """Number of configurations G."""
        return int(self.count.size)

    def mean_variance(self) -> NDArray[np.float64]:
        """``v`` per configuration, shape (G,)."""
        s2 = min(float(self.spread), 1.0)  # beyond the stated noise: rows as independent rows
        return max(0.0, 1.0 - s2) + s2 / self.count

    def row_weights(self) -> NDArray[np.float64]:
        """``1 / (R v)`` per row, shape (N,)."""
        return 1.0 / (self.count * self.mean_variance())[self.group]

    def means(self, values: NDArray[np.float64], counted: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
        """Per configuration the mean of ``values`` (N, ...) over its (counted) rows;
        configurations with no counted row are zero."""
        keep = np.ones(self.group.size, bool) if counted is None else counted
        sums = np.zeros((self.configurations,) + values.shape[1:])
        np.add.at(sums, self.group[keep], values[keep])
        n = np.bincount(self.group[keep], minlength=self.configurations)
        return sums / np.maximum(n, 1).reshape((-1,) + (1,) * (values.ndim - 1))


@dataclass(frozen=True, eq=False, kw_only=True)
class Problem:
    """A calibration problem: start model, data, noise, and what to calibrate.

    Attributes
    ----------
    nominal : Robot
        The model to start from; its structure (joint types, relations) is kept.
    data : Measurements
    noise : NoiseModel
        Standard deviations that weigh the residuals.
    unknowns : Unknowns
        What the fit solves for beside the axes, the tool and the targets, and which
        coordinates it holds at their start values.
    relations : tuple of Relation
        The relations a constrained method keeps; by default the nominal model's.
    weights : ndarray, shape (N,), optional
        Per-row weights of the cost (a robust loss' reweighting); all 1 by default.
    repeats : Repeats, optional
        Rows that repeat a configuration, and how they are counted; their row weights
        multiply ``weights`` in the cost (:attr:`cost_weights`).
    given : Robot, optional
        The model as the user gave it (in the base frame), which a solve that starts from
        an earlier fit (``nominal``) is still judged against: its size, its axes'
        directions (:attr:`drawing`; None: ``nominal``).
    """

    nominal: Robot
    data: Measurements
    noise: NoiseModel = field(default_factory=NoiseModel)
    unknowns: Unknowns = field(default_factory=Unknowns)
    relations: tuple[Relation, ...] | None = None
    weights: NDArray[np.float64] | None = None
    repeats: Repeats | None = None
    given: Robot | None = None

    def __post_init__(self) -> None:
        if self.weights is not None and np.shape(self.weights) != (self.data.n_poses,):
            raise CalibrationError(f"weights: shape {np.shape(self.weights)}, expected ({self.data.n_poses},)")
        if self.data.target_names:
            self.nominal.target_index(self.data.target_names)  # every named target is declared
            bad = oriented_point_rows(self.nominal, self.data)
            if bad.size:
                raise CalibrationError(
                    f"measurements: {bad.size} rows give an orientation for point target "
                    f"{self.data.target_names[self.data.target[bad[0]]]!r} (first: row {bad[0]}): a point has none "
                    "(leave it out, or declare the target a frame)"
                )
        if self.data.n_joints != self.nominal.n:
            raise CalibrationError(
                f"measurements: {self.data.n_joints} joint readings per pose, the model has {self.nominal.n} joints"
            )
        if self.noise.position_mm <= 0 or self.noise.orientation_rad <= 0:
            raise CalibrationError("noise: both standard deviations must be > 0 to weigh the residuals")
        if not isinstance(self.unknowns, Unknowns):
            raise CalibrationError(f"unknowns: expected Unknowns, got {type(self.unknowns).__name__}")
        self.unknowns.check(self.nominal)
        if self.relations is None:
            object.__setattr__(self, "relations", self.nominal.relations)

    def replace(self, **changes: object) -> Problem:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    @property
    def drawing(self) -> Robot:
        """The model as given (:attr:`given`, else :attr:`nominal`): a second solve from the
        first's fit compared its size with that fit's, and positions in metres measured
        twice a configuration were calibrated ``ok``, the robot a thousand times small."""
        return self.nominal if self.given is None else self.given

    @property
    def hold(self) -> frozenset[str]:
        """The coordinates held at their start values (``unknowns.hold``)."""
        return self.unknowns.hold

    def coordinate_names(self) -> list[str]:
        """The Adjoint-error coordinates of this problem's start model."""
        return self.unknowns.coordinate_names(self.nominal)

    @property
    def cost_weights(self) -> NDArray[np.float64] | None:
        """Per-row weights of the cost: the robust loss' times the repeats' (None: all 1)."""
        if self.repeats is None:
            return self.weights
        w = self.repeats.row_weights()
        return w if self.weights is None else w * self.weights

    @property
    def n_residuals(self) -> int:
        """Number of scalar residuals that carry information about the robot (repeats of a
        configuration count as one; the unknowns of the instruments' geometry, fitted with
        every model, are taken off)."""
        k = self.data.components
        taken = sum(i.unknowns for i, rows in zip(self.data.instruments, self.data.instrument_rows()) if rows.size)
        if self.repeats is not None:
            first = np.unique(self.repeats.group, return_index=True)[1]
            return int(k[first].sum()) - taken
        return int(k.sum()) - taken


def weighted_residuals(
    robot: Robot,
    data: Measurements,
    noise: NoiseModel,
    poses: NDArray[np.float64] | None = None,
    weights: NDArray[np.float64] | None = None,
    geometries: list[NDArray[np.float64]] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted residuals (N, 6) of a model, and the orientation errors' rotation vectors
    (N, 3) (model minus measured, spatial), which the Jacobian needs.

    ``poses`` are the tool poses (computed when not given); each row's target offset is
    applied here. ``weights`` (N,) multiply each row's squared residual. A contact row's
    residual fills its first components (:mod:`casadical.data.instruments`), its
    instrument's geometry fitted to its rows at this model (``geometries``: given per
    instrument instead).
    """
    g = row_poses(robot, data, poses)
    dp = (g[:, :3, 3] - data.position) @ noise.position_whitening().T
    phi = rotvec_from_rotation(g[:, :3, :3] @ np.swapaxes(data.rotation, 1, 2))
    phi = np.where(data.has_orientation[:, None], phi, 0.0)
    r = np.concatenate([dp, phi @ noise.orientation_whitening().T], 1)
    if weights is not None:
        r = r * np.sqrt(weights)[:, None]
    if data.contacts:
        # a contact row's residual in its first components (the instrument's geometry
        # fitted at this model), the others zero
        for c in contacts_at(data.instruments, data.instrument_rows(), g, weights, geometries, data.position):
            r[c.rows] = 0.0
            r[c.rows, : c.residuals.shape[1]] = c.residuals
            if c.partners is not None:
                r[c.partners] = 0.0
    return r, phi


def cost(robot: Robot, problem: Problem) -> float:
    """``0.5 * sum |r|^2`` of a model on a problem's data."""
    r, _ = weighted_residuals(robot, problem.data, problem.noise, weights=problem.cost_weights)
    return 0.5 * float(np.sum(r * r))
