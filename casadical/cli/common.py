"""What every command shares: the parser that ends bad arguments in one line, argument
types and groups (declared once), the measurement-file reader, the emitter of text or
JSON, and the exit statuses."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from casadical.cli.choices import MAX_POSES, POSITION_UNITS, UNKNOWN_FLAGS
from casadical.errors import CalibrationError

if TYPE_CHECKING:
    from casadical.unknowns import Unknowns

EXIT_STATUS = {
    "ok": 0,
    "unidentifiable": 3,
    "poor-fit": 4,
    "relations-rejected": 5,
    "not-converged": 6,
    "imprecise": 7,
    "model-limited": 8,
    "unvalidated": 11,
}
"""Exit status of ``casadical calibrate`` per verdict (2 is bad input, 9 a method's own
limit, 130 an interrupt)."""


class Parser(argparse.ArgumentParser):
    """Bad arguments end in one line on stderr and status 2, like every other bad input."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


class Formatter(argparse.HelpFormatter):
    """Help that states a default once: where one is set and the help text does not
    already say it (argparse's own formatter also printed ``(default: None)``)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        unstated = any(action.default is x for x in (None, False, argparse.SUPPRESS)) or "default" in text
        if unstated or not action.option_strings or isinstance(action, argparse._StoreConstAction):
            return text
        return text + " (default: %(default)s)"


FORMATTER = Formatter

POSITIONAL_HELP = {
    "robot": "a model: TOML, JSON, a DH table or URDF",
    "model": "a model: TOML, JSON, a DH table or URDF",
    "nominal": "the nominal model: TOML, JSON, a DH table or URDF",
    "actual": "the reference model: TOML, JSON, a DH table or URDF",
    "calibrated": "the calibrated model: TOML, JSON, a DH table or URDF",
    "data": "a measurement file (CSV; see the file formats)",
}
"""Help of the positional arguments that recur across commands, set where a command
gives none."""


def emit(obj: dict[str, Any], as_json: bool, text: str | Callable[[dict[str, Any]], str]) -> None:
    """Print ``obj`` as JSON (the only thing on stdout), or its text form."""
    if as_json:
        print(json.dumps(obj, indent=2, default=float))
    else:
        print(terminal_safe(text(obj) if callable(text) else text))


_CONTROL = {c: f"\\x{c:02x}" for c in range(32) if c not in (9, 10)} | {127: "\\x7f"}


def terminal_safe(text: str) -> str:
    """``text`` with control characters (a name's terminal escape sequences) shown as
    ``\\xNN`` instead of acted on by the terminal; tabs and newlines kept."""
    return text.translate(_CONTROL)


# ------------------------------------------------------------------ argument types


def whole(least: int, most: int) -> Callable[[str], int]:
    """A whole number from ``least`` to ``most``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if not least <= v <= most:
            raise argparse.ArgumentTypeError(f"expected a whole number from {least} to {most}, got {v}")
        return v

    return parse


POSES = whole(1, MAX_POSES)
SEED = whole(0, 2**63 - 1)


def sigma(zero_ok: bool) -> Callable[[str], float]:
    """A standard deviation above 0 (or 0 with ``zero_ok``) and at most 1000."""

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


def fraction(text: str) -> float:
    """A number strictly between 0 and 1."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a fraction between 0 and 1, got {text}")
    return v


def positive(text: str) -> float:
    """A finite number above 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return v


def axes(text: str) -> tuple[float, float, float]:
    """Three standard deviations ``SX,SY,SZ``."""
    parts = text.split(",")
    try:
        values = tuple(float(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers SX,SY,SZ, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) and 0 < v <= 1e3 for v in values):
        raise argparse.ArgumentTypeError(f"expected three standard deviations > 0 and at most 1000, got {text!r}")
    return values  # type: ignore[return-value]


# ----------------------------------------------------------------- argument groups


def json_argument(s: argparse.ArgumentParser) -> None:
    s.add_argument("--json", action="store_true", help="print only a JSON object on stdout")


def noise_arguments(s: argparse.ArgumentParser, zero_ok: bool = False, per_axis: bool = False) -> None:
    """``--noise-position``, ``--noise-orientation`` (and their per-axis forms)."""
    for flag, default, unit, what in (
        ("--noise-position", 0.02, "MM", "position"),
        ("--noise-orientation", 0.0002, "RAD", "orientation"),
    ):
        s.add_argument(
            flag,
            type=sigma(zero_ok),
            default=None,
            metavar=unit,
            help=f"{what} noise (standard deviation per axis; default {default:g})",
        )
    if per_axis:
        s.add_argument(
            "--noise-position-axes",
            type=axes,
            metavar="SX,SY,SZ",
            help="per-axis position noise (mm) along the measurement frame's axes; replaces --noise-position",
        )
        s.add_argument(
            "--noise-orientation-axes",
            type=axes,
            metavar="RX,RY,RZ",
            help="per-axis orientation noise (rad) about the measurement frame's axes; replaces --noise-orientation",
        )


NOISE_DEFAULTS = (0.02, 0.0002)
"""``--noise-position`` (mm) and ``--noise-orientation`` (rad) where neither they nor their
per-axis forms are given."""


def noise_from(args: argparse.Namespace) -> Any:
    """The :class:`~casadical.data.measurements.NoiseModel` of the noise arguments; a form
    that another given one replaces is refused (it would do nothing)."""
    from casadical.data.measurements import NoiseModel

    p_axes, o_axes = getattr(args, "noise_position_axes", None), getattr(args, "noise_orientation_axes", None)
    for scalar, per_axis, name in (
        (args.noise_position, p_axes, "position"),
        (args.noise_orientation, o_axes, "orientation"),
    ):
        if scalar is not None and per_axis is not None:
            raise CalibrationError(f"--noise-{name}: --noise-{name}-axes replaces it; give one of them")
    if getattr(args, "noise_repeatability", False) and (args.noise_position is not None or p_axes is not None):
        raise CalibrationError("--noise-position: --noise-repeatability takes the position noise from the repeats")
    return NoiseModel(
        NOISE_DEFAULTS[0] if args.noise_position is None else args.noise_position,
        NOISE_DEFAULTS[1] if args.noise_orientation is None else args.noise_orientation,
        p_axes,
        orientation_axes_rad=o_axes,
    )


def reading_arguments(s: argparse.ArgumentParser) -> None:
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
    s.add_argument(
        "--position-unit",
        choices=POSITION_UNITS,
        default="mm",
        help="unit of the x,y,z and distance columns, converted to mm as they are read (a file may declare its "
        "own: # position unit: m)",
    )


def instruments_argument(s: argparse.ArgumentParser) -> None:
    """The instruments a measurement file's contact rows name."""
    s.add_argument(
        "--instruments",
        metavar="INSTRUMENTS.toml",
        help="the planes, spheres and points the file's instrument column names (contact rows: a touch probe)",
    )


_UNKNOWN_HELP = {
    "ratios": "also calibrate the reduction ratios (the transmission's diagonal)",
    "couplings": "also calibrate the transmission's coupling terms (a decomposed screw's pitch, eq. 46)",
    "screw_pitch": "also calibrate the pitch of every screw joint",
    "offsets": "also calibrate joint offsets where the data identify them (free method)",
    "compliance": "also calibrate joint compliance under gravity: the model's [compliance] terms, or the default "
    "lumped model (every joint whose gravity torque varies: the next axis points and the tool); the fit is tested "
    "against the fit without it",
}


def unknowns_arguments(s: argparse.ArgumentParser, flags: tuple[str, ...] = UNKNOWN_FLAGS) -> None:
    """One ``--FLAG`` per optional unknown (:data:`casadical.unknowns.Unknowns.FLAGS`)."""
    for flag in flags:
        s.add_argument(f"--{flag.replace('_', '-')}", dest=flag, action="store_true", help=_UNKNOWN_HELP[flag])


def unknowns_from(args: argparse.Namespace) -> Unknowns:
    """The :class:`~casadical.unknowns.Unknowns` the flags ask for."""
    from casadical.unknowns import Unknowns

    return Unknowns(**{f: bool(getattr(args, f, False)) for f in Unknowns.FLAGS})


def targets_from(text: str | None, robot: Any, option: str = "--targets") -> tuple[str, ...]:
    """The target names of a ``--targets A,B`` option, checked against the model."""
    names = tuple(x.strip() for x in text.split(",")) if text else ()
    if names:
        try:
            robot.target_index(names)
        except CalibrationError as e:
            raise CalibrationError(f"{option}: {e}") from None
    return names


def named_joints(robot: Any) -> tuple[str, ...] | None:
    """The model's joint names where every joint has a distinct one (a file's joint columns
    may then carry them), else None."""
    names = tuple(j.name for j in robot.joints)
    return names if all(names) and len(set(names)) == len(names) else None


def read_options(args: argparse.Namespace) -> Any:
    """The :class:`~casadical.io.measurements.ReadOptions` of the command's reading flags."""
    from casadical.io.measurements import ReadOptions

    return ReadOptions(
        getattr(args, "joint_unit", "rad"),
        getattr(args, "euler", None),
        getattr(args, "orientation_unit", "rad"),
        getattr(args, "position_unit", "mm"),
    )


def read_data(path: str, robot: Any, args: argparse.Namespace) -> Any:
    """A measurement file read with the command's units and Euler convention."""
    from casadical.io.measurements import load_measurements

    opts = read_options(args)
    instruments = ()
    if getattr(args, "instruments", None):
        from casadical.io.instruments import load_instruments

        instruments = load_instruments(args.instruments)
    data = load_measurements(
        path, robot.n, opts, tuple(j.rotational for j in robot.joints), named_joints(robot), instruments
    )
    if data.target_names:
        from casadical.data.measurements import oriented_point_rows

        try:
            bad = oriented_point_rows(robot, data)
        except CalibrationError as e:
            raise CalibrationError(f"{path}: {e}") from None
        if bad.size:
            nm = data.target_names[data.target[bad[0]]]
            raise CalibrationError(
                f"{path}: {bad.size} rows give an orientation for point target {nm!r} (first: data row {bad[0] + 1}): "
                "a point has none; leave those cells empty, or declare the target a frame (frame = true)"
            )
    return data


def load_model(path: str, args: argparse.Namespace) -> Any:
    """A model file (TOML, JSON, URDF with the chain options)."""
    from casadical.io import load_robot

    base_link, tip_link = getattr(args, "base_link", None), getattr(args, "tip_link", None)
    if not str(path).lower().endswith(".urdf"):
        # the chain flags then choose the chain of a URDF template or output, if any
        urdf_out = str(getattr(args, "output", "") or "").lower().endswith(".urdf")
        if (base_link or tip_link) and not (getattr(args, "template", None) or urdf_out):
            raise CalibrationError(
                f"{path}: --base-link and --tip-link choose a chain in a URDF file (the model or a URDF output's "
                "template) only"
            )
        base_link = tip_link = None
    return load_robot(path, base_link, tip_link)


def check_template(template: str, robot: Any, args: argparse.Namespace) -> None:
    """A URDF template read and its chain chosen before any work: it must parse, and its
    chain must have the model's joints."""
    from casadical.io.files import read_text
    from casadical.io.urdf import check_structure, load_urdf

    check_structure(Path(template), read_text(template))
    chain = load_urdf(template, getattr(args, "base_link", None), getattr(args, "tip_link", None))
    if chain.n != robot.n:
        raise CalibrationError(f"--template {template}: its chain has {chain.n} joints, the model {robot.n}")
