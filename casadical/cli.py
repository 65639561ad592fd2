"""The ``casadical`` command line: a thin layer over the library.

Every command exits non-zero with a one-line message on bad input, and with ``--json``
the JSON object is the only thing on stdout (warnings go to stderr).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

import numpy as np

from casadical.errors import CalibrationError


def _emit(obj: dict[str, Any], as_json: bool, text: Callable[[dict[str, Any]], str]) -> None:
    if as_json:
        print(json.dumps(obj, indent=2, default=float))
    else:
        print(text(obj))


MAX_POSES = 2_000_000
"""Most poses a command accepts: about 4 KB each in a calibration, 8 GB in all."""


class _Parser(argparse.ArgumentParser):
    """Bad arguments end in one line on stderr and status 2, like every other bad input."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _whole(least: int, most: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if not least <= v <= most:
            raise argparse.ArgumentTypeError(f"expected a whole number from {least} to {most}, got {v}")
        return v

    return parse


def _sigma(zero_ok: bool) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or v < 0 or (v == 0 and not zero_ok) or v > 1e3:
            low = ">= 0" if zero_ok else "> 0"
            raise argparse.ArgumentTypeError(f"expected a standard deviation {low} and at most 1000, got {text}")
        return v

    return parse


_POSES = _whole(1, MAX_POSES)
_SEED = _whole(0, 2**63 - 1)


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
    }


def cmd_show(args: argparse.Namespace) -> None:
    from casadical.io.models import load_robot

    robot = load_robot(args.robot)
    rep = model_report(robot)

    def text(r: dict[str, Any]) -> str:
        out = [f"{args.robot}: {r['name'] or '(unnamed)'}, {len(r['joints'])} joints"]
        out.append(f"{'#':>2} {'type':<9} {'twist (v mm, omega)':<72} range")
        for j in r["joints"]:
            tw = " ".join(f"{x:10.4f}" for x in j["twist"])
            out.append(f"{j['index']:>2} {j['type']:<9} {tw}  [{j['range'][0]:.4g}, {j['range'][1]:.4g}]")
        out.append("tool at home:")
        out += ["   " + " ".join(f"{x:11.4f}" for x in row) for row in r["tool"][:3]]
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


# ------------------------------------------------------------------------ simulate


def cmd_simulate(args: argparse.Namespace) -> None:
    from casadical.io import load_robot, save_measurements
    from casadical.measurements import NoiseModel, sample_configurations, simulate

    robot = load_robot(args.robot)
    rng = _rng(args.seed)
    motor = sample_configurations(robot, args.poses, rng)
    data = simulate(robot, motor, NoiseModel(args.noise_position, args.noise_orientation), rng)
    if args.position_only:
        data = type(data)(data.motor, data.position, data.rotation, np.zeros(data.n_poses, bool))
    save_measurements(data, args.output)
    print(f"wrote {args.poses} poses to {args.output}", file=sys.stderr)


# -------------------------------------------------------------------------- verify


def cmd_verify(args: argparse.Namespace) -> None:
    from casadical.io import load_robot
    from casadical.measurements import sample_configurations
    from casadical.metrics import pose_errors

    actual, model = load_robot(args.actual), load_robot(args.model)
    if actual.n != model.n:
        raise CalibrationError(f"{args.model}: {model.n} joints, {args.actual} has {actual.n}")
    motor = sample_configurations(actual, args.poses, _rng(args.seed))
    e = pose_errors(actual, model, motor)
    rep = {"poses": args.poses, "max_mm": float(e.max()), "mean_mm": float(e.mean())}
    _emit(rep, args.json, lambda r: f"{r['poses']} poses: max error {r['max_mm']:.6g} mm, mean {r['mean_mm']:.6g} mm")


# ----------------------------------------------------------------------- residuals


def cmd_residuals(args: argparse.Namespace) -> None:
    from casadical.io import load_measurements, load_robot
    from casadical.metrics import residual_stats

    model = load_robot(args.model)
    data = load_measurements(args.data, model.n)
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

        noise = NoiseModel(args.noise_position, args.noise_orientation)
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
        lambda r: (
            f"{r['poses']} poses: position rms {r['rms_position_mm']:.6g} mm, max {r['max_position_mm']:.6g} mm; "
            f"orientation rms {r['rms_orientation_rad']:.6g} rad, max {r['max_orientation_rad']:.6g} rad"
        ),
    )


# ------------------------------------------------------------------------ identify


def cmd_identify(args: argparse.Namespace) -> None:
    from casadical import identifiability as idf
    from casadical.io import load_measurements, load_robot
    from casadical.jacobian import weighted
    from casadical.measurements import NoiseModel, sample_configurations

    robot = load_robot(args.robot)
    if args.data:
        data = load_measurements(args.data, robot.n)
        motor, has_o = data.motor, data.has_orientation
        source = f"{data.n_poses} poses of {args.data}"
    elif args.strategy == "eq16":
        motor = idf.eq16_configurations(robot)
        has_o, source = None, f"eq. 16 strategy ({motor.shape[0]} poses)"
    else:
        motor = sample_configurations(robot, args.samples, _rng(args.seed))
        has_o, source = None, f"{args.samples} random poses (seed {args.seed})"
    if args.couplings_requested and not robot.couplings:
        raise CalibrationError(f"--pitch: {args.robot} has no transmission coupling (ball-screw pitch) to calibrate")
    noise = NoiseModel(args.noise_position, args.noise_orientation)
    poses = robot.forward_kinematics(motor)
    if args.constrained:
        if not robot.relations:
            raise CalibrationError(f"--constrained: {args.robot} declares no relations")
        cj = idf.constrained_jacobian(robot, motor, ratios=args.ratios, couplings=args.couplings_requested)
        A = cj.A
        params = [idf.Parameter(f"direction{k + 1}", "adjoint") for k in range(A.shape[1])]
        expected = cj.dimension
    else:
        A, params = idf.calibration_jacobian(
            robot, motor, offsets=args.offsets, ratios=args.ratios, couplings=args.couplings_requested
        )
        expected = idf.expected_rank(robot, ratios=args.ratios, couplings=args.couplings_requested)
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


# ----------------------------------------------------------------------- calibrate


EXIT_STATUS = {"ok": 0, "unidentifiable": 3, "poor-fit": 4, "relations-rejected": 5, "not-converged": 6}
"""Exit status of ``casadical calibrate`` per verdict (2 is bad input, 130 an interrupt)."""


def cmd_calibrate(args: argparse.Namespace) -> int:
    from casadical.calibration import Options, calibrate
    from casadical.io import load_measurements, load_robot, save_robot
    from casadical.io.files import check_writable
    from casadical.measurements import NoiseModel

    nominal = load_robot(args.nominal)
    data = load_measurements(args.data, nominal.n)
    relations = () if args.relations == "none" else None
    if args.relations == "none" and args.method != "explicit":
        raise CalibrationError(
            "--relations none: only the explicit method takes it (the free method keeps no relation)"
        )
    check_writable(args.output)  # before the solve, not after it
    options = None
    if args.max_iterations is not None:
        from casadical.methods.explicit import ExplicitOptions
        from casadical.methods.projection import ProjectionOptions

        kinds = {"explicit": ExplicitOptions, "projection": ProjectionOptions}
        options = kinds.get(args.method, Options)(max_iterations=args.max_iterations)
    res = calibrate(
        nominal,
        data,
        args.method,
        noise=NoiseModel(args.noise_position, args.noise_orientation),
        ratios=args.ratios,
        pitch=args.pitch,
        offsets=args.offsets,
        relations=relations,
        options=options,
    )
    written = res.ok or args.save_anyway
    if written:
        header = f"Calibrated by casadical ({res.method}) from {args.nominal} and {args.data}.\nverdict {res.message}"
        save_robot(res.robot, args.output, header)
    out = res.summary()
    out["output"] = args.output if written else None
    if not args.json:
        ms = res.time_s * 1e3
        solved = "" if res.status == "not_solved" else f" after {res.iterations} iterations in {ms:.1f} ms"
        lines = [
            f"{res.method}: verdict {res.verdict}{solved}",
            f"  {res.message}",
            f"  cost {res.cost_initial:.6g} -> {res.cost_final:.6g}; position rms {res.rms_position_mm:.4g} mm, "
            f"orientation rms {res.rms_orientation_rad:.4g} rad; sigma ratio {res.sigma_ratio:.3g}",
        ]
        if res.relations:
            lines.append(f"  relations kept to {res.relation_angle_rad:.2g} rad and {res.relation_distance_mm:.2g} mm")
        if res.relations_test is not None:
            t = res.relations_test
            lines.append(
                f"  relation test: statistic {t.statistic:.4g} on {t.dof} dof, p = {t.p_value:.3g}; "
                f"rejected: {', '.join(t.rejected) or 'none'}"
            )
        if res.unobserved:
            lines.append(f"  unobserved (held): {', '.join(res.unobserved)}")
        if res.outliers:
            lines.append(f"  suspected outliers (0-based rows): {', '.join(map(str, res.outliers))}")
        lines.append(
            f"  wrote {args.output}"
            if written
            else f"  {args.output} not written (verdict {res.verdict}; --save-anyway writes it all the same)"
        )
        print("\n".join(lines))
    else:
        _emit(out, True, str)
    return EXIT_STATUS[res.verdict]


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
            config, output, workers=args.workers, scheduler=args.scheduler, resume=args.resume, progress=progress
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
    print(
        f"{config.trials - before} trials run in {wall:.1f} s{note}; wrote {output}/rows.csv, summary.json, "
        "figure.png, report.md",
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


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = _Parser(prog="casadical", description="Kinematic calibration of serial robots (POE).", formatter_class=fmt)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser(
        "show", formatter_class=fmt, help="joints, tool, ranges, relations and how well the geometry keeps them"
    )
    s.add_argument("robot")
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_show)

    s = sub.add_parser("simulate", formatter_class=fmt, help="simulate a measurement file from a model")
    s.add_argument("robot")
    s.add_argument("--poses", type=_POSES, default=100, help="number of poses")
    s.add_argument(
        "--noise-position",
        type=_sigma(True),
        default=0.02,
        metavar="MM",
        help="position noise (standard deviation per axis)",
    )
    s.add_argument(
        "--noise-orientation",
        type=_sigma(True),
        default=0.0002,
        metavar="RAD",
        help="orientation noise (standard deviation per axis)",
    )
    s.add_argument("--seed", type=_SEED, default=0, help="random seed (a whole number >= 0)")
    s.add_argument("--position-only", action="store_true", help="leave the quaternion cells empty")
    s.add_argument("--output", required=True)
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser(
        "verify", formatter_class=fmt, help="the paper's error metric between two models over random poses"
    )
    s.add_argument("actual")
    s.add_argument("model")
    s.add_argument("--poses", type=_POSES, default=500, help="number of poses")
    s.add_argument("--seed", type=_SEED, default=0, help="random seed (a whole number >= 0)")
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_verify)

    s = sub.add_parser("residuals", formatter_class=fmt, help="how far a model is from measured poses")
    s.add_argument("model")
    s.add_argument("data")
    s.add_argument(
        "--per-pose",
        action="store_true",
        help="each pose's residuals and its normalised residual (RMS in units of the stated noise)",
    )
    s.add_argument(
        "--noise-position",
        type=_sigma(False),
        default=0.02,
        metavar="MM",
        help="position noise (standard deviation per axis)",
    )
    s.add_argument(
        "--noise-orientation",
        type=_sigma(False),
        default=0.0002,
        metavar="RAD",
        help="orientation noise (standard deviation per axis)",
    )
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_residuals)

    s = sub.add_parser("identify", formatter_class=fmt, help="which parameters a set of poses can identify")
    s.add_argument("robot")
    s.add_argument("--constrained", action="store_true", help="restrict to models that keep the declared relations")
    s.add_argument("--ratios", action="store_true", help="calibrate the reduction ratios")
    s.add_argument(
        "--pitch",
        dest="couplings_requested",
        action="store_true",
        help="calibrate the transmission's coupling terms (a decomposed screw's pitch, eq. 46)",
    )
    s.add_argument("--offsets", action="store_true", help="add joint-offset columns (eq. 2c)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--samples", type=_POSES, default=100, metavar="N", help="random poses in the joint ranges")
    g.add_argument("--strategy", choices=["eq16"], help="the sample strategy of eq. 16")
    g.add_argument("--data", metavar="FILE.csv", help="the configurations of a measurement file")
    s.add_argument("--seed", type=_SEED, default=0, help="random seed (a whole number >= 0)")
    s.add_argument(
        "--noise-position",
        type=_sigma(False),
        default=0.02,
        metavar="MM",
        help="position noise (standard deviation per axis)",
    )
    s.add_argument(
        "--noise-orientation",
        type=_sigma(False),
        default=0.0002,
        metavar="RAD",
        help="orientation noise (standard deviation per axis)",
    )
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_identify)

    s = sub.add_parser("calibrate", formatter_class=fmt, help="calibrate a model against measurements")
    s.add_argument("nominal")
    s.add_argument("data")
    s.add_argument(
        "--method", choices=["free", "constrained", "projection", "explicit"], default="free", help="calibration method"
    )
    s.add_argument("--ratios", action="store_true", help="also calibrate the reduction ratios")
    s.add_argument("--pitch", action="store_true", help="also calibrate the transmission's coupling (screw pitch)")
    s.add_argument("--offsets", action="store_true", help="joint offsets where identifiable (free method)")
    s.add_argument(
        "--relations",
        choices=["declared", "none"],
        default="declared",
        help="explicit method: keep the declared relations, or only the per-joint constraints",
    )
    s.add_argument(
        "--noise-position",
        type=_sigma(False),
        default=0.02,
        metavar="MM",
        help="position noise (standard deviation per axis)",
    )
    s.add_argument(
        "--noise-orientation",
        type=_sigma(False),
        default=0.0002,
        metavar="RAD",
        help="orientation noise (standard deviation per axis)",
    )
    s.add_argument("--output", required=True, metavar="CALIBRATED.toml")
    s.add_argument("--max-iterations", type=_whole(1, 100_000), metavar="N", help="the method's iteration limit")
    s.add_argument(
        "--save-anyway",
        action="store_true",
        help="write --output whatever the verdict (by default only for verdict ok)",
    )
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("study", formatter_class=fmt, help="Monte Carlo comparison of methods (paper Fig. 4 and Fig. 6)")
    s.add_argument("study", help="a study description (TOML) or a folder holding study.toml")
    s.add_argument("--trials", type=_whole(1, 10**7), help="number of trials (default: the study's)")
    s.add_argument("--workers", type=_whole(1, 1024), help="local worker processes (default: all cores)")
    s.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask distributed scheduler")
    s.add_argument("--output", metavar="DIR", help="output folder (default: study-out/NAME)")
    s.add_argument("--resume", action="store_true", help="finish an interrupted study in --output")
    s.add_argument("--no-prediction", action="store_true", help="skip the Cramer-Rao prediction")
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_study)

    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``casadical`` console script."""
    args = build_parser().parse_args(argv)
    log = logging.getLogger("casadical")  # progress of long steps (compiling), to stderr
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("casadical: %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = lambda m, c, f, lineno, file=None, line=None: print(f"warning: {m}", file=sys.stderr)
        try:
            status = args.func(args)
        except CalibrationError as e:
            print(f"casadical {args.command}: error: {e}", file=sys.stderr)
            return 2
        except BrokenPipeError:  # output piped into head and the like
            return 0
        except KeyboardInterrupt:
            print(f"casadical {args.command}: interrupted", file=sys.stderr)
            return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
