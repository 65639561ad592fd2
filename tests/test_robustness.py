"""Nothing lost, nothing crashes: bad input gets one line, files are never half-written,
interrupts stop promptly, concurrent use is safe."""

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

import numpy as np
import pytest

from casadical import CalibrationError, NoiseModel, load_measurements, load_robot, save_measurements, save_robot
from casadical.calibration import calibrate
from casadical.study import load_study, run_study
from casadical.study.folder import LOCK_FILE, ROWS_FILE, read_rows
from tests.conftest import PROBLEMS, load_problem, measured, run_cli

NOMINAL = PROBLEMS / "robot6_nominal.toml"


def _one_line_error(r: subprocess.CompletedProcess, *words: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    for w in words:
        assert w in r.stderr, r.stderr


# ------------------------------------------------------------------------ loaders


ENCODINGS = {
    "binary": bytes(range(256)) * 4,
    "utf-16": 'name = "x"\n'.encode("utf-16"),
    "latin-1": 'name = "caf\u00e9"\n'.encode("latin-1"),
}


@pytest.mark.parametrize("kind", sorted(ENCODINGS))
def test_every_loader_names_a_file_that_is_not_utf8(kind, tmp_path) -> None:
    f = tmp_path / "bad.txt"
    f.write_bytes(ENCODINGS[kind])
    for loader in (load_robot, lambda p: load_measurements(p, 6), load_study):
        with pytest.raises(CalibrationError, match=r"bad\.txt: not UTF-8 text") as e:
            loader(f)
        assert "\n" not in str(e.value)
        assert "UTF-16" in str(e.value) or kind != "utf-16"


def test_a_byte_order_mark_is_accepted(tmp_path) -> None:
    for src, name in ((NOMINAL, "m.toml"), (PROBLEMS.parent / "studies/fig4/study.toml", "study.toml")):
        text = src.read_text().replace('"../../problems/', f'"{PROBLEMS}/')
        (tmp_path / name).write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert load_robot(tmp_path / "m.toml").n == 6
    assert load_study(tmp_path / "study.toml").trials == 1000
    save_measurements(measured(load_problem("robot6_strict"), 3), tmp_path / "d.csv")
    (tmp_path / "b.csv").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "d.csv").read_bytes())
    assert load_measurements(tmp_path / "b.csv", 6).n_poses == 3


MODEL_CASES = {  # replacement in robot6_nominal.toml -> words the error must hold
    "coupling table": ("[[joints]]", "[transmission]\ncoupling = 5\n\n[[joints]]", ["transmission.coupling"]),
    "huge integer": ("range = [-3.141592653589793,", "range = [-" + "9" * 400 + ",", ["beyond the largest magnitude"]),
    "1e300": ("range = [-3.141592653589793,", "range = [-1e300,", ["beyond"]),
    "1e8 rad": ("range = [-3.141592653589793,", "range = [-1e8,", ["range: beyond 1000 rad"]),
    "negative tolerance": ("angle = 1e-06", "angle = -1e-06", ["tolerance.angle", "> 0"]),
}


def _model_text() -> str:
    return NOMINAL.read_text()


@pytest.mark.parametrize("case", sorted(MODEL_CASES))
def test_bad_model_values_are_refused(case, tmp_path) -> None:
    old, new, words = MODEL_CASES[case]
    text = _model_text()
    assert old in text
    f = tmp_path / "m.toml"
    f.write_text(text.replace(old, new, 1))
    with pytest.raises(CalibrationError) as e:
        load_robot(f)
    for w in words:
        assert w in str(e.value), str(e.value)
    r = run_cli("show", f)
    _one_line_error(r, "m.toml")


def test_a_fractional_joint_index_is_refused(tmp_path) -> None:
    f = tmp_path / "m.toml"
    text = (PROBLEMS / "scara_nominal.toml").read_text()
    assert "joint = 3" in text
    f.write_text(text.replace("joint = 3", "joint = 3.5"))
    with pytest.raises(CalibrationError, match="coupling.*joint: expected a whole number, got 3.5"):
        load_robot(f)


def test_coaxial_needs_axes_with_a_position(tmp_path) -> None:
    f = tmp_path / "m.toml"
    f.write_text((PROBLEMS / "scara_nominal.toml").read_text() + '\n[[relations]]\nkind = "coaxial"\njoints = [3, 4]\n')
    with pytest.raises(CalibrationError, match="joint 3 is prismatic.*use parallel"):
        load_robot(f)


def test_a_dh_table_whose_kinematics_are_not_finite_is_refused(tmp_path) -> None:
    text = (PROBLEMS / "ur5_nominal.toml").read_text()
    f = tmp_path / "m.toml"
    f.write_text(text.replace("d = 89.159", "d = 1e8", 1))
    with pytest.raises(CalibrationError, match="beyond"):
        load_robot(f)


def test_study_values_of_the_wrong_type_are_refused(tmp_path) -> None:
    base = (PROBLEMS.parent / "studies/fig6/study.toml").read_text().replace('"../../problems/', f'"{PROBLEMS}/')
    cases = {
        "ratios = true": ('ratios = "no"', "calibrate.ratios: expected true or false"),
        "trials = 1000": ('trials = "many"', "trials: expected an integer"),
        "position_mm = 0.02": ("position_mm = -1", "noise.position_mm"),
    }
    for old, (new, words) in cases.items():
        assert old in base, old
        f = tmp_path / "s.toml"
        f.write_text(base.replace(old, new))
        with pytest.raises(CalibrationError, match=words.replace("(", r"\(")):
            load_study(f)


def test_a_huge_csv_field_is_a_one_line_error(tmp_path) -> None:
    save_measurements(measured(load_problem("robot6_strict"), 3), tmp_path / "d.csv")
    lines = (tmp_path / "d.csv").read_text().splitlines()
    lines[2] = "x" * 200_000 + lines[2][1:]
    (tmp_path / "d.csv").write_text("\n".join(lines) + "\n")
    r = run_cli("residuals", PROBLEMS / "robot6_strict.toml", tmp_path / "d.csv")
    _one_line_error(r, "line 3", "is not a number")
    assert len(r.stderr) < 400


def test_readings_outside_the_ranges_are_counted() -> None:
    data = measured(load_problem("robot6_strict"), 50, seed=1, noise=NoiseModel())
    data.motor[:7, 1] = np.degrees(data.motor[:7, 1]) + 100  # degrees by mistake
    with pytest.warns(UserWarning, match="7 of 50 poses have joint values outside"):
        calibrate(load_problem("robot6_nominal"), data, "free")


# ---------------------------------------------------------------- command line


def test_cli_arguments_are_validated(tmp_path) -> None:
    robot = PROBLEMS / "robot6_strict.toml"
    _one_line_error(run_cli("simulate", robot, "--seed", "-1", "--output", tmp_path / "x.csv"), "--seed")
    _one_line_error(run_cli("simulate", robot, "--poses", "10000000000", "--output", tmp_path / "x.csv"), "--poses")
    _one_line_error(run_cli("verify", robot, robot, "--poses", "1.5"), "whole number")
    _one_line_error(run_cli("identify", robot, "--noise-position", "0"), "--noise-position")
    assert not (tmp_path / "x.csv").exists()
    help_text = run_cli("calibrate", "--help").stdout
    assert "0.02)" in help_text and "(default: free)" in help_text


def test_cli_output_into_a_missing_folder_or_onto_a_folder(tmp_path) -> None:
    save_measurements(measured(load_problem("robot6_strict"), 30, seed=1, noise=NoiseModel()), tmp_path / "d.csv")
    for out in (tmp_path / "missing" / "c.toml", tmp_path):
        r = run_cli("calibrate", NOMINAL, tmp_path / "d.csv", "--output", out)
        _one_line_error(r)
    _one_line_error(run_cli("simulate", PROBLEMS / "robot6_strict.toml", "--output", tmp_path / "no" / "x.csv"))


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
    _one_line_error(r, "no Dask scheduler answered within 1 s")
    assert time.perf_counter() - t0 < 60


def test_model_names_that_need_escaping_round_trip(tmp_path) -> None:
    robot = load_problem("scara_strict")
    for name in ('a "quoted" name', "back\\slash", "tab\tand\x01control", "line\nbreak"):
        save_robot(robot.replace(name=name), tmp_path / "m.toml", header="first\nsecond")
        assert load_robot(tmp_path / "m.toml").name == name


# ------------------------------------------------------------------- interrupts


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
    # wait until the solve runs: the front end says so for large problems
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    t0 = time.perf_counter()
    while not any("solving 20000 poses by the explicit method" in ln for ln in lines):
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


# ---------------------------------------------------------------- study folders


def test_resume_refuses_what_is_not_this_studys(tmp_path) -> None:
    study = tmp_path / "s.toml"
    study.write_text(_mini_study(3))
    cfg = load_study(study)
    out = tmp_path / "out"
    run_study(cfg, out, workers=1)
    rows = out / ROWS_FILE
    good = rows.read_text()
    # a row of another model
    rows.write_text(good + "0,relax,free,1.0,0.5,1,5,100.0,0.01,ok\n")
    with pytest.raises(CalibrationError, match="models or methods this study does not have"):
        run_study(cfg, out, workers=1, resume=True)
    # a line that does not parse
    rows.write_text(good + "garbage,line\n")
    with pytest.raises(CalibrationError, match="are not rows of this study"):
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


# ------------------------------------------------------------ threads and caches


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
from casadical.methods.compiled import compiled, compiled_or_building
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
    warm = calibrate(load_problem("scara_nominal"), data, "explicit", noise=NoiseModel(), ratios=True, pitch=True)
    env = dict(os.environ, CASADICAL_CACHE=str(tmp_path / "cache"))
    cmd = [sys.executable, "-m", "casadical.cli", "calibrate", str(PROBLEMS / "scara_nominal.toml"),
           str(tmp_path / "d.csv"), "--method", "explicit", "--ratios", "--pitch", "--output",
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
    from casadical.methods.compiled import _compiler_identity

    ident = _compiler_identity(os.environ.get("CC", "gcc"))
    assert b"-O1" in ident and sys.platform.encode() in ident


def test_blas_runs_on_one_thread_inside_calibrate(monkeypatch) -> None:
    from threadpoolctl import threadpool_info

    import casadical.calibration as cal
    from casadical.threads import single_blas_thread

    def blas_threads() -> set[int]:
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    before = blas_threads()
    with single_blas_thread():
        assert blas_threads() == {1}
    assert blas_threads() == before  # the user's setting comes back
    seen: list[set[int]] = []
    real = cal.free.solve
    monkeypatch.setitem(cal.REGISTRY, "free", lambda p, *a: (seen.append(blas_threads()), real(p, *a))[1])
    calibrate(load_problem("robot6_nominal"), measured(load_problem("robot6_strict"), 30, noise=NoiseModel()), "free")
    assert seen == [{1}]
