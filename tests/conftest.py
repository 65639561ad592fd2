"""Shared fixtures: the paper's robots from problems/, and random robots."""

from __future__ import annotations

import io
import logging
import subprocess
import sys
import warnings
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from casadical.data.measurements import Measurements, NoiseModel, sample_configurations, simulate
from casadical.io import load_robot
from casadical.kinematics.lie import twist_from_line
from casadical.kinematics.model import Joint, Robot

# property tests draw the same examples on every run (reproducible CI, like fixed seeds)
settings.register_profile("casadical", derandomize=True, deadline=None)
settings.load_profile("casadical")

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
PAPER_FILES = [f"{r}_{m}" for r in ("robot6", "scara") for m in ("nominal", "strict", "relax")]


def load_problem(name: str) -> Robot:
    """A problem file by stem, with the relax files' relation warnings silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_robot(PROBLEMS / f"{name}.toml")


@pytest.fixture(params=PAPER_FILES)
def paper_robot(request: pytest.FixtureRequest) -> Robot:
    return load_problem(request.param)


def random_robot(rng: np.random.Generator, types: list[str] | None = None, n: int | None = None) -> Robot:
    """A robot with random axes, tool and mix of joint types."""
    if types is None:
        n = n or int(rng.integers(1, 9))
        types = list(rng.choice(["revolute", "prismatic", "screw"], size=n, p=[0.6, 0.2, 0.2]))
    joints = []
    for t in types:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if t == "prismatic":
            joints.append(Joint("prismatic", np.concatenate([d, np.zeros(3)]), (-100.0, 100.0)))
        else:
            h = float(rng.uniform(-5, 5)) if t == "screw" else 0.0
            joints.append(Joint(t, twist_from_line(d, rng.uniform(-500, 500, 3), h), (-np.pi, np.pi), h))
    tool = np.eye(4)
    tool[:3, 3] = rng.uniform(-500, 500, 3)
    return Robot(tuple(joints), tool)


def run_cli(*args: object) -> subprocess.CompletedProcess:
    """Run ``casadical ARGS`` through the console script's entry point in this process,
    capturing its stdout, its stderr and its exit status (argparse's exits included); a
    fresh interpreter costs more than most commands (see :func:`run_cli_process`)."""
    from casadical.cli import main

    out, err = io.StringIO(), io.StringIO()
    log = logging.getLogger("casadical")
    handlers, level = list(log.handlers), log.level
    log.handlers.clear()  # main() adds its stderr handler, bound to this call's stderr
    try:
        with redirect_stdout(out), redirect_stderr(err):
            try:
                code = main([str(a) for a in args])
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else int(e.code is not None)
    finally:
        log.handlers[:] = handlers
        log.setLevel(level)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def run_cli_process(*args: object, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m casadical.cli ARGS`` in a fresh interpreter, capturing its output."""
    cmd = [sys.executable, "-m", "casadical.cli", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, env=env)


def measured(actual: Robot, n: int = 100, seed: int = 0, noise: NoiseModel | None = None) -> Measurements:
    """Measurements of ``actual`` at ``n`` random configurations (seeded)."""
    rng = np.random.default_rng(seed)
    return simulate(actual, sample_configurations(actual, n, rng), noise, rng)


def one_line_error(r: subprocess.CompletedProcess, *words: str) -> None:
    """A command's bad-input exit: status 2, one line on stderr holding ``words``, no traceback."""
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    for w in words:
        assert w in r.stderr, r.stderr


def max_error(actual: Robot, model: Robot, seed: int = 99, poses: int = 500) -> float:
    """The paper's metric of ``model`` against ``actual``: the largest tool-point error over
    ``poses`` random configurations (mm)."""
    from casadical.data.metrics import pose_errors

    return float(pose_errors(actual, model, sample_configurations(actual, poses, np.random.default_rng(seed))).max())
