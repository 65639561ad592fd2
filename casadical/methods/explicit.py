"""The explicit method: POE kinematics in CasADi, the relations as equality constraints,
solved by IPOPT, for any robot and any set of relations.

Formulation (:class:`ExplicitSolver`):

* decision variables: the point ``x`` of the relations' constraint set
  (:class:`~casadical.kinematics.relations.ConstraintSet`: shared directions of parallel and coaxial
  axes, common points of concurrent axes, line moments, lengths in units of the robot's
  scale), a left update of the tool ``G = exp(eta^) G0`` (smooth at its start, unlike a
  rotation vector of the tool itself), and, when asked, the ratios and coupling terms
  (each relative to its nominal value);
* cost: the weighted pose residual of :mod:`casadical.problem`, the same as every other method;
* constraints: unit directions, line moments normal to their directions, perpendicular
  and intersecting pairs; with full row rank (LICQ, checked in the tests).

Speed: a small SX function per pose returns its cost, gradient and Gauss-Newton Hessian
``J^T J``; ``map`` sums them over the poses; IPOPT gets that gradient and ``J^T J`` as the
Hessian of the Lagrangian. The relations' own curvature is left out there: beside ``J^T J``
it left IPOPT at its iteration limit on residuals far above the noise (an error the model
lacks, positions only), and the poses' exact Hessian that mends it doubles the solve.
Instruments' rows (planes, spheres, lengths) give their exact Hessian, and with them the
relations' curvature enters: without it IPOPT's restoration stalled on the curved constraint
set contacts reach from a far start (the paper's robot, 23 of 30 draws). A camera's rows
keep ``J^T J``: their distorted projection's second derivatives cost six times their solve.
The solver is built once
per structure (robot structure, relations, number of poses, what is calibrated), compiled
with the C compiler where one is found (pure CasADi otherwise), and reused with the data
passed as parameters.
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import subprocess
import threading
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from casadical.coordinates.compiled import compiled, compiled_or_building, compiler_available
from casadical.coordinates.kernels import deflection, pose_residual
from casadical.coordinates.modelset import placed_in_gauge
from casadical.errors import CalibrationError
from casadical.kinematics import symbolic
from casadical.kinematics.compliance import axis_partner
from casadical.kinematics.constraints import Structure, constrained_twists, constraint_arrays, constraint_set
from casadical.kinematics.lie import transform_from_twist
from casadical.kinematics.model import Relation, Robot
from casadical.methods.explicit_rows import (
    RowsSpec,
    row_frame,
    row_residual,
    start_geometries,
    start_parameters,
)
from casadical.problem import LARGE_POSES, Problem, row_targets
from casadical.result import Solution
from casadical.unknowns import COMPONENTS, Unknowns, target_columns

LOG = logging.getLogger("casadical")


@dataclass(frozen=True)
class ExplicitOptions:
    """Options of the explicit method.

    Attributes
    ----------
    max_iterations : int
        IPOPT's ``max_iter``.
    tolerance : float
        IPOPT's ``tol`` (on the scaled KKT conditions; the cost is O(number of residuals)).
    compile : bool or None
        Compile the solver's functions with the C compiler and wait for it (True), never
        (False), or, by default (None), when a compiler is found and without waiting: a
        structure not yet in the cache is compiled in the background while pure CasADi
        solves (about 5 times slower, the same answers to rounding), and the compiled
        solver takes over from the first solve after the build has finished.
    """

    max_iterations: int = 200
    tolerance: float = 1e-10
    compile: bool | None = None


class ExplicitSolver:
    """The explicit problem for one structure and number of poses, built once.

    Parameters
    ----------
    structure : Structure
        Joint types, pitches, relations (as in :class:`~casadical.kinematics.relations.Structure`).
    n_poses : int
    unknowns : Unknowns
        What is calibrated beside the geometry (the screw pitches are in ``structure``;
        the hold is applied per solve, as bounds).
    couplings : tuple of (int, int)
        The robot's transmission coupling entries (joint, motor), calibrated when
        ``unknowns.couplings``.
    options : ExplicitOptions
    targets : tuple of bool
        Per target: True for a frame (6 variables), False for a point (3).
    compliance : tuple of (int, str, int or None)
        The robot's compliance terms (joint, mass point, the axis point's partner axis):
        their coefficients are variables,
        fixed by bounds unless ``unknowns.compliance``; the deflection is inside the
        symbolic forward kinematics.
    instruments : tuple of RowsSpec
        The instruments whose rows the data have (:mod:`casadical.methods.explicit_rows`):
        their unknown geometry is variables after the robot's.
    """

    def __init__(
        self,
        structure: Structure,
        n_poses: int,
        unknowns: Unknowns,
        couplings: tuple[tuple[int, int], ...],
        options: ExplicitOptions,
        targets: tuple[bool, ...] = (),
        compliance: tuple[tuple[int, str, int | None], ...] = (),
        instruments: tuple[RowsSpec, ...] = (),
    ) -> None:
        self.structure = structure
        self.instruments = instruments
        self.targets = targets
        self.compliance = compliance
        self.fit_compliance = unknowns.compliance
        self.cs = cs = constraint_set(structure)
        self.n = n = len(structure.types)
        self.n_poses = n_poses
        self.ratios = ratios = unknowns.ratios
        self.couplings = couplings = couplings if unknowns.couplings else ()
        L = structure.length_scale
        nr = n if ratios else 0
        nc = len(couplings)
        nt = len(targets)
        nm = len(compliance)
        self.n_target_vars = ntv = sum(6 if f else 3 for f in targets)
        self.n_z = nz = cs.n_x + 6 + ntv + nr + nc + nm
        rotational = tuple(t != "prismatic" for t in structure.types)
        # a coefficient's variable is the deflection (mrad, or um of a prismatic joint) per
        # kg at the robot's length scale: order one for IPOPT
        self.compliance_scale = np.array(
            [1e-3 / (9.80665 * L / 1000) if rotational[j] else 1e-3 * L / 9.80665 for j, _, _ in compliance]
        )
        z = ca.SX.sym("z", nz)
        x = z[: cs.n_x]
        eta = ca.vertcat(z[cs.n_x : cs.n_x + 3] * L, z[cs.n_x + 3 : cs.n_x + 6])
        o_r = cs.n_x + 6 + ntv  # first ratio variable
        # global parameters: tool G0 (16), fixed transmission C0 (n*n), the position
        # and orientation whitening (9 each, column-major), the targets' start offsets X0 (16 each),
        # and with a compliance the gravity direction (3) and the payload point (3)
        n_pg = 16 + n * n + 18 + 16 * nt + (6 if nm else 0)
        self._n_pg = n_pg
        pg = ca.SX.sym("pg", n_pg)
        G0 = ca.reshape(pg[:16], 4, 4)
        C = ca.reshape(pg[16 : 16 + n * n], n, n)
        wp, wo = ca.reshape(pg[16 + n * n : 25 + n * n], 3, 3), ca.reshape(pg[25 + n * n : 34 + n * n], 3, 3)
        # calibrated entries are relative to their nominal value: well scaled for IPOPT
        C = ca.SX(C)
        for i in range(nr):
            C[i, i] = C[i, i] * z[o_r + i]
        for k, (i, j) in enumerate(couplings):
            C[i, j] = C[i, j] * z[o_r + nr + k]
        # per-pose data: motor (n), measured position (3), rotation (9, column-major), mask,
        # the row's weight, a one-hot choice of its target, and with a compliance the payload
        self._n_d = n_d = n + 14 + nt + (1 if nm else 0)
        d = ca.SX.sym("d", n_d)
        motor, pm, Rm, mask = d[:n], d[n : n + 3], ca.reshape(d[n + 3 : n + 12], 3, 3), d[n + 12]
        X = None
        if nt:
            # the row's target, X0 exp(eps^) with a translation-only eps for a point
            X = ca.SX.zeros(4, 4)
            o = cs.n_x + 6
            for t, is_frame in enumerate(targets):
                X0 = ca.reshape(pg[34 + n * n + 16 * t : 50 + n * n + 16 * t], 4, 4)
                k = 6 if is_frame else 3
                e = ca.vertcat(z[o : o + 3] * L, z[o + 3 : o + 6] if is_frame else ca.SX.zeros(3))
                o += k
                X += d[n + 14 + t] * (X0 @ symbolic.transform_from_twist(e))
        twists = cs.twists(x)
        tool = symbolic.transform_from_twist(eta) @ G0
        q = C @ motor
        if nm:
            o_c = o_r + nr + nc
            o_g = 34 + n * n + 16 * nt
            q = q + deflection(
                rotational,
                twists,
                q,
                tool,
                compliance,
                z[o_c : o_c + nm] * ca.DM(self.compliance_scale),
                pg[o_g : o_g + 3],
                pg[o_g + 3 : o_g + 6],
                d[n + 14 + nt],
            )
        # the one symbolic model every kernel is generated from, at this method's variables
        r = pose_residual(
            rotational,
            twists,
            q,
            tool,
            X,
            (pm, Rm, mask, d[n + 13]),
            (wp, wo),
        )
        J = ca.jacobian(r, z)
        inst_fns = self._instrument_functions(z, pg, d, rotational, twists, q, tool, X, L)
        # three per-pose functions, so that IPOPT's cost evaluations in the line search do
        # not pay for the Hessian
        pose_fns = [
            ca.Function("pose_cost", [z, pg, d], [0.5 * ca.sumsqr(r)]),
            ca.Function("pose_grad", [z, pg, d], [0.5 * ca.sumsqr(r), ca.gradient(0.5 * ca.sumsqr(r), z)]),
            ca.Function("pose_hess", [z, pg, d], [ca.triu(J.T @ J)]),
        ]
        compile_ = compiler_available() if options.compile is None else options.compile
        self.pending: Path | None = None  # the library a background compile is building
        if compile_:
            try:
                if options.compile is None:
                    built, lib = compiled_or_building(pose_fns)
                    if built is None:
                        self.pending, compile_ = lib, False
                    else:
                        pose_fns = built
                else:
                    pose_fns = compiled(pose_fns)
            except (OSError, subprocess.CalledProcessError) as err:  # a broken compiler: stay correct, run slower
                warnings.warn(f"explicit method: compiling failed ({err}); using pure CasADi", stacklevel=2)
                compile_ = False
        cost_map, grad_map, hess_map = (fn.map(n_poses, [True, True, False], [True] * fn.n_out()) for fn in pose_fns)
        h, self.constraint_labels = cs.constraints(x)
        h_fun = ca.Function("h", [x], [h])
        self.n_h = h.shape[0]

        self.n_robot = nz
        nw = sum(s.n_vars for s in instruments)
        self.n_z = nz + nw
        n_pi = sum(s.n_params + n_d * s.width * s.rows for s in instruments)
        Zall = ca.MX.sym("z", nz + nw)
        Z = Zall[:nz]
        P = ca.MX.sym("p", n_pg + n_d * n_poses + n_pi)
        PG, D = P[:n_pg], ca.reshape(P[n_pg : n_pg + n_d * n_poses], n_d, n_poses)
        f = cost_map(Z, PG, D)
        fg, grad = grad_map(Z, PG, D)
        H = hess_map(Z, PG, D)
        if instruments:
            grad = ca.vertcat(grad, ca.MX(nw, 1))
            H = ca.diagcat(H, ca.MX(nw, nw))
            o, ow = n_pg + n_d * n_poses, 0
            for spec, fns in zip(instruments, inst_fns):
                Pi = P[o : o + spec.n_params]
                size = n_d * spec.width
                Di = ca.reshape(P[o + spec.n_params : o + spec.n_params + size * spec.rows], size, spec.rows)
                o += spec.n_params + size * spec.rows
                W = Zall[nz + ow : nz + ow + spec.n_vars]
                # the instrument's own variables' place among all (a selection, so that
                # an upper triangle stays one)
                sel = np.r_[np.arange(nz), nz + ow + np.arange(spec.n_vars)]
                E = ca.DM(ca.Sparsity.triplet(nz + nw, sel.size, sel.tolist(), list(range(sel.size))), 1.0)
                ow += spec.n_vars
                maps = [fn.map(spec.rows, [True, True, True, True, False], [True] * fn.n_out()) for fn in fns]
                f = f + maps[0](Z, W, PG, Pi, Di)
                fg_i, grad_i = maps[1](Z, W, PG, Pi, Di)
                fg = fg + fg_i
                grad = grad + ca.mtimes(E, grad_i)
                H = H + ca.mtimes(E, ca.mtimes(maps[2](Z, W, PG, Pi, Di), E.T))
        Z = Zall
        G = h_fun(Z[: cs.n_x])
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", self.n_h)
        grad_f = ca.Function("nlp_grad_f", [Z, P], [fg, grad], ["x", "p"], ["f", "grad_f_x"])
        # with instruments' rows the relations' own curvature too (see the module's note)
        if instruments:
            H = lam_f * H + ca.triu(ca.hessian(ca.dot(lam_g, G), Z)[0])
        else:
            H = lam_f * H
        hess = ca.Function(
            "nlp_hess_l", [Z, P, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]
        )
        ipopt = {
            "print_level": 0,
            "sb": "yes",
            "max_iter": options.max_iterations,
            "tol": options.tolerance,
            "acceptable_tol": 1e-8,
            "acceptable_iter": 5,
        }
        self.solver = ca.nlpsol(
            "explicit",
            "ipopt",
            {"x": Z, "p": P, "f": f, "g": G},
            {"grad_f": grad_f, "hess_lag": hess, "ipopt": ipopt, "print_time": False, "calc_lam_p": False},
        )
        self._cost, self._grad, self._hess = cost_map, grad_map, hess_map
        self._total_cost = ca.Function("total_cost", [Z, P], [f])
        self._lock = threading.Lock()
        self.compiled = compile_
        self._h = h_fun
        self._jh = constraint_arrays(structure)["Jh"]

    def _instrument_functions(self, z, pg, d, rotational, twists, q, tool, X, L) -> list[list[ca.Function]]:
        """Per instrument, its rows' cost, gradient and Hessian (exact but a camera's; upper
        triangle) with respect to the robot's variables and its own, as functions of
        ``(z, w, pg, pi, d)``."""
        out = []
        n = self.n
        frame = row_frame(rotational, twists, q, tool, X)
        for spec in self.instruments:
            w = ca.SX.sym("w", spec.n_vars)
            pi = ca.SX.sym("pi", spec.n_params)
            if spec.kind == "length":
                # a pair: both configurations' rows, the first one's weight
                dd = ca.SX.sym("dd", 2 * self._n_d)
                pa = ca.substitute(frame, d, dd[: self._n_d])[0:3, 3]
                pb = ca.substitute(frame, d, dd[self._n_d :])[0:3, 3]
                e = pa - pb
                length = dd[n] if spec.measured else pi[0]  # the pair's first row's distance cell
                r = ca.sqrt(dd[n + 13]) * (ca.sqrt(ca.dot(e, e) + 1e-24) - length) / pi[1]
                dv = dd
            else:
                # a row's weight (a robust loss' or the repeats') and its observed cells; a
                # camera's board point in the rotation's first cells
                r = ca.sqrt(d[n + 13]) * row_residual(spec, w, pi, frame, d[n : n + 3], d[n + 3 : n + 6], L)
                dv = d
            zw = ca.vertcat(z, w)
            J = ca.jacobian(r, zw)
            c = 0.5 * ca.sumsqr(r)
            # the rows' exact curvature, a camera's Gauss-Newton one (the module's note)
            curvature = J.T @ J if spec.kind == "camera" else ca.hessian(c, zw)[0]
            out.append(
                [
                    ca.Function("row_cost", [z, w, pg, pi, dv], [c]),
                    ca.Function("row_grad", [z, w, pg, pi, dv], [c, ca.gradient(c, zw)]),
                    ca.Function("row_hess", [z, w, pg, pi, dv], [ca.triu(curvature)]),
                ]
            )
        return out

    # ------------------------------------------------------------------ data in, model out

    def _parameters(self, problem: Problem) -> NDArray[np.float64]:
        nom, data = problem.nominal, problem.data
        Rm = np.swapaxes(data.rotation, 1, 2).reshape(data.n_poses, 9)  # column-major 3x3
        w = np.ones(data.n_poses) if problem.cost_weights is None else problem.cost_weights
        cols = [data.motor, data.position, Rm, data.has_orientation.astype(float), w]
        if self.targets:
            cols.append(np.eye(len(self.targets))[row_targets(nom, data)])
        if self.compliance:
            cols.append(np.zeros(data.n_poses) if data.payload is None else data.payload)
        D = np.column_stack(cols)
        pg = np.concatenate(
            [
                nom.tool.T.reshape(-1),
                nom.transmission.T.reshape(-1),
                problem.noise.position_whitening().T.reshape(-1),
                problem.noise.orientation_whitening().T.reshape(-1),
                *(t.offset.T.reshape(-1) for t in nom.targets),
                *((nom.compliance.gravity, nom.compliance.payload_point) if self.compliance else ()),
            ]
        )
        parts = [pg]
        if self.instruments:
            live = [
                (g, inst, rows)
                for g, (inst, rows) in enumerate(zip(data.instruments, data.instrument_rows()))
                if rows.size
            ]
            geometries = start_geometries(nom, data, problem.cost_weights)
            Dp = D.copy()
            Dp[data.instrument >= 0, self.n + 13] = 0.0  # an instrument's row is not a pose
            parts.append(Dp.reshape(-1))
            for spec, (g, inst, rows) in zip(self.instruments, live):
                if inst.kind == "length":
                    pairs = rows.reshape(-1, 2)
                    parts += [
                        start_parameters(spec, inst, geometries[g]),
                        np.hstack([D[pairs[:, 0]], D[pairs[:, 1]]]).reshape(-1),
                    ]
                    continue
                Di = D[rows].copy()
                if inst.kind == "camera":
                    Di[:, self.n + 3 : self.n + 6] = inst.camera.board[data.position[rows, 2].astype(int)]
                parts += [start_parameters(spec, inst, geometries[g]), Di.reshape(-1)]
        else:
            parts.append(D.reshape(-1))
        return np.concatenate(parts)

    def _start(self, robot: Robot) -> NDArray[np.float64]:
        nr = self.n if self.ratios else 0
        c = robot.compliance.coefficients / self.compliance_scale if self.compliance else np.zeros(0)
        return np.concatenate(
            [
                self.cs.x_from_twists(robot.twists),
                np.zeros(6 + self.n_target_vars),
                np.ones(nr + len(self.couplings)),
                c,
                np.zeros(self.n_z - self.n_robot),
            ]
        )

    def robot_at(self, nominal: Robot, z: NDArray[np.float64]) -> Robot:
        """The robot of a solution vector (nominal supplies tool, transmission, ranges)."""
        cs = self.cs
        L = self.structure.length_scale
        tw = constrained_twists(self.structure, z[: cs.n_x])
        eta = np.concatenate([z[cs.n_x : cs.n_x + 3] * L, z[cs.n_x + 3 : cs.n_x + 6]])
        C = nominal.transmission.copy()
        o = cs.n_x + 6
        targets = []
        for t, is_frame in zip(nominal.targets, self.targets):
            k = 6 if is_frame else 3
            e = np.zeros(6)
            e[:k] = z[o : o + k]
            e[:3] *= L
            targets.append(dataclasses.replace(t, offset=t.offset @ transform_from_twist(e)))
            o += k
        if self.ratios:
            C[np.diag_indices(self.n)] *= z[o : o + self.n]
            o += self.n
        for k, (i, j) in enumerate(self.couplings):
            C[i, j] *= z[o + k]
        o += len(self.couplings)
        compliance = nominal.compliance
        if self.compliance:
            compliance = compliance.replace(coefficients=z[o : o + len(self.compliance)] * self.compliance_scale)
        pitches = [
            float(tw[i, :3] @ tw[i, 3:]) if free else j.pitch
            for i, (free, j) in enumerate(zip(self.structure.screw_pitch or [False] * self.n, nominal.joints))
        ]
        return nominal.with_twists(tw, pitches).replace(
            tool=transform_from_twist(eta) @ nominal.tool, transmission=C, targets=tuple(targets), compliance=compliance
        )

    def variable_names(self, robot: Robot | None = None) -> list[str]:
        """A name for each decision variable (the targets named as ``robot``'s)."""
        cs = self.cs
        names = [f"direction{g + 1}.{a}" for g in range(cs.n_dir) for a in "xyz"]
        names += [f"point{p + 1}.{a}" for p in range(cs.n_point) for a in "xyz"]
        names += [f"moment{k + 1}.{a}" for k in range(cs.n_moment) for a in "xyz"]
        names += [f"J{i + 1}.pitch" for i, free in enumerate(self.structure.screw_pitch) if free]
        names += [f"tool.{a}" for a in ("vx", "vy", "vz", "wx", "wy", "wz")]
        if robot is not None:
            names += [name for _, _, name in target_columns(robot)]
        else:
            names += [f"target{t + 1}.{a}" for t, f in enumerate(self.targets) for a in COMPONENTS[: 6 if f else 3]]
        if self.ratios:
            names += [f"ratio{i + 1}/nominal" for i in range(self.n)]
        names += [f"coupling{i + 1},{j + 1}/nominal" for i, j in self.couplings]
        names += [f"C{j + 1}.{p}" for j, p, _ in self.compliance]
        for g, spec in enumerate(self.instruments):
            names += spec.names(f"instrument{g + 1}")
        return names

    def constraint_row_rank(self, z: NDArray[np.float64]) -> tuple[int, int]:
        """(rank, rows) of the constraint Jacobian at ``z`` (LICQ holds when equal)."""
        return self.cs.row_rank(z[: self.cs.n_x])

    def callbacks(self, problem: Problem) -> dict[str, object]:
        """The same problem as numpy callables, to hand to another solver.

        Returns a dict with ``x0``, ``fun``, ``grad``, ``hess`` (Gauss-Newton, full
        matrix), ``constraints`` and ``constraints_jacobian`` (with respect to all of z).
        """
        if self.instruments:
            raise CalibrationError("explicit callbacks: not for data with instruments' rows")
        _, pg, D = self._data(problem)
        nx = self.cs.n_x
        return {
            "x0": self._start(problem.nominal),
            "fun": lambda z: float(self._cost(z, pg, D)),
            "grad": lambda z: np.array(self._grad(z, pg, D)[1]).ravel(),
            "hess": lambda z, *_: self._full_hessian(z, pg, D),
            "constraints": lambda z: np.array(self._h(z[:nx])).ravel(),
            "constraints_jacobian": self._constraint_jacobian,
        }

    def _data(self, problem: Problem) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The solver's parameter vector, and its global and per-pose parts."""
        p = self._parameters(problem)
        k = self._n_pg
        return p, p[:k], p[k : k + self._n_d * self.n_poses].reshape(self.n_poses, -1).T

    def _full_hessian(
        self, z: NDArray[np.float64], pg: NDArray[np.float64], D: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``J^T J`` summed over the poses, both triangles."""
        H = np.array(self._hess(z, pg, D))
        return np.triu(H) + np.triu(H, 1).T

    def _constraint_jacobian(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Jacobian of the constraint rows with respect to all of ``z``."""
        J = np.zeros((self.n_h, self.n_z))
        if self.n_h:
            J[:, : self.cs.n_x] = self._jh(z[: self.cs.n_x])[0]
        return J

    def solve(self, problem: Problem) -> Solution:
        """Calibrate with this solver (the problem must match its structure). Variables
        named in ``problem.hold`` are fixed at their start values."""
        t0 = time.perf_counter()
        p, pg, D = self._data(problem)
        z0 = self._start(problem.nominal)
        f0 = float(self._total_cost(z0, p))
        lbx, ubx = np.full(self.n_z, -np.inf), np.full(self.n_z, np.inf)
        names = self.variable_names(problem.nominal)
        fixed = {f"C{j + 1}.{p}" for j, p, _ in self.compliance} if not self.fit_compliance else set()
        held = [k for k, nm in enumerate(names) if nm in problem.hold or nm in fixed]
        lbx[held] = ubx[held] = z0[held]
        # one solve at a time per solver: CasADi Functions share their work memory, and
        # stats() belongs to the last call
        with self._lock, _noting_interrupts() as interrupted:
            if problem.data.n_poses >= LARGE_POSES:  # after the solver's build: Ctrl-C stops IPOPT at once
                LOG.info("IPOPT iterating on %d poses", problem.data.n_poses)
            sol = self.solver(x0=z0, p=p, lbg=0.0, ubg=0.0, lbx=lbx, ubx=ubx)
            stats = self.solver.stats()
        if interrupted:
            raise KeyboardInterrupt
        status = str(stats["return_status"])
        z = np.array(sol["x"]).ravel()
        lam = np.array(sol["lam_g"]).ravel()
        # IPOPT's status is reported as it is; whether the point is an optimum is the
        # verdict's to say ("acceptable level" and "search direction too small" included)
        if (
            status == "Invalid_Number_Detected"
            or not np.all(np.isfinite(z))
            or not np.isfinite(float(self._total_cost(z, p)))
        ):
            # IPOPT's iterates left the finite numbers (a far start's step through a
            # singular point): no model, the start returned as not solved
            return Solution(
                method="explicit",
                robot=problem.nominal,
                solver_converged=False,
                status="not_finite",
                message=f"IPOPT: the iterates became non-finite ({status.replace('_', ' ').lower()})",
                iterations=int(stats["iter_count"]),
                cost_initial=f0,
                cost_final=f0,
                time_s=time.perf_counter() - t0,
            )
        robot = self.robot_at(problem.nominal, z)
        if self.instruments:
            robot = placed_in_gauge(robot, problem.nominal, problem.hold, problem.unknowns)
        return Solution(
            method="explicit",
            robot=robot,
            solver_converged=status == "Solve_Succeeded",
            status=status,
            message=f"IPOPT: {status.replace('_', ' ').lower()}",
            iterations=int(stats["iter_count"]),
            cost_initial=f0,
            cost_final=float(sol["f"]),
            time_s=time.perf_counter() - t0,
            multipliers={label: float(v) for label, v in zip(self.constraint_labels, lam)},
        )


@contextmanager
def _noting_interrupts() -> Iterator[list[bool]]:
    """CasADi turns Ctrl-C inside IPOPT into a failed solve; note it, so that the caller
    raises it (a stopped solve is no result). In the main thread only, and not where
    SIGINT is ignored (study workers leave it to their parent)."""
    hit: list[bool] = []
    if threading.current_thread() is not threading.main_thread():
        yield hit
        return
    previous = signal.getsignal(signal.SIGINT)
    if previous is signal.SIG_IGN:
        yield hit
        return

    def handler(signum: int, frame: object) -> None:
        hit.append(True)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    try:
        yield hit
    finally:
        signal.signal(signal.SIGINT, previous)


_CACHE: dict[tuple, ExplicitSolver] = {}
_LOCK = threading.Lock()


def _partner(robot: Robot, point: str) -> int | None:
    """The partner axis of an axis mass point ``J<m>`` on ``robot`` (None otherwise)."""
    if not point.startswith("J"):
        return None
    return axis_partner(robot.twists, robot.rotational, int(point[1:]) - 1)


def solver_for(problem: Problem, options: ExplicitOptions | None = None) -> ExplicitSolver:
    """The cached solver for a problem's structure (built on first use)."""
    opts = options or ExplicitOptions()
    unknowns = problem.unknowns.replace(hold=frozenset())  # the hold is a bound, not a structure
    structure = Structure.of(problem.nominal, problem.relations, screw_pitch=unknowns.screw_pitch)
    couplings = problem.nominal.couplings if unknowns.couplings else ()
    targets = tuple(t.frame for t in problem.nominal.targets)
    c = problem.nominal.compliance
    compliance = () if c is None else tuple((t.joint, t.point, _partner(problem.nominal, t.point)) for t in c.terms)
    data = problem.data
    instruments = tuple(
        RowsSpec.of(inst, rows.size) for inst, rows in zip(data.instruments, data.instrument_rows()) if rows.size
    )
    key = (structure, problem.data.n_poses, unknowns, couplings, opts, targets, compliance, instruments)
    with _LOCK:
        cached = _CACHE.get(key)
        if cached is None or (cached.pending is not None and cached.pending.exists()):
            # built now, or rebuilt on the library a background compile has just finished
            _CACHE[key] = ExplicitSolver(
                structure, problem.data.n_poses, unknowns, couplings, opts, targets, compliance, instruments
            )
        return _CACHE[key]


def solve(problem: Problem, options: ExplicitOptions | None = None) -> Solution:
    """Calibrate by the explicit method (IPOPT on the constrained problem)."""
    for k, rel in enumerate(problem.relations or ()):
        if not isinstance(rel, Relation):
            raise CalibrationError(f"relations[{k}]: expected a Relation, got {type(rel).__name__}")
    return solver_for(problem, options).solve(problem)
