"""Predicted accuracy from the Fisher information (Cramer-Rao bound).

For a method whose estimate is the maximum-likelihood model on its model set (free:
every valid robot; constrained and explicit: the robots that keep the relations), the
estimate is, to first order, the best model of that set for noise-free data (the actual
robot when it is in the set; otherwise a biased one) plus a Gaussian error with the
covariance ``(J^T J)^+`` of the weighted Jacobian there (the bound for an unbiased
estimator on that set). Sampling that error and computing the paper's metric for each
sample (to first order, :mod:`casadical.analysis.accuracy`: all samples in one product) predicts
the distribution of the per-trial max error. The projection method is no
maximum-likelihood estimator on any set, so it has no prediction. The prediction pools the
poses of the first few trials (the bias of a model set that misses the actual robot
depends on the poses).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from casadical.analysis.accuracy import sampled_max_errors
from casadical.analysis.fitstats import SetFit, free_triangular
from casadical.calibration import calibrate
from casadical.coordinates.jacobian import free_basis
from casadical.coordinates.modelset import model_set_basis
from casadical.data.measurements import simulate
from casadical.data.metrics import tool_point_errors
from casadical.problem import Problem
from casadical.study.config import StudyConfig
from casadical.study.trial import trial_data

PREDICTABLE = {"free": "free", "constrained": "explicit", "explicit": "explicit"}
"""The model set a method's estimate is the maximum-likelihood model of: free, or (by the
explicit method, for any relation set) the relation-keeping one."""


def predict(config: StudyConfig, samples: int = 400, trials: int = 4, seed: int = 0) -> dict[str, Any]:
    """Predicted per-trial max errors for each actual model and predictable method, from
    ``samples`` draws spread over the poses of the first ``trials`` trials."""
    nominal, actuals = config.robots()
    out: dict[str, Any] = {
        "models": {},
        "samples": samples,
        "trials": trials,
        "explanation": __doc__.split("\n\n")[1].replace("\n", " "),
    }
    rng = np.random.default_rng(seed)
    trials = max(1, min(trials, config.trials))
    for k, (label, actual) in enumerate(actuals.items()):
        out["models"][label] = {}
        cache: dict[str, dict[str, Any]] = {}
        for entry in config.methods:
            method, unknowns = config.spec(entry)
            kind = PREDICTABLE.get(method)
            if kind is None:
                continue
            key = (kind, unknowns.flags)
            if key not in cache:
                errs, biases = [], []
                for t in range(trials):
                    data, verify = trial_data(config, t, k, actual, nominal)
                    exact = simulate(actual, data.motor)  # noise-free poses: the estimator's limit
                    fit = calibrate(nominal, exact, kind, noise=config.noise, unknowns=unknowns)
                    center = fit.robot
                    # what the fit solved for: a compliance its nested test does not keep (an
                    # arm that does not deflect) is not in the model it returns
                    solved = unknowns.replace(**{f: False for f in unknowns.flags if f not in fit.unknowns.flags})
                    problem = Problem(
                        nominal=center,
                        data=data,
                        noise=config.noise,
                        unknowns=solved,
                        relations=nominal.relations,
                    )
                    # the covariance on the method's model set, in the free basis' coordinates
                    basis = free_basis(center, problem)
                    rels = None if kind == "free" else nominal.relations
                    T = model_set_basis(center, rels, solved)
                    cov = SetFit.of(free_triangular(center, problem)[1], T).covariance()
                    w, V = np.linalg.eigh(cov)
                    L = V * np.sqrt(np.clip(w, 0, None))
                    truth = actual.forward_kinematics(verify)  # once, not per sample
                    draws = rng.standard_normal((samples // trials, L.shape[1])).T  # the draws one by one
                    errs += list(sampled_max_errors(center, verify, basis, L, draws, truth))
                    biases.append(float(tool_point_errors(truth, center, verify).max()))
                cache[key] = {
                    "max_mm": errs,
                    "median_max_mm": float(np.median(errs)),
                    "mean_max_mm": float(np.mean(errs)),
                    "bias_max_mm": float(np.mean(biases)),
                }
            out["models"][label][entry] = cache[key]
    return out
