"""The verdict: whether a calibration's answer can be trusted, computed from the data, in
one place for every method.

Before solving, :func:`gate` asks whether the data determine the method's model set at
the start model. After solving, :func:`assess` turns a method's :class:`Solution` into a
:class:`Result`: optimality, fit against the stated noise, covariance, outliers and, for a
method that keeps relations, the test of those relations against a free fit.

Every test works in the Adjoint-error coordinates of :mod:`casadical.modelset`, on the
weighted Jacobian of the free basis restricted to the method's model set, so the same
code judges every method and no method judges itself.

Verdicts, in the order they are decided:

* ``unidentifiable``: the data determine fewer directions of the model set than generic
  data of the same kind would (too few poses, identical poses, a joint that never moves).
  Directions no data of this kind can see (the tool's orientation from positions only)
  are *unobserved*: held at their start values, listed, not a failure.
* ``not-converged``: a Gauss-Newton step in the model set would still lower the cost by
  more than ``stationarity`` times the cost, or the kept relations are broken beyond the
  model's tolerance, whatever the solver said.
* ``poor-fit``: the residuals are more than ``fit_threshold`` times the stated noise
  (``sigma_ratio``); tested on the free fit first when relations are tested, so that a
  misfit that is not the relations' fault is called what it is.
* ``relations-rejected``: the likelihood-ratio test of the kept relations against a free
  fit of the same data (F form, noise estimated from the free fit) rejects them at level
  ``alpha``; the per-relation score tests name the ones the data reject.
* ``ok`` otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.special import chdtrc, fdtrc

from casadical.identifiability import degenerate_data_notes
from casadical.jacobian import free_basis, weighted_jacobian
from casadical.lie import adjoint_from_transform, transform_from_twist
from casadical.measurements import Measurements, sample_configurations
from casadical.methods import free
from casadical.model import Robot
from casadical.modelset import coordinate_names, joint_maps, model_set_basis
from casadical.problem import Problem
from casadical.relations import relation_errors, relation_rows
from casadical.result import FitTest, RelationTest, Result, Solution


@dataclass(frozen=True)
class VerdictOptions:
    """Thresholds of the verdict (all documented in the README).

    Attributes
    ----------
    fit_threshold : float
        ``sigma_ratio`` above which the fit is poor: the residual RMS over the stated
        noise. 1.5 is far outside the chi-square's spread for any data set of more than a
        few poses, and inside what a noise figure that is 1.5 times too optimistic gives.
    alpha : float
        Level of the relation tests.
    outlier_z : float
        Robust (median/MAD) z-score of a pose's normalised residual above which it is
        listed as a suspected outlier ...
    outlier_floor : float
        ... provided its normalised residual is also above this many stated sigmas.
    stationarity : float
        Largest Gauss-Newton-predicted decrease of the cost, relative to the cost (at
        least 1), at which a model counts as an optimum.
    reference_poses : int
        Random poses of the start model that stand for "generic data of this kind".
    """

    fit_threshold: float = 1.5
    alpha: float = 0.01
    outlier_z: float = 3.5
    outlier_floor: float = 2.0
    stationarity: float = 1e-6
    reference_poses: int = 60


@dataclass(frozen=True)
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
    """

    hold: frozenset[str]
    unobserved: list[str]
    unidentified: list[str]
    rank: int
    expected: int
    notes: list[str] = field(default_factory=list)


def _free_jacobian(robot: Robot, problem: Problem) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    return weighted_jacobian(robot, problem, free_basis(robot, problem))


@dataclass(frozen=True)
class _Fit:
    """A Jacobian restricted to a model set, in column-scaled SVD form.

    ``J`` may be the triangular factor ``R`` of ``J = Q R``: the singular values, the
    covariance and (for residuals ``Q^T r``) the predicted decrease are the same.
    """

    rank: int
    U: NDArray[np.float64]  # (rows, rank)
    W: NDArray[np.float64]  # (k, rank): coordinates of the set's identified directions, whitened

    @staticmethod
    def of(J: NDArray[np.float64], T: NDArray[np.float64]) -> _Fit:
        A = J @ T
        d = np.linalg.norm(A, axis=0)
        live = d > 1e-12 * max(d.max(initial=0.0), 1e-300)
        if not live.any():
            return _Fit(0, np.zeros((J.shape[0], 0)), np.zeros((T.shape[0], 0)))
        U, s, Vt = np.linalg.svd(A[:, live] / d[live], full_matrices=False)
        r = int(np.sum(s > 1e-9 * s[0]))
        # A (T_live D^-1 V S^-1) = U: W maps unit steps of U's directions to coordinates
        W = T[:, live] @ ((Vt[:r].T / d[live][:, None]) / s[:r])
        return _Fit(r, U[:, :r], W)

    def predicted_decrease(self, r: NDArray[np.float64]) -> float:
        """Cost decrease of the Gauss-Newton step in the set."""
        u = self.U.T @ r
        return 0.5 * float(u @ u)

    def covariance(self) -> NDArray[np.float64]:
        """``(J^T J)^+`` restricted to the set, in coordinates."""
        return self.W @ self.W.T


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
    motor = sample_configurations(robot, n, np.random.default_rng(20261214))
    ref = Measurements.from_poses(motor, robot.forward_kinematics(motor))
    if not orientation:
        ref = Measurements(ref.motor, ref.position, ref.rotation, np.zeros(n, bool))
    return _free_jacobian(robot, problem.replace(data=ref))[1]


def _unidentifiable_names(
    names: list[str], T: NDArray[np.float64], J: NDArray[np.float64], J_ref: NDArray[np.float64]
) -> list[str]:
    """Coordinates with a visible share in the directions the data leave open."""
    ref = _Fit.of(J_ref, T)
    A = J @ ref.W  # the data in reference-whitened coordinates
    _, s, Vt = np.linalg.svd(A, full_matrices=True)
    rank = int(np.sum(s > 1e-9 * max(s[0] if s.size else 0.0, 1e-300)))
    K = ref.W @ Vt[rank:].T  # open directions, in coordinates
    if K.size == 0:
        return []
    weight = np.abs(K) * np.linalg.norm(J_ref, axis=0)[:, None]
    share = weight / np.maximum(weight.max(axis=0, keepdims=True), 1e-300)
    return [nm for nm, row in zip(names, share) if row.max() > 0.2]


_REFERENCE: dict[tuple, tuple[NDArray[np.float64], list[str]]] = {}


def _reference(problem: Problem, orientation: bool, n_ref: int) -> tuple[NDArray[np.float64], list[str]]:
    """The reference Jacobian of this kind of data and the unobserved coordinates, cached
    per start geometry (a study calibrates from one start many times)."""
    robot = problem.nominal
    key = (
        robot.twists.tobytes(),
        robot.tool.tobytes(),
        robot.transmission.tobytes(),
        robot.ranges.tobytes(),
        problem.ratios,
        problem.couplings,
        problem.noise,
        orientation,
        n_ref,
    )
    if key in _REFERENCE:
        return _REFERENCE[key]
    names = coordinate_names(robot, problem.ratios, problem.couplings)
    J_kind = _reference_jacobian(problem, orientation, n_ref)
    unobserved: list[str] = []
    if not orientation:
        eye = np.eye(len(names))
        J_gen = _reference_jacobian(problem, False, n_ref, generic=True)
        rank_kind = _Fit.of(J_gen, eye).rank
        rank_full = _Fit.of(_reference_jacobian(problem, True, n_ref, generic=True), eye).rank
        # hold coordinates from the end (tool, ratios, couplings before joints) as long as
        # holding them loses no direction this kind of data sees
        keep = list(range(len(names)))
        for c in reversed(range(len(names))):
            if len(names) - len(keep) >= rank_full - rank_kind:
                break
            trial = [k for k in keep if k != c]
            if _Fit.of(J_gen, eye[:, trial]).rank == rank_kind:
                keep = trial
                unobserved.insert(0, names[c])
    if len(_REFERENCE) > 32:
        _REFERENCE.clear()
    _REFERENCE[key] = (np.linalg.qr(J_kind)[1], unobserved)
    return _REFERENCE[key]


def gate(problem: Problem, keeps_relations: bool, options: VerdictOptions = VerdictOptions()) -> Gate:
    """Identifiability of the method's model set on these data, at the start model."""
    robot = problem.nominal
    names = coordinate_names(robot, problem.ratios, problem.couplings)
    n_ref = max(options.reference_poses, len(names))
    orientation = bool(problem.data.has_orientation.any())
    J_kind, unobserved = _reference(problem, orientation, n_ref)
    hold = frozenset(unobserved)
    T = model_set_basis(robot, problem.relations if keeps_relations else None, problem.ratios, problem.couplings, hold)
    J = np.linalg.qr(_free_jacobian(robot, problem)[1])[1]
    expected = _Fit.of(J_kind, T).rank
    rank = _Fit.of(J, T).rank
    notes = []
    if unobserved:
        notes.append(
            f"{', '.join(unobserved)} cannot be seen by this kind of measurement"
            + (" (positions only)" if not orientation else "")
            + " and are held at their start values"
        )
    unidentified = _unidentifiable_names(names, T, J, J_kind) if rank < expected else []
    if rank < expected:
        unidentified = unidentified or ["(a combination of parameters)"]
        d = problem.data
        notes += degenerate_data_notes(robot, d.motor, T.shape[1], d.has_orientation)
    return Gate(hold, unobserved, unidentified, rank, expected, notes)


def _outliers(res: NDArray[np.float64], has_o: NDArray[np.bool_], options: VerdictOptions):
    per = np.sqrt(np.sum(res * res, axis=1) / np.where(has_o, 6.0, 3.0))
    med = float(np.median(per))
    mad = float(np.median(np.abs(per - med)))
    if mad <= 0:
        return per, []
    z = 0.6745 * (per - med) / mad
    return per, [int(i) for i in np.flatnonzero((z > options.outlier_z) & (per > options.outlier_floor))]


def predicted_cost(problem: Problem, robot: Robot, relations: tuple | None) -> float:
    """The cost one Gauss-Newton step from ``robot`` reaches in the models that keep
    ``relations`` (None: the free set): a cheap estimate of the optimum near ``robot``."""
    r, J = _free_jacobian(robot, problem)
    Q, R = np.linalg.qr(J)
    fit = _Fit.of(R, model_set_basis(robot, relations, problem.ratios, problem.couplings, problem.hold))
    return 0.5 * float(r @ r) - fit.predicted_decrease(Q.T @ r)


def _wald(free_robot: Robot, cov: NDArray[np.float64], rel) -> tuple[float, int] | None:
    """Wald statistic of one relation at the free fit: its residual rows ``h`` against
    their covariance ``G C G^T`` (``G`` by central differences of the twists, mapped to
    Adjoint-error coordinates), and its degrees of freedom."""
    h_of = relation_rows(free_robot, rel)
    tw0 = free_robot.twists
    h0 = h_of(tw0)
    maps = joint_maps(free_robot)[0]
    G = np.zeros((h0.size, cov.shape[0]))
    col = np.cumsum([0] + [m.shape[1] for m in maps])
    for j in sorted(set(rel.joints)):
        Gj = np.zeros((h0.size, 6))
        for a in range(6):
            e = 1e-6 * max(1.0, abs(tw0[j, a]))
            tp, tm = tw0.copy(), tw0.copy()
            tp[j, a] += e
            tm[j, a] -= e
            Gj[:, a] = (h_of(tp) - h_of(tm)) / (2 * e)
        G[:, col[j] : col[j + 1]] = Gj @ maps[j]
    V = G @ cov @ G.T
    dsc = np.sqrt(np.clip(np.diag(V), 1e-300, None))
    w, U = np.linalg.eigh(V / np.outer(dsc, dsc))
    keep = w > 1e-10 * max(w.max(initial=0.0), 1e-300)
    if not keep.any():
        return None
    u = U[:, keep].T @ (h0 / dsc)
    return float(np.sum(u * u / w[keep])), int(keep.sum())


def _relation_test(
    problem: Problem,
    chi2: float,
    r: NDArray[np.float64],
    J: NDArray[np.float64],
    fit: _Fit,
    free_fit: Solution,
    options: VerdictOptions,
) -> tuple[RelationTest | None, float, str]:
    """The relation test, the free fit's sigma ratio, and a note when it cannot be done
    (``r``, ``J``: the method's residuals and Jacobian in the reduced form ``Q^T r``, ``R``)."""
    rels = tuple(problem.relations or ())
    m = problem.n_residuals
    T_free = model_set_basis(free_fit.robot, None, problem.ratios, problem.couplings, problem.hold)
    p_free = _Fit.of(J, T_free).rank
    if p_free < T_free.shape[1] or m <= p_free:
        return None, float("nan"), "the data do not determine a free fit, so the relations cannot be tested"
    c_free = min(free_fit.cost_final, 0.5 * chi2)
    s2 = max(2 * c_free / (m - p_free), 1e-12)  # a noise estimate at rounding level is no estimate
    c_set = 0.5 * chi2 - fit.predicted_decrease(r)
    q = p_free - fit.rank
    lr = max(2 * (c_set - c_free), 0.0)
    if q <= 0:
        return None, float(np.sqrt(s2)), "the relations fix no direction the data determine"
    p_f = float(fdtrc(q, m - p_free, lr / q / s2))
    per: dict[str, tuple[float, int, float]] = {}
    rejected: list[str] = []
    if p_f < options.alpha:
        # which relations: each one alone, by its Wald test at the free fit
        r_f, J_f = _free_jacobian(free_fit.robot, problem)
        cov_free = _Fit.of(np.linalg.qr(J_f)[1], T_free).covariance()
        for rel in rels:
            one = _wald(free_fit.robot, cov_free, rel)
            if one is not None:
                per[rel.label()] = (one[0], one[1], float(fdtrc(one[1], m - p_free, one[0] / one[1] / s2)))
        # Holm's step-down correction: one test per relation, family-wise level alpha
        for i, k in enumerate(sorted(per, key=lambda k: per[k][2])):
            if per[k][2] >= options.alpha / (len(per) - i):
                break
            rejected.append(k)
        rejected.sort(key=[rel.label() for rel in rels].index)
        if not rejected and per:
            rejected = [min(per, key=lambda k: per[k][2])]
    test = RelationTest(lr, q, p_f, float(chdtrc(q, lr)), per, rejected)
    return test, float(np.sqrt(s2)), ""


POOR_FIT_CAUSES = (
    "the stated noise is too optimistic (pass the instrument's figures: --noise-position, --noise-orientation), "
    "a declared relation is wrong, outliers, a local minimum (the start may be too far from the robot), "
    "or errors the model does not have (compliance, backlash, thermal drift)"
)


def assess(
    problem: Problem,
    solution: Solution,
    gate_: Gate,
    keeps_relations: bool,
    notes: list[str] | None = None,
    options: VerdictOptions = VerdictOptions(),
    free_fit: Solution | None = None,
) -> Result:
    """The verdict on a method's solution (see the module docstring). ``free_fit``: the
    free method's fit of the same data, against which kept relations are tested (made
    here, warm-started at the solution, when not given)."""
    robot = solution.robot
    data = problem.data
    rels = tuple(problem.relations or ()) if keeps_relations else ()
    r, J = _free_jacobian(robot, problem)
    Q, R = np.linalg.qr(J)  # every test below needs only R and Q^T r
    rq = Q.T @ r
    names = coordinate_names(robot, problem.ratios, problem.couplings)
    T = model_set_basis(robot, rels if keeps_relations else None, problem.ratios, problem.couplings, problem.hold)
    fit = _Fit.of(R, T)
    m = problem.n_residuals
    chi2 = float(r @ r)
    dof = m - fit.rank
    sigma_ratio = float(np.sqrt(chi2 / dof)) if dof > 0 else float("nan")
    fit_test = FitTest(chi2, dof, float(chdtrc(dof, chi2)) if dof > 0 else float("nan"), sigma_ratio)
    decrease = fit.predicted_decrease(rq)
    errs = relation_errors(robot, rels)
    angle = max((e.angle_rad for e in errs), default=0.0)
    dist = max((e.distance_mm for e in errs), default=0.0)
    tol = problem.nominal.relation_tolerance
    # a least-squares method must stop at an optimum of its set; the projection method
    # at its own fixed point, which is not one (its distance from the optimum shows in
    # the relation test's statistic instead)
    if solution.least_squares:
        stationary = decrease <= options.stationarity * max(0.5 * chi2, 1.0)
    else:
        stationary = solution.solver_converged
    kept = angle <= tol[0] and dist <= tol[1]
    converged = stationary and kept
    res = r.reshape(-1, 6)
    normres, outliers = _outliers(res, data.has_orientation, options)
    notes = list(notes or []) + list(gate_.notes)
    rel_test, free_sigma = None, float("nan")
    if keeps_relations and rels and converged:
        if free_fit is None:
            free_fit = free.solve(problem.replace(nominal=robot, relations=()))
        rel_test, free_sigma, why = _relation_test(problem, chi2, rq, R, fit, free_fit, options)
        if why:
            notes.append(why)
    if not converged:
        verdict = "not-converged"
        if not stationary and not solution.least_squares:
            text = f"the {solution.method} method did not reach its fixed point"
        elif not stationary:
            text = (
                f"not an optimum: a Gauss-Newton step would still lower the cost by {decrease:.3g} "
                f"(of {0.5 * chi2:.6g})"
            )
        else:
            text = f"the kept relations are broken by up to {angle:.3g} rad and {dist:.3g} mm"
    elif rel_test is not None and free_sigma > options.fit_threshold:
        verdict = "poor-fit"
        text = (
            f"even without the relations the residuals are {free_sigma:.3g} times the stated noise "
            f"(threshold {options.fit_threshold:g}); usual causes: {POOR_FIT_CAUSES}"
        )
    elif rel_test is not None and rel_test.rejected:
        verdict = "relations-rejected"
        text = (
            f"the data reject relation{'s' if len(rel_test.rejected) > 1 else ''} {', '.join(rel_test.rejected)} "
            f"(likelihood ratio {rel_test.statistic:.4g} on {rel_test.dof} degrees of freedom, "
            f"p = {rel_test.p_value:.2g}); "
            f"drop {'them' if len(rel_test.rejected) > 1 else 'it'} from the model, or calibrate with the free method"
        )
    elif sigma_ratio > options.fit_threshold:
        verdict = "poor-fit"
        text = (
            f"the residuals are {sigma_ratio:.3g} times the stated noise (threshold {options.fit_threshold:g}); "
            f"usual causes: {POOR_FIT_CAUSES}"
        )
    else:
        verdict = "ok"
        text = f"the fit matches the stated noise (sigma ratio {sigma_ratio:.3g})"
    if outliers:
        notes.append(f"suspected outliers: poses {', '.join(str(i) for i in outliers)} (0-based rows)")
    if solution.least_squares:
        cov = fit.covariance()
    else:
        cov = np.zeros((0, 0))
        notes.append(
            "no covariance: the projection method's model is a fixed point of step-and-project, not a "
            "least-squares optimum"
        )
    message = f"{verdict}: {text}; solver: {solution.message}"
    if notes:
        message += "; " + "; ".join(notes)
    return Result(
        solution.method,
        robot,
        verdict,
        converged,
        solution.status,
        message,
        solution.iterations,
        solution.cost_initial,
        0.5 * chi2,
        np.linalg.norm(res[:, :3], axis=1) * problem.noise.position_mm,
        np.where(data.has_orientation, np.linalg.norm(res[:, 3:], axis=1) * problem.noise.orientation_rad, np.nan),
        normres,
        outliers,
        angle,
        dist,
        solution.time_s,
        cov,
        names if solution.least_squares else [],
        list(gate_.unobserved),
        [],
        fit_test,
        rel_test,
        rels,
        solution.multipliers,
        notes,
    )


def refused(problem: Problem, method: str, gate_: Gate, keeps_relations: bool, notes: list[str]) -> Result:
    """The result of a calibration the data cannot support: the start model, unchanged."""
    robot = problem.nominal
    r, _ = _free_jacobian(robot, problem)
    res = r.reshape(-1, 6)
    rels = tuple(problem.relations or ()) if keeps_relations else ()
    shown = ", ".join(gate_.unidentified[:12]) + (" ..." if len(gate_.unidentified) > 12 else "")
    text = (
        f"unidentifiable: these data determine {gate_.rank} of the {gate_.expected} directions the "
        f"{method} method calibrates; not determined: {shown}; the model was not changed"
    )
    all_notes = list(notes) + list(gate_.notes)
    if all_notes:
        text += "; " + "; ".join(all_notes)
    return Result(
        method,
        robot,
        "unidentifiable",
        False,
        "not_solved",
        text,
        0,
        0.5 * float(r @ r),
        0.5 * float(r @ r),
        np.linalg.norm(res[:, :3], axis=1) * problem.noise.position_mm,
        np.where(
            problem.data.has_orientation,
            np.linalg.norm(res[:, 3:], axis=1) * problem.noise.orientation_rad,
            np.nan,
        ),
        np.sqrt(np.sum(res * res, axis=1) / np.where(problem.data.has_orientation, 6.0, 3.0)),
        [],
        0.0,
        0.0,
        0.0,
        unobserved=list(gate_.unobserved),
        unidentified=list(gate_.unidentified),
        relations=rels,
        notes=all_notes,
    )
