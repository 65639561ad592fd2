"""Measured (or simulated) tool poses, sampling of configurations, and the noise model.

A :class:`Measurements` holds, for N poses, the motor readings the controller reports and
the measured tool position (mm) and orientation. Laser trackers measure position only:
such rows have ``has_orientation = False`` and count for position only.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.data.instruments import MEASURED_DISTANCE, Instrument, contact_residuals, moved_instrument, touching
from casadical.errors import CalibrationError
from casadical.kinematics.lie import rotation_from_rotvec
from casadical.kinematics.model import Robot

POSITION_UNITS: dict[str, tuple[float, str]] = {
    "mm": (1.0, "millimetres"),
    "m": (1000.0, "metres"),
    "cm": (10.0, "centimetres"),
    "um": (1e-3, "micrometres"),
    "in": (25.4, "inches"),
}
"""The units measured positions may be given in: (millimetres per unit, name)."""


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
    target : ndarray of int, shape (N,)
        Which target each row measured: an index into ``target_names``, or -1 for the
        tool origin (the default). Rows with equal readings are one pose measured at
        several targets.
    target_names : tuple of str
        Names of the model's targets that the rows refer to.
    payload : ndarray, shape (N,), or None
        Payload mass per row, kg (a robot with a compliance deflects under it); None
        when the data do not say (no payload).
    instrument : ndarray of int, shape (N,), or None
        Per row, the index in ``instruments`` of the instrument it touched (a contact row:
        its position and orientation cells are not read), or -1 for a measured pose.
    instruments : tuple of Instrument
        The instruments the contact rows refer to (:mod:`casadical.data.instruments`).
    position_unit : str
        The unit the positions were given in (a key of :data:`POSITION_UNITS`), before
        they were converted to the millimetres every array here holds: what a mistaken
        unit is named against.
    """

    motor: NDArray[np.float64]
    position: NDArray[np.float64]
    rotation: NDArray[np.float64]
    has_orientation: NDArray[np.bool_]
    target: NDArray[np.int_] | None = None
    target_names: tuple[str, ...] = ()
    payload: NDArray[np.float64] | None = None
    instrument: NDArray[np.int_] | None = None
    instruments: tuple[Instrument, ...] = ()
    position_unit: str = "mm"

    def __post_init__(self) -> None:
        N = self.motor.shape[0]
        if self.position_unit not in POSITION_UNITS:
            raise CalibrationError(
                f"measurements.position_unit: expected one of {', '.join(POSITION_UNITS)}, got {self.position_unit!r}"
            )
        if self.target is None:
            object.__setattr__(self, "target", np.full(N, -1, dtype=int))
        if self.instrument is not None:
            ins = np.asarray(self.instrument, dtype=int).reshape(-1)
            if ins.shape != (N,) or (N and (ins.min() < -1 or ins.max() >= len(self.instruments))):
                raise CalibrationError(f"measurements.instrument: expected {N} indices into the instruments, or -1")
            object.__setattr__(self, "instrument", ins)
            if np.any(self.has_orientation[ins >= 0]):
                raise CalibrationError("measurements: a contact row has no orientation")
        if self.payload is not None:
            pl = np.asarray(self.payload, dtype=float).reshape(-1)
            if pl.shape != (N,) or not np.all(np.isfinite(pl)) or np.any(pl < 0):
                raise CalibrationError(f"measurements.payload: expected {N} finite masses >= 0 (kg)")
            object.__setattr__(self, "payload", pl)
        shapes = {
            "position": (self.position.shape, (N, 3)),
            "rotation": (self.rotation.shape, (N, 3, 3)),
            "has_orientation": (self.has_orientation.shape, (N,)),
            "target": (self.target.shape, (N,)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise CalibrationError(f"measurements.{name}: shape {got}, expected {want}")
        if N and (self.target.min() < -1 or self.target.max() >= len(self.target_names)):
            raise CalibrationError("measurements.target: an index outside target_names")

    @property
    def n_poses(self) -> int:
        """Number of poses N."""
        return self.motor.shape[0]

    @property
    def n_joints(self) -> int:
        """Number of joint readings per pose."""
        return self.motor.shape[1]

    @property
    def contacts(self) -> bool:
        """True when some row is a contact with an instrument."""
        return self.instrument is not None and bool(np.any(self.instrument >= 0))

    @property
    def contacts_only(self) -> bool:
        """True when every row is an instrument's (no measured pose places the robot: its
        place is a gauge the instruments' unknown geometry takes)."""
        return self.instrument is not None and bool(np.all(self.instrument >= 0)) and self.n_poses > 0

    @property
    def components(self) -> NDArray[np.int_]:
        """Residual components per row, shape (N,): 6 for a pose, 3 for a position, an
        instrument's own for a contact (1 on a plane or a sphere, 3 at a point)."""
        k = 3 + 3 * self.has_orientation.astype(int)
        if not self.contacts:
            return k
        per = np.array([i.components for i in self.instruments] + [0])
        out = np.where(self.instrument >= 0, per[self.instrument], k)
        for g, inst in enumerate(self.instruments):
            if inst.kind == "length":
                out[np.flatnonzero(self.instrument == g)[1::2]] = 0  # a pair's residual is on its first row
        return out

    def camera_rows(self) -> NDArray[np.bool_]:
        """Which rows are a camera's (N,): their position cells hold a pixel and a board point."""
        if not self.contacts:
            return np.zeros(self.n_poses, bool)
        return np.array([i.kind == "camera" for i in self.instruments] + [False])[self.instrument]

    @property
    def sees_orientation(self) -> bool:
        """True when some row sees the tool's orientation: a measured orientation, or a
        camera's image (which sees the camera's or the board's whole pose)."""
        if self.has_orientation.any():
            return True
        return any(i.kind == "camera" and rows.size for i, rows in zip(self.instruments, self.instrument_rows()))

    def instrument_rows(self) -> list[NDArray[np.int_]]:
        """The rows of each instrument (empty without contacts)."""
        if not self.contacts:
            return [np.zeros(0, int) for _ in self.instruments]
        return [np.flatnonzero(self.instrument == g) for g in range(len(self.instruments))]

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
        """The measurements of some rows."""
        return Measurements(
            self.motor[index],
            self.position[index],
            self.rotation[index],
            self.has_orientation[index],
            self.target[index],
            self.target_names,
            None if self.payload is None else self.payload[index],
            None if self.instrument is None else self.instrument[index],
            self.instruments,
            self.position_unit,
        )

    def with_frame(self, T: NDArray[np.float64]) -> Measurements:
        """The same measurements expressed in another frame: ``T @ pose`` for every row, and
        the instruments' known geometry moved with them."""
        moved = self.position @ T[:3, :3].T + T[:3, 3]
        cams = self.camera_rows()
        moved[cams] = self.position[cams]  # a camera row's cells are its pixel and board point
        return dataclasses.replace(
            self,
            position=moved,
            rotation=T[:3, :3] @ self.rotation,
            instruments=tuple(moved_instrument(i, T) for i in self.instruments),
        )

    def payloads_spread(self, n: int) -> NDArray[np.float64] | None:
        """``n`` payloads in the data's proportions, spread evenly over its rows (None without
        a payload column): generic data of this kind carry the payloads the data carry, in
        whatever order the rows came (a block of loaded rows at the end included)."""
        if self.payload is None:
            return None
        return self.payload[(np.arange(n) * self.payload.size) // n]

    def pose_groups(self) -> NDArray[np.int_]:
        """A pose number per row: rows with equal readings (and payloads) are one pose
        (several targets measured at one configuration), numbered in order of first
        appearance."""
        key = self.motor if self.payload is None else np.column_stack([self.motor, self.payload])
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(np.argsort(first))
        return order[inverse.reshape(-1)]

    @property
    def uses_targets(self) -> bool:
        """True when some row names a target."""
        return bool(np.any(self.target >= 0))


REPEAT_TOLERANCE = (1e-3, 1e-2)
"""Joint values (rad, mm for a prismatic joint) within which two rows of the same target
measure one configuration: a controller's encoder jitter on a repeated pose (about 1e-5
rad) is far inside it, and poses that close are one configuration for a calibration (the
tool moves by about 1 mm at 1 m)."""


def repeat_groups(
    robot: Robot, data: Measurements, tolerance: tuple[float, float] = REPEAT_TOLERANCE
) -> NDArray[np.int_]:
    """A configuration number per row: rows of the same target whose joint values are all
    within ``tolerance`` of each other's (directly or through other rows) measure one
    configuration, numbered in order of first appearance, shape (N,)."""
    return groups_by_readings(data, robot.commanded(data.motor), robot.rotational, tolerance)


def groups_by_readings(
    data: Measurements,
    q: NDArray[np.float64] | None = None,
    rotational: tuple[bool, ...] | None = None,
    tolerance: tuple[float, float] = REPEAT_TOLERANCE,
    by_target: bool = True,
) -> NDArray[np.int_]:
    """:func:`repeat_groups` from joint values ``q`` (default: the readings) and the
    joints' kinds (default: all rotational), without a model; ``by_target=False``: the
    rows of every target at one configuration together (a configuration, whatever
    reflector a row measures)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    q = data.motor if q is None else q
    rot = (True,) * data.n_joints if rotational is None else rotational
    scale = np.array([tolerance[0] if r else tolerance[1] for r in rot])
    # one tree per target (and payload): rows of different targets are never one
    # configuration's repeats
    pl = np.zeros(data.n_poses) if data.payload is None else data.payload
    target = data.target[:, None] + 1.0 if by_target else np.zeros((data.n_poses, 1))
    # an instrument's rows are never another's repeats (a wire sensor and an interferometer
    # read at one configuration); a camera's rows of one image are its board points, each its
    # own, as a target's; a length's pairs each their own (pairs from one reference pose
    # share their first rows' readings, not their measurement)
    feature = np.zeros((data.n_poses, 1))
    if by_target and data.contacts:
        touch = data.instrument >= 0
        feature[touch, 0] = 1.0 + data.instrument[touch] * 1e7
        cams = data.camera_rows()
        feature[cams, 0] += data.position[cams, 2]
        for inst, rows in zip(data.instruments, data.instrument_rows()):
            if inst.kind == "length":
                feature[rows, 0] += 1 + np.arange(rows.size) // 2
    coords = np.concatenate([q / scale, 1e6 * target, 1e6 * feature, 1e9 * pl[:, None]], axis=1)
    pairs = cKDTree(coords).query_pairs(1.0, p=np.inf, output_type="ndarray")
    n = data.n_poses
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else None
    labels = np.arange(n) if graph is None else connected_components(graph, directed=False)[1]
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))
    return order[inverse.reshape(-1)]


def row_targets(robot: Robot, data: Measurements) -> NDArray[np.int_]:
    """Per row, the index of its target in ``robot.targets`` (-1: the tool origin)."""
    if not data.target_names:
        return data.target
    index = robot.target_index(data.target_names)
    lookup = np.array([index[nm] for nm in data.target_names] + [-1])
    return lookup[data.target]


def row_poses(robot: Robot, data: Measurements, poses: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """The modelled pose of what each row measured: the tool pose times the row's target
    offset, shape (N, 4, 4)."""
    g = robot.forward_kinematics(data.motor, data.payload) if poses is None else poses
    if not data.uses_targets:
        return g
    return g @ robot.resolved().target_offsets()[row_targets(robot, data)]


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


MIN_NOISE = 1e-9
"""The smallest per-axis standard deviation (mm or rad): below it the weights overflow."""

MAX_NOISE = 1000.0
"""The largest (mm or rad)."""


@dataclass(frozen=True)
class NoiseModel:
    """Gaussian measurement noise: ``p + N(0, s_p^2 I)``, ``R exp(N(0, s_o^2 I)^)``.

    Attributes
    ----------
    position_mm : float
        Standard deviation of each position component, mm.
    orientation_rad : float
        Standard deviation of each component of the body-side rotation vector, rad.
    position_axes_mm : (float, float, float), optional
        Per-axis standard deviations where the instrument states them (a tracker is
        less precise across the beam than along it); they replace ``position_mm``.
    orientation_axes_rad : (float, float, float), optional
        Per-axis standard deviations of the rotation error about the same axes (a
        camera turns a target about its line of sight less precisely than across it);
        they replace ``orientation_rad``, and the error is then the spatial rotation
        vector's, in those axes.
    axes : tuple of 9 floats, optional
        The directions of those axes (columns of a rotation, row-major) in the frame of
        the data; the identity (the measurement frame's own axes) by default.
    """

    position_mm: float = 0.02
    orientation_rad: float = 0.0002
    position_axes_mm: tuple[float, float, float] | None = None
    axes: tuple[float, ...] | None = None
    orientation_axes_rad: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("position_mm", "orientation_rad"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise CalibrationError(f"noise {name}: expected a finite value >= 0, got {v}")
        for per_axis, scalar in (("position_axes_mm", "position_mm"), ("orientation_axes_rad", "orientation_rad")):
            if getattr(self, per_axis) is None:
                continue
            s = tuple(float(x) for x in getattr(self, per_axis))
            if len(s) != 3 or not all(np.isfinite(x) and MIN_NOISE <= x <= MAX_NOISE for x in s):
                raise CalibrationError(
                    f"noise {per_axis}: expected three standard deviations from {MIN_NOISE:g} to {MAX_NOISE:g}, got "
                    f"{', '.join(f'{x:g}' for x in s)}"
                )
            object.__setattr__(self, per_axis, s)
            # the scalar stands for the whole where one number is needed (a summary)
            object.__setattr__(self, scalar, float(np.sqrt(np.mean(np.square(s)))))

    @property
    def anisotropic(self) -> bool:
        """True when per-axis position noise is given."""
        return self.position_axes_mm is not None

    def _axes(self) -> NDArray[np.float64]:
        return np.eye(3) if self.axes is None else np.array(self.axes, dtype=float).reshape(3, 3)

    def orientation_whitening(self) -> NDArray[np.float64]:
        """``So`` (3, 3) with ``So phi`` the rotation error ``phi`` in units of the noise."""
        if self.orientation_axes_rad is None:
            return np.eye(3) / self.orientation_rad
        return np.diag(1.0 / np.array(self.orientation_axes_rad)) @ self._axes().T

    def position_whitening(self) -> NDArray[np.float64]:
        """``S`` (3, 3) with ``S e`` the position error ``e`` in units of the noise."""
        if self.position_axes_mm is None:
            return np.eye(3) / self.position_mm
        return np.diag(1.0 / np.array(self.position_axes_mm)) @ self._axes().T

    def rotated(self, R: NDArray[np.float64]) -> NoiseModel:
        """The same noise seen from data moved by the rotation ``R`` (``e -> R e``)."""
        if self.position_axes_mm is None and self.orientation_axes_rad is None:
            return self
        return dataclasses.replace(self, axes=tuple((R @ self._axes()).reshape(-1).tolist()))


def simulate(
    robot: Robot,
    motor: NDArray[np.float64],
    noise: NoiseModel | None = None,
    rng: np.random.Generator | None = None,
    targets: tuple[str, ...] = (),
    payload: NDArray[np.float64] | float | None = None,
) -> Measurements:
    """Measurements of ``robot`` at the given motor readings, with optional noise.

    With ``targets`` (names of the robot's targets), each configuration is measured at
    every target, in turn (rows ``pose * len(targets) + k``); point targets give
    position-only rows. ``payload`` (kg, one per configuration or one for all) is
    recorded in the rows and deflects a robot with a compliance.
    """
    motor = np.atleast_2d(np.asarray(motor, dtype=float))
    pl = None if payload is None else np.broadcast_to(np.asarray(payload, dtype=float), (motor.shape[0],)).copy()
    poses = robot.forward_kinematics(motor, pl)
    if targets:
        robot = robot.resolved()
        index = robot.target_index(tuple(targets))
        X = np.array([robot.targets[index[nm]].offset for nm in targets])
        frame = np.array([robot.targets[index[nm]].frame for nm in targets])
        k = len(targets)
        poses = (poses[:, None] @ X[None]).reshape(-1, 4, 4)
        m = Measurements(
            np.repeat(motor, k, axis=0),
            poses[:, :3, 3].copy(),
            poses[:, :3, :3].copy(),
            np.tile(frame, motor.shape[0]),
            np.tile(np.arange(k), motor.shape[0]),
            tuple(targets),
            None if pl is None else np.repeat(pl, k),
        )
    else:
        m = dataclasses.replace(Measurements.from_poses(motor, poses), payload=pl)
    if noise is None or (noise.position_mm == 0 and noise.orientation_rad == 0):
        return m
    if rng is None:
        raise CalibrationError("simulate: noise needs a random generator (rng)")
    N = m.n_poses
    dp = rng.normal(0.0, noise.position_mm, size=(N, 3))
    if noise.anisotropic:  # S e = z with z standard normal
        dp = rng.normal(size=(N, 3)) @ np.linalg.inv(noise.position_whitening()).T
    if noise.orientation_axes_rad is not None:  # spatial: So phi = z with z standard normal
        phi = rng.normal(size=(N, 3)) @ np.linalg.inv(noise.orientation_whitening()).T
        return dataclasses.replace(m, position=m.position + dp, rotation=rotation_from_rotvec(phi) @ m.rotation)
    dr = rng.normal(0.0, noise.orientation_rad, size=(N, 3))
    return dataclasses.replace(m, position=m.position + dp, rotation=m.rotation @ rotation_from_rotvec(dr))


def simulate_contacts(
    robot: Robot,
    placed: list[tuple[Instrument, NDArray[np.float64]]],
    per: int,
    pick: np.random.Generator,
    rng: np.random.Generator | None = None,
    reach_mm: float = 300.0,
):
    """Measurements of ``per`` contacts with each instrument of ``placed`` (an instrument and
    its true geometry): random configurations in the ranges whose tool origin is within
    ``reach_mm`` of it (drawn by ``pick``), moved to touch it (:func:`touching`, with the
    instrument's noise drawn by ``rng`` when given).

    Raises
    ------
    CalibrationError
        When fewer than ``per`` configurations reach an instrument.
    """
    motors = []
    for inst, geo in placed:
        q = sample_configurations(robot, max(8000, 200 * per), pick)
        near = np.abs(contact_residuals(inst, geo, robot.forward_kinematics(q)[:, :3, 3])[0]).max(axis=1) < reach_mm
        starts, reached = q[near], []
        for s in range(0, len(starts), 4 * per):  # batches, until enough reach it
            reached.append(touching(robot, starts[s : s + 4 * per], inst, geo, rng=rng))
            if sum(len(x) for x in reached) >= per:
                break
        m = np.concatenate(reached)[:per] if reached else np.zeros((0, robot.n))
        if len(m) < per:
            raise CalibrationError(f"instrument {inst.name!r}: {len(m)} of {per} configurations reach it")
        motors.append(m)
    return contact_rows([i for i, _ in placed], motors)


def contact_rows(instruments: list[Instrument], motors: list[NDArray[np.float64]]) -> Measurements:
    """Contact rows of each instrument at its configurations ``motors[g]`` (M_g, n), in turn
    (a contact's row carries its configuration and instrument only)."""
    motor = np.concatenate(motors)
    N = len(motor)
    return Measurements(
        motor,
        np.zeros((N, 3)),
        np.broadcast_to(np.eye(3), (N, 3, 3)).copy(),
        np.zeros(N, bool),
        instrument=np.repeat(np.arange(len(motors)), [len(m) for m in motors]),
        instruments=tuple(instruments),
    )


def readings_warnings(model: Robot, data: Measurements) -> list[str]:
    """What the readings suggest about their unit, in words (empty when nothing): joint
    values far outside the model's ranges (a wrong unit, not a tight range), or a joint
    whose range lies within +-pi reading beyond pi (degrees read as radians)."""
    out = []
    q = model.joint_values(data.motor)
    lo, hi = model.ranges[:, 0], model.ranges[:, 1]
    margin = 0.25 * (hi - lo)
    outside = np.any((q < lo - margin) | (q > hi + margin), axis=1)
    if outside.any():
        out.append(
            f"measurements: {int(outside.sum())} of {data.n_poses} poses have joint values outside the "
            "model's joint ranges (by more than a quarter of a range); are the readings in the model's units?"
        )
    # small motions in degrees stay within a quarter of a range, but no joint whose range
    # lies within +-pi reads beyond pi in radians
    rotational = np.array([j.rotational for j in model.joints])
    within_pi = rotational & (np.abs(model.ranges).max(axis=1) <= np.pi * (1 + 1e-9))
    beyond = within_pi & (np.abs(q).max(axis=0, initial=0.0) > np.pi * (1 + 1e-9))
    if beyond.any() and not outside.any():
        joints = ", ".join(f"{i + 1} (up to {np.abs(q[:, i]).max():.3g})" for i in np.flatnonzero(beyond))
        out.append(
            f"measurements: joint {joints} reads beyond pi while its range lies within +-pi: are the readings in "
            "degrees (--joint-unit deg)?"
        )
    return out


def oriented_point_rows(model: Robot, data: Measurements) -> NDArray[np.int_]:
    """Rows (0-based) that give an orientation for a target the model declares a point
    (a reflector has none): a mistake of the file, never data to fit."""
    if not data.target_names:
        return np.zeros(0, int)
    index = model.target_index(data.target_names)
    points = np.array([not model.targets[index[nm]].frame for nm in data.target_names])
    return np.flatnonzero(data.has_orientation & (data.target >= 0) & points[np.maximum(data.target, 0)])


def simulate_images(
    robot: Robot,
    motor: NDArray[np.float64],
    inst: Instrument,
    fixed: NDArray[np.float64],
    rng: np.random.Generator | None = None,
    min_points: int = 6,
) -> Measurements:
    """A camera's rows (:mod:`casadical.data.camera`): at each configuration of ``motor``
    (M, n), every board point in front of the camera and inside its image, its pixel
    projected by ``robot`` with the ``fixed`` pose (4, 4: the board's for a camera on the
    flange, the camera's for a fixed one), and with ``rng`` the camera's noise (pixels)
    added; configurations whose image shows fewer than ``min_points`` points, or a planar
    board turned more than the camera's ``max_view_deg`` from the line of sight, are left out."""
    from casadical.data.camera import camera_and_board, projected, view_angle_deg

    cam = inst.camera
    frames = robot.forward_kinematics(motor)
    P = len(cam.board)
    motors, cells = [], []
    for m, F in zip(motor, frames):
        C, B = camera_and_board(cam, F[None], fixed)
        if view_angle_deg(cam, C, B)[0] > cam.max_view_deg:
            continue
        x = (cam.board @ B[0, :3, :3].T + B[0, :3, 3] - C[0, :3, 3]) @ C[0, :3, :3]
        front = x[:, 2] > 1.0
        uv = np.full((P, 2), -1.0)
        uv[front] = projected(cam, x[front])[0]
        if rng is not None:
            uv[front] += rng.normal(0.0, inst.noise_mm, (int(front.sum()), 2))
        w, h = cam.size
        seen = front & (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
        if seen.sum() < min_points:
            continue
        idx = np.flatnonzero(seen)
        motors.append(np.repeat(m[None], idx.size, 0))
        cells.append(np.column_stack([uv[idx], idx]))
    if not motors:
        raise CalibrationError(
            f"instrument {inst.name!r}: no configuration shows {min_points} board points within "
            f"{cam.max_view_deg:g} degrees of the line of sight"
        )
    motor_rows = np.concatenate(motors)
    N = len(motor_rows)
    return Measurements(
        motor_rows,
        np.concatenate(cells),
        np.broadcast_to(np.eye(3), (N, 3, 3)).copy(),
        np.zeros(N, bool),
        instrument=np.zeros(N, int),
        instruments=(inst,),
    )


def simulate_distances(
    robot: Robot,
    motor: NDArray[np.float64],
    inst: Instrument,
    pivot: NDArray[np.float64] | None = None,
    rng: np.random.Generator | None = None,
) -> Measurements:
    """Rows of an instrument that measures distances (:attr:`Instrument.measures_distance`)
    at the configurations ``motor`` (M, n), the tool origin's distance in each row's
    distance cell with the instrument's noise drawn by ``rng`` when given: a ``distance``
    sensor's from its ``pivot`` (3,) at every row; a measured ``length``'s between the two
    rows of each pair (M even, the rows in turn), on the pair's first row."""
    if not inst.measures_distance:
        raise CalibrationError(f"instrument {inst.name!r}: its rows state no distance")
    motor = np.atleast_2d(np.asarray(motor, dtype=float))
    data = contact_rows([inst], [motor])
    p = robot.forward_kinematics(motor)[:, :3, 3]
    if inst.kind == "distance":
        d = np.linalg.norm(p - np.asarray(pivot, float), axis=1)
        rows = np.arange(len(p))
    else:
        if len(p) % 2:
            raise CalibrationError(f"instrument {inst.name!r}: {len(p)} rows; a length's rows come in pairs")
        d = np.linalg.norm(p[0::2] - p[1::2], axis=1)
        rows = np.arange(0, len(p), 2)
    if rng is not None:
        d = d + rng.normal(0.0, inst.noise_mm, d.shape)
    data.position[rows, MEASURED_DISTANCE] = d
    return data


def simulate_lengths(
    robot: Robot,
    inst: Instrument,
    pairs: int,
    pick: np.random.Generator,
    rng: np.random.Generator | None = None,
) -> Measurements:
    """A length bar's rows (``inst.kind == "length"``): ``pairs`` placements, each a random
    configuration in the ranges and one near another random one whose tool origin is the
    bar's length from the first's (:func:`touching` on the sphere about the first point, with
    the bar's noise drawn by ``rng`` when given), the two rows in turn."""
    motors = []
    sphere = Instrument("end", "sphere", inst.noise_mm, radius=inst.radius)
    while len(motors) < 2 * pairs:
        a = sample_configurations(robot, 1, pick)
        p = robot.forward_kinematics(a)[0, :3, 3]
        b = touching(robot, sample_configurations(robot, 16, pick), sphere, np.r_[p, inst.radius], rng=rng)
        if len(b):
            motors += [a[0], b[0]]
    N = len(motors)
    return Measurements(
        np.array(motors),
        np.zeros((N, 3)),
        np.broadcast_to(np.eye(3), (N, 3, 3)).copy(),
        np.zeros(N, bool),
        instrument=np.zeros(N, int),
        instruments=(inst,),
    )
