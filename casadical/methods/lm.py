"""The Levenberg-Marquardt loop the paper's three methods share, and the uniform result.

A method is a rule that gives, at the current model, a
:class:`~casadical.coordinates.jacobian.StepBasis`; the loop takes Gauss-Newton steps in it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpotrf, dpotrs

from casadical.coordinates.jacobian import (
    StepBasis,
    apply_step,
    weighted_jacobian_transpose,
    weighted_normal_equations,
)
from casadical.coordinates.modelset import held_basis as held_basis_
from casadical.coordinates.modelset import restore_held
from casadical.errors import CalibrationError
from casadical.kinematics.model import Robot
from casadical.problem import Problem
from casadical.result import Solution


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
    first_radius : float or None
        The first trust radius on the column-scaled step (``inf``: Gauss-Newton until a
        step fails). None: ``inf``, but for data of contacts alone
        :data:`CONTACTS_FIRST_RADIUS` times the weighted residuals' norm.
    """

    max_iterations: int = 100
    step_tolerance: float = 1e-10
    cost_tolerance: float = 1e-10
    accept_rise: float = 0.0
    first_radius: float | None = None
    stop_when: Callable[[StepBasis, NDArray[np.float64], float, float], str | None] | None = None

    def __post_init__(self) -> None:
        if self.first_radius is not None and not self.first_radius > 0:
            raise CalibrationError(f"first_radius: expected a positive number or None, got {self.first_radius!r}")


CONTACTS_FIRST_RADIUS = 2.0
"""The first trust radius of a fit of contacts alone, in units of its weighted residuals'
norm. Their unknown planes and spheres fit an arm folded to a point at no cost, and unbounded
first Gauss-Newton steps landed there (the paper's robot, 264 mm off, on three planes and a
sphere by the constrained method: in every one of 30 draws; a designed probe set of the UR5 by
the free method, whose first step was 44 times that norm long)."""


def column_scales(A: NDArray[np.float64]) -> NDArray[np.float64]:
    """The Jacobian's column norms from its normal equations ``A = J^T J``."""
    return np.sqrt(np.clip(np.diag(A), 0.0, None))


def damped_step(J: NDArray[np.float64], r: NDArray[np.float64], lam: float) -> NDArray[np.float64]:
    """Minimum-norm LM step ``-(J^T J + lam D)^+ J^T r`` with column scaling ``D``.

    Cholesky on the column-scaled normal equations (unit diagonal) where they are well
    conditioned; the eigen-decomposition, which drops the directions the data do not
    determine, only where they are not. ``J`` and ``r`` may be the triangular factor
    ``R`` of ``J = Q R`` and ``Q^T r``: the normal equations are the same.
    """
    return normal_step(J.T @ J, J.T @ r, lam)


def normal_step(A: NDArray[np.float64], g: NDArray[np.float64], lam: float) -> NDArray[np.float64]:
    """:func:`damped_step` from the normal equations ``A = J^T J`` and ``g = J^T r``."""
    d = column_scales(A)
    d = np.where(d > 1e-12 * max(d.max(), 1e-300), d, np.inf)  # a column with no effect gets no step
    H = A / np.outer(d, d)
    g = g / d
    if np.all(np.isfinite(d)):
        # LAPACK's Cholesky directly (scipy's cho_factor/cho_solve wrap the same two calls
        # in checks that cost more than the 30 x 30 factorisation)
        c, info = dpotrf(H + lam * np.eye(H.shape[0]) if lam else H, lower=0, clean=0)
        # the factor's smallest pivot bounds the smallest eigenvalue from above: a tiny
        # one means directions the data barely see, which the minimum-norm step drops
        if info == 0 and np.min(np.abs(np.diag(c))) ** 2 > 1e-8:
            return -dpotrs(c, g, lower=0)[0] / d
    s, V = np.linalg.eigh(H)
    keep = s > 1e-12 * s.max()
    step = -(V[:, keep] @ ((V[:, keep].T @ g) / (s[keep] + lam)))
    return step / d


def trust_step(A: NDArray[np.float64], g: NDArray[np.float64], radius: float) -> tuple[NDArray[np.float64], float]:
    """The Gauss-Newton step of the normal equations ``A = J^T J``, ``g = J^T r`` if its
    column-scaled length is within ``radius``, else the Levenberg-Marquardt step of that
    length, and its damping (0 for Gauss-Newton). The damping is found on the
    eigen-decomposition of the scaled normal equations by Newton's method on the step's
    length (Moré's rule, to 0.1 %)."""
    step = normal_step(A, g, 0.0)
    d = column_scales(A)
    if not np.isfinite(radius) or np.linalg.norm(step * d) <= radius:
        return step, 0.0
    d = np.where(d > 1e-12 * max(d.max(), 1e-300), d, np.inf)
    s, V = np.linalg.eigh(A / np.outer(d, d))
    keep = s > 1e-12 * s.max()
    s, b = s[keep], V[:, keep].T @ (g / d)
    lam = 0.0
    for _ in range(50):
        norm = np.sqrt(np.sum((b / (s + lam)) ** 2))
        if abs(norm - radius) < 1e-3 * radius:
            break
        dnorm = -np.sum(b**2 / (s + lam) ** 3) / norm  # d|x|/d lam
        lam = max(lam + (norm / radius - 1) * norm / -dnorm, 0.5 * lam)
    return -(V[:, keep] @ (b / (s + lam))) / d, lam


def geodesic_correction(
    A: NDArray[np.float64],
    g: NDArray[np.float64],
    delta: NDArray[np.float64],
    lam: float,
    residuals_at: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    transpose: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    h: float = 0.1,
) -> NDArray[np.float64]:
    """Half the geodesic acceleration of a damped step (Transtrum and Sethna, 2012): the
    residuals' second derivative ``rvv`` along ``delta`` by one finite difference, taken
    through the same damped normal equations; zero where it is not small beside the step
    (a valley too curved for it). It turns a step along a curved valley of the cost.
    ``A``, ``g``: ``J^T J`` and ``J^T r``; ``transpose``: ``J^T v`` for the rows' vector
    ``v``, so that ``J^T rvv = (2/h) (J^T (r_h - r) / h - J^T J delta)`` needs no Jacobian
    held."""
    gv = (2 / h) * ((transpose(residuals_at(h * delta)) - g) / h - A @ delta)
    accel = normal_step(A, gv, lam)
    d = column_scales(A)
    return 0.5 * accel if 2 * np.linalg.norm(accel * d) <= 0.75 * np.linalg.norm(delta * d) else 0 * delta


@dataclass(frozen=True, eq=False)
class Outcome:
    """Where the loop ended: the model and how."""

    robot: Robot
    iterations: int
    converged: bool
    status: str
    message: str
    cost_initial: float
    cost_final: float

    def solution(self, method: str, t0: float, note: str = "", least_squares: bool = True) -> Solution:
        """The method's :class:`~casadical.result.Solution`, timed from ``t0``."""
        return Solution(
            method=method,
            robot=self.robot,
            solver_converged=self.converged,
            status=self.status,
            message=self.message + note,
            iterations=self.iterations,
            cost_initial=self.cost_initial,
            cost_final=self.cost_final,
            time_s=time.perf_counter() - t0,
            least_squares=least_squares,
        )


def rounding_floor(problem: Problem) -> float:
    """The cost that rounding alone leaves at an exact fit: the weighted measured positions'
    size times a hundred ulps (the forward kinematics' products, the data's own rounding),
    squared. Below it no step is meaningful (noise-free data of the same model)."""
    S = problem.noise.position_whitening()
    scale = float(np.sum((problem.data.position @ S.T) ** 2)) + problem.data.n_poses
    return 0.5 * (100 * np.finfo(float).eps) ** 2 * scale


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

    def held_basis(r: Robot) -> StepBasis:
        return held_basis_(r, basis_at(r), problem.unknowns)

    def model_at(r: Robot, basis: StepBasis, delta: NDArray[np.float64]) -> Robot:
        trial = restore_held(apply_step(r, basis, delta), problem.nominal, problem.hold)
        return trial if after_step is None else after_step(trial)

    def residuals_near(r: Robot, basis: StepBasis, delta: NDArray[np.float64]) -> NDArray[np.float64]:
        m = model_at(r, basis, delta)
        return weighted_normal_equations(m, problem, held_basis(m))[0]

    robot = problem.nominal if after_step is None else after_step(problem.nominal)
    floor = rounding_floor(problem)
    basis = held_basis(robot)
    # the Jacobian only as its normal equations, summed over blocks of poses: every step
    # below needs only them, and no full Jacobian is held
    r, A, g = weighted_normal_equations(robot, problem, basis)
    c = c0 = 0.5 * float(r @ r)
    # a trust region on the column-scaled step: none until a Gauss-Newton step fails (a
    # fit whose steps all succeed is Gauss-Newton's), then set by how well the linear
    # model predicted each step (a damping restarted at 1e-4 after every failure and cut
    # tenfold after every success crept along a curved valley for up to 100 iterations)
    radius = np.inf if options.first_radius is None else options.first_radius
    if options.first_radius is None and problem.data.contacts_only:
        radius = CONTACTS_FIRST_RADIUS * np.sqrt(2.0 * c)
    ceiling = np.inf  # the length of the last step that failed: growth stays below it
    status, message, converged = "max_iterations", f"iteration limit {options.max_iterations} reached", False
    it = 0
    while it < options.max_iterations:
        it += 1
        delta, lam = trust_step(A, g, radius)
        if after_step is None and lam == 0.0:
            # the Gauss-Newton step's own prediction: a step that would change the cost by
            # a ten-thousandth of the tolerance (the model by a hundredth of a step at it)
            # is not worth the evaluation that would confirm it
            gain_gn = -float(g @ delta) - 0.5 * float(delta @ A @ delta)
            if gain_gn < 1e-4 * options.cost_tolerance * c:
                it -= 1  # no step taken
                converged, status = True, "converged"
                message = f"the next step would lower the cost by {gain_gn / max(c, 1e-300):.2g} (below tolerance)"
                break
        if np.isfinite(radius):
            delta = delta + geodesic_correction(
                A,
                g,
                delta,
                lam,
                partial(residuals_near, robot, basis),
                partial(weighted_jacobian_transpose, robot, problem, basis),
            )
        length = float(np.linalg.norm(delta * column_scales(A)))
        # c - |r + J delta|^2 / 2
        predicted = -float(g @ delta) - 0.5 * float(delta @ A @ delta)
        trial = model_at(robot, basis, delta)
        tb = held_basis(trial)
        tr, tA, tg = weighted_normal_equations(trial, problem, tb)
        tc = 0.5 * float(tr @ tr)
        scaled = length / max(1.0, np.sqrt(2 * c))
        if tc <= c * (1 + options.accept_rise):
            decrease = abs(c - tc) / max(c, 1e-300)
            gain = (c - tc) / predicted if predicted > 0 else 0.0
            robot, basis, r, A, g, c = trial, tb, tr, tA, tg, tc
            if np.isfinite(radius):
                if gain < 0.25:
                    radius = 0.5 * length
                elif gain > 0.75:
                    ceiling *= 1.1  # a failure long ago says less and less
                    radius = max(radius, min(2 * length, 0.7 * ceiling))
            if scaled < options.step_tolerance or decrease < options.cost_tolerance or c < floor:
                converged, status = True, "converged"
                message = (
                    f"step {scaled:.2g} below tolerance"
                    if scaled < options.step_tolerance
                    else f"cost change {decrease:.2g} below tolerance"
                )
                break
            said = None if options.stop_when is None else options.stop_when(basis, A, c, decrease)
            if said:
                status, message = "stopped", said
                break
        else:
            rise = (tc - c) / max(c, 1e-300)
            if scaled < options.step_tolerance or rise < options.cost_tolerance or tc < floor:
                # the model is at the cost's rounding floor: a step changes it by no more
                # than the tolerance either way
                converged, status, message = True, "converged", f"no step lowers the cost further (change {rise:.2g})"
                break
            radius, ceiling = 0.5 * length, length
    return Outcome(robot, it, converged, status, message, c0, c)
