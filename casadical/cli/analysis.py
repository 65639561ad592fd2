"""Commands that ask what a model and measurements say: ``identify``, ``residuals``,
``validate``."""

from __future__ import annotations

import argparse
import warnings
from typing import Any

import numpy as np

from casadical.cli.common import (
    emit,
    load_model,
    named_joints,
    noise_from,
    read_data,
    read_options,
    targets_from,
    unknowns_from,
)
from casadical.errors import CalibrationError

# ------------------------------------------------------------------------ identify


def _convention(robot: Any, Aw: Any, params: list, args: argparse.Namespace) -> dict[str, Any] | None:
    """What the poses determine of the model file's own parameters (DH or URDF)."""
    from casadical.io.changes import convention_identifiability, in_file_terms

    def compute(form: str) -> tuple[str, list]:
        return convention_identifiability(robot, form, Aw, params, args.robot, args.base_link, args.tip_link)

    return in_file_terms(args.robot, "parameters", compute)


def _identify_instruments(args: argparse.Namespace, robot: Any, data: Any) -> None:
    """``identify`` of a file with instruments' rows (contacts, a camera's pixels): the
    verdict's own identifiability (the gate), with the gauge the instruments' unknown
    geometry takes, what this kind of rows cannot see and the fix named."""
    from casadical.analysis.contacts import check_contacts
    from casadical.analysis.gate import gate
    from casadical.problem import Problem

    if args.constrained or args.targets:
        raise CalibrationError("--constrained and --targets: not with an instruments' file (identify it free)")
    robot = robot.replace(base=np.eye(4))  # contacts carry their own frame: the model's own base
    check_contacts(robot, data)
    problem = Problem(nominal=robot, data=data, noise=noise_from(args), unknowns=unknowns_from(args))
    g = gate(problem, False)
    counts = {i.name: int(rows.size) for i, rows in zip(data.instruments, data.instrument_rows()) if rows.size}
    out = {
        "robot": args.robot,
        "data": f"{data.n_poses} rows of {args.data}",
        "instruments": counts,
        "rank": g.rank,
        "expected": g.expected,
        "held": sorted(g.hold),
        "unidentifiable": g.unidentified,
        "weak": g.weak,
        "equations": g.equations,
        "needed": g.needed,
        "notes": g.notes,
    }

    def text(r: dict[str, Any]) -> str:
        lines = [
            f"{r['robot']}: {r['data']} ("
            + ", ".join(f"{k}: {v} rows" for k, v in r["instruments"].items())
            + f"); {r['rank']} of the {r['expected']} directions this kind of rows can determine"
            + (f"; not determined: {', '.join(r['unidentifiable'])}" if r["unidentifiable"] else "")
        ]
        if r["equations"] < r["needed"]:
            lines.append(f"too few: {r['equations']} residuals, at least {r['needed']} to check a fit")
        if r["weak"]:
            lines.append(f"weakly determined: {', '.join(r['weak'])}")
        lines += [f"note: {n}" for n in r["notes"]]
        return "\n".join(lines)

    emit(out, args.json, text)


def cmd_identify(args: argparse.Namespace) -> None:
    from casadical.analysis import identifiability as idf
    from casadical.coordinates.constrained import constrained_jacobian
    from casadical.coordinates.jacobian import weighted
    from casadical.data.measurements import sample_configurations

    robot = load_model(args.robot, args)
    payload = None
    if getattr(args, "instruments", None) and not args.data:
        raise CalibrationError("--instruments: name the data file its rows are in (--data)")
    if args.data:
        data = read_data(args.data, robot, args)
        if data.contacts:
            return _identify_instruments(args, robot, data)
        motor, has_o, payload = data.motor, data.has_orientation, data.payload
        source = f"{data.n_poses} poses of {args.data}"
    elif args.strategy == "eq16":
        motor = idf.eq16_configurations(robot)
        has_o, source = None, f"eq. 16 strategy ({motor.shape[0]} poses)"
    else:
        motor = sample_configurations(robot, args.samples, np.random.default_rng(args.seed))
        has_o, source = None, f"{args.samples} random poses (seed {args.seed})"
    if args.targets:
        return _identify_targets(args, robot, np.unique(motor, axis=0), source)
    unknowns = unknowns_from(args)
    if unknowns.screw_pitch and "screw" not in robot.types:
        raise CalibrationError(f"--screw-pitch: {args.robot} has no screw joint")
    if unknowns.couplings and not robot.couplings:
        raise CalibrationError(
            f"--couplings: {args.robot} has no transmission coupling (ball-screw pitch) to calibrate"
        )
    if unknowns.compliance and robot.compliance is None:
        from casadical.kinematics.compliance import default_compliance

        loaded = payload is not None and bool(np.any(payload > 0))
        robot = robot.replace(
            compliance=default_compliance(robot.twists, robot.rotational, robot.tool, robot.ranges, payload=loaded)
        )
    if unknowns.compliance and not robot.compliance.terms:
        raise CalibrationError(f"--compliance: no joint of {args.robot} feels a gravity torque that varies")
    noise = noise_from(args)
    poses = robot.forward_kinematics(motor, payload)
    if args.constrained:
        if not robot.relations:
            raise CalibrationError(f"--constrained: {args.robot} declares no relations")
        cj = constrained_jacobian(robot, motor, unknowns, payload=payload)
        A = cj.A
        params = [idf.Parameter(f"direction{k + 1}", "adjoint") for k in range(A.shape[1])]
        expected = cj.dimension
    else:
        A, params = idf.calibration_jacobian(robot, motor, unknowns, payload)
        expected = idf.expected_rank(robot, unknowns)
    Aw = weighted(A, poses, noise, has_o)
    rep = idf.rank_report(Aw, params, motor.shape[0])
    notes = idf.degenerate_data_notes(robot, motor, A.shape[1], has_o)
    out = {
        "robot": args.robot,
        "data": source,
        "constrained": args.constrained,
        "columns": A.shape[1],
        "rank": rep.rank,
        "expected": expected,
        "kernel_dim": rep.kernel_dim,
        "condition_number": rep.condition_number,
        "unidentifiable": rep.unidentifiable,
        "kernel_by_construction": rep.kernel_parameters,
        "dependent_on": rep.combinations,
        "indices": rep.indices,
        "notes": notes,
        "rank_tolerance": idf.RANK_TOLERANCE,
        "singular_values": (rep.singular_values / rep.singular_values[0]).tolist() if rep.singular_values.size else [],
    }
    if args.constrained:
        out["constraint_rows"], out["constraint_rank"] = cj.constraint_rows, cj.constraint_rank
    if unknowns.compliance:
        out["compliance"] = idf.compliance_counts(Aw, params, rep.rank)
    if not args.constrained:
        out["convention"] = _convention(robot, Aw, params, args)

    def text(r: dict[str, Any]) -> str:
        lines = [f"{r['robot']}: {r['data']}" + (", constrained by the declared relations" if r["constrained"] else "")]
        lines.append(
            f"rank {r['rank']} of {r['columns']} columns (theory: {r['expected']}), kernel {r['kernel_dim']}, "
            f"condition number {r['condition_number']:.4g}"
        )
        for note in r["notes"]:
            lines.append(f"note: {note}")
        if not args.constrained:
            lines.append(f"{'parameter':<20} status")
            for p, ok in zip(params, rep.identifiable):
                if p.kind == "kernel":
                    status = "no effect (a motion along or about its own axis; the kernel of eq. 14)"
                elif ok:
                    status = "identifiable"
                else:
                    status = (
                        "dependent on " + ", ".join(r["dependent_on"].get(p.name, []))
                        if r["dependent_on"].get(p.name)
                        else "unidentifiable (no effect in this data)"
                    )
                lines.append(f"{p.name:<20} {status}")
        if "compliance" in r:
            c = r["compliance"]
            lines.append(
                f"compliance: {c['identifiable']} of {c['terms']} terms' directions identifiable beside the geometry"
                + (f" (not: {', '.join(c['unidentifiable'])})" if c["unidentifiable"] else "")
            )
        conv = r.get("convention")
        if conv and conv["parameters"]:
            from casadical.io.changes import FORMS

            title = FORMS[conv["form"]]
            lines.append(f"in the model's own terms ({title}; std under the stated noise):")
            for c in conv["parameters"]:
                if c["status"] == "fixed by the convention":
                    continue
                std = f", std {c['std']:.3g} {c['unit']}" if c["std"] is not None else ""
                lines.append(
                    f"  {c['joint']:<20} {c['parameter']:<7} {c['value']:>12.6g} {c['unit']:<3} {c['status']}{std}"
                )
        ind = r["indices"]
        lines.append("observability: " + ", ".join(f"{k} {v:.4g}" for k, v in ind.items()))
        return "\n".join(lines)

    emit(out, args.json, text)


def _identify_targets(args: argparse.Namespace, robot: Any, motor: np.ndarray, source: str) -> None:
    from casadical.analysis.identifiability import target_identifiability

    names = targets_from(args.targets, robot)
    t = target_identifiability(robot.resolved(), motor, names, noise_from(args), unknowns_from(args))
    out = {"robot": args.robot, "data": source, "targets": list(names)} | t.as_dict()

    def text(r: dict[str, Any]) -> str:
        return "\n".join(
            [
                f"{r['robot']}: {r['data']}, measured at targets {', '.join(names)}",
                f"rank {r['rank']} of {r['columns']} columns (the joints and the targets' offsets; the tool is "
                "held, a gauge beside the targets)",
                f"unidentifiable: {', '.join(r['unidentifiable']) or 'none'}",
                f"tool frame from these targets (offsets known): {r['tool_directions']} of 6 directions observed"
                + ("" if r["tool_directions"] == 6 else " (its orientation is not observed)"),
            ]
        )

    emit(out, args.json, text)


# ------------------------------------------------------------------- repeatability


def cmd_repeatability(args: argparse.Namespace) -> None:
    from casadical.data.repeatability import repeatability
    from casadical.io.measurements import load_measurements

    rotational = None
    n = None
    names = None
    if args.model:
        robot = load_model(args.model, args)
        rotational, n, names = robot.rotational, robot.n, named_joints(robot)
    opts = read_options(args)
    data = load_measurements(args.data, n, opts, rotational, names)
    try:
        rep = repeatability(data, rotational)
    except CalibrationError as e:
        raise CalibrationError(f"{args.data}: {e}") from None
    emit(rep.as_dict(), args.json, lambda r: "\n".join(rep.lines()))


# ----------------------------------------------------------------------- residuals


def cmd_residuals(args: argparse.Namespace) -> None:
    from casadical.data.measurements import readings_warnings
    from casadical.data.metrics import residual_stats

    model = load_model(args.model, args)
    data = read_data(args.data, model, args)
    for message in readings_warnings(model, data):  # residuals of readings in another unit mean nothing
        warnings.warn(message, stacklevel=2)
    s = residual_stats(model, data)
    rep: dict[str, Any] = {
        "poses": s.poses,
        "rms_position_mm": s.rms_position_mm,
        "max_position_mm": s.max_position_mm,
        "rms_orientation_rad": s.rms_orientation_rad,
        "max_orientation_rad": s.max_orientation_rad,
    }
    if args.per_pose:
        from casadical.data.metrics import normalized_residuals, pose_residuals

        noise = noise_from(args)
        dp, dr = pose_residuals(model, data)
        nr = normalized_residuals(model, data, noise)
        rep["per_pose"] = [
            {
                "pose": i,
                "position_mm": float(dp[i]),
                "orientation_rad": None if np.isnan(dr[i]) else float(dr[i]),
                "normalized": float(nr[i]),
            }
            for i in range(data.n_poses)
        ]
        if not args.json:
            print(f"{'pose':>5} {'position mm':>12} {'orient. rad':>12} {'normalized':>10}")
            for row in rep["per_pose"]:
                o = "" if row["orientation_rad"] is None else f"{row['orientation_rad']:.4g}"
                print(f"{row['pose']:>5} {row['position_mm']:>12.4g} {o:>12} {row['normalized']:>10.3g}")
    emit(
        rep,
        args.json,
        f"{rep['poses']} poses: position rms {rep['rms_position_mm']:.6g} mm, max {rep['max_position_mm']:.6g} mm; "
        f"orientation rms {rep['rms_orientation_rad']:.6g} rad, max {rep['max_orientation_rad']:.6g} rad",
    )


# ------------------------------------------------------------------------ validate


def cmd_validate(args: argparse.Namespace) -> None:
    from casadical.analysis.validation import validate
    from casadical.data.frames import registration

    model = load_model(args.model, args)
    data = read_data(args.data, model, args)
    if args.register:
        poses = int(np.unique(data.pose_groups()).size)
        if poses < 3:
            raise CalibrationError(
                f"--register: {args.data} has {poses} pose(s): the registration (6 directions) would absorb them "
                "whole and any model would look exact; give at least 3 poses, better many"
            )
        model = model.replace(base=registration(model, data))
    v = validate(model, data)
    lines = v.lines()
    rms, pairs = v.position_mm["rms"], v.distance_mm["rms"]
    if not args.register and rms > 1.0 and rms > 10 * pairs:
        # distances between poses need no frame: positions far worse than them are a frame's
        lines.append(
            f"  the poses' distances agree to {pairs:.3g} mm RMS while their positions are {rms:.4g} mm off: the "
            "model's frame is not the measurements' (a URDF or a model without the instrument's [base]); "
            "--register fits the frame first"
        )
    emit(v.as_dict(), args.json, "\n".join(lines))
