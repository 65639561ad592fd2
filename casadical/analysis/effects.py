"""Where the error a calibrated model leaves comes from: its residuals tested against the
effects a user can act on.

Each effect is a joint-value error of a known shape, ``dq_j = sum_c a_c f_c(q)``, whose
columns in the weighted residuals are joint ``j``'s column times ``f_c`` per pose (as a
compliance coefficient's are): the gravity torques of joint ``j``'s lumped mass points
(:func:`casadical.kinematics.compliance.default_compliance`; a compliance the model lacks),
and ``sin q_j, cos q_j, sin 2 q_j, cos 2 q_j`` (a periodic error of a rotational joint:
gear or encoder eccentricity). The part of the columns the model's own directions cannot
take is what the effect could explain beyond the fit; its share of the residuals is tested
by the F test ``(d / q) / ((chi2 - d) / (dof - q))`` on ``q`` (its rank) and
``dof - q`` degrees of freedom. The effects are taken by forward selection: the one that
explains most beyond the model and the effects already taken, while it is significant
(Holm-adjusted over the effects left) and explains at least :data:`MIN_SHARE` of the
residuals: a joint's gravity torque and its periodic error overlap, and only the one the
residual follows more is named for the shared part.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import fdtrc

from casadical.coordinates.jacobian import free_basis, weighted_jacobian
from casadical.kinematics.compliance import default_compliance
from casadical.kinematics.model import Robot
from casadical.problem import Problem
from casadical.result import RelationTest

MIN_SHARE = 0.1
"""The smallest share of the residuals' chi-square an effect is named for."""


@dataclass(frozen=True)
class Effect:
    """One effect the residuals follow.

    Attributes
    ----------
    name : str
        What it is, in words ("joint 2's gravity torque").
    kind : {"gravity", "periodic"}
    joint : int
        1-based.
    share : float
        Fraction of the residuals' chi-square it explains beyond the fit.
    p_value : float
        Holm-adjusted over the effects tested.
    """

    name: str
    kind: str
    joint: int
    share: float
    p_value: float

    @property
    def hint(self) -> str:
        if self.kind == "gravity":
            return "a compliance model would help (calibrate --compliance)"
        return "a periodic joint error (gear or encoder eccentricity), which casadical's model does not have"

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "joint": self.joint, "share": self.share, "p_value": self.p_value}

    def line(self) -> str:
        return f"{self.name} ({100 * self.share:.0f} % of it, p = {self.p_value:.2g}): {self.hint}"


def _candidates(robot: Robot, problem: Problem) -> list[tuple[str, str, int, NDArray[np.float64]]]:
    """(name, kind, joint, regressors (N, c)) of every effect to test."""
    data = problem.data
    q = robot.commanded(data.motor)
    out = []
    if not problem.unknowns.compliance:
        c = default_compliance(robot.twists, robot.rotational, robot.tool, robot.ranges)
        tau = robot.replace(compliance=c).gravity_torques(q, data.payload)
        for j in c.joints:
            cols = [k for k, t in enumerate(c.terms) if t.joint == j]
            out.append((f"joint {j + 1}'s gravity torque", "gravity", j + 1, tau[:, cols]))
    for j, joint in enumerate(robot.joints):
        if joint.rotational and np.ptp(q[:, j]) > 0.1:
            x = q[:, j]
            f = np.column_stack([np.sin(x), np.cos(x), np.sin(2 * x), np.cos(2 * x)])
            out.append((f"joint {j + 1}'s angle (once and twice a turn)", "periodic", j + 1, f))
    return out


def _columns(problem: Problem, robot: Robot) -> dict[tuple[str, str, int], NDArray[np.float64]]:
    """Each effect's columns (6N, c) in the weighted residuals, unit-norm, keyed by
    (name, kind, joint)."""
    candidates = _candidates(robot, problem)
    if not candidates:
        return {}
    n, N = robot.n, problem.data.n_poses
    ob = free_basis(robot, problem, offsets=tuple(range(n)))
    _, Jo = weighted_jacobian(robot, problem, ob)
    joint_cols = Jo[:, ob.k - n :].reshape(N, 6, n)  # each joint's column: a unit joint-value change
    cols = {}
    for name, kind, joint, f in candidates:
        E = (joint_cols[:, :, joint - 1, None] * f[:, None, :]).reshape(6 * N, -1)
        norms = np.linalg.norm(E, axis=0)
        if np.any(norms > 0):
            cols[(name, kind, joint)] = E / np.where(norms > 0, norms, 1.0)
    return cols


def relations_beside_effects(
    problem: Problem,
    robot: Robot,
    J: NDArray[np.float64],
    r: NDArray[np.float64],
    T_set: NDArray[np.float64],
    T_free: NDArray[np.float64],
    test: RelationTest,
    alpha: float = 0.01,
) -> RelationTest:
    """The relation test ``test`` of the fit ``robot`` (weighted residuals ``r``, free-basis
    Jacobian ``J``, the method's model set ``T_set``, the free one ``T_free``) made again
    with the effects the free fit's residual follows in both models (linearised at the
    fit): a deflection that a small region of data shows as tilted axes is not the
    relations' fault. Unchanged where no effect is named."""
    m = problem.n_residuals
    A_free = J @ T_free
    p_free = int(np.linalg.matrix_rank(A_free / np.maximum(np.linalg.norm(A_free, axis=0), 1e-300), tol=1e-9))
    found = residual_effects(problem, robot, J, r, T_free, m - p_free, alpha)
    if not found:
        return test
    cols = _columns(problem, robot)
    E = np.column_stack([cols[(e.name, e.kind, e.joint)] for e in found])

    def left(A: NDArray[np.float64]) -> tuple[float, int]:
        M = np.column_stack([A / np.maximum(np.linalg.norm(A, axis=0), 1e-300), E])
        U, sv, _ = np.linalg.svd(M, full_matrices=False)
        rank = int(np.sum(sv > 1e-9 * sv[0]))
        return float(r @ r) - float(np.sum((U[:, :rank].T @ r) ** 2)), rank

    c_set, _ = left(J @ T_set)
    c_free, rank_free = left(A_free)
    nu = m - rank_free
    if nu <= 0 or test.dof <= 0:
        return test
    lr = max(c_set - c_free, 0.0)
    p = float(fdtrc(test.dof, nu, lr / test.dof / max(c_free / nu, 1e-300)))
    names = tuple(e.name for e in found)
    return dataclasses.replace(test, p_value_with_effects=p, explained_by=names if p >= alpha else ())


def _residual_whitening(rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """A (6, 6) block-diagonal map that makes the position and the orientation residuals'
    own 3 x 3 covariances multiples of the identity (their mean variance kept); the
    identity for a block that is all zero (positions only) or singular."""
    W = np.eye(6)
    for blk in (slice(0, 3), slice(3, 6)):
        x = rows[:, blk]
        S = x.T @ x / max(len(x), 1)
        w, V = np.linalg.eigh(S)
        if not x.size or w.min() <= 1e-12 * max(float(w.max()), 1e-300):
            continue
        W[blk, blk] = (V * np.sqrt(w.mean() / w)) @ V.T
    return W


def residual_effects(
    problem: Problem,
    robot: Robot,
    J: NDArray[np.float64],
    r: NDArray[np.float64],
    T: NDArray[np.float64],
    dof: int,
    alpha: float = 0.01,
) -> list[Effect]:
    """The effects (module docstring) the residuals ``r`` (6N, weighted) of the fit
    ``robot`` follow, beyond the model set ``T`` of its free-basis Jacobian ``J``."""
    N = problem.data.n_poses
    if dof <= 1:
        return []
    cols = _columns(problem, robot)
    if not cols:
        return []
    # the F tests assume residual components of one variance: where the residuals' own
    # per-axis spread differs (an instrument noisier along one axis than stated), they are
    # whitened by it first, so that an effect loading that axis is not named for its noise
    W = _residual_whitening(r.reshape(N, 6))
    r = (r.reshape(N, 6) @ W.T).reshape(-1)
    J = np.einsum("ab,nbk->nak", W, J.reshape(N, 6, -1)).reshape(6 * N, -1)
    for key, E in cols.items():
        E = np.einsum("ab,nbk->nak", W, E.reshape(N, 6, -1)).reshape(6 * N, -1)
        cols[key] = E / np.maximum(np.linalg.norm(E, axis=0), 1e-300)
    A = J @ T
    s = np.linalg.norm(A, axis=0)
    live = s > 1e-12 * max(float(s.max(initial=0.0)), 1e-300)
    U = np.linalg.svd(A[:, live] / s[live], full_matrices=False)[0]
    r = r - U @ (U.T @ r)  # the fit in the whitened metric, to first order
    chi2 = float(r @ r)
    # forward selection: the effect that explains most beyond the model and the effects
    # already named, tested by F on what is left, Holm-adjusted over the effects not yet
    # taken (gravity torques and a joint's periodic error overlap: the one is not also
    # the other)
    out: list[Effect] = []
    explained, used = 0.0, 0
    while cols:
        best = None
        for key, E in cols.items():
            Eo = E - U @ (U.T @ E)
            Ue, se, _ = np.linalg.svd(Eo, full_matrices=False)
            q = int(np.sum(se > 1e-8 * max(se[0], 1e-300))) if se.size else 0
            if q == 0:
                continue
            d = float(np.sum((Ue[:, :q].T @ r) ** 2))
            if best is None or d > best[1]:
                best = (key, d, q, Ue[:, :q])
        if best is None:
            break
        key, d, q, Ue = best
        rest = chi2 - explained - d
        dof_rest = dof - used - q
        if dof_rest <= 0:
            break
        F = (d / q) / max(rest / dof_rest, 1e-300)
        p = min(1.0, len(cols) * float(fdtrc(q, dof_rest, F)))
        if p >= alpha or d / max(chi2, 1e-300) < MIN_SHARE:
            break
        out.append(Effect(key[0], key[1], key[2], d / max(chi2, 1e-300), p))
        U = np.column_stack([U, Ue])
        explained += d
        used += q
        del cols[key]
    return sorted(out, key=lambda e: -e.share)
