"""Identifiability: the calibration Jacobian, its rank and kernel, constrained models,
observability indices.

The calibration Jacobian maps parameter errors to the spatial error twist
``(delta g g^-1)^vee`` of each pose (paper eq. 2-5, 35):

* joint offset ``l_i = P_{i-1} xi_i``,
* reduction ratio ``u_i = P_{i-1} xi_i theta_i`` (and a coupling ``C_ij``:
  ``P_{i-1} xi_i theta_j``),
* Adjoint error of joint ``i``, ``Q_i = P_{i-1} - P_i`` (6 columns),
* tool ``Q_Gamma = P_n``,

with ``P_k = Ad(exp(xi_1 q_1) ... exp(xi_k q_k))``. Adjoint errors are written in each
joint's own basis (:func:`joint_error_basis`): the first 4 (revolute, screw) or 2
(prismatic) directions move the axis, the others span ``ker(I - Ad)`` (eq. 14) and never
change the robot.

Rank tolerance. Rows are made dimensionless by moving the error to the tool origin and
dividing position by ``sigma_p`` and orientation by ``sigma_o`` (the calibration cost),
columns are scaled to unit norm, and a singular value counts when it exceeds
``RANK_TOLERANCE`` times the largest. Structural rank drops sit at 1e-14 or below; real
directions of the paper's robots sit at 1e-4 or above with 100 random poses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from casadical.coordinates.jacobian import (
    cumulative_adjoints,
    free_basis,
    joint_error_basis,
    n_moving,
    weighted_jacobian,
)
from casadical.data.measurements import NoiseModel, simulate
from casadical.kinematics.model import Robot
from casadical.problem import Problem
from casadical.unknowns import Unknowns

RANK_TOLERANCE = 1e-9
"""Relative singular-value threshold of the scaled Jacobian."""

ParameterKind = Literal["adjoint", "kernel", "tool", "offset", "ratio", "coupling", "pitch", "compliance"]


@dataclass(frozen=True)
class Parameter:
    """One column of a calibration Jacobian."""

    name: str
    kind: ParameterKind
    joint: int | None = None  # 0-based


def calibration_jacobian(
    robot: Robot,
    motor: NDArray[np.float64],
    unknowns: Unknowns | None = None,
    payload: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], list[Parameter]]:
    """The calibration Jacobian of eq. 3 and 36 over a set of configurations.

    Parameters
    ----------
    motor : ndarray, shape (N, n)
    unknowns : Unknowns, optional
        Adds reduction-ratio, transmission-coupling, screw-pitch, compliance and
        joint-offset columns as it asks.
    payload : ndarray, shape (N,), optional
        Payload mass per configuration, kg (for a compliance's payload term).

    Returns
    -------
    A : ndarray, shape (6N, m)
        Rows ``(v, omega)`` of pose 1, then pose 2, ...: the spatial error twist.
    parameters : list of Parameter, length m
        Adjoint and kernel columns of every joint (6 each), the tool (6), then ratios,
        couplings and offsets as asked.
    """
    unknowns = unknowns or Unknowns()
    motor = np.atleast_2d(np.asarray(motor, dtype=float))
    P, _ = cumulative_adjoints(robot, motor, payload)
    N = motor.shape[0]
    cols: list[NDArray[np.float64]] = []
    params: list[Parameter] = []
    for i, joint in enumerate(robot.joints):
        B, names = joint_error_basis(joint)
        Q = (P[i] - P[i + 1]) @ B  # (N, 6, 6)
        for k in range(6):
            cols.append(Q[:, :, k].reshape(-1))
            params.append(Parameter(f"J{i + 1}.{names[k]}", "adjoint" if k < n_moving(joint) else "kernel", i))
    tool_names = ["vx", "vy", "vz", "wx", "wy", "wz"]
    for k in range(6):
        cols.append(P[robot.n][:, :, k].reshape(-1))
        params.append(Parameter(f"tool.{tool_names[k]}", "tool"))
    l = np.einsum("inab,ib->nia", P[:-1], robot.twists)  # (N, n, 6): P_{i-1} xi_i
    if unknowns.ratios:
        for i in range(robot.n):
            cols.append((l[:, i] * motor[:, i, None]).reshape(-1))
            params.append(Parameter(f"ratio{i + 1}", "ratio", i))
    if unknowns.couplings:
        for i, j in robot.couplings:
            cols.append((l[:, i] * motor[:, j, None]).reshape(-1))
            params.append(Parameter(f"coupling{i + 1},{j + 1}", "coupling", i))
    if unknowns.compliance and robot.compliance is not None:
        # a coefficient turns its joint by the term's gravity torque: P_{i-1} xi_i tau
        tau = robot.gravity_torques(robot.commanded(motor), payload)
        for c, t in enumerate(robot.compliance.terms):
            cols.append((l[:, t.joint] * tau[:, c, None]).reshape(-1))
            params.append(Parameter(t.name, "compliance", t.joint))
    if unknowns.screw_pitch:  # a screw's pitch: (w dh, 0) added to its twist, P_{i-1} (w, 0) q_i
        q = robot.joint_values(motor, payload)
        for i, j in enumerate(robot.joints):
            if j.type == "screw":
                w0 = np.r_[j.direction, np.zeros(3)]
                cols.append(((P[i] @ w0) * q[:, i, None]).reshape(-1))
                params.append(Parameter(f"J{i + 1}.pitch", "pitch", i))
    if unknowns.offsets:
        for i in range(robot.n):
            cols.append(l[:, i].reshape(-1))
            params.append(Parameter(f"offset{i + 1}", "offset", i))
    return np.array(cols).T.reshape(6 * N, -1), params


@dataclass(frozen=True)
class RankReport:
    """Rank, kernel and per-parameter status of a (scaled) calibration Jacobian."""

    parameters: list[Parameter]
    rank: int
    singular_values: NDArray[np.float64]
    kernel: NDArray[np.float64]  # (m, m - rank), in the unscaled parameters
    identifiable: list[bool]
    combinations: dict[str, list[str]]  # dependent parameter -> identifiable ones it combines
    indices: dict[str, float]
    notes: list[str] = field(default_factory=list)

    @property
    def kernel_dim(self) -> int:
        """Number of kernel directions."""
        return self.kernel.shape[1]

    @property
    def condition_number(self) -> float:
        """Largest over smallest non-zero singular value of the scaled Jacobian."""
        s = self.singular_values[: self.rank]
        return float(s[0] / s[-1]) if s.size else float("inf")

    @property
    def unidentifiable(self) -> list[str]:
        """Names of the parameters that the data cannot determine (given the others),
        leaving out the kernel directions of eq. 14, which no data can."""
        return [p.name for p, ok in zip(self.parameters, self.identifiable) if not ok and p.kind != "kernel"]

    @property
    def kernel_parameters(self) -> list[str]:
        """Directions in ``ker(I - Ad)`` of their joint (eq. 14): no effect by construction."""
        return [p.name for p in self.parameters if p.kind == "kernel"]


def observability_indices(sv: NDArray[np.float64], n_poses: int) -> dict[str, float]:
    """Pose-selection indices of the scaled identifiable columns' singular values.

    O1 (Borm and Menq) ``(prod sigma)^(1/m) / sqrt(N)``; O2 condition number
    ``sigma_max / sigma_min``; O3 ``sigma_min``; O4 noise amplification
    ``sigma_min^2 / sigma_max``; D-optimality ``log det(J^T J) = 2 sum log sigma``.
    """
    s = np.asarray(sv, dtype=float)
    if s.size == 0 or s[-1] <= 0:
        return {"O1": 0.0, "O2": float("inf"), "O3": 0.0, "O4": 0.0, "log_det": float("-inf")}
    return {
        "O1": float(np.exp(np.mean(np.log(s))) / np.sqrt(n_poses)),
        "O2": float(s[0] / s[-1]),
        "O3": float(s[-1]),
        "O4": float(s[-1] ** 2 / s[0]),
        "log_det": float(2 * np.sum(np.log(s))),
    }


def scaled_rank(A: NDArray[np.float64], tol: float = RANK_TOLERANCE) -> int:
    """Numerical rank of ``A`` with its columns scaled to unit norm (columns at rounding
    level count as zero), as :func:`rank_report` counts it."""
    norms = np.linalg.norm(A, axis=0)
    live = norms > 1e-10 * (norms.max() if norms.size else 0.0)
    if not live.any():
        return 0
    sv = np.linalg.svd(A[:, live] / norms[live], compute_uv=False)
    return int(np.sum(sv > tol * sv[0]))


def compliance_counts(A: NDArray[np.float64], parameters: list[Parameter], rank: int) -> dict[str, Any]:
    """How many of the compliance terms' directions a (weighted) calibration Jacobian adds
    to the geometry's: its rank with them against without them, and the terms the
    greedy pass of :func:`rank_report` finds dependent."""
    comp = np.array([p.kind == "compliance" for p in parameters])
    rep = rank_report(A, parameters, A.shape[0] // 6)
    return {
        "terms": int(comp.sum()),
        "identifiable": rank - scaled_rank(A[:, ~comp]),
        "unidentifiable": [p.name for p, ok in zip(parameters, rep.identifiable) if p.kind == "compliance" and not ok],
    }


def rank_report(
    A: NDArray[np.float64], parameters: list[Parameter], n_poses: int, tol: float = RANK_TOLERANCE
) -> RankReport:
    """Rank, kernel, identifiable subset and dependencies of a weighted Jacobian.

    Parameters are taken greedily in the given order (Adjoint errors and tool, then
    ratios, couplings, offsets): a column is identifiable when it adds to the span of the
    identifiable columns before it. A dependent column is written as a combination of the
    identifiable ones; the names with a non-negligible coefficient are listed.
    """
    norms = np.linalg.norm(A, axis=0)
    # a column at rounding level (a kernel direction evaluated in floating point) is zero:
    # normalising it would turn rounding noise into a direction
    norms = np.where(norms > 1e-10 * (norms.max() if norms.size else 0.0), norms, 0.0)
    scale = np.where(norms > 0, norms, 1.0)
    As = np.where(norms > 0, A / scale, 0.0)
    sv, Vt = (np.linalg.svd(As, full_matrices=True)[1:]) if As.size else (np.zeros(0), np.zeros((0, 0)))
    s0 = sv[0] if sv.size else 0.0
    rank = int(np.sum(sv > tol * s0)) if s0 > 0 else 0
    kernel = (Vt[rank:].T / scale[:, None]) if Vt.size else np.zeros((A.shape[1], 0))
    ident: list[bool] = []
    chosen: list[int] = []
    Qb = np.zeros((A.shape[0], 0))
    for k in range(A.shape[1]):
        c = As[:, k] if norms[k] > 0 else np.zeros(A.shape[0])
        res = c - Qb @ (Qb.T @ c)
        res -= Qb @ (Qb.T @ res)  # re-orthogonalise once
        ok = bool(np.linalg.norm(res) > np.sqrt(tol) and len(chosen) < rank)
        ident.append(ok)
        if ok:
            chosen.append(k)
            Qb = np.column_stack([Qb, res / np.linalg.norm(res)])
    combos: dict[str, list[str]] = {}
    if chosen:
        base = As[:, chosen]
        for k, ok in enumerate(ident):
            if ok or parameters[k].kind == "kernel":
                continue
            coef = np.linalg.lstsq(base, As[:, k], rcond=None)[0]
            big = np.abs(coef) > 1e-6 * max(1.0, np.abs(coef).max())
            combos[parameters[k].name] = [parameters[chosen[j]].name for j in np.flatnonzero(big)]
    s_id = np.linalg.svd(As[:, chosen], compute_uv=False) if chosen else np.zeros(0)
    return RankReport(parameters, rank, sv, kernel, ident, combos, observability_indices(s_id, n_poses))


def expected_rank(robot: Robot, unknowns: Unknowns | None = None) -> int:
    """``4r + 2t + 6`` (a screw of fixed pitch counts as revolute; with its pitch
    calibrated it has 5, Wu et al.'s ``5h + 4r + 2t + 6``), plus one per ratio and per
    coupling when they are calibrated."""
    r = sum(j.rotational for j in robot.joints)
    t = robot.n - r
    u = unknowns or Unknowns()
    h = sum(j.type == "screw" for j in robot.joints) if u.screw_pitch else 0
    return 4 * r + 2 * t + 6 + h + (robot.n if u.ratios else 0) + (len(robot.couplings) if u.couplings else 0)


# -------------------------------------------------------------- configurations


def eq16_configurations(robot: Robot) -> NDArray[np.float64]:
    """The sample strategy of eq. 16: two distinct non-zero values per joint, one joint at a
    time (at a quarter and three quarters of its range), as motor readings, (2n, n)."""
    rows = []
    for i, (lo, hi) in enumerate(robot.ranges):
        for frac in (0.25, 0.75):
            v = lo + frac * (hi - lo)
            if abs(v) < 1e-9 * max(1.0, hi - lo):
                v = lo + (frac + 0.1) * (hi - lo)
            q = np.zeros(robot.n)
            q[i] = v
            rows.append(q / robot.ratios)
    return np.array(rows)


def degenerate_data_notes(
    robot: Robot, motor: NDArray[np.float64], n_columns: int, has_orientation: NDArray[np.bool_] | None = None
) -> list[str]:
    """What in a configuration set limits identifiability, in words."""
    notes = []
    if has_orientation is not None and not has_orientation.any():
        notes.append("no pose has an orientation (position-only data): the tool frame's orientation is not observed")
    N = motor.shape[0]
    if 6 * N < n_columns:
        notes.append(f"too few poses: {N} poses give {6 * N} equations for {n_columns} parameters")
    q = robot.joint_values(motor)
    still = [i for i in range(robot.n) if np.ptp(q[:, i]) < 1e-9 * max(1.0, np.abs(q[:, i]).max())]
    if N > 1 and np.ptp(motor, axis=0).max() < 1e-12:
        notes.append("all poses are the same configuration")
    elif N == 1:
        notes.append("one pose only")
    for i in still:
        if N > 1:
            notes.append(f"joint {i + 1} never moves in the data (value {q[0, i]:.6g})")
    return notes


@dataclass(frozen=True)
class TargetIdentifiability:
    """What poses measured at several targets determine.

    Attributes
    ----------
    rank, columns : int
        Rank of the calibration Jacobian over the joints' Adjoint errors and the targets'
        offsets (the tool held: beside the targets it is a gauge), and its columns.
    unidentifiable : list of str
        Coordinates with a share in the directions the data leave open.
    tool_directions : int
        Directions of the tool frame (of 6) these targets observe when their offsets are
        known: 6 for three points not on a line, 3 for one point.
    """

    rank: int
    columns: int
    unidentifiable: list[str]
    tool_directions: int

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return {
            "rank": self.rank,
            "columns": self.columns,
            "unidentifiable": list(self.unidentifiable),
            "tool_directions": self.tool_directions,
        }


def target_identifiability(
    robot: Robot,
    motor: NDArray[np.float64],
    targets: tuple[str, ...],
    noise: NoiseModel,
    unknowns: Unknowns | None = None,
) -> TargetIdentifiability:
    """Rank with the targets' offsets, and how much of the tool frame the targets observe.

    Parameters
    ----------
    robot : Robot
        With its targets resolved (offsets in the tool frame).
    motor : ndarray, shape (N, n)
        Configurations; each is measured at every target (positions only for points).
    """
    index = robot.target_index(targets)
    robot = robot.replace(targets=tuple(robot.targets[index[nm]] for nm in targets))
    data = simulate(robot, motor, targets=targets)
    problem = Problem(nominal=robot, data=data, noise=noise, unknowns=unknowns or Unknowns())
    basis = free_basis(robot, problem)
    tool = frozenset(n for n in basis.names if n.startswith("tool."))
    _, J = weighted_jacobian(robot, problem, basis.without(tool))
    kept = [n for n in basis.names if n not in tool]
    rep = rank_report(J, [Parameter(n, "adjoint") for n in kept], motor.shape[0])
    offsets = frozenset(n for n in basis.names if n.startswith("target."))
    # with the offsets known: how many directions the tool adds to the joints' own
    with_tool = basis.without(offsets)
    _, Jt = weighted_jacobian(robot, problem, with_tool)
    _, Jj = weighted_jacobian(robot, problem, with_tool.without(tool))
    tool_directions = _rank(Jt) - _rank(Jj)
    return TargetIdentifiability(rep.rank, J.shape[1], rep.unidentifiable, tool_directions)


def _rank(J: NDArray[np.float64]) -> int:
    return rank_report(J, [Parameter("", "adjoint")] * J.shape[1], 1).rank
