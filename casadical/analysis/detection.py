"""Relations found from a model's geometry: which parallel, perpendicular, intersecting,
coaxial and concurrent relations its axes keep, reduced to an independent set.

A relation between joint axes counts only if it is *structural*: it holds at home and at
random configurations of the joints in between (equivalently, between the current axes at
random configurations). An iiwa's axes 1 and 3 are coaxial at home, but joint 2 turns axis
3 away, and an encoder offset of joint 2 would break it: that is no relation to keep. Its
axes 1, 2 and 3 meet in one point at every configuration: that is one.
"""

from __future__ import annotations

import warnings
from itertools import combinations

import numpy as np
from numpy.typing import NDArray

from casadical.coordinates.modelset import independent_relations
from casadical.kinematics.constraints import UnionFind, project_onto_relations
from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist
from casadical.kinematics.model import Relation, Robot
from casadical.kinematics.relations import relation_errors

MAX_DETECT_JOINTS = 24
"""The longest chain whose relations are found: finding an independent set rebuilds the
constraint set once per relation, work that grows with the square of the chain (a
30-joint chain 8 s, 60 joints 33 s and 1.1 GB, 200 joints out of memory). Real arms have
at most a dozen joints; a longer chain is taken without relations, with a warning."""

SAMPLES = 6
"""Random configurations (besides home) at which a relation must hold."""


def _current_axes(robot: Robot, q: NDArray[np.float64]) -> Robot:
    """The robot whose home axes are ``robot``'s axes at joint values ``q``."""
    tw = robot.twists.copy()
    g = np.eye(4)
    for i in range(robot.n):
        tw[i] = adjoint_from_transform(g) @ robot.twists[i]
        g = g @ transform_from_twist(robot.twists[i] * q[i])
    return robot.with_twists(tw)


def _configurations(robot: Robot, seed: int) -> list[Robot]:
    rng = np.random.default_rng(seed)
    r = robot.ranges
    qs = [np.zeros(robot.n)] + [rng.uniform(r[:, 0], r[:, 1]) for _ in range(SAMPLES)]
    return [_current_axes(robot, q) for q in qs]


def _holds(poses: list[Robot], rel: Relation, tol: tuple[float, float]) -> bool:
    return all(not e.broken(tol) for p in poses for e in relation_errors(p, (rel,)))


def detect_relations(
    robot: Robot, angle_tol: float = 1e-6, distance_tol: float = 1e-4, seed: int = 0
) -> tuple[list[Relation], list[Relation]]:
    """The structural relations of a model's geometry within the tolerances.

    Parameters
    ----------
    robot : Robot
    angle_tol : float
        rad.
    distance_tol : float
        mm.

    Returns
    -------
    relations : list of Relation
        An independent set: none is implied by the others.
    implied : list of Relation
        Relations that hold too but follow from ``relations``.
    """
    if robot.n > MAX_DETECT_JOINTS:
        warnings.warn(
            f"relations: a chain of {robot.n} joints; relations are found for chains of at most {MAX_DETECT_JOINTS} "
            "(the work grows with the square of the chain): this one is taken without relations (declare them in a "
            "TOML model to keep them)",
            stacklevel=2,
        )
        return [], []
    tol = (angle_tol, distance_tol)
    poses = _configurations(robot, seed)
    rot = [j.rotational for j in robot.joints]
    pairs = list(combinations(range(robot.n), 2))
    parallel = [p for p in pairs if _holds(poses, Relation("parallel", p), tol)]
    perpendicular = [p for p in pairs if _holds(poses, Relation("perpendicular", p), tol)]
    coaxial = [p for p in parallel if rot[p[0]] and rot[p[1]] and _holds(poses, Relation("coaxial", p), tol)]
    meeting = [
        p
        for p in pairs
        if rot[p[0]] and rot[p[1]] and p not in parallel and _holds(poses, Relation("intersecting", p), tol)
    ]
    found: list[Relation] = []
    for kind, links in (("coaxial", coaxial), ("parallel", parallel)):
        uf = UnionFind(robot.n)
        for a, b in links:
            uf.union(a, b)
        groups: dict[int, list[int]] = {}
        for i in range(robot.n):
            groups.setdefault(uf.find(i), []).append(i)
        found += [Relation(kind, tuple(g)) for g in groups.values() if len(g) > 1]  # type: ignore[arg-type]
    # concurrent groups: the largest sets of pairwise meeting axes through one point
    concurrent: list[tuple[int, ...]] = []
    for a, b in meeting:
        group = [a, b]
        for c in range(robot.n):
            if c in group or not rot[c]:
                continue
            if all(tuple(sorted((c, m))) in meeting for m in group) and _holds(
                poses, Relation("concurrent", tuple(sorted(group + [c]))), tol
            ):
                group.append(c)
        g = tuple(sorted(group))
        if len(g) >= 3 and not any(set(g) <= set(h) for h in concurrent):
            concurrent = [h for h in concurrent if not set(h) <= set(g)] + [g]
    found += [Relation("concurrent", g) for g in concurrent]
    in_group = [set(g) for g in concurrent]
    found += [Relation("intersecting", p) for p in meeting if not any(set(p) <= g for g in in_group)]
    found += [Relation("perpendicular", p) for p in perpendicular]
    # the independent set, at the model made to keep them exactly (a tiny change)
    exact = project_onto_relations(robot, found)
    kept, implied = independent_relations(exact, found)
    return kept, implied
