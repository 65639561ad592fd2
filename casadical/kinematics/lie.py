"""SE(3) and screw algebra in numpy, batched over leading axes.

Twists are ordered ``xi = (v, omega)`` (Murray, Li and Sastry), lengths in mm and angles
in rad. Every function accepts arrays with any number of leading batch axes: a twist is
``(..., 6)``, a transform ``(..., 4, 4)``, an Adjoint ``(..., 6, 6)``. The CasADi twins in
:mod:`casadical.kinematics.symbolic` have the same names and compute the same formulas.

Small-angle coefficients switch to their Taylor series below ``SERIES_BELOW`` rad, where
the closed forms lose digits to cancellation; both branches agree to machine precision at
the switch.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from casadical.memo import Memo

SERIES_BELOW = 1e-2
"""Angle (rad) under which the exp/log coefficients are evaluated by their series."""

# Above this angle (rad) the rotation axis is taken from the symmetric part of R, since
# the skew part (sin theta * axis) vanishes at pi.
_NEAR_PI = 3.0

FloatArray = NDArray[np.float64]


def cross(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Cross product over the last axis (numpy's np.cross is slow on small arrays)."""
    x = np.asarray(a, dtype=float)
    y = np.asarray(b, dtype=float)
    out = np.empty(np.broadcast_shapes(x.shape, y.shape))
    out[..., 0] = x[..., 1] * y[..., 2] - x[..., 2] * y[..., 1]
    out[..., 1] = x[..., 2] * y[..., 0] - x[..., 0] * y[..., 2]
    out[..., 2] = x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]
    return out


def so3_hat(omega: ArrayLike) -> FloatArray:
    """Skew-symmetric matrix of a 3-vector.

    Parameters
    ----------
    omega : array_like, shape (..., 3)

    Returns
    -------
    W : ndarray, shape (..., 3, 3)
        ``W @ x == cross(omega, x)``.
    """
    w = np.asarray(omega, dtype=float)
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1] = -w[..., 2]
    W[..., 0, 2] = w[..., 1]
    W[..., 1, 0] = w[..., 2]
    W[..., 1, 2] = -w[..., 0]
    W[..., 2, 0] = -w[..., 1]
    W[..., 2, 1] = w[..., 0]
    return W


def so3_vee(W: ArrayLike) -> FloatArray:
    """Inverse of :func:`so3_hat` (reads the skew part of ``W``), shape (..., 3)."""
    m = np.asarray(W, dtype=float)
    out = np.empty(m.shape[:-1])
    np.subtract(m[..., 2, 1], m[..., 1, 2], out=out[..., 0])
    np.subtract(m[..., 0, 2], m[..., 2, 0], out=out[..., 1])
    np.subtract(m[..., 1, 0], m[..., 0, 1], out=out[..., 2])
    out *= 0.5
    return out


def se3_hat(xi: ArrayLike) -> FloatArray:
    """4x4 matrix of a twist ``xi = (v, omega)``, shape (..., 4, 4)."""
    t = np.asarray(xi, dtype=float)
    out = np.zeros(t.shape[:-1] + (4, 4))
    out[..., :3, :3] = so3_hat(t[..., 3:])
    out[..., :3, 3] = t[..., :3]
    return out


def se3_vee(X: ArrayLike) -> FloatArray:
    """Inverse of :func:`se3_hat`, shape (..., 6)."""
    m = np.asarray(X, dtype=float)
    return np.concatenate([m[..., :3, 3], so3_vee(m[..., :3, :3])], -1)


def _series(t2):
    """The Taylor series of :func:`_coefficients` in ``t^2`` (floats or arrays)."""
    return (
        1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42)),
        0.5 - t2 / 24 * (1 - t2 / 30 * (1 - t2 / 56)),
        1 / 6 - t2 / 120 * (1 - t2 / 42 * (1 - t2 / 72)),
    )


def _closed(t, sin):
    """The closed forms of :func:`_coefficients` (``sin``: ``math.sin`` or ``np.sin``)."""
    s = sin(t)
    return s / t, 2 * sin(t / 2) ** 2 / t**2, (t - s) / t**3


def _coefficients(theta: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``sin(t)/t``, ``(1-cos t)/t^2``, ``(t-sin t)/t^3`` with series near 0."""
    if theta.ndim == 0:  # one angle (a tool step): the same formulas on floats, without np.where
        t = float(theta)
        a, b, c = _series(t * t) if t < SERIES_BELOW else _closed(t, math.sin)
        return np.float64(a), np.float64(b), np.float64(c)
    small = theta < SERIES_BELOW
    # one of the two forms where every angle takes it (a solver's steps are all small):
    # the same values as the mixed case's choice, at half the operations
    if small.all():
        return _series(theta * theta)
    if not small.any():
        return _closed(theta, np.sin)
    series = _series(theta * theta)
    closed = _closed(np.where(small, 1.0, theta), np.sin)
    a, b, c = (np.where(small, s, f) for s, f in zip(series, closed))
    return a, b, c


def _rotation_and_v(w: FloatArray, v: FloatArray | None) -> tuple[FloatArray, FloatArray | None]:
    """``exp(w^)`` and ``V v`` by element formulas (``W^2 = w w^T - |w|^2 I``), no matmul."""
    t2 = np.einsum("...i,...i->...", w, w)
    a, b, c = _coefficients(np.sqrt(t2))
    outer = w[..., :, None] * w[..., None, :]
    R = b[..., None, None] * outer + (1 - b * t2)[..., None, None] * np.eye(3) + a[..., None, None] * so3_hat(w)
    if v is None:
        return R, None
    wxv = cross(w, v)
    wv = np.einsum("...i,...i->...", w, v)
    p = v + b[..., None] * wxv + c[..., None] * (w * wv[..., None] - t2[..., None] * v)
    return R, p


def rotation_from_rotvec(omega: ArrayLike) -> FloatArray:
    """Rodrigues' formula ``exp(omega^)``, shape (..., 3, 3)."""
    return _rotation_and_v(np.asarray(omega, dtype=float), None)[0]


def transform_from_twist(xi: ArrayLike) -> FloatArray:
    """Exponential ``exp(xi^)`` of a twist ``xi = (v, omega)``, shape (..., 4, 4).

    ``p = (I + b W + c W^2) v`` with ``b = (1-cos t)/t^2``, ``c = (t-sin t)/t^3``; a pure
    translation (``omega = 0``) gives ``p = v``.
    """
    t = np.asarray(xi, dtype=float)
    R, p = _rotation_and_v(t[..., 3:], t[..., :3])
    out = np.zeros(t.shape[:-1] + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = p
    out[..., 3, 3] = 1.0
    return out


_CONSTANTS: Memo[tuple[FloatArray, ...]] = Memo(256)
"""Twist sets whose constants are remembered: a solve evaluates a few models many times."""


def joint_exponential_constants(twists: ArrayLike) -> tuple[FloatArray, ...]:
    """The per-joint constants of :func:`joint_exponentials`: ``U`` and ``U^2`` flattened
    (n, 9), ``U (u x v')``, ``U^2 (u x v')`` and the translation rate along the axis (n, 3),
    and the angle rate ``|omega|`` (0 for prismatic joints), (n,). Remembered for the last
    twist sets met (read-only arrays): the same model's kinematics is evaluated by every
    test of a fit."""
    xi = np.ascontiguousarray(twists, dtype=float)
    key = xi.tobytes() + bytes(str(xi.shape), "ascii")

    def make() -> tuple[FloatArray, ...]:
        out = _exponential_constants(xi)
        for a in out:
            a.setflags(write=False)
        return out

    return _CONSTANTS.get(key, make)


def _exponential_constants(xi: FloatArray) -> tuple[FloatArray, ...]:
    w, v = xi[:, 3:], xi[:, :3]
    norm = np.sqrt(np.einsum("ij,ij->i", w, w))
    rot = norm > 0
    scale = np.where(rot, norm, 1.0)[:, None]
    u, vu = w / scale, v / scale
    U = so3_hat(u)
    uu = np.where(rot, 1.0, 0.0)  # |u|^2
    uv = np.einsum("ij,ij->i", u, vu)
    # U^2 = u u^T - |u|^2 I, and U (u x v') = u (u . v') - |u|^2 v', U^2 (u x v') = -|u|^2 u x v'
    U2 = u[:, :, None] * u[:, None, :] - uu[:, None, None] * np.eye(3)
    a1 = u * uv[:, None] - uu[:, None] * vu
    along = u * (uv * norm)[:, None] + (1.0 - uu)[:, None] * v
    return U.reshape(-1, 9), U2.reshape(-1, 9), a1, -uu[:, None] * cross(u, vu), along, np.where(rot, norm, 0.0)


def joint_exponentials(twists: ArrayLike, q: ArrayLike, constants: tuple[FloatArray, ...] | None = None) -> FloatArray:
    """``exp(xi_i q_i)`` for fixed joint twists and a batch of joint values.

    The axis-angle form of the exponential: with ``u = omega / |omega|`` and angle
    ``t = |omega| q``, ``R = I + sin t U + (1 - cos t) U^2`` and
    ``p = (I - R)(u x v') + u (u . v') t`` where ``v' = v / |omega|``; a twist with
    ``omega = 0`` (prismatic) gives ``R = I``, ``p = v q``. No series and no square root
    per pose: sines and cosines of the joint angles and per-joint constants
    (:func:`joint_exponential_constants`, passed when known), equal to
    :func:`transform_from_twist` of ``q xi`` to rounding.

    Parameters
    ----------
    twists : array_like, shape (n, 6)
    q : array_like, shape (..., n)

    Returns
    -------
    ndarray, shape (..., n, 4, 4)
    """
    qq = np.asarray(q, dtype=float)
    out = joint_exponentials_batch_last(twists, qq.reshape(-1, qq.shape[-1]), constants)
    return np.ascontiguousarray(out.transpose(3, 0, 1, 2)).reshape(qq.shape + (4, 4))


def joint_exponentials_batch_last(
    twists: ArrayLike, q: ArrayLike, constants: tuple[FloatArray, ...] | None = None
) -> FloatArray:
    """:func:`joint_exponentials` of joint values ``q`` (M, n) laid out joints first and
    the batch last, shape (n, 4, 4, M): numpy's inner loops then run over the batch, not
    over 3 or 9 entries (the layout its own arithmetic uses)."""
    Uf, U2f, a1, a2, along, rate = joint_exponential_constants(twists) if constants is None else constants
    qq = np.asarray(q, dtype=float)
    n = rate.shape[0]
    qt = qq.reshape(-1, n).T  # (n, M)
    t = qt * rate[:, None]
    sn = np.sin(t)[:, None, :]
    cs = 1.0 - np.cos(t)[:, None, :]
    out = np.empty((n, 4, 4, qt.shape[1]))
    R = Uf[:, :, None] * sn
    R += U2f[:, :, None] * cs
    R += _I9[None, :, None]
    out[:, :3, :3] = R.reshape(n, 3, 3, -1)
    p = along[:, :, None] * qt[:, None, :]
    p -= a1[:, :, None] * sn
    p -= a2[:, :, None] * cs
    out[:, :3, 3] = p
    out[:, 3, :3] = 0.0
    out[:, 3, 3] = 1.0
    return out


_I9 = np.eye(3).reshape(9)


def rotvec_from_rotation(R: ArrayLike) -> FloatArray:
    """Logarithm of a rotation matrix, the rotation vector with angle in [0, pi].

    Stable at angle 0 (series for ``t/sin t``) and near pi (axis from the symmetric part).
    """
    m = np.asarray(R, dtype=float)
    s = so3_vee(m)
    cos_t = np.clip((np.trace(m, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    sin_t = np.linalg.norm(s, axis=-1)
    theta = np.arctan2(sin_t, cos_t)
    small = theta < SERIES_BELOW
    t2 = theta * theta
    ratio = np.where(small, 1 + t2 / 6 * (1 + 7 * t2 / 60), theta / np.where(small, 1.0, np.sin(theta)))
    w = ratio[..., None] * s
    near_pi = theta > _NEAR_PI
    if np.any(near_pi):
        sym = 0.5 * (m + np.swapaxes(m, -1, -2))
        # the others' rows are computed too and discarded: a denominator of 1 keeps an
        # identity rotation among them from dividing by zero (a warning to the user)
        kk = (sym - cos_t[..., None, None] * np.eye(3)) / np.where(near_pi, 1 - cos_t, 1.0)[..., None, None]
        diag = np.diagonal(kk, axis1=-2, axis2=-1)
        j = np.argmax(diag, axis=-1)
        col = np.take_along_axis(kk, j[..., None, None].repeat(3, -2), -1)[..., 0]
        dj = np.take_along_axis(diag, j[..., None], -1)
        k = col / np.sqrt(np.maximum(dj, 1e-300))
        sign = np.where(np.einsum("...i,...i->...", k, s) < 0, -1.0, 1.0)
        w = np.where(near_pi[..., None], (sign * theta)[..., None] * k, w)
    return w


def twist_from_transform(T: ArrayLike) -> FloatArray:
    """Logarithm of a rigid transform, the twist ``xi`` with ``exp(xi^) = T``, (..., 6)."""
    m = np.asarray(T, dtype=float)
    w = rotvec_from_rotation(m[..., :3, :3])
    # V^-1 of the SE(3) log is the inverse left Jacobian of SO(3)
    v = np.einsum("...ij,...j->...i", so3_left_jacobian_inv(w), m[..., :3, 3])
    return np.concatenate([v, w], -1)


def so3_left_jacobian_inv(omega: ArrayLike) -> FloatArray:
    """Inverse left Jacobian of SO(3), ``d log(exp(d) R) / d d`` at ``log R = omega``."""
    w = np.asarray(omega, dtype=float)
    t2 = np.einsum("...i,...i->...", w, w)
    theta = np.sqrt(t2)
    small = theta < SERIES_BELOW
    t = np.where(small, 1.0, theta)
    half = t / 2
    d = np.where(
        small,
        1 / 12 + t2 / 720 + t2 * t2 / 30240,
        (1 - half * np.cos(half) / np.sin(half)) / t**2,
    )
    # W^2 = w w^T - |w|^2 I: no matrix product
    out = (d[..., None, None] * w[..., :, None]) * w[..., None, :]
    out += (1.0 - d * t2)[..., None, None] * np.eye(3)
    out -= 0.5 * so3_hat(w)
    return out


def invert_transform(T: ArrayLike) -> FloatArray:
    """Inverse of a rigid transform without a general matrix inverse, (..., 4, 4)."""
    m = np.asarray(T, dtype=float)
    Rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out = np.zeros_like(m)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def adjoint_from_transform(T: ArrayLike, out: FloatArray | None = None) -> FloatArray:
    """Adjoint ``Ad_T = [[R, p^ R], [0, R]]`` acting on ``(v, omega)``, (..., 6, 6);
    written into ``out`` (any strides) when given."""
    m = np.asarray(T, dtype=float)
    R = m[..., :3, :3]
    if out is None:
        out = np.zeros(m.shape[:-2] + (6, 6))
    else:
        out[..., 3:, :3] = 0.0
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    # p^ R as p x each column of R: a stack of 3 x 3 products is several times slower
    out[..., :3, 3:] = np.swapaxes(cross(m[..., None, :3, 3], np.swapaxes(R, -1, -2)), -1, -2)
    return out


def adjoint_of_twist(xi: ArrayLike) -> FloatArray:
    """Lie bracket matrix ``ad_xi = [[w^, v^], [0, w^]]``, so ``ad_xi eta = [xi, eta]``."""
    t = np.asarray(xi, dtype=float)
    out = np.zeros(t.shape[:-1] + (6, 6))
    W = so3_hat(t[..., 3:])
    out[..., :3, :3] = W
    out[..., 3:, 3:] = W
    out[..., :3, 3:] = so3_hat(t[..., :3])
    return out


NORMAL_FROM = 0.65
"""The size of a direction's component below which its coordinate axis may make its normals
(:func:`normals_of`): above ``1/sqrt 3`` so that one always does, below a 45-degree axis'
``0.707`` so that such an axis does not sit at the switch."""


def normals_of(directions: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors normal to each direction and to each other, (..., 3) each.

    The first is ``d x e`` for the first coordinate axis ``e`` whose component of ``d`` is
    at most :data:`NORMAL_FROM` in size (one always is: the least is at most ``1/sqrt 3``),
    so the choice is smooth while no component crosses that level: an axis near a
    coordinate axis keeps its normals however a fit tilts it (choosing the least component
    swapped them at a tilt of a microradian, and with them what a held coordinate holds).
    """
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    a = np.abs(d)
    e = np.eye(3)[np.argmax(a <= NORMAL_FROM, axis=-1)]
    u1 = cross(d, e)
    u1 = u1 / np.linalg.norm(u1, axis=-1, keepdims=True)
    return u1, cross(d, u1)


def twist_from_line(direction: ArrayLike, point: ArrayLike, pitch: ArrayLike = 0.0) -> FloatArray:
    """Unit twist of a screw axis: ``(-omega x q + h omega, omega)`` with ``omega`` normalised.

    Parameters
    ----------
    direction : array_like, shape (..., 3)
        Axis direction; normalised here.
    point : array_like, shape (..., 3)
        Any point on the axis, mm.
    pitch : array_like, shape (...)
        Translation per radian, mm/rad; 0 for a revolute joint.
    """
    d = np.asarray(direction, dtype=float)
    w = d / np.linalg.norm(d, axis=-1, keepdims=True)
    q = np.asarray(point, dtype=float)
    h = np.asarray(pitch, dtype=float)[..., None]
    return np.concatenate([-cross(w, q) + h * w, w], -1)


def point_on_twist_axis(xi: ArrayLike) -> FloatArray:
    """The point of a rotational twist's axis closest to the origin, ``omega x v / |omega|^2``."""
    t = np.asarray(xi, dtype=float)
    w = t[..., 3:]
    return cross(w, t[..., :3]) / np.sum(w * w, -1, keepdims=True)


def rotation_from_quaternion(quat: ArrayLike) -> FloatArray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)``, shape (..., 3, 3)."""
    q = np.asarray(quat, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quaternion_from_rotation(R: ArrayLike) -> FloatArray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix, (..., 4)."""
    w = rotvec_from_rotation(R)
    theta = np.linalg.norm(w, axis=-1)
    small = theta < SERIES_BELOW
    t = np.where(small, 1.0, theta)
    s = np.where(small, 0.5 - theta**2 / 48, np.sin(t / 2) / t)
    return np.concatenate([np.cos(theta / 2)[..., None], s[..., None] * w], -1)


def se3_left_jacobian(xi: ArrayLike, terms: int = 30) -> FloatArray:
    """Left Jacobian of SE(3), ``sum_k ad_xi^k / (k+1)!``, shape (..., 6, 6).

    ``exp((xi + d)^) = exp((J d)^) exp(xi^)`` to first order in ``d``. Evaluated by its
    series, which converges for every ``xi`` (the translation enters linearly); ``terms``
    gives machine precision for rotation angles up to about 2 rad.
    """
    A = adjoint_of_twist(xi)
    out = np.broadcast_to(np.eye(6), A.shape).copy()
    term = out.copy()
    for k in range(1, terms):
        term = term @ A / (k + 1)
        out += term
    return out
