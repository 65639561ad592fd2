"""From a calibrated model to a more accurate robot: compensated programs, and joint
offsets for controllers that take nothing else.

Most controllers keep their nominal kinematics. Two ways reach them:

* **Compensation** (:func:`compensate`): for each row of a program (desired tool poses, or
  joint values the controller computed with its nominal model), the readings at which the
  calibrated model (geometry, ratios, couplings, compliance with the row's payload) reaches
  the desired pose: damped Newton (Levenberg-Marquardt) from the program's own readings,
  which keeps the solution on their branch, within the joint ranges. A row it cannot reach
  to :data:`POSITION_TOLERANCE_MM` (out of reach, a limit in the way, a singularity) is
  named with the reason and left as it was.
* **Offsets** (:func:`offsets_fit`): the joint zero offsets, with the tool and the base
  frame (which every controller takes), fitted to measurements or to a calibrated model
  over the joint ranges, the rest of the nominal model held: what a controller that
  accepts only offsets can get (:func:`with_offsets` is the equivalent model).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from casadical.data.frames import registration
from casadical.data.measurements import Measurements, NoiseModel, sample_configurations, simulate
from casadical.errors import CalibrationError
from casadical.kinematics.lie import (
    adjoint_from_transform,
    rotvec_from_rotation,
    transform_from_twist,
)
from casadical.kinematics.model import Robot
from casadical.problem import weighted_residuals

LOG = logging.getLogger("casadical")

POSITION_TOLERANCE_MM = 1e-6
"""A compensated row reaches its desired position to this (and its orientation to
:data:`ORIENTATION_TOLERANCE_RAD`), or it is named as not reached."""

ORIENTATION_TOLERANCE_RAD = 1e-9

MAX_ITERATIONS = 100


def robot_frame(calibrated: Robot) -> Robot:
    """A calibrated model in the robot's own base frame, the frame a controller and its
    programs use: the frame rule. A calibrated model's ``base`` is the instrument's
    registration (where the robot stood in the tracker's frame), never part of what a
    controller gets; the joints and the tool are in the robot's frame (the registered one:
    the frame in which the nominal model fitted the data best; the model's own where the
    data were not registered)."""
    return calibrated.replace(base=np.eye(4))


def with_offsets(robot: Robot, offsets: NDArray[np.float64]) -> Robot:
    """The robot whose joint ``i`` reads ``offsets[i]`` less than before for the same
    motion (``q_true = q_read + offset``), in POE form: the distal twists and the tool
    turned about each joint's axis by its offset."""
    tw = robot.twists.copy()
    tool = robot.tool.copy()
    for i, d in enumerate(np.asarray(offsets, dtype=float)):
        if d == 0:
            continue
        g = transform_from_twist(tw[i] * d)
        tw[i + 1 :] = tw[i + 1 :] @ adjoint_from_transform(g).T
        tool = g @ tool
    return robot.with_twists(tw).replace(tool=tool)


@dataclass(frozen=True)
class OffsetsFit:
    """Joint offsets with the tool and base corrections they go with.

    Attributes
    ----------
    offsets : ndarray, shape (n,)
        Per joint, added to its reading (rad, or mm for a prismatic joint).
    robot : Robot
        The nominal model with the offsets and the corrections: what the controller then
        has (in the frame of what it was fitted to: the instrument's where fitted to
        measurements, whose registration is then its ``base``).
    rms_mm, max_mm : float
        Position error of that model on what it was fitted to.
    tied : list of str
        Joints whose offset the data cannot tell from the base or the tool (a joint whose
        axis is the base's vertical: its offset is a turn of the base). By the convention
        of :func:`offsets_fit` they are held at the nominal's zero, and the base or tool
        correction carries the motion: no value in the file is arbitrary.
    tool, base : ndarray, shape (4, 4)
        The tool correction in the nominal tool frame (the new TCP is the nominal's times
        it) and the base correction in the nominal base frame (identity where the base is
        the instrument's registration, which then defines the robot's frame).
    registration : ndarray, shape (4, 4), or None
        Fitted to measurements: the instrument's frame (the robot's base in it), for the
        record, never for a controller.
    nominal_rms_mm : float
        The nominal model's error on the same data with only the base and tool fitted: the
        offsets must not be worse.
    names : list of str
        The joints' names.
    """

    offsets: NDArray[np.float64]
    robot: Robot
    rms_mm: float
    max_mm: float
    tied: list[str] = field(default_factory=list)
    tool: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    base: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    registration: NDArray[np.float64] | None = None
    nominal_rms_mm: float = float("nan")
    names: list[str] = field(default_factory=list)

    def as_dict(self, names: list[str] | None = None) -> dict[str, Any]:
        """The document every offsets file holds (units named; tool and base in the
        conventions of the common controllers)."""
        names = names or self.names or [f"joint{i + 1}" for i in range(self.offsets.size)]
        out: dict[str, Any] = {
            "units": {
                "offsets": "rad (mm for a prismatic joint), added to the joint's reading",
                "lengths": "mm",
                "angles": "deg",
            },
            "convention": (
                "offsets tied to the base or the tool are held at the nominal's zero, the base or tool correction "
                "carrying the motion; tool: correction in the nominal tool frame (TCP_new = TCP_nominal * tool); "
                "base: correction in the nominal base frame"
            ),
            "offsets": dict(zip(names, self.offsets.tolist())),
            "tied": list(self.tied),
            "tool": frame_conventions(self.tool),
            "base": frame_conventions(self.base),
            "rms_mm": self.rms_mm,
            "max_mm": self.max_mm,
            "nominal_rms_mm": self.nominal_rms_mm,
        }
        if self.registration is not None:
            out["instrument_registration"] = {
                "note": "the robot's base in the instrument's frame, for the record: not for a controller",
                "matrix": self.registration.tolist(),
            }
        return out


def frame_conventions(T: NDArray[np.float64]) -> dict[str, Any]:
    """A rigid transform as the common controllers take it: position (mm), KUKA A, B, C
    (Z-Y-X Euler angles, deg), an ABB quaternion (w first), Fanuc W, P, R (fixed X-Y-Z,
    deg), and the matrix."""
    from scipy.spatial.transform import Rotation

    r = Rotation.from_matrix(T[:3, :3])
    x, y, z, w = r.as_quat()
    return {
        "xyz_mm": T[:3, 3].tolist(),
        "kuka_abc_deg": r.as_euler("ZYX", degrees=True).tolist(),
        "abb_quaternion_wxyz": [float(w), float(x), float(y), float(z)],
        "fanuc_wpr_deg": r.as_euler("xyz", degrees=True).tolist(),
        "matrix": T.tolist(),
    }


def _moved(robot: Robot, x: NDArray[np.float64]) -> Robot:
    n = robot.n
    out = with_offsets(robot, x[:n])
    return out.replace(
        tool=out.tool @ transform_from_twist(x[n : n + 6]), base=robot.base @ transform_from_twist(x[n + 6 :])
    )


OFFSET_REDUNDANCY = 2.0
"""Equations per unknown (offsets, tool, base) below which offsets are not fitted."""


def joint_names(robot: Robot) -> list[str]:
    """Each joint's name, ``joint<i>`` where it has none."""
    return [j.name or f"joint{i + 1}" for i, j in enumerate(robot.joints)]


def offsets_fit(
    nominal: Robot, data: Measurements, noise: NoiseModel | None = None, register: bool = True
) -> OffsetsFit:
    """The joint offsets, tool and base that fit ``data`` best with the rest of
    ``nominal`` held (least squares of the weighted residuals, from the closed-form
    registration). Offsets the data cannot tell from the base or the tool are held at
    the nominal's zero (the corrections carry their motion); the fit is refused where the
    data give fewer than :data:`OFFSET_REDUNDANCY` equations per unknown."""
    noise = noise or NoiseModel()
    n = nominal.n
    equations = 3 * data.n_poses + 3 * int(data.has_orientation.sum())
    if equations < OFFSET_REDUNDANCY * (n + 12):
        raise CalibrationError(
            f"offsets: {data.n_poses} poses give {equations} equations for {n + 12} unknowns ({n} offsets, tool and "
            f"base): at least {OFFSET_REDUNDANCY * (n + 12):g} are needed to check them"
        )
    start = nominal.replace(base=registration(nominal.replace(base=np.eye(4)), data) if register else nominal.base)
    scale = np.r_[np.ones(n), np.full(3, 1000.0), np.ones(3), np.full(3, 1000.0), np.ones(3)]

    def solve(free: NDArray[np.bool_]) -> tuple[NDArray[np.float64], Any]:
        def residuals(y: NDArray[np.float64]) -> NDArray[np.float64]:
            x = np.zeros(n + 12)
            x[free] = y
            # a faint pull to zero picks the smallest of equivalent answers
            r = weighted_residuals(_moved(start, x * scale), data, noise)[0].reshape(-1)
            return np.r_[r, 1e-3 * y]

        sol = least_squares(residuals, np.zeros(int(free.sum())), method="lm", x_scale=1.0, xtol=1e-14, ftol=1e-14)
        x = np.zeros(n + 12)
        x[free] = sol.x
        return x, sol

    every = np.ones(n + 12, bool)
    x, sol = solve(every)
    # offsets in directions the fit cannot see apart from base and tool
    J = sol.jac[: -sol.x.size]
    _, sv, Vt = np.linalg.svd(J / np.maximum(np.linalg.norm(J, axis=0), 1e-300), full_matrices=False)
    null = Vt[sv < 1e-6 * sv[0]]  # finite differences: a flat direction at 1e-8 or so
    tied_idx = [i for i in range(n) if null.size and np.abs(null[:, i]).max() > 1e-3]
    if tied_idx:  # the convention: held at the nominal's zero
        keep = every.copy()
        keep[tied_idx] = False
        x, _ = solve(keep)
    # a revolute joint's offset is periodic: the same robot in (-pi, pi]
    revolute = np.array([j.type == "revolute" for j in nominal.joints])
    x[:n] = np.where(revolute, np.angle(np.exp(1j * x[:n])), x[:n])
    robot = _moved(start, x * scale)
    base_only = every.copy()
    base_only[:n] = False
    xb, _ = solve(base_only)
    names = joint_names(nominal)
    return OffsetsFit(
        x[:n] * scale[:n],
        robot,
        *_errors(robot, data),
        [names[i] for i in tied_idx],
        tool=transform_from_twist(x[n : n + 6] * scale[n : n + 6]),
        base=np.eye(4) if register else transform_from_twist(x[n + 6 :] * scale[n + 6 :]),
        registration=robot.base.copy() if register else None,
        nominal_rms_mm=_errors(_moved(start, xb * scale), data)[0],
        names=names,
    )


def _errors(robot: Robot, data: Measurements) -> tuple[float, float]:
    from casadical.data.metrics import pose_residuals

    e = pose_residuals(robot, data)[0]
    return float(np.sqrt(np.mean(e**2))), float(e.max())


def offsets_of(
    calibrated: Robot, nominal: Robot, poses: int = 500, seed: int = 0, motor: NDArray[np.float64] | None = None
) -> OffsetsFit:
    """The best offsets-only approximation of a calibrated model in the robot's frame (its
    registration left out: :func:`robot_frame`): offsets, tool and base of ``nominal``
    fitted to the calibrated model's poses at ``motor``, else at ``poses`` configurations
    drawn in the calibrated model's :attr:`~Robot.region` (the readings its data covered),
    else in the ranges (noise-free, full poses)."""
    if calibrated.n != nominal.n:
        raise CalibrationError(f"nominal: {nominal.n} joints, the calibrated model has {calibrated.n}")
    if motor is None:
        motor = _where_it_holds(calibrated, nominal, poses, seed)
    target = simulate(robot_frame(calibrated).replace(targets=()), motor)
    return offsets_fit(nominal.replace(targets=(), base=np.eye(4)), target, NoiseModel(), register=False)


def _where_it_holds(calibrated: Robot, nominal: Robot, count: int, seed: int) -> NDArray[np.float64]:
    """``count`` readings (seeded) in the calibrated model's region, or over the nominal's
    joint ranges where it records none."""
    motor = calibrated.region_samples(count, seed)
    return motor if motor is not None else sample_configurations(nominal, count, np.random.default_rng(seed))


def geometry_of(calibrated: Robot, motor: NDArray[np.float64], payload: NDArray[np.float64] | None = None) -> Robot:
    """The geometric model (no compliance) that best stands for a compliance model at the
    readings ``motor`` (with their payloads): what a geometric calibration of noise-free
    data from it gives, by the free method. A URDF or DH table can hold it; the
    compliance model's geometry alone is no such model (it leaves the deflection out).

    Returns
    -------
    Robot
        In the calibrated model's frame (its ``base`` and targets kept).
    """
    from casadical.methods import free
    from casadical.problem import Problem

    rigid = robot_frame(calibrated).replace(targets=())
    target = simulate(rigid, motor, payload=payload)
    start = rigid.replace(compliance=None)
    fit = free.solve(Problem(nominal=start, data=target, noise=NoiseModel())).robot
    return fit.replace(base=calibrated.base @ fit.base, targets=calibrated.targets)


def forms(
    calibrated: Robot,
    nominal: Robot,
    nominal_fitted: Robot,
    region: NDArray[np.float64] | None = None,
    payload: NDArray[np.float64] | None = None,
) -> dict[str, Robot]:
    """Each way a calibration can reach a controller, as the model the robot then follows.

    Parameters
    ----------
    calibrated : Robot
        The calibrated model.
    nominal : Robot
        The nominal model it was calibrated from (offsets are fitted to it).
    nominal_fitted : Robot
        The nominal model with the base and tool fitted: what the robot does uncalibrated.
    region : ndarray, shape (M, n), optional
        Readings of the region the forms are judged in: the offsets (and, for a compliance
        model, the geometry a URDF can hold) are fitted there (without it, in the
        calibrated model's :attr:`~Robot.region`, else over the joint ranges).
    payload : ndarray, shape (M,), optional
        The payload at each of those readings (kg).

    Returns
    -------
    dict
        ``name -> Robot``: nominal, offsets only (with tool and base), the geometry (what a
        URDF or a DH table keeps) and, for a model with compliance, its geometry alone, the
        geometry fitted to it over the region (what a geometric calibration gives: the
        URDF's figure) and geometry and compliance (what only compensation applies).
    """
    out = {
        "nominal (base and tool fitted)": nominal_fitted,
        # the calibrated targets ride on the fitted tool, as on the calibrated one
        "offsets (with tool and base)": _in_instrument(offsets_of(calibrated, nominal, motor=region).robot, calibrated),
        # a compliance model's geometry alone is no geometric calibration (which fits the
        # geometry to what the deflection leaves): named for what it is
        ("geometry (URDF, DH)" if calibrated.compliance is None else "geometry of the compliance model, without it"): (
            calibrated.replace(compliance=None)
        ),
    }
    if calibrated.compliance is not None:
        motor = region if region is not None else _where_it_holds(calibrated, nominal, 200, 0)
        out["geometry fitted to it (URDF, DH)"] = geometry_of(
            calibrated, motor, payload if region is not None else None
        )
        out["geometry and compliance (compensation)"] = calibrated
    return out


def _in_instrument(robot: Robot, calibrated: Robot) -> Robot:
    """A robot-frame model back in the calibrated model's instrument frame, with its
    calibrated targets riding on the tool (as on the calibrated one)."""
    return robot.replace(base=calibrated.base @ robot.base, targets=calibrated.targets)


# ------------------------------------------------------------------------ compensation


@dataclass(frozen=True)
class Compensation:
    """A compensated program.

    Attributes
    ----------
    motor : ndarray, shape (N, n)
        The corrected readings (the program's, for rows not reached).
    reached : ndarray of bool, shape (N,)
    reasons : list of str
        Per row: empty when reached, else why not.
    correction : ndarray, shape (N, n)
        Corrected minus programmed readings.
    nominal_error_mm : ndarray, shape (N,)
        How far the uncorrected readings put the calibrated model's tool from the desired
        position: the error the compensation removes.
    residual_mm : ndarray, shape (N,)
        How far the corrected readings leave it.
    beyond_region : ndarray of bool, shape (N,)
        Rows whose corrected readings lie outside the calibrated model's region (the
        readings its data covered): the model is extrapolated there, its stated accuracy
        not established.
    """

    motor: NDArray[np.float64]
    reached: NDArray[np.bool_]
    reasons: list[str]
    correction: NDArray[np.float64]
    nominal_error_mm: NDArray[np.float64]
    residual_mm: NDArray[np.float64]
    notes: list[str] = field(default_factory=list)
    beyond_region: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))

    @property
    def complete(self) -> bool:
        """Every row reached."""
        return bool(self.reached.all())

    def summary(self) -> dict[str, Any]:
        bad = np.flatnonzero(~self.reached)
        return {
            "rows": int(self.reached.size),
            "reached": int(self.reached.sum()),
            "not_reached": {int(i): self.reasons[i] for i in bad},
            "beyond_region": [int(i) for i in np.flatnonzero(self.beyond_region)],
            "nominal_error_mm": {"rms": _rms(self.nominal_error_mm), "max": float(self.nominal_error_mm.max())},
            "residual_mm": {"rms": _rms(self.residual_mm[self.reached]), "max": _max(self.residual_mm[self.reached])},
            "largest_correction": float(np.abs(self.correction).max()) if self.correction.size else 0.0,
        }


def _rms(x: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def _max(x: NDArray[np.float64]) -> float:
    return float(x.max()) if x.size else float("nan")


def _pose_error(g: NDArray[np.float64], want: NDArray[np.float64], orientation: bool) -> NDArray[np.float64]:
    """(position error, orientation error as a rotation vector), spatial, at the tool."""
    dp = g[:3, 3] - want[:3, 3]
    if not orientation:
        return dp
    return np.r_[dp, rotvec_from_rotation(g[:3, :3] @ want[:3, :3].T)]


def _spatial_jacobian(robot: Robot, motor: NDArray[np.float64], payload: float | None) -> NDArray[np.float64]:
    """d(tool position, spatial rotation)/d(readings), (6, n), at readings ``motor``: the
    joints' spatial twists at the deflected joint values, through the transmission
    (the deflection's own dependence on the readings left out: second order)."""
    from casadical.coordinates.jacobian import cumulative_adjoints

    pl = None if payload is None else np.array([payload])
    P, g = cumulative_adjoints(robot, motor[None], pl)
    xi = np.einsum("kab,kb->ka", P[:-1, 0], robot.twists)  # (n, 6): spatial twists (v, w)
    p = g[0, :3, 3]
    v = xi[:, :3] + np.cross(xi[:, 3:], p)  # the tool origin's velocity per unit joint value
    Js = np.concatenate([v, xi[:, 3:]], axis=1).T  # (6, n)
    full = Js @ robot.transmission
    if not np.array_equal(robot.base, np.eye(4)):
        R = robot.base[:3, :3]
        full = np.concatenate([R @ full[:3], R @ full[3:]])
    return full


def compensate(
    model: Robot,
    motor: NDArray[np.float64],
    desired: NDArray[np.float64] | None = None,
    *,
    nominal: Robot | None = None,
    orientation: bool = True,
    payload: NDArray[np.float64] | None = None,
) -> Compensation:
    """Compensate a program (module docstring).

    Frames: a program's poses are in the robot's base frame, the frame of the model's
    joints and tool. A calibrated model's ``base`` is the instrument's registration (where
    the robot stood in the tracker's frame), which no controller has: it is left out here,
    of ``model`` and of ``nominal`` alike.

    Parameters
    ----------
    model : Robot
        The calibrated model.
    motor : ndarray, shape (N, n)
        The program's readings: the start of each row's solve (its branch).
    desired : ndarray, shape (N, 4, 4), optional
        The desired tool poses, in the robot's base frame. Without them, ``nominal``'s
        poses at ``motor`` (what the program meant on the controller's nominal model).
    nominal : Robot, optional
        The controller's nominal model: for readings alone, its poses (its base left out
        too) are the desired ones.
    orientation : bool
        Reach the desired orientations too (False: positions only, the orientation free).
    payload : ndarray, shape (N,), optional
        Each row's payload (kg), for a model with a compliance.

    Returns
    -------
    Compensation
        Each row corrected by the smallest joint motion that reaches its pose (damped
        minimum-norm Gauss-Newton steps from the program's readings; directions a
        singularity leaves without effect are not moved), or named: out of reach, a joint
        limit in the way, or a correction that would turn a joint far more than the
        error it removes warrants (:data:`TURN_PER_MM`).
    """
    motor = np.atleast_2d(np.asarray(motor, dtype=float))
    if motor.shape[1] != model.n:
        raise CalibrationError(f"program: {motor.shape[1]} joints per row, the model has {model.n}")
    robot = robot_frame(model)  # the robot's own frame: the registration is the instrument's
    if desired is None:
        if nominal is None:
            raise CalibrationError("program: joint values only: give the nominal model they were computed with")
        if nominal.n != model.n:
            raise CalibrationError(f"nominal: {nominal.n} joints, the calibrated model has {model.n}")
        desired = nominal.replace(base=np.eye(4)).forward_kinematics(motor)
    desired = np.asarray(desired, dtype=float).reshape(-1, 4, 4)
    if desired.shape[0] != motor.shape[0]:
        raise CalibrationError(f"program: {desired.shape[0]} poses for {motor.shape[0]} rows of readings")
    if orientation and _directions(robot) < 6:
        raise CalibrationError(
            f"program: the model's {robot.n} joints move the tool in {_directions(robot)} directions, a full pose "
            "has 6: compensate the positions (--position-only)"
        )
    Tm = _transmission(robot)
    bounds = robot.ranges / robot.ratios[:, None]
    lo, hi = bounds.min(axis=1), bounds.max(axis=1)
    out = motor.copy()
    reached = np.zeros(len(motor), bool)
    reasons = [""] * len(motor)
    start = robot.forward_kinematics(motor, payload)
    before = np.linalg.norm(start[:, :3, 3] - desired[:, :3, 3], axis=1)
    # the error a row's correction removes, a mrad counted as a mm (a point 1 m out)
    turned = np.linalg.norm(rotvec_from_rotation(start[:, :3, :3] @ np.swapaxes(desired[:, :3, :3], 1, 2)), axis=1)
    size = before + (1e3 * turned if orientation else 0.0)
    after = before.copy()
    for k in range(len(motor)):
        pl = None if payload is None else float(payload[k])
        if k and k % PROGRESS_ROWS == 0:  # long programs say how far they are
            LOG.info("compensated %d of %d rows", k, len(motor))
        theta, why, left = _reach(robot, motor[k], desired[k], orientation, pl, lo, hi)
        if why.startswith("a joint limit"):
            # a limit is to blame only where the pose is reached without it
            free_theta, free_why, _ = _reach(robot, motor[k], desired[k], orientation, pl, lo - np.inf, hi + np.inf)
            if free_why:
                why = "out of reach or at a singularity (no step lowers the error, with or without the limits)"
        after[k] = left
        turn = np.abs(Tm @ (theta - motor[k]))  # the joints' own motion
        allowed = TURN_PER_MM * size[k] + TURN_FLOOR_RAD
        rot = np.array([j.rotational for j in robot.joints])
        if not why and np.any(rot & (turn > allowed)):
            j = int(np.argmax(np.where(rot, turn - allowed, -np.inf)))
            why = (
                f"joint {j + 1} would turn {turn[j]:.3g} rad to remove {before[k]:.3g} mm and "
                f"{1e3 * turned[k]:.3g} mrad (at most {allowed:.3g} rad for that: near a singularity, where joints "
                "trade large turns)"
            )
        if why.startswith("out of reach"):
            # the first step says how far the nearest solution is: near a singularity, far
            first = _first_step(robot, motor[k], desired[k], orientation, pl)
            # a singularity where the solve got well on its way; far out of reach otherwise
            if left < 0.5 * before[k] and np.any(rot & (np.abs(first) > allowed)):
                j = int(np.argmax(np.where(rot, np.abs(first), -np.inf)))
                why = (
                    f"near a singularity: removing {before[k]:.3g} mm and {1e3 * turned[k]:.3g} mrad would turn joint "
                    f"{j + 1} by about {abs(first[j]):.3g} rad (at most {allowed:.3g} rad for that), and no nearby "
                    "readings reach the pose"
                )
        if why:
            reasons[k] = f"{why}; left as programmed ({left:.3g} mm from the pose where it stopped)"
        else:
            out[k], reached[k] = theta, True
    after = np.where(reached, after, before)
    if model.region is None:
        beyond = np.zeros(len(motor), bool)
    else:
        lo_r, hi_r = np.asarray(model.region)
        beyond = np.any((out < lo_r - 1e-9) | (out > hi_r + 1e-9), axis=1)
    return Compensation(out, reached, reasons, out - motor, before, after, beyond_region=beyond)


TURN_PER_MM = 0.01
"""A compensated row may turn a rotational joint by at most this many rad per mm of the
error it removes (a mrad of orientation counting as a mm; plus :data:`TURN_FLOOR_RAD`): ten
times what a point a metre from the joint needs. A larger turn is a singularity's trade
(joints 4 and 6 of a wrist turning opposite ways), which a controller would run for
nothing: such rows are named."""

TURN_FLOOR_RAD = 1e-3

MAX_STEP = 0.05
"""The largest joint turn of one step (rad): a correction is small, and long steps through
a curved map jump branches."""

MAX_STEP_MM = 5.0
"""The same for a prismatic joint (mm)."""

SINGULAR = 1e-6
"""Singular values of the weighted Jacobian below this fraction of the largest are left out
of a step: directions a singularity gives no effect are not moved."""


PROGRESS_ROWS = 10_000
"""Rows between two progress lines (``casadical`` logger, INFO)."""


def _transmission(robot: Robot) -> NDArray[np.float64]:
    """Joint values per reading (n, n): the transmission, identity where there is none."""
    T = np.asarray(robot.transmission, dtype=float)
    return T if T.size else np.eye(robot.n)


def _directions(robot: Robot) -> int:
    """How many directions of the tool's pose the joints move (the spatial Jacobian's rank
    at random configurations)."""
    motor = sample_configurations(robot, 3, np.random.default_rng(0))
    W = np.r_[np.ones(3), np.full(3, 1000.0)]
    ranks = [np.linalg.matrix_rank(_spatial_jacobian(robot, m, None) * W[:, None], tol=1e-6) for m in motor]
    return int(max(ranks))


def _first_step(
    robot: Robot, start: NDArray[np.float64], want: NDArray[np.float64], orientation: bool, payload: float | None
) -> NDArray[np.float64]:
    """The minimum-norm Gauss-Newton step from ``start`` towards ``want`` (rad, or mm)."""
    pl = None if payload is None else np.array([payload])
    W = np.r_[np.ones(3), np.full(3, 1000.0)][: 6 if orientation else 3]
    e = _pose_error(robot.forward_kinematics(start, pl), want, orientation)
    A = (_spatial_jacobian(robot, start, payload)[: W.size] * W[:, None]) @ np.linalg.inv(_transmission(robot))
    return np.linalg.lstsq(A, -e * W, rcond=SINGULAR)[0]  # joint motion


def _reach(
    robot: Robot,
    start: NDArray[np.float64],
    want: NDArray[np.float64],
    orientation: bool,
    payload: float | None,
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
) -> tuple[NDArray[np.float64], str, float]:
    """One row: the readings that reach ``want`` from ``start``, why not (empty when
    reached), and the position error left (mm)."""
    pl = None if payload is None else np.array([payload])
    W = np.r_[np.ones(3), np.full(3, 1000.0)][: 6 if orientation else 3]  # a mrad weighs like a mm
    theta = np.clip(start.copy(), lo, hi)
    # a step's largest change of each reading: MAX_STEP of the joint's own motion
    rot = np.array([j.rotational for j in robot.joints])
    Tm = _transmission(robot)
    Tinv = np.linalg.inv(Tm)
    cap = np.abs(Tinv) @ np.where(rot, MAX_STEP, MAX_STEP_MM)  # a joint motion of MAX_STEP, as readings
    e = _pose_error(robot.forward_kinematics(theta, pl), want, orientation)
    free = np.ones(robot.n, bool)
    damping = 0.0

    def there(e: NDArray[np.float64]) -> bool:
        return bool(
            np.linalg.norm(e[:3]) <= POSITION_TOLERANCE_MM
            and (not orientation or np.linalg.norm(e[3:]) <= ORIENTATION_TOLERANCE_RAD)
        )

    for _ in range(MAX_ITERATIONS):
        if there(e):
            return theta, "", float(np.linalg.norm(e[:3]))
        if not free.any():
            break
        # in the joints' own motion (readings through the transmission): the smallest joint motion
        A = ((_spatial_jacobian(robot, theta, payload)[: W.size] * W[:, None]) @ Tinv)[:, free]
        b = -e * W
        U, sv, Vt = np.linalg.svd(A, full_matrices=False)
        live = sv > SINGULAR * max(float(sv[0]), 1e-300)
        mu2 = (damping * sv[0]) ** 2
        gain = np.where(live, sv / (sv**2 + mu2), 0.0)
        dj = np.zeros(robot.n)
        dj[free] = Vt.T @ (gain * (U.T @ b))  # the minimum-norm (damped) joint motion ...
        step = Tinv @ dj  # ... as readings
        step *= min(1.0, float(np.min(cap / np.maximum(np.abs(step), 1e-300))))  # stay on the branch
        trial = theta + step
        outside = (trial < lo) | (trial > hi)
        if outside.any():
            # a joint at its limit stays there; the others reach what they can
            theta = np.clip(trial, lo, hi)
            free &= ~outside
            e = _pose_error(robot.forward_kinematics(theta, pl), want, orientation)
            continue
        et = _pose_error(robot.forward_kinematics(trial, pl), want, orientation)
        if np.linalg.norm(et * W) < np.linalg.norm(e * W):
            theta, e = trial, et
            damping = damping / 10 if damping > 1e-6 else 0.0
        else:
            damping = max(10 * damping, 1e-4)
            if damping > 1e3:
                break
    left = float(np.linalg.norm(e[:3]))
    if there(e):  # the last step got there
        return theta, "", left
    pinned = np.flatnonzero(~free)
    if pinned.size:
        return theta, f"a joint limit is in the way (joint {int(pinned[0]) + 1} at the end of its range)", left
    return theta, "out of reach or at a singularity (no step lowers the error)", left
