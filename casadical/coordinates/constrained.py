"""The calibration Jacobian on the tangent space of a relation set: the first-order pose
changes of the models that keep the relations, written in the relation set's own
variables (:class:`~casadical.kinematics.constraints.ConstraintSet`), the tool's left
update and, when asked, the ratios and couplings. The constrained method checks its basis
against its dimension, and ``identify --constrained`` reports its rank."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from casadical.coordinates.jacobian import cumulative_adjoints
from casadical.kinematics import symbolic
from casadical.kinematics.constraints import Structure, constraint_arrays, constraint_set
from casadical.kinematics.model import Robot
from casadical.unknowns import Unknowns


def _constrained_pose_function(structure: Structure, n_couplings: tuple[tuple[int, int], ...]) -> ca.Function:
    cs = constraint_set(structure)
    n = len(structure.types)
    x = ca.SX.sym("x", cs.n_x)
    eta = ca.SX.sym("eta", 6)  # tool update on the left
    r = ca.SX.sym("r", n)
    c = ca.SX.sym("c", len(n_couplings))
    G0 = ca.SX.sym("G0", 4, 4)
    motor = ca.SX.sym("motor", n)
    C = ca.diag(r)
    for k, (i, j) in enumerate(n_couplings):
        C[i, j] = c[k]
    g = symbolic.product_of_exponentials(cs.twists(x), C @ motor, symbolic.transform_from_twist(eta) @ G0)
    z = ca.vertcat(x, eta, r, c)
    return ca.Function("pose", [z, motor, G0], [ca.jacobian(ca.vec(g), z), g])


@dataclass(frozen=True)
class ConstrainedJacobian:
    """The calibration Jacobian on the tangent space of the declared relations.

    Attributes
    ----------
    A : ndarray, shape (6N, d)
        Columns span the first-order pose changes of the models that keep the relations.
    dimension : int
        ``d``: variables minus independent constraint rows, the count theory expects.
    constraint_rows, constraint_rank : int
        Rows of the constraint Jacobian and their rank (equal when LICQ holds).
    """

    A: NDArray[np.float64]
    dimension: int
    constraint_rows: int
    constraint_rank: int


def constrained_jacobian(
    robot: Robot,
    motor: NDArray[np.float64],
    unknowns: Unknowns | None = None,
    relations: tuple | None = None,
    payload: NDArray[np.float64] | None = None,
) -> ConstrainedJacobian:
    """The calibration Jacobian restricted to the models that keep the declared relations.

    The models are written as in :class:`~casadical.kinematics.constraints.ConstraintSet`
    plus the tool (a left update) and, as ``unknowns`` asks, the ratios, couplings and
    screw pitches and compliance coefficients (free of the relations); the Jacobian of the
    spatial error twist with respect to them is restricted to the null space of the
    constraint Jacobian. ``relations`` overrides the declared ones; ``payload`` (kg per
    configuration) feeds a compliance's payload term.

    Parameters
    ----------
    robot : Robot
    motor : ndarray, shape (N, n)
    unknowns : Unknowns, optional
    relations : tuple of Relation, optional

    Returns
    -------
    ConstrainedJacobian
    """
    unknowns = unknowns or Unknowns()
    structure = Structure.of(robot, relations, screw_pitch=unknowns.screw_pitch)
    cs = constraint_set(structure)
    x0 = cs.x_from_twists(robot.twists)
    cps = robot.couplings
    f = _constrained_pose_function(structure, cps)
    z0 = np.concatenate([x0, np.zeros(6), robot.ratios, [robot.transmission[i, j] for i, j in cps]])
    N = motor.shape[0]
    nz = z0.size
    Jg, g = f.map(N)(z0, motor.T, robot.tool)
    Jg = np.array(Jg).reshape(16, N, nz).transpose(1, 0, 2)  # (N, vec(g), nz)
    dg = Jg.reshape(N, 4, 4, nz).transpose(0, 2, 1, 3)  # vec is column-major: (N, row, col, nz)
    g = np.array(g).reshape(4, N, 4).transpose(1, 0, 2)
    twist = np.einsum("nabk,nbc->nkac", dg, np.linalg.inv(g))  # dg g^-1, (N, nz, 4, 4)
    A = np.concatenate(
        [twist[..., :3, 3], np.stack([twist[..., 2, 1], twist[..., 0, 2], twist[..., 1, 0]], -1)], -1
    ).transpose(0, 2, 1)  # (N, 6, nz)
    Jh = np.zeros((0, nz))
    Jx = constraint_arrays(structure)["Jh"](x0)[0]
    if Jx.size:
        Jh = np.zeros((Jx.shape[0], nz))
        Jh[:, : cs.n_x] = Jx
    keep = np.ones(nz, dtype=bool)
    keep[cs.n_x + 6 : cs.n_x + 6 + robot.n] = unknowns.ratios
    keep[cs.n_x + 6 + robot.n :] = unknowns.couplings
    A = A[:, :, keep]
    Jh = Jh[:, keep]
    if unknowns.compliance and robot.compliance is not None and robot.compliance.terms:
        # free of the relations: a coefficient turns its joint by the term's torque
        P, _ = cumulative_adjoints(robot, motor, payload)
        tau = robot.gravity_torques(robot.commanded(motor), payload)
        l = (P[:-1] @ robot.twists[:, None, :, None])[..., 0]  # (n, N, 6): P_{i-1} xi_i
        C = np.stack([l[t.joint] * tau[:, c, None] for c, t in enumerate(robot.compliance.terms)], -1)
        A = np.concatenate([A, C], axis=2)
        Jh = np.concatenate([Jh, np.zeros((Jh.shape[0], C.shape[2]))], axis=1)
    A = A.reshape(6 * N, -1)
    h_rank = 0
    null = np.eye(A.shape[1])
    if Jh.shape[0]:
        _, s, Vt = np.linalg.svd(Jh)
        h_rank = int(np.sum(s > 1e-9 * max(1.0, s[0])))
        null = Vt[h_rank:].T
    return ConstrainedJacobian(A @ null, null.shape[1], Jh.shape[0], h_rank)
