"""The set of robots that keep a set of relations, and the nearest robot on it.

:class:`ConstraintSet` writes the robots that keep the relations as variables ``x`` and
equality constraints ``h(x) = 0`` whose Jacobian has full row rank (LICQ): parallel and
coaxial axes share one direction variable (and coaxial ones one moment), axes through one
point share that point and have no moment of their own, and only perpendicularity,
intersection and the per-joint unit-norm and pitch conditions remain as rows. The explicit
method, the identifiability analysis and the model sets of the verdict use it, and
:func:`project_onto_relations` finds the nearest model on it in the projection metric.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from casadical.errors import CalibrationError
from casadical.kinematics.arrayfn import ArrayFunction
from casadical.kinematics.lie import cross
from casadical.kinematics.model import Relation, Robot
from casadical.kinematics.relations import common_point

DIRECTION_WEIGHT_MM = 1000.0
"""Length (mm) that turns a change of a unit direction into mm in the projection metric
``|dv|^2 + (1000 mm |d omega|)^2``."""


class UnionFind:
    """Disjoint sets of joints (the smallest index is a set's representative)."""

    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, a: int) -> int:
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


@dataclass(frozen=True)
class Structure:
    """What fixes the shape of a constraint set: joint types, pitches, relations, signs."""

    types: tuple[str, ...]
    pitches: tuple[float, ...]
    relations: tuple[Relation, ...]
    signs: tuple[float, ...]  # orientation of each direction relative to its group's first
    length_scale: float
    screw_pitch: tuple[bool, ...] = ()  # screw joints whose pitch is a variable (its value then 0 here)

    @staticmethod
    def of(robot: Robot, relations: Sequence[Relation] | None = None, screw_pitch: bool = False) -> Structure:
        """The structure of ``robot`` with its declared relations (or the ones given); a
        relation stated twice (the same kind and joints) counts once. ``screw_pitch``: the
        screw joints' pitches are variables (one structure for any pitch values)."""
        seen: set[tuple[str, frozenset[int]]] = set()
        rels_list = []
        for rel in robot.relations if relations is None else relations:
            key = (rel.kind, frozenset(rel.joints))
            if key not in seen:
                seen.add(key)
                rels_list.append(rel)
        rels = tuple(rels_list)
        uf = UnionFind(robot.n)
        for rel in rels:
            if rel.kind in ("parallel", "coaxial"):
                for j in rel.joints[1:]:
                    uf.union(rel.joints[0], j)
        signs = []
        for i, joint in enumerate(robot.joints):
            ref = robot.joints[uf.find(i)].direction
            signs.append(1.0 if np.dot(ref, joint.direction) >= 0 else -1.0)
        # a joint in two concurrent groups runs from the first group's point to the second's
        groups = [rel.joints for rel in rels if rel.kind == "concurrent"]
        for i in range(robot.n):
            mine = [g for g in groups if i in g]
            if len(mine) >= 2:
                chord = common_point(robot, mine[1]) - common_point(robot, mine[0])
                signs[i] = 1.0 if np.dot(robot.joints[i].direction, chord) >= 0 else -1.0
        scale = max(100.0, float(np.max(np.abs(robot.twists[:, :3]))))
        scale = float(10 ** np.round(np.log10(scale)))
        free = tuple(screw_pitch and t == "screw" for t in robot.types)
        pitches = tuple(0.0 if f else j.pitch for f, j in zip(free, robot.joints))
        return Structure(robot.types, pitches, rels, tuple(signs), scale, free)


class ConstraintSet:
    """The robots (joint twists) that keep a set of relations, as ``x`` and ``h(x) = 0``.

    Variables, in this order: one unit direction per parallel/coaxial group (3 each), one
    point per concurrent group (3 each, in units of ``length_scale`` mm), one moment per
    line that is neither in a concurrent group nor coaxial with an earlier line (3 each,
    scaled likewise). A joint in two concurrent groups (an iiwa's elbow axis through the
    shoulder and the wrist point) has no variable of its own: its axis is the line through
    the two points. Rows: ``|d|^2 = 1`` per direction group, ``omega . m = 0`` per free
    moment, ``omega_i . omega_j = 0`` per perpendicular pair, the reciprocal product of the
    lines per intersecting pair not already tied by a shared point or line.
    """

    def __init__(self, structure: Structure) -> None:
        self.structure = s = structure
        n = len(s.types)
        rot = [t != "prismatic" for t in s.types]
        uf_dir, uf_line = UnionFind(n), UnionFind(n)
        point_sets: dict[int, list[int]] = {}
        points: list[tuple[int, ...]] = []
        for k, rel in enumerate(s.relations):
            js = rel.joints
            if rel.kind in ("parallel", "coaxial"):
                for j in js[1:]:
                    uf_dir.union(js[0], j)
            if rel.kind == "coaxial":
                rj = [j for j in js if rot[j]]
                for j in rj[1:]:
                    uf_line.union(rj[0], j)
            if rel.kind == "concurrent":
                for j in js:
                    point_sets.setdefault(j, []).append(len(points))
                    if len(point_sets[j]) > 2:
                        raise CalibrationError(
                            f"relations[{k}] {rel.label()}: joint {j + 1} is in a third concurrent group; "
                            "an axis through three points is not supported (state two of the groups as one)"
                        )
                points.append(js)
        # joints whose axis is the line through two group points: no direction of their own
        self._through = {j: (ps[0], ps[1]) for j, ps in point_sets.items() if len(ps) == 2}
        for j in self._through:
            if (
                any(uf_dir.find(i) == uf_dir.find(j) for i in range(n) if i != j)
                or uf_line.find(j) != j
                or any(uf_line.find(i) == j for i in range(n) if i != j)
            ):
                raise CalibrationError(
                    f"joint {j + 1} is in two concurrent groups and also parallel or coaxial to another axis: "
                    "not supported"
                )
        point_of = {j: ps[0] for j, ps in point_sets.items()}
        self._points_of = {j: set(ps) for j, ps in point_sets.items()}
        dir_groups = sorted({uf_dir.find(i) for i in range(n) if i not in self._through})
        self._dir_index = {g: k for k, g in enumerate(dir_groups)}
        self._dir_of = [None if i in self._through else self._dir_index[uf_dir.find(i)] for i in range(n)]
        # a coaxial line group shares the point of any member in a concurrent group
        line_point: dict[int, int] = {}
        for j, p in point_of.items():
            root = uf_line.find(j)
            if root in line_point and line_point[root] != p:
                raise CalibrationError("a coaxial group spans two concurrent groups")
            line_point[root] = p
        moment_roots = sorted({uf_line.find(i) for i in range(n) if rot[i]} - set(line_point))
        self._line_root = [uf_line.find(i) for i in range(n)]
        self._line_point = line_point
        self.n_dir, self.n_point, self.n_moment = len(dir_groups), len(points), len(moment_roots)
        self._moment_index = {r: k for k, r in enumerate(moment_roots)}
        self._pitch_of = {i: k for k, i in enumerate(i for i, f in enumerate(s.screw_pitch) if f)}
        self.n_pitch = len(self._pitch_of)
        self.n_x = 3 * (self.n_dir + self.n_point + self.n_moment) + self.n_pitch
        self._rot = rot
        self._points = points
        for k, rel in enumerate(s.relations):
            if rel.kind == "perpendicular":
                a, b = rel.joints
                if self._dir_of[a] is not None and self._dir_of[a] == self._dir_of[b]:
                    raise CalibrationError(f"relations[{k}] {rel.label()}: the joints are also declared parallel")

    # offsets of the variable blocks
    def _d(self, x: ca.SX, g: int) -> ca.SX:
        return x[3 * g : 3 * g + 3]

    def _c(self, x: ca.SX, p: int) -> ca.SX:
        o = 3 * self.n_dir
        return x[o + 3 * p : o + 3 * p + 3] * self.structure.length_scale

    def _m(self, x: ca.SX, k: int) -> ca.SX:
        o = 3 * (self.n_dir + self.n_point)
        return x[o + 3 * k : o + 3 * k + 3] * self.structure.length_scale

    def _direction(self, x: ca.SX, i: int) -> ca.SX:
        if i in self._through:
            a, b = self._through[i]
            chord = self._c(x, b) - self._c(x, a)
            return self.structure.signs[i] * chord / ca.sqrt(ca.sumsqr(chord))
        return self.structure.signs[i] * self._d(x, self._dir_of[i])

    def _line_moment(self, x: ca.SX, i: int) -> ca.SX:
        root = self._line_root[i]
        w = self._direction(x, i)
        if root in self._line_point:
            return ca.cross(self._c(x, self._line_point[root]), w)
        m = self._m(x, self._moment_index[root])
        # a coaxial member with the opposite direction has the opposite moment
        return self.structure.signs[i] * self.structure.signs[root] * m

    def twists(self, x: ca.SX) -> ca.SX:
        """Joint twists as a 6 x n expression of ``x``."""
        cols = []
        for i, t in enumerate(self.structure.types):
            w = self._direction(x, i)
            if t == "prismatic":
                cols.append(ca.vertcat(w, ca.SX.zeros(3)))
            else:
                cols.append(ca.vertcat(self._line_moment(x, i) + self._pitch(x, i) * w, w))
        return ca.horzcat(*cols)

    def _pitch(self, x: ca.SX, i: int) -> ca.SX | float:
        if i in self._pitch_of:  # a free pitch: the last variables, mm/rad
            return x[self.n_x - self.n_pitch + self._pitch_of[i]]
        return self.structure.pitches[i]

    def constraints(self, x: ca.SX) -> tuple[ca.SX, list[str]]:
        """The rows ``h(x)`` and a label for each."""
        rows, labels = [], []
        for g in range(self.n_dir):
            rows.append(ca.sumsqr(self._d(x, g)) - 1)
            labels.append(f"unit direction of group {g + 1}")
        for root, k in self._moment_index.items():
            w = self._direction(x, root)
            rows.append(ca.dot(w, self._m(x, k)) / self.structure.length_scale)
            labels.append(f"axis {root + 1} is a line (moment normal to direction)")
        for rel in self.structure.relations:
            a, b = rel.joints[:2]
            if rel.kind == "perpendicular":
                rows.append(ca.dot(self._direction(x, a), self._direction(x, b)))
                labels.append(rel.label())
            elif rel.kind == "intersecting":
                shared_point = bool(self._points_of.get(a, set()) & self._points_of.get(b, set())) or (
                    self._line_root[a] in self._line_point
                    and self._line_root[b] in self._line_point
                    and self._line_point[self._line_root[a]] == self._line_point[self._line_root[b]]
                )
                if shared_point or self._line_root[a] == self._line_root[b]:
                    continue
                wa, wb = self._direction(x, a), self._direction(x, b)
                ma, mb = self._line_moment(x, a), self._line_moment(x, b)
                rows.append((ca.dot(ma, wb) + ca.dot(mb, wa)) / self.structure.length_scale)
                labels.append(rel.label())
        return (ca.vertcat(*rows) if rows else ca.SX(0, 1)), labels

    def x_from_twists(self, twists: NDArray[np.float64]) -> NDArray[np.float64]:
        """A point of the variable space near the given twists (n, 6): the start of a
        projection or a solve. It keeps the relations only if the twists do."""
        s = self.structure
        L = s.length_scale
        rot = np.asarray(self._rot)
        x = np.zeros(self.n_x)
        v, w = twists[:, :3], twists[:, 3:]
        raw = np.where(rot[:, None], w, v)
        dirs = raw / np.sqrt(np.einsum("ij,ij->i", raw, raw))[:, None]
        ww = np.where(rot, np.einsum("ij,ij->i", w, w), 1.0)
        # the pitch of each rotational joint: the structure's, or (free) the twist's own
        pitch = np.array(s.pitches, dtype=float)
        free = list(self._pitch_of)
        if free:
            pitch[free] = np.einsum("ij,ij->i", v[free], w[free]) / ww[free]
            x[self.n_x - self.n_pitch :] = pitch[free]
        grouped = [i for i, g in enumerate(self._dir_of) if g is not None]
        if grouped:
            avg = np.zeros((self.n_dir, 3))
            np.add.at(avg, [self._dir_of[i] for i in grouped], np.asarray(s.signs)[grouped, None] * dirs[grouped])
            x[: 3 * self.n_dir] = (avg / np.sqrt(np.einsum("ij,ij->i", avg, avg))[:, None]).ravel()
        # the point of each rotational axis nearest the origin: cross(w, v - h w) / |w|^2
        q = np.where(rot[:, None], cross(w, v - pitch[:, None] * w), 0.0) / ww[:, None]
        if self._points:
            P = np.eye(3) - dirs[:, :, None] * dirs[:, None, :]  # projections across each axis
            Pq = np.einsum("nab,nb->na", P, q)
            o = 3 * self.n_dir
            for p, js in enumerate(self._points):  # the point nearest the group's lines
                x[o + 3 * p : o + 3 * p + 3] = np.linalg.solve(P[list(js)].sum(0), Pq[list(js)].sum(0)) / L
        if self._moment_index:
            roots = list(self._moment_index)
            d = np.asarray(s.signs)[roots, None] * x[: 3 * self.n_dir].reshape(-1, 3)[[self._dir_of[r] for r in roots]]
            o = 3 * (self.n_dir + self.n_point)
            x[o : o + 3 * len(roots)] = (cross(q[roots], d) / L).ravel()
        return x

    def row_rank(self, x: NDArray[np.float64], tol: float = 1e-9) -> tuple[int, int]:
        """(rank, number of rows) of the constraint Jacobian at ``x``."""
        Jh = constraint_arrays(self.structure)["Jh"](x)[0]
        if Jh.size == 0:
            return 0, 0
        sv = np.linalg.svd(Jh, compute_uv=False)
        return int(np.sum(sv > tol * max(1.0, sv[0]))), Jh.shape[0]


@lru_cache(maxsize=64)
def constraint_set(structure: Structure) -> ConstraintSet:
    """The (cached) constraint set of a structure."""
    return ConstraintSet(structure)


@lru_cache(maxsize=64)
def constraint_functions(structure: Structure) -> dict[str, ca.Function]:
    """CasADi Functions of a structure's constraint set: ``twists(x)`` and its Jacobian
    ``Jtw(x)`` (of the column-major 6 x n twists), the constraint Jacobian ``Jh(x)``, and
    the projection's residual and Jacobians ``proj(x, target)``."""
    cs = constraint_set(structure)
    x = ca.SX.sym("x", cs.n_x)
    n = len(structure.types)
    target = ca.SX.sym("target", 6, n)
    xi = cs.twists(x)
    h, _ = cs.constraints(x)
    # the projection metric, in units of length_scale so that the numbers stay near 1
    w = []
    for i, t in enumerate(structure.types):
        dv = xi[0:3, i] - target[0:3, i]
        dw = xi[3:6, i] - target[3:6, i]
        if t == "prismatic":  # its v is a direction: weigh it as one
            w += [dv * DIRECTION_WEIGHT_MM, dw * DIRECTION_WEIGHT_MM]
        else:
            w += [dv, dw * DIRECTION_WEIGHT_MM]
    r = ca.vertcat(*w) / structure.length_scale
    lam = ca.SX.sym("lam", h.shape[0])
    lagrangian = 0.5 * ca.sumsqr(r) + (ca.dot(lam, h) if h.shape[0] else 0)
    return {
        "lag_hess": ca.Function("lag_hess", [x, target, lam], [ca.hessian(lagrangian, x)[0]]),
        "twists": ca.Function("twists", [x], [xi]),
        "Jtw": ca.Function("Jtw", [x], [ca.jacobian(ca.vec(xi), x)]),
        "proj": ca.Function("proj", [x, target], [r, ca.jacobian(r, x), h, ca.jacobian(h, x)]),
        "Jh": ca.Function("Jh", [x], [ca.jacobian(h, x)]),
    }


@lru_cache(maxsize=64)
def constraint_arrays(structure: Structure) -> dict[str, ArrayFunction]:
    """:func:`constraint_functions` called on numpy arrays (no DM conversions), the same
    keys; each returns a tuple of dense arrays."""
    return {key: ArrayFunction(fn) for key, fn in constraint_functions(structure).items()}


def constrained_twists(structure: Structure, x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Twists (n, 6) of the point ``x`` of a structure's constraint set."""
    return constraint_arrays(structure)["twists"](x)[0].T


def project_onto_relations(
    robot: Robot,
    relations: Sequence[Relation] | None = None,
    *,
    target: NDArray[np.float64] | None = None,
    tol: float = 1e-13,
    max_iter: int = 100,
) -> Robot:
    """The nearest robot that keeps the relations and has valid joints.

    Minimises ``sum_i |dv_i|^2 + (1000 mm |d omega_i|)^2`` over the joint twists (the
    projection metric; a prismatic joint's direction is weighed like ``omega``) subject to
    the relations, by Gauss-Newton SQP on the equality-constrained least-squares problem.
    Tool and transmission are unchanged. ``target`` (n, 6) gives the twists to stay near
    when they are not ``robot``'s own (a printed column that is not yet a valid robot).

    Raises
    ------
    CalibrationError
        If the iteration does not converge.
    """
    structure = Structure.of(robot, relations)
    cs = constraint_set(structure)
    fns = constraint_arrays(structure)
    f = fns["proj"]
    target_twists = robot.twists if target is None else np.asarray(target, dtype=float)
    x = cs.x_from_twists(robot.twists)
    target = target_twists.T

    def evaluate(z: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        r, J, h, Jh = f(z, target)
        return r.ravel(), J, h.ravel(), Jh

    def merit(r: NDArray[np.float64], h: NDArray[np.float64], rho: float) -> float:
        return 0.5 * float(r @ r) + rho * float(np.abs(h).sum())

    lag_hess = fns["lag_hess"]
    r, J, h, Jh = evaluate(x)
    rho = 1.0
    lam = np.zeros(h.size)
    last = np.inf  # the previous full step's relative size
    for it in range(max_iter):
        m = h.size
        K = np.zeros((cs.n_x + m, cs.n_x + m))
        # SQP with the Lagrangian's Hessian (Gauss-Newton on the first step, before there
        # are multipliers): quadratic convergence also for far projections, where the
        # constraints' curvature matters
        H = J.T @ J
        if it > 0:
            H_exact = lag_hess(x, target, lam)[0]
            # only where the exact Hessian is positive definite on the constraints' tangent
            # space (else, far from the set, its step can lead astray): Gauss-Newton there
            if m:
                _, sv, Vt = np.linalg.svd(Jh)
                null = Vt[int(np.sum(sv > 1e-12 * max(sv[0], 1e-300))) :].T
            else:
                null = np.eye(cs.n_x)
            if null.size == 0 or np.linalg.eigvalsh(null.T @ H_exact @ null).min() > 0:
                H = H_exact
        K[: cs.n_x, : cs.n_x] = H
        K[: cs.n_x, cs.n_x :] = Jh.T
        K[cs.n_x :, : cs.n_x] = Jh
        rhs = -np.concatenate([J.T @ r, h])
        try:  # the KKT matrix is regular when the rows are independent (LICQ)
            sol = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
        step, lam = sol[: cs.n_x], sol[cs.n_x :]
        small = np.linalg.norm(step) <= 1e-6 * max(1.0, np.linalg.norm(x))
        # far from the set, backtrack on the l1 merit function; near it, take full steps
        # (quadratic convergence, no Maratos effect)
        rho = max(rho, 2.0 * float(np.abs(lam).max(initial=0.0)))
        alpha, phi0 = 1.0, merit(r, h, rho)
        while True:
            trial = evaluate(x + alpha * step)
            if small or merit(trial[0], trial[2], rho) < phi0 or alpha < 1e-8:
                break
            alpha /= 2
        x = x + alpha * step
        r, J, h, Jh = trial
        size = float(np.linalg.norm(alpha * step)) / max(1.0, float(np.linalg.norm(x)))
        # near the set Newton's steps shrink quadratically (s_next ~ s^3 / s_last^2): when
        # the last full step contracted strongly and the next one would be below the
        # tolerance, a change at rounding level, the iteration stops without taking it
        contracting = alpha == 1.0 and np.isfinite(last) and size <= 1e-3 * last
        if size <= tol or (contracting and size**3 <= tol * last**2):
            break
        last = size if alpha == 1.0 else np.inf
    if h.size and np.abs(h).max() > 1e-9:
        raise CalibrationError(
            f"projection onto the relations did not converge in {max_iter} iterations "
            f"(largest constraint residual {np.abs(h).max():.3g}); the relations may contradict each other"
        )
    return robot.with_twists(constrained_twists(structure, x))
