"""The commands that read measurements: ``residuals``, ``validate`` and ``calibrate`` (with
registration, targets, held-out validation, a robust loss and a report)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from casadical.errors import CalibrationError


def _emit(obj: dict[str, Any], as_json: bool, text: str) -> None:
    print(json.dumps(obj, indent=2, default=float) if as_json else text)


def read_data(path: str, robot: Any, args: argparse.Namespace) -> Any:
    """A measurement file read with the command's units and Euler convention."""
    from casadical.io.measurements import ReadOptions, load_measurements

    opts = ReadOptions(
        getattr(args, "joint_unit", "rad"), getattr(args, "euler", None), getattr(args, "orientation_unit", "rad")
    )
    data = load_measurements(path, robot.n, opts, tuple(j.rotational for j in robot.joints))
    if data.target_names:
        try:
            robot.target_index(data.target_names)
        except CalibrationError as e:
            raise CalibrationError(f"{path}: {e}") from None
    return data


# ----------------------------------------------------------------------- residuals


def cmd_residuals(args: argparse.Namespace) -> None:
    from casadical.io import load_robot
    from casadical.metrics import residual_stats

    model = load_robot(args.model, args.base_link, args.tip_link)
    data = read_data(args.data, model, args)
    s = residual_stats(model, data)
    rep: dict[str, Any] = {
        "poses": s.poses,
        "rms_position_mm": s.rms_position_mm,
        "max_position_mm": s.max_position_mm,
        "rms_orientation_rad": s.rms_orientation_rad,
        "max_orientation_rad": s.max_orientation_rad,
    }
    if args.per_pose:
        from casadical.measurements import NoiseModel
        from casadical.metrics import normalized_residuals, pose_residuals

        noise = NoiseModel(args.noise_position, args.noise_orientation, args.noise_position_axes)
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
    _emit(
        rep,
        args.json,
        f"{rep['poses']} poses: position rms {rep['rms_position_mm']:.6g} mm, max {rep['max_position_mm']:.6g} mm; "
        f"orientation rms {rep['rms_orientation_rad']:.6g} rad, max {rep['max_orientation_rad']:.6g} rad",
    )


# ------------------------------------------------------------------------ validate


def cmd_validate(args: argparse.Namespace) -> None:
    from casadical.frames import registration
    from casadical.io import load_robot
    from casadical.validation import validate

    model = load_robot(args.model, args.base_link, args.tip_link)
    data = read_data(args.data, model, args)
    if args.register:
        model = model.replace(base=registration(model, data))
    v = validate(model, data)
    _emit(v.as_dict(), args.json, "\n".join(v.lines()))


# ----------------------------------------------------------------------- calibrate


EXIT_STATUS = {"ok": 0, "unidentifiable": 3, "poor-fit": 4, "relations-rejected": 5, "not-converged": 6}
"""Exit status of ``casadical calibrate`` per verdict (2 is bad input, 130 an interrupt)."""


def cmd_calibrate(args: argparse.Namespace) -> int:
    from casadical.calibration import Options, calibrate
    from casadical.io import load_robot, save_robot
    from casadical.io.files import check_writable
    from casadical.measurements import NoiseModel
    from casadical.validation import holdout_split, validate

    nominal = load_robot(args.nominal, args.base_link, args.tip_link)
    data = read_data(args.data, nominal, args)
    relations = () if args.relations == "none" else None
    if args.relations == "none" and args.method != "explicit":
        raise CalibrationError(
            "--relations none: only the explicit method takes it (the free method keeps no relation)"
        )
    if args.validate and args.holdout is not None:
        raise CalibrationError("--validate and --holdout: give one of them")
    check_writable(args.output)  # before the solve, not after it
    template = args.template
    if template is None and args.output.lower().endswith(".urdf") and args.nominal.lower().endswith(".urdf"):
        template = args.nominal
    if args.output.lower().endswith(".urdf") and template is None:
        raise CalibrationError(f"--output {args.output}: a URDF is written into a template URDF (--template T.urdf)")
    if args.report:
        report_dir = Path(args.report)
        if report_dir.exists() and not report_dir.is_dir():
            raise CalibrationError(f"--report {args.report}: exists and is not a folder")
    held = None
    if args.validate:
        held = read_data(args.validate, nominal, args)
    elif args.holdout is not None:
        fit_rows, held_rows = holdout_split(data, args.holdout, np.random.default_rng(args.seed))
        data, held = data.subset(fit_rows), data.subset(held_rows)
    options = None
    if args.max_iterations is not None:
        from casadical.methods.explicit import ExplicitOptions
        from casadical.methods.projection import ProjectionOptions

        kinds = {"explicit": ExplicitOptions, "projection": ProjectionOptions}
        options = kinds.get(args.method, Options)(max_iterations=args.max_iterations)
    noise = NoiseModel(args.noise_position, args.noise_orientation, args.noise_position_axes)
    res = calibrate(
        nominal,
        data,
        args.method,
        noise=noise,
        ratios=args.ratios,
        pitch=args.pitch,
        offsets=args.offsets,
        relations=relations,
        options=options,
        screw_pitch=args.screw_pitch,
        register=not args.no_register,
        loss=args.loss,
        loss_scale=args.loss_scale,
        validation=held,
    )
    # the fair baseline: the nominal model in the same registered frame
    registered = nominal.replace(base=res.robot.base)
    written = res.ok or args.save_anyway
    if written:
        header = f"Calibrated by casadical ({res.method}) from {args.nominal} and {args.data}.\nverdict {res.message}"
        save_robot(
            res.robot,
            args.output,
            header,
            form=args.form,
            template=template,
            base_link=args.base_link,
            tip_link=args.tip_link,
        )
    out = res.summary()
    out["output"] = args.output if written else None
    validation = None
    if held is not None:
        validation = {"nominal": validate(registered, held), "calibrated": validate(res.robot, held)}
        out["validation"] = {k: v.as_dict() for k, v in validation.items()}
    if args.report:
        from casadical.report import write_report

        files = write_report(Path(args.report), nominal, registered, res, data, held, validation, noise)
        out["report"] = [str(f) for f in files]
    if args.json:
        _emit(out, True, "")
    else:
        print("\n".join(_calibrate_lines(res, args, written, validation)))
    return EXIT_STATUS[res.verdict]


def _calibrate_lines(res: Any, args: argparse.Namespace, written: bool, validation: dict | None) -> list[str]:
    ms = res.time_s * 1e3
    solved = "" if res.status == "not_solved" else f" after {res.iterations} iterations in {ms:.1f} ms"
    lines = [
        f"{res.method}: verdict {res.verdict}{solved}",
        f"  {res.message}",
        f"  cost {res.cost_initial:.6g} -> {res.cost_final:.6g}; position rms {res.rms_position_mm:.4g} mm"
        + (
            f", orientation rms {res.rms_orientation_rad:.4g} rad"
            if np.isfinite(res.residual_orientation_rad).any()
            else ""
        )
        + f"; sigma ratio {res.sigma_ratio:.3g}",
    ]
    if res.relations:
        lines.append(f"  relations kept to {res.relation_angle_rad:.2g} rad and {res.relation_distance_mm:.2g} mm")
    if res.relations_test is not None:
        lines.append(f"  relation test: {res.relations_test.line()}")
    if res.unobserved:
        lines.append(f"  unobserved (held): {', '.join(res.unobserved)}")
    if res.outliers:
        lines.append(f"  suspected outliers (0-based rows): {', '.join(map(str, res.outliers))}")
    for note in res.notes:
        if not note.startswith("suspected outliers"):  # listed above
            lines.append(f"  note: {note}")
    if res.prediction_test is not None:
        lines.append(f"  prediction test: {res.prediction_test.line()}")
    if validation is not None:
        for name, v in validation.items():
            lines.append(f"  validation, {name}: " + v.lines()[0])
            lines += ["    " + x.strip() for x in v.lines()[1:]]
    if args.report:
        lines.append(f"  report in {args.report}/report.md")
    lines.append(
        f"  wrote {args.output}"
        if written
        else f"  {args.output} not written (verdict {res.verdict}; --save-anyway writes it all the same)"
    )
    return lines
