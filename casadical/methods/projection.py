"""The projection method: a free step, then the nearest model that keeps the relations
(in the projection metric), at every iteration.

The paper leaves open what "project" means; here it is
:func:`casadical.kinematics.relations.project_onto_relations`: the smallest change of the joint
twists in ``|dv|^2 + (1000 mm |domega|)^2`` (a unit direction's change weighed as a
displacement 1 m away) onto the set of models that keep the relations, tool and
transmission unchanged. The step is the free method's Gauss-Newton step. Step-and-project
is a fixed-point iteration, not a descent method: its fixed point is not the least-squares
optimum on the relations (the constrained and explicit methods find that), so the cost may
rise on the way and no covariance is reported. It stops when an iteration changes the
weighted residuals by less than ``step_tolerance`` (RMS, in units of the stated noise) and
returns the model it stopped at. Only a step that multiplies the cost by at least
``1 + divergence`` is retried with Marquardt damping.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from casadical.coordinates.jacobian import apply_step, free_basis, weighted_jacobian
from casadical.coordinates.modelset import held_basis, placed_in_gauge, restore_held
from casadical.errors import CalibrationError
from casadical.kinematics.constraints import project_onto_relations
from casadical.methods.lm import Outcome, damped_step
from casadical.problem import Problem, cost
from casadical.result import Solution


@dataclass(frozen=True)
class ProjectionOptions:
    """Stopping rules of the projection method."""

    max_iterations: int = 100
    step_tolerance: float = 1e-7
    divergence: float = 0.5


def solve(problem: Problem, options: ProjectionOptions | None = None) -> Solution:
    """Calibrate by the projection method."""
    if not problem.relations:
        raise CalibrationError("method projection: the model declares no relations to project onto")
    opts = options or ProjectionOptions()
    t0 = time.perf_counter()
    rels = problem.relations

    def evaluate(robot):
        basis = held_basis(robot, free_basis(robot, problem), problem.unknowns)
        r, J = weighted_jacobian(robot, problem, basis)
        return robot, basis, r, J, 0.5 * float(r @ r)

    def projected(robot):
        # a projection moves the held first axes too; where the instruments' unknown geometry
        # takes the robot's place (a gauge), the model is put back in it, or step-and-project
        # walks along the gauge without end (metres over a few hundred iterations, the
        # residuals changing by 1e-4 of the noise at each: no fixed point to stop at)
        out = project_onto_relations(robot, rels)
        return placed_in_gauge(out, problem.nominal, problem.hold, problem.unknowns) if gauge else out

    gauge = problem.data.contacts_only
    robot, basis, r, J, c = evaluate(projected(problem.nominal))
    c0 = cost(problem.nominal, problem)
    lam, it = 0.0, 0
    converged, status, message = False, "max_iterations", f"iteration limit {opts.max_iterations} reached"
    while it < opts.max_iterations:
        it += 1
        stepped = restore_held(apply_step(robot, basis, damped_step(J, r, lam)), problem.nominal, problem.hold)
        trial = evaluate(projected(stepped))
        if trial[4] > c * (1 + opts.divergence):
            lam = max(1e-4, 10 * lam)
            continue
        change = float(np.sqrt(np.mean((trial[2] - r) ** 2)))
        robot, basis, r, J, c = trial
        lam = lam / 10 if lam > 1e-8 else 0.0
        if change < opts.step_tolerance:
            converged, status = True, "converged"
            message = f"fixed point of step-and-project (the last iteration changed the residuals by {change:.2g})"
            break
    return Outcome(robot, it, converged, status, message, c0, c).solution("projection", t0, least_squares=False)
