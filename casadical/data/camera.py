"""A camera that sees a calibration board: pinhole projection with radial-tangential
distortion, the board's pose from one image, the pose of what does not move fitted to every
image, and the hand-eye transform in closed form.

A camera row is one board point seen in one image: its pixel ``(u, v)`` at the row's
readings. Two mounts:

* ``hand`` (eye-in-hand): the camera is the robot's tool frame (the optical frame: z along
  the view, x to the image's right, y down, as OpenCV's), the board is fixed; the unknown is
  the board's pose in the base frame;
* ``fixed`` (eye-to-hand): the camera is fixed, the board is the robot's tool frame (its
  points in that frame); the unknown is the camera's pose in the base frame.

Either way the point in the camera is ``x = C^-1 B p`` for the camera's pose ``C``, the board's
``B`` and the board point ``p``; the row's residual is the projection of ``x`` less the
measured pixel, in pixels. The fixed frame's pose is fitted with every model (from the images'
own board poses, then Gauss-Newton on every row) and eliminated like a plane's geometry.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.errors import CalibrationError
from casadical.kinematics.lie import invert_transform, rotvec_from_rotation, so3_hat, transform_from_twist

MOUNTS = ("hand", "fixed")


@dataclass(frozen=True, eq=False)
class Camera:
    """A camera's intrinsics and the board it sees.

    Attributes
    ----------
    mount : {"hand", "fixed"}
        ``hand``: on the flange (the robot's tool is the camera), the board fixed;
        ``fixed``: the camera fixed, the board on the flange (the tool is the board).
    matrix : tuple of float
        ``(fx, fy, cx, cy)``, pixels (OpenCV's camera matrix).
    distortion : tuple of float
        ``(k1, k2, p1, p2, k3)``, OpenCV's order (fewer are padded with zeros).
    size : tuple of int
        Image width and height, pixels: a pixel outside is refused.
    board : ndarray, shape (P, 3)
        The board's points in its own frame, mm; a row names one by its index.
    fit_intrinsics : bool
        Fit the matrix and the distortion with the model (from these values), beside the
        fixed pose; False: they are known.
    max_view_deg : float
        The most a planar board's normal may turn from the line of sight to its centre in an
        image that is simulated or designed (a board detector loses the corners of a board
        seen more obliquely; OpenCV's chessboard detector beyond about 60 to 70 degrees).
        Measured images are not judged by it.
    """

    mount: str
    matrix: tuple[float, float, float, float]
    distortion: tuple[float, ...]
    size: tuple[int, int]
    board: NDArray[np.float64]
    fit_intrinsics: bool = False
    max_view_deg: float = 60.0

    def __post_init__(self) -> None:
        if not 0 < float(self.max_view_deg) <= 90:
            raise CalibrationError(f"camera max_view_angle_deg: {self.max_view_deg!r}; expected above 0 and at most 90")
        if self.mount not in MOUNTS:
            raise CalibrationError(f"camera mount {self.mount!r}; expected one of {', '.join(MOUNTS)}")
        m = tuple(float(x) for x in self.matrix)
        if len(m) != 4 or not all(np.isfinite(m)) or m[0] <= 0 or m[1] <= 0:
            raise CalibrationError("camera matrix: expected fx, fy > 0 and cx, cy, finite (pixels)")
        d = tuple(float(x) for x in self.distortion)
        if len(d) > 5 or not all(np.isfinite(d)):
            raise CalibrationError("camera distortion: expected at most 5 finite numbers (k1, k2, p1, p2, k3)")
        size = tuple(int(x) for x in self.size)
        if len(size) != 2 or min(size) <= 0:
            raise CalibrationError("camera image size: expected a width and a height > 0 (pixels)")
        board = np.array(self.board, dtype=float).reshape(-1, 3)
        if len(board) < 4 or not np.all(np.isfinite(board)):
            raise CalibrationError("camera board: expected at least 4 points of 3 finite coordinates (mm)")
        object.__setattr__(self, "matrix", m)
        object.__setattr__(self, "distortion", d + (0.0,) * (5 - len(d)))
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "board", board)

    @property
    def intrinsics(self) -> NDArray[np.float64]:
        """``(fx, fy, cx, cy, k1, k2, p1, p2, k3)``, (9,)."""
        return np.array(self.matrix + self.distortion)

    def with_intrinsics(self, values: NDArray[np.float64]) -> Camera:
        """The camera with other intrinsics (9 values, :attr:`intrinsics`' order)."""
        v = [float(x) for x in values]
        return dataclasses.replace(self, matrix=tuple(v[:4]), distortion=tuple(v[4:9]))

    @property
    def unknowns(self) -> int:
        """Parameters fitted with the model: the fixed pose's 6, and the intrinsics' 9 when fitted."""
        return 6 + (9 if self.fit_intrinsics else 0)

    @property
    def planar(self) -> bool:
        """True when the board's points lie in its z = 0 plane (a chessboard, a marker grid)."""
        return bool(np.all(np.abs(self.board[:, 2]) < 1e-9))


def view_angle_deg(cam: Camera, C: NDArray[np.float64], B: NDArray[np.float64]) -> NDArray[np.float64]:
    """The angle, degrees, between a planar board's normal and the line of sight from its
    points' centre to the camera, (M,), for the camera's poses ``C`` and the board's ``B``
    (M, 4, 4) in one frame; 0 for a board that is not planar (no normal to judge)."""
    if not cam.planar:
        return np.zeros(len(C))
    centre = B[:, :3, :3] @ cam.board.mean(axis=0) + B[:, :3, 3]
    sight = C[:, :3, 3] - centre
    cos = np.abs(np.einsum("mi,mi->m", B[:, :3, 2], sight)) / np.maximum(np.linalg.norm(sight, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def chessboard(columns: int, rows: int, square_mm: float) -> NDArray[np.float64]:
    """The inner corners of a chessboard (or the points of a grid), shape (columns * rows, 3):
    index ``i`` at ``(i % columns, i // columns, 0)`` squares, as OpenCV orders them."""
    if columns < 2 or rows < 2 or not (np.isfinite(square_mm) and square_mm > 0):
        raise CalibrationError("board: expected at least 2 columns and 2 rows, and a square size > 0 (mm)")
    i = np.arange(columns * rows)
    return np.column_stack([(i % columns) * square_mm, (i // columns) * square_mm, np.zeros(i.size)])


def intrinsics_derivative(cam: Camera, x: NDArray[np.float64]) -> NDArray[np.float64]:
    """The pixels' derivative (m, 2, 9) with respect to the intrinsics
    ``(fx, fy, cx, cy, k1, k2, p1, p2, k3)`` at points ``x`` (m, 3) in the camera frame."""
    fx, fy, _, _ = cam.matrix
    k1, k2, p1, p2, k3 = cam.distortion
    a, b = x[:, 0] / x[:, 2], x[:, 1] / x[:, 2]
    r2 = a * a + b * b
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    D = np.zeros((len(x), 2, 9))
    D[:, 0, 0] = a * rad + 2 * p1 * a * b + p2 * (r2 + 2 * a * a)
    D[:, 1, 1] = b * rad + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b
    D[:, 0, 2] = D[:, 1, 3] = 1.0
    for k, power in ((4, 1), (5, 2), (8, 3)):
        D[:, 0, k] = fx * a * r2**power
        D[:, 1, k] = fy * b * r2**power
    D[:, 0, 6], D[:, 1, 6] = fx * 2 * a * b, fy * (r2 + 2 * b * b)
    D[:, 0, 7], D[:, 1, 7] = fx * (r2 + 2 * a * a), fy * 2 * a * b
    return D


def projected(cam: Camera, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pixels (m, 2) of points ``x`` (m, 3) in the camera frame (mm) and their derivative
    with respect to ``x``, shape (m, 2, 3)."""
    fx, fy, _, _ = cam.matrix
    k1, k2, p1, p2, k3 = cam.distortion
    z = x[:, 2]
    a, b = x[:, 0] / z, x[:, 1] / z
    r2 = a * a + b * b
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    ad = a * rad + 2 * p1 * a * b + p2 * (r2 + 2 * a * a)
    bd = b * rad + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b
    uv = np.column_stack([fx * ad + cam.matrix[2], fy * bd + cam.matrix[3]])
    D = np.empty((len(x), 2, 2))  # d(ad, bd) / d(a, b)
    D[:, 0, 0] = rad + 2 * a * a * drad + 2 * p1 * b + 6 * p2 * a
    D[:, 0, 1] = 2 * a * b * drad + 2 * p1 * a + 2 * p2 * b
    D[:, 1, 0] = D[:, 0, 1]
    D[:, 1, 1] = rad + 2 * b * b * drad + 6 * p1 * b + 2 * p2 * a
    D[:, 0] *= fx
    D[:, 1] *= fy
    P = np.zeros((len(x), 2, 3))  # d(a, b) / dx
    P[:, 0, 0] = P[:, 1, 1] = 1 / z
    P[:, 0, 2] = -a / z
    P[:, 1, 2] = -b / z
    return uv, D @ P


def normalised(cam: Camera, uv: NDArray[np.float64]) -> NDArray[np.float64]:
    """The undistorted normalised image coordinates ``(x/z, y/z)`` of pixels (m, 2): the
    distortion inverted by fixed-point iteration (OpenCV's ``undistortPoints``)."""
    fx, fy, cx, cy = cam.matrix
    k1, k2, p1, p2, k3 = cam.distortion
    ad, bd = (uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy
    a, b = ad.copy(), bd.copy()
    for _ in range(20):
        r2 = a * a + b * b
        rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        a = (ad - 2 * p1 * a * b - p2 * (r2 + 2 * a * a)) / rad
        b = (bd - p1 * (r2 + 2 * b * b) - 2 * p2 * a * b) / rad
    return np.column_stack([a, b])


def board_in_camera(cam: Camera, points: NDArray[np.int_], uv: NDArray[np.float64]) -> NDArray[np.float64]:
    """The board's pose in the camera frame (4, 4) from one image's pixels ``uv`` (m, 2) of
    its points ``points`` (m,): a homography of the undistorted pixels for a planar board
    (Zhang), the direct linear transform otherwise, its rotation the nearest one; a first
    guess (no refinement: the joint fit refines it).

    Raises
    ------
    CalibrationError
        When the image has too few points (4 on a planar board, 6 otherwise) or they are
        degenerate.
    """
    P = cam.board[points]
    xy = normalised(cam, uv)
    m = len(points)
    if cam.planar:
        if m < 4:
            raise CalibrationError(f"an image with {m} board points: a planar board's pose needs 4")
        A = np.zeros((2 * m, 9))
        X, Y = P[:, 0], P[:, 1]
        A[0::2, 0:3] = np.column_stack([X, Y, np.ones(m)])
        A[0::2, 6:9] = -xy[:, :1] * np.column_stack([X, Y, np.ones(m)])
        A[1::2, 3:6] = np.column_stack([X, Y, np.ones(m)])
        A[1::2, 6:9] = -xy[:, 1:] * np.column_stack([X, Y, np.ones(m)])
        H = np.linalg.svd(A)[2][-1].reshape(3, 3)
        s = 2.0 / (np.linalg.norm(H[:, 0]) + np.linalg.norm(H[:, 1]))
        H = H * s * (1.0 if H[2, 2] > 0 else -1.0)  # the board in front of the camera
        r1, r2, t = H[:, 0], H[:, 1], H[:, 2]
        M = np.column_stack([r1, r2, np.cross(r1, r2)])
    else:
        if m < 6:
            raise CalibrationError(f"an image with {m} board points: a board's pose needs 6")
        A = np.zeros((2 * m, 12))
        Ph = np.column_stack([P, np.ones(m)])
        A[0::2, 0:4] = Ph
        A[0::2, 8:12] = -xy[:, :1] * Ph
        A[1::2, 4:8] = Ph
        A[1::2, 8:12] = -xy[:, 1:] * Ph
        Pm = np.linalg.svd(A)[2][-1].reshape(3, 4)
        s = 1.0 / np.cbrt(np.linalg.det(Pm[:, :3])) if abs(np.linalg.det(Pm[:, :3])) > 0 else 1.0
        Pm = Pm * s
        if np.mean(Pm[2] @ Ph.T) < 0:
            Pm = -Pm
        M, t = Pm[:, :3], Pm[:, 3]
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    if not np.all(np.isfinite(R)) or not np.isfinite(t).all():
        raise CalibrationError("an image's board points are degenerate (on a line?)")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _images(frames: NDArray[np.float64]) -> list[NDArray[np.int_]]:
    """Rows grouped by image: rows whose frames are equal (one image's points)."""
    key = np.round(frames[:, :3, :].reshape(len(frames), -1), 9)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    return [np.flatnonzero(inverse.reshape(-1) == k) for k in range(inverse.max() + 1)]


def image_poses(
    cam: Camera, frames: NDArray[np.float64], points: NDArray[np.int_], uv: NDArray[np.float64], keep=None
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    """Each image's frame and its board pose in the camera (:func:`board_in_camera`), for the
    images of rows ``keep`` (a mask; all rows by default) with enough points and not
    degenerate."""
    F, T = [], []
    for rows in _images(frames):
        rows = rows if keep is None else rows[keep[rows]]
        if len(rows) < (4 if cam.planar else 6):
            continue
        try:
            T.append(board_in_camera(cam, points[rows], uv[rows]))
        except CalibrationError:
            continue
        F.append(frames[rows[0]])
    return F, T


def camera_and_board(
    cam: Camera, frames: NDArray[np.float64], fixed: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The camera's and the board's poses per row (m, 4, 4) from the rows' moving ``frames``
    (the robot's) and the ``fixed`` pose (4, 4) of the other."""
    other = np.broadcast_to(fixed, frames.shape)
    return (frames, other) if cam.mount == "hand" else (other, frames)


def camera_residuals(
    cam: Camera,
    fixed: NDArray[np.float64],
    frames: NDArray[np.float64],
    points: NDArray[np.int_],
    uv: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Pixel residuals (m, 2), model minus measured, their derivative with respect to each
    row's moving frame under a spatial twist ``(v, w)`` (m, 2, 6), and with respect to the
    fixed pose's spatial twist, then (where the camera fits them) the intrinsics,
    (m, 2, 6 or 15)."""
    C, B = camera_and_board(cam, frames, fixed)
    Pb = np.einsum("mab,mb->ma", B[:, :3, :3], cam.board[points]) + B[:, :3, 3]  # in the base
    Rt = np.swapaxes(C[:, :3, :3], 1, 2)
    x = np.einsum("mab,mb->ma", Rt, Pb - C[:, :3, 3])
    pix, dx = projected(cam, x)
    # the board moved by (v, w): x gains Rt (v + w x P); the camera moved: x loses it
    M = np.concatenate([Rt, -Rt @ so3_hat(Pb)], axis=2)  # (m, 3, 6)
    dB = dx @ M
    sign = -1.0 if cam.mount == "hand" else 1.0
    dq = -sign * dB
    if cam.fit_intrinsics:
        dq = np.concatenate([dq, intrinsics_derivative(cam, x)], axis=2)
    return pix - uv, sign * dB, dq


def _mean_pose(T: NDArray[np.float64]) -> NDArray[np.float64]:
    U, _, Vt = np.linalg.svd(T[:, :3, :3].sum(0))
    out = np.eye(4)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    out[:3, 3] = T[:, :3, 3].mean(0)
    return out


def fitted_fixed_pose(
    cam: Camera,
    frames: NDArray[np.float64],
    points: NDArray[np.int_],
    uv: NDArray[np.float64],
    weights: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The pose of what does not move (4, 4) that best fits the rows in the weighted least
    squares of their pixels: the board's in the base frame (``hand``) or the camera's
    (``fixed``), and the intrinsics (9,: fitted with it where the camera fits them, else its
    own). Started from the mean of every image's own (:func:`board_in_camera`), then
    Levenberg-Marquardt.

    Raises
    ------
    CalibrationError
        When no image has enough points for its board pose.
    """
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    guesses = [
        F @ Tcb if cam.mount == "hand" else F @ invert_transform(Tcb)
        for F, Tcb in zip(*image_poses(cam, frames, points, uv, w > 0))
    ]
    if not guesses:
        raise CalibrationError("no image has enough board points for its pose")
    T = _mean_pose(np.array(guesses))
    sw = np.sqrt(w)[:, None]
    k = cam.unknowns

    def at(T: NDArray[np.float64], c: Camera):
        r, _, dq = camera_residuals(c, T, frames, points, uv)
        return (r * sw).reshape(-1), (dq * sw[..., None]).reshape(-1, k)

    c = cam
    r, J = at(T, c)
    lam = 1e-6
    for _ in range(200):
        A, g = J.T @ J, J.T @ r
        step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-300), -g)
        trial = transform_from_twist(step[:6]) @ T
        tc = c.with_intrinsics(c.intrinsics + step[6:]) if k > 6 else c
        tr, tJ = at(trial, tc)
        if np.all(np.isfinite(tr)) and tr @ tr <= r @ r:
            done = (r @ r - tr @ tr) <= 1e-15 * (r @ r) or np.abs(step[:6]).max() < 1e-13 * max(
                1.0, float(np.abs(T[:3, 3]).max())
            )
            T, c, r, J, lam = trial, tc, tr, tJ, max(lam / 10, 1e-15)
            if done:
                break
        else:
            lam *= 10
            if lam > 1e10:
                break
    return T, c.intrinsics


def hand_eye(A: NDArray[np.float64], B: NDArray[np.float64]) -> NDArray[np.float64]:
    """``X`` (4, 4) with ``A_i X = X B_i`` for relative motions ``A``, ``B`` (k, 4, 4), in the
    least squares of Park and Martin (1994): the rotation from the motions' rotation vectors
    (``R_X = (M^T M)^(-1/2) M^T``, ``M = sum b a^T``), then the translation from
    ``(R_A - I) t_X = R_X t_B - t_A``. Needs two motions about axes that are not parallel."""
    a = rotvec_from_rotation(A[:, :3, :3])
    b = rotvec_from_rotation(B[:, :3, :3])
    M = b.T @ a  # sum_i b_i a_i^T
    vals, vecs = np.linalg.eigh(M.T @ M)
    if vals.min() <= 1e-12 * max(vals.max(), 1e-300):
        raise CalibrationError("hand-eye: the motions turn about parallel axes; turn the wrist about two more")
    R = vecs @ np.diag(vals**-0.5) @ vecs.T @ M.T
    C = (A[:, :3, :3] - np.eye(3)).reshape(-1, 3)
    d = (np.einsum("ab,kb->ka", R, B[:, :3, 3]) - A[:, :3, 3]).reshape(-1)
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, np.linalg.lstsq(C, d, rcond=None)[0]
    return X


def hand_eye_tools(
    cam: Camera,
    flanges: NDArray[np.float64],
    points: NDArray[np.int_],
    uv: NDArray[np.float64],
) -> list[NDArray[np.float64]]:
    """Closed forms of the tool (the camera's or the board's pose in the flange frame,
    (4, 4)) from the rows' modelled ``flanges`` (m, 4, 4: the flange's pose at each row, the
    tool left out) and their pixels: each image's board pose (:func:`board_in_camera`) and
    the hand-eye equation (:func:`hand_eye`) between consecutive images, and between every
    pair of images; none when fewer than three images give a pose, or their motions turn
    about one axis.

    The two differ where the flanges are modelled tens of mm off: on the UR5 (42 mm off),
    11 images of a camera on the flange gave 142 mm and 7.6 degrees from consecutive images,
    78 mm and 17 degrees from every pair; 43 images 18 mm and 7.9 against 3.5 mm and 1.0. The
    caller keeps the one that fits the images best."""
    F, T = image_poses(cam, flanges, points, uv)
    if len(F) < 3:
        return []
    F, T = np.array(F), np.array(T)
    out = []
    for i, j in ((np.arange(len(F) - 1), np.arange(1, len(F))), np.triu_indices(len(F), 1)):
        A = invert_transform(F[j]) @ F[i]
        B = T[j] @ invert_transform(T[i]) if cam.mount == "hand" else invert_transform(T[j]) @ T[i]
        try:
            out.append(hand_eye(A, B))
        except CalibrationError:
            continue
    return out


def check_pixels(cam: Camera, points: NDArray[np.int_], uv: NDArray[np.float64], where: str) -> None:
    """Raise :class:`CalibrationError` naming ``where`` for a point index not on the board or
    a pixel outside the image (or not finite)."""
    bad = np.flatnonzero((points < 0) | (points >= len(cam.board)))
    if bad.size:
        raise CalibrationError(
            f"{where}: board point {int(points[bad[0]])} is not on the board (0 to {len(cam.board) - 1})"
        )
    w, h = cam.size
    out = ~np.all(np.isfinite(uv), axis=1) | (uv[:, 0] < 0) | (uv[:, 0] > w) | (uv[:, 1] < 0) | (uv[:, 1] > h)
    if out.any():
        u, v = uv[np.flatnonzero(out)[0]]
        raise CalibrationError(f"{where}: pixel ({u:g}, {v:g}) is outside the {w} x {h} image")
