"""Commands on model files: ``show``, ``relations``, ``simulate``, ``verify``, ``convert``."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from typing import Any

import numpy as np

from casadical.cli.common import (
    check_template,
    emit,
    load_model,
    named_joints,
    noise_from,
    targets_from,
)
from casadical.errors import CalibrationError
from casadical.io.measurements import MAX_POSES, load_configurations

# ---------------------------------------------------------------------------- show


def model_report(robot: Any) -> dict[str, Any]:
    """Everything ``casadical show`` prints, as plain data."""
    from casadical.kinematics.relations import joint_errors, relation_errors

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
    robot = load_model(args.robot, args)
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

    emit(rep, args.json, text)


# ----------------------------------------------------------------------- relations


def cmd_relations(args: argparse.Namespace) -> None:
    from casadical.analysis.detection import detect_relations
    from casadical.io import save_robot
    from casadical.io.files import check_writable
    from casadical.kinematics.constraints import project_onto_relations

    # a relation that holds only to more than these is no relation (and at pi/4 a pair of
    # axes would be parallel and perpendicular at once)
    bounds = (("angle", args.tolerance_angle, 0.1, "rad"), ("distance", args.tolerance_distance, 10.0, "mm"))
    for name, v, top, unit in bounds:
        if not (math.isfinite(v) and 0 < v <= top):
            raise CalibrationError(f"--tolerance-{name}: expected a tolerance in (0, {top:g}] {unit}, got {v!r}")
    robot = load_model(args.robot, args)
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
        out["moved_mm"] = _moved_mm(robot, model)

    def text(r: dict[str, Any]) -> str:
        lines = [f"{r['robot']}: {len(r['relations'])} independent relations kept at every configuration"]
        lines += [f"   {x}{'' if x in declared else '   (not declared)'}" for x in r["relations"]]
        if r["implied"]:
            lines.append("implied by those: " + ", ".join(r["implied"]))
        if "written" in r:
            lines.append(
                f"wrote {r['written']}: made to keep them exactly, its tool moves by up to {r['moved_mm']:.3g} mm "
                "over the joint ranges (500 configurations)"
            )
        return "\n".join(lines)

    emit(out, args.json, text)


def _moved_mm(a: Any, b: Any) -> float:
    """The largest tool-position difference of two models over 500 configurations in the ranges."""
    from casadical.data.measurements import sample_configurations

    q = sample_configurations(a, 500, np.random.default_rng(0))
    return float(np.linalg.norm(a.forward_kinematics(q)[:, :3, 3] - b.forward_kinematics(q)[:, :3, 3], axis=1).max())


# ------------------------------------------------------------------------ simulate


def cmd_simulate(args: argparse.Namespace) -> None:
    from casadical.data.measurements import sample_configurations, simulate
    from casadical.io import save_measurements

    robot = load_model(args.robot, args)
    rng = np.random.default_rng(args.seed)
    if args.configurations and args.poses is not None:
        raise CalibrationError("--poses: --configurations gives the poses; give one of them")
    if args.configurations:
        # in the unit the file declares (casadical design's, in its --joint-unit), rad where
        # it declares none; --joint-unit is the unit written
        motor = load_configurations(args.configurations, robot.n, None, robot.rotational, named_joints(robot))
    else:
        motor = sample_configurations(robot, 100 if args.poses is None else args.poses, rng)
    targets = targets_from(args.targets, robot)
    masses = _payloads(args.payload) if args.payload else np.zeros(1)
    rows = motor.shape[0] * max(len(targets), 1) * len(masses)
    if rows > MAX_POSES:
        raise CalibrationError(
            f"simulate: {motor.shape[0]} poses x {max(len(targets), 1)} targets x {len(masses)} payloads = {rows} "
            f"rows; a measurement file holds at most {MAX_POSES}"
        )
    if args.payload:
        motor = np.tile(motor, (len(masses), 1))
        payload = np.repeat(masses, motor.shape[0] // len(masses))
        data = simulate(robot, motor, noise_from(args), rng, targets, payload=payload)
    else:
        data = simulate(robot, motor, noise_from(args), rng, targets)
    if args.position_only:
        data = dataclasses.replace(data, has_orientation=np.zeros(data.n_poses, bool))
    rotational = tuple(j.rotational for j in robot.joints)
    save_measurements(data, args.output, joint_unit=args.joint_unit, rotational=rotational)
    print(f"wrote {motor.shape[0]} poses to {args.output}", file=sys.stderr)


def _payloads(text: str) -> np.ndarray:
    """The masses of ``--payload A,B``: finite numbers >= 0 (kg)."""
    try:
        masses = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise CalibrationError(f"--payload {text}: expected masses in kg, such as 0,165") from None
    if not np.all(np.isfinite(masses)) or np.any(masses < 0) or np.any(masses > MAX_PAYLOAD_KG):
        raise CalibrationError(f"--payload {text}: expected masses from 0 to {MAX_PAYLOAD_KG:g} kg")
    return masses


MAX_PAYLOAD_KG = 1e6
"""The largest payload ``--payload`` takes (kg): a thousand times the heaviest arm's, and
far within what every reader of a measurement file accepts."""


# -------------------------------------------------------------------------- verify


def cmd_verify(args: argparse.Namespace) -> None:
    from casadical.data.measurements import sample_configurations
    from casadical.data.metrics import pose_errors

    actual, model = load_model(args.actual, args), load_model(args.model, args)
    if actual.n != model.n:
        raise CalibrationError(f"{args.model}: {model.n} joints, {args.actual} has {actual.n}")
    motor = sample_configurations(actual, args.poses, np.random.default_rng(args.seed))
    e = pose_errors(actual, model, motor)
    rep = {"poses": args.poses, "max_mm": float(e.max()), "mean_mm": float(e.mean())}
    emit(rep, args.json, lambda r: f"{r['poses']} poses: max error {r['max_mm']:.6g} mm, mean {r['mean_mm']:.6g} mm")


# ------------------------------------------------------------------------- convert


def cmd_convert(args: argparse.Namespace) -> None:
    from casadical.io import save_robot
    from casadical.io.files import check_writable

    robot = load_model(args.model, args)
    check_writable(args.output)
    template = args.template
    if template is None and str(args.output).lower().endswith(".urdf") and str(args.model).lower().endswith(".urdf"):
        template = args.model
    if template is not None:
        check_template(template, robot, args)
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
