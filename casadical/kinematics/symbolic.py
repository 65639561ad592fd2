"""The functions of :mod:`casadical.kinematics.lie` for CasADi SX and MX, with the same names.

Each function takes one twist (a 6x1 column), one rotation vector (3x1) or one transform
(4x4) and returns a CasADi expression of the same kind as its input; the branches are
``if_else`` so the expressions are differentiable through the small-angle switch. Numeric
agreement with numpy is tested to 1e-12.
"""

from __future__ import annotations

import casadi as ca

from casadical.kinematics.lie import _NEAR_PI, SERIES_BELOW

Sym = ca.SX | ca.MX | ca.DM


def _col(x: Sym, n: int) -> Sym:
    return ca.reshape(x, n, 1)


def so3_hat(omega: Sym) -> Sym:
    """Skew-symmetric matrix of a 3-vector, 3x3."""
    w = _col(omega, 3)
    z = ca.DM.zeros(1, 1) if isinstance(w, ca.DM) else type(w)(1, 1)
    return ca.vertcat(
        ca.horzcat(z, -w[2], w[1]),
        ca.horzcat(w[2], z, -w[0]),
        ca.horzcat(-w[1], w[0], z),
    )


def so3_vee(W: Sym) -> Sym:
    """Skew part of a 3x3 matrix as a 3-vector."""
    return 0.5 * ca.vertcat(W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1])


def se3_hat(xi: Sym) -> Sym:
    """4x4 matrix of a twist ``(v, omega)``."""
    t = _col(xi, 6)
    top = ca.horzcat(so3_hat(t[3:6]), t[0:3])
    return ca.vertcat(top, ca.DM([[0, 0, 0, 0]]))


def se3_vee(X: Sym) -> Sym:
    """Inverse of :func:`se3_hat`."""
    return ca.vertcat(X[0:3, 3], so3_vee(X[0:3, 0:3]))


def _coefficients(theta: Sym) -> tuple[Sym, Sym, Sym]:
    small = theta < SERIES_BELOW
    t = ca.if_else(small, 1.0, theta)
    t2 = theta * theta
    a = ca.if_else(small, 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42)), ca.sin(t) / t)
    b = ca.if_else(small, 0.5 - t2 / 24 * (1 - t2 / 30 * (1 - t2 / 56)), 2 * ca.sin(t / 2) ** 2 / t**2)
    c = ca.if_else(small, 1 / 6 - t2 / 120 * (1 - t2 / 42 * (1 - t2 / 72)), (t - ca.sin(t)) / t**3)
    return a, b, c


def _norm_from_squares(w: Sym) -> Sym:
    # sqrt is not differentiable at 0: feed it a safe value there (the series branch
    # never reads theta itself, only theta^2).
    n2 = ca.sumsqr(w)
    return ca.if_else(n2 > 0, ca.sqrt(ca.if_else(n2 > 0, n2, 1.0)), 0.0)


def rotation_from_rotvec(omega: Sym) -> Sym:
    """Rodrigues' formula ``exp(omega^)``."""
    w = _col(omega, 3)
    a, b, _ = _coefficients(_norm_from_squares(w))
    W = so3_hat(w)
    return ca.DM.eye(3) + a * W + b * (W @ W)


def transform_from_twist(xi: Sym) -> Sym:
    """Exponential ``exp(xi^)`` of a twist, 4x4."""
    t = _col(xi, 6)
    w = t[3:6]
    a, b, c = _coefficients(_norm_from_squares(w))
    W = so3_hat(w)
    W2 = W @ W
    R = ca.DM.eye(3) + a * W + b * W2
    p = (ca.DM.eye(3) + b * W + c * W2) @ t[0:3]
    return ca.vertcat(ca.horzcat(R, p), ca.DM([[0, 0, 0, 1]]))


def rotvec_from_rotation(R: Sym) -> Sym:
    """Logarithm of a rotation matrix, angle in [0, pi], stable at 0 and near pi."""
    s = so3_vee(R)
    cos_t = ca.fmin(ca.fmax((ca.trace(R) - 1) / 2, -1.0), 1.0)
    sin_t = _norm_from_squares(s)
    theta = ca.atan2(sin_t, cos_t)
    small = theta < SERIES_BELOW
    t2 = theta * theta
    ratio = ca.if_else(small, 1 + t2 / 6 * (1 + 7 * t2 / 60), theta / ca.sin(ca.if_else(small, 1.0, theta)))
    w = ratio * s
    sym = 0.5 * (R + R.T)
    denom = ca.if_else(theta > _NEAR_PI, 1 - cos_t, 1.0)
    kk = (sym - cos_t * ca.DM.eye(3)) / denom
    d0, d1, d2 = kk[0, 0], kk[1, 1], kk[2, 2]
    use0 = ca.logic_and(d0 >= d1, d0 >= d2)
    use1 = ca.logic_and(ca.logic_not(use0), d1 >= d2)
    col = ca.if_else(use0, kk[:, 0], ca.if_else(use1, kk[:, 1], kk[:, 2]))
    dj = ca.if_else(use0, d0, ca.if_else(use1, d1, d2))
    k = col / ca.sqrt(ca.fmax(dj, 1e-300))
    sign = ca.if_else(ca.dot(k, s) < 0, -1.0, 1.0)
    return ca.if_else(theta > _NEAR_PI, sign * theta * k, w)


def _vinv_coefficient(theta: Sym) -> Sym:
    small = theta < SERIES_BELOW
    t = ca.if_else(small, 1.0, theta)
    t2 = theta * theta
    half = t / 2
    return ca.if_else(
        small,
        1 / 12 + t2 / 720 + t2 * t2 / 30240,
        (1 - half * ca.cos(half) / ca.sin(half)) / t**2,
    )


def twist_from_transform(T: Sym) -> Sym:
    """Logarithm of a rigid transform, the twist ``xi`` with ``exp(xi^) = T``."""
    w = rotvec_from_rotation(T[0:3, 0:3])
    W = so3_hat(w)
    d = _vinv_coefficient(_norm_from_squares(w))
    Vinv = ca.DM.eye(3) - 0.5 * W + d * (W @ W)
    return ca.vertcat(Vinv @ T[0:3, 3], w)


def so3_left_jacobian_inv(omega: Sym) -> Sym:
    """Inverse left Jacobian of SO(3) at ``omega``."""
    w = _col(omega, 3)
    W = so3_hat(w)
    d = _vinv_coefficient(_norm_from_squares(w))
    return ca.DM.eye(3) - 0.5 * W + d * (W @ W)


def invert_transform(T: Sym) -> Sym:
    """Inverse of a rigid transform."""
    Rt = T[0:3, 0:3].T
    return ca.vertcat(ca.horzcat(Rt, -Rt @ T[0:3, 3]), ca.DM([[0, 0, 0, 1]]))


def adjoint_from_transform(T: Sym) -> Sym:
    """Adjoint ``[[R, p^ R], [0, R]]`` on ``(v, omega)``, 6x6."""
    R = T[0:3, 0:3]
    zero = ca.DM.zeros(3, 3)
    return ca.vertcat(ca.horzcat(R, so3_hat(T[0:3, 3]) @ R), ca.horzcat(zero, R))


def adjoint_of_twist(xi: Sym) -> Sym:
    """Lie bracket matrix ``ad_xi``, 6x6."""
    t = _col(xi, 6)
    W = so3_hat(t[3:6])
    return ca.vertcat(ca.horzcat(W, so3_hat(t[0:3])), ca.horzcat(ca.DM.zeros(3, 3), W))


def twist_from_line(direction: Sym, point: Sym, pitch: Sym | float = 0.0) -> Sym:
    """Unit twist ``(-omega x q + h omega, omega)`` of a screw axis."""
    d = _col(direction, 3)
    w = d / ca.norm_2(d)
    return ca.vertcat(-ca.cross(w, _col(point, 3)) + pitch * w, w)


def point_on_twist_axis(xi: Sym) -> Sym:
    """The point of a rotational twist's axis closest to the origin."""
    t = _col(xi, 6)
    return ca.cross(t[3:6], t[0:3]) / ca.sumsqr(t[3:6])


def product_of_exponentials(twists: Sym, q: Sym, tool: Sym) -> Sym:
    """``exp(xi_1 q_1) ... exp(xi_n q_n) G`` for twists (6 x n), joint values (n), tool 4x4."""
    g = tool
    for i in range(twists.shape[1] - 1, -1, -1):
        g = transform_from_twist(twists[:, i] * q[i]) @ g
    return g


def forward_kinematics_function(n: int, kind: type = ca.SX) -> ca.Function:
    """CasADi Function ``fk(motor, twists, tool, transmission) -> T``.

    Parameters
    ----------
    n : int
        Number of joints.
    kind : {casadi.SX, casadi.MX}

    Returns
    -------
    casadi.Function
        Inputs ``motor`` (n x 1), ``twists`` (6 x n, columns ``(v, omega)``), ``tool``
        (4 x 4), ``transmission`` (n x n); output the 4 x 4 tool pose.
    """
    motor = kind.sym("motor", n)
    twists = kind.sym("twists", 6, n)
    tool = kind.sym("tool", 4, 4)
    C = kind.sym("transmission", n, n)
    T = product_of_exponentials(twists, C @ motor, tool)
    return ca.Function("fk", [motor, twists, tool, C], [T], ["motor", "twists", "tool", "transmission"], ["T"])
