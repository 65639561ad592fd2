"""One trial of a study: draw data, calibrate by every method, verify. A pure function of
the study and the trial number, so results do not depend on who runs them or in which
order."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from casadical.calibration import calibrate
from casadical.errors import CalibrationError
from casadical.measurements import sample_configurations, simulate
from casadical.metrics import pose_errors
from casadical.model import Robot
from casadical.problem import Problem, cost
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
    return _ROBOTS[key]


def trial_data(config: StudyConfig, trial: int, model_index: int, actual: Robot, nominal: Robot):
    """Calibration data and verification configurations of one trial and actual model."""
    rng = trial_rng(config.seed, trial, model_index)
    motor = sample_configurations(nominal, config.calibration_poses, rng)
    data = simulate(actual, motor, config.noise, rng)
    verify = sample_configurations(nominal, config.verification_poses, rng)
    return data, verify


def run_trial(config: StudyConfig, trial: int) -> list[Row]:
    """All rows of one trial: for each actual model, the nominal model and every method,
    on the same data (a paired comparison)."""
    nominal, actuals = _robots(config)
    rows = []
    for k, (label, actual) in enumerate(actuals.items()):
        data, verify = trial_data(config, trial, k, actual, nominal)
        e = pose_errors(actual, nominal, verify)
        c = cost(nominal, Problem(nominal, data, config.noise))
        rows.append(Row(trial, label, "nominal", float(e.max()), float(e.mean()), True, 0, c, 0.0, "-"))
        reference = None
        # the free fit first: the other methods' relation tests are made against it
        for method in sorted(config.methods, key=lambda m: m != "free"):
            t0 = time.perf_counter()
            try:
                res = calibrate(
                    nominal,
                    data,
                    method,
                    noise=config.noise,
                    ratios=config.ratios,
                    pitch=config.pitch,
                    reference=reference,
                )
                if method == "free":
                    reference = res
            except CalibrationError as err:
                raise CalibrationError(f"study {config.name}: method {method} on {label}: {err}") from None
            dt = time.perf_counter() - t0
            e = pose_errors(actual, res.robot, verify)
            rows.append(
                Row(
                    trial,
                    label,
                    method,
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
