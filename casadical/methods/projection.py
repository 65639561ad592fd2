"""The projection method: a free step, then the nearest model that keeps the relations
(in the metric of NOTES.md), at every iteration.

The paper leaves open what "project" means; here it is
:func:`casadical.relations.project_onto_relations`: the smallest change of the joint
twists in ``|dv|^2 + (1000 mm |domega|)^2`` onto the set of models that keep the declared
relations, tool and transmission unchanged. The step is the free method's Gauss-Newton
step. Step-and-project is a fixed-point iteration, not a descent method: near the free
optimum one step lands on it and the projection of that point is the fixed point (the
projection of the free solution), and where the iteration circles, it circles there. So it
stops when ``stall_iterations`` iterations in a row have not lowered the best cost by the
relative ``cost_tolerance``, and returns the best model it met. Only a step that at least
multiplies the cost by ``1 + divergence`` is retried with Marquardt damping.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from casadical.errors import CalibrationError
from casadical.methods.adjoint import Outcome, apply_step, damped_step, make_result, weighted_jacobian
from casadical.methods.free import free_basis
from casadical.problem import Problem, cost
from casadical.relations import project_onto_relations
from casadical.result import Result


@dataclass(frozen=True)
class ProjectionOptions:
    """Stopping rules of the projection method."""

    max_iterations: int = 100
    cost_tolerance: float = 1e-9
    stall_iterations: int = 3
    divergence: float = 0.5


def solve(problem: Problem, options: ProjectionOptions | None = None) -> Result:
    """Calibrate by the projection method."""
    if not problem.relations:
        raise CalibrationError("method projection: the model declares no relations to project onto")
    opts = options or ProjectionOptions()
    t0 = time.perf_counter()
    rels = problem.relations

    def evaluate(robot):
        basis = free_basis(robot, problem)
        r, J = weighted_jacobian(robot, problem, basis)
        return robot, basis, r, J, 0.5 * float(r @ r)

    robot, basis, r, J, c = evaluate(project_onto_relations(problem.nominal, rels))
    c0 = cost(problem.nominal, problem)
    best = (robot, basis, r, J, c)
    lam, stall, it = 0.0, 0, 0
    converged, status, message = False, "max_iterations", f"iteration limit {opts.max_iterations} reached"
    while it < opts.max_iterations:
        it += 1
        trial = evaluate(project_onto_relations(apply_step(robot, basis, damped_step(J, r, lam)), rels))
        if trial[4] > c * (1 + opts.divergence):
            lam = max(1e-4, 10 * lam)
            continue
        robot, basis, r, J, c = trial
        lam = lam / 10 if lam > 1e-8 else 0.0
        if c < best[4] * (1 - opts.cost_tolerance):
            best, stall = trial, 0
        else:
            stall += 1
        if stall >= opts.stall_iterations:
            converged, status = True, "converged"
            message = f"fixed point of step-and-project: {stall} iterations without a lower cost"
            break
    out = Outcome(best[0], it, converged, status, message, c0, best[4], best[2], best[3], best[1].names)
    return make_result("projection", problem, out, t0)
