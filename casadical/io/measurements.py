"""Measurement files: CSV with header ``q1,...,qn,x,y,z`` then the orientation, one row per
measurement. The joint columns may carry the model's joint names instead, in the model's
order (``shoulder_pan_joint,...``), as a controller's log does.

Joint readings are motor angles where the model has a transmission, otherwise joint values
(rad, or degrees with ``joint_unit="deg"``; mm for prismatic joints); positions and a
distance column in mm, or in the unit ``position_unit`` gives (m, cm, um, in), converted to
mm as they are read. A comment line ``# joint unit: deg`` or ``# position unit: m`` before
the header declares the file's unit: read in another, the file is refused.
The orientation columns are one of: ``qw,qx,qy,qz`` (unit quaternion), ``rx,ry,rz``
(rotation vector), ``a,b,c`` (Euler angles in a declared scipy convention), a controller's
own: ``A,B,C`` (KUKA: Z-Y-X Euler angles, degrees) or ``W,P,R`` (Fanuc: fixed X-Y-Z,
degrees), or none (a laser tracker's position-only file). ABB's quaternion is
``qw,qx,qy,qz`` (w first). Empty orientation cells mark a position-only
row. An optional ``target`` column names the target each row measured; rows with equal
readings are one pose measured at several targets. An optional ``payload`` column gives
the payload mass of each row (kg, >= 0): a robot with a compliance deflects under it.
Lines starting with ``#`` are comments.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from casadical.data.camera import check_pixels
from casadical.data.instruments import MEASURED_DISTANCE, Instrument
from casadical.data.measurements import POSITION_UNITS, Measurements
from casadical.errors import CalibrationError
from casadical.io.files import read_text, write_text_atomic
from casadical.kinematics.lie import quaternion_from_rotation, rotation_from_quaternion

QUATERNION_NORM_TOLERANCE = 1e-6


MAX_MAGNITUDE = 1e9
"""Largest magnitude of a reading or coordinate (mm, rad) accepted in a measurement file."""


ORIENTATION_COLUMNS = {
    "quaternion": ("qw", "qx", "qy", "qz"),
    "rotvec": ("rx", "ry", "rz"),
    "euler": ("a", "b", "c"),
    "kuka": ("A", "B", "C"),
    "fanuc": ("W", "P", "R"),
}

CONTROLLER_EULER = {"kuka": "ZYX", "fanuc": "xyz"}
"""The Euler conventions of the controllers' own orientation columns (always degrees):
KUKA A, B, C turn about Z, then the new Y, then the new X; Fanuc W, P, R about the fixed X,
Y, Z."""


@dataclass(frozen=True)
class ReadOptions:
    """How to read a measurement file's numbers.

    Attributes
    ----------
    joint_unit : {"rad", "deg"}
        Unit of the readings of rotational joints (revolute, screw); prismatic readings
        are mm either way.
    euler : str or None
        The Euler convention of ``a,b,c`` orientation columns, in scipy's notation
        (``"zyx"`` extrinsic, ``"ZYX"`` intrinsic); needed when the file has them.
    angle_unit : {"rad", "deg"}
        Unit of ``rx,ry,rz`` and ``a,b,c`` orientation columns.
    position_unit : {"mm", "m", "cm", "um", "in"}
        Unit of the ``x,y,z`` and ``distance`` columns (a camera's pixel columns are
        pixels whatever it is); the positions read are in mm.
    """

    joint_unit: str = "rad"
    euler: str | None = None
    angle_unit: str = "rad"
    position_unit: str = "mm"

    def __post_init__(self) -> None:
        for name in ("joint_unit", "angle_unit"):
            if getattr(self, name) not in ("rad", "deg"):
                raise CalibrationError(f"{name}: expected rad or deg, got {getattr(self, name)!r}")
        if self.position_unit not in POSITION_UNITS:
            raise CalibrationError(
                f"position_unit: expected one of {', '.join(POSITION_UNITS)}, got {self.position_unit!r}"
            )
        if self.euler is not None:
            e = self.euler
            if len(e) != 3 or not (set(e) <= set("xyz") or set(e) <= set("XYZ")) or e[0] == e[1] or e[1] == e[2]:
                raise CalibrationError(
                    f"euler: {e!r} is not a convention such as zyx (extrinsic) or ZYX (intrinsic), as in scipy"
                )


MAX_POSES = 1_000_000
"""Most rows a measurement file, and most poses a command, may have."""

BYTES_PER_POSE = 4_000
"""Peak memory of a calibration per pose, the file's reading included (measured on the 6-DoF
robot with every verdict step, the whole process's peak RSS: 200 000 poses 0.36 GB free and
constrained, 0.74 GB explicit, whose IPOPT problem holds its Jacobian; 1 000 000 poses
1.43 GB free)."""


def expected_header(n_joints: int) -> list[str]:
    """The header of a measurement file for ``n_joints`` joints (quaternion form)."""
    return [f"q{i + 1}" for i in range(n_joints)] + ["x", "y", "z", "qw", "qx", "qy", "qz"]


_EXTRA = ("target", "payload", "instrument", "point", "u", "v", "distance")
"""Optional columns, anywhere in the header."""


def joint_columns(header: list[str], names: tuple[str, ...] | None = None) -> int:
    """How many leading columns of ``header`` are joint readings: ``q1,q2,...``, or the
    model's joint ``names`` in its order."""
    if names and len(set(names)) == len(names) and header[: len(names)] == list(names):
        return len(names)
    n = 0
    while n < len(header) and header[n] == f"q{n + 1}":
        n += 1
    return n


def _layout(
    p: Path, header: list[str], n_joints: int | None, names: tuple[str, ...] | None = None
) -> tuple[int, str, int | None]:
    """Number of joints, orientation form and the target column's index of a header."""
    shown = ",".join(header)
    for name in _EXTRA:
        if header.count(name) > 1:
            raise CalibrationError(f"{p}: line 1: column {name} appears {header.count(name)} times")
    target = header.index("target") if "target" in header else None
    cols = [h for h in header if h not in _EXTRA]
    n = joint_columns(cols, names)
    rest = cols[n:]
    form = next((f for f, c in ORIENTATION_COLUMNS.items() if rest == ["x", "y", "z", *c]), None)
    if rest == ["x", "y", "z"]:
        form = "none"
    if not rest and "instrument" in header:
        form = "contacts"  # every row touches an instrument: no measured pose
    if "distance" in header and "instrument" not in header:
        raise CalibrationError(
            f"{p}: line 1: a distance column is a distance sensor's or a length's: it needs an instrument column"
        )
    pixel = [c for c in ("point", "u", "v") if c in header]
    if pixel and (len(pixel) < 3 or "instrument" not in header):
        raise CalibrationError(f"{p}: line 1: a camera's rows need an instrument column and all of point, u and v")
    if n < 1 or form is None:
        raise CalibrationError(
            f"{p}: line 1: header {shown!r} is not q1,...,qn (or the joints' names),x,y,z followed by qw,qx,qy,qz, "
            "rx,ry,rz, a,b,c, A,B,C (KUKA), W,P,R (Fanuc) or nothing (and optional target, payload and instrument "
            "columns; an instrument column alone: contacts)"
        )
    if n_joints is not None and n != n_joints:
        raise CalibrationError(f"{p}: line 1: {n} joint columns, the model has {n_joints} joints")
    return n, form, target


def load_measurements(
    path: str | Path,
    n_joints: int | None = None,
    options: ReadOptions | None = None,
    rotational: tuple[bool, ...] | None = None,
    joints: tuple[str, ...] | None = None,
    instruments: tuple[Instrument, ...] = (),
) -> Measurements:
    """Read a measurement file, rejecting bad rows with their row and column named.

    Parameters
    ----------
    n_joints : int, optional
        The model's number of joints; the header must match it.
    options : ReadOptions, optional
        Units and the Euler convention.
    rotational : tuple of bool, optional
        Which joints are rotational (their readings take ``options.joint_unit``); all
        of them by default.
    joints : tuple of str, optional
        The model's joint names: joint columns so named are read like ``q1..qn``.
    instruments : tuple of Instrument
        The instruments an ``instrument`` column may name (a contact row: its pose cells
        empty, or absent: :mod:`casadical.io.instruments`).
    """
    p = Path(path)
    opts = options or ReadOptions()
    text = read_text(p)
    bound = _data_lines(text) - 1
    _check_row_count(p, bound, MEASUREMENT_LIMIT)  # before parsing: see _data_lines
    if rotational is None or any(rotational):
        _check_joint_unit(p, text, opts.joint_unit)
    _check_position_unit(p, text, opts.position_unit)
    records = _csv_records(p, text)
    first = next(records, None)
    if first is None:
        raise CalibrationError(f"{p}: empty file, expected a header line")
    header = [h.strip() for h in first[1]]
    n, form, tcol = _layout(p, header, n_joints, joints)
    if form == "euler" and opts.euler is None:
        raise CalibrationError(f"{p}: line 1: Euler columns a,b,c need their convention (--euler, e.g. zyx)")
    if form in CONTROLLER_EULER and opts.euler is not None:
        cols = ",".join(ORIENTATION_COLUMNS[form])
        raise CalibrationError(
            f"{p}: line 1: columns {cols} are {form.upper() if form == 'kuka' else form.capitalize()}'s own "
            f"convention ({CONTROLLER_EULER[form]}, degrees); --euler applies to a,b,c columns"
        )
    ocols = ORIENTATION_COLUMNS.get(form, ())
    pcol = header.index("payload") if "payload" in header else None
    icol = header.index("instrument") if "instrument" in header else None
    known = {i.name: g for g, i in enumerate(instruments)}
    if icol is not None and not instruments:
        raise CalibrationError(f"{p}: line 1: an instrument column names instruments: give their file (--instruments)")
    camera_cols = [header.index(c) for c in ("u", "v", "point")] if "point" in header else []
    dcol = header.index("distance") if "distance" in header else None
    paired = np.zeros(len(instruments), int)  # each measured length's rows so far: pairs' first rows state it
    touched: list[int] = []
    # the rows go straight into arrays (lists of a million rows' cells take ten times the
    # file's size): at most ``bound`` rows, trimmed to the ones read
    n_o = len(ocols)
    values = np.empty((max(bound, 0), n + 3 + n_o))
    payload = np.empty(max(bound, 0)) if pcol is not None else None
    names: list[str] = []
    count = 0
    for k, row in records:
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise CalibrationError(f"{p}: line {k}: {len(row)} columns, expected {len(header)}")
        vals = values[count]
        j = 0
        contact = icol is not None and bool(row[icol].strip())
        if icol is not None:
            name_ = row[icol].strip()
            if contact and name_ not in known:
                raise CalibrationError(
                    f"{p}: line {k}, column instrument: {_shown(name_)!r} is not in the instruments file "
                    f"({', '.join(known)})"
                )
            if not contact and form == "contacts":
                raise CalibrationError(f"{p}: line {k}, column instrument: empty; a file without x,y,z is contacts")
            touched.append(known[name_] if contact else -1)
        if form == "contacts":
            vals[n : n + 3] = 0.0  # no position columns: a contact's are never read
        camera = contact and instruments[known[row[icol].strip()]].kind == "camera"
        if camera_cols:  # checked on every row: only a camera's has a pixel
            pixel = _pixel_cells(p, k, header, row, camera_cols, instruments[touched[-1]] if camera else None)
        for c, (name, cell) in enumerate(zip(header, row)):
            cell = cell.strip()
            if c == icol or c in camera_cols or c == dcol:
                continue
            if contact and (name in ("x", "y", "z") or name in ocols):
                if cell:
                    raise CalibrationError(
                        f"{p}: line {k}, column {name}: a contact row (instrument {row[icol].strip()!r}) has no "
                        "measured pose; leave its cells empty"
                    )
                vals[j] = 0.0 if name in ("x", "y", "z") else math.nan
                j += 1
                continue
            if c == tcol:
                if not cell and not contact:
                    raise CalibrationError(f"{p}: line {k}, column target: empty; name the target")
                names.append(cell)  # empty on a contact row: the tool origin touched it
                continue
            if cell == "" and name in ocols:
                vals[j] = math.nan
                j += 1
                continue
            v = _cell_value(p, k, name, cell)
            if c == pcol:
                if v < 0:
                    raise CalibrationError(f"{p}: line {k}, column payload: {_shown(cell)!r} is negative (kg)")
                payload[count] = v
                continue
            vals[j] = v
            j += 1
        if camera:
            # after the pose cells, which a contact row's x, y, z (beside a tracker's rows) zero
            vals[n : n + 3] = pixel
        if contact and instruments[touched[-1]].measures_distance:
            inst = instruments[touched[-1]]
            first = inst.kind == "distance" or paired[touched[-1]] % 2 == 0
            paired[touched[-1]] += 1
            if first:
                vals[n + MEASURED_DISTANCE] = _distance_cell(p, k, row, dcol, inst, opts.position_unit)
            elif dcol is not None and row[dcol].strip():
                raise CalibrationError(
                    f"{p}: line {k}, column distance: the second row of a pair of {inst.name!r}; its distance is "
                    "on the pair's first row: leave this cell empty"
                )
        elif dcol is not None and row[dcol].strip():
            raise CalibrationError(
                f"{p}: line {k}, column distance: only a distance sensor's or a measured length's row has a "
                "distance; leave it empty"
            )
        o = vals[n + 3 :]
        missing = np.isnan(o)
        if missing.any() and not missing.all():
            raise CalibrationError(f"{p}: line {k}: give all {n_o} orientation cells or none")
        if form == "quaternion" and o.size and not missing.any():
            norm = float(np.linalg.norm(o))
            if abs(norm - 1) > QUATERNION_NORM_TOLERANCE:
                raise CalibrationError(
                    f"{p}: line {k}, columns qw..qz: quaternion norm {norm:.9g} is not 1 "
                    f"(tolerance {QUATERNION_NORM_TOLERANCE:g})"
                )
        count += 1
    if not count:
        raise CalibrationError(f"{p}: no data rows")
    values = values[:count]
    orient = values[:, n + 3 :]
    has = np.zeros(count, bool) if n_o == 0 else ~np.isnan(orient[:, 0])
    rotation = np.broadcast_to(np.eye(3), (count, 3, 3)).copy()
    if has.any():
        rotation[has] = _rotations(orient[has], form, opts)
    m = values[:, :n].copy()
    if opts.joint_unit == "deg":
        mask = np.ones(n, bool) if rotational is None else np.array(rotational, bool)
        m[:, mask] = np.radians(m[:, mask])
    pos = values[:, n : n + 3].copy()
    pl = None if payload is None else payload[:count].copy()
    contacts = {} if icol is None else {"instrument": np.array(touched, dtype=int), "instruments": tuple(instruments)}
    if tcol is None:
        out = Measurements(m, pos, rotation, has, payload=pl, **contacts, position_unit=opts.position_unit)
    else:
        order = list(dict.fromkeys(x for x in names if x))
        lookup = {x: i for i, x in enumerate(order)}
        index = np.array([lookup[x] if x else -1 for x in names], dtype=int)
        out = Measurements(m, pos, rotation, has, index, tuple(order), pl, **contacts, position_unit=opts.position_unit)
    # to mm: every row's cells are lengths (a position, a distance, or zeros) but a camera's,
    # its pixel and board point (the array is this call's own)
    out.position[~out.camera_rows()] *= POSITION_UNITS[opts.position_unit][0]
    return out


def _distance_cell(p: Path, k: int, row: list[str], col: int | None, inst: Instrument, unit: str = "mm") -> float:
    """A distance sensor's (or a measured length's first) row's distance cell, in the file's
    position ``unit``: a positive finite number."""
    if col is None:
        raise CalibrationError(
            f"{p}: line {k}: instrument {inst.name!r} measures distances: the file needs a distance column"
        )
    cell = row[col].strip()
    v = _cell_value(p, k, "distance", cell, f" ({unit})")
    if v <= 0:
        raise CalibrationError(f"{p}: line {k}, column distance: {_shown(cell)!r} is not a positive length ({unit})")
    return v


def _pixel_cells(p: Path, k: int, header: list[str], row: list[str], cols: list[int], inst) -> list[float]:
    """A row's u, v and point cells: a camera row's pixel and board point (checked against its
    image and board), empty on any other row."""
    cells = [row[c].strip() for c in cols]
    if inst is None:
        full = next((header[c] for c, cell in zip(cols, cells) if cell), None)
        if full:
            raise CalibrationError(f"{p}: line {k}, column {full}: only a camera's row has a pixel; leave it empty")
        return [0.0, 0.0, 0.0]
    out = [_cell_value(p, k, header[c], cell) for c, cell in zip(cols, cells)]
    if out[2] != int(out[2]):
        raise CalibrationError(f"{p}: line {k}, column point: {_shown(cells[2])!r} is not a board point's index")
    try:
        check_pixels(inst.camera, np.array([int(out[2])]), np.array([out[:2]]), f"{p}: line {k}")
    except CalibrationError as e:
        raise CalibrationError(str(e)) from None
    return out


def _rotations(o: np.ndarray, form: str, opts: ReadOptions) -> np.ndarray:
    if form == "quaternion":
        return rotation_from_quaternion(o / np.linalg.norm(o, axis=1, keepdims=True))
    if form in CONTROLLER_EULER:
        return Rotation.from_euler(CONTROLLER_EULER[form], o, degrees=True).as_matrix()
    deg = opts.angle_unit == "deg"
    if form == "rotvec":
        return Rotation.from_rotvec(o, degrees=deg).as_matrix()
    return Rotation.from_euler(opts.euler, o, degrees=deg).as_matrix()


def save_measurements(
    data: Measurements,
    path: str | Path,
    *,
    orientation: bool = True,
    joint_unit: str = "rad",
    rotational: tuple[bool, ...] | None = None,
    comment: str = "",
    position_unit: str = "mm",
) -> None:
    """Write a measurement file (full precision); position-only rows get empty cells.

    ``orientation=False`` writes no orientation columns (a tracker's file); ``joint_unit
    ="deg"`` writes the rotational joints' readings (``rotational``, default all) in
    degrees, ``position_unit`` the positions and distances in that unit (a camera's
    pixels as they are); ``comment`` lines go first, after ``#``, then the lines that
    declare the joint unit (:data:`JOINT_UNIT_COMMENT`) and the positions'
    (:data:`POSITION_UNIT_COMMENT`), which :func:`load_measurements` checks.
    """
    if position_unit not in POSITION_UNITS:
        raise CalibrationError(f"position_unit: expected one of {', '.join(POSITION_UNITS)}, got {position_unit!r}")
    if orientation is False and data.has_orientation.any():
        raise CalibrationError("save_measurements: orientation=False would drop measured orientations")
    if data.uses_targets:
        # a measured row's target cell must name one (an empty one is refused as a missing
        # label); a contact's may be empty: the tool origin touched
        origin = np.flatnonzero((data.target < 0) & (data.instrument < 0 if data.contacts else True))
        if origin.size:
            raise CalibrationError(
                f"save_measurements: row {origin[0]} measured the tool origin beside rows of named targets, which a "
                "file cannot say (an empty target cell is a missing label): give the model a target at the tool origin"
            )
    motor = data.motor.copy()
    if joint_unit == "deg":
        mask = np.ones(data.n_joints, bool) if rotational is None else np.array(rotational, bool)
        motor[:, mask] = np.degrees(motor[:, mask])
    quat = quaternion_from_rotation(data.rotation)
    buf = io.StringIO()
    for line in comment.splitlines():
        buf.write(f"# {line}\n")
    buf.write(joint_unit_comment(joint_unit))
    buf.write(f"# position unit: {position_unit}\n")
    w = csv.writer(buf, lineterminator="\n")
    targets = data.uses_targets
    # contacts only: no pose columns; beside poses: their cells left empty
    posed = not data.contacts or bool(np.any(data.instrument < 0))
    header = expected_header(data.n_joints) if orientation else expected_header(data.n_joints)[:-4]
    header = header if posed else header[: data.n_joints]
    payload = data.payload is not None
    names = [i.name for i in data.instruments]
    cams = data.camera_rows()
    position = data.position / POSITION_UNITS[position_unit][0]  # a camera row's cells: below, as they are
    # the rows that state a distance: a sensor's every row, a measured length's pairs' first
    stated = np.zeros(data.n_poses, bool)
    for inst, rows in zip(data.instruments, data.instrument_rows()) if data.contacts else ():
        if inst.measures_distance:
            stated[rows if inst.kind == "distance" else rows[0::2]] = True
    extra = (
        (["target"] if targets else [])
        + (["payload"] if payload else [])
        + (["instrument"] if data.contacts else [])
        + (["point", "u", "v"] if cams.any() else [])
        + (["distance"] if stated.any() else [])
    )
    w.writerow(header + extra)
    for i in range(data.n_poses):
        touch = data.contacts and data.instrument[i] >= 0
        qcells = [repr(float(v)) for v in quat[i]] if data.has_orientation[i] else [""] * 4
        tcell = [data.target_names[data.target[i]] if data.target[i] >= 0 else ""] if targets else []
        pcell = [repr(float(data.payload[i]))] if payload else []
        icell = [names[data.instrument[i]] if touch else ""] if data.contacts else []
        pose = [""] * 3 if touch else [repr(float(v)) for v in position[i]]
        numbers = [repr(float(v)) for v in motor[i]] + (pose + (qcells if orientation else []) if posed else [])
        ccell = []
        if cams.any():
            u, v, j = data.position[i]
            ccell = [str(int(j)), repr(float(u)), repr(float(v))] if cams[i] else [""] * 3
        dcell = ([repr(float(position[i, MEASURED_DISTANCE]))] if stated[i] else [""]) if stated.any() else []
        w.writerow(numbers + tcell + pcell + icell + ccell + dcell)
    write_text_atomic(path, buf.getvalue())


def _shown(cell: str) -> str:
    """A cell as an error shows it: 40 characters at most."""
    return cell if len(cell) <= 40 else cell[:40] + "..."


MEASUREMENT_LIMIT = "casadical calibrates at most {limit} (about {gb:.0f} GB at {kb:.0f} KB a pose)"
CONFIGURATION_LIMIT = "a configuration file holds at most {limit}"


def _check_row_count(p: Path, rows: int, limit: str) -> None:
    """The one-line refusal of a file beyond :data:`MAX_POSES` rows (``limit``: its words)."""
    if rows > MAX_POSES:
        words = limit.format(limit=MAX_POSES, gb=MAX_POSES * BYTES_PER_POSE / 1e9, kb=BYTES_PER_POSE / 1e3)
        raise CalibrationError(f"{p}: {rows} rows; {words}")


def _data_lines(text: str) -> int:
    """Lines that are neither blank nor comments, counted without splitting the text (a
    file beyond the row limit is refused before it is parsed: parsing a million rows
    into lists takes ten times the file's size)."""
    return sum(1 for _ in re.finditer(r"^[ \t]*[^#\s]", text, re.M))


def _csv_rows(p: Path, text: str) -> list[list[str]]:
    """The rows of a CSV text; a field too long for a number or a malformed file is one
    line's error naming the file."""
    csv.field_size_limit(1 << 20)
    try:
        return list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as e:
        raise CalibrationError(f"{p}: not a CSV file: {e}") from None


def _csv_records(p: Path, text: str) -> Iterator[tuple[int, list[str]]]:
    """The rows of a CSV text that are not comment lines, one at a time, each with the
    line of the file it ends on; a malformed file is one line's error naming the file."""
    csv.field_size_limit(1 << 20)
    reader = csv.reader(io.StringIO(text, newline=""))
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as e:
            raise CalibrationError(f"{p}: not a CSV file: line {reader.line_num}: {e}") from None
        if row and row[0].lstrip().startswith("#"):
            continue
        yield reader.line_num, row


def _cell_value(p: Path, k: int, column: str, cell: str, unit: str = "") -> float:
    """A number cell of line ``k``, finite and within :data:`MAX_MAGNITUDE`; anything else is
    the one line's error naming the file, line and column (``unit`` appended, as " (mm)")."""
    try:
        v = _number(cell)
    except ValueError:
        raise CalibrationError(f"{p}: line {k}, column {column}: {_shown(cell)!r} is not a number{unit}") from None
    if not math.isfinite(v):
        raise CalibrationError(f"{p}: line {k}, column {column}: {_shown(cell)!r} is not finite{unit}")
    if abs(v) > MAX_MAGNITUDE:
        raise CalibrationError(f"{p}: line {k}, column {column}: {_shown(cell)!r} is beyond {MAX_MAGNITUDE:g}{unit}")
    return v


def _number(cell: str) -> float:
    """A CSV cell as a number, as a spreadsheet writes one: Python's digit separators
    (``1_0`` is 10 to ``float``) are no number here."""
    if "_" in cell:
        raise ValueError(cell)
    return float(cell)


JOINT_UNIT_COMMENT = re.compile(r"#\s*joint unit:\s*(rad|deg)\b")
"""The comment line by which a file of configurations says its rotational joints' unit
(``# joint unit: deg``, then anything): :func:`joint_unit_comment` writes it,
:func:`load_configurations` holds a reader to it."""


def joint_unit_comment(unit: str) -> str:
    """The comment line (with its newline) that declares a file's joint unit."""
    return f"# joint unit: {unit} (prismatic joints: mm)\n"


def declared_joint_unit(text: str) -> tuple[str, int] | None:
    """The unit a file's ``# joint unit: ...`` comment line declares and that line's
    number (from 1), or None (:func:`_declared`)."""
    return _declared(text, JOINT_UNIT_COMMENT)


POSITION_UNIT_COMMENT = re.compile(r"#\s*position unit:\s*(" + "|".join(POSITION_UNITS) + r")\b")
"""The comment line by which a measurement file says its positions' unit (``# position
unit: m``): :func:`save_measurements` writes ``mm``, :func:`load_measurements` holds a
reader to it."""


def _declared(text: str, pattern: re.Pattern) -> tuple[str, int] | None:
    """The unit a comment line of ``pattern`` declares and that line's number (from 1), or
    None: among the comment and blank lines before the header, where the writers put it
    (a million rows are not searched)."""
    for k, line in enumerate(_leading_lines(text), start=1):
        m = pattern.match(line.strip())
        if m:
            return m.group(1), k
    return None


def _check_position_unit(path: Path, text: str, unit: str) -> None:
    """Refuse a file whose declared position unit is not the one it is read in."""
    declared = _declared(text, POSITION_UNIT_COMMENT)
    if declared is not None and declared[0] != unit:
        raise CalibrationError(
            f"{path}: line {declared[1]}: its positions are in {declared[0]}, read here as {unit}: "
            f"give --position-unit {declared[0]}"
        )


def _leading_lines(text: str) -> Iterator[str]:
    """The lines up to the first that is neither blank nor a comment."""
    start = 0
    while start < len(text):
        end = text.find("\n", start)
        end = len(text) if end < 0 else end
        line = text[start:end]
        if line.strip() and not line.lstrip().startswith("#"):
            return
        yield line
        start = end + 1


def _check_joint_unit(path: Path, text: str, unit: str) -> None:
    """Refuse a file whose declared joint unit is not the one it is read in: read in the
    wrong unit, every pose is another."""
    declared = declared_joint_unit(text)
    if declared is not None and declared[0] != unit:
        raise CalibrationError(
            f"{path}: line {declared[1]}: its readings are in {declared[0]}, read here as {unit}: "
            f"give --joint-unit {declared[0]}"
        )


def load_configurations(
    path: str | Path,
    n_joints: int,
    joint_unit: str | None = "rad",
    rotational: tuple[bool, ...] | None = None,
    joints: tuple[str, ...] | None = None,
) -> np.ndarray:
    """Readings only: a CSV whose header starts ``q1,...,qn`` or the model's joint names
    ``joints`` (further columns, such as a measurement file's, are ignored), one
    configuration per row; shape (N, n), in rad and mm.

    ``joint_unit`` is the rotational joints' unit in the file; a file that declares
    another (``# joint unit: deg``, as :func:`save_configurations` writes) is refused: read
    in the wrong unit, every pose is another. None: the unit the file declares, rad where
    it declares none.
    """
    p = Path(path)
    text = read_text(p)
    _check_row_count(p, _data_lines(text) - 1, CONFIGURATION_LIMIT)
    declared = declared_joint_unit(text)
    if joint_unit is None:
        joint_unit = "rad" if declared is None else declared[0]
    _check_joint_unit(p, text, joint_unit)
    records = [(k, r) for k, r in _csv_records(p, text) if r]
    if not records:
        raise CalibrationError(f"{p}: empty file, expected a header line")
    _check_row_count(p, len(records) - 1, CONFIGURATION_LIMIT)
    line, first = records[0]
    header = [h.strip() for h in first]
    want = [f"q{i + 1}" for i in range(n_joints)]
    if joints and len(joints) == n_joints and joint_columns(header, joints) == n_joints:
        want = list(joints)
    if header[:n_joints] != want:
        named = f" (or {','.join(joints)})" if joints else ""
        raise CalibrationError(
            f"{p}: line {line}: header {','.join(header)!r} does not start with {','.join(want)}{named}"
        )
    out = []
    for k, row in records[1:]:
        if all(not c.strip() for c in row):
            continue
        if len(row) < n_joints:
            raise CalibrationError(f"{p}: line {k}: {len(row)} columns, expected at least {n_joints}")
        out.append([_cell_value(p, k, name, cell.strip()) for name, cell in zip(want, row)])
    if not out:
        raise CalibrationError(f"{p}: no configurations")
    q = np.array(out)
    if joint_unit == "deg":
        mask = _rotational_mask(n_joints, rotational)
        q[:, mask] = np.radians(q[:, mask])
    return q


def _rotational_mask(n_joints: int, rotational: tuple[bool, ...] | None) -> NDArray[np.bool_]:
    return np.ones(n_joints, bool) if rotational is None else np.array(rotational, bool)


def save_configurations(
    motor: np.ndarray,
    path: str | Path,
    comment: str = "",
    joints: tuple[str, ...] | None = None,
    instruments: list[str] | None = None,
    joint_unit: str = "rad",
    rotational: tuple[bool, ...] | None = None,
) -> None:
    """Write readings ``motor`` (rad, mm; shape (N, n)) as a CSV with header ``q1,...,qn``,
    or the joints' names ``joints`` where given, and with ``instruments`` an ``instrument``
    column (the one each row touches). The rotational joints (``rotational``; all where
    None) are written in ``joint_unit``, which a comment line declares
    (:data:`JOINT_UNIT_COMMENT`) for :func:`load_configurations` to check."""
    if joint_unit not in ("rad", "deg"):
        raise CalibrationError(f"joint_unit: expected 'rad' or 'deg', got {joint_unit!r}")
    motor = np.array(motor, dtype=float)
    if joint_unit == "deg":
        mask = _rotational_mask(motor.shape[1], rotational)
        motor[:, mask] = np.degrees(motor[:, mask])
    buf = io.StringIO()
    for line in comment.splitlines():
        buf.write(f"# {line}\n")
    buf.write(joint_unit_comment(joint_unit))
    w = csv.writer(buf, lineterminator="\n")
    head = list(joints) if joints else [f"q{i + 1}" for i in range(motor.shape[1])]
    w.writerow(head + (["instrument"] if instruments is not None else []))
    for k, row in enumerate(motor):
        w.writerow([repr(float(v)) for v in row] + ([instruments[k]] if instruments is not None else []))
    write_text_atomic(path, buf.getvalue())
