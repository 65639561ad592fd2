"""Instruments beside the tracker: a touch probe on planes and spheres, a fixed point
touched in several orientations, a ballbar or wire-draw sensor about a pivot.

A contact row says that the measured point (the tool origin, or a target point: the probe
tip) lay on an instrument's geometry at the row's readings; its residual is the point's
distance from that geometry, in mm:

* ``plane``: ``n . p - d`` (one component), the plane's unit normal ``n`` and offset ``d``;
* ``sphere``: ``|p - c| - r`` (one component), a datum sphere's centre ``c`` and the
  probe-tip-corrected radius ``r``; a ballbar or a wire-draw sensor about a pivot ``c`` with
  its length ``r`` is the same residual;
* ``point``: ``p - c`` (three components), a fixed point touched in several orientations
  (a pivot: a cone the probe tip sits in);
* ``length``: a bar of known length ``L`` (a scale bar with two nests, a ballbar between two
  poses), its ends touched by two rows in turn: the pair's distance less ``L`` (one component
  on the pair's first row, none on its second); the rows of one bar pair up in file order;
  without a known ``L`` each pair's first row states the distance measured between the two
  poses (an interferometer, a laser distance meter) in its ``distance`` cell;
* ``distance``: the distance from a fixed pivot measured at each row (a wire-draw sensor, a
  laser distance meter), its ``distance`` cell: ``|p - c| - d`` (one component), the pivot
  ``c`` given or unknown;
* ``camera``: a board point's pixel in one image (two components, pixels), the camera on the
  flange or fixed (:mod:`casadical.data.camera`); the row's position cells hold the pixel
  ``(u, v)`` and the board point's index.

An instrument's geometry is given (known, in the frame of the measurements: the robot's base
frame, unless the model states a ``[base]`` or a tracker's rows are registered) or unknown; an unknown
geometry is fitted to the modelled points at every model (planes by the weighted total least
squares of their points, spheres by Levenberg-Marquardt from an algebraic start, points by their weighted mean)
and its directions are eliminated from the robot's Jacobian (variable projection), so every
method sees the robot's parameters only and the covariance is the robot's own, the
instruments' uncertainty included. The rows of one instrument are fitted together; its
noise is its own (mm).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.data.camera import Camera, camera_residuals, fitted_fixed_pose
from casadical.errors import CalibrationError
from casadical.kinematics.lie import normals_of, rotvec_from_rotation
from casadical.kinematics.model import Robot

KINDS = {"plane": 1, "sphere": 1, "point": 3, "camera": 2, "length": 1, "distance": 1}
"""Residual components per row (a length's per pair), by instrument kind."""

SIZES = {"plane": 4, "sphere": 4, "point": 3, "camera": 12, "length": 1, "distance": 3}
"""Parameters of each kind: plane ``(n, d)``, sphere ``(c, r)``, point ``c``, camera the
fixed frame's pose (rotation by rows, then translation: :mod:`casadical.data.camera`), a
distance sensor's pivot ``c``."""

MEASURED_DISTANCE = 0
"""The position cell of a row that holds its measured distance, mm (a ``distance`` row's, a
``length`` pair's first row's where the bar's length is not given)."""


@dataclass(frozen=True)
class Instrument:
    """One instrument's geometry and noise.

    Attributes
    ----------
    name : str
        How rows and reports name it.
    kind : {"plane", "sphere", "point", "camera", "length", "distance"}
    noise_mm : float
        Standard deviation of one residual component, mm (pixels for a camera).
    geometry : tuple of float, optional
        The known geometry in the frame of the measurements (the robot's base frame unless the
        model states a ``[base]``, a tracker's where its rows are registered): a plane's unit normal and offset
        ``(nx, ny, nz, d)``, a sphere's centre and radius ``(cx, cy, cz, r)``, a point or a
        distance sensor's pivot ``(cx, cy, cz)``; None: unknown, fitted with every model.
    radius : float, optional
        A sphere's known radius (or a ballbar's length) with its centre unknown; a length
        bar's length (mm); None for a length: each pair's first row states its distance.
    held : tuple of float, optional
        Parameters at which an unknown geometry is held rather than fitted, its directions
        still eliminated (the gate's generic rows of this kind; not for users).
    camera : Camera, optional
        A camera's intrinsics, board and mount (for ``kind="camera"`` only).
    """

    name: str
    kind: str
    noise_mm: float = 0.01
    geometry: tuple[float, ...] | None = None
    radius: float | None = None
    held: tuple[float, ...] | None = None
    camera: Camera | None = None

    def __post_init__(self) -> None:
        where = f"instrument {self.name!r}"
        if self.kind not in KINDS:
            raise CalibrationError(f"{where}: kind {self.kind!r}; expected one of {', '.join(KINDS)}")
        if not (np.isfinite(self.noise_mm) and 1e-9 <= self.noise_mm <= 1000):
            raise CalibrationError(f"{where}: noise {self.noise_mm!r} mm; expected from 1e-9 to 1000")
        if (self.kind == "camera") != (self.camera is not None):
            raise CalibrationError(f"{where}: a camera needs its intrinsics and board, no other kind has them")
        if self.camera is not None and self.camera.fit_intrinsics and self.geometry is not None:
            raise CalibrationError(f"{where}: intrinsics are fitted with the camera's pose, not beside a known one")
        if self.geometry is not None:
            g = tuple(float(x) for x in self.geometry)
            if len(g) != SIZES[self.kind] or not all(np.isfinite(g)):
                raise CalibrationError(f"{where}: a {self.kind}'s geometry is {SIZES[self.kind]} finite numbers")
            if self.kind == "plane":
                norm = float(np.linalg.norm(g[:3]))
                if norm < 1e-9:
                    raise CalibrationError(f"{where}: the plane's normal is zero")
                g = tuple(x / norm for x in g)  # the unit normal and the offset along it
            if self.kind == "sphere" and g[3] <= 0:
                raise CalibrationError(f"{where}: the sphere's radius must be > 0")
            object.__setattr__(self, "geometry", g)
        if self.kind == "length" and self.geometry is not None:
            raise CalibrationError(f"{where}: a length bar states its length (mm), nothing else")
        if self.radius is not None:
            if self.kind not in ("sphere", "length"):
                raise CalibrationError(f"{where}: only a sphere has a radius")
            if not (np.isfinite(self.radius) and self.radius > 0):
                raise CalibrationError(f"{where}: radius {self.radius!r}; expected a length > 0 (mm)")

    @property
    def components(self) -> int:
        """Residual components of one row."""
        return KINDS[self.kind]

    @property
    def unknowns(self) -> int:
        """Parameters fitted with the model (eliminated from the robot's Jacobian)."""
        if self.geometry is not None:
            return 0
        if self.kind == "camera":
            return self.camera.unknowns
        if self.kind == "length":
            return 0
        return {"plane": 3, "sphere": 3 if self.radius is not None else 4, "point": 3, "distance": 3}[self.kind]

    @property
    def measures_distance(self) -> bool:
        """True when its rows state a measured distance (:data:`MEASURED_DISTANCE`'s cell)."""
        return self.kind == "distance" or (self.kind == "length" and self.radius is None)

    @property
    def unit(self) -> str:
        """The unit of its residuals."""
        return "px" if self.kind == "camera" else "mm"


def moved_geometry(kind: str, geometry: NDArray[np.float64], T: NDArray[np.float64]) -> NDArray[np.float64]:
    """An instrument's parameters seen from a frame moved by ``T`` (4, 4): points ``T p``."""
    R, t = T[:3, :3], T[:3, 3]
    if kind == "plane":
        n = R @ geometry[:3]
        return np.r_[n, geometry[3] + n @ t]
    if kind == "sphere":
        return np.r_[R @ geometry[:3] + t, geometry[3]]
    if kind == "camera":  # the pose moves; fitted intrinsics after it do not
        return np.r_[(T @ pose_of(geometry[:12]))[:3].reshape(-1), geometry[12:]]
    return R @ geometry + t


def pose_of(geometry: NDArray[np.float64]) -> NDArray[np.float64]:
    """A camera's fixed pose (4, 4) from its 12 parameters (the rows of ``[R | t]``)."""
    T = np.eye(4)
    T[:3] = np.asarray(geometry, float)[:12].reshape(3, 4)
    return T


def moved_instrument(inst: Instrument, T: NDArray[np.float64]) -> Instrument:
    """The instrument with its known (or held) geometry seen from a frame moved by ``T``."""
    out = inst
    for name in ("geometry", "held"):
        g = getattr(inst, name)
        if g is not None:
            out = dataclasses.replace(out, **{name: tuple(moved_geometry(inst.kind, np.array(g), T).tolist())})
    return out


def fitted_geometry(
    inst: Instrument,
    points: NDArray[np.float64],
    weights: NDArray[np.float64] | None = None,
    observed: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The instrument's parameters (plane ``(n, d)``, sphere ``(c, r)``, point ``c``, a
    camera's fixed pose) that best fit the modelled ``points`` (m, 3), or frames (m, 4, 4),
    in the weighted least squares of its residuals: the known geometry where it is given.
    A camera needs the rows' frames and their ``observed`` cells (m, 3: pixel, board point).

    Raises
    ------
    CalibrationError
        When the points cannot fix the unknown geometry (fewer than 3 points on a plane,
        4 on a sphere, or all on one line).
    """
    if inst.geometry is not None:
        return np.array(inst.geometry)
    if inst.held is not None:
        return np.array(inst.held)
    if inst.kind == "length":
        return np.array([np.nan if inst.radius is None else inst.radius])  # nothing to fit: its length
    if inst.kind == "camera":
        if observed is None or points.ndim != 3:
            raise CalibrationError(f"instrument {inst.name!r}: a camera's pose is fitted to frames and pixels")
        pose, intrinsics = fitted_fixed_pose(inst.camera, points, observed[:, 2].astype(int), observed[:, :2], weights)
        return np.r_[pose[:3].reshape(-1), intrinsics if inst.camera.fit_intrinsics else []]
    points = points[:, :3, 3] if points.ndim == 3 else points
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    # three distances leave a pivot's mirror image through their plane: four
    need = {"plane": 3, "sphere": 3 if inst.radius is not None else 4, "point": 1, "distance": 4}[inst.kind]
    if int(np.sum(w > 0)) < need:
        raise CalibrationError(
            f"instrument {inst.name!r}: {int(np.sum(w > 0))} contact rows; an unknown {inst.kind} needs at least {need}"
        )
    mean = (w[:, None] * points).sum(0) / w.sum()
    if inst.kind == "point":
        return mean
    if inst.kind == "plane":
        d = points - mean
        scatter = (w[:, None] * d).T @ d
        vals, vecs = np.linalg.eigh(scatter)
        if vals[1] <= 1e-12 * max(vals[2], 1e-300):
            raise CalibrationError(f"instrument {inst.name!r}: the contacts lie on a line; the plane is undetermined")
        n = vecs[:, 0]
        n = n if n[np.argmax(np.abs(n))] > 0 else -n  # a fixed sign: the largest component positive
        return np.r_[n, n @ mean]
    if inst.kind == "distance":
        if observed is None:
            raise CalibrationError(f"instrument {inst.name!r}: a distance sensor's pivot is fitted to its distances")
        return _fitted_sphere(inst, points, w, mean, observed[:, MEASURED_DISTANCE])[:3]
    return _fitted_sphere(inst, points, w, mean)


def _fitted_sphere(
    inst: Instrument,
    points: NDArray[np.float64],
    w: NDArray[np.float64],
    mean: NDArray[np.float64],
    distances: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    # algebraic start (|p|^2 - d^2 = 2 c . p + k, linear in c and k; d = 0 where the radius
    # is one unknown), then the geometric residuals |p - c| - r (each row's measured d)
    A = np.column_stack([2 * points, np.ones(len(points))])
    b = np.sum(points * points, axis=1) - (0.0 if distances is None else distances**2)
    sw = np.sqrt(w)
    sol = np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)[0]
    c = sol[:3] if np.all(np.isfinite(sol)) else mean
    r = float(np.sqrt(max(sol[3] + c @ c, 1e-12))) if inst.radius is None else inst.radius
    x = np.r_[c, 0.0 if distances is not None else r]
    free = 3 if inst.radius is not None or distances is not None else 4
    radii = 0.0 if distances is None else distances

    def cost_jac(x: NDArray[np.float64]):
        d = points - x[:3]
        dist = np.linalg.norm(d, axis=1)
        u = d / np.maximum(dist, 1e-300)[:, None]
        res = (dist - x[3] - radii) * sw
        J = np.column_stack([-u, -np.ones(len(points))])[:, :free] * sw[:, None]
        return res, J

    # Levenberg-Marquardt: a sphere fitted to points tens of mm off it (a far start model)
    # is a large-residual problem, on which Gauss-Newton steps oscillate
    res, J = cost_jac(x)
    lam = 1e-3
    for _ in range(200):
        A, g = J.T @ J, J.T @ res
        if np.abs(g).max() <= 1e-12 * max(1.0, float(np.abs(A).max())) * max(1.0, float(np.abs(x).max())):
            break
        step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-300), -g)
        trial = x.copy()
        trial[:free] += step
        t_res, t_J = cost_jac(trial)
        if t_res @ t_res < res @ res:
            x, res, J, lam = trial, t_res, t_J, max(lam / 10, 1e-12)
            if np.abs(step).max() <= 1e-14 * max(1.0, float(np.abs(x).max())):
                break
        else:
            lam *= 10
            if lam > 1e12:
                break
    return x


def contact_residuals(
    inst: Instrument,
    geometry: NDArray[np.float64],
    points: NDArray[np.float64],
    distances: NDArray[np.float64] | None = None,
):
    """Residuals (m, c) in mm of the points against the geometry, their derivative with
    respect to the points (m, c, 3), and with respect to the unknown parameters in local
    coordinates (m, c, q): a plane's two tilts about the normals of ``n`` (mm per mrad
    of lever, in rad) and its offset; a sphere's centre and radius; a point's
    coordinates; a distance sensor's pivot (its rows' measured ``distances``, (m,))."""
    m = len(points)
    q = inst.unknowns
    if inst.kind == "distance":
        if distances is None:
            raise CalibrationError(f"instrument {inst.name!r}: a distance sensor's rows need their distances")
        d = points - geometry[:3]
        dist = np.linalg.norm(d, axis=1)
        u = d / np.maximum(dist, 1e-300)[:, None]
        dq = -u[:, None, :] if q else np.zeros((m, 1, 0))
        return (dist - distances)[:, None], u[:, None, :], dq
    if inst.kind == "plane":
        n, d = geometry[:3], geometry[3]
        r = (points @ n - d)[:, None]
        dp = np.broadcast_to(n, (m, 1, 3))
        dq = np.zeros((m, 1, q))
        if q:
            t1, t2 = normals_of(n)
            # n turned by a about t: n + a (t x n); the plane keeps its offset d along n
            dq[:, 0, 0] = points @ np.cross(t1, n)
            dq[:, 0, 1] = points @ np.cross(t2, n)
            dq[:, 0, 2] = -1.0
        return r, dp, dq
    if inst.kind == "sphere":
        # (4,), or (m, 4): a sphere per point (a bar's far end about each near one)
        c, rad = geometry[..., :3], geometry[..., 3]
        d = points - c
        dist = np.linalg.norm(d, axis=1)
        u = d / np.maximum(dist, 1e-300)[:, None]
        dq = np.zeros((m, 1, q))
        if q:
            dq[:, 0, :3] = -u
            if q == 4:
                dq[:, 0, 3] = -1.0
        return (dist - rad)[:, None], u[:, None, :], dq
    r = points - geometry
    dp = np.broadcast_to(np.eye(3), (m, 3, 3))
    dq = np.broadcast_to(-np.eye(3), (m, 3, 3)) if q else np.zeros((m, 3, 0))
    return r, dp, dq


@dataclass(frozen=True, eq=False)
class Contacts:
    """One instrument's rows at a model: its fitted geometry and its rows' residuals and
    derivatives, each divided by the instrument's noise (and weighted, where weights are
    given: the rows' square roots)."""

    index: int
    rows: NDArray[np.int_]
    geometry: NDArray[np.float64]
    residuals: NDArray[np.float64]  # (m, c)
    point_derivative: NDArray[np.float64]  # (m, c, 3); a camera's (m, 2, 6): by its frame's twist
    parameter_derivative: NDArray[np.float64]  # (m, c, q)
    partners: NDArray[np.int_] | None = None  # a length's: each pair's second row (no residual of its own)

    @property
    def by_frame(self) -> bool:
        """True when the derivative is by the row frame's spatial twist (a camera's)."""
        return self.point_derivative.shape[2] == 6


def contacts_at(
    instruments: tuple[Instrument, ...],
    groups: list[NDArray[np.int_]],
    poses: NDArray[np.float64],
    weights: NDArray[np.float64] | None = None,
    geometries: list[NDArray[np.float64]] | None = None,
    observed: NDArray[np.float64] | None = None,
) -> list[Contacts]:
    """Every instrument's :class:`Contacts` at the modelled ``poses`` (N, 4, 4) of all rows
    (or their points, (N, 3), without cameras), its rows ``groups[g]``; its geometry fitted
    to them with the rows' ``weights`` (or the given ``geometries``: a fold's, fitted to the
    other rows). ``observed`` (N, 3): the rows' position cells, which hold a camera row's
    pixel and board point."""
    points = poses[:, :3, 3] if poses.ndim == 3 else poses
    out = []
    for g, (inst, rows) in enumerate(zip(instruments, groups)):
        if rows.size == 0:
            continue
        w = None if weights is None else weights[rows]
        scale = (np.ones(rows.size) if w is None else np.sqrt(w))[:, None] / inst.noise_mm
        if inst.kind == "length":
            pairs = rows.reshape(-1, 2) if rows.size % 2 == 0 else None
            if pairs is None:
                raise CalibrationError(f"instrument {inst.name!r}: {rows.size} rows; a length's rows come in pairs")
            e = points[pairs[:, 0]] - points[pairs[:, 1]]
            dist = np.linalg.norm(e, axis=1)
            u = e / np.maximum(dist, 1e-300)[:, None]
            s = scale[0::2]
            if inst.radius is not None:
                length = np.full(len(pairs), inst.radius)
            elif observed is None:
                raise CalibrationError(f"instrument {inst.name!r}: its pairs' distances are in their rows")
            else:
                length = observed[pairs[:, 0], MEASURED_DISTANCE]
            out.append(
                Contacts(
                    g,
                    pairs[:, 0],
                    np.array([np.nan if inst.radius is None else inst.radius]),
                    (dist - length)[:, None] * s,
                    (u / inst.noise_mm)[:, None, :],
                    np.zeros((len(pairs), 1, 0)),
                    pairs[:, 1],
                )
            )
            continue
        if inst.kind == "camera":
            if observed is None or poses.ndim != 3:
                raise CalibrationError(f"instrument {inst.name!r}: a camera's rows need their frames and pixels")
            obs = observed[rows]
            geo = fitted_geometry(inst, poses[rows], w, obs) if geometries is None else geometries[g]
            cam = inst.camera.with_intrinsics(geo[12:]) if inst.camera.fit_intrinsics else inst.camera
            res, dp, dq = camera_residuals(cam, pose_of(geo[:12]), poses[rows], obs[:, 2].astype(int), obs[:, :2])
            dp = dp * scale[..., None]
            if inst.geometry is not None:
                dq = dq[:, :, :0]
        else:
            obs = None if observed is None else observed[rows]
            geo = fitted_geometry(inst, points[rows], w, obs) if geometries is None else geometries[g]
            res, dp, dq = contact_residuals(inst, geo, points[rows], None if obs is None else obs[:, MEASURED_DISTANCE])
            dp = dp / inst.noise_mm
        out.append(Contacts(g, rows, geo, res * scale, dp, dq * scale[..., None]))
    return out


def touching(
    robot: Robot,
    motor: NDArray[np.float64],
    inst: Instrument,
    geometry: NDArray[np.float64],
    rng: np.random.Generator | None = None,
    target: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Motor readings near ``motor`` (M, n) at which the robot's measured point (the tool
    origin, or the tool-frame point ``target``) touches the instrument's ``geometry``: the
    smallest change of the readings (Newton steps on the contact residual, at most 0.2 rad
    each), and with ``rng`` the instrument's noise as the contact's residual (a simulated
    measurement). Configurations that do not reach the geometry in 60 steps, or only outside
    the joints' ranges, are left out, shape (M', n)."""
    moved, reached = touching_rows(robot, motor, inst, geometry, rng, target)
    return moved[reached]


def touching_rows(
    robot: Robot,
    motor: NDArray[np.float64],
    inst: Instrument,
    geometry: NDArray[np.float64],
    rng: np.random.Generator | None = None,
    target: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """:func:`touching` row by row: every row's moved readings (M, n) and whether it reached
    the geometry within the ranges (M,); a sphere's ``geometry`` may be one per row (M, 4)."""
    motor = np.array(motor, dtype=float)
    M, n = motor.shape
    goal = np.zeros((M, inst.components)) if rng is None else rng.normal(0.0, inst.noise_mm, (M, inst.components))
    tip = np.r_[np.zeros(3) if target is None else np.asarray(target, float), 1.0]

    def residual(m: NDArray[np.float64]) -> NDArray[np.float64]:
        p = (robot.forward_kinematics(m) @ tip)[:, :3]
        return contact_residuals(inst, geometry, p)[0] - goal

    h = 1e-6
    for _ in range(60):
        f = residual(motor)
        if np.abs(f).max() < 1e-10:
            break
        D = np.empty((M, inst.components, n))
        for j in range(n):
            step = np.zeros(n)
            step[j] = h
            D[:, :, j] = (residual(motor + step) - residual(motor - step)) / (2 * h)
        step = np.einsum("mnc,mc->mn", np.linalg.pinv(D), f)
        motor -= step * np.minimum(1.0, 0.2 / np.maximum(np.abs(step).max(axis=1), 1e-300))[:, None]
    reached = np.abs(residual(motor)).max(axis=1) < 1e-9
    # a revolute joint's reading a turn away is the same pose: back into the ranges
    turn = np.array([j.rotational for j in robot.joints]) & np.all(robot.transmission == np.diag(robot.ratios), axis=1)
    turn &= np.isclose(robot.ratios, 1.0)
    motor[:, turn] = np.mod(motor[:, turn] + np.pi, 2 * np.pi) - np.pi
    q = robot.joint_values(motor)
    inside = np.all((q >= robot.ranges[:, 0]) & (q <= robot.ranges[:, 1]), axis=1)
    return motor, reached & inside


def held_at_fit(data_instruments: tuple[Instrument, ...], contacts: list[Contacts]) -> tuple[Instrument, ...]:
    """The instruments with each unknown geometry held at its fit, its directions still
    eliminated: what rows other than the data's, generic rows of the same kind, are judged
    against."""
    fitted = {c.index: tuple(c.geometry.tolist()) for c in contacts}
    return tuple(
        dataclasses.replace(inst, held=fitted[g]) if inst.geometry is None and g in fitted else inst
        for g, inst in enumerate(data_instruments)
    )


def check_geometry(
    instruments: tuple[Instrument, ...],
    groups: list[NDArray[np.int_]],
    points: NDArray[np.float64],
    observed: NDArray[np.float64],
) -> None:
    """Raise :class:`CalibrationError` naming an instrument whose rows ``groups[g]`` cannot
    fix its unknown geometry (too few, or on a line: a plane touched along one line turns
    about it), at the modelled ``points`` (N, 3) of every row and their ``observed`` cells
    (N, 3: a distance sensor's distances)."""
    for inst, rows in zip(instruments, groups):
        if inst.kind == "length" and rows.size % 2:
            raise CalibrationError(f"instrument {inst.name!r}: {rows.size} rows; a length's rows come in pairs")
        if rows.size == 0 or inst.unknowns == 0 or inst.kind == "camera":
            continue  # a camera's images each fix its pose (checked with its pixels)
        geo = fitted_geometry(inst, points[rows], observed=observed[rows])
        _, _, dq = contact_residuals(inst, geo, points[rows], observed[rows, MEASURED_DISTANCE])
        A = dq.reshape(-1, dq.shape[2])
        sv = np.linalg.svd(A, compute_uv=False)
        if A.shape[0] < A.shape[1] or sv[-1] <= 1e-9 * max(float(sv[0]), 1e-300):
            raise CalibrationError(
                f"instrument {inst.name!r}: its {rows.size} contact rows do not determine its {inst.kind} "
                f"({inst.unknowns} unknowns): touch it at more places, spread out"
            )


def contacts_note(instruments: tuple[Instrument, ...], groups: list[NDArray[np.int_]]) -> str:
    """What the contact rows were, in words."""
    parts = []
    for inst, rows in zip(instruments, groups):
        if rows.size == 0:
            continue
        how = "given" if inst.geometry is not None else "fitted with the model"
        if inst.kind == "sphere" and inst.geometry is None and inst.radius is not None:
            how = f"radius {inst.radius:g} mm given, centre fitted with the model"
        if inst.kind == "length":
            how = f"{rows.size // 2} pairs, " + (
                "each its measured distance" if inst.radius is None else f"length {inst.radius:g} mm"
            )
        if inst.kind == "distance":
            how = "each row its measured distance, pivot " + ("given" if inst.geometry is not None else "fitted")
        what = inst.kind
        if inst.kind == "camera":
            what = "camera on the flange" if inst.camera.mount == "hand" else "camera, fixed"
        parts.append(f"{inst.name} ({what}, {rows.size} rows, noise {inst.noise_mm:g} {inst.unit}, {how})")
    return "contacts: " + "; ".join(parts)


def geometry_words(contacts: list[Contacts], instruments: tuple[Instrument, ...]) -> str:
    """The instruments' geometry of :func:`contacts_at`, in words (mm)."""

    def v(x: NDArray[np.float64], digits: int = 3) -> str:
        return "(" + ", ".join(f"{t:.{digits}f}" for t in x) + ")"

    parts = []
    for c in contacts:
        inst, g = instruments[c.index], c.geometry
        how = "given" if inst.geometry is not None else "fitted"
        if inst.kind == "plane":
            parts.append(f"{inst.name} normal {v(g[:3], 6)} offset {g[3]:.3f} ({how})")
        elif inst.kind == "sphere":
            how = "centre fitted, radius given" if inst.geometry is None and inst.radius is not None else how
            parts.append(f"{inst.name} centre {v(g[:3])} radius {g[3]:.3f} ({how})")
        elif inst.kind == "length":
            continue  # nothing fitted
        elif inst.kind == "camera":
            T = pose_of(g)
            what = "board" if inst.camera.mount == "hand" else "camera"
            deg = np.degrees(rotvec_from_rotation(T[:3, :3]))
            words = f"{inst.name}: the {what} at {v(T[:3, 3])}, rotation vector {v(deg, 4)} deg ({how})"
            if inst.camera.fit_intrinsics:
                words += f", intrinsics fx, fy, cx, cy {v(g[12:16], 2)} px, distortion {v(g[16:], 5)} (fitted)"
            parts.append(words)
        else:
            parts.append(f"{inst.name} {'pivot ' if inst.kind == 'distance' else ''}at {v(g)} ({how})")
    if not parts:
        return ""
    return "instruments at the calibrated model (mm, the robot's base frame): " + "; ".join(parts)


def contact_offsets(c: Contacts, inst: Instrument) -> NDArray[np.float64]:
    """Each contact row's point minus its nearest point of the instrument, mm, (m, 3): along
    a plane's normal or a sphere's radius, or the whole offset from a point (a residual as a
    vector, to draw beside measured positions')."""
    r = c.residuals * inst.noise_mm  # mm (unweighted contacts)
    if inst.kind in ("camera", "length"):
        return np.zeros((len(r), 3))  # pixels, not a displacement of the tool
    if inst.kind == "point":
        return r
    return r[:, :1] * (c.point_derivative[:, 0, :] * inst.noise_mm)  # unit normal or radius (or sight line)
