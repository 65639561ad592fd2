"""The free method: Adjoint-error calibration with each joint's own basis (paper ref. [9]).

Per joint, the directions that move its axis (two rotations about normals through the axis
and two translations along them; two rotations for a prismatic joint), the tool's six,
and the ratios and couplings when asked. This removes the kernel of eq. 14, so the
Jacobian has full column rank 4r + 2t + 6 (+ ratios, couplings) on generic data.
"""

from __future__ import annotations

import time

import numpy as np

from casadical.coordinates.jacobian import StepBasis, free_basis, tip_pivots, weighted_jacobian
from casadical.kinematics.model import Robot
from casadical.methods.lm import Options, levenberg_marquardt
from casadical.problem import Problem
from casadical.result import Solution


def identifiable_offsets(problem: Problem) -> tuple[tuple[int, ...], list[int]]:
    """Offsets that add a direction beside the free basis on this data (none, in theory:
    eq. 7), and the ones left out."""
    base = free_basis(problem.nominal, problem)
    _, J0 = weighted_jacobian(problem.nominal, problem, base)
    rank0 = np.linalg.matrix_rank(J0 / np.linalg.norm(J0, axis=0), tol=1e-9 * np.sqrt(J0.shape[1]))
    keep, drop = [], []
    for i in range(problem.nominal.n):
        b = free_basis(problem.nominal, problem, tuple(keep) + (i,))
        _, J = weighted_jacobian(problem.nominal, problem, b)
        Js = J / np.where(np.linalg.norm(J, axis=0) > 0, np.linalg.norm(J, axis=0), 1.0)
        if np.linalg.matrix_rank(Js, tol=1e-9 * np.sqrt(J.shape[1])) > rank0 + len(keep):
            keep.append(i)
        else:
            drop.append(i)
    return tuple(keep), drop


def solve(problem: Problem, options: Options | None = None) -> Solution:
    """Calibrate by the free method."""
    t0 = time.perf_counter()
    offsets: tuple[int, ...] = ()
    note = ""
    if problem.unknowns.offsets:
        offsets, dropped = identifiable_offsets(problem)
        if dropped:
            note = (
                "; offsets "
                + ", ".join(str(i + 1) for i in dropped)
                + " depend on the Adjoint errors (eq. 7) and were not calibrated"
            )
    # the steps tilt an axis that passes by the tool point about the point nearest it: a
    # straight line of the chart along the direction the data scarcely see
    keep = np.array([any(nm.startswith(f"J{i + 1}.") for nm in problem.hold) for i in range(problem.nominal.n)])

    def basis_at(r: Robot) -> StepBasis:
        b = free_basis(r, problem, offsets)
        b.pivot[:] = tip_pivots(r, b.pivot, keep)  # a fresh basis: its own arrays
        return b

    out = levenberg_marquardt(problem, basis_at, options=options or Options())
    return out.solution("free", t0, note)
