"""Processes, threads and interrupts: Ctrl-C stops promptly and leaves outputs as they were, a
study folder resumes only its own rows and has one writer, threads calibrate at once, the
compiled-solver cache builds in the background and survives corruption, BLAS on one thread."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from casadical import CalibrationError, NoiseModel, save_measurements
from casadical.calibration import calibrate
from casadical.study import load_study, run_study
from casadical.study.folder import LOCK_FILE, ROWS_FILE, read_rows
from casadical.unknowns import Unknowns
from tests.conftest import PROBLEMS, load_problem, measured, one_line_error, run_cli

NOMINAL = PROBLEMS / "robot6_nominal.toml"


def test_a_dead_scheduler_is_a_one_line_error(tmp_path) -> None:
    pytest.importorskip("dask.distributed")
    with socket.socket() as s:  # a port on this machine that nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    study = tmp_path / "s.toml"
    study.write_text(_mini_study(2))
    t0 = time.perf_counter()
    address = f"tcp://127.0.0.1:{port}"
    r = run_cli("study", study, "--output", tmp_path / "out", "--scheduler", address, "--scheduler-timeout", "1")
    one_line_error(r, "no Dask scheduler answered within 1 s")
    assert time.perf_counter() - t0 < 60


def _default_sigint() -> None:
    # a terminal's Ctrl-C reaches a command with SIGINT at its default; a test run started
    # in the background (where the shell ignores SIGINT) must not pass that on
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_inside_ipopt_exits_130_and_leaves_the_output(tmp_path) -> None:
    act = load_problem("robot6_strict")
    save_measurements(measured(act, 20_000, seed=1, noise=NoiseModel()), tmp_path / "big.csv")
    out = tmp_path / "c.toml"
    out.write_text("# before\n")
    cmd = [sys.executable, "-m", "casadical.cli", "calibrate", str(NOMINAL), str(tmp_path / "big.csv")]
    proc = subprocess.Popen(
        [*cmd, "--method", "explicit", "--output", str(out)],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
    )
    # wait until IPOPT iterates: the explicit method says so for large problems (the front
    # end's "solving" comes before the solver's build, a C++ call that a signal waits out:
    # measured 2.3 s on a loaded machine, 0.16 s once IPOPT runs)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    t0 = time.perf_counter()
    while not any("IPOPT iterating on 20000 poses" in ln for ln in lines):
        assert proc.poll() is None and time.perf_counter() - t0 < 120, lines
        time.sleep(0.02)
    time.sleep(0.3)  # into IPOPT's iterations
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    reader.join(timeout=10)
    err = "".join(lines)
    assert proc.returncode == 130, err
    assert time.perf_counter() - t0 < 2.0
    assert out.read_text() == "# before\n" and "interrupted" in err


def _mini_study(trials: int) -> str:
    return f"""
name = "mini"
nominal = "{NOMINAL}"
methods = ["free", "explicit"]
calibration_poses = 30
verification_poses = 20
trials = {trials}
seed = 5
[actual]
strict = "{PROBLEMS / "robot6_strict.toml"}"
"""


def test_ctrl_c_in_a_one_worker_study_records_no_bogus_row(tmp_path) -> None:
    study = tmp_path / "s.toml"
    # far more trials than run before the signal: a test process starved on a busy
    # machine must not see the study finish first (400 trials took 13 s once)
    study.write_text(_mini_study(5000))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "casadical.cli", "study", str(study), "--workers", "1", "--no-prediction"]
    proc = subprocess.Popen(
        [*cmd, "--output", str(out)],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
    )
    deadline = time.time() + 120
    while time.time() < deadline and len(read_rows(out / ROWS_FILE)) < 3 * 5:
        time.sleep(0.2)
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise AssertionError("the study went on for 60 s after Ctrl-C") from None
    assert proc.returncode == 130 and "--resume" in err, err
    assert time.perf_counter() - t0 < 2.0
    partial = read_rows(out / ROWS_FILE)
    assert partial and all(r.verdict == "ok" for r in partial if r.method != "nominal")
    assert not (out / LOCK_FILE).exists()
    n = max(r.trial for r in partial) + 3  # the interrupted trials and a few it never began
    resumed = run_study(load_study(study).with_trials(n), out, workers=1, resume=True)
    fresh = run_study(load_study(study).with_trials(n), tmp_path / "fresh", workers=1)
    key = [(r.trial, r.model, r.method, r.max_mm, r.cost, r.verdict) for r in fresh]
    assert [(r.trial, r.model, r.method, r.max_mm, r.cost, r.verdict) for r in resumed] == key


def test_resume_refuses_what_is_not_this_studys(tmp_path) -> None:
    study = tmp_path / "s.toml"
    study.write_text(_mini_study(3))
    cfg = load_study(study)
    out = tmp_path / "out"
    run_study(cfg, out, workers=1)
    rows = out / ROWS_FILE
    good = rows.read_text()
    # a row of another model, its check made for this study (a hand-written one fails the check)
    from casadical.study.folder import format_row
    from casadical.study.trial import Row

    rows.write_text(good + format_row(Row(0, "relax", "free", 1.0, 0.5, True, 5, 100.0, 0.01), cfg.fingerprint()))
    with pytest.raises(CalibrationError, match="models or methods this study does not have"):
        run_study(cfg, out, workers=1, resume=True)
    rows.write_text(good + "0,relax,free,1.0,0.5,1,5,100.0,0.01,ok,0123456789abcdef\n")
    with pytest.raises(CalibrationError, match="check does not match"):
        run_study(cfg, out, workers=1, resume=True)
    # a line that does not parse
    rows.write_text(good + "garbage,line\n")
    with pytest.raises(CalibrationError, match="(is not a row|are not rows) of this study"):
        run_study(cfg, out, workers=1, resume=True)
    rows.write_text(good)
    # fewer trials than the folder holds
    with pytest.raises(CalibrationError, match="holds trials up to 2; --trials 2 is fewer"):
        run_study(cfg.with_trials(2), out, workers=1, resume=True)
    # another study's fingerprint, or none at all
    other = tmp_path / "o.toml"
    other.write_text(_mini_study(3).replace("seed = 5", "seed = 6"))
    with pytest.raises(CalibrationError, match="different study"):
        run_study(load_study(other), out, workers=1, resume=True)
    (out / "study.json").unlink()
    with pytest.raises(CalibrationError, match="no study.json"):
        run_study(cfg, out, workers=1, resume=True)
    assert rows.read_text() == good  # refused, never merged or rewritten


def test_a_second_run_on_the_same_folder_is_refused(tmp_path) -> None:
    study = tmp_path / "s.toml"
    study.write_text(_mini_study(2))
    out = tmp_path / "out"
    out.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / LOCK_FILE).write_text(f"{sleeper.pid} {socket.gethostname()}\n")
        with pytest.raises(CalibrationError, match=f"another run \\(process {sleeper.pid}"):
            run_study(load_study(study), out, workers=1)
    finally:
        sleeper.kill()
        sleeper.wait()
    # the same lock, its process gone: reported and taken over
    with pytest.warns(UserWarning, match=f"stale lock of process {sleeper.pid}"):
        rows = run_study(load_study(study), out, workers=1)
    assert len(rows) == 2 * 3 and not (out / LOCK_FILE).exists()


def test_eight_threads_calibrate_at_once() -> None:
    nom, act = load_problem("robot6_nominal"), load_problem("robot6_strict")
    data = [measured(act, 40, seed=s, noise=NoiseModel()) for s in range(8)]
    alone = [calibrate(nom, d, "explicit").cost_final for d in data]
    out: dict[int, float] = {}
    errors: list[BaseException] = []

    def work(k: int) -> None:
        try:
            for _ in range(3):
                out[k] = calibrate(nom, data[k], "explicit").cost_final
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and [out[k] for k in range(8)] == pytest.approx(alone, rel=1e-12)


_TINY_BUILD = """
import sys, time
import casadi as ca
from casadical.coordinates.compiled import compiled, compiled_or_building
x = ca.SX.sym("x", 2)
fns = [ca.Function("pose_cost", [x], [ca.sumsqr(x) + float(sys.argv[2])])]
if sys.argv[1] == "now":
    print(float(compiled(fns)[0]([1.0, 2.0])))
else:
    t0 = time.perf_counter()
    built, lib = compiled_or_building(fns)
    print(built is None, time.perf_counter() - t0, lib)
"""


def _tiny(tmp_path, mode: str, constant: float = 0.5) -> str:
    env = dict(os.environ, CASADICAL_CACHE=str(tmp_path / "cache"))
    out = subprocess.run(
        [sys.executable, "-c", _TINY_BUILD, mode, str(constant)], capture_output=True, text=True, env=env
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def _wait_for(path, seconds: float = 120.0) -> None:
    t0 = time.perf_counter()
    while not path.exists() and time.perf_counter() - t0 < seconds:
        time.sleep(0.05)


def test_a_corrupt_cached_library_is_rebuilt(tmp_path) -> None:
    """A foreign or broken file in the cache is built again, in a fresh process each time
    (a process keeps the library it loaded)."""
    assert float(_tiny(tmp_path, "now")) == 5.5
    (lib,) = (tmp_path / "cache").glob("pose_*.so")
    lib.write_bytes(b"not a shared library")
    assert float(_tiny(tmp_path, "now")) == 5.5
    assert lib.read_bytes()[:4] == b"\x7fELF"
    assert not list((tmp_path / "cache").glob(".*"))  # no temporary file left


def test_the_compiler_runs_in_the_background_and_its_library_is_used_next(tmp_path) -> None:
    """An uncached structure returns at once with no library; the detached build lands it
    atomically (also over a corrupt file), and the next process loads it."""
    pending, _, lib = _tiny(tmp_path, "later", 1.5).split()
    assert pending == "True"
    _wait_for(Path(lib))
    assert Path(lib).read_bytes()[:4] == b"\x7fELF"
    assert _tiny(tmp_path, "later", 1.5).split()[0] == "False"  # loaded, not built again
    Path(lib).write_bytes(b"not a shared library")
    assert _tiny(tmp_path, "later", 1.5).split()[0] == "True"  # refused and built again
    _wait_for(Path(lib))  # the corrupt file was removed before the build started
    assert Path(lib).read_bytes()[:4] == b"\x7fELF"
    assert _tiny(tmp_path, "later", 1.5).split()[0] == "False"
    assert not list((tmp_path / "cache").glob(".*"))


def test_a_first_explicit_solve_does_not_wait_for_the_compiler(tmp_path) -> None:
    """With an empty cache the explicit method answers from pure CasADi (the same optimum
    as the compiled solver) and hands over to the compiled one once it is built; the JSON
    stays alone on stdout, the compiler's notice goes to stderr. The SCARA with ratios and
    pitch: the smallest structure to compile (about 2 s)."""
    act = load_problem("scara_strict")
    data = measured(act, 30, seed=1, noise=NoiseModel())
    save_measurements(data, tmp_path / "d.csv")
    warm = calibrate(
        load_problem("scara_nominal"),
        data,
        "explicit",
        noise=NoiseModel(),
        unknowns=Unknowns(ratios=True, couplings=True),
    )
    env = dict(os.environ, CASADICAL_CACHE=str(tmp_path / "cache"))
    cmd = [sys.executable, "-m", "casadical.cli", "calibrate", str(PROBLEMS / "scara_nominal.toml"),
           str(tmp_path / "d.csv"), "--method", "explicit", "--ratios", "--couplings", "--output",
           str(tmp_path / "c.toml"), "--json"]  # fmt: skip
    first = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert first.returncode == 0 and "in the background" in first.stderr, first.stderr
    assert "warning" not in first.stderr, first.stderr  # no child process left behind
    assert json.loads(first.stdout)["cost_final"] == pytest.approx(warm.cost_final, rel=1e-9)
    assert json.loads(first.stdout)["verdict"] == "ok"
    (build,) = (tmp_path / "cache").glob(".*.building")
    _wait_for(tmp_path / "cache" / build.name[1:].replace(".building", ".so"))
    again = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert again.returncode == 0 and "compiling" not in again.stderr, again.stderr
    assert json.loads(again.stdout)["cost_final"] == pytest.approx(warm.cost_final, rel=1e-9)


def test_the_compile_cache_key_names_the_compiler_and_platform() -> None:
    from casadical.coordinates.compiled import _compiler_identity

    ident = _compiler_identity(os.environ.get("CC", "gcc"))
    assert b"-O1" in ident and sys.platform.encode() in ident


def test_blas_runs_on_one_thread_inside_calibrate(monkeypatch) -> None:
    import dataclasses

    from threadpoolctl import threadpool_info

    from casadical.methods import REGISTRY
    from casadical.threads import single_blas_thread

    def blas_threads() -> set[int]:
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    before = blas_threads()
    with single_blas_thread():
        assert blas_threads() == {1}
    assert blas_threads() == before  # the user's setting comes back
    seen: list[set[int]] = []
    real = REGISTRY["free"].solve
    spy = dataclasses.replace(REGISTRY["free"], solve=lambda p, *a: (seen.append(blas_threads()), real(p, *a))[1])
    monkeypatch.setitem(REGISTRY, "free", spy)
    calibrate(load_problem("robot6_nominal"), measured(load_problem("robot6_strict"), 30, noise=NoiseModel()), "free")
    assert seen == [{1}]
