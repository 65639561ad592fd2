"""Every command's arguments, declared without the numerics: ``casadical --help`` and a bad
argument cost no import of numpy, CasADi or scipy, and a command imports only its own
module (``func`` names it as ``module.function``, resolved by :func:`command_function`)."""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable
from typing import Any

from casadical.cli.choices import ACCURACY_SIGMAS, CRITERIA, LOSSES, METHODS
from casadical.cli.common import (
    FORMATTER,
    POSES,
    SEED,
    fraction,
    instruments_argument,
    json_argument,
    noise_arguments,
    positive,
    reading_arguments,
    unknowns_arguments,
    whole,
)


def command_function(args: argparse.Namespace) -> Callable[[argparse.Namespace], Any]:
    """The function a parsed command runs, imported now."""
    module, name = args.func.rsplit(".", 1)
    return getattr(importlib.import_module(f"casadical.cli.{module}"), name)


def add_parsers(sub: Any) -> None:
    """Every command's parser, in the order of ``casadical --help``."""
    _models(sub)
    _analysis(sub)
    _calibrate(sub)
    _compensate(sub)
    _design(sub)
    _study(sub)


def _models(sub: Any) -> None:
    """The model commands' parsers."""
    s = sub.add_parser(
        "show", formatter_class=FORMATTER, help="joints, tool, ranges, relations and how well the geometry keeps them"
    )
    s.add_argument("robot")
    json_argument(s)
    s.set_defaults(func="models.cmd_show")

    s = sub.add_parser(
        "relations", formatter_class=FORMATTER, help="the relations a model's geometry keeps, as an independent set"
    )
    s.add_argument("robot")
    s.add_argument("--tolerance-angle", type=float, default=1e-6, metavar="RAD", help="angle tolerance")
    s.add_argument("--tolerance-distance", type=float, default=1e-4, metavar="MM", help="distance tolerance")
    s.add_argument("--write", metavar="OUT.toml", help="a copy of the model with these relations")
    json_argument(s)
    s.set_defaults(func="models.cmd_relations")

    s = sub.add_parser("simulate", formatter_class=FORMATTER, help="simulate a measurement file from a model")
    s.add_argument("robot")
    s.add_argument("--poses", type=POSES, default=None, help="number of poses (100)")
    noise_arguments(s, zero_ok=True)
    s.add_argument("--seed", type=SEED, default=0, help="random seed (a whole number >= 0)")
    s.add_argument("--position-only", action="store_true", help="leave the quaternion cells empty")
    s.add_argument(
        "--targets", metavar="A,B,...", help="measure these targets of the model at every pose (a target column)"
    )
    s.add_argument(
        "--joint-unit", choices=["rad", "deg"], default="rad", help="unit of the rotational joints' readings written"
    )
    s.add_argument(
        "--configurations",
        metavar="POSES.csv",
        help="measure these configurations (q1..qn) instead, in the unit the file declares ('# joint unit: deg', as "
        "casadical design writes), rad where it declares none",
    )
    s.add_argument(
        "--payload",
        metavar="KG[,KG...]",
        help="measure every configuration with each of these payloads (a payload column; a compliant model deflects)",
    )
    s.add_argument("--output", required=True)
    s.set_defaults(func="models.cmd_simulate")

    s = sub.add_parser(
        "verify", formatter_class=FORMATTER, help="the paper's error metric between two models over random poses"
    )
    s.add_argument("actual")
    s.add_argument("model")
    s.add_argument("--poses", type=POSES, default=500, help="number of poses")
    s.add_argument("--seed", type=SEED, default=0, help="random seed (a whole number >= 0)")
    json_argument(s)
    s.set_defaults(func="models.cmd_verify")

    s = sub.add_parser(
        "convert",
        formatter_class=FORMATTER,
        help="a model in another form: twist, DH, modified DH (TOML or JSON), URDF",
    )
    s.add_argument("model", help="a model file (TOML, JSON or URDF)")
    s.add_argument("output", help="OUT.toml, OUT.json or OUT.urdf")
    s.add_argument("--form", choices=["twist", "dh", "mdh"], default="twist", help="the form of a TOML or JSON output")
    s.add_argument("--template", metavar="T.urdf", help="the URDF to write a .urdf output into")
    s.set_defaults(func="models.cmd_convert")


def _analysis(sub: Any) -> None:
    """The analysis commands' parsers."""
    s = sub.add_parser("identify", formatter_class=FORMATTER, help="which parameters a set of poses can identify")
    s.add_argument("robot")
    s.add_argument("--constrained", action="store_true", help="restrict to models that keep the declared relations")
    unknowns_arguments(s)
    g = s.add_mutually_exclusive_group()
    g.add_argument("--samples", type=POSES, default=100, metavar="N", help="random poses in the joint ranges")
    g.add_argument("--strategy", choices=["eq16"], help="the sample strategy of eq. 16")
    g.add_argument("--data", metavar="FILE.csv", help="the configurations of a measurement file")
    s.add_argument("--seed", type=SEED, default=0, help="random seed (a whole number >= 0)")
    s.add_argument(
        "--targets",
        metavar="A,B,...",
        help="the model's targets measured at every pose (positions only for points): rank with their offsets",
    )
    reading_arguments(s)
    noise_arguments(s)
    instruments_argument(s)
    json_argument(s)
    s.set_defaults(func="analysis.cmd_identify")

    s = sub.add_parser(
        "repeatability",
        formatter_class=FORMATTER,
        help="ISO 9283 pose repeatability of repeated configurations, and the noise it implies",
    )
    s.add_argument("data", help="a measurement file with repeated configurations")
    s.add_argument("--model", help="the robot (for its joints' kinds and count; default: every joint rotational)")
    reading_arguments(s)
    json_argument(s)
    s.set_defaults(func="analysis.cmd_repeatability")

    s = sub.add_parser("residuals", formatter_class=FORMATTER, help="how far a model is from measured poses")
    s.add_argument("model")
    s.add_argument("data")
    s.add_argument(
        "--per-pose",
        action="store_true",
        help="each pose's residuals and its normalised residual (RMS in units of the stated noise)",
    )
    noise_arguments(s, per_axis=True)
    reading_arguments(s)
    json_argument(s)
    s.set_defaults(func="analysis.cmd_residuals")

    s = sub.add_parser(
        "validate",
        formatter_class=FORMATTER,
        help="position, orientation and distance errors of a model on measurements",
    )
    s.add_argument("model")
    s.add_argument("data")
    s.add_argument(
        "--register", action="store_true", help="register the measurement frame first (instead of the model's [base])"
    )
    reading_arguments(s)
    json_argument(s)
    s.set_defaults(func="analysis.cmd_validate")


def _calibrate(sub: Any) -> None:
    """The ``calibrate`` parser."""
    s = sub.add_parser("calibrate", formatter_class=FORMATTER, help="calibrate a model against measurements")
    s.add_argument("nominal")
    s.add_argument("data")
    s.add_argument("--method", choices=list(METHODS), default="free", help="calibration method")
    unknowns_arguments(s)
    s.add_argument(
        "--relations",
        choices=["declared", "none"],
        default="declared",
        help="explicit method: keep the declared relations, or only the per-joint constraints",
    )
    s.add_argument(
        "--drop-relation",
        action="append",
        default=[],
        metavar="LABEL",
        help="a declared relation not to keep, as the model and the messages name it ('parallel(2, 3)'); "
        "repeat for several",
    )
    noise_arguments(s, per_axis=True)
    s.add_argument("--output", required=True, metavar="CALIBRATED.toml")
    s.add_argument("--max-iterations", type=whole(1, 100_000), metavar="N", help="the method's iteration limit")
    s.add_argument(
        "--save-anyway",
        action="store_true",
        help="write --output whatever the verdict (by default only for verdicts ok and model-limited)",
    )
    s.add_argument(
        "--no-register",
        action="store_true",
        help="take the measurements in the model's [base] frame instead of registering the frame first",
    )
    s.add_argument("--validate", metavar="FILE.csv", help="validation statistics on these held-out measurements")
    s.add_argument(
        "--validate-register",
        action="store_true",
        help="--validate's file is another session (the instrument moved): register its frame on its own",
    )
    s.add_argument(
        "--noise-repeatability",
        action="store_true",
        help="take the position noise (and orientation noise, where measured) from the data's repeated "
        "configurations (casadical repeatability), not from --noise-position",
    )
    s.add_argument(
        "--holdout", type=fraction, metavar="FRACTION", help="hold out this fraction of the poses for validation"
    )
    s.add_argument("--seed", type=SEED, default=0, help="random seed of --holdout")
    s.add_argument(
        "--loss",
        choices=list(LOSSES),
        default="linear",
        help="robust loss (scipy.optimize.least_squares' names), by iteratively reweighted least squares",
    )
    s.add_argument("--loss-scale", type=positive, default=None, metavar="C", help="the loss' scale, in noise units (3)")
    s.add_argument(
        "--accuracy",
        type=positive,
        metavar="MM",
        help="the largest error over the joint ranges the model may be predicted to have (95th percentile) and be ok "
        f"(default: {ACCURACY_SIGMAS:g} times --noise-position)",
    )
    s.add_argument("--report", metavar="DIR", help="write report.md and its figures into this folder")
    s.add_argument("--form", choices=["twist", "dh", "mdh"], default="twist", help="the form of a TOML or JSON output")
    s.add_argument(
        "--template", metavar="T.urdf", help="a .urdf output: the URDF to write into (default: a URDF nominal)"
    )
    reading_arguments(s)
    instruments_argument(s)
    json_argument(s)
    s.set_defaults(func="calibrate.cmd_calibrate")


def _compensate(sub: Any) -> None:
    """The parsers of the controller commands."""
    s = sub.add_parser(
        "compensate",
        formatter_class=FORMATTER,
        help="a program's readings corrected so that the calibrated model reaches its poses",
    )
    s.add_argument(
        "model",
        help="the calibrated model (its [base], the instrument's registration, is left out: programs are in the "
        "robot's base frame)",
    )
    s.add_argument(
        "program",
        help="a CSV of desired poses (a measurement file: q1..qn, the readings to start from, then x,y,z and the "
        "orientation where given), or of readings q1..qn alone with --nominal",
    )
    s.add_argument(
        "--nominal",
        help="the controller's nominal model: a program of readings means its poses",
    )
    s.add_argument("--position-only", action="store_true", help="reach the positions, the orientation free")
    s.add_argument("--output", required=True, metavar="CORRECTED.csv")
    reading_arguments(s)
    json_argument(s)
    s.set_defaults(func="compensate.cmd_compensate")

    s = sub.add_parser(
        "offsets",
        formatter_class=FORMATTER,
        help="joint offsets (with tool and base) that best stand for a calibration, for a controller that takes "
        "only offsets",
    )
    s.add_argument("nominal", help="the controller's nominal model")
    s.add_argument(
        "source", help="a calibrated model (offsets fitted to it over the joint ranges), or measurements (CSV)"
    )
    s.add_argument("--output", required=True, metavar="OFFSETS.toml|.yaml|.json")
    s.add_argument("--no-register", action="store_true", help="measurements: take them in the nominal's [base] frame")
    s.add_argument(
        "--configurations",
        metavar="F.csv",
        help="a calibrated model: fit the offsets at these readings (the region the data cover; q1..qn columns, "
        "a measurement file will do) instead of over the joint ranges",
    )
    s.add_argument("--save-anyway", action="store_true", help="write offsets that are worse than none")
    reading_arguments(s)
    json_argument(s)
    s.set_defaults(func="compensate.cmd_offsets")

    s = sub.add_parser(
        "forms",
        formatter_class=FORMATTER,
        help="held-out error of each way a calibration reaches the robot: nominal, offsets, geometry, compliance",
    )
    s.add_argument("nominal")
    s.add_argument("calibrated")
    s.add_argument("data", help="held-out measurements, in the calibrated model's [base] frame (or see --register)")
    s.add_argument(
        "--register",
        action="store_true",
        help="the held-out file is another session's (the instrument moved): register its frame to the calibrated "
        "model first",
    )
    reading_arguments(s)
    json_argument(s)
    s.set_defaults(func="compensate.cmd_forms")


def _design(sub: Any) -> None:
    """The ``design`` parser."""
    s = sub.add_parser(
        "design", formatter_class=FORMATTER, help="choose the poses to measure (optimal experiment design)"
    )
    s.add_argument("robot")
    s.add_argument("--poses", type=whole(1, 100_000), required=True, metavar="K", help="poses to choose")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--candidates", type=whole(1, 1_000_000), default=2000, metavar="N", help="random candidates")
    g.add_argument("--candidate-file", metavar="F.csv", help="candidates of your own (q1..qn columns)")
    s.add_argument("--criterion", choices=list(CRITERIA), default="d", help="optimality criterion")
    s.add_argument("--constrained", action="store_true", help="the model set that keeps the declared relations")
    unknowns_arguments(s, ("ratios", "couplings", "screw_pitch"))
    s.add_argument("--position-only", action="store_true", help="a tracker's data: positions only")
    s.add_argument("--targets", metavar="A,B,...", help="each pose measured at these targets of the model")
    s.add_argument(
        "--margin", type=float, default=0.0, metavar="F", help="fraction of each joint range kept clear at both ends"
    )
    s.add_argument(
        "--ranges",
        metavar="LO:HI,...",
        help="the joint sub-ranges where the arm may be measured, one LO:HI per joint in --joint-unit (a joint "
        "given as '-' keeps its range; write --ranges=... where the first is negative): random candidates are "
        "drawn there",
    )
    s.add_argument(
        "--floor",
        type=float,
        metavar="Z_MM",
        help="random candidates keep every joint and the tool above the plane z = Z_MM of the robot's base frame "
        "(a floor or a table)",
    )
    s.add_argument("--seed", type=SEED, default=0, help="random seed (a whole number >= 0)")
    s.add_argument("--curve", metavar="FIG.png", help="predicted error against the number of poses: figure and table")
    s.add_argument(
        "--instruments",
        metavar="FILE.toml",
        help="design a camera's images (a camera entry; the candidates kept are those whose image shows the board, "
        "--board-pose) or contacts with planes, spheres, points, distance sensors and lengths (the candidates moved "
        "to touch each where it is, --geometry; a distance sensor's wire reaches every candidate; a length's picks "
        "are pairs, written in turn, a bar's two ends its length apart): its instruments file",
    )
    s.add_argument(
        "--geometry",
        metavar="NAME=V,...",
        action="append",
        default=[],
        help="with --instruments: an unknown contact instrument's rough geometry in the robot's base frame, as a "
        "known one states it (a plane's normal and offset nx,ny,nz,d; a sphere's centre cx,cy,cz; a point or a "
        "distance sensor's pivot cx,cy,cz; mm), once per instrument",
    )
    s.add_argument(
        "--board-pose",
        metavar="X,Y,Z,RX,RY,RZ",
        help="with --instruments: the board's rough pose in the robot's base frame (a camera on the flange; the "
        "camera's for a fixed one), mm and a rotation vector in degrees",
    )
    noise_arguments(s)
    s.add_argument(
        "--joint-unit",
        choices=["rad", "deg"],
        default="rad",
        help="unit of the rotational joints' readings: --ranges, a candidate file and the poses written",
    )
    s.add_argument("--output", required=True, metavar="POSES.csv")
    json_argument(s)
    s.set_defaults(func="design.cmd_design")


def _study(sub: Any) -> None:
    """The ``study`` parser."""
    s = sub.add_parser(
        "study", formatter_class=FORMATTER, help="Monte Carlo comparison of methods (paper Fig. 4 and Fig. 6)"
    )
    s.add_argument("study", help="a study description (TOML) or a folder holding study.toml")
    s.add_argument("--trials", type=whole(1, 10**7), help="number of trials (default: the study's)")
    s.add_argument("--workers", type=whole(1, 1024), help="local worker processes (default: all cores)")
    s.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask distributed scheduler")
    s.add_argument(
        "--scheduler-timeout", type=positive, metavar="S", help="seconds the scheduler may take to answer (default 10)"
    )
    s.add_argument("--output", metavar="DIR", help="output folder (default: study-out/NAME)")
    s.add_argument("--resume", action="store_true", help="finish an interrupted study in --output")
    s.add_argument("--no-prediction", action="store_true", help="skip the Cramer-Rao prediction")
    json_argument(s)
    s.set_defaults(func="study.cmd_study", chain=False)
