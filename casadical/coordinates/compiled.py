"""CasADi functions as C (the explicit method's per-pose functions, the calibration
kernels), compiled once per machine and loaded back; a cache on disk keyed by everything
that decides the library."""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from functools import lru_cache
from pathlib import Path

import casadi as ca


def compiler_available() -> bool:
    """A C compiler is on the path (and compiling is not turned off)."""
    return os.environ.get("CASADICAL_NO_COMPILE") is None and _on_path(os.environ.get("CC", "gcc"))


@lru_cache(maxsize=4)
def _on_path(cc: str) -> bool:
    return shutil.which(cc) is not None


def _cache_dir() -> Path:
    root = os.environ.get("CASADICAL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "casadical")
    return _usable_cache(root)


@lru_cache(maxsize=4)
def _usable_cache(root: str) -> Path:
    """The cache folder ``root``, made if need be; where it cannot be (a file of that name,
    a folder no one may write), one warning and a folder of this process's own, so that
    nothing fails for want of a cache."""
    d = Path(root)
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not os.access(d, os.W_OK):
            raise PermissionError(f"{d} is not writable")
        st = d.stat()
        if st.st_uid != os.getuid():
            # a library loaded from here runs as this user: no one else may put it there
            raise PermissionError(f"{d} belongs to user {st.st_uid}")
        if st.st_mode & 0o022:
            d.chmod(st.st_mode & 0o755)  # others may not write here (each library is checked too)
        return d
    except OSError as e:
        own = Path(tempfile.mkdtemp(prefix="casadical-cache-"))
        LOG.warning("compiled kernels: the cache %s is not usable (%s); this run compiles into %s", d, e, own)
        return own


_FLAGS = ("-O1", "-fPIC", "-shared")
"""Compiler flags: -O1 halves the Hessian's time against -O0 at a few seconds' compile."""

LOG = logging.getLogger("casadical")


@lru_cache(maxsize=4)
def _compiler_identity(cc: str) -> bytes:
    """What the cache key needs to know of the compiler: its own version text."""
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, check=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        out = b"unknown"
    return out + " ".join(_FLAGS).encode() + f"{sys.platform} {platform.machine()}".encode()


def _build(source: Path, lib: Path, cc: str) -> None:
    """Compile ``source`` into ``lib`` through a uniquely named temporary file and an atomic
    rename, so that concurrent builders (threads, processes, hosts sharing a cache) never
    load a half-written library."""
    fd, part = tempfile.mkstemp(prefix=f".{lib.stem}.", suffix=".part", dir=lib.parent)
    os.close(fd)
    try:
        subprocess.run([cc, *_FLAGS, str(source), "-o", part, "-lm"], check=True, capture_output=True)
        os.chmod(part, 0o700)  # this user's alone, whatever the umask: the only kind loaded
        os.replace(part, lib)
    finally:
        Path(part).unlink(missing_ok=True)


def _build_logged(source: Path, lib: Path, cc: str, what: str) -> None:
    t0 = time.perf_counter()
    LOG.info("compiling %s for this robot structure (once per machine, a few seconds)", what)
    _build(source, lib, cc)
    LOG.info("compiled in %.1f s into %s", time.perf_counter() - t0, lib)


def _generated(functions: list[ca.Function], tmp: str, adjoint: bool) -> Path:
    """The C source of the functions, in ``tmp``."""
    cg = ca.CodeGenerator("casadical_pose.c", {"with_header": False})
    for fn in functions:
        cg.add(fn)
    if adjoint:
        # the cost's reverse derivative, which IPOPT's interface builds the Lagrangian's
        # gradient from (CasADi finds it in the library by its name, adj1_<name>)
        cg.add(functions[0].reverse(1))
    cg.generate(tmp + os.sep)
    return Path(tmp, "casadical_pose.c")


def _library(identity: bytes) -> Path:
    """The cached library of functions of this identity, built by this compiler."""
    key = identity + ca.__version__.encode() + _compiler_identity(os.environ.get("CC", "gcc"))
    return _cache_dir() / f"pose_{hashlib.sha256(key).hexdigest()[:20]}.so"


def _source_and_library(
    functions: list[ca.Function], tmp: str, identity: bytes | None, adjoint: bool
) -> tuple[Path, Path]:
    """The C source (in ``tmp``) and the library; keyed on the source unless an identity
    as good (what generates the source) is given, which spares generating it to look."""
    source = _generated(functions, tmp, adjoint)
    return source, _library(source.read_bytes() if identity is None else identity)


def _own(lib: Path) -> bool:
    """A library this user wrote and no one else may change: the only kind loaded."""
    try:
        st = lib.stat()
    except OSError:
        return False
    return st.st_uid == os.getuid() and not st.st_mode & 0o022


def _load(functions: list[ca.Function], lib: Path) -> list[ca.Function]:
    if not _own(lib):
        raise RuntimeError(f"{lib} is not this user's own library")
    return [ca.external(fn.name(), str(lib)) for fn in functions]  # adj1_* is found by name


def compiled(
    functions: list[ca.Function],
    *,
    identity: bytes | None = None,
    adjoint: bool = True,
    what: str = "the explicit solver",
) -> list[ca.Function]:
    """The functions as C, compiled once into a shared library and loaded back.

    The library is cached on disk (``CASADICAL_CACHE`` or ``~/.cache/casadical``) under a
    hash of its C source (or of ``identity``, what generates it), the CasADi version, the
    compiler's version, the flags and the platform, so a structure is compiled once per
    machine, not per process. A library that does not load is rebuilt once; if it still
    does not, the caller falls back to pure CasADi. ``adjoint`` adds the first function's
    reverse derivative (IPOPT's gradient); ``what`` names the functions in the log.
    """
    cc = os.environ.get("CC", "gcc")
    with tempfile.TemporaryDirectory() as tmp:
        source, lib = _source_and_library(functions, tmp, identity, adjoint)
        if not lib.exists():
            _build_logged(source, lib, cc, what)
        try:
            return _load(functions, lib)
        except RuntimeError:  # a corrupt or foreign library: build it again, once
            lib.unlink(missing_ok=True)
            _build_logged(source, lib, cc, what)
        try:
            return _load(functions, lib)
        except RuntimeError as err:
            raise OSError(f"the compiled library {lib} does not load: {err}") from None


def cached(names: list[str], identity: bytes) -> list[ca.Function] | None:
    """The functions of these names from their library if it is in the cache (nothing is
    generated to look), else None."""
    lib = _library(identity)
    if not lib.exists() or not _own(lib):
        return None
    try:
        return [ca.external(name, str(lib)) for name in names]
    except RuntimeError:
        return None


STALE_BUILD_S = 600.0
"""A background build whose lock is older than this (s) is taken to have died, whatever
its pid says (a pid can be reused)."""


def _build_alive(lock: Path) -> bool:
    """Whether the build that holds ``lock`` still runs: its pid (written by the builder)
    is a live process, and the lock is younger than :data:`STALE_BUILD_S`; a lock without a
    pid yet counts for a few seconds (the builder is starting)."""
    try:
        age = time.time() - lock.stat().st_mtime
        text = lock.read_text().strip()
    except OSError:
        return False
    if age >= STALE_BUILD_S:
        return False
    if not text:
        return age < 5.0
    try:
        os.kill(int(text), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def compiled_or_building(
    functions: list[ca.Function],
    *,
    identity: bytes | None = None,
    adjoint: bool = True,
    what: str = "the explicit solver",
) -> tuple[list[ca.Function] | None, Path]:
    """The compiled functions if their library is in the cache; otherwise ``None`` and a
    compiler started in the background, detached from this process, so that nobody waits
    for it: the caller solves with pure CasADi meanwhile and builds its solver
    again once the library exists. The library's path is returned either way.

    The background build writes through a temporary file and an atomic rename, and a lock
    file keeps concurrent callers (a study's workers) from starting a second compiler.
    Without a POSIX shell the build runs in the foreground, as :func:`compiled` (whose
    keywords these are).
    """
    cc = os.environ.get("CC", "gcc")
    with tempfile.TemporaryDirectory() as tmp:
        source, lib = _source_and_library(functions, tmp, identity, adjoint)
        if lib.exists():
            try:
                return _load(functions, lib), lib
            except RuntimeError:  # a corrupt or foreign library: build it again
                lib.unlink(missing_ok=True)
        sh = shutil.which("sh")
        if sh is None:
            return compiled(functions, identity=identity, adjoint=adjoint, what=what), lib
        lock = lib.with_name(f".{lib.stem}.building")
        if lock.exists() and _build_alive(lock):
            return None, lib  # another process is building it
        lock.unlink(missing_ok=True)
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return None, lib
        os.close(fd)
        src = lib.with_name(f".{lib.stem}.c")
        shutil.copyfile(source, src)
    part = lib.with_name(f".{lib.stem}.{os.getpid()}.part")
    # the builder writes its pid into the lock: a build that died (killed, the machine
    # restarted) is seen at once, not after STALE_BUILD_S
    inner = f'echo $$ > "$4"; "$0" {" ".join(_FLAGS)} "$1" -o "$2" -lm && mv -f "$2" "$3"; rm -f "$1" "$2" "$4"'
    script = f"{shlex.quote(sh)} -c {shlex.quote(inner)} " + " ".join(
        shlex.quote(x) for x in (cc, str(src), str(part), str(lib), str(lock))
    )
    LOG.info(
        "compiling %s for this robot structure in the background (once per machine, a few seconds); "
        "pure CasADi or numpy until it is ready, into %s",
        what,
        lib,
    )
    # the shell starts the build in a subshell and returns at once: the build outlives this
    # process (and its Ctrl-C, in a session of its own), and no child is left to wait for
    subprocess.run(
        [sh, "-c", f"{script} &"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        check=False,
    )
    return None, lib
