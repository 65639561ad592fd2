"""Measurement files: CSV with header ``q1,...,qn,x,y,z,qw,qx,qy,qz``, one row per pose.

Joint readings are motor angles (rad) where the model has a transmission, otherwise joint
values (rad, or mm for prismatic joints); position in mm; orientation as a unit quaternion.
Empty quaternion cells mark a position-only row (laser tracker).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from casadical.errors import CalibrationError
from casadical.io.files import read_text, write_text_atomic
from casadical.lie import quaternion_from_rotation, rotation_from_quaternion
from casadical.measurements import Measurements

QUATERNION_NORM_TOLERANCE = 1e-6


MAX_MAGNITUDE = 1e9
"""Largest magnitude of a reading or coordinate (mm, rad) accepted in a measurement file."""


def expected_header(n_joints: int) -> list[str]:
    """The header of a measurement file for ``n_joints`` joints."""
    return [f"q{i + 1}" for i in range(n_joints)] + ["x", "y", "z", "qw", "qx", "qy", "qz"]


def load_measurements(path: str | Path, n_joints: int | None = None) -> Measurements:
    """Read a measurement file, rejecting bad rows with their row and column named.

    Parameters
    ----------
    n_joints : int, optional
        The model's number of joints; the header must match it.
    """
    p = Path(path)
    text = read_text(p)
    csv.field_size_limit(1 << 20)
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as e:
        raise CalibrationError(f"{p}: not a CSV file: {e}") from None
    if not rows:
        raise CalibrationError(f"{p}: empty file, expected a header line")
    header = [h.strip() for h in rows[0]]
    n = len(header) - 7
    if n < 1 or header != expected_header(n):
        raise CalibrationError(f"{p}: line 1: header {','.join(header)!r} is not q1,...,qn,x,y,z,qw,qx,qy,qz")
    if n_joints is not None and n != n_joints:
        raise CalibrationError(f"{p}: line 1: {n} joint columns, the model has {n_joints} joints")
    motor, pos, quat, full = [], [], [], []
    for k, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise CalibrationError(f"{p}: line {k}: {len(row)} columns, expected {len(header)}")
        vals = []
        for name, cell in zip(header, row):
            cell = cell.strip()
            if cell == "" and name in ("qw", "qx", "qy", "qz"):
                vals.append(math.nan)
                continue
            try:
                v = float(cell)
            except ValueError:
                shown = cell if len(cell) <= 40 else cell[:40] + "..."
                raise CalibrationError(f"{p}: line {k}, column {name}: {shown!r} is not a number") from None
            if not math.isfinite(v):
                raise CalibrationError(f"{p}: line {k}, column {name}: {cell!r} is not finite")
            if abs(v) > MAX_MAGNITUDE:
                raise CalibrationError(f"{p}: line {k}, column {name}: {cell!r} is beyond {MAX_MAGNITUDE:g}")
            vals.append(v)
        q = np.array(vals[n + 3 :])
        missing = np.isnan(q)
        if missing.any() and not missing.all():
            raise CalibrationError(f"{p}: line {k}: give all four quaternion cells or none")
        if not missing.any():
            norm = float(np.linalg.norm(q))
            if abs(norm - 1) > QUATERNION_NORM_TOLERANCE:
                raise CalibrationError(
                    f"{p}: line {k}, columns qw..qz: quaternion norm {norm:.9g} is not 1 "
                    f"(tolerance {QUATERNION_NORM_TOLERANCE:g})"
                )
            q = q / norm
        else:
            q = np.array([1.0, 0, 0, 0])
        motor.append(vals[:n])
        pos.append(vals[n : n + 3])
        quat.append(q)
        full.append(not missing.any())
    if not motor:
        raise CalibrationError(f"{p}: no data rows")
    return Measurements(np.array(motor), np.array(pos), rotation_from_quaternion(np.array(quat)), np.array(full))


def save_measurements(data: Measurements, path: str | Path) -> None:
    """Write a measurement file (full precision); position-only rows get empty cells."""
    quat = quaternion_from_rotation(data.rotation)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(expected_header(data.n_joints))
    for i in range(data.n_poses):
        qcells = [repr(float(v)) for v in quat[i]] if data.has_orientation[i] else [""] * 4
        w.writerow([repr(float(v)) for v in data.motor[i]] + [repr(float(v)) for v in data.position[i]] + qcells)
    write_text_atomic(path, buf.getvalue())
