"""The measurement frame and the targets: registration of the instrument's frame to the
robot, and the model the methods solve with.

Convention (how casadical fixes the robot's base frame). The base and the joint twists
are not separately identifiable: any rigid change of the base can be absorbed into the
twists and the tool. casadical calibrates in one fixed frame: the *registered frame*, the
rigid transform that best fits the start model's predicted points (and, where measured,
orientations) to the measurements, in closed form (Kabsch, :func:`rigid_fit`). The
calibrated file holds the joints and tool in that frame and the registration in
``[base]``. Because the registration is equivariant (data moved by ``T`` give a base moved
by ``T``), the data in the registered frame, and so every method's result, do not depend
on the frame the instrument measured in.

Targets. With rows that name targets, the tool frame and the targets' offsets are not
separately identifiable either: casadical holds the tool at its start value and
calibrates the targets' offsets (three per point, six per frame). Rows that name no target
measure the tool origin.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.data.measurements import Measurements, row_poses
from casadical.errors import CalibrationError
from casadical.kinematics.lie import invert_transform
from casadical.kinematics.model import Robot

_FRAME_ARM_MM = 100.0
"""Length of the arms of the pseudo-points that carry a measured orientation into the
registration (an orientation error of 1 mrad counts as 0.1 mm)."""


def rigid_fit(source: NDArray[np.float64], target: NDArray[np.float64]) -> NDArray[np.float64]:
    """The rigid transform ``T`` (4, 4) minimising ``sum |T source_k - target_k|^2``.

    Parameters
    ----------
    source, target : ndarray, shape (m, 3)
        Corresponding points, at least three not on one line.

    Raises
    ------
    CalibrationError
        When the points lie on a line (the rotation about it is undetermined).
    """
    cs, ct = source.mean(0), target.mean(0)
    H = (source - cs).T @ (target - ct)
    s = np.linalg.svd(source - cs, compute_uv=False)
    if s.size < 2 or s[1] <= 1e-9 * max(s[0], 1e-300):
        raise CalibrationError("registration: the points lie on a line; the frame's rotation is undetermined")
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    T = np.eye(4)
    T[:3, :3] = Vt.T @ D @ U.T
    T[:3, 3] = ct - T[:3, :3] @ cs
    return T


def _points(poses: NDArray[np.float64], full: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Each pose's origin, plus three arm points for the poses with an orientation."""
    pts = [poses[:, :3, 3]]
    for a in range(3):
        pts.append(poses[full, :3, 3] + _FRAME_ARM_MM * poses[full, :3, a])
    return np.concatenate(pts)


def registration(robot: Robot, data: Measurements, iterations: int = 20) -> NDArray[np.float64]:
    """The base frame in which ``robot`` best fits ``data`` (closed form).

    Targets given by their home position depend on the base: they are re-resolved and the
    fit repeated until it settles.

    Returns
    -------
    ndarray, shape (4, 4)
        The robot's base frame in the measurement frame.
    """
    measured = np.zeros_like(data.rotation, shape=(data.n_poses, 4, 4))
    measured[:, :3, :3], measured[:, :3, 3], measured[:, 3, 3] = data.rotation, data.position, 1.0
    dst = _points(measured, data.has_orientation)
    base = robot.base
    homes = any(t.home is not None for t in robot.targets)
    for _ in range(iterations if homes else 1):
        model = robot.replace(base=base).resolved().replace(base=np.eye(4))
        new = rigid_fit(_points(row_poses(model, data), data.has_orientation), dst)
        settled = np.abs(new - base).max() < 1e-12 * max(1.0, np.abs(new[:3, 3]).max())
        base = new
        if settled:
            break
    return base


@dataclass(frozen=True, eq=False)
class Framed:
    """A calibration's model and data in the robot's base frame.

    Attributes
    ----------
    robot : Robot
        The start model with an identity base and only the targets the data name.
    data : Measurements
        The measurements moved into the base frame.
    base : ndarray, shape (4, 4)
        The base frame (registered, or the model's own).
    held : frozenset of str
        Coordinates held because of the targets (the tool, a gauge beside them).
    unused : tuple
        The model's targets the data do not name, kept aside unchanged.
    """

    robot: Robot
    data: Measurements
    base: NDArray[np.float64]
    held: frozenset[str]
    unused: tuple
    homes: dict = dataclasses.field(default_factory=dict)

    def carried(self, validation: Measurements) -> tuple[str, ...]:
        """The targets ``validation`` names that the calibration data do not measure but
        that are given by their home position: test points, carried with the calibrated
        reflectors (:meth:`calibrated`), validated but not part of the prediction test."""
        known = {t.name for t in self.robot.targets}
        if not validation.uses_targets or not known & set(self.homes):
            return ()  # nothing calibrated to carry them with
        named = {validation.target_names[k] for k in np.unique(validation.target[validation.target >= 0])}
        return tuple(sorted(nm for nm in named - known if nm in self.homes))

    def held_out(self, validation: Measurements) -> Measurements:
        """Held-out measurements (in the frame of the calibration's) moved into the base
        frame, without the rows of :meth:`carried` test points; their joints and targets
        must be the calibration's: any other target the calibration data do not measure has
        no calibrated offset."""
        if validation.n_joints != self.robot.n:
            raise CalibrationError(
                f"validation: {validation.n_joints} joint readings per pose, the model has {self.robot.n} joints"
            )
        if validation.uses_targets != self.data.uses_targets:
            raise CalibrationError("validation: name targets in both data sets or in neither")
        known = {t.name for t in self.robot.targets}
        carried = self.carried(validation)
        named = (
            {validation.target_names[k] for k in np.unique(validation.target[validation.target >= 0])}
            if validation.uses_targets
            else set()
        )
        missing = sorted(named - known - set(carried))
        if missing:
            raise CalibrationError(
                f"validation: target {', '.join(missing)} is not in the calibration data: its offset is not "
                "calibrated (a test point given by its home position is carried with calibrated targets given "
                "by theirs)"
            )
        if carried:
            keep = np.array([validation.target_names[k] in known for k in validation.target])
            validation = validation.subset(np.flatnonzero(keep))
        return validation.with_frame(invert_transform(self.base))

    def calibrated(self, robot: Robot) -> Robot:
        """A solved model back with its base and every target: unused ones unchanged
        relative to the tool (it is held when targets are calibrated), but for those given
        by their home position, which are carried with the calibrated reflectors' rigid home
        correction (:func:`carried_targets`)."""
        unused = carried_targets(robot, self.unused, self.homes)
        return robot.replace(base=self.base.copy(), targets=tuple(robot.targets) + unused)


def carried_targets(robot: Robot, unused: tuple, homes: dict) -> tuple:
    """Targets given by their home measurement, moved with the calibrated ones.

    A calibration re-estimates the reflectors' offsets; their calibrated positions at home
    differ from their home measurements by, mostly, one rigid motion (the measurement of
    the home pose and the fit share it). A test point measured at home the same way is
    moved by that motion, fitted to the calibrated home-defined targets (three or more not
    on a line; fewer, or on a line: its translation only).

    Parameters
    ----------
    robot : Robot
        The solved model in its base frame (identity base), with its calibrated targets.
    unused : tuple of Target
        The targets the calibration data did not measure (resolved offsets).
    homes : dict
        ``name -> home measurement`` (3,), in the base frame, of every home-defined target.

    Returns
    -------
    tuple of Target
        ``unused`` with the home-defined ones' offsets carried.
    """
    ref = [t for t in robot.targets if t.name in homes]
    if not ref or not any(t.name in homes for t in unused):
        return unused
    home = robot.forward_kinematics(np.zeros((1, robot.n)))[0]
    p = np.array([(home @ t.offset)[:3, 3] for t in ref])
    h = np.array([homes[t.name] for t in ref])
    try:
        T = rigid_fit(h, p) if len(ref) >= 3 else None
    except CalibrationError:  # on a line: the rotation about it is undetermined
        T = None
    if T is None:
        T = np.eye(4)
        T[:3, 3] = (p - h).mean(axis=0)
    inv = invert_transform(home)
    out = []
    for t in unused:
        if t.name in homes:
            off = np.eye(4)
            off[:3, 3] = inv[:3, :3] @ (T[:3, :3] @ homes[t.name] + T[:3, 3]) + inv[:3, 3]
            t = dataclasses.replace(t, offset=off, home=None)
        out.append(t)
    return tuple(out)


NEAR_BASE_RAD = 0.1
"""A registration turned less than this from the model's own ``[base]`` is that base seen
through the nominal's error (a nominal tens of mm off turns it by a degree or two): the
data are in the frame the ``[base]`` states, and what they cannot see is held there
(:func:`unseen_in_measurement_frame`). Turned further, the measurement frame says nothing
of the robot's (a tracker set up anywhere), and the registered frame is the robot's."""


def unseen_in_measurement_frame(robot: Robot, base: NDArray[np.float64]) -> Robot:
    """``robot`` to be calibrated in the registered frame ``base``, with what data may not
    see kept where its own ``[base]`` puts it in the measurement frame: the tool's
    orientation (held at its start where only positions are measured) and the direction
    of gravity of its compliance. A registration moves the robot's frame to where the
    nominal fits the data best, off the robot's own by the nominal's error; without this,
    those held quantities would turn with it (a positions-only calibration's tool 1.6
    degrees off, a compliance's gravity off by as much). The same rule as a calibration
    without registration, so both give one model; only for a registration within
    :data:`NEAR_BASE_RAD` of the model's ``[base]``."""
    turn = base[:3, :3].T @ robot.base[:3, :3]  # the model's base directions, in the registered frame
    angle = float(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1.0, 1.0)))
    if angle < 1e-15 or angle > NEAR_BASE_RAD:
        return robot
    tool = robot.tool.copy()
    tool[:3, :3] = turn @ tool[:3, :3]
    robot = robot.replace(tool=tool)
    if robot.compliance is not None:
        robot = robot.replace(compliance=robot.compliance.replace(gravity=turn @ robot.compliance.gravity))
    return robot


def in_base_frame(robot: Robot, data: Measurements, register: bool) -> Framed:
    """Prepare a calibration: register (or take the model's ``[base]``), move the data into
    the base frame, and pick the targets the data name."""
    if data.uses_targets and np.any(data.target < 0):
        raise CalibrationError(
            "measurements.target: some rows name a target and some do not; name the tool origin too "
            "(a target with translation [0, 0, 0])"
        )
    # contact rows carry no measured pose: the frame is registered on the rows that do
    posed = data if not data.contacts else data.subset(np.flatnonzero(data.instrument < 0))
    base = registration(robot, posed) if register else robot.base
    if register:
        robot = unseen_in_measurement_frame(robot, base)
    to_base = invert_transform(base)
    # the home measurements in the base frame: test points are carried with them later
    homes = {
        t.name: to_base[:3, :3] @ np.asarray(t.home, dtype=float) + to_base[:3, 3]
        for t in robot.targets
        if t.home is not None
    }
    robot = robot.replace(base=base).resolved()
    moved = data.with_frame(invert_transform(base))
    held: frozenset[str] = frozenset()
    if data.uses_targets:
        # only the targets some row names, renumbered in the data's order
        present = sorted(set(data.target[data.target >= 0].tolist()))
        names = tuple(data.target_names[k] for k in present)
        renumber = np.full(len(data.target_names) + 1, -1)
        renumber[present] = np.arange(len(present))
        moved = dataclasses.replace(moved, target=renumber[moved.target], target_names=names)
        index = robot.target_index(names)
        used = [index[nm] for nm in names]
        unused = tuple(t for k, t in enumerate(robot.targets) if k not in used)
        robot = robot.replace(targets=tuple(robot.targets[k] for k in used))  # in the data's order
        held = frozenset(("tool.vx", "tool.vy", "tool.vz", "tool.wx", "tool.wy", "tool.wz"))
    else:
        unused = robot.targets
        robot = robot.replace(targets=())
    return Framed(robot.replace(base=np.eye(4)), moved, base, held, unused, homes)
