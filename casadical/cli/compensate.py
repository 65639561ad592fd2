"""What reaches the controller: ``compensate`` (a corrected program), ``offsets`` (joint
offsets, tool and base for a controller that takes nothing else) and ``forms`` (the
held-out accuracy of each way a calibration can reach the robot)."""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from casadical.cli.common import (
    emit,
    load_model,
    named_joints,
    read_data,
)
from casadical.errors import CalibrationError

NOT_REACHED_STATUS = 10
"""Exit status of ``compensate`` when some rows could not be reached (they are named)."""


# ------------------------------------------------------------------------ compensate


def _program(
    path: str, robot: Any, args: argparse.Namespace
) -> tuple[Any, np.ndarray, np.ndarray | None, Any, list[str]]:
    """The model to compensate with, the readings, the desired poses (None for readings
    alone), the measurements (or None) and the joint columns (the model's joint names or
    q1..qn, as the file gives them) of a program file. A program of a target's poses (a
    target column naming one target) is compensated for that target: the model's tool is
    moved onto it."""
    from casadical.io.files import read_text
    from casadical.io.measurements import MAX_POSES, joint_columns, load_configurations

    text = read_text(Path(path))
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise CalibrationError(f"{path}: empty program, expected a header line and rows")
    if len(lines) - 1 > MAX_POSES:
        raise CalibrationError(f"{path}: {len(lines) - 1} rows, at most {MAX_POSES} in one program")
    header = [h.strip() for h in _header(path, lines[0])]
    names = named_joints(robot)
    columns = list(names) if names and header[: robot.n] == list(names) else [f"q{i + 1}" for i in range(robot.n)]
    if "x" in header:
        data = read_data(path, robot, args)
        if data.uses_targets:
            named = sorted({data.target_names[k] for k in np.unique(data.target)})
            if len(named) > 1:
                raise CalibrationError(
                    f"{path}: a program names the targets {', '.join(named)}: one program, one TCP (the target that "
                    "is the tool's working point)"
                )
            tcp = robot.resolved().targets[robot.target_index(tuple(named))[named[0]]]
            robot = robot.resolved().replace(tool=robot.resolved().tool @ tcp.offset, targets=())
        poses = np.broadcast_to(np.eye(4), (data.n_poses, 4, 4)).copy()
        poses[:, :3, :3] = data.rotation
        poses[:, :3, 3] = data.position
        return robot, data.motor, poses, data, columns
    n = joint_columns(header, names)
    joints = header[:n] if n else [h for h in header if len(h) > 1 and h[0] == "q" and h[1:].isdigit()]
    if len(joints) != robot.n or n != robot.n:
        raise CalibrationError(
            f"{path}: line 1: {len(joints)} joint columns ({','.join(joints)}), the model has {robot.n}"
            + (f" ({','.join(names)})" if names else "")
        )
    extra = [h for h in header if h not in joints]
    if extra:
        raise CalibrationError(
            f"{path}: line 1: column {extra[0]!r} in a program of readings (joint columns only; a payload needs the "
            "desired poses: give x,y,z and the orientation as in a measurement file)"
        )
    return robot, load_configurations(path, robot.n, args.joint_unit, robot.rotational, names), None, None, columns


def _header(path: str, line: str) -> list[str]:
    """A program's header line's cells (a malformed line: one line's error)."""
    csv.field_size_limit(1 << 20)
    try:
        return next(csv.reader([line]))
    except csv.Error as e:
        raise CalibrationError(f"{path}: line 1: not a CSV header: {e}") from None


def cmd_compensate(args: argparse.Namespace) -> int:
    from casadical.compensation import compensate
    from casadical.io.files import check_writable, write_text_atomic
    from casadical.io.measurements import joint_unit_comment

    if Path(args.output).suffix.lower() != ".csv":
        raise CalibrationError(f"--output {args.output}: a compensated program is a CSV (.csv)")
    model = load_model(args.model, args)
    nominal = load_model(args.nominal, args) if args.nominal else None
    check_writable(args.output)
    model, motor, desired, data, columns = _program(args.program, model, args)
    if desired is not None and nominal is not None:
        raise CalibrationError(
            f"--nominal: {args.program} gives the desired poses; the nominal only stands for them in a program of "
            "readings"
        )
    if desired is None and nominal is None:
        raise CalibrationError(f"{args.program}: readings only: give --nominal, the model they were computed with")
    if nominal is not None and nominal.n != model.n:
        raise CalibrationError(f"--nominal {args.nominal}: {nominal.n} joints, the calibrated model has {model.n}")
    orientation = not args.position_only
    if desired is not None and orientation and not data.has_orientation.all():
        raise CalibrationError(f"{args.program}: rows without an orientation: pass --position-only")
    payload = None if data is None else data.payload
    c = compensate(model, motor, desired, nominal=nominal, orientation=orientation, payload=payload)
    # the program's unit on output, as on input
    shown = c.motor.copy()
    rot = np.array(model.rotational, bool)
    if args.joint_unit == "deg":
        shown[:, rot] = np.degrees(shown[:, rot])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns + ["reached", "nominal_error_mm", "residual_mm", "reason"])
    for k in range(len(c.motor)):
        w.writerow(
            [repr(float(v)) for v in shown[k]]
            + [str(bool(c.reached[k])).lower(), f"{c.nominal_error_mm[k]:.6g}", f"{c.residual_mm[k]:.3g}", c.reasons[k]]
        )
    unit = "deg" if args.joint_unit == "deg" else "rad"
    head = (
        f"# compensated by casadical with {args.model}, in the robot's base frame (the registration left out)"
        + "\n"
        + joint_unit_comment(unit)
    )
    write_text_atomic(args.output, head + buf.getvalue())
    out = c.summary() | {"output": args.output, "joint_unit": unit}

    def text(r: dict[str, Any]) -> str:
        lines = [
            f"{r['reached']} of {r['rows']} rows compensated into {args.output}: the uncorrected program would miss by "
            f"{r['nominal_error_mm']['rms']:.4g} mm RMS ({r['nominal_error_mm']['max']:.4g} max) on the calibrated "
            f"model; corrected, {r['residual_mm']['max']:.2g} mm at most"
        ]
        lines += [f"  row {i} (0-based) not reached: {why}" for i, why in r["not_reached"].items()]
        if r["beyond_region"]:
            lines.append(
                f"  {len(r['beyond_region'])} rows lie beyond the readings the calibration data covered (the model's "
                "[region]): the model is extrapolated there, its accuracy not established (--json: beyond_region)"
            )
        return "\n".join(lines)

    emit(out, args.json, text)
    return 0 if c.complete else NOT_REACHED_STATUS


# --------------------------------------------------------------------------- offsets


def _offsets_text(fit: Any, path: Path, source: str) -> str:
    """The offsets document in the file's format, written by the format's own library
    (names quoted as it quotes them)."""
    doc = fit.as_dict() | {"source": source}
    suffix = path.suffix.lower()
    head = f"joint offsets by casadical from {source}: add each to the joint's reading"
    if suffix in (".yaml", ".yml"):
        import yaml

        return f"# {head}\n" + yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)
    if suffix == ".json":
        import json

        return json.dumps(doc, indent=2) + "\n"
    if suffix == ".toml":
        import tomli_w

        return f"# {head}\n" + tomli_w.dumps(doc)
    raise CalibrationError(f"--output {path}: expected .toml, .yaml or .json")


def cmd_offsets(args: argparse.Namespace) -> None:
    from casadical.compensation import offsets_fit, offsets_of
    from casadical.io.files import check_writable, write_text_atomic
    from casadical.io.measurements import load_configurations

    nominal = load_model(args.nominal, args)
    out_path = Path(args.output)
    if out_path.suffix.lower() not in (".toml", ".yaml", ".yml", ".json"):
        raise CalibrationError(f"--output {args.output}: expected .toml, .yaml or .json")
    measured = args.source.lower().endswith(".csv")
    if not measured and args.no_register:
        raise CalibrationError("--no-register: applies to measurements only (a model's registration is left out)")
    if measured and args.configurations:
        raise CalibrationError("--configurations: applies to a calibrated model (measurements give their own)")
    check_writable(args.output)
    if measured:
        data = read_data(args.source, nominal, args)
        fit = offsets_fit(nominal, data, register=not args.no_register)
        what = f"the measurements {args.source}"
    else:
        motor = (
            load_configurations(args.configurations, nominal.n, args.joint_unit, nominal.rotational)
            if args.configurations
            else None
        )
        calibrated = load_model(args.source, args)
        fit = offsets_of(calibrated, nominal, motor=motor)
        region = (
            f"at the configurations of {args.configurations}"
            if args.configurations
            else "in the region its data covered ([region])"
            if calibrated.region is not None
            else "over the joint ranges"
        )
        what = f"the calibrated model {args.source} {region}"
    if fit.rms_mm > fit.nominal_rms_mm * (1 + 1e-6) + 1e-9 and not args.save_anyway:
        raise CalibrationError(
            f"offsets: with them the nominal is off by {fit.rms_mm:.4g} mm RMS on {what}, worse than without them "
            f"({fit.nominal_rms_mm:.4g} mm, base and tool fitted); not written (--save-anyway writes them)"
        )
    write_text_atomic(out_path, _offsets_text(fit, out_path, args.source))
    rep = fit.as_dict() | {"output": args.output}
    emit(
        rep,
        args.json,
        lambda r: "\n".join(
            [f"offsets fitted to {what}, written to {args.output}:"]
            + [f"  {k}: {v:.6g}" for k, v in r["offsets"].items()]
            + [
                f"  with them the nominal model is off by {r['rms_mm']:.4g} mm RMS, {r['max_mm']:.4g} mm at most "
                f"(base and tool fitted alone: {r['nominal_rms_mm']:.4g} mm RMS)"
            ]
            + (
                [
                    f"  {', '.join(r['tied'])}: one motion with the base or the tool, held at the nominal's zero (the "
                    "base or tool correction carries it)"
                ]
                if r["tied"]
                else []
            )
        ),
    )


# ----------------------------------------------------------------------------- forms


def cmd_forms(args: argparse.Namespace) -> None:
    from casadical.analysis.validation import validate
    from casadical.cli.calibrate import baseline
    from casadical.compensation import forms
    from casadical.data.frames import registration
    from casadical.kinematics.lie import invert_transform

    nominal = load_model(args.nominal, args)
    calibrated = load_model(args.calibrated, args)
    data = read_data(args.data, calibrated, args)
    if args.register:
        # another session's file: its frame registered on its own to the calibrated model
        B = registration(calibrated.replace(base=np.eye(4)), data)
        data = data.with_frame(calibrated.base @ invert_transform(B))
    fitted = baseline(nominal.replace(base=calibrated.base), data, None, False)
    models = forms(calibrated, nominal, fitted, region=data.motor, payload=data.payload)
    rows = {name: validate(model, data).as_dict() for name, model in models.items()}

    def text(r: dict[str, Any]) -> str:
        wide = max(len(name) for name in r) + 1
        lines = [
            f"held-out error of each form on {args.data} ({data.n_poses} rows), mm:",
            f"  {'form':<{wide}} rms     max",
        ]
        for name, v in r.items():
            lines.append(f"  {name:<{wide}} {v['position_mm']['rms']:<7.4g} {v['position_mm']['max']:.4g}")
        return "\n".join(lines)

    emit(rows, args.json, text)
