"""Writing files safely: to a temporary file beside the target, then renamed into place,
so that a reader (or a crash) never sees a half-written file and a failing command never
touches an existing one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from casadical.errors import CalibrationError


def check_writable(path: str | Path) -> Path:
    """Raise :class:`CalibrationError` naming ``path`` when it cannot be written (checked
    before any work starts, so that a long computation does not end in a write error)."""
    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise CalibrationError(f"{p}: is a folder, expected a file name")
    if not folder.is_dir():
        raise CalibrationError(f"{p}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise CalibrationError(f"{p}: not writable")
    return p


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    p = check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent if str(p.parent) else ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
