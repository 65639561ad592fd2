"""The commands behind ``casadical``: each reads its files, calls the library and prints
what it found; :mod:`casadical.cli` parses the arguments and turns errors into one line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from casadical.errors import CalibrationError


def _emit(obj: dict[str, Any], as_json: bool, text: Callable[[dict[str, Any]], str]) -> None:
    if as_json:
        print(json.dumps(obj, indent=2, default=float))
    else:
        print(text(obj))


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


# ---------------------------------------------------------------------------- show


def model_report(robot: Any) -> dict[str, Any]:
    """Everything ``casadical show`` prints, as plain data."""
    from casadical.relations import joint_errors, relation_errors

    rel = relation_errors(robot)
    je = joint_errors(robot)
    return {
        "name": robot.name,
        "joints": [
            {
                "index": i + 1,
                "name": j.name,
                "type": j.type,
                "twist": j.twist.tolist(),
                "pitch": j.pitch,
                "range": list(j.range),
                "norm_error": je[i].norm_error,
                "pitch_error_mm": je[i].pitch_error_mm,
            }
            for i, j in enumerate(robot.joints)
        ],
        "tool": robot.tool.tolist(),
        "transmission": robot.transmission.tolist(),
        "relations": [
            {
                "relation": e.relation.label(),
                "angle_deg": math.degrees(e.angle_rad),
                "distance_mm": e.distance_mm,
                "kept": not e.broken(robot.relation_tolerance),
            }
            for e in rel
        ],
        "tolerance": {"angle_rad": robot.relation_tolerance[0], "distance_mm": robot.relation_tolerance[1]},
        "base": robot.base.tolist(),
        "targets": [
            {
                "name": t.name,
                "kind": "frame" if t.frame else "point",
                "translation": None if t.home is not None else t.offset[:3, 3].tolist(),
                "home": None if t.home is None else [float(x) for x in t.home],
            }
            for t in robot.targets
        ],
    }


def cmd_show(args: argparse.Namespace) -> None:
    from casadical.io.models import load_robot

    robot = load_robot(args.robot, args.base_link, args.tip_link)
    rep = model_report(robot)

    def text(r: dict[str, Any]) -> str:
        out = [f"{args.robot}: {r['name'] or '(unnamed)'}, {len(r['joints'])} joints"]
        out.append(f"{'#':>2} {'type':<9} {'twist (v mm, omega)':<72} range")
        for j in r["joints"]:
            tw = " ".join(f"{x:10.4f}" for x in j["twist"])
            out.append(f"{j['index']:>2} {j['type']:<9} {tw}  [{j['range'][0]:.4g}, {j['range'][1]:.4g}]")
        out.append("tool at home:")
        out += ["   " + " ".join(f"{x:11.4f}" for x in row) for row in r["tool"][:3]]
        if not np.array_equal(np.array(r["base"]), np.eye(4)):
            out.append("base (the robot's base frame in the measurement frame):")
            out += ["   " + " ".join(f"{x:11.4f}" for x in row) for row in r["base"][:3]]
        for t in r["targets"]:
            where = (
                f"at {', '.join(f'{x:.4f}' for x in t['translation'])} mm in the tool frame"
                if t["translation"] is not None
                else f"measured at home at {', '.join(f'{x:.4f}' for x in t['home'])} mm"
            )
            out.append(f"target {t['name']} ({t['kind']}) {where}")
        C = np.array(r["transmission"])
        if not np.array_equal(C, np.eye(C.shape[0])):
            out.append("transmission (joint = C @ motor):")
            out += ["   " + " ".join(f"{x:11.6g}" for x in row) for row in C]
        worst_norm = max(j["norm_error"] for j in r["joints"])
        worst_pitch = max(j["pitch_error_mm"] for j in r["joints"])
        out.append(f"joints: unit norms within {worst_norm:.2g}, pitches within {worst_pitch:.2g} mm")
        tol = r["tolerance"]
        out.append(f"relations (tolerance {math.degrees(tol['angle_rad']):.2g} deg, {tol['distance_mm']:.2g} mm):")
        for rel in r["relations"]:
            state = "kept" if rel["kept"] else "BROKEN"
            out.append(
                f"   {rel['relation']:<28} angle {rel['angle_deg']:.3g} deg, "
                f"distance {rel['distance_mm']:.3g} mm  {state}"
            )
        if not r["relations"]:
            out.append("   (none declared)")
        else:
            broken = [x["relation"] for x in r["relations"] if not x["kept"]]
            worst_a = max(x["angle_deg"] for x in r["relations"])
            worst_d = max(x["distance_mm"] for x in r["relations"])
            out.append(
                f"{'all relations kept' if not broken else 'BROKEN: ' + ', '.join(broken)} "
                f"(largest errors: {worst_a:.2g} deg, {worst_d:.2g} mm)"
            )
        return "\n".join(out)

    _emit(rep, args.json, text)


# ----------------------------------------------------------------------- relations


def cmd_relations(args: argparse.Namespace) -> None:
    from casadical.constraints import project_onto_relations
    from casadical.detection import detect_relations
    from casadical.io import load_robot, save_robot
    from casadical.io.files import check_writable

    robot = load_robot(args.robot, args.base_link, args.tip_link)
    if args.write:
        check_writable(args.write)
    kept, implied = detect_relations(robot, args.tolerance_angle, args.tolerance_distance)
    declared = {r.label() for r in robot.relations}
    out = {
        "robot": args.robot,
        "tolerance": {"angle_rad": args.tolerance_angle, "distance_mm": args.tolerance_distance},
        "relations": [r.label() for r in kept],
        "implied": [r.label() for r in implied],
        "declared": sorted(declared),
        "new": [r.label() for r in kept if r.label() not in declared],
    }
    if args.write:
        model = project_onto_relations(robot.replace(relations=tuple(kept)))
        save_robot(model, args.write, f"{args.robot} with the relations its geometry keeps (casadical relations).")
        out["written"] = args.write

    def text(r: dict[str, Any]) -> str:
        lines = [f"{r['robot']}: {len(r['relations'])} independent relations kept at every configuration"]
        lines += [f"   {x}{'' if x in declared else '   (not declared)'}" for x in r["relations"]]
        if r["implied"]:
            lines.append("implied by those: " + ", ".join(r["implied"]))
        if "written" in r:
            lines.append(f"wrote {r['written']}")
        return "\n".join(lines)

    _emit(out, args.json, text)


# ------------------------------------------------------------------------ simulate


def cmd_simulate(args: argparse.Namespace) -> None:
    from casadical.io import load_robot, save_measurements
    from casadical.measurements import NoiseModel, sample_configurations, simulate

    robot = load_robot(args.robot, args.base_link, args.tip_link)
    rng = _rng(args.seed)
    if args.configurations:
        from casadical.io.measurements import load_configurations

        motor = load_configurations(args.configurations, robot.n)
    else:
        motor = sample_configurations(robot, args.poses, rng)
    targets = tuple(x.strip() for x in args.targets.split(",")) if args.targets else ()
    if targets:
        try:
            robot.target_index(targets)
        except CalibrationError as e:
            raise CalibrationError(f"--targets: {e}") from None
    data = simulate(robot, motor, NoiseModel(args.noise_position, args.noise_orientation), rng, targets)
    if args.position_only:
        data = dataclasses.replace(data, has_orientation=np.zeros(data.n_poses, bool))
    rotational = tuple(j.rotational for j in robot.joints)
    save_measurements(data, args.output, joint_unit=args.joint_unit, rotational=rotational)
    print(f"wrote {motor.shape[0]} poses to {args.output}", file=sys.stderr)


# -------------------------------------------------------------------------- verify


def cmd_verify(args: argparse.Namespace) -> None:
    from casadical.io import load_robot
    from casadical.measurements import sample_configurations
    from casadical.metrics import pose_errors

    actual, model = (
        load_robot(args.actual, args.base_link, args.tip_link),
        load_robot(args.model, args.base_link, args.tip_link),
    )
    if actual.n != model.n:
        raise CalibrationError(f"{args.model}: {model.n} joints, {args.actual} has {actual.n}")
    motor = sample_configurations(actual, args.poses, _rng(args.seed))
    e = pose_errors(actual, model, motor)
    rep = {"poses": args.poses, "max_mm": float(e.max()), "mean_mm": float(e.mean())}
    _emit(rep, args.json, lambda r: f"{r['poses']} poses: max error {r['max_mm']:.6g} mm, mean {r['mean_mm']:.6g} mm")


# ------------------------------------------------------------------------ identify


def cmd_identify(args: argparse.Namespace) -> None:
    from casadical import identifiability as idf
    from casadical.io import load_robot
    from casadical.jacobian import weighted
    from casadical.measurements import NoiseModel, sample_configurations

    robot = load_robot(args.robot, args.base_link, args.tip_link)
    if args.data:
        from casadical.workflow import read_data

        data = read_data(args.data, robot, args)
        motor, has_o = data.motor, data.has_orientation
        source = f"{data.n_poses} poses of {args.data}"
    elif args.strategy == "eq16":
        motor = idf.eq16_configurations(robot)
        has_o, source = None, f"eq. 16 strategy ({motor.shape[0]} poses)"
    else:
        motor = sample_configurations(robot, args.samples, _rng(args.seed))
        has_o, source = None, f"{args.samples} random poses (seed {args.seed})"
    if args.targets:
        return _identify_targets(args, robot, np.unique(motor, axis=0), source)
    if args.screw_pitch and "screw" not in robot.types:
        raise CalibrationError(f"--screw-pitch: {args.robot} has no screw joint")
    if args.couplings_requested and not robot.couplings:
        raise CalibrationError(f"--pitch: {args.robot} has no transmission coupling (ball-screw pitch) to calibrate")
    noise = NoiseModel(args.noise_position, args.noise_orientation)
    poses = robot.forward_kinematics(motor)
    if args.constrained:
        if not robot.relations:
            raise CalibrationError(f"--constrained: {args.robot} declares no relations")
        cj = idf.constrained_jacobian(
            robot, motor, ratios=args.ratios, couplings=args.couplings_requested, pitches=args.screw_pitch
        )
        A = cj.A
        params = [idf.Parameter(f"direction{k + 1}", "adjoint") for k in range(A.shape[1])]
        expected = cj.dimension
    else:
        A, params = idf.calibration_jacobian(
            robot,
            motor,
            offsets=args.offsets,
            ratios=args.ratios,
            couplings=args.couplings_requested,
            pitches=args.screw_pitch,
        )
        expected = idf.expected_rank(
            robot, ratios=args.ratios, couplings=args.couplings_requested, pitches=args.screw_pitch
        )
    rep = idf.rank_report(weighted(A, poses, noise, has_o), params, motor.shape[0])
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
                    status = "no effect (kernel of eq. 14)"
                elif ok:
                    status = "identifiable"
                else:
                    status = (
                        "dependent on " + ", ".join(r["dependent_on"].get(p.name, []))
                        if r["dependent_on"].get(p.name)
                        else "unidentifiable (no effect in this data)"
                    )
                lines.append(f"{p.name:<20} {status}")
        ind = r["indices"]
        lines.append("observability: " + ", ".join(f"{k} {v:.4g}" for k, v in ind.items()))
        return "\n".join(lines)

    _emit(out, args.json, text)


def _identify_targets(args: argparse.Namespace, robot: Any, motor: np.ndarray, source: str) -> None:
    from casadical.identifiability import target_identifiability
    from casadical.measurements import NoiseModel

    names = tuple(x.strip() for x in args.targets.split(","))
    try:
        robot.target_index(names)
    except CalibrationError as e:
        raise CalibrationError(f"--targets: {e}") from None
    t = target_identifiability(
        robot.resolved(), motor, names, NoiseModel(args.noise_position, args.noise_orientation), args.ratios
    )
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

    _emit(out, args.json, text)


# ------------------------------------------------------------------------- convert


def cmd_convert(args: argparse.Namespace) -> None:
    from casadical.io import load_robot, save_robot
    from casadical.io.files import check_writable

    robot = load_robot(args.model, args.base_link, args.tip_link)
    check_writable(args.output)
    template = args.template
    if template is None and str(args.output).lower().endswith(".urdf") and str(args.model).lower().endswith(".urdf"):
        template = args.model
    save_robot(
        robot,
        args.output,
        f"Converted by casadical from {args.model}.",
        form=args.form,
        template=template,
        base_link=args.base_link,
        tip_link=args.tip_link,
    )
    print(f"wrote {args.output}", file=sys.stderr)


# --------------------------------------------------------------------------- study


def cmd_study(args: argparse.Namespace) -> int:
    import time

    from casadical.study import load_study, run_study, write_outputs
    from casadical.study.runner import Progress

    config = load_study(args.study)
    if args.trials is not None:
        config = config.with_trials(args.trials)
    output = args.output or f"study-out/{config.name}"
    t0 = time.perf_counter()
    bars: list[Progress] = []

    def progress(total: int, done: int) -> Progress:
        bars.append(Progress(total, done, f"study {config.name}"))
        return bars[-1]

    try:
        rows = run_study(
            config,
            output,
            workers=args.workers,
            scheduler=args.scheduler,
            resume=args.resume,
            progress=progress,
            scheduler_timeout=args.scheduler_timeout,
        )
    except KeyboardInterrupt:
        print(
            f"\ncasadical study: interrupted; the finished trials are in {output}: run the same command with "
            "--resume to finish",
            file=sys.stderr,
        )
        return 130
    wall = time.perf_counter() - t0
    summ = write_outputs(config, rows, output, wall, predict_accuracy=not args.no_prediction)
    before = bars[0].start_done if bars else 0
    note = f" ({before} were done already)" if before else ""
    written = ["study.json", "rows.csv", "summary.json", "claims.json"]
    written += [] if args.no_prediction else ["prediction.json"]
    written += ["figure.png", "figure.pdf", "report.md"]
    print(
        f"{config.trials - before} trials run in {wall:.1f} s{note}; wrote in {output}/: {', '.join(written)}",
        file=sys.stderr,
    )
    _emit(
        summ,
        args.json,
        lambda s: "\n".join(
            f"{model:>7} {method:<12} median max {v['median_max_mm']:.4g} mm, mean max {v['mean_max_mm']:.4g} mm"
            for model, by in s.items()
            for method, v in by.items()
        ),
    )


# -------------------------------------------------------------------------- parser
