"""The robot model: joints, tool, transmission, declared relations, forward kinematics.

Forward kinematics (paper eq. 1 and 33):

.. math:: g(\\theta) = e^{\\hat\\xi_1 q_1} \\cdots e^{\\hat\\xi_n q_n} G, \\qquad q = C\\theta

with ``theta`` the motor readings, ``C`` the transmission (diagonal reduction ratios, plus
coupling terms such as the ball-screw spline's ``h r4`` of eq. 46), ``q`` the joint values
(rad, or mm for prismatic joints) and ``G`` the tool frame at home; a robot with a
compliance adds each joint's deflection under gravity to ``q``
(:mod:`casadical.kinematics.compliance`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from casadical.errors import CalibrationError
from casadical.kinematics.compliance import Compliance, deflections, gravity_torques
from casadical.kinematics.lie import joint_exponentials

JointType = Literal["revolute", "prismatic", "screw"]
JOINT_TYPES: tuple[str, ...] = ("revolute", "prismatic", "screw")

RelationKind = Literal["parallel", "perpendicular", "intersecting", "concurrent", "coaxial"]
RELATION_KINDS: dict[str, tuple[int, int | None]] = {
    # kind: (least, most) number of joints it ties
    "parallel": (2, None),
    "perpendicular": (2, 2),
    "intersecting": (2, 2),
    "concurrent": (3, None),
    "coaxial": (2, None),
}


MAX_JOINTS = 200
"""The longest chain casadical reads (model files, DH tables, URDF): the relation
detection grows with the square of the joints (200 joints: 8 to 16 s, under 400 MB)."""


@dataclass(frozen=True, eq=False)
class Joint:
    """One joint: its type, its twist at home and its range.

    Attributes
    ----------
    type : {"revolute", "prismatic", "screw"}
    twist : ndarray, shape (6,)
        ``(v, omega)``; revolute ``|omega| = 1, omega.v = 0``; screw ``omega.v = pitch``;
        prismatic ``omega = 0, |v| = 1``.
    range : (float, float)
        Joint-value limits (rad, or mm for prismatic), used for sampling poses.
    pitch : float
        mm/rad, only for screw joints.
    name : str
    """

    type: JointType
    twist: NDArray[np.float64]
    range: tuple[float, float] = (-np.pi, np.pi)
    pitch: float = 0.0
    name: str = ""

    @property
    def rotational(self) -> bool:
        """True for revolute and screw joints (a line in space, not only a direction)."""
        return self.type != "prismatic"

    @property
    def direction(self) -> NDArray[np.float64]:
        """The axis direction: ``omega``, or ``v`` for a prismatic joint."""
        return self.twist[3:] if self.rotational else self.twist[:3]

    @property
    def moment(self) -> NDArray[np.float64]:
        """The line moment ``v - h omega`` (zero for prismatic joints)."""
        if not self.rotational:
            return np.zeros(3)
        return self.twist[:3] - self.pitch * self.twist[3:]


@dataclass(frozen=True)
class Relation:
    """A declared relation between joint axes (0-based joint indices)."""

    kind: RelationKind
    joints: tuple[int, ...]

    def label(self) -> str:
        """Human-readable form with 1-based joint numbers, as in model files."""
        return f"{self.kind}({', '.join(str(j + 1) for j in self.joints)})"


@dataclass(frozen=True, eq=False)
class Target:
    """A point or frame carried by the tool: what an instrument measures.

    Attributes
    ----------
    name : str
    offset : ndarray, shape (4, 4)
        The target's frame in the tool frame (for a point, only the translation counts).
    frame : bool
        True when its orientation is measured too (a frame); False for a point (a
        tracker's reflector).
    home : ndarray, shape (3,), or None
        The point's measured position at home (all readings zero) in the measurement
        frame: it fixes the offset on whichever model is evaluated (:meth:`Robot.resolved`).
    """

    name: str
    offset: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    frame: bool = False
    home: NDArray[np.float64] | None = None


@dataclass(frozen=True, eq=False)
class Robot:
    """A serial robot in product-of-exponentials form.

    Attributes
    ----------
    joints : tuple of Joint
    tool : ndarray, shape (4, 4)
        Tool frame at home, ``G = exp(Gamma^)``.
    transmission : ndarray, shape (n, n)
        ``q = transmission @ theta``; identity when the readings are the joint values.
    relations : tuple of Relation
    name : str
    relation_tolerance : (float, float)
        Angle (rad) and distance (mm) beyond which a relation counts as broken.
    base : ndarray, shape (4, 4)
        The robot's base frame in the measurement frame (a tracker's registration):
        measured poses are ``base @ g(theta)``. Identity by default.
    targets : tuple of Target
        Points or frames on the tool that the measurements may name.
    compliance : Compliance or None
        Joint deflection under gravity (:mod:`casadical.kinematics.compliance`): the joint
        values become ``q = C theta + dq(C theta, payload)``.
    region : ndarray, shape (2, n), or None
        The lowest and highest readings of the data a calibrated model was determined from:
        where its accuracy holds (offsets and forms are fitted there by default; a program
        beyond it is an extrapolation). None for a model not calibrated.
    """

    joints: tuple[Joint, ...]
    tool: NDArray[np.float64]
    transmission: NDArray[np.float64] = field(default_factory=lambda: np.eye(0))
    relations: tuple[Relation, ...] = ()
    name: str = ""
    relation_tolerance: tuple[float, float] = (1e-6, 1e-4)
    base: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    targets: tuple[Target, ...] = ()
    compliance: Compliance | None = None
    region: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        n = len(self.joints)
        if self.region is not None:
            r = np.asarray(self.region, dtype=float)
            if r.shape != (2, n) or not np.all(np.isfinite(r)) or np.any(r[0] > r[1]):
                raise CalibrationError(f"region: expected lower and upper readings, shape (2, {n}), lower <= upper")
        if np.shape(self.base) != (4, 4):
            raise CalibrationError(f"base: shape {np.shape(self.base)}, expected (4, 4)")
        names = [t.name for t in self.targets]
        if len(set(names)) != len(names):
            raise CalibrationError(f"targets: repeated names in {names}")
        if self.transmission.size == 0:
            object.__setattr__(self, "transmission", np.eye(n))
        if self.transmission.shape != (n, n):
            raise CalibrationError(f"transmission: shape {self.transmission.shape}, expected ({n}, {n})")
        if self.compliance is not None:
            self.compliance.check(tuple(j.rotational for j in self.joints))

    @property
    def n(self) -> int:
        """Number of joints."""
        return len(self.joints)

    @property
    def twists(self) -> NDArray[np.float64]:
        """All joint twists, shape (n, 6)."""
        return np.array([j.twist for j in self.joints])

    @property
    def types(self) -> tuple[str, ...]:
        """Joint types in order."""
        return tuple(j.type for j in self.joints)

    @property
    def ratios(self) -> NDArray[np.float64]:
        """Diagonal of the transmission."""
        return np.diag(self.transmission).copy()

    @property
    def couplings(self) -> tuple[tuple[int, int], ...]:
        """Off-diagonal transmission entries (joint, motor) that are non-zero."""
        C = self.transmission
        return tuple((i, j) for i in range(self.n) for j in range(self.n) if i != j and C[i, j] != 0)

    @property
    def ranges(self) -> NDArray[np.float64]:
        """Joint-value ranges, shape (n, 2)."""
        return np.array([j.range for j in self.joints], dtype=float)

    def commanded(self, motor: ArrayLike) -> NDArray[np.float64]:
        """Joint values ``q = C theta`` without deflection, for readings of shape (..., n)."""
        return np.asarray(motor, dtype=float) @ self.transmission.T

    def joint_values(self, motor: ArrayLike, payload: ArrayLike | None = None) -> NDArray[np.float64]:
        """Joint values ``q = C theta`` for motor readings of shape (..., n), plus the
        deflection under gravity where the robot has a compliance (``payload``: kg per row)."""
        q = self.commanded(motor)
        if self.compliance is None or not self.compliance.terms:
            return q
        return q + self.deflections(q, payload).reshape(q.shape)

    def deflections(self, q: ArrayLike, payload: ArrayLike | None = None) -> NDArray[np.float64]:
        """Deflection under gravity at commanded joint values ``q`` (N, n); zeros without
        a compliance."""
        qq = np.atleast_2d(np.asarray(q, dtype=float))
        if self.compliance is None:
            return np.zeros_like(qq)
        return deflections(self.twists, self.rotational, self.tool, qq, self.compliance, payload)

    def gravity_torques(self, q: ArrayLike, payload: ArrayLike | None = None) -> NDArray[np.float64]:
        """The compliance terms' gravity torques at commanded joint values ``q`` (N, m)."""
        qq = np.atleast_2d(np.asarray(q, dtype=float))
        if self.compliance is None:
            return np.zeros((qq.shape[0], 0))
        return gravity_torques(self.twists, self.rotational, self.tool, qq, self.compliance, payload)

    @property
    def rotational(self) -> tuple[bool, ...]:
        """Per joint: revolute or screw (True), prismatic (False)."""
        return tuple(j.rotational for j in self.joints)

    def forward_kinematics(self, motor: ArrayLike, payload: ArrayLike | None = None) -> NDArray[np.float64]:
        """Tool pose for motor readings.

        Parameters
        ----------
        motor : array_like, shape (N, n) or (n,)
        payload : array_like, shape (N,), optional
            Payload mass per row (kg), for a robot with a compliance.

        Returns
        -------
        ndarray, shape (N, 4, 4) or (4, 4)
        """
        q = self.joint_values(motor, payload)
        g = product_of_exponentials(self.twists, q, self.tool)
        return g if _is_identity(self.base) else self.base @ g

    def target_index(self, names: tuple[str, ...]) -> dict[str, int]:
        """Index in :attr:`targets` of each named target (an error names a missing one)."""
        have = {t.name: k for k, t in enumerate(self.targets)}
        for nm in names:
            if nm not in have:
                raise CalibrationError(
                    f"target {nm!r}: the model declares no such target "
                    f"(it has: {', '.join(have) or 'none'}; declare it in [[targets]])"
                )
        return {nm: have[nm] for nm in names}

    def target_offsets(self) -> NDArray[np.float64]:
        """Each target's frame in the tool frame, shape (k + 1, 4, 4), with the identity
        (the tool origin) last, so that index -1 is the tool itself."""
        out = np.empty((len(self.targets) + 1, 4, 4))
        out[-1] = np.eye(4)
        for k, t in enumerate(self.targets):
            out[k] = t.offset
        return out

    def resolved(self) -> Robot:
        """The robot with every target given by its home position turned into an offset in
        the tool frame, for this robot's base and tool: ``(base G)^-1 home``."""
        if not any(t.home is not None for t in self.targets):
            return self
        inv = np.linalg.inv(self.base @ self.tool)
        targets = []
        for t in self.targets:
            if t.home is not None:
                off = np.eye(4)
                off[:3, 3] = inv[:3, :3] @ np.asarray(t.home, dtype=float) + inv[:3, 3]
                t = dataclasses.replace(t, offset=off, home=None)
            targets.append(t)
        return self.replace(targets=tuple(targets))

    def replace(self, **changes: object) -> Robot:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def region_samples(self, count: int = 200, seed: int = 0) -> NDArray[np.float64] | None:
        """``count`` readings drawn uniformly in :attr:`region` (seeded), or None without one."""
        if self.region is None:
            return None
        lo, hi = np.asarray(self.region, dtype=float)
        return np.random.default_rng(seed).uniform(lo, hi, (count, self.n))

    def with_twists(self, twists: ArrayLike, pitches: ArrayLike | None = None, **changes: object) -> Robot:
        """A copy with new joint twists (shape (n, 6)); types and ranges kept, and the
        pitches too unless new ones (shape (n,)) are given; ``changes``: other fields
        changed in the same copy (as :meth:`replace`)."""
        t = np.array(twists, dtype=float)  # a copy: each joint's twist a row of it
        h = [j.pitch for j in self.joints] if pitches is None else np.asarray(pitches, dtype=float).tolist()
        joints = tuple(Joint(j.type, t[i], j.range, h[i], j.name) for i, j in enumerate(self.joints))
        return self.replace(joints=joints, **changes)


def _is_identity(T: NDArray[np.float64]) -> bool:
    return bool(np.array_equal(T, np.eye(4)))


def product_of_exponentials(twists: ArrayLike, q: ArrayLike, tool: ArrayLike) -> NDArray[np.float64]:
    """``exp(xi_1 q_1) ... exp(xi_n q_n) G`` for a batch of joint values.

    Parameters
    ----------
    twists : array_like, shape (n, 6)
    q : array_like, shape (..., n)
    tool : array_like, shape (4, 4)

    Returns
    -------
    ndarray, shape (..., 4, 4)
    """
    xi = np.asarray(twists, dtype=float)
    qq = np.asarray(q, dtype=float)
    G = np.asarray(tool, dtype=float)
    flat = qq.reshape(-1, xi.shape[0])
    if flat.shape[0] <= _POE_CHUNK:
        return _poe(xi, flat, G).reshape(qq.shape[:-1] + (4, 4))
    # in chunks of poses: the joints' exponentials (n of them a pose) are one chunk's
    out = np.empty((flat.shape[0], 4, 4))
    for s in range(0, flat.shape[0], _POE_CHUNK):
        out[s : s + _POE_CHUNK] = _poe(xi, flat[s : s + _POE_CHUNK], G)
    return out.reshape(qq.shape[:-1] + (4, 4))


_POE_CHUNK = 8192
"""Poses per batch of :func:`product_of_exponentials`."""


def _poe(xi: NDArray[np.float64], q: NDArray[np.float64], tool: NDArray[np.float64]) -> NDArray[np.float64]:
    exps = joint_exponentials(xi, q)  # (M, n, 4, 4)
    g = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4))
    for i in range(xi.shape[0]):
        g = g @ exps[..., i, :, :]
    return g @ tool
