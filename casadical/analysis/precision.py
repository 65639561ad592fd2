"""The precision gate: how accurate the data make the model where it matters, predicted
from the result's own covariance, against the accuracy a user asks for.

Rank alone says whether the data determine the model, not how well: one configuration
re-read a hundred times with encoder jitter, or every joint moved by a few hundredths of a
radian, determines every direction, a million times worse than poses spread over the
joint ranges, and fits its own data as well as good poses do. What the data determined is
in the covariance, so the gate predicts the error a user will see over the joint ranges:
parameters drawn from the covariance (the Cramer-Rao bound the studies and ``design`` use,
to first order), the largest error over random configurations of the model's ranges at
the points the data measure (the paper's four tool points for full poses, the tool
origin for positions only, the targets with targets), its median and 95th percentile over
the draws. A result whose 95th percentile exceeds the accuracy asked for
(:attr:`~casadical.analysis.verdict.VerdictOptions.accuracy_mm`, by default
:data:`ACCURACY_SIGMAS` times the stated position noise) is ``imprecise``, never ``ok``.

The covariance is the stated noise's, scaled up by the residuals' own noise where that is
larger (``sigma_ratio`` above 1): a fit that shows more noise than stated is no more
precise than its residuals say. A model-limited fit (errors the model lacks above the
noise) is judged the same way at the noise its folds show: the covariance scaled by the
larger of the sigma ratio and the cross-validated ratio, the error it cannot remove (the
cross-validated 95th percentile, :attr:`Precision.model_error_mm`) added to the predicted
error, and, unless an accuracy is asked for, the default accuracy scaled with that noise:
the figure a user who stated the residuals' noise would get.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from casadical.analysis.accuracy import Points, tool_point_jacobian
from casadical.coordinates.jacobian import free_basis, tool_origin_jacobian
from casadical.data.measurements import sample_configurations
from casadical.kinematics.model import Robot
from casadical.memo import Memo
from casadical.problem import Problem

ACCURACY_SIGMAS = 10.0
"""The default accuracy, in units of the stated position noise: 0.2 mm for a tracker's
0.02 mm. Calibrations from 100 random poses of the paper's robots predict a 95th
percentile of 1.5 to 2.5 noise units (README, Verdicts)."""

PRECISION_POSES = 500
"""Random configurations over the model's joint ranges the predicted error is the largest
over."""

PRECISION_DRAWS = 100
"""Draws from the covariance behind the median and the 95th percentile."""

LOOSE_AXIS_RAD = 0.1
"""A joint axis whose direction's standard deviation, at the noise the residuals show,
exceeds this (rad) is named: first order no longer describes it, and the measured points,
which barely see it, hide an error that a tool mounted elsewhere inherits (one reflector a
millimetre from axis 6, positions only, an unmodelled joint error: 0.7 rad)."""

WEAK_RATIO = 1e-2
"""A direction whose information per pose is below this fraction of what poses spread over
the ranges give (its standard deviation per pose 10 times theirs) is named as poorly
determined."""


@dataclass(frozen=True, kw_only=True)
class Precision:
    """How accurate the data make the model over the joint ranges (predicted).

    Attributes
    ----------
    median_mm, p95_mm : float
        Median and 95th percentile, over draws from the covariance, of the largest error
        over :attr:`poses` random configurations at :attr:`points`.
    accuracy_mm : float
        The accuracy asked for; ``p95_mm`` above it makes the result ``imprecise``.
    points : str
        Where the error is measured, in words.
    poses, draws : int
    noise_scale : float
        The factor the stated noise's covariance was scaled by (``max(1, sigma_ratio)``).
    weak : list of str
        Coordinates with a visible share in the directions these data determine
        :data:`WEAK_RATIO` times worse per pose, or worse, than poses spread over the
        ranges (at the start model).
    weakest : float
        The smallest such ratio (1: as well as spread poses).
    """

    median_mm: float
    p95_mm: float
    accuracy_mm: float
    points: str
    poses: int
    draws: int
    noise_scale: float = 1.0
    model_error_mm: float = 0.0
    weak: list[str] = field(default_factory=list)
    weakest: float = 1.0

    @property
    def total_p95_mm(self) -> float:
        """The 95th percentile plus the error the model cannot remove."""
        return self.p95_mm + self.model_error_mm

    @property
    def precise(self) -> bool:
        """The 95th percentile, with the error the model cannot remove, is within the
        accuracy asked for."""
        return bool(self.total_p95_mm <= self.accuracy_mm)

    def as_dict(self) -> dict[str, Any]:
        return {
            "median_mm": self.median_mm,
            "p95_mm": self.p95_mm,
            "accuracy_mm": self.accuracy_mm,
            "precise": self.precise,
            "points": self.points,
            "poses": self.poses,
            "draws": self.draws,
            "noise_scale": self.noise_scale,
            "model_error_mm": self.model_error_mm,
            "weak": list(self.weak),
            "weakest": self.weakest,
        }

    def line(self) -> str:
        """The prediction in words."""
        out = (
            f"predicted largest error over the joint ranges {self.median_mm:.3g} mm (median; 95th percentile "
            f"{self.p95_mm:.3g} mm, accuracy asked {self.accuracy_mm:.3g} mm) at {self.points}"
        )
        if self.model_error_mm:
            out += f", plus the {self.model_error_mm:.3g} mm (cross-validated 95th percentile) the model cannot remove"
        if self.weak:
            out += f"; poorly determined: {', '.join(self.weak[:8])}{' ...' if len(self.weak) > 8 else ''}"
        return out


def predicted_precision(
    robot: Robot,
    problem: Problem,
    covariance: NDArray[np.float64],
    *,
    accuracy_mm: float,
    noise_scale: float = 1.0,
    poses: int = PRECISION_POSES,
    draws: int = PRECISION_DRAWS,
    seed: int = 0,
) -> Precision:
    """The predicted error of ``robot`` over the start model's joint ranges, at the points
    ``problem.data`` measure, for parameters with ``covariance`` (in the coordinates of
    ``problem.coordinate_names()``) times ``noise_scale**2``.

    Parameters
    ----------
    robot : Robot
        The calibrated model (in the frame of the data).
    problem : Problem
    covariance : ndarray, shape (k, k)
    accuracy_mm : float
    noise_scale : float
    poses, draws, seed : int

    Returns
    -------
    Precision
    """
    w, V = np.linalg.eigh(0.5 * (covariance + covariance.T))
    live = w > 1e-14 * max(float(w.max(initial=0.0)), 1e-300)
    L = V[:, live] * (noise_scale * np.sqrt(w[live]))
    motor, normal = _samples(problem.nominal, poses, L.shape[1], draws, seed)
    if L.shape[1] == 0:
        median = p95 = 0.0
    else:
        # the Jacobian is linear in the basis' columns: taken in the covariance factor's
        # columns at once, J (basis L) = (J basis) L without the (6N, k) product
        basis = free_basis(robot, problem.replace(unknowns=problem.unknowns.replace(hold=frozenset()))).combined(L)
        payload = problem.data.payloads_spread(poses)
        errors = _largest_errors(robot, motor, basis, normal, Points.measured(robot, problem.data), payload)
        median, p95 = _percentiles(errors, (50.0, 95.0))
    return Precision(
        median_mm=median,
        p95_mm=p95,
        accuracy_mm=float(accuracy_mm),
        points=Points.measured(robot, problem.data).label,
        poses=poses,
        draws=draws,
        noise_scale=float(noise_scale),
    )


_SAMPLES: Memo[tuple[NDArray[np.float64], NDArray[np.float64]]] = Memo(64)


def _samples(
    nominal: Robot, poses: int, r: int, draws: int, seed: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The configurations over ``nominal``'s ranges (``poses``, n) and the standard normal
    draws (r, ``draws``) of the stream ``seed``, in that order: the same for every fit
    of a model (remembered, read-only: a study's trials ask for them hundreds of times)."""

    def make() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        rng = np.random.default_rng(seed)
        motor = sample_configurations(nominal, poses, rng)
        normal = rng.standard_normal((r, draws))
        for a in (motor, normal):
            a.flags.writeable = False
        return motor, normal

    return _SAMPLES.get((nominal.ranges.tobytes(), nominal.ratios.tobytes(), poses, r, draws, seed), make)


def _percentiles(x: NDArray[np.float64], q: tuple[float, ...]) -> tuple[float, ...]:
    """``np.percentile(x, q)`` (its linear rule) of a short vector, on one sort: numpy's
    general path costs more than the draws' largest errors it summarises."""
    s = np.sort(x)
    out = []
    for p in q:
        h = (len(s) - 1) * p / 100.0
        i = min(int(h), len(s) - 1)
        j = min(i + 1, len(s) - 1)
        out.append(float(s[i] + (h - i) * (s[j] - s[i])))
    return tuple(out)


SCREEN_POSES = 100
"""The configurations, of those with the largest error's standard deviation, the draws are
evaluated at (the largest error of a draw is almost always among them)."""

SCREEN = 0.5
"""Points whose error's standard deviation is below this fraction of the largest are left
out of the draws: they hold the largest error of a draw too rarely to change its
quantiles, and the draws cost a fraction."""


def _largest_errors(
    robot: Robot,
    motor: NDArray[np.float64],
    basis: Any,
    draws: NDArray[np.float64],
    points: Points,
    payload: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Per draw (the columns of ``draws``, (r, D): coefficients of ``basis``' r columns)
    the largest error over the poses and points, to first order (as
    :func:`~casadical.analysis.accuracy.sampled_max_errors`). Points of the tool frame are
    moved through the frame's error twist (six rows a pose, whatever the number of
    points), in single precision: a summary's quantiles, not a solve."""
    r = basis.k
    if np.any(points.target >= 0):
        _, D = tool_point_jacobian(robot, motor, basis, points)
        A = D.reshape(-1, 3, r)  # (poses * points, 3, r)
        sd = np.sqrt(np.einsum("par,par->p", A, A))
        keep = sd >= SCREEN * sd.max(initial=0.0)
        moved = (A[keep].reshape(-1, r) @ draws).reshape(-1, 3, draws.shape[1])
        return np.sqrt(np.einsum("pas,pas->ps", moved, moved)).max(axis=0)
    # (N, 6, r): the tool origin's displacement a and the frame's rotation w; a point x
    # of the tool frame moves by a + w x (x - o)
    A, poses = tool_origin_jacobian(robot, motor, basis, payload)
    if len(motor) > SCREEN_POSES:
        # the largest error of a draw is at the poses the covariance moves most: the draws
        # over those alone (the arm of a point is at most the points' largest radius)
        reach = float(np.abs(points.xyz).sum(axis=1).max(initial=0.0))
        sd = np.sqrt(np.einsum("nar,nar->n", A[:, :3], A[:, :3])) + reach * np.sqrt(
            np.einsum("nar,nar->n", A[:, 3:], A[:, 3:])
        )
        top = np.argsort(sd)[-SCREEN_POSES:]
        A, poses = A[top], poses[top]
    A = A.astype(np.float32)
    tw = (A.reshape(-1, A.shape[-1]) @ draws.astype(np.float32)).reshape(len(A), 6, -1)
    a, w = tw[:, :3], tw[:, 3:]
    arms = np.einsum("nab,pb->npa", poses[:, :3, :3], points.xyz).astype(np.float32)  # (N, P, 3)
    largest = np.zeros(draws.shape[1], np.float32)
    w0, w1, w2 = w[:, 0], w[:, 1], w[:, 2]
    for k in range(arms.shape[1]):
        x0, x1, x2 = (arms[:, k, i, None] for i in range(3))
        e0, e1, e2 = a[:, 0] + w1 * x2 - w2 * x1, a[:, 1] + w2 * x0 - w0 * x2, a[:, 2] + w0 * x1 - w1 * x0
        largest = np.maximum(largest, np.sqrt(e0 * e0 + e1 * e1 + e2 * e2).max(axis=0))
    return largest.astype(float)


def weak_directions(
    names: list[str],
    T: NDArray[np.float64],
    J: NDArray[np.float64],
    n_data: int,
    J_ref: NDArray[np.float64],
    n_ref: int,
    ratio: float = WEAK_RATIO,
) -> tuple[list[str], float]:
    """The coordinates of the directions of the model set ``T`` (k, d) that the data's
    weighted Jacobian ``J`` (or its triangular factor; ``n_data`` poses) determines per
    pose ``ratio`` times worse, or worse, than the reference ``J_ref`` (``n_ref`` spread
    poses), and the smallest ratio of information per pose over all directions.

    The ratios are the generalised eigenvalues of the two information matrices per pose
    on the set: 1 for a direction the data see as well as spread poses do.
    """
    A = J @ T
    M_dat = A.T @ A / max(n_data, 1)
    W = _whitening(J_ref, T, n_ref)
    if W.shape[1] == 0:
        return [], 1.0
    lam, E = np.linalg.eigh(W.T @ M_dat @ W)
    weakest = float(max(lam.min(initial=1.0), 0.0))
    low = lam < ratio
    if not low.any():
        return [], weakest
    K = T @ (W @ E[:, low])  # the weak directions, in coordinates
    weight = np.abs(K) * np.linalg.norm(J_ref, axis=0)[:, None]
    share = weight / np.maximum(weight.max(axis=0, keepdims=True), 1e-300)
    return [nm for nm, row in zip(names, share) if row.max() > 0.2], weakest


_WHITENING: Memo[NDArray[np.float64]] = Memo(64)


def _whitening(J_ref: NDArray[np.float64], T: NDArray[np.float64], n_ref: int) -> NDArray[np.float64]:
    """``W`` with ``W^T M_ref W = I`` for the reference's information per pose on the set
    ``T``, ``M_ref = (J_ref T)^T (J_ref T) / n_ref``, over its live directions; remembered
    (read-only): every fit from one start and model set has the same."""

    def make() -> NDArray[np.float64]:
        B = J_ref @ T
        s, U = np.linalg.eigh(B.T @ B / max(n_ref, 1))
        keep = s > 1e-12 * max(float(s.max(initial=0.0)), 1e-300)
        W = U[:, keep] / np.sqrt(s[keep])
        W.flags.writeable = False
        return W

    return _WHITENING.get((J_ref.tobytes(), T.tobytes(), T.shape, n_ref), make)


def loose_axes(
    names: list[str], covariance: NDArray[np.float64], noise_scale: float = 1.0, bound: float = LOOSE_AXIS_RAD
) -> dict[int, float]:
    """The joints (0-based) whose axis direction is determined worse than ``bound`` (rad):
    the larger of the standard deviations of its two tilts (``Ji.rot_n1``, ``Ji.rot_n2``
    of ``names``, the coordinates of ``covariance`` (k, k)) times ``noise_scale``."""
    sd = np.sqrt(np.clip(np.diag(covariance), 0.0, None)) * noise_scale if covariance.size else []
    out: dict[int, float] = {}
    for name, s in zip(names, sd):
        joint, _, part = name.partition(".")
        if part in ("rot_n1", "rot_n2") and joint[1:].isdigit() and s > bound:
            i = int(joint[1:]) - 1
            out[i] = max(out.get(i, 0.0), float(s))
    return out


def loose_axis_words(joint: int, sd: float) -> str:
    """How loose joint ``joint``'s (0-based) axis is, in words: a first-order standard
    deviation beyond a quarter turn says no more than that the data do not determine it."""
    if sd > np.pi / 2:
        return (
            f"axis {joint + 1}'s direction is not determined by these data (its standard deviation at the residuals' "
            f"noise, to first order, is {sd:.2g} rad)"
        )
    return (
        f"axis {joint + 1}'s direction is determined only to {sd:.2g} rad by these data (its standard deviation at "
        "the residuals' noise)"
    )
