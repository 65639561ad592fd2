"""The kinematics YAML of the Universal Robots description packages (``kinematics:`` with
``shoulder``, ``upper_arm``, ``forearm``, ``wrist_1``, ``wrist_2``, ``wrist_3``: per joint
the origin ``x, y, z`` in m and ``roll, pitch, yaw`` in rad of its frame in the previous
one, each joint turning about its own z; and a ``hash``), written from a 6R model and read
as one.

Frames, as the description's macro chains them: ``base_link`` (casadical's base frame) is
turned by pi about z to the frame the kinematics start from; each joint's origin is its
frame in the previous one; ``tool0`` is fixed to ``wrist_3`` (through ``flange``, the two
fixed turns of :data:`WRIST3_TO_TOOL0`). A joint frame has its z on the joint's axis and
its origin at the point of the axis nearest the previous origin, its x the previous x made
normal to z. The file can place ``tool0`` only on joint 6's axis and turned about it, so
the calibrated tool's remainder is written beside it as ``casadical_tcp``, the tool
centre point in ``tool0`` as the UR controller takes one (x, y, z in m, a rotation vector
rx, ry, rz in rad); the description ignores it, the controller's TCP setting takes it.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from casadical.errors import CalibrationError
from casadical.kinematics.lie import rotation_from_rotvec, rotvec_from_rotation, twist_from_line
from casadical.kinematics.model import Joint, Robot

JOINTS = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
KEYS = ("x", "y", "z", "roll", "pitch", "yaw")


def rotation_from_rpy(r: float, p: float, y: float) -> NDArray[np.float64]:
    """URDF's fixed-axis roll, pitch, yaw: ``Rz(y) Ry(p) Rx(r)``."""
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _frame(R: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


BASE_TO_KINEMATICS = _frame(rotation_from_rpy(0.0, 0.0, np.pi), np.zeros(3))
"""``base_link`` to the frame the kinematics start from (the macro's ``base_link_inertia``)."""

WRIST3_TO_TOOL0 = _frame(rotation_from_rpy(0.0, -np.pi / 2, -np.pi / 2), np.zeros(3)) @ _frame(
    rotation_from_rpy(np.pi / 2, 0.0, np.pi / 2), np.zeros(3)
)
"""``wrist_3_link`` to ``flange`` to ``tool0``, as the description fixes them."""

RANGES = ((-2 * np.pi, 2 * np.pi),) * 2 + ((-np.pi, np.pi),) + ((-2 * np.pi, 2 * np.pi),) * 3
"""The joint ranges of the UR arms (the elbow within +-pi)."""


def _check_6r(robot: Robot) -> None:
    if robot.n != 6 or not all(j.type == "revolute" for j in robot.joints):
        raise CalibrationError("UR kinematics: a model of six revolute joints (a UR arm) is expected")
    T = np.asarray(robot.transmission)
    if (T.size and not np.allclose(T, np.eye(6))) or not np.allclose(robot.ratios, 1.0):
        raise CalibrationError("UR kinematics: the file holds no transmission or ratios (the model has some)")


def joint_frames(robot: Robot) -> list[NDArray[np.float64]]:
    """The frames (4, 4) of the six joints at home in the robot's frame (module docstring)."""
    frames, prev = [], BASE_TO_KINEMATICS
    for tw in robot.twists:
        w = tw[3:] / np.linalg.norm(tw[3:])
        point = np.cross(w, tw[:3])  # the axis' point nearest the origin
        o = point + w * (w @ (prev[:3, 3] - point))  # ... nearest the previous origin
        x = prev[:3, 0] - (prev[:3, 0] @ w) * w
        if np.linalg.norm(x) < 1e-9:
            x = prev[:3, 1] - (prev[:3, 1] @ w) * w
        x /= np.linalg.norm(x)
        prev = _frame(np.column_stack([x, np.cross(w, x), w]), o)
        frames.append(prev)
    return frames


def ur_kinematics(robot: Robot) -> dict[str, Any]:
    """The UR kinematics document of a 6R model in its own base frame (its ``base``, an
    instrument registration, left out; compliance is not held)."""
    from casadical.io.urdf import rpy_from_rotation

    _check_6r(robot)
    frames = joint_frames(robot)
    doc: dict[str, Any] = {}
    prev = BASE_TO_KINEMATICS
    for name, F in zip(JOINTS, frames):
        E = np.linalg.inv(prev) @ F
        rpy = rpy_from_rotation(E[:3, :3])
        doc[name] = dict(zip(KEYS, [float(v) for v in np.r_[E[:3, 3] / 1000.0, rpy]]))
        prev = F
    tcp = np.linalg.inv(frames[-1] @ WRIST3_TO_TOOL0) @ robot.tool
    values = np.array([[doc[j][k] for k in KEYS] for j in JOINTS])
    digest = int.from_bytes(hashlib.sha256(values.round(12).tobytes()).digest()[:8], "big")
    doc["hash"] = f"calib_{digest}"
    rv = rotvec_from_rotation(tcp[:3, :3])
    return {
        "kinematics": doc,
        "casadical_tcp": dict(zip(("x", "y", "z", "rx", "ry", "rz"), [float(v) for v in np.r_[tcp[:3, 3] / 1e3, rv]])),
    }


def ur_kinematics_text(robot: Robot, source: str = "") -> str:
    """The document as YAML (PyYAML), with a comment on what it holds."""
    import yaml

    head = (
        f"# UR kinematics by casadical{' from ' + source if source else ''}: joint origins in m and rad, each joint "
        "turning about its own z\n# casadical_tcp: the tool centre point in tool0 (x, y, z m; rotation vector rad) "
        "for the controller's TCP setting; the description ignores it\n"
    )
    return head + yaml.safe_dump(ur_kinematics(robot), sort_keys=False)


def _numbers(entry: Any, keys: tuple[str, ...], where: str, path: str | Path) -> NDArray[np.float64]:
    """The values of ``keys`` in a table of the file: numbers, finite, lengths within 100 m."""
    if not isinstance(entry, dict) or any(k not in entry for k in keys):
        raise CalibrationError(f"{path}: {where}: expected the keys {', '.join(keys)}")
    try:
        v = np.array([float(entry[k]) for k in keys])
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: {where}: every value must be a number") from None
    if not np.all(np.isfinite(v)) or np.abs(v[:3]).max() > 100.0:
        raise CalibrationError(f"{path}: {where}: not finite, or beyond 100 m")
    return v


def robot_from_ur_kinematics(doc: Any, path: str | Path = "UR kinematics") -> Robot:
    """A 6R model from a UR kinematics document (``casadical_tcp`` applied where given)."""
    if not isinstance(doc, dict) or not isinstance(doc.get("kinematics"), dict):
        raise CalibrationError(f"{path}: expected a 'kinematics' table (a UR description's kinematics YAML)")
    kin = doc["kinematics"]
    T, joints = BASE_TO_KINEMATICS, []
    for name, jn in zip(JOINTS, NAMES):
        v = _numbers(kin.get(name), KEYS, f"kinematics.{name}", path)
        T = T @ _frame(rotation_from_rpy(*v[3:]), v[:3] * 1000.0)
        joints.append(Joint("revolute", twist_from_line(T[:3, 2], T[:3, 3]), RANGES[len(joints)], name=jn))
    tool = T @ WRIST3_TO_TOOL0
    if doc.get("casadical_tcp") is not None:
        c = _numbers(doc["casadical_tcp"], ("x", "y", "z", "rx", "ry", "rz"), "casadical_tcp", path)
        tool = tool @ _frame(rotation_from_rotvec(c[3:]), c[:3] * 1000.0)
    return Robot(tuple(joints), tool, name=f"UR kinematics {kin.get('hash', '')}".strip())


def load_ur_kinematics(path: str | Path) -> Robot:
    """A UR kinematics YAML file as a model."""
    import yaml

    from casadical.io.files import read_text

    p = Path(path)
    try:
        doc = yaml.safe_load(read_text(p))
    except yaml.YAMLError as e:
        raise CalibrationError(f"{p}: not YAML ({str(e).splitlines()[0]})") from None
    return robot_from_ur_kinematics(doc, p)
