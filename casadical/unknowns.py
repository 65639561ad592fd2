"""What a fit solves for: one frozen value, from which every coordinate name and column
layout is derived.

Every calibration solves for each joint's axis (the Adjoint-error directions that move it:
two rotations about normals through the axis, and two translations along them for a
rotational joint) and the tool frame, and for the offsets of the targets the data name.
:class:`Unknowns` says what else: the transmission's reduction ratios and coupling terms,
the screw joints' pitches, joint offsets where the data identify them; and which of the
coordinates stay at their start values (``hold``: the ones the kind of measurement cannot
see, the tool beside targets).

The coordinates, in the order every covariance, Jacobian and name list uses
(:meth:`Unknowns.coordinate_names`):

* per joint ``Ji.rot_n1, Ji.rot_n2`` and, for a rotational joint, ``Ji.trans_n1, Ji.trans_n2``;
* ``tool.vx .. tool.wz``;
* per target ``target.NAME.vx ..`` (three for a point, six for a frame);
* ``ratio1 .. ratioN`` (``ratios``), ``couplingI,J`` (``couplings``), ``Cj.point``
  (``compliance``: the coefficients of the robot's compliance terms,
  :mod:`casadical.kinematics.compliance`), ``Ji.pitch`` (``screw_pitch``, screw joints
  only).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from casadical.errors import CalibrationError
from casadical.kinematics.model import Robot

TOOL_NAMES = ("tool.vx", "tool.vy", "tool.vz", "tool.wx", "tool.wy", "tool.wz")
COMPONENTS = ("vx", "vy", "vz", "wx", "wy", "wz")

Column = tuple[str, int, str]
"""One column of a step basis' tail: (kind, index, name); kind is ``tool``, ``target``,
``ratio``, ``coupling``, ``pitch``, ``compliance`` or ``offset``."""


@dataclass(frozen=True, kw_only=True)
class Unknowns:
    """What a calibration solves for beside the joints' axes, the tool and the targets.

    Attributes
    ----------
    ratios : bool
        The reduction ratios (the transmission's diagonal, eq. 33-37).
    couplings : bool
        The transmission's coupling terms (a decomposed screw's pitch ``h r4``, eq. 44-46).
    screw_pitch : bool
        The pitch of every screw joint, a coordinate ``Ji.pitch`` of its own.
    offsets : bool
        Joint offsets where the data identify them beside the rest (the free method; by
        eq. 7 none are, and the method says so).
    compliance : bool
        The coefficients of the robot's compliance terms (the model's ``[compliance]``;
        the front end gives a robot without one the default lumped model). Without it a
        model's compliance is kept as it is, not fitted.
    hold : frozenset of str
        Coordinates (names of :meth:`coordinate_names`) held at their start values.
    """

    ratios: bool = False
    couplings: bool = False
    screw_pitch: bool = False
    offsets: bool = False
    compliance: bool = False
    hold: frozenset[str] = frozenset()

    FLAGS = ("ratios", "couplings", "screw_pitch", "offsets", "compliance")
    """The names of the optional unknowns, as the command line and study files spell them."""

    def __post_init__(self) -> None:
        for name in self.FLAGS:
            if not isinstance(getattr(self, name), bool):
                raise CalibrationError(f"unknowns.{name}: expected True or False, got {getattr(self, name)!r}")
        if not isinstance(self.hold, frozenset):
            object.__setattr__(self, "hold", frozenset(self.hold))

    @property
    def flags(self) -> tuple[str, ...]:
        """The optional unknowns that are on, in :data:`FLAGS` order."""
        return tuple(name for name in self.FLAGS if getattr(self, name))

    def replace(self, **changes: object) -> Unknowns:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def holding(self, names: frozenset[str] | set[str]) -> Unknowns:
        """The same unknowns with ``names`` held too."""
        return self.replace(hold=self.hold | frozenset(names))

    def check(self, robot: Robot) -> None:
        """Raise :class:`CalibrationError` for an unknown the robot does not have."""
        if self.couplings and not robot.couplings:
            raise CalibrationError("couplings: the model's transmission has no coupling term to calibrate")
        if self.screw_pitch and "screw" not in robot.types:
            raise CalibrationError("screw_pitch: the model has no screw joint")
        if self.compliance and (robot.compliance is None or not robot.compliance.terms):
            raise CalibrationError("compliance: the model has no compliance term to calibrate")

    # ---------------------------------------------------------------- the coordinates

    def tail_columns(self, robot: Robot, offsets: tuple[int, ...] = ()) -> list[Column]:
        """The columns every step basis ends with, after the joints': tool (6), targets,
        ratios, couplings, compliance coefficients, screw pitches, then the offsets of the
        joints ``offsets``."""
        cols: list[Column] = [("tool", a, name) for a, name in enumerate(TOOL_NAMES)]
        cols += target_columns(robot)
        if self.ratios:
            cols += [("ratio", i, f"ratio{i + 1}") for i in range(robot.n)]
        if self.couplings:
            cols += [("coupling", c, f"coupling{i + 1},{j + 1}") for c, (i, j) in enumerate(robot.couplings)]
        if self.compliance and robot.compliance is not None:
            cols += [("compliance", c, name) for c, name in enumerate(robot.compliance.names)]
        if self.screw_pitch:  # last: the pitches move with the joint geometry (model sets)
            cols += [("pitch", i, f"J{i + 1}.pitch") for i in screw_joints(robot)]
        return cols + [("offset", i, f"offset{i + 1}") for i in offsets]

    def coordinate_names(self, robot: Robot) -> list[str]:
        """Names of the Adjoint-error coordinates: the joints', then :meth:`tail_columns`
        (no offsets: they are combinations of the others, eq. 7)."""
        return joint_coordinate_names(robot) + [name for _, _, name in self.tail_columns(robot)]

    def sizes(self, robot: Robot) -> tuple[int, int, int]:
        """Counts of the joints' coordinates, of the tail that is free in every model set
        (tool, targets, ratios, couplings, compliance: the relations constrain the
        geometry only) and of the screw pitches, which move with the joint geometry."""
        tail = self.tail_columns(robot)
        pitch = sum(kind == "pitch" for kind, _, _ in tail)
        return len(joint_coordinate_names(robot)), len(tail) - pitch, pitch


def screw_joints(robot: Robot) -> list[int]:
    """The screw joints, whose pitch is a coordinate when it is calibrated."""
    return [i for i, t in enumerate(robot.types) if t == "screw"]


def joint_coordinate_names(robot: Robot) -> list[str]:
    """Per joint ``rot_n1, rot_n2`` and, for a rotational joint, ``trans_n1, trans_n2``."""
    names: list[str] = []
    for i, j in enumerate(robot.joints):
        names += [f"J{i + 1}.rot_n1", f"J{i + 1}.rot_n2"]
        if j.rotational:
            names += [f"J{i + 1}.trans_n1", f"J{i + 1}.trans_n2"]
    return names


def target_columns(robot: Robot) -> list[Column]:
    """The targets' columns, index ``6 * target + component``: a point's three
    translations, a frame's six components."""
    cols: list[Column] = []
    for t, target in enumerate(robot.targets):
        for a in range(6 if target.frame else 3):
            cols.append(("target", 6 * t + a, f"target.{target.name}.{COMPONENTS[a]}"))
    return cols
