"""Which poses to measure: optimal experiment design on the calibration Fisher information.

For a candidate configuration ``c`` the weighted, noise-free calibration Jacobian of the
chosen model set (:func:`casadical.coordinates.modelset.model_set_basis`: free, or the relations'
tangent space; the unobserved directions held as the gate holds them) is a block ``B_c``
of 3 to 6 rows per measured target; a set ``S`` of poses has the information
``M = sum_{c in S} B_c^T B_c``. Parameters are first whitened by the average candidate's
information, so that A- and E-optimality do not depend on units (D-optimality does not
anyway). Criteria:

* ``d``: maximise ``log det M`` (D-optimality);
* ``o1``: Borm and Menq's O1 index, ``det(M)^(1/2d) / sqrt(K)``: for a fixed number of
  poses a monotone function of ``det M``, so it picks the D-optimal set;
* ``a``: minimise ``tr M^-1``;
* ``e``: maximise the smallest eigenvalue of ``M``;
* ``metric``: minimise ``tr(M^-1 Q)``, the mean squared displacement of the paper's four
  tool points over random verification configurations to first order (``Q`` their
  information), the quantity whose distribution the paper's error metric summarises.

Search: greedy forward selection, then exchange passes (Fedorov): each selected pose is
taken out and the best candidate put in, while that improves the criterion. Every step
is a rank-``r`` update (``r`` rows per pose, Woodbury): adding ``c`` changes ``M^-1`` by
``-W_c^T S_c^-1 W_c`` with ``W_c = B_c M^-1`` and ``S_c = I + W_c B_c^T``, and the gain in
each criterion is a function of ``S_c`` and ``W_c`` alone, evaluated for all candidates in
one batched product. The per-joint structure of the Adjoint-error Jacobian (each joint's
block is ``P_{i-1} - P_i`` applied to its own 4 or 2 columns) makes ``B_c`` cheap to
build for all candidates at once; the update itself needs nothing beyond the rank.
Starting from an empty set, ``M`` is regularised by ``1e-9`` of the average information
until it has full rank.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import qr

from casadical.analysis.accuracy import sampled_max_errors
from casadical.analysis.fitstats import free_jacobian
from casadical.analysis.gate import gate
from casadical.analysis.identifiability import observability_indices
from casadical.coordinates.jacobian import TIP_NEAR_MM, axis_feet, free_basis
from casadical.coordinates.modelset import model_set_basis
from casadical.data.instruments import Instrument
from casadical.data.measurements import NoiseModel, sample_configurations, simulate
from casadical.data.metrics import TOOL_POINTS_MM
from casadical.errors import CalibrationError
from casadical.kinematics.lie import so3_hat
from casadical.kinematics.model import Robot
from casadical.problem import Problem
from casadical.unknowns import TOOL_NAMES, Unknowns

CRITERIA = ("d", "a", "e", "o1", "metric")


@dataclass(frozen=True)
class DesignSpace:
    """Candidates and the information blocks of a model set.

    Attributes
    ----------
    robot : Robot
    motor : ndarray, shape (N, n)
        Candidate configurations (readings).
    blocks : ndarray, shape (N, r, d)
        Whitened information rows of each candidate.
    T : ndarray, shape (k, d)
        The model set in Adjoint-error coordinates.
    whiten : ndarray, shape (d, d)
        ``L^-T``: model-set coordinates per whitened coordinate.
    Q : ndarray, shape (d, d)
        Verification information of the tool points (whitened coordinates).
    hold : frozenset of str
        Coordinates held (the unobserved ones, the tool beside targets).
    problem : Problem
        The noise-free problem of the candidates (its basis maps coordinates to models).
    partner : ndarray, shape (N, n), or None
        A length's candidate is a pair of configurations, the bar's or the measured
        length's two ends: the second one's readings (NaN for a candidate of one row). A
        design writes it after the first.
    """

    robot: Robot
    motor: NDArray[np.float64]
    blocks: NDArray[np.float64]
    T: NDArray[np.float64]
    whiten: NDArray[np.float64]
    Q: NDArray[np.float64]
    hold: frozenset[str]
    problem: Problem
    partner: NDArray[np.float64] | None = None


def points_near_the_last_axis(robot: Robot, targets: tuple[str, ...] = ()) -> list[tuple[str, float]]:
    """The measured points (the targets named, else the tool origin) within
    :data:`~casadical.coordinates.jacobian.TIP_NEAR_MM` of the last rotational joint's axis
    and their distances from it (mm, at home; no joint after it moves a point off it).
    Positions of such points see that axis' direction only through that lever."""
    last = [i for i, j in enumerate(robot.joints) if j.rotational]
    if not last:
        return []
    r = robot.resolved()
    named = [(t.name, (r.tool @ t.offset)[:3, 3]) for t in r.targets if t.name in targets] if targets else []
    points = named or [("the tool origin", r.tool[:3, 3])]
    distances = [(name, float(np.linalg.norm(x - axis_feet(r, x)[0][last[-1]]))) for name, x in points]
    return [(name, d) for name, d in distances if d < TIP_NEAR_MM]


def design_space(
    robot: Robot,
    motor: NDArray[np.float64],
    *,
    noise: NoiseModel | None = None,
    constrained: bool = False,
    unknowns: Unknowns | None = None,
    position_only: bool = False,
    targets: tuple[str, ...] = (),
    verification: int = 500,
    seed: int = 0,
) -> DesignSpace:
    """The information blocks of candidate configurations for one model set: the free set,
    or with ``constrained`` the one that keeps the declared relations, with what
    ``unknowns`` adds (ratios, couplings, screw pitches)."""
    noise = noise or NoiseModel()
    unknowns = unknowns or Unknowns()
    motor = np.atleast_2d(np.asarray(motor, dtype=float))
    if constrained and not robot.relations:
        raise CalibrationError("design --constrained: the model declares no relations")
    if targets:
        index = robot.target_index(targets)
        robot = robot.resolved().replace(targets=tuple(robot.targets[index[t]] for t in targets))
    else:
        robot = robot.replace(targets=())
    data = simulate(robot, motor, targets=targets)
    if position_only:
        data = dataclasses.replace(data, has_orientation=np.zeros(data.n_poses, bool))
    if targets:
        unknowns = unknowns.holding(frozenset(TOOL_NAMES))  # the tool is a gauge beside the targets
    rels = robot.relations if constrained else ()
    problem = Problem(nominal=robot, data=data, noise=noise, unknowns=unknowns, relations=rels)
    g = gate(problem, constrained)
    problem = problem.replace(unknowns=unknowns.holding(g.hold))
    T = model_set_basis(robot, rels if constrained else None, problem.unknowns)
    _, J = free_jacobian(robot, problem)
    rows = J.shape[0] // motor.shape[0]
    blocks = (J @ T).reshape(motor.shape[0], rows, T.shape[1])
    blocks = blocks[:, np.any(blocks != 0, axis=(0, 2))]  # rows no candidate measures (orientation)
    M_avg = np.einsum("nrd,nre->de", blocks, blocks) / motor.shape[0]
    w, V = np.linalg.eigh(M_avg)
    if w[0] <= 1e-12 * w[-1]:
        # a measured point on the last axis: positions of it never see that axis' direction
        near = points_near_the_last_axis(robot, targets) if position_only else []
        said = ", ".join(f"{name} {'on' if d < 1e-6 else f'{d:.3g} mm from'}" for name, d in near)
        why = (
            f": {said} axis {robot.n}, whose direction positions of it cannot see; measure a point 50 mm or more off "
            "that axis (--targets), several points, or full poses"
            if near
            else "; widen the ranges or give other candidates"
        )
        raise CalibrationError(
            "design: the candidates do not determine the model set (its information has rank "
            f"{int(np.sum(w > 1e-12 * w[-1]))} of {w.size}){why}"
        )
    whiten = V / np.sqrt(w)  # M_avg^-1/2: whitened coordinates
    blocks = blocks @ whiten
    Q = _verification_information(robot, problem, T @ whiten, verification, seed)
    return DesignSpace(robot, motor, blocks, T, whiten, Q, g.hold, problem)


def image_design_space(
    robot: Robot,
    motor: NDArray[np.float64],
    camera: Instrument,
    fixed: NDArray[np.float64],
    *,
    constrained: bool = False,
    unknowns: Unknowns | None = None,
    min_points: int = 30,
    verification: int = 500,
    seed: int = 0,
) -> DesignSpace:
    """:func:`design_space` of a camera's images: the candidates of ``motor`` whose image of
    the board shows at least ``min_points`` of its points (the board's, or the fixed
    camera's, approximate pose ``fixed`` (4, 4) in the base frame), each image's block its
    pixels' Jacobian with the unknown pose projected out over the candidates (the design's
    approximation: the chosen images fit it among themselves), compressed to its 12 leading
    rows (an image sees the frame's 6 directions and the pose's)."""
    from casadical.data.measurements import simulate_images

    unknowns = unknowns or Unknowns()
    motor = np.atleast_2d(np.asarray(motor, dtype=float))
    if constrained and not robot.relations:
        raise CalibrationError("design --constrained: the model declares no relations")
    data = simulate_images(robot, motor, camera, fixed, min_points=min_points)
    image = data.pose_groups()
    first = np.unique(image, return_index=True)[1]
    rels = robot.relations if constrained else ()
    problem = Problem(nominal=robot, data=data, noise=NoiseModel(), unknowns=unknowns, relations=rels)
    g = gate(problem, constrained)
    problem = problem.replace(unknowns=unknowns.holding(g.hold))
    T = model_set_basis(robot, rels if constrained else None, problem.unknowns)
    _, J = free_jacobian(robot, problem)
    rows = (J.reshape(data.n_poses, 6, -1)[:, :2] @ T).reshape(data.n_poses, 2, T.shape[1])
    r = min(12, T.shape[1])
    blocks = np.zeros((first.size, r, T.shape[1]))
    for c in range(first.size):
        _, s, Vt = np.linalg.svd(rows[image == c].reshape(-1, T.shape[1]), full_matrices=False)
        blocks[c, : min(r, s.size)] = (s[:, None] * Vt)[:r]
    w, V = np.linalg.eigh(np.einsum("nrd,nre->de", blocks, blocks) / first.size)
    return _whitened_space(
        robot,
        problem,
        data.motor[first],
        blocks,
        T,
        (w, V),
        g.hold,
        (verification, seed),
        "the camera's candidate images",
        "give candidates that turn the wrist more",
    )


def _whitened_space(
    robot: Robot,
    problem: Problem,
    motor: NDArray[np.float64],
    blocks: NDArray[np.float64],
    T: NDArray[np.float64],
    eigen: tuple[NDArray[np.float64], NDArray[np.float64]],
    hold: frozenset[str],
    verifying: tuple[int, int],
    what: str,
    fix: str,
) -> DesignSpace:
    """The design space of candidate ``blocks`` (N, r, d) on the model set ``T``, whitened by
    the eigen-decomposition ``eigen`` of their average information; refused, naming ``what``
    the candidates are and the ``fix``, where that information is rank-deficient."""
    w, V = eigen
    if w[0] <= 1e-12 * w[-1]:
        raise CalibrationError(
            f"design: {what} do not determine the model set (rank {int(np.sum(w > 1e-12 * w[-1]))} of {w.size}); {fix}"
        )
    whiten = V / np.sqrt(w)
    Q = _verification_information(robot, problem, T @ whiten, *verifying)
    return DesignSpace(robot, motor, blocks @ whiten, T, whiten, Q, hold, problem)


def contact_design_space(
    robot: Robot,
    motor: NDArray[np.float64],
    placed: list[tuple[Instrument, NDArray[np.float64]]],
    *,
    constrained: bool = False,
    unknowns: Unknowns | None = None,
    reach_mm: float = 300.0,
    verification: int = 500,
    seed: int = 0,
) -> DesignSpace:
    """:func:`design_space` of contacts with instruments at their approximate geometry
    (``placed``: each instrument, a plane, sphere, point, distance sensor or length, and its
    rough geometry in the base frame, as :attr:`Instrument.geometry` lays it out: a distance
    sensor's pivot; a length's is empty): the candidates of ``motor`` whose tool origin comes
    within ``reach_mm`` of an instrument, moved to touch it within the joints' ranges
    (:func:`~casadical.data.instruments.touching`: the instrument's reachable part); for a
    distance sensor every candidate (its wire reaches them: its range is the user's to say);
    for a length, pairs: each candidate with another one, for a bar of known length moved
    until its tool origin is the bar's length from the first's (the bar's two ends), for a
    measured length as it is (``space.partner`` the second). Each contact's block is its
    residual's row with every unknown geometry projected out over the candidates (the
    design's approximation, as the images': the chosen contacts fit it among themselves).
    ``space.problem.data.instrument`` says which instrument each candidate touches."""
    from casadical.data.instruments import contact_residuals, touching
    from casadical.data.measurements import contact_rows, simulate_distances

    unknowns = unknowns or Unknowns()
    motor = np.atleast_2d(np.asarray(motor, dtype=float))
    if constrained and not robot.relations:
        raise CalibrationError("design --constrained: the model declares no relations")
    points = robot.forward_kinematics(motor)[:, :3, 3]
    motors = []
    for inst, geo in placed:
        if inst.kind == "distance":
            motors.append(motor)
            continue
        if inst.kind == "length":
            motors.append(_length_pairs(robot, motor, points, inst, seed))
            continue
        if inst.kind not in ("plane", "sphere", "point"):
            raise CalibrationError(
                f"design: instrument {inst.name!r} ({inst.kind}): contacts are with planes, spheres, points, "
                "distance sensors and lengths"
            )
        near = np.abs(contact_residuals(inst, geo, points)[0]).max(axis=1) < reach_mm
        motors.append(touching(robot, motor[near], inst, geo) if near.sum() >= 2 else motor[near])
        if len(motors[-1]) < 2:
            raise CalibrationError(
                f"design: {len(motors[-1])} of the candidates reach instrument {inst.name!r} within the joints' ranges "
                f"(from {int(near.sum())} within {reach_mm:g} mm of it); check its geometry, or give more candidates"
            )
    data = contact_rows([i for i, _ in placed], motors)
    for (inst, geo), rows in zip(placed, data.instrument_rows()):
        if inst.measures_distance:  # the nominal's distances: a pivot fits where it was placed
            pivot = geo[:3] if inst.kind == "distance" else None
            data.position[rows] = simulate_distances(robot, data.motor[rows], inst, pivot).position
    rels = robot.relations if constrained else ()
    problem = Problem(nominal=robot, data=data, noise=NoiseModel(), unknowns=unknowns, relations=rels)
    # the gate on up to 60 candidates an instrument, spread over its list (a length's: its
    # pairs whole): on every candidate of exact contacts it found directions unseen that 200
    # an instrument see
    starts = zip(placed, _starts(motors))
    few = np.concatenate([_spread_rows(len(m), i.kind == "length") + o for (i, _), (m, o) in starts])
    g = gate(problem.replace(data=data.subset(few)), constrained)
    if g.unidentified or g.too_few:
        raise CalibrationError(f"design: the candidate contacts do not determine the model: {'; '.join(g.notes)}")
    hold = g.hold
    r = max(i.components for i, _ in placed)
    # a length pair's residual is on its first row, the second's is empty: the pair is one
    # candidate, the first row's block, its second configuration the partner
    second = np.zeros(data.n_poses, bool)
    for (inst, _), rows in zip(placed, data.instrument_rows()):
        if inst.kind == "length":
            second[rows[1::2]] = True
    partner = np.full_like(data.motor, np.nan)
    partner[np.flatnonzero(second) - 1] = data.motor[second]
    keep = ~second
    for _ in range(2):
        problem = problem.replace(unknowns=unknowns.holding(hold))
        T = model_set_basis(robot, rels if constrained else None, problem.unknowns)
        _, J = free_jacobian(robot, problem)
        blocks = (J.reshape(data.n_poses, 6, -1)[:, :r] @ T).reshape(data.n_poses, r, T.shape[1])[keep]
        M_avg = np.einsum("nrd,nre->de", blocks, blocks) / len(blocks)
        w, V = np.linalg.eigh(M_avg)
        unseen = w <= 1e-10 * w[-1]
        if not unseen.any() or hold is not g.hold:
            break
        # what the nominal itself cannot show by contacts (its tool point on a joint's axis,
        # as a drawing has it; the arm's a fraction of a mm off it sees it barely): held,
        # the coordinates that carry those directions most independently
        K = T @ V[:, unseen]
        names = problem.coordinate_names()
        pivots = qr(K.T, pivoting=True, mode="r")[1]
        hold = hold | frozenset(names[i] for i in pivots[: int(unseen.sum())])
    space = _whitened_space(
        robot,
        problem.replace(data=data.subset(np.flatnonzero(keep))),
        data.motor[keep],
        blocks,
        T,
        (w, V),
        hold,
        (verification, seed),
        "the candidate contacts",
        "add an instrument or give candidates over more of the ranges",
    )
    return dataclasses.replace(space, partner=partner[keep]) if second.any() else space


def _spread_rows(m: int, pairs: bool) -> NDArray[np.int_]:
    """Up to 60 of ``m`` rows spread over them; of pairs, up to 60 pairs whole (a pair is one
    equation)."""
    if not pairs:
        return np.linspace(0, m - 1, min(60, m)).astype(int)
    first = 2 * np.unique(np.linspace(0, m // 2 - 1, min(60, m // 2)).astype(int))
    return np.sort(np.r_[first, first + 1])


def _length_pairs(
    robot: Robot, motor: NDArray[np.float64], points: NDArray[np.float64], inst: Instrument, seed: int
) -> NDArray[np.float64]:
    """A length's candidate pairs, the rows in turn (2P, n): each candidate with another one
    at random, for a bar of known length that one moved until its tool origin is the bar's
    length from the first's (:func:`~casadical.data.instruments.touching_rows` on the
    sphere about it; a pair whose second end is not reached within the ranges is left out); a
    measured length's pairs as drawn (but a pair of one point)."""
    from casadical.data.instruments import touching_rows

    other = np.random.default_rng(seed).permutation(len(motor))
    other = np.where(other == np.arange(len(motor)), (other + 1) % len(motor), other)
    second = motor[other]
    if inst.radius is None:
        ok = np.linalg.norm(points - points[other], axis=1) > 1.0  # a pair's points apart
    else:
        end = Instrument("far end", "sphere", inst.noise_mm, radius=inst.radius)
        second, ok = touching_rows(robot, second, end, np.c_[points, np.full(len(points), inst.radius)])
    if ok.sum() < 2:
        apart = "apart" if inst.radius is None else f"{inst.radius:g} mm away within the joints' ranges"
        raise CalibrationError(
            f"design: {int(ok.sum())} of the candidates have a second configuration {apart} for length "
            f"{inst.name!r}; give more candidates"
        )
    out = np.empty((2 * int(ok.sum()), motor.shape[1]))
    out[0::2], out[1::2] = motor[ok], second[ok]
    return out


def contact_floors(space: DesignSpace) -> tuple[NDArray[np.int_], NDArray[np.int_]]:
    """Each candidate's instrument and, per instrument, the fewest contacts a design keeps:
    twice the numbers of its unknown geometry, in residual components (a plane's three: 6
    contacts; a point's three: 2), none for a known one. Projected out over all candidates,
    an instrument's geometry looks free to the criterion, which then may pick one contact of
    it: a row its own fit takes whole."""
    data = space.problem.data
    floors = [-(-2 * i.unknowns // i.components) for i in data.instruments]
    return data.instrument, np.array(floors, dtype=int)


def _starts(motors: list[NDArray[np.float64]]) -> list[tuple[NDArray[np.float64], int]]:
    """Each block of rows with the index of its first row among all."""
    offsets = np.cumsum([0] + [len(m) for m in motors])
    return list(zip(motors, offsets[:-1].tolist()))


def _verification_information(
    robot: Robot, problem: Problem, TW: NDArray[np.float64], n: int, seed: int
) -> NDArray[np.float64]:
    """``Q = sum over configurations and tool points of G^T G``, with ``G`` the first-order
    displacement of a tool point per whitened coordinate."""
    motor = sample_configurations(robot, n, np.random.default_rng(seed))
    data = simulate(robot, motor)
    unit = NoiseModel(1.0, 1.0)
    _, J = free_jacobian(robot, problem.replace(data=data, noise=unit, weights=None))
    A = (J @ TW).reshape(n, 6, -1)  # rows: origin displacement, rotation
    R = robot.forward_kinematics(motor)[:, :3, :3]
    Q = np.zeros((TW.shape[1], TW.shape[1]))
    for p in (R @ point for point in TOOL_POINTS_MM):
        # dx = dp + dw x d = dp - hat(d) dw for the point's offset d from the origin
        G = A[:, :3] - np.einsum("nab,nbk->nak", so3_hat(p), A[:, 3:])
        Q += np.einsum("nak,nal->kl", G, G)
    return Q / (n * len(TOOL_POINTS_MM))


# --------------------------------------------------------------------------- search


def _gains(B: NDArray[np.float64], Minv: NDArray[np.float64], criterion: str, Q: NDArray[np.float64]):
    """Improvement of the criterion (larger is better) from adding each candidate."""
    W = B @ Minv  # (N, r, d)
    S = np.eye(B.shape[1]) + W @ np.swapaxes(B, 1, 2)  # (N, r, r)
    if criterion in ("d", "o1"):
        return np.linalg.slogdet(S)[1]
    Sinv = np.linalg.inv(S)
    if criterion == "a":
        return np.einsum("nrs,nsr->n", Sinv, W @ np.swapaxes(W, 1, 2))
    if criterion == "metric":
        return np.einsum("nrs,nsr->n", Sinv, W @ Q @ np.swapaxes(W, 1, 2))
    raise CalibrationError(f"criterion: unknown criterion {criterion!r}")


def _add(Minv: NDArray[np.float64], b: NDArray[np.float64], sign: float = 1.0) -> NDArray[np.float64]:
    """``(M + sign b^T b)^-1`` from ``M^-1`` (Woodbury)."""
    W = b @ Minv
    S = sign * np.eye(b.shape[0]) + W @ b.T
    return Minv - W.T @ np.linalg.solve(S, W)


def criterion_value(M: NDArray[np.float64], criterion: str, Q: NDArray[np.float64]) -> float:
    """The criterion of an information matrix, as a number to maximise."""
    w = np.linalg.eigvalsh(M)
    if w[0] <= 0:
        return -np.inf
    if criterion in ("d", "o1"):
        return float(np.sum(np.log(w)))
    if criterion == "a":
        return -float(np.sum(1.0 / w))
    if criterion == "e":
        return float(w[0])
    return -float(np.trace(np.linalg.solve(M, Q)))


def _e_step(B, M, chosen_mask, pool: int = 64) -> int:
    """E-optimality: screen by the first-order gain along the weakest direction, then
    evaluate the best few exactly."""
    w, V = np.linalg.eigh(M)
    screen = np.sum((B @ V[:, :3]) ** 2 * (1.0 / (1.0 + np.arange(3))), axis=(1, 2))
    screen[chosen_mask] = -np.inf
    best, value = -1, -np.inf
    for c in np.argsort(screen)[::-1][:pool]:
        v = np.linalg.eigvalsh(M + B[c].T @ B[c])[0]
        if v > value:
            best, value = int(c), v
    return best


def _best(B, M, Minv, criterion: str, Q, taken) -> int:
    """The candidate not yet taken whose addition improves the criterion most."""
    if criterion == "e":
        return _e_step(B, M, taken)
    g = _gains(B, Minv, criterion, Q)
    g[taken] = -np.inf
    return int(np.argmax(g))


MAX_WORK = 50_000_000
"""The largest poses times candidates :func:`select` takes on: its time grows with the
product (8 to 13 us per pair on a 2-core machine for the 6-DoF robot, exchange passes
included: about 7 to 11 minutes here)."""

BYTES_PER_CANDIDATE_PARAMETER = 200
"""Peak memory of the design per candidate and calibrated parameter (the Jacobian's six
rows and the information blocks, with their temporaries): 7.3 GB for a million candidates
of the 6-DoF robot's 42."""


def check_size(candidates: int, poses: int, parameters: int) -> None:
    """Refuse, before any work, a design beyond :data:`MAX_WORK` or beyond the machine's memory.

    Raises
    ------
    CalibrationError
        With the time or the memory it would need.
    """
    if poses * candidates > MAX_WORK:
        raise CalibrationError(
            f"design: {poses} poses from {candidates} candidates is {poses * candidates:.3g} pose-candidate "
            f"pairs, beyond {MAX_WORK:.0e} (about {poses * candidates * 10e-6 / 3600:.2g} h at 10 us a pair); "
            "fewer candidates or poses"
        )
    need = candidates * parameters * BYTES_PER_CANDIDATE_PARAMETER
    total = _physical_memory()
    if total is not None and need > 0.8 * total:
        raise CalibrationError(
            f"design: {candidates} candidates need about {need / 1e9:.3g} GB, more than this machine's "
            f"{total / 1e9:.3g} GB allow; fewer candidates"
        )


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def select(
    space: DesignSpace,
    k: int,
    criterion: str = "d",
    exchange: bool = True,
    max_passes: int = 5,
    progress: Callable[[str, int, int], None] | None = None,
    groups: NDArray[np.int_] | None = None,
    floors: NDArray[np.int_] | None = None,
) -> NDArray[np.int_]:
    """Indices of ``k`` candidates (distinct) chosen by greedy selection and exchange.

    ``progress(phase, done, total)`` is called after every pose of each phase ("choosing",
    then "exchange pass 1", ...). With ``groups`` (each candidate's, N) and ``floors`` (per
    group) the selection holds at least ``floors[g]`` candidates of group ``g`` (an unknown
    instrument's contacts fit its own geometry first)."""
    if criterion not in CRITERIA:
        raise CalibrationError(f"criterion: unknown criterion {criterion!r} (expected one of: {', '.join(CRITERIA)})")
    B, Q = space.blocks, space.Q
    N, r, d = B.shape
    if not 0 < k <= N:
        raise CalibrationError(f"design: {k} poses from {N} candidates")
    check_size(N, k, space.T.shape[0])
    group = np.zeros(N, int) if groups is None else np.asarray(groups)
    floor = np.zeros(group.max() + 1, int) if floors is None else np.asarray(floors)
    if floor.sum() > k:
        raise CalibrationError(f"design: {k} poses, fewer than the {int(floor.sum())} the instruments need at least")
    tell = progress or (lambda phase, done, total: None)
    ridge = 1e-9  # the whitened average information is the identity
    M = ridge * np.eye(d)
    Minv = np.eye(d) / ridge
    chosen: list[int] = []
    taken = np.zeros(N, bool)

    def barred(picked: list[int], left: int) -> NDArray[np.bool_]:
        # where the picks left are the groups' shortfall, only those groups may be picked
        short = np.maximum(floor - np.bincount(group[picked], minlength=floor.size), 0)
        return taken | ~(short[group] > 0) if short.sum() >= left else taken

    for _ in range(k):
        # below full rank every criterion but D is flat: grow the rank first
        c = _best(B, M, Minv, criterion if len(chosen) * r >= d else "d", Q, barred(chosen, k - len(chosen)))
        chosen.append(c)
        taken[c] = True
        M = M + B[c].T @ B[c]
        Minv = _add(Minv, B[c])
        tell("choosing", len(chosen), k)
    if exchange:
        base = criterion_value(M, criterion, Q)
        for npass in range(max_passes):
            improved = False
            for pos in range(k):
                tell(f"exchange pass {npass + 1}", pos + 1, k)
                old = chosen[pos]
                M_out = M - B[old].T @ B[old]
                taken[old] = False
                c = _best(
                    B,
                    M_out,
                    np.linalg.inv(M_out + 1e-12 * np.eye(d)),
                    criterion,
                    Q,
                    barred(chosen[:pos] + chosen[pos + 1 :], 1),
                )
                M_new = M_out + B[c].T @ B[c]
                value = criterion_value(M_new, criterion, Q)
                if c != old and value > base * (1 + 1e-12) + 1e-12 * abs(base):
                    chosen[pos], M, base, improved = c, M_new, value, True
                    Minv = np.linalg.inv(M)
                taken[chosen[pos]] = True
            if not improved:
                break
    return np.array(chosen)


@dataclass(frozen=True)
class Design:
    """A selected pose set and what it promises.

    Attributes
    ----------
    motor : ndarray, shape (K, n)
    index : ndarray of int, shape (K,)
        Candidate rows chosen.
    criterion : str
    value : float
        The criterion (to maximise) of the selection.
    rank : int
        Rank of its information matrix, of ``dimension``.
    dimension : int
    indices : dict
        Observability indices O1..O4 and log det (whitened coordinates).
    """

    motor: NDArray[np.float64]
    index: NDArray[np.int_]
    criterion: str
    value: float
    rank: int
    dimension: int
    indices: dict[str, float]


def information(space: DesignSpace, index: NDArray[np.int_]) -> NDArray[np.float64]:
    """The whitened information matrix of a set of candidates."""
    B = space.blocks[index]
    return np.einsum("nrd,nre->de", B, B)


def describe(space: DesignSpace, index: NDArray[np.int_], criterion: str) -> Design:
    """The :class:`Design` of a set of candidate rows."""
    M = information(space, index)
    s = np.sqrt(np.clip(np.linalg.eigvalsh(M)[::-1], 0, None))
    rank = int(np.sum(s > 1e-9 * max(s[0], 1e-300)))
    return Design(
        space.motor[index],
        np.asarray(index),
        criterion,
        criterion_value(M, criterion, space.Q),
        rank,
        M.shape[0],
        observability_indices(s[:rank], len(index)),
    )


def predicted_metric(
    space: DesignSpace, index: NDArray[np.int_], verify: NDArray[np.float64], samples: int = 200, seed: int = 0
) -> dict[str, float]:
    """Median and 90th percentile of the paper's error metric (the max over ``verify``
    of the tool points' displacement) predicted by the Cramer-Rao bound of the set: errors
    drawn from its covariance around the robot itself, the metric to first order
    (:func:`~casadical.analysis.accuracy.sampled_max_errors`)."""
    M = information(space, index)
    sigma = np.linalg.pinv(M)  # whitened coordinates, stated noise already in the rows
    cov = space.T @ space.whiten @ sigma @ space.whiten.T @ space.T.T
    w, V = np.linalg.eigh(cov)
    L = V * np.sqrt(np.clip(w, 0, None))
    robot = space.robot
    basis = free_basis(robot, space.problem)
    draws = np.random.default_rng(seed).standard_normal((samples, L.shape[1])).T  # the draws one by one
    errs = sampled_max_errors(robot, verify, basis, L, draws)
    return {"median_mm": float(np.median(errs)), "p90_mm": float(np.percentile(errs, 90))}


def candidates(
    robot: Robot,
    n: int,
    rng: np.random.Generator,
    margin: float = 0.0,
    ranges: NDArray[np.float64] | None = None,
    floor_mm: float | None = None,
) -> NDArray[np.float64]:
    """``n`` configurations uniform in the joint ranges (or the sub-ranges ``ranges``, (n, 2)
    joint values, where the arm may be measured), each range narrowed by ``margin`` (a
    fraction) at both ends; with ``floor_mm``, only configurations whose joints and tool
    stay above the plane ``z = floor_mm`` of the base frame (:func:`above_floor`)."""
    if not 0 <= margin < 0.5:
        raise CalibrationError(f"margin: expected a fraction from 0 to 0.5, got {margin}")
    r = robot.ranges.copy() if ranges is None else np.asarray(ranges, dtype=float).copy()
    if r.shape != (robot.n, 2) or np.any(r[:, 0] >= r[:, 1]):
        raise CalibrationError(f"ranges: expected {robot.n} ordered (lower, upper) pairs")
    span = r[:, 1] - r[:, 0]
    r[:, 0] += margin * span
    r[:, 1] -= margin * span
    if floor_mm is None:
        return rng.uniform(r[:, 0], r[:, 1], size=(n, robot.n)) / robot.ratios
    kept: list[NDArray[np.float64]] = []
    drawn = 0
    while sum(len(k) for k in kept) < n and drawn < FLOOR_DRAWS * n:
        q = rng.uniform(r[:, 0], r[:, 1], size=(n, robot.n))
        drawn += n
        kept.append(q[above_floor(robot, q / robot.ratios, floor_mm)])
    q = np.concatenate(kept)[:n]
    if len(q) < n:
        raise CalibrationError(
            f"floor: only {len(q)} of {drawn} configurations keep the joints and the tool above z = {floor_mm:g} mm; "
            "lower the floor or widen the ranges"
        )
    return q / robot.ratios


FLOOR_DRAWS = 50
"""Configurations drawn per candidate wanted, at most, above a floor."""


def above_floor(robot: Robot, motor: NDArray[np.float64], floor_mm: float) -> NDArray[np.bool_]:
    """Per configuration (readings, (N, n)): whether every moving joint's axis point (the
    point nearest the origin at home, carried by the joints before it; the first joint's,
    on the base, does not move) and the tool origin are above ``z = floor_mm`` in the
    robot's base frame (the model's, its ``[base]`` left out): the arm clear of a floor or
    a table."""
    from casadical.kinematics.lie import joint_exponentials

    xi = robot.twists
    q = robot.joint_values(motor)
    exps = joint_exponentials(xi, q)
    g = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
    ok = np.ones(len(q), bool)
    for k in range(robot.n):
        w, v = xi[k, 3:], xi[k, :3]
        a = np.cross(w, v) / float(w @ w) if robot.joints[k].rotational else np.zeros(3)
        if k:
            ok &= (g[:, :3, :3] @ a + g[:, :3, 3])[:, 2] > floor_mm
        g = g @ exps[:, k]
    return ok & ((g @ robot.tool)[:, 2, 3] > floor_mm)
