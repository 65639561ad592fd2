"""Run a study: trials in parallel (local processes or a Dask cluster), rows written as they
finish, resumable after an interruption."""

from __future__ import annotations

import math
import os
import signal
import sys
import time
import warnings
from collections.abc import Callable
from functools import partial
from multiprocessing import get_context
from pathlib import Path

from casadical.errors import CalibrationError
from casadical.study.config import StudyConfig
from casadical.study.folder import ROWS_FILE, check_rerun, format_row, locked, prepare_output, write_rows
from casadical.study.trial import Row, run_trial, run_trials


class Progress:
    """A one-line progress bar on a stream: trials done, rate, time left."""

    def __init__(
        self, total: int, done: int, label: str, stream=sys.stderr, every: float = 0.25, unit: str = "trials"
    ) -> None:
        self.total, self.done, self.start_done, self.unit = total, done, done, unit
        self.label, self.stream, self.every = label, stream, every
        self.t0 = self.last = time.perf_counter()
        self._base = done

    def restart_clock(self) -> None:
        """Measure the rate from now on (after a first trial that compiled solvers)."""
        self.t0 = time.perf_counter()
        self._base = self.done

    def update(self, n: int) -> None:
        self.done += n
        now = time.perf_counter()
        if now - self.last >= self.every or self.done >= self.total:
            self.last = now
            rate = (self.done - self._base) / max(now - self.t0, 1e-9)
            left = (self.total - self.done) / rate if rate > 0 else math.inf
            eta = f"{int(left // 60):02d}:{int(left % 60):02d}" if math.isfinite(left) else "--:--"
            width = 30
            fill = int(width * self.done / max(self.total, 1))
            self.stream.write(
                f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} {self.unit} "
                f"{rate:6.1f}/s  left {eta}"
            )
            self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def _chunks(trials: list[int], size: int) -> list[list[int]]:
    return [trials[i : i + size] for i in range(0, len(trials), size)]


def run_study(
    config: StudyConfig,
    output: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    progress: Callable[[int, int], Progress] | None = None,
    scheduler_timeout: float | None = None,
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
    scheduler_timeout : float, optional
        Seconds the scheduler may take to answer (default :data:`SCHEDULER_TIMEOUT_S`).
    """
    out = Path(output)
    with locked(out) as notes:
        for note in notes:
            warnings.warn(f"{out}: {note}", stacklevel=2)
        return _run_locked(config, out, workers, scheduler, resume, progress, scheduler_timeout or SCHEDULER_TIMEOUT_S)


def _run_locked(
    config: StudyConfig,
    out: Path,
    workers: int | None,
    scheduler: str | None,
    resume: bool,
    progress: Callable[[int, int], Progress] | None,
    timeout: float,
) -> list[Row]:
    client = _dask_client(scheduler, timeout) if scheduler else None
    rows = prepare_output(config, out, resume)
    if rows:  # a sample of what is there, run again: the first and the last recorded trial
        for t in sorted({rows[0].trial, rows[-1].trial}):
            check_rerun(out / ROWS_FILE, [r for r in rows if r.trial == t], run_trial(config, t))
    done = {r.trial for r in rows}
    todo = [t for t in range(config.trials) if t not in done]
    bar = progress(config.trials, config.trials - len(todo)) if progress else None
    rows_path = out / ROWS_FILE
    fingerprint = config.fingerprint()  # each row's check ties it to this study
    try:
        with rows_path.open("a", encoding="utf-8") as f:

            def record(new: list[Row]) -> None:
                f.write("".join(format_row(r, fingerprint) for r in new))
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
                if bar:
                    bar.restart_clock()
            n = workers if workers is not None else (os.cpu_count() or 1)
            if client is not None:
                _run_dask(config, todo, client, record)
            elif n <= 1 or len(todo) <= 1:
                for t in todo:
                    record(run_trial(config, t))
            else:
                _run_local(config, todo, n, record)
    finally:
        if bar:
            bar.close()
    rows = sorted(rows, key=Row.key)
    write_rows(rows_path, rows, fingerprint)
    return rows


SCHEDULER_TIMEOUT_S = 10.0
"""How long a Dask scheduler address may take to answer."""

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


def _dask_client(address: str, timeout: float):
    """A client of the scheduler at ``address``, before any work starts (a dead address
    is an error at once, not after the first trial)."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise CalibrationError("--scheduler needs Dask: pip install 'casadical[dask]'") from None
    try:
        return Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as e:
        raise CalibrationError(
            f"--scheduler {address}: no Dask scheduler answered within {timeout:g} s ({e}); "
            "a slow cluster may need --scheduler-timeout"
        ) from None


def _run_dask(config: StudyConfig, todo: list[int], client, record: Callable[[list[Row]], None]) -> None:
    from dask.distributed import as_completed

    with client:
        n = max(1, sum(client.nthreads().values()))
        size = max(1, min(10, len(todo) // (4 * n)))
        futures = client.map(run_trials, [config] * len(_chunks(todo, size)), _chunks(todo, size), pure=False)
        for fut in as_completed(futures):
            record(fut.result())
