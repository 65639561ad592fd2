"""The measurement side of a model file: ``[base]`` (the robot's base frame in the
measurement frame) and ``[[targets]]`` (points or frames on the tool)."""

from __future__ import annotations

from typing import Any

import numpy as np

from casadical.io.reader import MAX_LENGTH_MM, Reader, read_frame
from casadical.kinematics.lie import rotation_from_rotvec, rotvec_from_rotation
from casadical.kinematics.model import Robot, Target


def read_base(rd: Reader, doc: Any, L: float, A: float) -> np.ndarray:
    """``[base]``: the robot's base frame in the measurement frame."""
    table = rd.table(doc, "base")
    if "twist" in table:
        raise rd.fail("base.twist", "give the base as translation + rotvec, or as matrix")
    return read_frame(rd, table, "base", L, A)


def read_targets(rd: Reader, items: Any, L: float, A: float) -> tuple[Target, ...]:
    """``[[targets]]``: named points (``translation``, or ``home``) or frames on the tool."""
    if not isinstance(items, list):
        raise rd.fail("targets", "expected an array of tables [[targets]]")
    out, seen = [], set()
    for k, item in enumerate(items):
        key = f"targets[{k}]"
        t = rd.table(item, key)
        rd.keys(t, key, {"name", "translation", "rotvec", "home", "frame"})
        if "name" not in t:
            raise rd.fail(key, "missing name")
        name = rd.string(t["name"], f"{key}.name")
        if not name.strip() or name != name.strip() or "," in name:
            raise rd.fail(f"{key}.name", f"{name!r}: expected a non-empty name without surrounding spaces or commas")
        if name in seen:
            raise rd.fail(f"{key}.name", f"{name!r} is declared twice")
        seen.add(name)
        if ("home" in t) == ("translation" in t):
            raise rd.fail(key, "give the target either by translation (in the tool frame) or by home, exactly one")
        frame = t.get("frame", "rotvec" in t)
        if not isinstance(frame, bool):
            raise rd.fail(f"{key}.frame", f"expected true or false, got {frame!r}")
        if "home" in t:
            if frame or "rotvec" in t:
                raise rd.fail(key, "a target given by home is a point: no rotvec, no frame")
            home = rd.vector(t["home"], f"{key}.home", 3) * L
            if np.abs(home).max() > MAX_LENGTH_MM:
                raise rd.fail(f"{key}.home", f"beyond {MAX_LENGTH_MM:g} mm")
            out.append(Target(name, np.eye(4), False, home))
            continue
        T = np.eye(4)
        T[:3, 3] = rd.vector(t["translation"], f"{key}.translation", 3) * L
        if np.abs(T[:3, 3]).max() > MAX_LENGTH_MM:
            raise rd.fail(f"{key}.translation", f"beyond {MAX_LENGTH_MM:g} mm")
        if "rotvec" in t:
            T[:3, :3] = rotation_from_rotvec(rd.vector(t["rotvec"], f"{key}.rotvec", 3) * A)
        out.append(Target(name, T, frame))
    return tuple(out)


def frames_document(robot: Robot) -> dict[str, Any]:
    """``[base]`` and ``[[targets]]`` of a robot, TOML-ready (empty when it has neither)."""
    doc: dict[str, Any] = {}
    if not np.array_equal(robot.base, np.eye(4)):
        doc["base"] = {
            "translation": robot.base[:3, 3].tolist(),
            "rotvec": rotvec_from_rotation(robot.base[:3, :3]).tolist(),
        }
    if robot.targets:
        doc["targets"] = []
        for t in robot.targets:
            entry: dict[str, Any] = {"name": t.name}
            if t.home is not None:
                entry["home"] = [float(x) for x in t.home]
            else:
                entry["translation"] = t.offset[:3, 3].tolist()
                if t.frame:
                    entry |= {"rotvec": rotvec_from_rotation(t.offset[:3, :3]).tolist(), "frame": True}
            doc["targets"].append(entry)
    return doc
