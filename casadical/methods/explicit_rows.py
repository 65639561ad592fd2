"""The instruments' rows in the explicit method: each instrument's unknown geometry as
decision variables beside the robot's, and its rows' residuals in the one symbolic model.

Where the other methods fit an instrument's geometry at every model and eliminate it
(variable projection), the explicit method solves for both together: the same optimum. Each
variable is a change from the geometry fitted at the start, scaled to order one for IPOPT:

* plane: two tilts of the normal (``n = (n0 + a t1 + b t2) / |...|``) and its offset;
* sphere: the centre (and the radius where it is unknown);
* point: the point;
* camera: the fixed pose's left update ``exp(zeta^) F0``, and with ``fit_intrinsics`` the
  intrinsics (focal lengths relative, principal point in 100 px, distortion as it is);
* length: none (its length is known, or each pair's first row states it); a term is a pair of
  rows, both configurations' data;
* distance: the pivot; each row its measured distance.

The rigid motion the unknown geometry takes is a gauge here too; IPOPT's regularisation of
the flat Hessian keeps it near the start.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from casadical.coordinates.kernels import _exp_unit
from casadical.data.instruments import Instrument, contacts_at
from casadical.data.measurements import Measurements, row_poses
from casadical.kinematics import symbolic


@dataclass(frozen=True)
class RowsSpec:
    """What the explicit problem's structure needs of one instrument: its kind, its rows'
    count, whether its geometry is unknown, and a camera's mount and intrinsics fit."""

    kind: str
    rows: int
    unknown: bool
    radius_known: bool = False
    mount: str = ""
    fit_intrinsics: bool = False
    measured: bool = False

    @staticmethod
    def of(inst: Instrument, rows: int) -> RowsSpec:
        cam = inst.camera
        return RowsSpec(
            inst.kind,
            rows // 2 if inst.kind == "length" else rows,
            inst.geometry is None,
            inst.radius is not None,
            "" if cam is None else cam.mount,
            bool(cam is not None and cam.fit_intrinsics),
            inst.measures_distance,
        )

    @property
    def width(self) -> int:
        """Rows per term: a length's pair is two."""
        return 2 if self.kind == "length" else 1

    @property
    def n_vars(self) -> int:
        if not self.unknown or self.kind == "length":
            return 0
        if self.kind == "camera":
            return 6 + (9 if self.fit_intrinsics else 0)
        return {"plane": 3, "sphere": 3 if self.radius_known else 4, "point": 3, "distance": 3}[self.kind]

    @property
    def n_params(self) -> int:
        """The start geometry's parameters: plane ``n0, t1, t2, d0``; sphere ``c0, r0``;
        point ``c0``; camera ``F0`` (16) and the intrinsics (9); then the noise."""
        return {"plane": 10, "sphere": 4, "point": 3, "camera": 25, "length": 1, "distance": 3}[self.kind] + 1

    @property
    def components(self) -> int:
        return {"plane": 1, "sphere": 1, "point": 3, "camera": 2, "length": 1, "distance": 1}[self.kind]

    def names(self, name: str) -> list[str]:
        """The variables' names (none of them a coordinate a hold could name)."""
        if not self.unknown or self.kind == "length":
            return []
        if self.kind == "plane":
            return [f"{name}.tilt1", f"{name}.tilt2", f"{name}.offset"]
        if self.kind in ("sphere", "point", "distance"):
            return [f"{name}.c{a}" for a in "xyz"] + (
                [] if self.kind != "sphere" or self.radius_known else [f"{name}.r"]
            )
        out = [f"{name}.pose.{a}" for a in ("vx", "vy", "vz", "wx", "wy", "wz")]
        return out + (
            [f"{name}.{k}" for k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")]
            if self.fit_intrinsics
            else []
        )


def row_residual(spec: RowsSpec, w: ca.SX, pi: ca.SX, frame: ca.SX, d_obs: ca.SX, board: ca.SX, L: float) -> ca.SX:
    """One row's residual (its components, divided by the noise) from the row's modelled
    ``frame`` (4 x 4), the instrument's variables ``w`` and parameters ``pi``, the row's
    observed cells and (a camera's) board point."""
    noise = pi[spec.n_params - 1]
    p = frame[0:3, 3]
    if spec.kind == "plane":
        n0, t1, t2, d0 = pi[0:3], pi[3:6], pi[6:9], pi[9]
        if spec.unknown:
            n = n0 + w[0] * t1 + w[1] * t2
            n = n / ca.sqrt(ca.dot(n, n))
            d = d0 + L * w[2]
        else:
            n, d = n0, d0
        return (ca.dot(n, p) - d) / noise
    if spec.kind == "sphere":
        c, r = pi[0:3], pi[3]
        if spec.unknown:
            c = c + L * w[0:3]
            if not spec.radius_known:
                r = r + L * w[3]
        e = p - c
        return (ca.sqrt(ca.dot(e, e) + 1e-24) - r) / noise  # smooth where a point reaches the centre
    if spec.kind == "point":
        c = pi[0:3] + (L * w[0:3] if spec.unknown else 0)
        return (p - c) / noise
    if spec.kind == "distance":
        e = p - (pi[0:3] + (L * w[0:3] if spec.unknown else 0))
        return (ca.sqrt(ca.dot(e, e) + 1e-24) - d_obs[0]) / noise
    F = ca.reshape(pi[0:16], 4, 4)
    intr = pi[16:25]
    if spec.unknown:
        F = symbolic.transform_from_twist(ca.vertcat(L * w[0:3], w[3:6])) @ F
        if spec.fit_intrinsics:
            s = w[6:15]
            intr = ca.vertcat(
                intr[0] * (1 + s[0]),
                intr[1] * (1 + s[1]),
                intr[2] + 100 * s[2],
                intr[3] + 100 * s[3],
                intr[4:9] + s[4:9],
            )
    C, B = (frame, F) if spec.mount == "hand" else (F, frame)
    P = B[0:3, 0:3] @ board + B[0:3, 3]
    x = C[0:3, 0:3].T @ (P - C[0:3, 3])
    a, b = x[0] / x[2], x[1] / x[2]
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = (intr[i] for i in range(9))
    r2 = a * a + b * b
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    ad = a * rad + 2 * p1 * a * b + p2 * (r2 + 2 * a * a)
    bd = b * rad + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b
    return ca.vertcat(fx * ad + cx - d_obs[0], fy * bd + cy - d_obs[1]) / noise


def row_frame(rotational: tuple[bool, ...], twists: ca.SX, q: ca.SX, tool: ca.SX, target: ca.SX | None) -> ca.SX:
    """The modelled frame of a row: ``prod exp(xi_i q_i) G``, times its target's offset."""
    g = tool
    for i in range(len(rotational) - 1, -1, -1):
        g = _exp_unit(twists[:, i], q[i], rotational[i]) @ g
    return g if target is None else g @ target


def start_parameters(spec: RowsSpec, inst: Instrument, geometry: NDArray[np.float64]) -> NDArray[np.float64]:
    """The instrument's parameters (:attr:`RowsSpec.n_params`) from its geometry at the start."""
    from casadical.kinematics.lie import normals_of

    g = np.asarray(geometry, float)
    if spec.kind == "length":
        return np.r_[0.0 if inst.radius is None else inst.radius, inst.noise_mm]
    if spec.kind == "plane":
        t1, t2 = normals_of(g[:3])
        out = np.r_[g[:3], t1, t2, g[3]]
    elif spec.kind == "sphere":
        out = g[:4]
    elif spec.kind in ("point", "distance"):
        out = g[:3]
    else:
        F = np.eye(4)
        F[:3] = g[:12].reshape(3, 4)
        intr = g[12:21] if inst.camera.fit_intrinsics else inst.camera.intrinsics
        out = np.r_[F.T.reshape(-1), intr]
    return np.r_[out, inst.noise_mm]


def start_geometries(robot, data: Measurements, weights) -> dict[int, NDArray[np.float64]]:
    """Each instrument's geometry fitted at the start model (the known one where given)."""
    frames = row_poses(robot, data)
    found = contacts_at(data.instruments, data.instrument_rows(), frames, weights, observed=data.position)
    return {c.index: c.geometry for c in found}
