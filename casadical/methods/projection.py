"""The projection method: a free step, then the nearest model that keeps the relations
(in the metric of NOTES.md), at every iteration.

The paper leaves open what "project" means; here it is
:func:`casadical.relations.project_onto_relations`: the smallest change of the joint
twists in ``|dv|^2 + (1000 mm |domega|)^2`` onto the set of models that keep the declared
relations, tool and transmission unchanged. A trial step is accepted when the projected
model does not raise the cost by more than 1e-6 (relative); the loop stops at a fixed
point of step-and-project, when the cost changes by less than 1e-6 (relative) between
iterates. From near the free optimum, one Gauss-Newton step lands on it and the projection
of that point is the fixed point: the projection of the free solution, the paper's method.
"""

from __future__ import annotations

import time

from casadical.errors import CalibrationError
from casadical.methods.adjoint import Options, levenberg_marquardt, make_result
from casadical.methods.free import free_basis
from casadical.problem import Problem
from casadical.relations import project_onto_relations
from casadical.result import Result

DEFAULT_OPTIONS = Options(cost_tolerance=1e-6, accept_rise=1e-6)


def solve(problem: Problem, options: Options | None = None) -> Result:
    """Calibrate by the projection method."""
    if not problem.relations:
        raise CalibrationError("method projection: the model declares no relations to project onto")
    t0 = time.perf_counter()
    rels = problem.relations
    out = levenberg_marquardt(
        problem,
        lambda r: free_basis(r, problem),
        after_step=lambda r: project_onto_relations(r, rels),
        options=options or DEFAULT_OPTIONS,
    )
    return make_result("projection", problem, out, t0)
