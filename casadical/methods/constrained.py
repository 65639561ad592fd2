"""The constrained method (paper Section III): a basis composed so that the declared
relations hold exactly at every iterate.

Rules, applied to the relations declared in the model (not to a robot's name):

* joints tied by parallel, perpendicular or coaxial relations form an angular group that
  shares one rotation about the origin (3 columns, eq. 25, 27, 32's ``B_r``); a joint in no
  such group has its own two rotations about normals through its axis (or through the
  common point of its position group);
* joints tied by intersecting, concurrent or coaxial relations form a position group that
  shares one translation (3 columns, eq. 31, 32's ``B_tq``); any other rotational joint has
  its own translation (3 columns, as ``B_ti`` of eq. 32); a prismatic joint has none;
* each perpendicular pair ``(i, j)``, ``i < j``, brings back the offset of joint ``i``
  (eq. 29), which turns the distal chain about axis ``i``; offsets that add no direction
  (such as eq. 32's ``delta theta_1``, covered by ``B_r``) are left out;
* the tool has its own 6 columns; ratios and couplings their own (eq. 47's ``I_5``).

The basis is checked where it is built: every column must keep every relation to first
order, and together they must reach every model that keeps the relations (the count of
:func:`casadical.coordinates.constrained.constrained_jacobian`). Where the rules fall short the
method stops with a message that names the relation and points to the explicit method.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from casadical.coordinates.constrained import constrained_jacobian
from casadical.coordinates.jacobian import (
    StepBasis,
    apply_step,
    axis_points,
    fill_tail,
    weighted_jacobian,
)
from casadical.data.measurements import Measurements, sample_configurations, simulate
from casadical.errors import CalibrationError, MethodLimit
from casadical.kinematics.constraints import Structure, UnionFind
from casadical.kinematics.lie import normals_of
from casadical.kinematics.model import Relation, Robot
from casadical.kinematics.relations import common_point, relation_errors
from casadical.methods.lm import Options, levenberg_marquardt
from casadical.problem import Problem
from casadical.result import Solution

_ANGULAR = ("parallel", "perpendicular", "coaxial")
_POSITIONAL = ("intersecting", "concurrent", "coaxial")


def _groups(
    n: int, rels: tuple[Relation, ...], kinds: tuple[str, ...], robot: Robot, rotational_only: bool
) -> list[list[int]]:
    uf = UnionFind(n)
    for rel in rels:
        if rel.kind in kinds:
            js = [j for j in rel.joints if robot.joints[j].rotational or not rotational_only]
            for j in js[1:]:
                uf.union(js[0], j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(uf.find(i), []).append(i)
    return [g for g in groups.values() if len(g) > 1]


def _compose(robot: Robot, problem: Problem, offsets: tuple[int, ...]) -> StepBasis:
    rels = problem.relations or ()
    n = robot.n
    angular = _groups(n, rels, _ANGULAR, robot, False)
    positional = _groups(n, rels, _POSITIONAL, robot, True)
    in_ang = {j: g for g, members in enumerate(angular) for j in members}
    in_pos = {j: g for g, members in enumerate(positional) for j in members}
    pivot = axis_points(robot)
    centers = [common_point(robot, members) for members in positional]
    for g, members in enumerate(positional):
        for j in members:
            if j not in in_ang:
                pivot[j] = centers[g]
    for members in angular:
        # one rotation for the group, about a point of its own axes: the common point of a
        # position group one of them belongs to (so that rotating keeps that point), else
        # a point of its first rotational axis
        where = [in_pos[j] for j in members if j in in_pos]
        rotational = [j for j in members if robot.joints[j].rotational]
        c = centers[where[0]] if where else (axis_points(robot)[rotational[0]] if rotational else np.zeros(3))
        for j in members:
            pivot[j] = c
    cols: list[tuple[str, list[int], np.ndarray, str]] = []
    for g, members in enumerate(angular):
        for a, e in enumerate(np.eye(3)):
            cols.append(("rot", members, e, f"B_r{g + 1}.{'xyz'[a]}"))
    for i, j in enumerate(robot.joints):
        if i not in in_ang:
            for a, u in enumerate(normals_of(j.direction)):
                cols.append(("rot", [i], u, f"J{i + 1}.rot_n{a + 1}"))
    for g, members in enumerate(positional):
        for a, e in enumerate(np.eye(3)):
            cols.append(("trans", members, e, f"B_tq{g + 1}.{'xyz'[a]}"))
    for i, j in enumerate(robot.joints):
        if j.rotational and i not in in_pos:
            for a, e in enumerate(np.eye(3)):
                cols.append(("trans", [i], e, f"J{i + 1}.trans_{'xyz'[a]}"))
    tail = problem.unknowns.tail_columns(robot, offsets)
    b = StepBasis.empty(robot, len(cols) + len(tail), pivot)
    for c, (kind, members, u, name) in enumerate(cols):
        for m in members:
            (b.rot if kind == "rot" else b.trans)[m, :, c] = u
        b.names[c] = name
    fill_tail(b, len(cols), tail)
    return b


def _weighted_rank(robot: Robot, problem: Problem, basis: StepBasis, motor: np.ndarray) -> int:
    """Rank of the basis' weighted Jacobian on noise-free poses of ``robot`` itself."""
    probe = Problem(
        nominal=robot,
        data=simulate(robot, motor),
        noise=problem.noise,
        unknowns=problem.unknowns.replace(hold=frozenset()),
        relations=problem.relations,
    )
    _, J = weighted_jacobian(robot, probe, basis)
    d = np.linalg.norm(J, axis=0)
    live = d > 1e-12 * d.max()
    s = np.linalg.svd(J[:, live] / d[live], compute_uv=False)
    return int(np.sum(s > 1e-9 * s[0]))


def _check(robot: Robot, problem: Problem) -> tuple[int, ...]:
    """Offsets to use, after checking the rules against the relations (raises if they fail)."""
    rels = problem.relations or ()
    perp_offsets = sorted({min(r.joints) for r in rels if r.kind == "perpendicular"})
    basis = _compose(robot, problem, tuple(perp_offsets))
    before = relation_errors(robot, rels)
    # a finite step, so that a column keeping a relation to first order only (not a rigid
    # motion of the tied axes) shows at second order: 1e-6 against rounding at 1e-14
    eps = 1e-3
    bad_offsets = set()
    for c in range(basis.k):
        delta = np.zeros(basis.k)
        delta[c] = eps
        after = relation_errors(apply_step(robot, basis, delta), rels)
        for e0, e1 in zip(before, after):
            if abs(e1.angle_rad - e0.angle_rad) > 1e-11 or abs(e1.distance_mm - e0.distance_mm) > 1e-9:
                if basis.names[c].startswith("offset"):
                    bad_offsets.add(int(basis.names[c][6:]) - 1)
                    continue
                raise MethodLimit(
                    f"method constrained: relation {e0.relation.label()} is not kept by the basis rules "
                    f"(parameter {basis.names[c]} breaks it); {_USE_EXPLICIT}"
                )
    offsets = [i for i in perp_offsets if i not in bad_offsets]
    motor = sample_configurations(robot, 60, np.random.default_rng(12345))
    # leave out offsets that add no direction, as eq. 32 leaves out delta theta_1
    kept: list[int] = []
    rank = _weighted_rank(robot, problem, _compose(robot, problem, ()), motor)
    for i in offsets:
        r = _weighted_rank(robot, problem, _compose(robot, problem, tuple(kept + [i])), motor)
        if r > rank:
            kept.append(i)
            rank = r
    need = _needed(robot, problem, motor)
    if rank < need:
        culprit = _culprit(robot, problem, motor)
        which = f"relation {culprit.label()}" if culprit else "the relations " + ", ".join(r.label() for r in rels)
        raise MethodLimit(
            f"method constrained: the basis rules reach {rank} of the {need} directions that keep the relations; "
            f"they cannot keep {which}; {_USE_EXPLICIT}"
        )
    return tuple(kept)


_USE_EXPLICIT = "use the explicit method (--method explicit; method='explicit'), which keeps any relation set"


def _culprit(robot: Robot, problem: Problem, motor: np.ndarray) -> Relation | None:
    """The first relation without which the rules reach every direction the rest keep."""
    rels = tuple(problem.relations or ())
    for r in rels:
        rest = problem.replace(relations=tuple(x for x in rels if x is not r))
        offsets = tuple(sorted({min(x.joints) for x in rest.relations if x.kind == "perpendicular"}))
        rank = _weighted_rank(robot, rest, _compose(robot, rest, offsets), motor)
        if rank >= _needed(robot, rest, motor):
            return r
    return None


def _needed(robot: Robot, problem: Problem, motor: np.ndarray) -> int:
    """The directions that keep the problem's relations: the count a basis must reach."""
    return constrained_jacobian(robot, motor, problem.unknowns, relations=tuple(problem.relations or ())).dimension


_OFFSET_CACHE: dict[tuple, tuple[int, ...]] = {}


def _tool_only(data: Measurements) -> Measurements:
    return dataclasses.replace(data, target=np.full(data.n_poses, -1), target_names=())


def constrained_basis_offsets(robot: Robot, problem: Problem) -> tuple[int, ...]:
    """The offsets of the checked basis, cached per structure, options and geometry (a
    check at one geometry says nothing of another)."""
    key = (
        Structure.of(robot, problem.relations),
        problem.unknowns.replace(hold=frozenset()),
        robot.twists.tobytes(),
        robot.transmission.tobytes(),
        None if robot.compliance is None else tuple(robot.compliance.names),
    )
    if key not in _OFFSET_CACHE:
        # the rules concern the joints: check them on the tool alone, without compliance
        # (targets and compliance coefficients are free columns)
        rigid = problem.replace(data=_tool_only(problem.data), unknowns=problem.unknowns.replace(compliance=False))
        _OFFSET_CACHE[key] = _check(robot.replace(targets=(), compliance=None), rigid)
    return _OFFSET_CACHE[key]


def solve(problem: Problem, options: Options | None = None) -> Solution:
    """Calibrate by the constrained-basis method."""
    if not problem.relations:
        raise CalibrationError("method constrained: the model declares no relations (use method='free')")
    t0 = time.perf_counter()
    offsets = constrained_basis_offsets(problem.nominal, problem)
    out = levenberg_marquardt(problem, lambda r: _compose(r, problem, offsets), options=options or Options())
    return out.solution("constrained", t0)


def constrained_basis(robot: Robot, problem: Problem) -> StepBasis:
    """The checked constrained basis at ``robot`` (the one :func:`solve` iterates with)."""
    return _compose(robot, problem, constrained_basis_offsets(problem.nominal, problem))
