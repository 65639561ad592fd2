"""Statistics of a fit on its model set: the weighted free-basis Jacobian restricted to the
set (in column-scaled SVD form), the covariance, the Gauss-Newton-predicted optimum, and
the tests of kept relations against a free fit (likelihood ratio, per-relation Wald).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import chdtrc, fdtrc

from casadical.analysis.robust import DOWNWEIGHTED
from casadical.coordinates.jacobian import (
    CHUNK_POSES,
    free_basis,
    triangular_factor,
    weighted_jacobian,
    weighted_triangular,
)
from casadical.coordinates.modelset import joint_maps, model_set_basis
from casadical.kinematics.constraints import project_onto_relations
from casadical.kinematics.model import Robot
from casadical.kinematics.relations import relation_rank, relation_rows
from casadical.memo import Memo, content_digest
from casadical.problem import Problem
from casadical.result import RelationTest, Solution


def free_jacobian(robot: Robot, problem: Problem) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    return weighted_jacobian(robot, problem, free_basis(robot, problem))


def free_triangular(
    robot: Robot, problem: Problem
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The free basis' weighted residuals, ``R`` and ``Q^T r``, over blocks of poses (no
    Jacobian held: :func:`casadical.coordinates.jacobian.weighted_triangular`)."""
    return weighted_triangular(robot, problem, free_basis(robot, problem))


def triangular(J: NDArray[np.float64], r: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``R`` and ``Q^T r`` of a Jacobian the caller holds, block by block of rows
    (:func:`~casadical.coordinates.jacobian.triangular_factor`): nothing of its size is
    copied, and ``Q``, which every test here would only multiply once, is never formed."""
    rows = 6 * CHUNK_POSES
    return triangular_factor(((J[s : s + rows], r[s : s + rows]) for s in range(0, J.shape[0], rows)), J.shape[1])


@dataclass(frozen=True)
class SetFit:
    """A Jacobian restricted to a model set, in column-scaled SVD form.

    ``J`` may be the triangular factor ``R`` of ``J = Q R``: the singular values, the
    covariance and (for residuals ``Q^T r``) the predicted decrease are the same.
    """

    rank: int
    U: NDArray[np.float64]  # (rows, rank)
    W: NDArray[np.float64]  # (k, rank): coordinates of the set's identified directions, whitened

    @staticmethod
    def of(J: NDArray[np.float64], T: NDArray[np.float64]) -> SetFit:
        A = J @ T
        d = np.linalg.norm(A, axis=0)
        live = d > 1e-12 * max(d.max(initial=0.0), 1e-300)
        if not live.any():
            return SetFit(0, np.zeros((J.shape[0], 0)), np.zeros((T.shape[0], 0)))
        U, s, Vt = np.linalg.svd(A[:, live] / d[live], full_matrices=False)
        r = int(np.sum(s > 1e-9 * s[0]))
        # A (T_live D^-1 V S^-1) = U: W maps unit steps of U's directions to coordinates
        W = T[:, live] @ ((Vt[:r].T / d[live][:, None]) / s[:r])
        return SetFit(r, U[:, :r], W)

    def predicted_decrease(self, r: NDArray[np.float64]) -> float:
        """Cost decrease of the Gauss-Newton step in the set."""
        u = self.U.T @ r
        return 0.5 * float(u @ u)

    def covariance(self) -> NDArray[np.float64]:
        """``(J^T J)^+`` restricted to the set, in coordinates."""
        return self.W @ self.W.T


def predicted_cost(problem: Problem, robot: Robot, relations: tuple | None) -> float:
    """The cost one Gauss-Newton step from ``robot`` reaches in the models that keep
    ``relations`` (None: the free set): a cheap estimate of the optimum near ``robot``."""
    r, R, rq = free_triangular(robot, problem)
    fit = SetFit.of(R, model_set_basis(robot, relations, problem.unknowns))
    return 0.5 * float(r @ r) - fit.predicted_decrease(rq)


_PROMISES: Memo[tuple[Robot, float]] = Memo(8)


def projected_promise(problem: Problem, free_robot: Robot) -> tuple[Robot, float]:
    """The free fit ``free_robot`` projected onto the problem's relations, and the cost one
    Gauss-Newton step from there reaches in the models that keep them
    (:func:`predicted_cost`): where a relation-keeping fit that failed restarts. Remembered
    by content: every relation-keeping method of these data restarts from the same point.

    Raises
    ------
    CalibrationError
        Where the projection fails.
    """
    rels = tuple(problem.relations or ())

    def make() -> tuple[Robot, float]:
        restart = project_onto_relations(free_robot, rels)
        return restart, predicted_cost(problem, restart, rels)

    key = content_digest((problem, free_robot))
    return make() if key is None else _PROMISES.get(key, make)


def wald(free_robot: Robot, cov: NDArray[np.float64], rel) -> tuple[float, int] | None:
    """Wald statistic of one relation at the free fit: its residual rows ``h`` against
    their covariance ``G C G^T`` (``G`` by central differences of the twists, mapped to
    Adjoint-error coordinates), and its degrees of freedom."""
    h_of = relation_rows(free_robot, rel)
    tw0 = free_robot.twists
    h0 = h_of(tw0)
    maps = joint_maps(free_robot)[0]
    G = np.zeros((h0.size, cov.shape[0]))
    col = np.cumsum([0] + [m.shape[1] for m in maps])
    joints = sorted(set(rel.joints))
    # every +-e change of every component of the relation's twists, in one batch
    steps = 1e-5 * np.maximum(1.0, np.abs(tw0[joints]))  # (J, 6)
    batch = np.broadcast_to(tw0, (2, len(joints), 6) + tw0.shape).copy()
    for k, j in enumerate(joints):
        batch[0, k, :, j, :] += np.diag(steps[k])
        batch[1, k, :, j, :] -= np.diag(steps[k])
    h = h_of(batch)  # (2, J, 6, rows)
    for k, j in enumerate(joints):
        Gj = ((h[0, k] - h[1, k]) / (2 * steps[k][:, None])).T  # (rows, 6)
        G[:, col[j] : col[j + 1]] = Gj @ maps[j]
    # rows with no first-order effect (an axis' normal offset where the axes coincide)
    # carry only differencing noise: leave them out before the rows are normalised
    norms = np.linalg.norm(G, axis=1)
    live = norms > 1e-8 * max(norms.max(initial=0.0), 1e-300)
    G, h0 = G[live], h0[live]
    V = G @ cov @ G.T
    dsc = np.sqrt(np.clip(np.diag(V), 1e-300, None))
    w, U = np.linalg.eigh(V / np.outer(dsc, dsc))
    # the rows' own rank bounds the test's: directions beyond it are differencing noise
    keep = w > 1e-10 * max(w.max(initial=0.0), 1e-300)
    keep &= np.arange(w.size) >= w.size - relation_rank(free_robot, rel)
    if not keep.any():
        return None
    u = U[:, keep].T @ (h0 / dsc)
    return float(np.sum(u * u / w[keep])), int(keep.sum())


@dataclass(frozen=True, eq=False)
class Own:
    """The data's own equations at a model, in reduced form: the fit test's and, where the
    cost is weighted, the relation test's.

    Without a robust loss or repeats they are the cost's own residuals. A robust loss'
    set-aside rows (final weight below
    :data:`~casadical.analysis.robust.DOWNWEIGHTED`) are left out and the others count
    unweighted; the rows of a repeated configuration count as their mean, with the mean's
    variance (:class:`~casadical.problem.Repeats`).

    Attributes
    ----------
    R : ndarray, shape (k, k)
        Triangular factor of the equations' Jacobian in the Adjoint-error coordinates.
    rq : ndarray, shape (k,)
        ``Q^T e`` of the equations ``e``.
    chi2 : float
        ``|e|^2``.
    m : int
        Number of equations.
    rows : ndarray, shape (N, 6)
        Every row's own whitened residual (unweighted).
    """

    R: NDArray[np.float64]
    rq: NDArray[np.float64]
    chi2: float
    m: int
    rows: NDArray[np.float64]

    @staticmethod
    def of(robot: Robot, problem: Problem) -> Own:
        plain = problem.replace(weights=None, repeats=None)
        r, J = free_jacobian(robot, plain)
        data = problem.data
        k = J.shape[1]
        rows = r.reshape(-1, 6)
        counted = np.ones(data.n_poses, bool) if problem.weights is None else problem.weights >= DOWNWEIGHTED
        if problem.repeats is None or problem.repeats.excess:
            keep = np.repeat(counted, 6)
            e, Je = r[keep], J[keep]
            m = int(data.components[counted].sum()) - _instrument_unknowns(data)
        else:
            rep = problem.repeats
            present = np.bincount(rep.group[counted], minlength=rep.configurations) > 0
            scale = 1.0 / np.sqrt(rep.mean_variance()[present])[:, None]
            e = (rep.means(rows, counted)[present] * scale).reshape(-1)
            Je = (rep.means(J.reshape(-1, 6, k), counted)[present] * scale[:, :, None]).reshape(-1, k)
            comps = np.zeros(rep.configurations, int)
            np.maximum.at(comps, rep.group, data.components)
            m = int(comps[present].sum()) - _instrument_unknowns(data)
        R, eq = triangular(Je, e)
        return Own(R, eq, float(e @ e), m, rows)


def _instrument_unknowns(data) -> int:
    """The unknowns of the instruments' geometry (fitted with every model)."""
    return sum(i.unknowns for i, rows in zip(data.instruments, data.instrument_rows()) if rows.size)


_WALDS: Memo[dict[str, tuple[float, int]]] = Memo(8)


def free_walds(
    problem: Problem, free_robot: Robot, T_free: NDArray[np.float64], R_f: NDArray[np.float64] | None = None
) -> dict[str, tuple[float, int]]:
    """Each relation's Wald statistic and degrees of freedom at the free fit ``free_robot``
    (:func:`wald`, the covariance of ``R_f``, the free triangular factor there where None),
    by relation label. Remembered by content: every relation-keeping fit of these data
    tested against one free fit reads the same."""

    def make() -> dict[str, tuple[float, int]]:
        R = free_triangular(free_robot, problem)[1] if R_f is None else R_f
        cov = SetFit.of(R, T_free).covariance()
        return {rel.label(): one for rel in problem.relations or () if (one := wald(free_robot, cov, rel)) is not None}

    key = content_digest((problem, free_robot, T_free, R_f))
    return dict(make() if key is None else _WALDS.get(key, make))


def relation_test(
    problem: Problem,
    chi2: float,
    r: NDArray[np.float64],
    J: NDArray[np.float64],
    fit: SetFit,
    free_fit: Solution,
    alpha: float,
    own: Own | None = None,
    T_set: NDArray[np.float64] | None = None,
) -> tuple[RelationTest | None, float, str]:
    """The relation test, the free fit's sigma ratio, and a note when it cannot be done
    (``r``, ``J``: the method's residuals and Jacobian in the reduced form ``Q^T r``, ``R``;
    ``own``: the data's own equations at the method's model where the cost is weighted, and
    ``T_set`` the method's model set there)."""
    rels = tuple(problem.relations or ())
    m = problem.n_residuals
    T_free = model_set_basis(free_fit.robot, None, problem.unknowns)
    p_free = SetFit.of(J, T_free).rank
    if p_free < T_free.shape[1] or m <= p_free:
        return None, float("nan"), "the data do not determine a free fit, so the relations cannot be tested"
    if own is None:
        c_free = min(free_fit.cost_final, 0.5 * chi2)
        c_set = 0.5 * chi2 - fit.predicted_decrease(r)
    else:
        # a weighted cost (a robust loss, repeats): the likelihood ratio, the noise estimate and
        # the dof all from the data's own equations, each optimum one Gauss-Newton step from
        # the fits (the free one from either fit, whichever promises less)
        m = own.m
        at_free = Own.of(free_fit.robot, problem)
        c_free = min(
            0.5 * at_free.chi2 - SetFit.of(at_free.R, T_free).predicted_decrease(at_free.rq),
            0.5 * own.chi2 - SetFit.of(own.R, T_free).predicted_decrease(own.rq),
        )
        c_set = 0.5 * own.chi2 - SetFit.of(own.R, T_set).predicted_decrease(own.rq)
        if m <= p_free:
            return None, float("nan"), "the data do not determine a free fit, so the relations cannot be tested"
    s2 = max(2 * c_free / (m - p_free), 1e-12)  # a noise estimate at rounding level is no estimate
    q = p_free - fit.rank
    lr = max(2 * (c_set - c_free), 0.0)
    if q <= 0:
        return None, float(np.sqrt(s2)), "the relations fix no direction the data determine"
    p_f = float(fdtrc(q, m - p_free, lr / q / s2))
    per: dict[str, tuple[float, int, float, float]] = {}
    rejected: list[str] = []
    if p_f < alpha:
        # which relations: each one alone, by its Wald test at the free fit
        R_f = None if own is None else at_free.R
        raw = {
            label: (stat, dof, float(fdtrc(dof, m - p_free, stat / dof / s2)))
            for label, (stat, dof) in free_walds(problem, free_fit.robot, T_free, R_f).items()
        }
        # Holm's step-down correction, family-wise level alpha over the relations: the
        # i-th smallest p-value is multiplied by (n - i), and the adjusted values kept
        # increasing; a relation is rejected when its adjusted p-value is below alpha
        adjusted, running = {}, 0.0
        for i, k in enumerate(sorted(raw, key=lambda k: raw[k][2])):
            running = max(running, min(1.0, (len(raw) - i) * raw[k][2]))
            adjusted[k] = running
        per = {k: (*raw[k], adjusted[k]) for k in raw}
        rejected = [rel.label() for rel in rels if rel.label() in adjusted and adjusted[rel.label()] < alpha]
    test = RelationTest(
        statistic=lr,
        dof=q,
        p_value=p_f,
        chi2_p_value=float(chdtrc(q, lr)),
        per_relation=per,
        rejected=rejected,
        alpha=alpha,
    )
    return test, float(np.sqrt(s2)), ""


def holds_for_rank(
    names: list[str], J: NDArray[np.float64], hold: frozenset[str], from_start: bool = False
) -> list[str]:
    """Coordinates to hold, beside ``hold``, so that the weighted Jacobian ``J`` (k columns,
    or its triangular factor) determines every free coordinate: taken from the end (the
    tool, ratios and couplings before the joints; ``from_start``: the first joint's first),
    each one only where holding it loses no direction the data see."""
    eye = np.eye(len(names))
    keep = [k for k, nm in enumerate(names) if nm not in hold]
    rank = SetFit.of(J, eye[:, keep]).rank
    out: list[str] = []
    for c in list(keep) if from_start else reversed(list(keep)):
        if len(keep) <= rank:
            break
        trial = [k for k in keep if k != c]
        if SetFit.of(J, eye[:, trial]).rank == rank:
            keep = trial
            out.insert(0, names[c])
    return out
