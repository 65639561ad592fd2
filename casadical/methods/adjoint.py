"""The machinery the paper's three methods share: a step basis, the weighted Jacobian of
the Adjoint-error model, the update of the robot, and a Levenberg-Marquardt loop.

A method is a rule that gives, at the current model, a :class:`StepBasis`: for each joint
the rotation ``omega_i`` (about a pivot ``c_i``) and translation ``t_i`` that a parameter
vector ``delta`` applies to it, plus tool, ratio, coupling and offset parts. The joint's
Adjoint error is ``eta_i = (c_i x omega_i + t_i, omega_i)`` to first order, and the update is
``xi_i <- Ad(exp((t_i, 0))) Ad(exp((c_i x omega_i, omega_i))) xi_i``: a rotation about the
pivot, then a translation, so that joints given the same rotation and translation move
rigidly together and keep their relations exactly, at every iterate.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.identifiability import cumulative_adjoints, tool_point_weighting
from casadical.lie import adjoint_from_transform, cross, so3_hat, so3_left_jacobian_inv, transform_from_twist
from casadical.model import Robot
from casadical.problem import Problem, weighted_residuals
from casadical.relations import relation_errors
from casadical.result import Result


@dataclass(frozen=True, eq=False)
class StepBasis:
    """How a parameter vector ``delta`` (length k) changes a robot.

    Attributes
    ----------
    rot, trans : ndarray, shape (n, 3, k)
        Rotation and translation of each joint's axis per unit of each parameter.
    pivot : ndarray, shape (n, 3)
        The point each joint's rotation is about.
    tool : ndarray, shape (6, k)
        Left update ``G <- exp(eta^) G``.
    ratio : ndarray, shape (n, k)
    coupling : ndarray, shape (c, k)
        Changes of the transmission's coupling terms (``robot.couplings`` order).
    offset : ndarray, shape (n, k)
        Joint offsets, absorbed into the geometry (the distal chain rotates about the axis).
    names : list of str
    """

    rot: NDArray[np.float64]
    trans: NDArray[np.float64]
    pivot: NDArray[np.float64]
    tool: NDArray[np.float64]
    ratio: NDArray[np.float64]
    coupling: NDArray[np.float64]
    offset: NDArray[np.float64]
    names: list[str]

    @property
    def k(self) -> int:
        """Number of parameters."""
        return len(self.names)

    @staticmethod
    def empty(robot: Robot, k: int, pivot: NDArray[np.float64]) -> StepBasis:
        n = robot.n
        return StepBasis(
            np.zeros((n, 3, k)),
            np.zeros((n, 3, k)),
            pivot,
            np.zeros((6, k)),
            np.zeros((n, k)),
            np.zeros((len(robot.couplings), k)),
            np.zeros((n, k)),
            [""] * k,
        )

    def adjoint_errors(self) -> NDArray[np.float64]:
        """``eta_i`` per unit parameter, shape (n, 6, k)."""
        v = np.einsum("nab,nbk->nak", so3_hat(self.pivot), self.rot) + self.trans
        return np.concatenate([v, self.rot], axis=1)


TOOL_NAMES = ("tool.vx", "tool.vy", "tool.vz", "tool.wx", "tool.wy", "tool.wz")


def tail_columns(robot: Robot, ratios: bool, couplings: bool, offsets: tuple[int, ...]) -> list[tuple[str, int, str]]:
    """The columns every basis ends with: tool (6), ratios, couplings, offsets, as
    (kind, index, name)."""
    cols = [("tool", a, name) for a, name in enumerate(TOOL_NAMES)]
    if ratios:
        cols += [("ratio", i, f"ratio{i + 1}") for i in range(robot.n)]
    if couplings:
        cols += [("coupling", c, f"coupling{i + 1},{j + 1}") for c, (i, j) in enumerate(robot.couplings)]
    return cols + [("offset", i, f"offset{i + 1}") for i in offsets]


def fill_tail(basis: StepBasis, start: int, cols: list[tuple[str, int, str]]) -> None:
    """Write :func:`tail_columns` into a basis from column ``start`` on."""
    target = {"tool": basis.tool, "ratio": basis.ratio, "coupling": basis.coupling, "offset": basis.offset}
    for c, (kind, i, name) in enumerate(cols, start=start):
        target[kind][i, c] = 1.0
        basis.names[c] = name


def axis_points(robot: Robot) -> NDArray[np.float64]:
    """Point of each axis nearest the origin (the origin for prismatic joints), (n, 3)."""
    out = np.zeros((robot.n, 3))
    for i, j in enumerate(robot.joints):
        if j.rotational:
            w = j.direction
            out[i] = cross(w, j.moment) / np.dot(w, w)
    return out


def apply_step(robot: Robot, basis: StepBasis, delta: NDArray[np.float64]) -> Robot:
    """The robot after the step ``delta``: valid joints by construction."""
    tw = robot.twists.copy()
    w = basis.rot @ delta  # (n, 3)
    t = basis.trans @ delta
    rot_twists = np.concatenate([cross(basis.pivot, w), w], 1)
    A = adjoint_from_transform(transform_from_twist(np.concatenate([t, np.zeros_like(t)], 1))) @ adjoint_from_transform(
        transform_from_twist(rot_twists)
    )
    tw = np.einsum("nab,nb->na", A, tw)
    tool = transform_from_twist(basis.tool @ delta) @ robot.tool
    C = robot.transmission.copy()
    C[np.diag_indices(robot.n)] += basis.ratio @ delta
    for (i, j), dc in zip(robot.couplings, basis.coupling @ delta):
        C[i, j] += dc
    off = basis.offset @ delta
    for i in np.flatnonzero(off):
        g = transform_from_twist(tw[i] * off[i])
        tw[i + 1 :] = tw[i + 1 :] @ adjoint_from_transform(g).T
        tool = g @ tool
    for i, j in enumerate(robot.joints):  # remove rounding drift of the per-joint invariants
        if j.rotational:
            tw[i, 3:] /= np.linalg.norm(tw[i, 3:])
            tw[i, :3] += (j.pitch - tw[i, :3] @ tw[i, 3:]) * tw[i, 3:]
        else:
            tw[i, :3] /= np.linalg.norm(tw[i, :3])
    return robot.with_twists(tw).replace(tool=tool, transmission=C)


def weighted_jacobian(
    robot: Robot, problem: Problem, basis: StepBasis
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted residuals (6N,) and their Jacobian (6N, k) with respect to ``delta``."""
    data = problem.data
    P, poses = cumulative_adjoints(robot, data.motor)
    r, phi = weighted_residuals(robot, data, problem.noise, poses)
    eta = basis.adjoint_errors()  # (n, 6, k)
    # sum_i (P_{i-1} - P_i) eta_i + P_n eta_tool, as one batched matmul
    Q = P[:-1] - P[1:]  # (n, N, 6, 6)
    J = (Q @ eta[:, None]).sum(0) + P[robot.n] @ basis.tool
    if basis.ratio.any() or basis.coupling.any() or basis.offset.any():
        q_rate = data.motor[:, :, None] * basis.ratio[None] + basis.offset[None]  # dq_i / d delta
        for (i, j), row in zip(robot.couplings, basis.coupling):
            q_rate[:, i] += data.motor[:, j, None] * row
        l = (P[:-1] @ robot.twists[:, None, :, None])[..., 0]  # (n, N, 6): P_{i-1} xi_i
        J += np.einsum("ina,nik->nak", l, q_rate)
    W = tool_point_weighting(poses, problem.noise)
    # exact derivative of log(R R_meas^T) under a left perturbation of R
    W[:, 3:, 3:] = so3_left_jacobian_inv(phi) / problem.noise.orientation_rad
    W[~data.has_orientation, 3:, :] = 0.0
    return r.reshape(-1), (W @ J).reshape(-1, basis.k)


@dataclass(frozen=True)
class Options:
    """Stopping rules and limits of the Levenberg-Marquardt loop.

    Attributes
    ----------
    max_iterations : int
    step_tolerance : float
        Stop when the scaled step is below this (relative to 1).
    cost_tolerance : float
        Stop when an accepted step changes the cost by less than this fraction.
    accept_rise : float
        Accept a step that raises the cost by at most this fraction (0: a descent
        method). The projection method, a fixed-point iteration, jitters at this level.
    """

    max_iterations: int = 100
    step_tolerance: float = 1e-10
    cost_tolerance: float = 1e-10
    accept_rise: float = 0.0


def damped_step(J: NDArray[np.float64], r: NDArray[np.float64], lam: float) -> NDArray[np.float64]:
    """Minimum-norm LM step ``-(J^T J + lam D)^+ J^T r`` with column scaling ``D``."""
    d = np.linalg.norm(J, axis=0)
    d = np.where(d > 1e-12 * max(d.max(), 1e-300), d, np.inf)  # a column with no effect gets no step
    Js = J / d
    H = Js.T @ Js
    g = Js.T @ r
    s, V = np.linalg.eigh(H)
    keep = s > 1e-12 * s.max()
    step = -(V[:, keep] @ ((V[:, keep].T @ g) / (s[keep] + lam)))
    return step / d


@dataclass(frozen=True, eq=False)
class Outcome:
    """Where the loop ended: the model, how, and its residuals and Jacobian there."""

    robot: Robot
    iterations: int
    converged: bool
    status: str
    message: str
    cost_initial: float
    cost_final: float
    residuals: NDArray[np.float64]  # (6N,) weighted
    jacobian: NDArray[np.float64]  # (6N, k)
    names: list[str]


def levenberg_marquardt(
    problem: Problem,
    basis_at: Callable[[Robot], StepBasis],
    *,
    after_step: Callable[[Robot], Robot] | None = None,
    options: Options = Options(),
) -> Outcome:
    """Minimise the problem's cost over the steps the basis allows.

    Gauss-Newton steps first; a step that raises the cost is retried with Marquardt
    damping, which is relaxed again after each success. ``after_step`` maps every trial
    model (the projection method projects it).
    """
    robot = problem.nominal if after_step is None else after_step(problem.nominal)
    basis = basis_at(robot)
    r, J = weighted_jacobian(robot, problem, basis)
    c = c0 = 0.5 * float(r @ r)
    lam = 0.0
    status, message, converged = "max_iterations", f"iteration limit {options.max_iterations} reached", False
    it = 0
    while it < options.max_iterations:
        it += 1
        delta = damped_step(J, r, lam)
        trial = apply_step(robot, basis, delta)
        if after_step is not None:
            trial = after_step(trial)
        tb = basis_at(trial)
        tr, tJ = weighted_jacobian(trial, problem, tb)
        tc = 0.5 * float(tr @ tr)
        scaled = float(np.linalg.norm(delta * np.linalg.norm(J, axis=0)) / max(1.0, np.sqrt(2 * c)))
        if tc <= c * (1 + options.accept_rise):
            decrease = abs(c - tc) / max(c, 1e-300)
            robot, basis, r, J, c = trial, tb, tr, tJ, tc
            lam = lam / 10 if lam > 1e-8 else 0.0
            if scaled < options.step_tolerance or decrease < options.cost_tolerance or c < 1e-28:
                converged, status = True, "converged"
                message = (
                    f"step {scaled:.2g} below tolerance"
                    if scaled < options.step_tolerance
                    else f"cost change {decrease:.2g} below tolerance"
                )
                break
        else:
            rise = (tc - c) / max(c, 1e-300)
            if scaled < options.step_tolerance or rise < options.cost_tolerance:
                # the model is at the cost's rounding floor: a step changes it by no more
                # than the tolerance either way
                converged, status, message = True, "converged", f"no step lowers the cost further (change {rise:.2g})"
                break
            lam = max(1e-4, 10 * lam)
    return Outcome(robot, it, converged, status, message, c0, c, r, J, basis.names)


def make_result(
    method: str,
    problem: Problem,
    out: Outcome,
    t0: float,
    message_suffix: str = "",
    multipliers: dict[str, float] | None = None,
) -> Result:
    """The uniform :class:`Result` of a solve: residuals per pose, the relations' largest
    violation, and the covariance ``(J^T J)^+`` of the weighted Jacobian at the end."""
    res = out.residuals.reshape(-1, 6)
    dp = np.linalg.norm(res[:, :3], axis=1) * problem.noise.position_mm
    dr = np.linalg.norm(res[:, 3:], axis=1) * problem.noise.orientation_rad
    dr = np.where(problem.data.has_orientation, dr, np.nan)
    errs = relation_errors(out.robot)  # the relations the model file declares
    viol = max((max(e.angle_rad, e.distance_mm) for e in errs), default=0.0)
    H = out.jacobian.T @ out.jacobian
    cov = np.linalg.pinv(H, rcond=1e-12, hermitian=True) if H.size else H
    return Result(
        method,
        out.robot,
        out.converged,
        out.status,
        out.message + message_suffix,
        out.iterations,
        out.cost_initial,
        out.cost_final,
        dp,
        dr,
        viol,
        time.perf_counter() - t0,
        cov,
        out.names,
        multipliers or {},
    )
