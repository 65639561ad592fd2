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
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from casadical.data.instruments import KINDS, Instrument
from casadical.errors import CalibrationError
from casadical.io.files import read_text

_KEYS = {"name", "kind", "noise_mm", "normal", "offset", "centre", "radius"}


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
        unknown = set(e) - _KEYS
        if unknown:
            raise CalibrationError(
                f"{p}: {where}: unknown key {sorted(unknown)[0]!r} (expected {', '.join(sorted(_KEYS))})"
            )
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
        elif kind in ("sphere", "point") and "centre" in e:
            geometry = _numbers(p, f"{where}.centre", e["centre"], 3)
            if kind == "sphere":
                if "radius" not in e:
                    raise CalibrationError(f"{p}: {where}: a known centre needs the radius too")
                geometry += (_number(p, f"{where}.radius", e["radius"]),)
        bad = [key for key in ("normal", "offset", "centre", "radius") if key in e and not _allowed(kind, key)]
        if bad:
            raise CalibrationError(f"{p}: {where}: a {kind} has no {bad[0]}")
        radius = _number(p, f"{where}.radius", e["radius"]) if kind == "sphere" and "radius" in e else None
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
    return {"plane": {"normal", "offset"}, "sphere": {"centre", "radius"}, "point": {"centre"}}[kind].__contains__(key)
