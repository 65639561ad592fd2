"""One trial of a study: draw data, calibrate by every method, verify. A pure function of
the study and the trial number, so results do not depend on who runs them or in which
order."""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass

import numpy as np

from casadical.analysis.verdict import VerdictOptions
from casadical.calibration import calibrate
from casadical.coordinates import kernels
from casadical.data.measurements import sample_configurations, simulate
from casadical.data.metrics import tool_point_errors
from casadical.errors import CalibrationError
from casadical.kinematics.model import Robot
from casadical.problem import Problem, cost
from casadical.result import Result
from casadical.study.config import StudyConfig
from casadical.threads import single_blas_thread

ROW_FIELDS = ("trial", "model", "method", "max_mm", "mean_mm", "converged", "iterations", "cost", "time_s", "verdict")
"""Columns of the rows file; ``time_s`` is the only one that depends on the machine."""


@dataclass(frozen=True)
class Row:
    """One trial's outcome for one actual model and one method."""

    trial: int
    model: str
    method: str
    max_mm: float
    mean_mm: float
    converged: bool
    iterations: int
    cost: float
    time_s: float
    verdict: str = "ok"

    def key(self) -> tuple[int, str, str]:
        """Sort key: trial, model, method."""
        return (self.trial, self.model, self.method)


def trial_rng(seed: int, trial: int, model_index: int) -> np.random.Generator:
    """The random stream of one trial and actual model: derived from the study seed, so
    the same trial draws the same data wherever it runs."""
    return np.random.default_rng(np.random.SeedSequence([seed, trial, model_index]))


_ROBOTS: dict[tuple, tuple[Robot, dict[str, Robot]]] = {}


def _robots(config: StudyConfig) -> tuple[Robot, dict[str, Robot]]:
    # cached per process: a worker loads the model files once
    key = (config.nominal, tuple(config.actual.items()), config.ranges)
    if key not in _ROBOTS:
        _ROBOTS[key] = config.robots()
        # every trial in every worker on the same kernels, compiled now if not cached:
        # rows that do not depend on when a background build finished
        kernels.ensure(_ROBOTS[key][0])
    return _ROBOTS[key]


def trial_data(config: StudyConfig, trial: int, model_index: int, actual: Robot, nominal: Robot):
    """Calibration data and verification configurations of one trial and actual model."""
    rng = trial_rng(config.seed, trial, model_index)
    motor = sample_configurations(nominal, config.calibration_poses, rng)
    data = simulate(actual, motor, config.noise, rng)
    verify = sample_configurations(nominal, config.verification_poses, rng)
    return data, verify


_DESIGNS: dict[tuple, np.ndarray] = {}


def designed_configurations(config: StudyConfig, kind: str, k: int, method: str, nominal: Robot) -> np.ndarray:
    """The pose set ``kind:k`` chosen for ``method``'s model set (the relation-keeping one
    for the methods that keep relations), from the nominal model: a pure function of the
    study, cached per process."""
    from casadical.design import candidates, design_space, select

    constrained = method != "free"
    key = (config.nominal, config.ranges, config.seed, config.design_candidates, config.noise, kind, k, constrained)
    if key not in _DESIGNS:
        rng = np.random.default_rng(np.random.SeedSequence([config.seed, 7_000_001]))
        cand = candidates(nominal, config.design_candidates, rng)
        space = design_space(
            nominal,
            cand,
            noise=config.noise,
            constrained=constrained and bool(nominal.relations),
            unknowns=config.unknowns,
        )
        _DESIGNS[key] = cand[select(space, k, kind)]
    return _DESIGNS[key]


def _pose_set_data(config: StudyConfig, trial: int, k: int, actual: Robot, nominal: Robot, pose_set: str, method: str):
    """Calibration data of one pose set: random poses drawn anew, or the designed ones with
    the noise drawn anew (the same noise stream for every set of a trial)."""
    kind, _, size = pose_set.partition(":")
    tag = int.from_bytes(hashlib.sha256(pose_set.encode()).digest()[:4], "little")
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, trial, k, tag]))
    if kind == "random":
        motor = sample_configurations(nominal, int(size), rng)
    else:
        motor = designed_configurations(config, kind, int(size), method, nominal)
    return simulate(actual, motor, config.noise, rng)


STUDY_VERDICT = VerdictOptions(cross_validate="needed")
"""A trial's verdicts: cross-validated only where the verdict needs it (a fit above the
stated noise); the rows report no accuracy line, and the verdicts are the same."""


def run_trial(config: StudyConfig, trial: int) -> list[Row]:
    """All rows of one trial: for each actual model, the nominal model and every method,
    on the same data (a paired comparison); with pose sets, every method on every set."""
    nominal, actuals = _robots(config)
    rows = []
    for k, (label, actual) in enumerate(actuals.items()):
        data, verify = trial_data(config, trial, k, actual, nominal)
        truth = actual.forward_kinematics(verify)  # once per verification set
        e = tool_point_errors(truth, nominal, verify)
        c = cost(nominal, Problem(nominal=nominal, data=data, noise=config.noise))
        rows.append(Row(trial, label, "nominal", float(e.max()), float(e.mean()), True, 0, c, 0.0, "-"))
        for pose_set in config.pose_sets or ("",):
            rows += _method_rows(config, trial, k, label, actual, nominal, data, (verify, truth), pose_set)
    return rows


def _method_rows(config, trial, k, label, actual, nominal, data, verify, pose_set: str) -> list[Row]:  # noqa: PLR0913
    # verify: the verification configurations and the actual robot's poses at them
    rows = []
    references: dict[tuple[str, ...], Result] = {}  # the free fit of each set of unknowns
    # the free fits first: the other methods' relation tests are made against them
    for entry in sorted(config.methods, key=lambda m: config.spec(m)[0] != "free"):
        method, unknowns = config.spec(entry)
        if pose_set:
            data = _pose_set_data(config, trial, k, actual, nominal, pose_set, method)
            if method != "free" and not pose_set.startswith("random"):
                references.clear()  # the designed sets differ between the model sets
        name = f"{entry}@{pose_set}" if pose_set else entry
        t0 = time.perf_counter()
        try:
            res = calibrate(
                nominal,
                data,
                method,
                noise=config.noise,
                unknowns=unknowns,
                reference=references.get(unknowns.flags),
                verdict=STUDY_VERDICT,
            )
            if method == "free":
                # under the unknowns it solved for: a compliance the nested test does not
                # keep leaves the geometry's fit, no reference for a compliance fit
                references[res.unknowns.flags] = res
        except CalibrationError as err:
            raise CalibrationError(f"study {config.name}: method {entry} on {label}: {err}") from None
        dt = time.perf_counter() - t0
        e = tool_point_errors(verify[1], res.robot, verify[0])
        rows.append(
            Row(
                trial,
                label,
                name,
                float(e.max()),
                float(e.mean()),
                bool(res.converged),
                int(res.iterations),
                float(res.cost_final),
                dt,
                res.verdict,
            )
        )
    return rows


def run_trials(config: StudyConfig, trials: list[int]) -> list[Row]:
    """Rows of several trials (a worker's chunk), on one BLAS thread."""
    out: list[Row] = []
    with single_blas_thread():
        for t in trials:
            out += run_trial(config, t)
    return out
