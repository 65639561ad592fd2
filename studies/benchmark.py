"""Time one calibration of the paper's 6-DoF robot by every method, beside baselines.

    python studies/benchmark.py [--reps 20] [--poses 100] [--seed 0] [--json]

Data: 100 noisy poses (0.02 mm, 0.0002 rad) of the strict robot; every method starts from
the nominal model; ``NAME_ms`` is the method's solve alone, ``calibrate_ms[NAME]`` the
whole ``calibrate`` call with its verdict; each time is the median of ``--reps`` runs on
the same data, all in one process and one run, so that the ratios compare like with like. Baselines, the code a user
would otherwise write:

* ``scipy_lm``: ``scipy.optimize.least_squares(method="lm")`` on the free problem, with the
  analytic Jacobian (the free basis at the nominal model as a chart, differentiated exactly
  with the SE(3) left Jacobian), scipy's default tolerances;
* ``scipy_trust_constr``: the explicit problem (the same variables and equality
  constraints as the explicit method) solved by ``scipy.optimize.minimize(method=
  "trust-constr")`` with exact gradients and constraint Jacobians (from the same compiled
  CasADi functions) and scipy's BFGS Hessian; ``scipy_trust_constr_gn`` also gets the
  explicit method's Gauss-Newton Hessian, the most a peer could be handed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from casadical import NoiseModel, load_robot, sample_configurations, simulate
from casadical.calibration import calibrate
from casadical.coordinates.jacobian import StepBasis, apply_step, free_basis, weighted_jacobian
from casadical.kinematics.lie import adjoint_from_transform, se3_left_jacobian, so3_hat, transform_from_twist
from casadical.methods import REGISTRY
from casadical.problem import Problem, weighted_residuals
from casadical.threads import single_blas_thread
from casadical.unknowns import Unknowns

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True, eq=False)
class _ChartBasis(StepBasis):
    """A basis whose Adjoint errors are given directly (the chart's exact derivative)."""

    eta: NDArray[np.float64] | None = None

    def adjoint_errors(self) -> NDArray[np.float64]:
        assert self.eta is not None
        return self.eta


def scipy_lm(problem: Problem) -> tuple[float, int]:
    """The free problem by scipy's MINPACK Levenberg-Marquardt; returns (cost, nfev)."""
    nominal = problem.nominal
    B0 = free_basis(nominal, problem)
    n = nominal.n

    def model(d: NDArray[np.float64]):
        return apply_step(nominal, B0, d)

    def fun(d: NDArray[np.float64]) -> NDArray[np.float64]:
        return weighted_residuals(model(d), problem.data, problem.noise)[0].reshape(-1)

    def jac(d: NDArray[np.float64]) -> NDArray[np.float64]:
        w = B0.rot @ d
        t = B0.trans @ d
        eta_rot = np.concatenate([np.cross(B0.pivot, w), w], 1)  # (n, 6)
        E1 = adjoint_from_transform(transform_from_twist(np.concatenate([t, np.zeros_like(t)], 1)))
        rot_cols = np.concatenate([so3_hat(B0.pivot) @ B0.rot, B0.rot], 1)  # (n, 6, k)
        trans_cols = np.concatenate([B0.trans, np.zeros_like(B0.trans)], 1)
        eta = trans_cols + E1 @ se3_left_jacobian(eta_rot) @ rot_cols
        tool = se3_left_jacobian(B0.tool @ d) @ B0.tool
        chart = _ChartBasis(
            B0.rot, B0.trans, B0.pivot, tool, B0.ratio, B0.coupling, B0.offset, B0.names, B0.pitch, B0.target, eta=eta
        )
        return weighted_jacobian(model(d), problem, chart)[1]

    assert n > 0
    sol = least_squares(fun, np.zeros(B0.k), jac=jac, method="lm")
    return float(sol.cost), int(sol.nfev)


def scipy_trust_constr(problem: Problem, gauss_newton: bool = False) -> tuple[float, int]:
    """The explicit problem by ``scipy.optimize.minimize(method="trust-constr")``: the same
    variables, cost, equality constraints and exact gradients and constraint Jacobians (from
    the explicit method's compiled CasADi functions); the Hessian is scipy's BFGS update, or
    with ``gauss_newton`` the explicit method's own ``J^T J``. Returns (cost, iterations)."""
    from scipy.optimize import BFGS, NonlinearConstraint, minimize

    from casadical.methods.explicit import solver_for

    cb = solver_for(Problem(nominal=problem.nominal, data=problem.data, noise=problem.noise)).callbacks(problem)
    nz = len(cb["x0"])
    con = NonlinearConstraint(
        cb["constraints"],
        0.0,
        0.0,
        jac=cb["constraints_jacobian"],
        hess=(lambda z, v: np.zeros((nz, nz))) if gauss_newton else BFGS(),
    )
    sol = minimize(
        cb["fun"],
        cb["x0"],
        jac=cb["grad"],
        hess=cb["hess"] if gauss_newton else BFGS(),
        constraints=[con],
        method="trust-constr",
        options={"gtol": 1e-8, "xtol": 1e-10, "maxiter": 3000},
    )
    return float(sol.fun), int(sol.nit)


def _interleaved_ms(fns: dict[str, Any], reps: int) -> dict[str, tuple[float, Any]]:
    """Median ms of each callable, the callables taking turns within every repetition: a
    drift of the machine's speed hits all of them alike, not one method's block."""
    outs = {name: f() for name, f in fns.items()}  # warm-up: caches, compiled solvers
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(reps):
        for name, f in fns.items():
            t0 = time.perf_counter()
            outs[name] = f()
            times[name].append(time.perf_counter() - t0)
    return {name: (1000 * statistics.median(times[name]), outs[name]) for name in fns}


def _median_ms(f: Any, reps: int) -> tuple[float, Any]:
    out = f()  # warm-up: caches, compiled solvers
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times), out


_SCALING_CHILD = """
import json, sys, time, tracemalloc, warnings
import numpy as np
warnings.simplefilter("ignore")
from casadical import NoiseModel, load_robot, sample_configurations, simulate
from casadical.methods import REGISTRY
from casadical.problem import Problem
from casadical.threads import single_blas_thread
from casadical.unknowns import Unknowns
root, method, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
nominal = load_robot(root + "/problems/robot6_nominal.toml")
actual = load_robot(root + "/problems/robot6_strict.toml")
rng = np.random.default_rng(0)
problem = Problem(nominal=nominal, data=simulate(actual, sample_configurations(actual, n, rng), NoiseModel(), rng))
if method == "explicit":
    REGISTRY[method](problem)  # build (and compile) the solver for this size first
with single_blas_thread():
    t0 = time.perf_counter()
    REGISTRY[method](problem)
    ms = 1000 * (time.perf_counter() - t0)
    tracemalloc.start()
    REGISTRY[method](problem)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
print(json.dumps({"poses": n, "ms": ms, "peak_mb": peak / 2**20}))
"""


def scaling(sizes: tuple[int, ...] = (100, 1000, 10_000, 100_000)) -> dict[str, list[dict[str, float]]]:
    """Time and peak memory of one calibration per method and number of poses, each in a
    fresh process: the time of the first call (the explicit solver is built before the
    clock starts), and the peak of the memory a second call allocates through Python and
    numpy (tracemalloc; CasADi's own work memory, inside the explicit method, is not seen)."""
    import subprocess
    import sys

    out: dict[str, list[dict[str, float]]] = {}
    for method in REGISTRY:
        out[method] = []
        for n in sizes:
            res = subprocess.run(
                [sys.executable, "-c", _SCALING_CHILD, str(ROOT), method, str(n)],
                capture_output=True,
                text=True,
                check=True,
            )
            out[method].append(json.loads(res.stdout.strip().splitlines()[-1]))
    return out


_COLD_CHILD = """
import json, logging, sys, time, warnings
t0 = time.perf_counter()
import numpy as np
warnings.simplefilter("ignore")
from casadical import NoiseModel, load_robot, sample_configurations, simulate
from casadical.calibration import calibrate
from casadical.methods.explicit import ExplicitOptions, _CACHE
t_import = time.perf_counter() - t0
root, wait = sys.argv[1], sys.argv[2] == "wait"
nominal = load_robot(root + "/problems/robot6_nominal.toml")
actual = load_robot(root + "/problems/robot6_strict.toml")
rng = np.random.default_rng(0)
data = simulate(actual, sample_configurations(actual, 100, rng), NoiseModel(), rng)
opts = ExplicitOptions(compile=True) if wait else None
t0 = time.perf_counter()
calibrate(nominal, data, "explicit", options=opts)
first = time.perf_counter() - t0
# until the background build has landed (at most two minutes), then one more call
t0 = time.perf_counter()
while not all(s.compiled for s in _CACHE.values()) and time.perf_counter() - t0 < 120:
    time.sleep(0.25)
    calibrate(nominal, data, "explicit", options=opts)
ready = time.perf_counter() - t0
t0 = time.perf_counter()
calibrate(nominal, data, "explicit", options=opts)
print(json.dumps({"import_s": t_import, "first_s": first, "compiled_after_s": ready,
                  "next_s": time.perf_counter() - t0}))
"""


_LIBRARY_MEMORY_CHILD = """
import json, sys, time, tracemalloc, warnings
import numpy as np
warnings.simplefilter("ignore")
from casadical import NoiseModel, load_robot, sample_configurations, simulate
from casadical.calibration import calibrate
from casadical.threads import single_blas_thread
from casadical.unknowns import Unknowns
root, n = sys.argv[1], int(sys.argv[2])
nominal = load_robot(root + "/problems/robot6_nominal.toml")
actual = load_robot(root + "/problems/robot6_strict.toml")
rng = np.random.default_rng(0)
data = simulate(actual, sample_configurations(actual, n, rng), NoiseModel(), rng)
with single_blas_thread():
    calibrate(nominal, data.subset(slice(0, 200)), "free")  # kernels built, imports done
    t0 = time.perf_counter()
    tracemalloc.start()
    res = calibrate(nominal, data, "free")
    res.cross_validation  # made when read (a fit at the noise): counted, as a report reads it
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
print(json.dumps({"poses": n, "s": time.perf_counter() - t0, "kb_per_pose": peak / n / 1024,
                  "verdict": res.verdict}))
"""

_CLI_MEMORY_CHILD = """
import json, resource, sys, time
from casadical.cli import main
t0 = time.perf_counter()
try:
    main(sys.argv[1:])
except SystemExit as e:
    if e.code:
        raise
print(json.dumps({"s": time.perf_counter() - t0,
                  "rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def memory(library_poses: int = 100_000, cli_poses: int = 1_000_000) -> dict[str, dict[str, Any]]:
    """Peak memory per pose: the library's ``calibrate(free)`` of ``library_poses`` (what
    the call allocates through Python and numpy, tracemalloc, each fresh process) and the
    whole ``casadical calibrate`` process of a ``cli_poses``-row file (peak RSS, the file's
    reading and every verdict step included)."""
    import subprocess
    import sys
    import tempfile

    lib = subprocess.run(
        [sys.executable, "-c", _LIBRARY_MEMORY_CHILD, str(ROOT), str(library_poses)],
        capture_output=True,
        text=True,
        check=True,
    )
    out: dict[str, dict[str, Any]] = {"library": json.loads(lib.stdout.strip().splitlines()[-1])}
    with tempfile.TemporaryDirectory() as tmp:
        csv_path, model = Path(tmp) / "m.csv", Path(tmp) / "model.toml"
        nominal, actual = str(ROOT / "problems/robot6_nominal.toml"), str(ROOT / "problems/robot6_strict.toml")
        subprocess.run(
            [sys.executable, "-c", _CLI_MEMORY_CHILD, "simulate", actual, "--poses", str(cli_poses)]
            + ["--output", str(csv_path)],
            capture_output=True,
            check=True,
        )
        res = subprocess.run(
            [sys.executable, "-c", _CLI_MEMORY_CHILD, "calibrate", nominal, str(csv_path), "--output", str(model)],
            capture_output=True,
            text=True,
            check=True,
        )
        cli = json.loads(res.stdout.strip().splitlines()[-1])
    cli.update(poses=cli_poses, kb_per_pose=cli["rss_kb"] * 1024 / cli_poses / 1000)
    out["cli"] = cli
    return out


def cold_start() -> dict[str, dict[str, float]]:
    """The first explicit ``calibrate`` of the 6-DoF robot in a fresh process with an empty
    solver cache (wall time), by default (the compiler in the background) and waiting for
    the compiler (``compile=True``); also how long until the compiled solver took over and
    the call after that."""
    import os
    import subprocess
    import sys
    import tempfile

    out = {}
    for mode in ("background", "wait"):
        with tempfile.TemporaryDirectory() as cache:
            env = dict(os.environ, CASADICAL_CACHE=cache)
            res = subprocess.run(
                [sys.executable, "-c", _COLD_CHILD, str(ROOT), mode],
                capture_output=True,
                text=True,
                check=True,
                env=env,
            )
            out[mode] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


def position_only(nominal: Any, actual: Any, reps: int, seed: int) -> dict[str, dict[str, float]]:
    """Every method on 30 position-only poses (a tracker's single reflector) against the
    same 30 poses with orientation: iterations and ms (the tool's orientation, which
    positions do not see, is held by the gate)."""
    import dataclasses

    rng = np.random.default_rng(seed)
    full = simulate(actual, sample_configurations(actual, 30, rng), NoiseModel(), rng)
    points = dataclasses.replace(full, has_orientation=np.zeros(full.n_poses, bool))
    out: dict[str, dict[str, float]] = {}
    for label, data in (("full", full), ("position_only", points)):
        fns = {name: (lambda name=name, data=data: calibrate(nominal, data, name)) for name in REGISTRY}
        for name, (ms, res) in _interleaved_ms(fns, reps).items():
            out.setdefault(name, {})[f"{label}_ms"] = ms
            out[name][f"{label}_iterations"] = res.iterations
            out[name][f"{label}_verdict"] = res.verdict
    return out


def design_timing(nominal: Any, reps: int) -> dict[str, Any]:
    """Pose design from 10 000 candidates: building the information blocks, and choosing
    K = 30 and K = 100 poses by D-optimality (greedy and exchange), median of ``reps``."""
    from casadical.design import candidates, design_space, select

    cand = candidates(nominal, 10_000, np.random.default_rng(0))
    out: dict[str, Any] = {"candidates": 10_000, "reps": reps}
    out["space_ms"], space = _median_ms(lambda: design_space(nominal, cand), reps)
    for k in (30, 100):
        out[f"select_{k}_ms"] = _median_ms(lambda k=k: select(space, k, "d"), reps)[0]
    return out


def numpy_kernels(f: Any) -> Any:
    """``f()`` with the numpy reference kernels, not the compiled ones."""
    os.environ["CASADICAL_NUMPY_KERNELS"] = "1"
    try:
        return f()
    finally:
        del os.environ["CASADICAL_NUMPY_KERNELS"]


def build_kernel(nominal: Any) -> tuple[float, bool]:
    """Build the structure's compiled kernel now (timed) as a study does before its trials;
    False where none could be built (no compiler, or CASADICAL_NUMPY_KERNELS set): then
    every ``free`` timing below is of the numpy kernels, and the report says so."""
    from casadical.coordinates.kernels import ensure

    t0 = time.perf_counter()
    kernel = ensure(nominal)
    return time.perf_counter() - t0, kernel is not None


def crawl(draws: int = 10) -> dict[str, Any]:
    """The positions-only case that crawled: the actual arm a revolute perturbation of
    ``robot6_nominal`` (axes turned about 1 mrad, moved about 1 mm, the tool 2 mm), its
    readings carrying an unmodelled periodic error of 3 mrad, 21 random configurations,
    positions only, 0.02 mm noise; per draw and method the iterations, the verdict and the
    cost over that of a tight reference solve by the same method (2000 iterations,
    tolerances 1e-14; IPOPT's 1e-12) that holds from the start the axes the fit held."""
    import dataclasses

    from casadical.kinematics.lie import transform_from_twist
    from casadical.methods.explicit import ExplicitOptions
    from casadical.methods.lm import Options

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nominal = load_robot(ROOT / "problems/robot6_nominal.toml")
    out: dict[str, Any] = {name: [] for name in ("free", "constrained", "explicit")}
    lm_tight = Options(max_iterations=2000, step_tolerance=1e-14, cost_tolerance=1e-14)
    tight_options = {"free": lm_tight, "constrained": lm_tight, "explicit": ExplicitOptions(3000, 1e-12)}
    for seed in range(draws):
        rng = np.random.default_rng(seed)
        tw = nominal.twists.copy()
        for i in range(nominal.n):
            eta = np.r_[rng.normal(0, 0.6, 3), rng.normal(0, 6e-4, 3)]
            tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
        tool = transform_from_twist(np.r_[rng.normal(0, 1.2, 3), rng.normal(0, 1e-3, 3)]) @ nominal.tool
        actual = nominal.with_twists(tw).replace(tool=tool)
        motor = sample_configurations(actual, 21, rng)
        phase = rng.uniform(0, 2 * np.pi, nominal.n)
        true_q = motor + 3e-3 * (np.sin(motor + phase) + np.sin(2 * motor))
        data = simulate(actual, true_q, NoiseModel(0.02, 2e-4), rng)
        data = dataclasses.replace(data, motor=motor, has_orientation=np.zeros(data.n_poses, bool))
        noise = NoiseModel(0.02, 2e-4)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for name in out:
                res = calibrate(nominal, data, name, noise=noise)
                # the reference holds from the start what the fit held (a loose axis), so
                # that it takes no path of the fit's own
                held = Unknowns(hold=frozenset(h for h in res.unknowns.hold if ".rot_n" in h))
                tight = calibrate(nominal, data, name, noise=noise, options=tight_options[name], unknowns=held)
                ratio = res.cost_final / tight.cost_final
                out[name].append({"iterations": res.iterations, "verdict": res.verdict, "cost_ratio": ratio})
    return out


def cli_import_s(reps: int = 5) -> float:
    """CPU seconds of a fresh process that imports ``casadical.cli`` less one that imports
    nothing (median of ``reps`` pairs, alternated)."""
    import resource
    import subprocess
    import sys

    def cpu(code: str) -> float:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([sys.executable, "-c", code], check=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)

    return statistics.median(cpu("import casadical.cli") - cpu("pass") for _ in range(reps))


@contextmanager
def _phases(
    patches: list[tuple[Any, str, str]], solve_key: str, clock: Any = time.process_time
) -> Iterator[dict[str, float]]:
    """Time, by ``clock``, every call of each ``(module, function, key)`` of ``patches``
    and of every method's solve (``solve_key``) into the yielded ``{key: seconds}``; the
    functions given back after."""
    from casadical.methods import Method

    spent = {solve_key: 0.0} | {key: 0.0 for _, _, key in patches}

    def timed(key: str, f: Any) -> Any:
        def g(*a: Any, **k: Any) -> Any:
            t0 = clock()
            try:
                return f(*a, **k)
            finally:
                spent[key] += clock() - t0

        return g

    saved = [(m, name, getattr(m, name)) for m, name, _ in patches]
    call = Method.__call__
    try:
        for m, name, key in patches:
            setattr(m, name, timed(key, getattr(m, name)))
        Method.__call__ = timed(solve_key, call)  # type: ignore[method-assign]
        yield spent
    finally:
        for m, name, f in saved:
            setattr(m, name, f)
        Method.__call__ = call  # type: ignore[method-assign]


def _per_call(spent: dict[str, float], total: float, calls: int) -> dict[str, float]:
    """``spent`` and ``total`` in ms a call, and the rest of the total beside them."""
    out = {k: 1e3 * v / calls for k, v in spent.items()}
    out["total"] = 1e3 * total / calls
    out["rest"] = out["total"] - sum(v for k, v in out.items() if k != "total")
    return out


def calibrate_phases(calls: int = 100) -> dict[str, float]:
    """A 100-pose ``calibrate(free)`` and what it spends in its phases (CPU ms a call, the
    mean over ``calls`` calls after ten to warm up; the same data as the benchmark's): the
    gate, the solve, the tests of the solution (the precision apart), the size and
    direction checks of a wrong model, and the rest (the front end)."""
    import casadical.analysis.assess as assess_module
    import casadical.calibration as calibration_module

    nominal = load_robot(ROOT / "problems/robot6_nominal.toml")
    actual = load_robot(ROOT / "problems/robot6_strict.toml")
    rng = np.random.default_rng(0)
    data = simulate(actual, sample_configurations(actual, 100, rng), NoiseModel(), rng)
    patches = [
        (calibration_module, "gate", "gate"),
        (assess_module, "examine", "tests"),
        (assess_module, "predicted_precision", "precision"),
        (assess_module, "size_ratio", "checks"),
        (assess_module, "turned_axes", "checks"),
    ]
    with _phases(patches, "solve") as spent, single_blas_thread():
        for _ in range(10):
            calibrate(nominal, data, "free")
        for k in spent:
            spent[k] = 0.0
        t0 = time.process_time()
        for _ in range(calls):
            calibrate(nominal, data, "free")
        total = time.process_time() - t0
    spent["tests"] -= spent["precision"] + spent["checks"]  # parts of the tests: counted apart
    return _per_call(spent, total, calls)


def shared_path(problem: Problem, runs: int = 40) -> dict[str, float]:
    """The free solve's time, the part of it in the calls ``scipy_lm`` makes too (the model
    update ``apply_step`` and the compiled kernel's blocks), and scipy's time (CPU ms,
    medians, the two solves alternated): ``scipy_lm / shared`` is what ``scipy_lm / free``
    would be if the free method's own Python (its bases, pivots, trust steps,
    normal-equation products and loop) cost nothing."""
    import casadical.coordinates.jacobian as jacobian_module
    import casadical.methods.lm as lm_module

    spent = [0.0]
    step, blocks = lm_module.apply_step, jacobian_module._compiled_blocks

    def timed_step(*a: Any, **k: Any) -> Any:
        t0 = time.process_time()
        try:
            return step(*a, **k)
        finally:
            spent[0] += time.process_time() - t0

    def timed_blocks(*a: Any, **k: Any) -> Iterator[Any]:
        it = blocks(*a, **k)
        while True:
            t0 = time.process_time()
            try:
                b = next(it)
            except StopIteration:
                spent[0] += time.process_time() - t0
                return
            spent[0] += time.process_time() - t0
            yield b

    out: dict[str, list[float]] = {"free_ms": [], "shared_ms": [], "scipy_lm_ms": []}
    lm_module.apply_step, jacobian_module._compiled_blocks = timed_step, timed_blocks  # type: ignore[assignment]
    try:
        for r in range(runs + 5):
            spent[0] = 0.0
            t0 = time.process_time()
            REGISTRY["free"](problem)
            free_s, shared_s = time.process_time() - t0, spent[0]
            t0 = time.process_time()
            scipy_lm(problem)
            if r >= 5:  # five to warm up
                out["free_ms"].append(1e3 * free_s)
                out["shared_ms"].append(1e3 * shared_s)
                out["scipy_lm_ms"].append(1e3 * (time.process_time() - t0))
    finally:
        lm_module.apply_step, jacobian_module._compiled_blocks = step, blocks  # type: ignore[assignment]
    m = {k: statistics.median(v) for k, v in out.items()}
    m["scipy_lm_over_shared"] = m["scipy_lm_ms"] / m["shared_ms"]
    return m


def study_trial_phases(trials: int) -> dict[str, float]:
    """A fig4 trial's time and what it spends in its phases (ms per trial, the mean over
    ``trials`` trials after two to warm up): the gate, the methods' solves, the tests of
    each solution (the precision apart) and the verification against the actual robot."""
    import casadical.analysis.assess as assess_module
    import casadical.calibration as calibration_module
    import casadical.study.trial as trial_module
    from casadical.study import load_study
    from casadical.study.trial import run_trial

    config = load_study(ROOT / "studies/fig4")
    patches = [
        (calibration_module, "gate", "gate"),
        (assess_module, "examine", "tests"),
        (assess_module, "predicted_precision", "precision"),
        (trial_module, "tool_point_errors", "verification"),
    ]
    with _phases(patches, "solves", time.perf_counter) as spent:
        for t in range(2):
            run_trial(config, t)
        for k in spent:
            spent[k] = 0.0
        t0 = time.perf_counter()
        for t in range(2, 2 + trials):
            run_trial(config, t)
        total = time.perf_counter() - t0
    spent["tests"] -= spent["precision"]  # the precision is one of the tests: counted apart
    return _per_call(spent, total, trials)


_AGAINST_CHILD = r"""
import statistics, sys, time, warnings
warnings.simplefilter("ignore")
root, what = sys.argv[1], sys.argv[2]
sys.path.insert(0, root)
import numpy as np
from casadical import NoiseModel, load_robot, sample_configurations, simulate
from casadical.calibration import calibrate
from casadical.coordinates.kernels import ensure
from casadical.threads import single_blas_thread
from casadical.unknowns import Unknowns
with single_blas_thread():
    if what == "calibrate":
        nom = load_robot(root + "/problems/robot6_nominal.toml")
        act = load_robot(root + "/problems/robot6_strict.toml")
        rng = np.random.default_rng(0)
        data = simulate(act, sample_configurations(act, 100, rng), NoiseModel(), rng)
        ensure(nom)
        # "calibrate": the call alone (a cross-validation the verdict does not need is made
        # when read, since cbebd29); "calibrate_read": and its cross_validation read, as the
        # command line's report does
        read = len(sys.argv) > 3
        for _ in range(10):
            calibrate(nom, data, "free").cross_validation
        ts = []
        for _ in range(60):
            t = time.process_time()
            res = calibrate(nom, data, "free")
            if read:
                res.cross_validation
            ts.append(time.process_time() - t)
    else:
        from casadical.study import load_study
        from casadical.study.trial import run_trial
        config = load_study(root + "/studies/fig4")
        for t in range(2):
            run_trial(config, t)
        ts = []
        for t in range(2, 12):
            t0 = time.process_time()
            run_trial(config, t)
            ts.append(time.process_time() - t0)
print(1e3 * statistics.median(ts))
"""


def against(commit: str, rounds: int = 3) -> dict[str, Any]:
    """The whole ``calibrate(free)`` of 100 poses (alone, and with its ``cross_validation``
    read) and a fig4 trial (CPU ms, one BLAS thread, medians) of this tree and of
    ``commit``, checked out in a temporary worktree, in fresh processes alternated
    ``rounds`` times: a drift of the machine's speed falls on both."""
    import subprocess
    import sys
    import tempfile

    out: dict[str, Any] = {"commit": commit, "rounds": rounds}
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "old"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(old), commit], check=True)
        try:
            for what in ("calibrate", "calibrate_read", "trial"):
                pairs = []
                for _ in range(rounds):
                    pair = []
                    for root in (old, ROOT):
                        kind = ["calibrate", "read"] if what == "calibrate_read" else [what]
                        res = subprocess.run(
                            [sys.executable, "-c", _AGAINST_CHILD, str(root), *kind],
                            capture_output=True,
                            text=True,
                            check=True,
                            env=dict(os.environ, PYTHONPATH=str(root)),
                        )
                        pair.append(float(res.stdout.strip().splitlines()[-1]))
                    pairs.append(pair)
                out[what] = {
                    "old_ms": [p[0] for p in pairs],
                    "new_ms": [p[1] for p in pairs],
                    "new_over_old": statistics.median(p[1] / p[0] for p in pairs),
                }
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], check=False)
    return out


def main() -> None:
    """Every solve and baseline on one BLAS thread, as inside ``calibrate`` and a study's
    trials: two threads on 30-column matrices only slow a busy machine down."""
    with single_blas_thread():
        _main()


def _main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--poses", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--no-memory",
        action="store_true",
        help="leave out the peak memory of 100 000 poses (library) and 1 000 000 (command line): about 2 min",
    )
    ap.add_argument("--scaling", action="store_true", help="also time 100 to 100 000 poses per method (a few minutes)")
    ap.add_argument(
        "--against",
        metavar="COMMIT",
        help="also time the whole calibrate(free) and a fig4 trial against COMMIT (a worktree, processes alternated)",
    )
    args = ap.parse_args()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nominal = load_robot(ROOT / "problems/robot6_nominal.toml")
        actual = load_robot(ROOT / "problems/robot6_strict.toml")
    rng = np.random.default_rng(args.seed)
    data = simulate(actual, sample_configurations(actual, args.poses, rng), NoiseModel(), rng)
    problem = Problem(nominal=nominal, data=data)
    report: dict[str, Any] = {"poses": args.poses, "reps": args.reps, "costs": {}, "iterations": {}}
    report["calibrate_ms"] = {}
    report["kernel_build_s"], report["compiled_kernel"] = build_kernel(nominal)
    # the methods' solves and the peers' in turn within every repetition, then the whole
    # calibrate calls (gate, verdict, relation tests) likewise
    solves: dict[str, Any] = {name: (lambda name=name: REGISTRY[name](problem)) for name in REGISTRY}
    solves["numpy_free"] = lambda: numpy_kernels(lambda: REGISTRY["free"](problem))
    solves["explicit_free"] = lambda: REGISTRY["explicit"](Problem(nominal=nominal, data=data, relations=()))
    solves["scipy_lm"] = lambda: scipy_lm(problem)
    for name, (ms, res) in _interleaved_ms(solves, args.reps).items():
        report[f"{name}_ms"] = ms
        if name == "scipy_lm":
            report["costs"][name], report["iterations"][name] = res
        else:
            report["costs"][name] = res.cost_final
            report["iterations"][name] = res.iterations
    whole = {name: (lambda name=name: calibrate(nominal, data, name)) for name in REGISTRY}
    report["calibrate_ms"] = {name: ms for name, (ms, _) in _interleaved_ms(whole, args.reps).items()}
    if "explicit" in report["costs"]:
        ms, (c, nit) = _median_ms(lambda: scipy_trust_constr(problem), max(3, args.reps // 5))
        report["scipy_trust_constr_ms"] = ms
        report["costs"]["scipy_trust_constr"] = c
        report["iterations"]["scipy_trust_constr"] = nit
        ms, (c, nit) = _median_ms(lambda: scipy_trust_constr(problem, gauss_newton=True), max(3, args.reps // 5))
        report["scipy_trust_constr_gn_ms"] = ms
        report["costs"]["scipy_trust_constr_gn"] = c
        report["iterations"]["scipy_trust_constr_gn"] = nit
    ratios = {
        "numpy_free_over_free": report["numpy_free_ms"] / report["free_ms"],
        "scipy_lm_over_free": report["scipy_lm_ms"] / report["free_ms"],
        "projection_over_free": report["projection_ms"] / report["free_ms"],
    }
    if "explicit_ms" in report:
        ratios["explicit_over_free"] = report["explicit_ms"] / report["free_ms"]
        ratios["explicit_free_over_free"] = report["explicit_free_ms"] / report["free_ms"]
        ratios["scipy_trust_constr_over_explicit"] = report["scipy_trust_constr_ms"] / report["explicit_ms"]
        ratios["scipy_trust_constr_gn_over_explicit"] = report["scipy_trust_constr_gn_ms"] / report["explicit_ms"]
    report["ratios"] = ratios
    report["shared_path"] = shared_path(problem)
    report["calibrate_phases_ms"] = calibrate_phases()
    report["study_trial_ms"] = study_trial_phases(max(2, args.reps // 4))
    report["design"] = design_timing(nominal, max(1, args.reps // 10))
    report["position_only"] = position_only(nominal, actual, args.reps, args.seed)
    report["cold_start"] = cold_start()
    report["crawl"] = crawl()
    report["import_cli_cpu_s"] = cli_import_s()
    if not args.no_memory:
        report["memory"] = memory()
    if args.scaling:
        report["scaling"] = scaling()
    if args.against:
        report["against"] = against(args.against)
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"6-DoF robot, {args.poses} noisy poses, median of {args.reps} runs")
    print(f"{'solver':<22} {'ms':>9} {'cost':>12} {'iterations':>11}  (scipy_lm: function evaluations)")
    for key in report["costs"]:
        print(f"{key:<22} {report[key + '_ms']:9.2f} {report['costs'][key]:12.6f} {report['iterations'][key]:>11}")
    for k, v in ratios.items():
        print(f"{k:<34} {v:7.2f}")
    print("whole calibrate call (gate, solve, verdict, relation tests), ms:")
    for k, v in report["calibrate_ms"].items():
        print(f"  {k:<20} {v:9.2f}")
    if "scaling" in report:
        print("scaling (one calibration, fresh process): poses, ms, peak MB the call allocates (numpy)")
        for method, rows in report["scaling"].items():
            cells = ", ".join(f"{r['poses']}: {r['ms']:.0f} ms {r['peak_mb']:.0f} MB" for r in rows)
            print(f"  {method:<12} {cells}")
    print("30 poses, whole calibrate call: full poses against positions only (ms, iterations, verdict)")
    for name, v in report["position_only"].items():
        print(
            f"  {name:<12} full {v['full_ms']:7.2f} ms {v['full_iterations']:3d} it {v['full_verdict']:<8}"
            f"  position-only {v['position_only_ms']:7.2f} ms {v['position_only_iterations']:3d} it "
            f"{v['position_only_verdict']}"
        )
    sp = report["shared_path"]
    print(
        f"free solve {sp['free_ms']:.2f} ms, of which {sp['shared_ms']:.2f} in the calls scipy_lm makes too "
        f"(model update, kernel blocks); scipy_lm {sp['scipy_lm_ms']:.2f} ms: scipy_lm / free would be "
        f"{sp['scipy_lm_over_shared']:.2f} were the free method's own Python free"
    )
    cp = report["calibrate_phases_ms"]
    print(
        "calibrate(free) of 100 poses, ms: "
        + ", ".join(f"{k} {v:.1f}" for k, v in cp.items() if k != "total")
        + f"; total {cp['total']:.1f}"
    )
    st = report["study_trial_ms"]
    print(
        "fig4 trial, ms: "
        + ", ".join(f"{k} {v:.1f}" for k, v in st.items() if k != "total")
        + f"; total {st['total']:.1f}"
    )
    if "against" in report:
        a = report["against"]
        for what, label in (
            ("calibrate", "whole calibrate(free), 100 poses"),
            ("calibrate_read", "the same, its cross_validation read"),
            ("trial", "fig4 trial"),
        ):
            v = a[what]
            old = ", ".join(f"{x:.1f}" for x in v["old_ms"])
            new = ", ".join(f"{x:.1f}" for x in v["new_ms"])
            print(
                f"{label}: {v['new_over_old']:.2f} of {a['commit']}'s (CPU ms, alternated: this tree {new} against "
                f"{a['commit']} {old})"
            )
    if report["compiled_kernel"]:
        print(f"compiled kernel of this structure built or loaded in {report['kernel_build_s']:.1f} s")
    else:
        print("no compiled kernel (no compiler, or CASADICAL_NUMPY_KERNELS set): every timing is the numpy path's")
    print("positions-only crawl case, 10 draws: iterations (cost against a tight solve by the method, worst)")
    for name, rows in report["crawl"].items():
        its = " ".join(str(r["iterations"]) for r in rows)
        worst = max(abs(r["cost_ratio"] - 1) for r in rows)
        verdicts = sorted({r["verdict"] for r in rows})
        print(f"  {name:<12} {its}  (max {max(r['iterations'] for r in rows)}; cost within {worst:.1e}; {verdicts})")
    print(f"import casadical.cli: {report['import_cli_cpu_s']:.3f} s CPU beyond a bare interpreter")
    if "memory" in report:
        lib, cli = report["memory"]["library"], report["memory"]["cli"]
        print(
            f"peak memory: library calibrate(free) of {lib['poses']} poses {lib['kb_per_pose']:.2f} KB a pose "
            f"(tracemalloc, {lib['s']:.1f} s, {lib['verdict']}); casadical calibrate of {cli['poses']} poses "
            f"{cli['kb_per_pose']:.2f} KB a pose (peak RSS {cli['rss_kb'] / 1e6:.2f} GB, {cli['s']:.0f} s)"
        )
    cs = report["cold_start"]
    print(
        f"cold start, first explicit calibrate with an empty cache: {cs['background']['first_s']:.2f} s "
        f"(compiled solver in use {cs['background']['compiled_after_s']:.1f} s later, then "
        f"{1000 * cs['background']['next_s']:.0f} ms); waiting for the compiler: {cs['wait']['first_s']:.2f} s; "
        f"import {cs['background']['import_s']:.2f} s"
    )
    d = report["design"]
    print(
        f"pose design from {d['candidates']} candidates: information {d['space_ms']:.0f} ms; D-optimal "
        f"30 poses {d['select_30_ms']:.0f} ms, 100 poses {d['select_100_ms']:.0f} ms"
    )


if __name__ == "__main__":
    main()
