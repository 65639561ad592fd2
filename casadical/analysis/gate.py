"""The identifiability gate: do these data determine the method's model set at the start
model, and which directions can no data of this kind see?"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import qr
from scipy.linalg.lapack import dpotrf, dpotri

from casadical.analysis.contacts import Limits, contact_reference, gauge_and_length
from casadical.analysis.fitstats import SetFit, free_jacobian, free_triangular, holds_for_rank
from casadical.analysis.identifiability import degenerate_data_notes
from casadical.analysis.precision import WEAK_RATIO, loose_axes, loose_axis_words, weak_directions
from casadical.coordinates.jacobian import StepBasis
from casadical.coordinates.modelset import axes_turned_to, model_set_basis
from casadical.data.measurements import sample_configurations, simulate
from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist
from casadical.kinematics.model import Robot
from casadical.memo import Memo, content_digest
from casadical.problem import Problem

REFERENCE_POSES = 60
"""Random poses of the start model that stand for "generic data of this kind"."""


@dataclass(frozen=True, kw_only=True)
class Gate:
    """What the data determine at the start, for one method's model set.

    Attributes
    ----------
    hold : frozenset of str
        Coordinates held at their start values (the unobserved ones).
    unobserved : list of str
    unidentified : list of str
        Coordinates the data do not determine (empty when they determine the set).
    rank, expected : int
        Directions the data determine, and the count for generic data of this kind.
    equations, needed : int
        Weighted residuals of the data, and the fewest that can check a fit of
        ``expected`` directions (:data:`MIN_REDUNDANCY` per direction).
    weak : list of str
        Coordinates of the directions the data determine per pose far worse than poses
        spread over the ranges (:func:`casadical.analysis.precision.weak_directions`).
    weakest : float
        The smallest ratio of information per pose, data against spread poses.
    """

    hold: frozenset[str]
    unobserved: list[str]
    unidentified: list[str]
    rank: int
    expected: int
    notes: list[str] = field(default_factory=list)
    equations: int = 0
    needed: int = 0
    weak: list[str] = field(default_factory=list)
    weakest: float = 1.0

    @property
    def too_few(self) -> bool:
        """True when the data determine the set but are too few to check the fit."""
        return not self.unidentified and self.equations < self.needed


MIN_REDUNDANCY = 2.0
"""Equations (weighted residuals) per calibrated direction below which a fit cannot be
checked. A least-squares residual keeps ``1 - h`` of its noise variance, ``h`` its
leverage, and the leverages average ``p / m`` (p directions, m equations): below two
equations per direction the average residual keeps less than half its noise, every pose
pulls the model to itself, and neither the fit test nor the outlier check sees an error
(4 poses fitted by a 21-direction model left it 200 mm wrong at a sigma ratio of 0.1)."""


def _generic(robot: Robot) -> Robot:
    """The robot with a small, seeded Adjoint error on every joint and the tool: a start
    at a special geometry (a tool point on the last axis) does not make a direction
    structurally unobservable."""
    rng = np.random.default_rng(7)
    size = max(100.0, float(np.abs(robot.tool[:3, 3]).max()))
    tw = robot.twists.copy()
    for i in range(robot.n):
        eta = np.r_[rng.normal(0, 0.01 * size, 3), rng.normal(0, 0.01, 3)]
        tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
    tool = transform_from_twist(np.r_[rng.normal(0, 0.01 * size, 3), rng.normal(0, 0.01, 3)]) @ robot.tool
    return robot.with_twists(tw).replace(tool=tool)


def _reference_jacobian(problem: Problem, orientation: bool, n: int, generic: bool = False) -> NDArray[np.float64]:
    robot = _generic(problem.nominal) if generic else problem.nominal
    problem = problem.replace(nominal=robot)
    if problem.data.contacts:
        ref = contact_reference(problem, orientation, n)
        return free_jacobian(robot, problem.replace(data=ref, weights=None, repeats=None))[1]
    motor = sample_configurations(robot, n, np.random.default_rng(20261214))
    # the data's payloads in turn: several payloads are part of the kind of data
    payload = problem.data.payloads_spread(n)
    ref = simulate(
        robot, motor, targets=problem.data.target_names if problem.data.uses_targets else (), payload=payload
    )
    if not orientation:
        ref = dataclasses.replace(ref, has_orientation=np.zeros(ref.n_poses, bool))
    return free_jacobian(robot, problem.replace(data=ref, weights=None, repeats=None))[1]


def _unidentifiable_names(
    names: list[str], T: NDArray[np.float64], J: NDArray[np.float64], J_ref: NDArray[np.float64]
) -> list[str]:
    """Coordinates with a visible share in the directions the data leave open."""
    ref = SetFit.of(J_ref, T)
    A = J @ ref.W  # the data in reference-whitened coordinates
    _, s, Vt = np.linalg.svd(A, full_matrices=True)
    rank = int(np.sum(s > 1e-9 * max(s[0] if s.size else 0.0, 1e-300)))
    K = ref.W @ Vt[rank:].T  # open directions, in coordinates
    if K.size == 0:
        return []
    weight = np.abs(K) * np.linalg.norm(J_ref, axis=0)[:, None]
    share = weight / np.maximum(weight.max(axis=0, keepdims=True), 1e-300)
    return [nm for nm, row in zip(names, share) if row.max() > 0.2]


_REFERENCE: dict[tuple, tuple[NDArray[np.float64], list[str], Limits]] = {}


def _reference(problem: Problem, orientation: bool, n_ref: int) -> tuple[NDArray[np.float64], list[str], Limits]:
    """The reference Jacobian of this kind of data, the unobserved coordinates and what to
    say where the data fall short of it (contacts without a length), cached per start
    geometry (a study calibrates from one start many times)."""
    robot = problem.nominal
    key = (
        robot.twists.tobytes(),
        robot.tool.tobytes(),
        robot.transmission.tobytes(),
        robot.ranges.tobytes(),
        problem.unknowns,
        problem.noise,
        orientation,
        n_ref,
        problem.data.target_names if problem.data.uses_targets else (),
        tuple((t.name, t.frame, t.offset.tobytes()) for t in robot.targets),
        None if robot.compliance is None else (tuple(robot.compliance.names), robot.compliance.coefficients.tobytes()),
        None if problem.data.payload is None else problem.data.payload.tobytes(),
        # contacts: the instruments, which rows touch them and where (their fitted geometry)
        None
        if not problem.data.contacts
        else (problem.data.instruments, problem.data.instrument.tobytes(), problem.data.motor.tobytes()),
    )
    if key in _REFERENCE:
        return _REFERENCE[key]
    names = problem.coordinate_names()
    J_kind = _reference_jacobian(problem, orientation, n_ref)
    # what no data of this kind see (positions only: the tool's orientation; one target
    # point: ...), at a generic geometry, beside what is held already (the tool beside targets)
    if problem.data.contacts:
        # the instruments' unknown geometry takes the robot's place (a gauge, held at the
        # first axes) and, without a known length, its size (undetermined)
        J_kind, unobserved, limits = gauge_and_length(problem, _generic(robot), orientation, n_ref, J_kind)
    else:
        limits = Limits()
        J_gen = _reference_jacobian(problem, orientation, n_ref, generic=True)
        unobserved = holds_for_rank(names, J_gen, problem.hold)
    if len(_REFERENCE) > 32:
        _REFERENCE.clear()
    _REFERENCE[key] = (np.linalg.qr(J_kind, mode="r"), unobserved, limits)
    return _REFERENCE[key]


_RANKS: Memo[int] = Memo(64)


def _expected_rank(J_kind: NDArray[np.float64], T: NDArray[np.float64]) -> int:
    """The rank of the model set ``T`` on the reference ``J_kind``: remembered, as the
    reference is (every fit from one start and model set has the same)."""
    return _RANKS.get((J_kind.tobytes(), T.tobytes(), T.shape), lambda: SetFit.of(J_kind, T).rank)


UNSEEN_RATIO = 1e-8
"""A direction whose information per pose, at the solution, is below this fraction of what
poses spread over the ranges give there (its standard deviation per pose 10 000 times
theirs) counts as not seen by the data, where the data saw it at the start."""


def unseen_holds(
    problem: Problem, robot: Robot, T: NDArray[np.float64], R: NDArray[np.float64], gate_: Gate | None
) -> list[str]:
    """Coordinates to hold because the data do not see them at the solution ``robot`` (a
    target point that lies on a joint's axis there), though they saw every direction at
    the start (``gate_`` found none weak): empty in every other case. ``T`` is the model
    set at ``robot`` and ``R`` the triangular factor of the data's weighted Jacobian there."""
    A = R @ T
    d = np.linalg.norm(A, axis=0)
    live = d > 1e-12 * max(float(d.max(initial=0.0)), 1e-300)
    s = np.linalg.svd(A[:, live] / d[live], compute_uv=False) if live.any() else np.ones(1)
    if s[-1] > 1e-4 * s[0] or gate_ is None or gate_.weakest < WEAK_RATIO:
        return []  # well conditioned, or weak from the start: the precision gate's to judge
    names = problem.coordinate_names()
    orientation = problem.data.sees_orientation
    n_ref = max(REFERENCE_POSES, len(names))
    at = problem.replace(nominal=robot)
    J_ref = np.linalg.qr(_reference_jacobian(at, orientation, n_ref, generic=True), mode="r")
    ref_rows = n_ref * (len(problem.data.target_names) if problem.data.uses_targets else 1)
    unseen, _ = weak_directions(names, T, R, problem.data.n_poses, J_ref, ref_rows, UNSEEN_RATIO)
    if not unseen:
        return []
    # hold the coordinates that carry the unseen directions most independently: column-
    # pivoted QR of the directions, each coordinate scaled by its effect on spread poses
    K = _directions_below(T, R, problem.data.n_poses, J_ref, ref_rows, UNSEEN_RATIO)
    scaled = K * np.linalg.norm(J_ref, axis=0)[:, None]
    pivots = qr(scaled.T, pivoting=True, mode="r")[1]
    return sorted((names[i] for i in pivots[: K.shape[1]]), key=names.index)


def _directions_below(
    T: NDArray[np.float64], J: NDArray[np.float64], n_data: int, J_ref: NDArray[np.float64], n_ref: int, ratio: float
) -> NDArray[np.float64]:
    """The directions of ``T`` (in coordinates, as columns) with information per pose
    below ``ratio`` of the reference's."""
    A, B = J @ T, J_ref @ T
    s, U = np.linalg.eigh(B.T @ B / n_ref)
    keep = s > 1e-12 * max(float(s.max(initial=0.0)), 1e-300)
    W = U[:, keep] / np.sqrt(s[keep])
    lam, E = np.linalg.eigh(W.T @ (A.T @ A / n_data) @ W)
    return T @ (W @ E[:, lam < ratio])


_GATES: Memo[Gate] = Memo(8)
_FACTORS: Memo[NDArray[np.float64]] = Memo(4)


def _start_factor(problem: Problem) -> NDArray[np.float64]:
    """``R`` of the data's weighted free-basis Jacobian at the start model (read-only):
    the same for every model set of these data, so the free method's gate and the
    relation-keeping methods' share it."""
    p = problem

    def make() -> NDArray[np.float64]:
        R = free_triangular(p.nominal, p)[1]
        R.flags.writeable = False
        return R

    key = content_digest((p.nominal, p.data, p.noise, p.unknowns, p.weights, p.repeats))
    return make() if key is None else _FACTORS.get(key, make)


def gate(
    problem: Problem,
    keeps_relations: bool,
    reference_poses: int = REFERENCE_POSES,
    min_redundancy: float = MIN_REDUNDANCY,
) -> Gate:
    """Identifiability of the method's model set on these data, at the start model, and
    whether the data are enough to check a fit of it (``min_redundancy`` equations per
    direction).

    Remembered by the content of its arguments (:func:`~casadical.memo.content_digest`):
    the methods a study or a comparison runs on the same data and start share one gate per
    model set (the relation-keeping methods' is one); each caller gets its own lists."""
    key = content_digest((problem, keeps_relations, reference_poses, min_redundancy))

    def make() -> Gate:
        return _gate(problem, keeps_relations, reference_poses, min_redundancy)

    g = make() if key is None else _GATES.get(key, make)
    return dataclasses.replace(
        g, unobserved=list(g.unobserved), unidentified=list(g.unidentified), notes=list(g.notes), weak=list(g.weak)
    )


def _gate(problem: Problem, keeps_relations: bool, reference_poses: int, min_redundancy: float) -> Gate:
    robot = problem.nominal
    names = problem.coordinate_names()
    n_ref = max(reference_poses, len(names))
    orientation = problem.data.sees_orientation
    J_kind, unobserved, limits = _reference(problem, orientation, n_ref)
    hold = frozenset(unobserved) | problem.hold
    T = model_set_basis(robot, problem.relations if keeps_relations else None, problem.unknowns.holding(hold))
    J = _start_factor(problem)
    expected = _expected_rank(J_kind, T)
    rank = SetFit.of(J, T).rank
    notes = []
    unseen = [nm for nm in unobserved if nm not in limits.gauge]
    if unseen:
        notes.append(
            f"{', '.join(unseen)} cannot be seen by this kind of measurement"
            + (" (positions only)" if not orientation else "")
            + " and are held at their start values"
        )
    if limits.gauge:
        notes.append(
            f"{', '.join(limits.gauge)} place the robot in the instruments' frame, which their unknown geometry "
            "takes (a gauge, as a tracker's registration): held at their start values, the instruments' geometry "
            "fitted in that frame"
        )
    unidentified = _unidentifiable_names(names, T, J, J_kind) if rank < expected else []
    if rank < expected:
        unidentified = unidentified or ["(a combination of parameters)"]
        d = problem.data
        notes += degenerate_data_notes(robot, d.motor, T.shape[1], d.has_orientation)
    if limits.open:
        # directions no contacts of this kind determine (their size): whatever the start's
        # misfit seems to see
        unidentified = list(dict.fromkeys(unidentified + limits.open))
        rank = min(rank, expected - limits.n_open)
        notes += limits.notes
    needed = int(np.ceil(min_redundancy * expected))
    weak, weakest = [], 1.0
    if rank == expected:
        d = problem.data
        ref_rows = n_ref * (len(d.target_names) if d.uses_targets else 1)
        weak, weakest = weak_directions(names, T, J, d.n_poses, J_kind, ref_rows)
    return Gate(
        hold=hold,
        unobserved=unobserved,
        unidentified=unidentified,
        rank=rank,
        expected=expected,
        notes=notes,
        equations=problem.n_residuals,
        needed=needed,
        weak=weak,
        weakest=weakest,
    )


def held_unseen(problem: Problem, g: Gate, names: list[str]) -> tuple[Problem, Gate]:
    """Directions the data see at the start but not at the solution (a target on a joint's
    axis): held there and listed, for the method to solve again without them."""
    g = dataclasses.replace(
        g,
        hold=g.hold | frozenset(names),
        unobserved=list(g.unobserved) + list(names),
        notes=list(g.notes)
        + [
            f"{', '.join(names)} cannot be seen by these data at the calibrated geometry (a target on a joint's "
            "axis, say) and are held at the first solution's values"
        ],
    )
    return problem.replace(unknowns=problem.unknowns.holding(frozenset(names))), g


STALL = 1e-2
"""A step that lowers the cost by less than this fraction is a walk along a valley: where
the watch of :class:`LooseAxisWatch` looks for loose axes (before it, the residuals the
other parameters still leave would inflate the axes' spread)."""


class LooseAxisWatch:
    """A stopping rule for a fit whose axes may be held (:class:`~casadical.methods.lm.Options`'
    ``stop_when``): at a step that lowers the cost by less than :data:`STALL`, the axes
    whose direction the step basis' normal equations determine worse than
    :data:`~casadical.analysis.precision.LOOSE_AXIS_RAD` at the residuals' noise
    (:func:`~casadical.analysis.precision.loose_axes`); any found stop the fit, and are
    kept in :attr:`found` (joint, 0-based, to its standard deviation in rad).

    On a loose axis the least-squares optimum lies along a valley the steps turn the axis
    through, up to several radians in all (one reflector a millimetre from axis 6): a
    walk of 30 to 40 steps whose end the axis' hold at the start's direction undoes.
    """

    def __init__(self, problem: Problem) -> None:
        self.equations = problem.n_residuals
        self.found: dict[int, float] = {}

    def __call__(self, basis: StepBasis, A: NDArray[np.float64], cost: float, decrease: float) -> str | None:
        if decrease >= STALL or not any(nm.endswith((".rot_n1", ".rot_n2")) for nm in basis.names):
            return None
        d = np.sqrt(np.clip(np.diag(A), 1e-300, None))
        H = A / np.outer(d, d)
        c, info = dpotrf(H, lower=0, clean=0)
        # the inverse's diagonal is all the rule reads: Cholesky's where it exists, which is
        # a few tens of microseconds a step, the pseudo-inverse where the data miss a direction
        inverse = dpotri(c, lower=0)[0] if info == 0 else np.linalg.pinv(H, hermitian=True)
        scale = np.sqrt(2.0 * cost / max(self.equations - A.shape[0], 1))
        self.found = loose_axes(basis.names, np.diag(np.diag(inverse) / d**2), scale)
        if not self.found:
            return None
        return "; ".join(loose_axis_words(i, sd) for i, sd in self.found.items()) + ": stopped to hold it"


def held_loose_axes(problem: Problem, g: Gate, loose: dict[int, float], robot: Robot) -> tuple[Problem, Gate, Robot]:
    """Axes whose direction the data determine worse than a tenth of a radian (a point on
    or near the axis measured; ``loose``: joint, 0-based, to its standard deviation):
    ``robot``'s turned back to the start's directions and held, for the method to solve
    again from there (a fitted direction is wherever the residuals' errors put it, up to a
    radian off, and a tool mounted elsewhere inherits it)."""
    names = frozenset(f"J{i + 1}.{c}" for i in loose for c in ("rot_n1", "rot_n2"))
    said = [
        f"{loose_axis_words(i, sd)}: the measured points barely see it, so it is turned back to the start's and held "
        "there (a tool mounted elsewhere gets the start's axis, not a fitted one); measure a point farther from the "
        "axis to calibrate it"
        for i, sd in loose.items()
    ]
    g = dataclasses.replace(g, hold=g.hold | names, notes=list(g.notes) + said)
    restart = axes_turned_to(robot, problem.nominal, loose)
    return problem.replace(unknowns=problem.unknowns.holding(names)), g, restart
