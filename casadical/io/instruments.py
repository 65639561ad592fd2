"""Instruments files: the planes, spheres and points contact rows name, as TOML.

::

    [[instrument]]
    name = "table"          # what the rows' instrument column says
    kind = "plane"          # plane, sphere or point
    noise_mm = 0.01         # the probe's standard deviation along the residual
    # normal = [0, 0, 1]    # a known plane: its normal and offset (n . p = offset),
    # offset = 831.0        #   in the measurements' frame (the robot's base frame unless
    #                       #   the model states a [base]); unknown when left out

    [[instrument]]
    name = "datum sphere"
    kind = "sphere"
    radius = 12.7           # known radius (the probe tip's radius taken off): a length
    noise_mm = 0.005
    # centre = [400, 0, 300]   # known centre too

    [[instrument]]
    name = "cone"
    kind = "point"          # a fixed point touched in several orientations (a pivot)

    [[instrument]]
    name = "scale bar"
    kind = "length"         # a bar's two nests touched in turn: its rows pair up in file order
    length_mm = 500.0       # its calibrated length; without it, each pair's first row states
    noise_mm = 0.005        #   the distance measured between the two poses (distance column)

    [[instrument]]
    name = "wire sensor"
    kind = "distance"       # each row's distance from a fixed pivot (a wire-draw sensor, a
    noise_mm = 0.02         #   laser distance meter), its distance column; the pivot unknown
    # centre = [x, y, z]    #   or given

    [[instrument]]
    name = "wrist camera"
    kind = "camera"         # rows: a board point's pixel in one image (point, u, v columns)
    mount = "hand"          # hand: on the flange (the model's tool is the camera's optical
                            #   frame); fixed: the board on the flange (the tool is the board)
    noise_px = 0.3          # the corner detector's standard deviation per coordinate
    intrinsics = "camera.yaml"   # OpenCV's (YAML or JSON) or ROS's camera_info, relative to
                                 #   this file; or matrix = [fx, fy, cx, cy],
                                 #   distortion = [k1, k2, p1, p2, k3], image_size = [w, h]
    board = { columns = 9, rows = 6, square_mm = 25.0 }   # inner corners, OpenCV's order;
                                 #   or points = [[x, y, z], ...] (mm, the board's frame)
    # fit_intrinsics = true      # refine the matrix and distortion with the arm (from these)
    # max_view_angle_deg = 60    # designed and simulated images: the board's normal at most
                                 #   this far from the line of sight (default 60)
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import numpy as np

from casadical.data.camera import MOUNTS, Camera, chessboard
from casadical.data.instruments import KINDS, Instrument
from casadical.errors import CalibrationError
from casadical.io.files import read_text

_KEYS = {"name", "kind", "noise_mm", "normal", "offset", "centre", "radius", "length_mm"}
_CAMERA_KEYS = {"name", "kind", "mount", "noise_px", "intrinsics", "matrix", "distortion", "image_size"} | {
    "board",
    "points",
    "fit_intrinsics",
    "max_view_angle_deg",
}


def _numbers(p: Path, where: str, value: object, count: int) -> tuple[float, ...]:
    if (
        not isinstance(value, list)
        or len(value) != count
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
    ):
        raise CalibrationError(f"{p}: {where}: expected {count} numbers")
    return tuple(float(x) for x in value)


def _number(p: Path, where: str, value: object) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise CalibrationError(f"{p}: {where}: expected a number")
    return float(value)


def load_instruments(path: str | Path) -> tuple[Instrument, ...]:
    """The instruments of a TOML file (module docstring), each checked; a bad entry is one
    line's error naming the file and the key."""
    p = Path(path)
    try:
        doc = tomllib.loads(read_text(p))
    except tomllib.TOMLDecodeError as e:
        raise CalibrationError(f"{p}: not TOML: {e}") from None
    entries = doc.get("instrument")
    extra = set(doc) - {"instrument"}
    if extra:
        raise CalibrationError(f"{p}: unknown table {sorted(extra)[0]!r}; expected [[instrument]] entries")
    if not isinstance(entries, list) or not entries:
        raise CalibrationError(f"{p}: no [[instrument]] entry")
    out: list[Instrument] = []
    for k, e in enumerate(entries, start=1):
        where = f"instrument {k}"
        if not isinstance(e, dict):
            raise CalibrationError(f"{p}: {where}: expected a table")
        unknown = set(e) - (_CAMERA_KEYS if e.get("kind") == "camera" else _KEYS)
        if unknown:
            raise CalibrationError(
                f"{p}: {where}: unknown key {sorted(unknown)[0]!r} (expected "
                f"{', '.join(sorted(_CAMERA_KEYS if e.get('kind') == 'camera' else _KEYS))})"
            )
        if e.get("kind") == "camera":
            out.append(_camera(p, k, e))
            continue
        name, kind = e.get("name"), e.get("kind")
        if not isinstance(name, str) or not name.strip():
            raise CalibrationError(f"{p}: {where}: name: expected a non-empty string")
        where = f"instrument {name!r}"
        if kind not in KINDS:
            raise CalibrationError(f"{p}: {where}: kind {kind!r}; expected one of {', '.join(KINDS)}")
        geometry = None
        if kind == "plane" and ("normal" in e or "offset" in e):
            if not ("normal" in e and "offset" in e):
                raise CalibrationError(f"{p}: {where}: a known plane needs both normal and offset")
            geometry = _numbers(p, f"{where}.normal", e["normal"], 3) + (_number(p, f"{where}.offset", e["offset"]),)
        elif kind in ("sphere", "point", "distance") and "centre" in e:
            geometry = _numbers(p, f"{where}.centre", e["centre"], 3)
            if kind == "sphere":
                if "radius" not in e:
                    raise CalibrationError(f"{p}: {where}: a known centre needs the radius too")
                geometry += (_number(p, f"{where}.radius", e["radius"]),)
        bad = [
            key for key in ("normal", "offset", "centre", "radius", "length_mm") if key in e and not _allowed(kind, key)
        ]
        if bad:
            raise CalibrationError(f"{p}: {where}: a {kind} has no {bad[0]}")
        radius = _number(p, f"{where}.radius", e["radius"]) if kind == "sphere" and "radius" in e else None
        if kind == "length" and "length_mm" in e:
            radius = _number(p, f"{where}.length_mm", e["length_mm"])
        noise = _number(p, f"{where}.noise_mm", e.get("noise_mm", 0.01))
        try:
            out.append(Instrument(name.strip(), kind, noise, geometry, None if geometry is not None else radius))
        except CalibrationError as err:
            raise CalibrationError(f"{p}: {err}") from None
    names = [i.name for i in out]
    twice = next((nm for nm in names if names.count(nm) > 1), None)
    if twice:
        raise CalibrationError(f"{p}: instrument {twice!r} is named twice")
    return tuple(out)


def _allowed(kind: str, key: str) -> bool:
    allowed = {
        "plane": {"normal", "offset"},
        "sphere": {"centre", "radius"},
        "point": {"centre"},
        "length": {"length_mm"},
        "distance": {"centre"},
    }
    return key in allowed[kind]


def _camera(p: Path, k: int, e: dict) -> Instrument:
    """A camera entry: its mount, noise, intrinsics (inline or a file) and board."""
    name = e.get("name")
    if not isinstance(name, str) or not name.strip():
        raise CalibrationError(f"{p}: instrument {k}: name: expected a non-empty string")
    where = f"instrument {name.strip()!r}"
    mount = e.get("mount")
    if mount not in MOUNTS:
        raise CalibrationError(f"{p}: {where}.mount: {mount!r}; expected hand (on the flange) or fixed")
    if "intrinsics" in e:
        if any(key in e for key in ("matrix", "distortion", "image_size")):
            raise CalibrationError(
                f"{p}: {where}: give the intrinsics file or matrix, distortion and image_size, not both"
            )
        if not isinstance(e["intrinsics"], str):
            raise CalibrationError(f"{p}: {where}.intrinsics: expected a file name")
        try:
            matrix, distortion, size = load_intrinsics(p.parent / e["intrinsics"])
        except CalibrationError as err:
            raise CalibrationError(f"{p}: {where}.intrinsics: {err}") from None
    else:
        missing = [key for key in ("matrix", "image_size") if key not in e]
        if missing:
            raise CalibrationError(f"{p}: {where}: {missing[0]} missing (or give an intrinsics file)")
        matrix = _numbers(p, f"{where}.matrix", e["matrix"], 4)
        d = e.get("distortion", [])
        distortion = _numbers(p, f"{where}.distortion", d, len(d) if isinstance(d, list) and len(d) <= 5 else 5)
        size = _numbers(p, f"{where}.image_size", e["image_size"], 2)
    if ("board" in e) == ("points" in e):
        raise CalibrationError(f"{p}: {where}: give its board (columns, rows, square_mm) or its points")
    if "board" in e:
        b = e["board"]
        if not isinstance(b, dict) or set(b) != {"columns", "rows", "square_mm"}:
            raise CalibrationError(f"{p}: {where}.board: expected columns, rows and square_mm")
        if not all(isinstance(b[x], int) and not isinstance(b[x], bool) for x in ("columns", "rows")):
            raise CalibrationError(f"{p}: {where}.board: columns and rows are whole numbers")
        board = chessboard(b["columns"], b["rows"], _number(p, f"{where}.board.square_mm", b["square_mm"]))
    else:
        pts = e["points"]
        if not isinstance(pts, list) or not pts:
            raise CalibrationError(f"{p}: {where}.points: expected a list of [x, y, z] (mm)")
        board = np.array([_numbers(p, f"{where}.points[{i}]", x, 3) for i, x in enumerate(pts)])
    noise = _number(p, f"{where}.noise_px", e.get("noise_px", 0.5))
    if size != tuple(int(x) for x in size):
        raise CalibrationError(f"{p}: {where}.image_size: expected whole pixels")
    try:
        fit = e.get("fit_intrinsics", False)
        if not isinstance(fit, bool):
            raise CalibrationError(f"{p}: {where}.fit_intrinsics: expected true or false")
        view = _number(p, f"{where}.max_view_angle_deg", e.get("max_view_angle_deg", 60.0))
        cam = Camera(mount, matrix, distortion, (int(size[0]), int(size[1])), board, fit, view)
        return Instrument(name.strip(), "camera", noise, camera=cam)
    except CalibrationError as err:
        raise CalibrationError(f"{p}: {where}: {err}") from None


_MATRIX = r"[\"']?\b{key}\b[\"']?\s*:\s*(?:!!opencv-matrix)?\s*\{{?[^\[]*?\bdata\b[\"']?\s*:\s*\[([^\]]*)\]"
"""A matrix node's data list, in OpenCV's YAML or JSON or ROS's YAML."""


def load_intrinsics(path: Path) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, float]]:
    """A camera's ``(fx, fy, cx, cy)``, distortion and image size from the file OpenCV's
    ``FileStorage`` writes (YAML with ``!!opencv-matrix`` nodes, or JSON) or ROS's
    ``camera_info`` YAML: the ``camera_matrix`` (or ``K``) and ``distortion_coefficients``
    (or ``D``) nodes' ``data`` and ``image_width``, ``image_height``."""
    text = read_text(path)

    def matrix(keys: tuple[str, ...]) -> list[float] | None:
        for key in keys:
            m = re.search(_MATRIX.format(key=key), text, re.S)
            if m:
                try:
                    return [float(x) for x in m.group(1).replace("\n", " ").split(",") if x.strip()]
                except ValueError:
                    raise CalibrationError(f"{path}: {key}: its data are not numbers") from None
        return None

    def number(key: str) -> float:
        m = re.search(rf"[\"']?\b{key}\b[\"']?\s*:\s*([0-9.eE+-]+)", text)
        if not m:
            raise CalibrationError(f"{path}: {key} not found (OpenCV's or ROS's camera file)")
        return float(m.group(1))

    K = matrix(("camera_matrix", "cameraMatrix", "K"))
    if K is None or len(K) != 9:
        raise CalibrationError(f"{path}: no 3 x 3 camera_matrix (OpenCV's FileStorage or ROS's camera_info)")
    D = matrix(("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")) or []
    if len(D) > 5:
        if any(abs(x) > 0 for x in D[5:]):
            raise CalibrationError(f"{path}: distortion: {len(D)} coefficients; casadical models k1, k2, p1, p2, k3")
        D = D[:5]
    return (K[0], K[4], K[2], K[5]), tuple(D), (number("image_width"), number("image_height"))
