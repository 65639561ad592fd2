"""Run a study: trials in parallel (local processes or a Dask cluster), rows written as they
finish, resumable after an interruption."""

from __future__ import annotations

import io
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable
from functools import partial
from multiprocessing import get_context
from pathlib import Path

from casadical.errors import CalibrationError
from casadical.study.config import StudyConfig
from casadical.study.trial import ROW_FIELDS, Row, run_trial, run_trials

ROWS_FILE = "rows.csv"
STATE_FILE = "study.json"


def _format(row: Row) -> str:
    vals = [
        str(row.trial),
        row.model,
        row.method,
        repr(row.max_mm),
        repr(row.mean_mm),
        "1" if row.converged else "0",
        str(row.iterations),
        repr(row.cost),
        repr(row.time_s),
        row.verdict,
    ]
    return ",".join(vals) + "\n"


def _parse(line: str) -> Row | None:
    parts = line.rstrip("\n").split(",")
    if not line.endswith("\n") or len(parts) != len(ROW_FIELDS):
        return None  # a line cut short by a kill
    try:
        return Row(
            int(parts[0]),
            parts[1],
            parts[2],
            float(parts[3]),
            float(parts[4]),
            parts[5] == "1",
            int(parts[6]),
            float(parts[7]),
            float(parts[8]),
            parts[9],
        )
    except ValueError:
        return None


def rows_per_trial(config: StudyConfig) -> int:
    """Rows one trial writes: per actual model, the nominal model and every method."""
    return len(config.actual) * (1 + len(config.methods))


def read_rows(path: Path) -> list[Row]:
    """Every complete, well-formed row of a rows file (header skipped)."""
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    rows = []
    for line in io.StringIO(text).readlines()[1:]:
        r = _parse(line)
        if r is not None:
            rows.append(r)
    return rows


def _write_atomic(path: Path, rows: Iterable[Row]) -> None:
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", encoding="utf-8") as f:
        f.write(",".join(ROW_FIELDS) + "\n")
        for r in rows:
            f.write(_format(r))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Progress:
    """A one-line progress bar on a stream: trials done, rate, time left."""

    def __init__(self, total: int, done: int, label: str, stream=sys.stderr, every: float = 0.25) -> None:
        self.total, self.done, self.start_done = total, done, done
        self.label, self.stream, self.every = label, stream, every
        self.t0 = self.last = time.perf_counter()

    def update(self, n: int) -> None:
        self.done += n
        now = time.perf_counter()
        if now - self.last >= self.every or self.done >= self.total:
            self.last = now
            rate = (self.done - self.start_done) / max(now - self.t0, 1e-9)
            left = (self.total - self.done) / rate if rate > 0 else math.inf
            eta = f"{int(left // 60):02d}:{int(left % 60):02d}" if math.isfinite(left) else "--:--"
            width = 30
            fill = int(width * self.done / max(self.total, 1))
            self.stream.write(
                f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} trials "
                f"{rate:6.1f}/s  left {eta}"
            )
            self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def _chunks(trials: list[int], size: int) -> list[list[int]]:
    return [trials[i : i + size] for i in range(0, len(trials), size)]


def prepare_output(config: StudyConfig, output: Path, resume: bool) -> list[Row]:
    """Check the output folder against the study and return the complete rows already
    there (none for a new study). Incomplete trials are dropped so they run again."""
    output.mkdir(parents=True, exist_ok=True)
    state_path, rows_path = output / STATE_FILE, output / ROWS_FILE
    fingerprint = config.fingerprint()
    if rows_path.exists() and not resume:
        raise CalibrationError(
            f"{output}: holds results of a study already; pass --resume to continue it, or choose another --output"
        )
    if resume and state_path.exists():
        state = json.loads(state_path.read_text(encoding="utf-8"))
        if state.get("fingerprint") != fingerprint:
            raise CalibrationError(
                f"{output}: was written by a different study (models, methods or protocol "
                "changed); choose another --output"
            )
    state_path.write_text(
        json.dumps({"name": config.name, "source": config.source, "fingerprint": fingerprint}, indent=2),
        encoding="utf-8",
    )
    rows = read_rows(rows_path)
    per = rows_per_trial(config)
    by_trial: dict[int, list[Row]] = {}
    for r in rows:
        by_trial.setdefault(r.trial, []).append(r)
    complete = [r for t, rs in by_trial.items() if len({x.key() for x in rs}) == per for r in rs]
    seen: set[tuple[int, str, str]] = set()
    unique = []
    for r in complete:
        if r.key() not in seen:
            seen.add(r.key())
            unique.append(r)
    _write_atomic(rows_path, unique)
    return unique


def run_study(
    config: StudyConfig,
    output: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    progress: Callable[[int, int], Progress] | None = None,
) -> list[Row]:
    """Run (or finish) a study and return all its rows, sorted by trial, model, method.

    Parameters
    ----------
    workers : int, optional
        Local processes (default: all cores); 1 runs in this process.
    scheduler : str, optional
        Address of a running Dask distributed scheduler to send the trials to.
    resume : bool
        Continue the study in ``output``, running only the trials it is missing.
    progress : callable, optional
        ``progress(total, done) -> Progress`` for a progress display.
    """
    out = Path(output)
    rows = prepare_output(config, out, resume)
    done = {r.trial for r in rows}
    todo = [t for t in range(config.trials) if t not in done]
    bar = progress(config.trials, config.trials - len(todo)) if progress else None
    rows_path = out / ROWS_FILE
    try:
        with rows_path.open("a", encoding="utf-8") as f:

            def record(new: list[Row]) -> None:
                f.write("".join(_format(r) for r in new))
                f.flush()
                os.fsync(f.fileno())
                rows.extend(new)
                if bar:
                    bar.update(len({r.trial for r in new}))

            if todo:
                # the first trial runs here: it checks the study (clear errors) and builds the
                # compiled solvers that the workers then load from the disk cache
                record(run_trial(config, todo[0]))
                todo = todo[1:]
            n = workers if workers is not None else (os.cpu_count() or 1)
            if scheduler:
                _run_dask(config, todo, scheduler, record)
            elif n <= 1 or len(todo) <= 1:
                for t in todo:
                    record(run_trial(config, t))
            else:
                _run_local(config, todo, n, record)
    finally:
        if bar:
            bar.close()
    rows = sorted(rows, key=Row.key)
    _write_atomic(rows_path, rows)
    return rows


_SINGLE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _run_local(config: StudyConfig, todo: list[int], n: int, record: Callable[[list[Row]], None]) -> None:
    # one BLAS thread per worker: the matrices are small, and BLAS threads of several
    # processes spinning on the same cores slow every worker down several times
    saved = {k: os.environ.get(k) for k in _SINGLE_THREAD}
    os.environ.update({k: "1" for k in _SINGLE_THREAD})
    try:
        _run_pool(config, todo, n, record)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _ignore_interrupts() -> None:
    # Ctrl-C reaches every process of the terminal; only the parent acts on it
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_pool(config: StudyConfig, todo: list[int], n: int, record: Callable[[list[Row]], None]) -> None:
    size = max(1, min(10, len(todo) // (4 * n)))
    pool = get_context("spawn").Pool(processes=n, initializer=_ignore_interrupts)
    try:
        for rows in pool.imap_unordered(partial(run_trials, config), _chunks(todo, size)):
            record(rows)
    except BaseException:
        # Ctrl-C or a failed trial: stop the workers now; the trials they had not finished
        # are not on disk and run again on --resume
        pool.terminate()
        raise
    else:
        pool.close()
    finally:
        pool.join()


def _run_dask(config: StudyConfig, todo: list[int], address: str, record: Callable[[list[Row]], None]) -> None:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise CalibrationError("--scheduler needs Dask: pip install 'casadical[dask]'") from None
    with Client(address) as client:
        n = max(1, sum(client.nthreads().values()))
        size = max(1, min(10, len(todo) // (4 * n)))
        futures = client.map(run_trials, [config] * len(_chunks(todo, size)), _chunks(todo, size), pure=False)
        for fut in as_completed(futures):
            record(fut.result())
