"""Writing files safely: to a temporary file beside the target, then renamed into place,
so that a reader (or a crash) never sees a half-written file and a failing command never
touches an existing one."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from casadical.errors import CalibrationError


def _umask_mode() -> int:
    """The mode a new file gets under the process' umask (``0o666 & ~umask``): a temporary
    file is created 0600, and its mode would survive the rename."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def check_writable(path: str | Path) -> Path:
    """Raise :class:`CalibrationError` naming ``path`` when it cannot be written (checked
    before any work starts, so that a long computation does not end in a write error):
    also a special file (a FIFO, a device) or a symbolic link, which the atomic rename
    would replace by a regular file."""
    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    if p.is_symlink():
        raise CalibrationError(f"{p}: is a symbolic link; name the file itself")
    if p.exists() and not p.is_file() and not p.is_dir():
        raise CalibrationError(f"{p}: is a special file (a FIFO or a device), expected a regular file")
    if p.is_dir():
        raise CalibrationError(f"{p}: is a folder, expected a file name")
    if not folder.is_dir():
        raise CalibrationError(f"{p}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise CalibrationError(f"{p}: not writable")
    return p


def _temporary(p: Path, suffix: str) -> tuple[int, str]:
    """A temporary file beside ``p``, its name short enough for any file system that takes
    ``p``'s (a 255-byte name leaves no room for a prefix and a suffix)."""
    try:
        return tempfile.mkstemp(prefix=f".{p.name[:40]}.", suffix=suffix, dir=p.parent if str(p.parent) else ".")
    except OSError as e:
        raise CalibrationError(f"{p}: cannot write beside it: {e.strerror or e}") from None


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically: a file that cannot be written (a full
    disk, a file size limit) is a :class:`CalibrationError` naming it, and ``path`` keeps
    what it held."""
    p = check_writable(path)
    fd, tmp = _temporary(p, ".part")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, p)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise CalibrationError(f"{p}: cannot write: {e.strerror or e} (the file keeps what it held)") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _remove_stale(p, ".part")


STALE_S = 3600.0
"""A temporary of a file's earlier write older than this (s) is a killed run's (SIGKILL,
a power cut): no write of one file lasts that long."""


def _remove_stale(p: Path, suffix: str) -> None:
    """Remove, naming them in a warning, the temporaries an earlier write of ``p`` left
    when it was killed (SIGKILL leaves no chance to clean up)."""
    import glob
    import time
    import warnings

    now = time.time()
    stale = []
    for f in p.parent.glob(f".{glob.escape(p.name[:40])}.*{suffix}"):
        try:
            if now - f.stat().st_mtime > STALE_S:
                f.unlink()
                stale.append(f.name)
        except OSError:
            continue
    if stale:
        warnings.warn(
            f"{p}: removed {len(stale)} temporary file(s) a killed earlier write left beside it: "
            + ", ".join(stale[:3]),
            stacklevel=3,
        )


def read_text(path: str | Path) -> str:
    """The text of a UTF-8 file (a byte-order mark is accepted and dropped); any reading or
    decoding problem is a :class:`CalibrationError` naming the file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except IsADirectoryError:
        raise CalibrationError(f"{p}: is a folder, expected a file") from None
    except OSError as e:
        raise CalibrationError(f"{p}: cannot read: {e.strerror or e}") from None
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        bom = " (it looks like UTF-16)" if raw[:2] in (b"\xff\xfe", b"\xfe\xff") else ""
        raise CalibrationError(
            f"{p}: not UTF-8 text{bom}: byte 0x{raw[e.start]:02x} at offset {e.start}; save it as UTF-8"
        ) from None


@contextmanager
def atomic_target(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to (for writers that take a file name,
    such as matplotlib's ``savefig``); renamed onto ``path`` when the block succeeds."""
    p = check_writable(path)
    fd, tmp = _temporary(p, p.suffix[:16])
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, p)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise CalibrationError(f"{p}: cannot write: {e.strerror or e} (the file keeps what it held)") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
