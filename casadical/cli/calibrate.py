"""``casadical calibrate``: a calibration with its verdict, written only when it can be
trusted (or asked for), with held-out validation, a robust loss and a report."""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from casadical.cli.common import (
    EXIT_STATUS,
    check_template,
    emit,
    load_model,
    noise_from,
    read_data,
    unknowns_from,
)
from casadical.errors import CalibrationError
from casadical.methods import REGISTRY


def cmd_calibrate(args: argparse.Namespace) -> int:
    from casadical.analysis.robust import Loss
    from casadical.analysis.validation import holdout_split, validate
    from casadical.analysis.verdict import VerdictOptions
    from casadical.calibration import calibrate
    from casadical.io import save_robot
    from casadical.io.files import check_writable

    nominal = load_model(args.nominal, args)
    data = read_data(args.data, nominal, args)
    relations = () if args.relations == "none" else None
    if args.drop_relation:
        if args.relations == "none":
            raise CalibrationError("--drop-relation with --relations none: none is kept already")
        declared = {r.label().replace(" ", ""): r for r in nominal.relations}
        unknown = [d for d in args.drop_relation if d.replace(" ", "") not in declared]
        if unknown:
            raise CalibrationError(
                f"--drop-relation {unknown[0]!r}: not a declared relation of {args.nominal} (declared: "
                f"{'; '.join(r.label() for r in nominal.relations) or 'none'})"
            )
        dropped = {d.replace(" ", "") for d in args.drop_relation}
        relations = tuple(r for k, r in declared.items() if k not in dropped)
    if args.relations == "none" and args.method != "explicit":
        raise CalibrationError(
            "--relations none: only the explicit method takes it (the free method keeps no relation)"
        )
    if args.validate and args.holdout is not None:
        raise CalibrationError("--validate and --holdout: give one of them")
    if args.loss_scale is not None and args.loss == "linear":
        raise CalibrationError("--loss-scale: scales a robust --loss (cauchy, huber, ...); the linear loss has none")
    if args.loss_scale is not None and not 0.1 <= args.loss_scale <= 1e6:
        # below a tenth of the noise every row would be an outlier: a mistake of the option, not of the data
        raise CalibrationError(f"--loss-scale {args.loss_scale:g}: expected a scale in noise units from 0.1 to 1e6")
    if args.validate_register and not args.validate:
        raise CalibrationError("--validate-register: registers the --validate file; give one")
    check_writable(args.output)  # before the solve, not after it
    template = args.template
    if template is None and args.output.lower().endswith(".urdf") and args.nominal.lower().endswith(".urdf"):
        template = args.nominal
    if args.output.lower().endswith(".urdf") and template is None:
        raise CalibrationError(f"--output {args.output}: a URDF is written into a template URDF (--template T.urdf)")
    if template is not None:  # read now: a template that cannot be read must not waste the solve
        check_template(template, nominal, args)
    if args.report is not None:
        report_dir = Path(args.report)
        if not args.report.strip():
            raise CalibrationError("--report: an empty folder name")
        if report_dir.exists() and not report_dir.is_dir():
            raise CalibrationError(f"--report {args.report}: exists and is not a folder")
        if report_dir.resolve() == Path(args.output).resolve():
            raise CalibrationError(f"--report {args.report}: is the --output path")
        parent = report_dir if report_dir.exists() else report_dir.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        if not os.access(parent, os.W_OK | os.X_OK):
            raise CalibrationError(f"--report {args.report}: cannot be created in {parent}")
    held = None
    if args.validate:
        held = read_data(args.validate, nominal, args)
        poses = int(np.unique(held.pose_groups()).size)
        if args.validate_register and poses < 3:
            raise CalibrationError(
                f"--validate-register: {args.validate} has {poses} pose(s): its own registration (6 directions) "
                "would absorb them whole and any model would look exact; give at least 3 poses, better many"
            )
    elif args.holdout is not None:
        fit_rows, held_rows = holdout_split(data, args.holdout, np.random.default_rng(args.seed))
        data, held = data.subset(fit_rows), data.subset(held_rows)
    record = REGISTRY[args.method]
    options = None if args.max_iterations is None else record.options(max_iterations=args.max_iterations)
    noise = noise_from(args)
    if args.noise_orientation_axes is not None and not data.has_orientation.any():
        raise CalibrationError(f"--noise-orientation-axes: {args.data} has no orientation to weigh (positions only)")
    if args.noise_repeatability:
        from casadical.data.repeatability import repeatability

        try:
            rep = repeatability(data, nominal.rotational)
        except CalibrationError as e:
            raise CalibrationError(f"--noise-repeatability: {args.data}: {e}") from None
        noise = dataclasses.replace(
            noise,
            position_mm=rep.noise_position_mm,
            position_axes_mm=None,
            orientation_rad=rep.noise_orientation_rad or noise.orientation_rad,
            orientation_axes_rad=None if rep.noise_orientation_rad else noise.orientation_axes_rad,
        )
    res = calibrate(
        nominal,
        data,
        args.method,
        noise=noise,
        unknowns=unknowns_from(args),
        relations=relations,
        options=options,
        register=not args.no_register,
        loss=Loss(args.loss, 3.0 if args.loss_scale is None else args.loss_scale),
        validation=held,
        validation_register=args.validate_register,
        verdict=VerdictOptions(accuracy_mm=args.accuracy),
    )
    registered = baseline(nominal, data, noise, not args.no_register) if held is not None or args.report else None
    written = res.usable or args.save_anyway
    out = res.summary()
    out["output"] = args.output if written else None
    validation = forms_held = None
    if held is not None:
        model, base_model = res.robot, registered
        if args.validate_register:  # the session's own frame, for both
            from casadical.data.frames import registration

            model = res.robot.replace(base=registration(res.robot.replace(base=np.eye(4)), held))
            base_model = registered.replace(base=registration(registered.replace(base=np.eye(4)), held))
        validation = {"nominal": validate(base_model, held), "calibrated": validate(model, held)}
        out["validation"] = {k: v.as_dict() for k, v in validation.items()}
        out["validation"]["nominal_is"] = BASELINE
        forms_held = _forms_held(res.robot, nominal, registered, held, args.validate_register, data.motor, data.payload)
        out["forms"] = {k: v.as_dict() for k, v in forms_held.items()}
    changes = _joint_changes(nominal, res, args)
    if changes is not None:
        out["joint_changes"] = changes
    if args.report:
        from casadical.io.report import write_report

        files = write_report(
            Path(args.report), nominal, registered, res, data, held, validation, noise, forms_held, changes
        )
        out["report"] = [str(f) for f in files]
    # the model last: a failing report leaves an existing output as it was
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
            data=(data.motor, data.payload),
        )
    if args.json:
        emit(out, True, "")
    else:
        print("\n".join(_calibrate_lines(res, args, written, validation, changes)))
    return EXIT_STATUS[res.verdict]


def _forms_held(
    calibrated: Any, nominal: Any, fitted: Any, held: Any, register: bool, region: Any = None, payload: Any = None
) -> dict[str, Any]:
    """The held-out accuracy of each way the result reaches a controller (each form in the
    held-out session's own frame with ``--validate-register``; the offsets fitted over the
    calibration data's ``region``)."""
    from casadical.analysis.validation import validate
    from casadical.compensation import forms
    from casadical.data.frames import registration

    out = {}
    for name, m in forms(calibrated, nominal, fitted, region=region, payload=payload).items():
        if register:
            m = m.replace(base=registration(m.replace(base=np.eye(4)), held))
        out[name] = validate(m, held)
    return out


BASELINE = (
    "the nominal joints with the base, the tool and the targets' offsets fitted to the calibration data: what a "
    "user gets without calibrating the joints"
)


def baseline(nominal: Any, data: Any, noise: Any, register: bool) -> Any:
    """The fair baseline (:func:`casadical.analysis.baseline.fair_baseline`)."""
    from casadical.analysis.baseline import fair_baseline

    return fair_baseline(nominal, data, noise, register)


def _joint_changes(nominal: Any, res: Any, args: argparse.Namespace) -> dict[str, Any] | None:
    """The calibration as per-joint changes in the nominal file's own convention (DH or
    URDF), with standard deviations; None for a twist model or a result with no fit."""
    from casadical.io.changes import in_file_terms, joint_changes

    if res.covariance.size == 0:
        return None

    def compute(form: str) -> tuple[str, list]:
        return joint_changes(nominal, res.robot, form, res.covariance, args.nominal, args.base_link, args.tip_link)

    return in_file_terms(args.nominal, "joints", compute)


def _joint_changes_line(changes: dict[str, Any] | None) -> str:
    """The largest per-joint change in the nominal file's convention, length and angle."""
    if not changes or not changes["joints"]:
        return ""
    from casadical.io.changes import FORMS

    title = FORMS[changes["form"]]
    parts = []
    for unit in ("mm", "rad"):
        rows = [c for c in changes["joints"] if c["unit"] == unit and c["change"] != 0]
        if rows:
            c = max(rows, key=lambda c: abs(c["change"]))
            std = "" if c["std"] is None else f" (std {c['std']:.2g})"
            parts.append(f"{c['joint']} {c['parameter']} {c['change']:+.4g} {unit}{std}")
    return f"  per-joint changes ({title}), largest: {'; '.join(parts)}; all in the report and --json"


def _without_downweighted(res: Any) -> str:
    """The position RMS also without the rows the robust loss down-weighted (the figure
    before it counts a blunder at its full size)."""
    n = len(res.downweighted)
    if not n:
        return ""
    rows = "row" if n == 1 else "rows"
    return f" (all rows; {res.rms_position_kept_mm:.4g} mm without the {n} down-weighted {rows})"


def _calibrate_lines(
    res: Any, args: argparse.Namespace, written: bool, validation: dict | None, changes: dict | None = None
) -> list[str]:
    ms = res.time_s * 1e3
    solved = "" if res.status == "not_solved" else f" after {res.iterations} iterations in {ms:.1f} ms"
    lines = [
        f"{res.method}: verdict {res.verdict}{solved}",
        f"  {res.message}",
        f"  cost {res.cost_initial:.6g} -> {res.cost_final:.6g}; "
        f"position rms {res.rms_position_mm:.4g} {res.residual_unit}"
        + _without_downweighted(res)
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
    if res.precision is not None:
        lines.append(f"  precision: {res.precision.line()}")
    if res.cross_validation is not None:
        lines.append(f"  accuracy: {res.cross_validation.line()}")
    for e in res.effects:
        lines.append(f"  residual follows {e.line()}")
    if res.prediction_test is not None:
        lines.append(f"  prediction test: {res.prediction_test.line()}")
    if validation is not None:
        for name, v in validation.items():
            lines.append(f"  validation, {name}: " + v.lines()[0])
            lines += ["    " + x.strip() for x in v.lines()[1:]]
    # the changes of a model that is written: a refused one's are in --json, beside its verdict
    if written and (line := _joint_changes_line(changes)):
        lines.append(line)
    if args.report:
        lines.append(f"  report in {args.report}/report.md")
    lines.append(
        f"  wrote {args.output}"
        if written
        else f"  {args.output} not written (verdict {res.verdict}; --save-anyway writes it all the same)"
    )
    return lines
