"""Study descriptions (TOML): what a Monte Carlo comparison of methods runs."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import tomllib
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from casadical.data.measurements import NoiseModel
from casadical.errors import CalibrationError
from casadical.io import load_robot
from casadical.io.files import read_text
from casadical.kinematics.model import Robot
from casadical.unknowns import Unknowns

CLAIMS = (
    "calibration_reduces_error",
    "strict_constrained_best",
    "relax_free_better_than_constrained",
    "projection_worst",
    "constrained_projection_nearly_same",
)
METHODS = ("free", "constrained", "projection", "explicit")
_KEYS = {
    "name",
    "title",
    "nominal",
    "actual",
    "methods",
    "calibration_poses",
    "verification_poses",
    "trials",
    "seed",
    "claims",
    "noise",
    "calibrate",
    "sampling",
    "pose_sets",
    "design",
}
STUDY_UNKNOWNS = ("couplings", "ratios", "screw_pitch")
"""What a study may calibrate beside the geometry (offsets are the free method's alone)."""
SPEC_UNKNOWNS = (*STUDY_UNKNOWNS, "compliance")
"""What a method entry ``METHOD+FLAG`` may add to the study's unknowns for its rows alone."""
POSE_SET_KINDS = ("random", "d", "a", "e", "o1", "metric")


@dataclass(frozen=True)
class StudyConfig:
    """A study: robots, methods, protocol. Paths are absolute once loaded.

    Attributes
    ----------
    name, title : str
    nominal : str
        Model file every method starts from.
    actual : dict of str to str
        Actual robots by label (``strict``, ``relax``), model files.
    methods : tuple of str
        The methods, each optionally with unknowns of its own: ``"free+compliance"`` is
        the free method calibrating the compliance too (its rows are labelled so).
    calibration_poses, verification_poses, trials, seed : int
    noise_position_mm, noise_orientation_rad : float
    unknowns : Unknowns
        What every method calibrates beside the geometry (the study file's
        ``[calibrate]`` table: ``ratios``, ``couplings``, ``screw_pitch``).
    ranges : tuple of (float, float), optional
        Joint-value ranges to sample in (default: the nominal model's).
    claims : tuple of str
        The paper's claims for this figure.
    source : str
        The description file.
    pose_sets : tuple of str
        Optional: the calibration pose sets to compare, ``"random:K"`` (K poses drawn anew
        each trial) or ``"CRITERION:K"`` (K poses chosen once by ``casadical design`` for
        each method's model set, the noise redrawn each trial); rows are then labelled
        ``method@set``. Without it every trial draws ``calibration_poses`` random poses.
    design_candidates : int
        Candidates the designed sets are chosen from.
    """

    name: str
    title: str
    nominal: str
    actual: dict[str, str]
    methods: tuple[str, ...]
    calibration_poses: int
    verification_poses: int
    trials: int
    seed: int
    noise_position_mm: float = 0.02
    noise_orientation_rad: float = 0.0002
    unknowns: Unknowns = field(default_factory=Unknowns)
    ranges: tuple[tuple[float, float], ...] | None = None
    claims: tuple[str, ...] = ()
    source: str = ""
    pose_sets: tuple[str, ...] = ()
    design_candidates: int = 2000

    @property
    def labels(self) -> tuple[str, ...]:
        """The row labels of the methods: the methods, or ``method@set`` per pose set."""
        if not self.pose_sets:
            return self.methods
        return tuple(f"{m}@{s}" for s in self.pose_sets for m in self.methods)

    def spec(self, entry: str) -> tuple[str, Unknowns]:
        """The method and the unknowns of a ``methods`` entry (``METHOD[+FLAG...]``)."""
        method, *flags = entry.split("+")
        return method, self.unknowns.replace(**{f: True for f in flags})

    @property
    def noise(self) -> NoiseModel:
        """The measurement noise of the study."""
        return NoiseModel(self.noise_position_mm, self.noise_orientation_rad)

    def with_trials(self, trials: int) -> StudyConfig:
        """The same study with another number of trials."""
        return dataclasses.replace(self, trials=trials)

    def fingerprint(self) -> str:
        """A hash of everything that decides the rows except the number of trials: a resumed
        run must have the same one."""
        from casadical.version import __version__

        d = asdict(self)
        d.pop("trials")
        d.pop("source")
        d["casadical"] = __version__
        for key in ("nominal",):
            d[key] = Path(d[key]).read_text(encoding="utf-8")
        d["actual"] = {k: Path(v).read_text(encoding="utf-8") for k, v in d["actual"].items()}
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def robots(self) -> tuple[Robot, dict[str, Robot]]:
        """The nominal robot (with the study's sampling ranges) and the actual robots."""
        with warnings.catch_warnings():  # relax models break relations on purpose
            warnings.simplefilter("ignore")
            nominal = load_robot(self.nominal)
            actual = {k: load_robot(v) for k, v in self.actual.items()}
        if self.ranges is not None:
            joints = tuple(
                j.__class__(j.type, j.twist, tuple(r), j.pitch, j.name)  # type: ignore[arg-type]
                for j, r in zip(nominal.joints, self.ranges)
            )
            nominal = nominal.replace(joints=joints)
        for k, a in actual.items():
            if a.n != nominal.n:
                raise CalibrationError(f"{self.source}: actual.{k}: {a.n} joints, the nominal model has {nominal.n}")
        return nominal, actual


def load_study(path: str | Path) -> StudyConfig:
    """Read a study description; ``path`` is the TOML file or a folder holding study.toml."""
    p = Path(path)
    if p.is_dir():
        p = p / "study.toml"
    try:
        doc = tomllib.loads(read_text(p))
    except tomllib.TOMLDecodeError as e:
        raise CalibrationError(f"{p}: not valid TOML: {e}") from None

    def fail(key: str, msg: str) -> CalibrationError:
        return CalibrationError(f"{p}: {key}: {msg}")

    for k in doc:
        if k not in _KEYS:
            raise fail(k, f"unknown key (allowed: {', '.join(sorted(_KEYS))})")
    for k in ("nominal", "actual", "methods"):
        if k not in doc:
            raise fail(k, "missing")

    def model_path(value: Any, key: str) -> str:
        if not isinstance(value, str):
            raise fail(key, f"expected a file name, got {value!r}")
        try:
            f = (p.parent / value).resolve()
            found = f.is_file()
        except (OSError, ValueError) as e:  # a name too long, a NUL byte
            raise fail(key, f"not a usable file name ({e})") from None
        if not found:
            raise fail(key, f"no such model file {f}")
        return str(f)

    def integer(key: str, default: int, least: int) -> int:
        v = doc.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < least or v > 10**9:
            raise fail(key, f"expected an integer >= {least}, got {v!r}")
        return v

    def table(key: str) -> dict[str, Any]:
        v = doc.get(key, {})
        if not isinstance(v, dict):
            raise fail(key, f"expected a table, got {v!r}")
        return v

    def flag(tbl: dict[str, Any], key: str, where: str) -> bool:
        v = tbl.get(key, False)
        if not isinstance(v, bool):
            raise fail(f"{where}.{key}", f"expected true or false, got {v!r}")
        return v

    def positive(tbl: dict[str, Any], key: str, default: float, where: str) -> float:
        v = tbl.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0 or v > 1e3:
            raise fail(f"{where}.{key}", f"expected a number in (0, 1000], got {v!r}")
        return float(v)

    def text(key: str, default: str) -> str:
        v = doc.get(key, default)
        if not isinstance(v, str):
            raise fail(key, f"expected a string, got {v!r}")
        return v

    if not isinstance(doc["actual"], dict) or not doc["actual"]:
        raise fail("actual", "expected a table of label = model file")
    actual = {k: model_path(v, f"actual.{k}") for k, v in doc["actual"].items()}
    methods = doc["methods"]
    if not isinstance(methods, list) or not methods:
        raise fail("methods", "expected a non-empty list")
    for m in methods:
        base, *flags = m.split("+") if isinstance(m, str) else (None,)
        if base not in METHODS:
            raise fail("methods", f"unknown method {m!r} (expected some of: {', '.join(METHODS)}, optionally +FLAG)")
        for f in flags:
            if f not in SPEC_UNKNOWNS:
                raise fail("methods", f"{m!r}: unknown +{f} (allowed: {', '.join(SPEC_UNKNOWNS)})")
    if len(set(methods)) != len(methods):
        raise fail("methods", "a method is repeated")
    claims = doc.get("claims", [])
    if not isinstance(claims, list):
        raise fail("claims", f"expected a list, got {claims!r}")
    for c in claims:
        if not isinstance(c, str) or c not in CLAIMS:
            raise fail("claims", f"unknown claim {c!r} (known: {', '.join(CLAIMS)})")
    noise = table("noise")
    for k in noise:
        if k not in ("position_mm", "orientation_rad"):
            raise fail(f"noise.{k}", "unknown key (allowed: orientation_rad, position_mm)")
    cal = table("calibrate")
    for k in cal:
        if k not in STUDY_UNKNOWNS:
            raise fail(f"calibrate.{k}", f"unknown key (allowed: {', '.join(STUDY_UNKNOWNS)})")
    ranges = None
    if "sampling" in doc:
        r = table("sampling").get("ranges")
        number = (int, float)
        if not isinstance(r, list) or not all(
            isinstance(x, list)
            and len(x) == 2
            and all(isinstance(v, number) and not isinstance(v, bool) and abs(v) < 1e6 for v in x)
            for x in r
        ):
            raise fail("sampling.ranges", "expected a list of [low, high] numbers per joint")
        ranges = tuple((float(a), float(b)) for a, b in r)
        for i, (a, b) in enumerate(ranges):
            if not np.isfinite([a, b]).all() or a >= b:
                raise fail(f"sampling.ranges[{i}]", f"expected low < high, got [{a}, {b}]")
    pose_sets = doc.get("pose_sets", [])
    if not isinstance(pose_sets, list):
        raise fail("pose_sets", f"expected a list, got {pose_sets!r}")
    for ps in pose_sets:
        kind, _, k = ps.partition(":") if isinstance(ps, str) else ("", "", "")
        if kind not in POSE_SET_KINDS or not k.isdigit() or not 1 <= int(k) <= 100_000:
            raise fail("pose_sets", f"{ps!r} is not KIND:K with KIND one of {', '.join(POSE_SET_KINDS)} and K >= 1")
    if len(set(pose_sets)) != len(pose_sets):
        raise fail("pose_sets", "a pose set is repeated")
    design = table("design")
    for k in design:
        if k != "candidates":
            raise fail(f"design.{k}", "unknown key (allowed: candidates)")
    candidates = design.get("candidates", 2000)
    if isinstance(candidates, bool) or not isinstance(candidates, int) or not 1 <= candidates <= 10**6:
        raise fail("design.candidates", f"expected a whole number from 1 to 1000000, got {candidates!r}")
    name = text("name", p.parent.name)
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}", name) or ".." in name:
        # the name is the default output folder (study-out/NAME): one folder, never a path
        raise fail("name", f"{name!r}: expected letters, digits, '.', '_' and '-' (up to 100), not a path")
    cfg = StudyConfig(
        name=name,
        title=text("title", text("name", p.parent.name)),
        nominal=model_path(doc["nominal"], "nominal"),
        actual=actual,
        methods=tuple(methods),
        calibration_poses=integer("calibration_poses", 100, 1),
        verification_poses=integer("verification_poses", 500, 1),
        trials=integer("trials", 1000, 1),
        seed=integer("seed", 0, 0),
        noise_position_mm=positive(noise, "position_mm", 0.02, "noise"),
        noise_orientation_rad=positive(noise, "orientation_rad", 0.0002, "noise"),
        unknowns=Unknowns(**{k: flag(cal, k, "calibrate") for k in STUDY_UNKNOWNS}),
        ranges=ranges,
        claims=tuple(claims),
        source=str(p),
        pose_sets=tuple(pose_sets),
        design_candidates=candidates,
    )
    nominal, _ = cfg.robots()
    if ranges is not None and len(ranges) != nominal.n:
        raise fail("sampling.ranges", f"{len(ranges)} ranges for a {nominal.n}-joint robot")
    cfg.noise  # validates the noise values  # noqa: B018
    return cfg
