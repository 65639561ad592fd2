"""Typed reading of parsed TOML documents, with the key path in every error; rigid
frames in the forms model files give them."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from casadical.errors import CalibrationError
from casadical.kinematics.lie import rotation_from_rotvec, transform_from_twist

LENGTH_UNITS = {"mm": 1.0, "m": 1000.0}
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180}

MAX_MAGNITUDE = 1e9
"""Largest magnitude of any number in a model file."""

MAX_LENGTH_MM = 1e6
"""Largest length in a model (1 km): twists' moments, the tool, prismatic ranges."""

MAX_ANGLE_RAD = 1e3
"""Largest joint-value magnitude of a rotational joint (rad), about 160 turns."""


class Reader:
    """Typed access to a parsed TOML document with key paths in every error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, problem: str) -> CalibrationError:
        return CalibrationError(f"{self.source}: {key}: {problem}")

    def table(self, doc: Any, key: str) -> Mapping[str, Any]:
        if not isinstance(doc, Mapping):
            raise self.fail(key, f"expected a table, got {type(doc).__name__}")
        return doc

    def keys(self, doc: Mapping[str, Any], key: str, allowed: set[str]) -> None:
        for k in doc:
            if k not in allowed:
                raise self.fail(f"{key}.{k}" if key else k, f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def number(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"expected a number, got {value!r}")
        if isinstance(value, int) and abs(value) > MAX_MAGNITUDE:  # before float() can overflow
            raise self.fail(key, f"{value} is beyond the largest magnitude accepted, {MAX_MAGNITUDE:g}")
        if not math.isfinite(value):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        if abs(value) > MAX_MAGNITUDE:
            raise self.fail(key, f"{value!r} is beyond the largest magnitude accepted, {MAX_MAGNITUDE:g}")
        return float(value)

    def integer(self, value: Any, key: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected a whole number, got {value!r}")
        return value

    def vector(self, value: Any, key: str, size: int) -> np.ndarray:
        if not isinstance(value, list):
            raise self.fail(key, f"expected a list of {size} numbers, got {value!r}")
        if len(value) != size:
            raise self.fail(key, f"expected {size} numbers, got {len(value)}")
        return np.array([self.number(v, f"{key}[{i}]") for i, v in enumerate(value)])

    def string(self, value: Any, key: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(value, str):
            raise self.fail(key, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.fail(key, f"unknown value {value!r} (expected one of: {', '.join(choices)})")
        return value


NEAR_RIGID = 1e-5
"""A matrix rotation orthonormal to within this (a 6 to 8 digit export) is taken to be the
nearest rotation, with a warning; beyond it the matrix is refused."""


def read_frame(rd: Reader, doc: Mapping[str, Any], key: str, L: float, A: float) -> np.ndarray:
    """A rigid transform from ``twist``, ``matrix`` or ``translation`` + ``rotvec``."""
    rd.keys(doc, key, {"twist", "matrix", "translation", "rotvec"})
    if "twist" in doc:
        if len(doc) > 1:
            raise rd.fail(key, "give either twist, or translation/rotvec, or matrix")
        t = rd.vector(doc["twist"], f"{key}.twist", 6)
        return transform_from_twist(np.concatenate([t[:3] * L, t[3:]]))
    if "matrix" in doc:
        m = doc["matrix"]
        if not isinstance(m, list) or len(m) != 4:
            raise rd.fail(f"{key}.matrix", "expected 4 rows of 4 numbers")
        T = np.array([rd.vector(r, f"{key}.matrix[{i}]", 4) for i, r in enumerate(m)])
        R = T[:3, :3]
        off = float(np.abs(R.T @ R - np.eye(3)).max())
        if off > NEAR_RIGID or np.abs(T[3] - [0, 0, 0, 1]).max() > 0 or np.linalg.det(R) <= 0:
            raise rd.fail(
                f"{key}.matrix",
                f"not a rigid transform (rotation not orthonormal to {NEAR_RIGID:g}, or last row not 0 0 0 1)",
            )
        if off > 1e-9:
            # an instrument's export to 6-8 digits: the nearest rotation (polar factor)
            U, _, Vt = np.linalg.svd(R)
            T[:3, :3] = U @ Vt
            warnings.warn(
                f"{rd.source}: {key}.matrix: rotation orthonormal to {off:.2g} only (rounded digits): replaced by "
                "the nearest rotation",
                stacklevel=2,
            )
        T[:3, 3] *= L
        return T
    T = np.eye(4)
    if "translation" in doc:
        T[:3, 3] = rd.vector(doc["translation"], f"{key}.translation", 3) * L
    if "rotvec" in doc:
        T[:3, :3] = rotation_from_rotvec(rd.vector(doc["rotvec"], f"{key}.rotvec", 3) * A)
    return T


def joint_range(rd: Reader, doc: Mapping[str, Any], key: str, kind: str, L: float, A: float) -> tuple[float, float]:
    """A joint's ``range`` (default +-pi, prismatic 0 to 100 mm), in mm or rad."""
    if "range" not in doc:
        return (-math.pi, math.pi) if kind != "prismatic" else (0.0, 100.0)
    r = rd.vector(doc["range"], f"{key}.range", 2) * (L if kind == "prismatic" else A)
    if r[0] >= r[1]:
        raise rd.fail(f"{key}.range", f"lower limit {r[0]} is not below upper limit {r[1]}")
    return float(r[0]), float(r[1])
