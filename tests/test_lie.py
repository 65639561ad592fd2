"""SE(3) algebra: round trips, closed forms against series, identities, CasADi twins."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm, logm

from casadical.kinematics import lie, symbolic

RNG = np.random.default_rng(7)


def random_twists(n: int, scale: float = 1.0) -> np.ndarray:
    xi = RNG.normal(size=(n, 6))
    xi[:, :3] *= 300
    xi[:, 3:] *= scale
    return xi


EDGE_ROTVECS = [
    np.zeros(3),
    np.array([1e-9, 0, 0]),
    np.array([0, 3e-3, 4e-3]),
    np.array([0.0, 0, 1e-2]),
    np.array([0, np.pi - 1e-7, 0]),
    np.array([np.pi, 0, 0]),
    np.array([1, 1, 1]) / np.sqrt(3) * (np.pi - 1e-4),
]


def test_hat_vee_round_trip() -> None:
    xi = random_twists(20)
    assert np.allclose(lie.se3_vee(lie.se3_hat(xi)), xi, atol=0)
    w = RNG.normal(size=(5, 3))
    v = RNG.normal(size=(5, 3))
    assert np.allclose(lie.so3_hat(w) @ v[..., None], np.cross(w, v)[..., None])


@pytest.mark.parametrize("scale", [1e-8, 1e-3, 0.5, 2.0])
def test_exp_matches_matrix_series(scale: float) -> None:
    for xi in random_twists(10, scale):
        assert np.allclose(lie.transform_from_twist(xi), expm(lie.se3_hat(xi)), rtol=1e-12, atol=1e-10)


def test_joint_exponentials_match_the_matrix_exponential() -> None:
    """Revolute, screw (pitch 7 mm/rad), prismatic and non-unit omegas, joint values from
    0 through 1e-9 to several turns, against scipy's expm of the 4x4 twist (its own seed:
    the module's generator depends on which tests ran before in the process; translations
    of thousands of mm are compared relative to their size)."""
    rng = np.random.default_rng(47)
    w = rng.normal(size=(3, 3))
    w[0] /= np.linalg.norm(w[0])
    point = rng.normal(size=(3, 3)) * 400
    twists = np.array(
        [
            lie.twist_from_line(w[0], point[0]),
            lie.twist_from_line(w[1], point[1], 7.0) * np.linalg.norm(w[1]),  # a screw, |omega| != 1
            np.r_[w[2] / np.linalg.norm(w[2]), 0, 0, 0],  # prismatic
            0.3 * lie.twist_from_line(w[2], point[2]),
        ]
    )
    q = np.concatenate([rng.uniform(-20, 20, (8, 4)), np.zeros((1, 4)), np.full((1, 4), 1e-9)])
    got = lie.joint_exponentials(twists, q)
    assert got.shape == (10, 4, 4, 4)
    for a in range(q.shape[0]):
        for i in range(4):
            want = expm(lie.se3_hat(twists[i] * q[a, i]))
            # expm's scaling and squaring loses digits at tens of radians: over 300 seeds the
            # two differ by at most 3.3e-10 of the entries' size
            assert np.allclose(got[a, i], want, rtol=1e-12, atol=1e-9 * max(1.0, np.abs(want).max())), (a, i)


def test_exp_pure_translation() -> None:
    xi = np.array([1.0, -2.0, 3.0, 0, 0, 0])
    T = lie.transform_from_twist(xi)
    assert np.array_equal(T[:3, :3], np.eye(3)) and np.allclose(T[:3, 3], xi[:3])


def test_log_round_trip_random_and_edges() -> None:
    xi = random_twists(200, 1.0)
    xi = xi[np.linalg.norm(xi[:, 3:], axis=1) < np.pi - 1e-3]
    assert np.allclose(lie.twist_from_transform(lie.transform_from_twist(xi)), xi, atol=1e-9)
    for w in EDGE_ROTVECS:
        R = lie.rotation_from_rotvec(w)
        w2 = lie.rotvec_from_rotation(R)
        assert np.allclose(lie.rotation_from_rotvec(w2), R, atol=1e-12)
        if np.linalg.norm(w) < np.pi - 1e-6:
            assert np.allclose(w2, w, atol=1e-12)
    # the edges in one batch (the identity beside rotations near pi): the same logarithms,
    # without a warning (the near-pi branch divided by zero at the identity's row)
    Rs = np.array([lie.rotation_from_rotvec(w) for w in EDGE_ROTVECS])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        batch = lie.rotvec_from_rotation(Rs)
    assert np.allclose(batch, [lie.rotvec_from_rotation(R) for R in Rs], atol=1e-15)


def test_log_matches_scipy_logm() -> None:
    for xi in random_twists(10, 0.8):
        T = lie.transform_from_twist(xi)
        assert np.allclose(lie.se3_vee(np.real(logm(T))), lie.twist_from_transform(T), atol=1e-8)


def test_adjoint_identity() -> None:
    """exp(Ad_g xi) = g exp(xi) g^-1."""
    for a, b in zip(random_twists(20), random_twists(20)):
        g = lie.transform_from_twist(a)
        lhs = lie.transform_from_twist(lie.adjoint_from_transform(g) @ b)
        rhs = g @ lie.transform_from_twist(b) @ lie.invert_transform(g)
        assert np.allclose(lhs, rhs, atol=1e-9)


def test_ad_is_bracket() -> None:
    a, b = random_twists(2)
    A, B = lie.se3_hat(a), lie.se3_hat(b)
    assert np.allclose(lie.se3_hat(lie.adjoint_of_twist(a) @ b), A @ B - B @ A)


def test_left_jacobian_inverse_by_finite_differences() -> None:
    w = np.array([0.3, -0.2, 0.5])
    R = lie.rotation_from_rotvec(w)
    J = lie.so3_left_jacobian_inv(w)
    h = 1e-7
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        fd = (
            lie.rotvec_from_rotation(lie.rotation_from_rotvec(d) @ R)
            - lie.rotvec_from_rotation(lie.rotation_from_rotvec(-d) @ R)
        ) / (2 * h)
        assert np.allclose(fd, J[:, k], atol=1e-7)


def test_quaternion_round_trip() -> None:
    R = lie.rotation_from_rotvec(RNG.normal(size=(50, 3)))
    assert np.allclose(lie.rotation_from_quaternion(lie.quaternion_from_rotation(R)), R, atol=1e-12)


def test_batched_shapes() -> None:
    xi = random_twists(12).reshape(3, 4, 6)
    T = lie.transform_from_twist(xi)
    assert T.shape == (3, 4, 4, 4)
    assert np.allclose(T[1, 2], lie.transform_from_twist(xi[1, 2]))
    assert lie.adjoint_from_transform(T).shape == (3, 4, 6, 6)


def test_twist_from_line() -> None:
    xi = lie.twist_from_line([0, 0, 2], [1, 0, 0], 0.5)
    assert np.allclose(xi, [0, -1, 0.5, 0, 0, 1])
    assert np.allclose(lie.point_on_twist_axis(lie.twist_from_line([0, 0, 1], [1, 2, 3])), [1, 2, 0])


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_casadi_twins_agree(kind: type) -> None:
    cases = list(random_twists(20, 1.0))
    cases += [np.concatenate([RNG.normal(size=3) * 100, w]) for w in EDGE_ROTVECS]
    x = kind.sym("x", 6)
    T = kind.sym("T", 4, 4)
    fexp = ca.Function("f", [x], [symbolic.transform_from_twist(x)])
    flog = ca.Function("g", [T], [symbolic.twist_from_transform(T)])
    fad = ca.Function("a", [T], [symbolic.adjoint_from_transform(T)])
    fjl = ca.Function("j", [x], [symbolic.so3_left_jacobian_inv(x[3:])])
    for xi in cases:
        Tn = lie.transform_from_twist(xi)
        assert np.abs(np.array(fexp(xi)) - Tn).max() < 1e-12 * max(1, np.abs(Tn).max())
        assert np.abs(np.array(flog(Tn)).ravel() - lie.twist_from_transform(Tn)).max() < 1e-12 * max(
            1, np.abs(xi).max()
        )
        assert np.abs(np.array(fad(Tn)) - lie.adjoint_from_transform(Tn)).max() < 1e-12 * max(1, np.abs(Tn).max())
        assert np.abs(np.array(fjl(xi)) - lie.so3_left_jacobian_inv(xi[3:])).max() < 1e-12


def test_casadi_exp_derivative_at_zero_is_finite() -> None:
    x = ca.SX.sym("x", 6)
    J = ca.Function("J", [x], [ca.jacobian(ca.vec(symbolic.transform_from_twist(x)), x)])
    val = np.array(J(np.zeros(6)))
    assert np.all(np.isfinite(val))
    # d exp / d xi at 0 is the hat map itself
    h = 1e-6
    fd = (lie.transform_from_twist(np.eye(6)[2] * h) - lie.transform_from_twist(-np.eye(6)[2] * h)) / (2 * h)
    assert np.allclose(val[:, 2].reshape(4, 4, order="F"), fd, atol=1e-8)


def test_se3_left_jacobian_by_finite_differences() -> None:
    xi = np.array([30.0, -20.0, 10.0, 0.3, -0.2, 0.4])
    J = lie.se3_left_jacobian(xi)
    h = 1e-6
    T0inv = lie.invert_transform(lie.transform_from_twist(xi))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        fd = (
            lie.twist_from_transform(lie.transform_from_twist(xi + d) @ T0inv)
            - lie.twist_from_transform(lie.transform_from_twist(xi - d) @ T0inv)
        ) / (2 * h)
        assert np.allclose(fd, J[:, k], atol=1e-6)


def test_array_functions_equal_casadi_calls() -> None:
    """The buffer interface gives the plain call's dense results: matrix arguments in
    column-major order, sparse outputs densified, empty outputs, from several threads."""
    from concurrent.futures import ThreadPoolExecutor

    from casadical.kinematics.arrayfn import ArrayFunction

    x = ca.SX.sym("x", 3)
    M = ca.SX.sym("M", 2, 3)
    fn = ca.Function("f", [x, M], [M @ x, ca.jacobian(ca.sin(x), x), ca.SX(0, 3), ca.vec(M.T) * x[0]])
    af = ArrayFunction(fn)
    calls = [(RNG.normal(size=3), RNG.normal(size=(2, 3))) for _ in range(40)]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda a: af(*a), calls))
    for (xv, Mv), out in zip(calls, got):
        want = [np.array(v) for v in fn(xv, Mv)]
        assert [o.shape for o in out] == [w.shape for w in want] == [(2, 1), (3, 3), (0, 3), (6, 1)]
        for o, w in zip(out, want):
            assert np.array_equal(o, w)
    with pytest.raises(ValueError, match="argument 1"):
        af(np.zeros(3), np.zeros(5))


def test_an_axis_near_a_coordinate_axis_keeps_its_normals_however_a_fit_tilts_it():
    """Axes along x, y and z tilted by up to 10 mrad in random directions (a calibrated
    model's, or a start from an earlier calibration) keep the normals of the exact axis to
    the tilt's size, and stay normal to the axis and to each other: a held coordinate holds
    the same direction at the start and at the solution. Choosing the least component (the
    rule before) swapped them at a tilt of a microradian, and the held rigid motion of a
    contacts fit with them (the paper's robot drifted 563 m along axis 1)."""
    rng = np.random.default_rng(3)
    for e in np.eye(3):
        a = np.array(lie.normals_of(e))
        for _ in range(200):
            d = e + rng.normal(0.0, 1.0, 3) * rng.uniform(1e-7, 1e-2)
            b = np.array(lie.normals_of(d))
            d /= np.linalg.norm(d)
            assert np.abs(b - a).max() < 3 * np.abs(d - e).max() + 1e-12
            assert np.abs(b @ d).max() < 1e-12 and abs(b[0] @ b[1]) < 1e-12
            assert np.allclose(np.linalg.norm(b, axis=1), 1.0)
