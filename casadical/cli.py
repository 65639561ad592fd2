"""The ``casadical`` command line: a thin layer over the library.

Every command exits non-zero with a one-line message on bad input, and with ``--json``
the JSON object is the only thing on stdout (warnings go to stderr).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import NoReturn

from casadical.commands import (
    cmd_convert,
    cmd_identify,
    cmd_relations,
    cmd_show,
    cmd_simulate,
    cmd_study,
    cmd_verify,
)
from casadical.design_commands import cmd_design
from casadical.errors import CalibrationError
from casadical.workflow import cmd_calibrate, cmd_residuals, cmd_validate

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


def _noise_arguments(s: argparse.ArgumentParser, zero_ok: bool) -> None:
    for flag, default, unit, what in (
        ("--noise-position", 0.02, "MM", "position"),
        ("--noise-orientation", 0.0002, "RAD", "orientation"),
    ):
        s.add_argument(
            flag,
            type=_sigma(zero_ok),
            default=default,
            metavar=unit,
            help=f"{what} noise (standard deviation per axis)",
        )


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a fraction between 0 and 1, got {text}")
    return v


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return v


def _axes(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        values = tuple(float(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers SX,SY,SZ, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) and 0 < v <= 1e3 for v in values):
        raise argparse.ArgumentTypeError(f"expected three standard deviations > 0 and at most 1000, got {text!r}")
    return values  # type: ignore[return-value]


def _axes_argument(s: argparse.ArgumentParser) -> None:
    s.add_argument(
        "--noise-position-axes",
        type=_axes,
        metavar="SX,SY,SZ",
        help="per-axis position noise (mm) along the measurement frame's axes; replaces --noise-position",
    )


def _reading_arguments(s: argparse.ArgumentParser) -> None:
    """How a command reads a measurement file's numbers."""
    s.add_argument(
        "--joint-unit", choices=["rad", "deg"], default="rad", help="unit of the rotational joints' readings"
    )
    s.add_argument(
        "--euler",
        metavar="SEQ",
        help="convention of a,b,c orientation columns, as scipy's Rotation: zyx (extrinsic), ZYX (intrinsic), ...",
    )
    s.add_argument(
        "--orientation-unit", choices=["rad", "deg"], default="rad", help="unit of rx,ry,rz and a,b,c columns"
    )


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

    s = sub.add_parser(
        "relations", formatter_class=fmt, help="the relations a model's geometry keeps, as an independent set"
    )
    s.add_argument("robot")
    s.add_argument("--tolerance-angle", type=float, default=1e-6, metavar="RAD", help="angle tolerance")
    s.add_argument("--tolerance-distance", type=float, default=1e-4, metavar="MM", help="distance tolerance")
    s.add_argument("--write", metavar="OUT.toml", help="a copy of the model with these relations")
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_relations)

    s = sub.add_parser("simulate", formatter_class=fmt, help="simulate a measurement file from a model")
    s.add_argument("robot")
    s.add_argument("--poses", type=_POSES, default=100, help="number of poses")
    _noise_arguments(s, zero_ok=True)
    s.add_argument("--seed", type=_SEED, default=0, help="random seed (a whole number >= 0)")
    s.add_argument("--position-only", action="store_true", help="leave the quaternion cells empty")
    s.add_argument(
        "--targets", metavar="A,B,...", help="measure these targets of the model at every pose (a target column)"
    )
    s.add_argument(
        "--joint-unit", choices=["rad", "deg"], default="rad", help="unit of the rotational joints' readings written"
    )
    s.add_argument("--configurations", metavar="POSES.csv", help="measure these configurations (q1..qn) instead")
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
    _noise_arguments(s, zero_ok=False)
    _axes_argument(s)
    _reading_arguments(s)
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
    s.add_argument("--screw-pitch", action="store_true", help="calibrate the pitch of every screw joint")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--samples", type=_POSES, default=100, metavar="N", help="random poses in the joint ranges")
    g.add_argument("--strategy", choices=["eq16"], help="the sample strategy of eq. 16")
    g.add_argument("--data", metavar="FILE.csv", help="the configurations of a measurement file")
    s.add_argument("--seed", type=_SEED, default=0, help="random seed (a whole number >= 0)")
    s.add_argument(
        "--targets",
        metavar="A,B,...",
        help="the model's targets measured at every pose (positions only for points): rank with their offsets",
    )
    _reading_arguments(s)
    _noise_arguments(s, zero_ok=False)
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
    s.add_argument("--screw-pitch", action="store_true", help="also calibrate the pitch of every screw joint")
    s.add_argument(
        "--relations",
        choices=["declared", "none"],
        default="declared",
        help="explicit method: keep the declared relations, or only the per-joint constraints",
    )
    _noise_arguments(s, zero_ok=False)
    s.add_argument("--output", required=True, metavar="CALIBRATED.toml")
    s.add_argument("--max-iterations", type=_whole(1, 100_000), metavar="N", help="the method's iteration limit")
    s.add_argument(
        "--save-anyway",
        action="store_true",
        help="write --output whatever the verdict (by default only for verdict ok)",
    )
    s.add_argument(
        "--no-register",
        action="store_true",
        help="take the measurements in the model's [base] frame instead of registering the frame first",
    )
    s.add_argument("--validate", metavar="FILE.csv", help="validation statistics on these held-out measurements")
    s.add_argument(
        "--holdout", type=_fraction, metavar="FRACTION", help="hold out this fraction of the poses for validation"
    )
    s.add_argument("--seed", type=_SEED, default=0, help="random seed of --holdout")
    s.add_argument(
        "--loss",
        choices=["linear", "huber", "soft_l1", "cauchy", "arctan"],
        default="linear",
        help="robust loss (scipy.optimize.least_squares' names), by iteratively reweighted least squares",
    )
    s.add_argument("--loss-scale", type=_positive, default=3.0, metavar="C", help="the loss' scale, in noise units")
    s.add_argument("--report", metavar="DIR", help="write report.md and its figures into this folder")
    s.add_argument("--form", choices=["twist", "dh", "mdh"], default="twist", help="the form of a TOML or JSON output")
    s.add_argument(
        "--template", metavar="T.urdf", help="a .urdf output: the URDF to write into (default: a URDF nominal)"
    )
    _axes_argument(s)
    _reading_arguments(s)
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_calibrate)

    s = sub.add_parser(
        "validate", formatter_class=fmt, help="position, orientation and distance errors of a model on measurements"
    )
    s.add_argument("model")
    s.add_argument("data")
    s.add_argument(
        "--register", action="store_true", help="register the measurement frame first (instead of the model's [base])"
    )
    _reading_arguments(s)
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_validate)

    s = sub.add_parser("design", formatter_class=fmt, help="choose the poses to measure (optimal experiment design)")
    s.add_argument("robot")
    s.add_argument("--poses", type=_whole(1, 100_000), required=True, metavar="K", help="poses to choose")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--candidates", type=_whole(1, 1_000_000), default=2000, metavar="N", help="random candidates")
    g.add_argument("--candidate-file", metavar="F.csv", help="candidates of your own (q1..qn columns)")
    s.add_argument("--criterion", choices=["d", "a", "e", "o1", "metric"], default="d", help="optimality criterion")
    s.add_argument("--constrained", action="store_true", help="the model set that keeps the declared relations")
    s.add_argument("--ratios", action="store_true", help="calibrate the reduction ratios too")
    s.add_argument("--pitch", action="store_true", help="calibrate the transmission's coupling terms too")
    s.add_argument("--screw-pitch", action="store_true", help="calibrate the screw joints' pitch too")
    s.add_argument("--position-only", action="store_true", help="a tracker's data: positions only")
    s.add_argument("--targets", metavar="A,B,...", help="each pose measured at these targets of the model")
    s.add_argument(
        "--margin", type=float, default=0.0, metavar="F", help="fraction of each joint range kept clear at both ends"
    )
    s.add_argument("--seed", type=_SEED, default=0, help="random seed (a whole number >= 0)")
    s.add_argument("--curve", metavar="FIG.png", help="predicted error against the number of poses: figure and table")
    _noise_arguments(s, zero_ok=False)
    s.add_argument("--joint-unit", choices=["rad", "deg"], default="rad", help="unit of a candidate file's readings")
    s.add_argument("--output", required=True, metavar="POSES.csv")
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_design)

    s = sub.add_parser(
        "convert", formatter_class=fmt, help="a model in another form: twist, DH, modified DH (TOML or JSON), URDF"
    )
    s.add_argument("model", help="a model file (TOML, JSON or URDF)")
    s.add_argument("output", help="OUT.toml, OUT.json or OUT.urdf")
    s.add_argument("--form", choices=["twist", "dh", "mdh"], default="twist", help="the form of a TOML or JSON output")
    s.add_argument("--template", metavar="T.urdf", help="the URDF to write a .urdf output into")
    s.set_defaults(func=cmd_convert)

    s = sub.add_parser("study", formatter_class=fmt, help="Monte Carlo comparison of methods (paper Fig. 4 and Fig. 6)")
    s.add_argument("study", help="a study description (TOML) or a folder holding study.toml")
    s.add_argument("--trials", type=_whole(1, 10**7), help="number of trials (default: the study's)")
    s.add_argument("--workers", type=_whole(1, 1024), help="local worker processes (default: all cores)")
    s.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask distributed scheduler")
    s.add_argument(
        "--scheduler-timeout", type=_positive, metavar="S", help="seconds the scheduler may take to answer (default 10)"
    )
    s.add_argument("--output", metavar="DIR", help="output folder (default: study-out/NAME)")
    s.add_argument("--resume", action="store_true", help="finish an interrupted study in --output")
    s.add_argument("--no-prediction", action="store_true", help="skip the Cramer-Rao prediction")
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")
    s.set_defaults(func=cmd_study)

    for name, command in sub.choices.items():
        if name != "study":
            command.add_argument(
                "--base-link", metavar="LINK", help="URDF models: the chain's base link (default: the root)"
            )
            command.add_argument(
                "--tip-link", metavar="LINK", help="URDF models: the chain's tip link (default: the single leaf)"
            )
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
