"""``casadical design``: choose the poses to measure (see :mod:`casadical.design`)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from casadical.cli.common import (
    load_model,
    named_joints,
    noise_from,
    unknowns_from,
)
from casadical.errors import CalibrationError

LONG_WORK = 2_000_000
"""Poses times candidates from which ``design`` shows its progress (about 20 s here)."""


class _PhaseProgress:
    """A progress bar per phase of the selection, on stderr."""

    def __init__(self) -> None:
        self.phase, self.bar = "", None

    def __call__(self, phase: str, done: int, total: int) -> None:
        from casadical.study.runner import Progress

        if phase != self.phase:
            self.close()
            self.phase, self.bar = phase, Progress(total, 0, f"design: {phase}", unit="poses")
        self.bar.update(done - self.bar.done)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _ranges(text: str, robot: Any, unit: str) -> np.ndarray:
    """The joint sub-ranges of ``--ranges LO:HI,...`` (joint values, rad or mm), each within
    the joint's own range."""
    parts = [x.strip() for x in text.split(",")]
    if len(parts) != robot.n:
        raise CalibrationError(f"--ranges: {len(parts)} ranges for {robot.n} joints (one LO:HI or '-' per joint)")
    out = robot.ranges.copy()
    for i, part in enumerate(parts):
        if part == "-":
            continue
        try:
            lo, hi = (float(x) for x in part.split(":"))
        except ValueError:
            raise CalibrationError(f"--ranges: joint {i + 1}: {part!r} is not LO:HI") from None
        if unit == "deg" and robot.joints[i].rotational:
            lo, hi = np.radians(lo), np.radians(hi)
        own = robot.ranges[i]
        if not (np.isfinite(lo) and np.isfinite(hi) and own[0] - 1e-12 <= lo < hi <= own[1] + 1e-12):
            raise CalibrationError(
                f"--ranges: joint {i + 1}: {part} is not an ordered sub-range of its range {own[0]:.4g}:{own[1]:.4g}"
            )
        out[i] = (lo, hi)
    return out


def _image_space(args: argparse.Namespace, robot: Any, cand: np.ndarray, targets: tuple[str, ...]) -> Any:
    """The design space of a camera's images (``--instruments`` with ``--board-pose``)."""
    from casadical import design as dsg
    from casadical.io.instruments import load_instruments
    from casadical.kinematics.lie import transform_from_twist

    if not (args.instruments and args.board_pose):
        raise CalibrationError("--instruments and --board-pose: a camera's images are designed with both")
    if targets or args.position_only:
        raise CalibrationError("--targets, --position-only: not with a camera's images")
    cams = [i for i in load_instruments(args.instruments) if i.kind == "camera"]
    if len(cams) != 1:
        raise CalibrationError(f"{args.instruments}: {len(cams)} camera entries; the images' design takes one")
    try:
        pose = [float(x) for x in args.board_pose.split(",")]
    except ValueError:
        raise CalibrationError(f"--board-pose: {args.board_pose!r} is not six numbers") from None
    if len(pose) != 6 or not np.all(np.isfinite(pose)):
        raise CalibrationError(f"--board-pose: {args.board_pose!r} is not six finite numbers (mm, deg)")
    fixed = transform_from_twist(np.r_[0, 0, 0, np.radians(pose[3:])])
    fixed[:3, 3] = pose[:3]
    points = min(30, len(cams[0].camera.board))
    return dsg.image_design_space(
        robot,
        cand,
        cams[0],
        fixed,
        constrained=args.constrained,
        unknowns=unknowns_from(args),
        min_points=points,
        seed=args.seed,
    )


def _has_camera(args: argparse.Namespace) -> bool:
    from casadical.io.instruments import load_instruments

    return any(i.kind == "camera" for i in load_instruments(args.instruments))


def _contact_space(args: argparse.Namespace, robot: Any, cand: np.ndarray, targets: tuple[str, ...]) -> Any:
    """The design space of contacts with an instruments file's planes, spheres, points,
    distance sensors and lengths (``--instruments`` with ``--geometry`` for each unknown
    one; a length takes none: its pairs are drawn from the candidates)."""
    from casadical import design as dsg
    from casadical.io.instruments import load_instruments

    if targets or args.position_only:
        raise CalibrationError("--targets, --position-only: not with contacts (they touch with the tool origin)")
    insts = load_instruments(args.instruments)
    given: dict[str, np.ndarray] = {}
    for item in args.geometry:
        name, eq, values = item.rpartition("=")
        try:
            v = np.array([float(x) for x in values.split(",")])
        except ValueError:
            v = np.zeros(0)
        if not eq or not name.strip() or v.size == 0 or not np.all(np.isfinite(v)):
            raise CalibrationError(f"--geometry {item!r}: expected NAME=V,... with finite numbers")
        given[name.strip()] = v
    names = [i.name for i in insts]
    for name in given:
        if name not in names:
            raise CalibrationError(f"--geometry {name}: no such instrument in {args.instruments} ({', '.join(names)})")
    placed = []
    for inst in insts:
        if inst.kind not in ("plane", "sphere", "point", "distance", "length"):
            raise CalibrationError(
                f"{args.instruments}: instrument {inst.name!r} ({inst.kind}): a contact design takes planes, spheres, "
                "points, distance sensors and lengths (a camera's images are designed on their own, with --board-pose)"
            )
        if inst.kind == "length":
            if inst.name in given:
                raise CalibrationError(f"--geometry {inst.name}: a length has no place to give; its pairs are designed")
            placed.append((inst, np.zeros(0)))
            continue
        geo = np.asarray(inst.geometry, float) if inst.geometry is not None else given.get(inst.name)
        if geo is None:
            raise CalibrationError(
                f"--geometry: instrument {inst.name!r} is unknown in {args.instruments}; give where it roughly is"
            )
        want = {"plane": 4, "sphere": 3, "point": 3, "distance": 3}[inst.kind]
        if inst.geometry is None and geo.size != want:
            raise CalibrationError(f"--geometry {inst.name}: {geo.size} numbers; a {inst.kind} takes {want}")
        if inst.kind == "plane" and inst.geometry is None:
            norm = np.linalg.norm(geo[:3])
            if norm < 1e-9:
                raise CalibrationError(f"--geometry {inst.name}: the plane's normal is zero")
            geo = np.r_[geo[:3] / norm, geo[3] / norm]
        if inst.kind == "sphere" and inst.geometry is None:
            if inst.radius is None:
                raise CalibrationError(f"{args.instruments}: sphere {inst.name!r}: its radius is needed to design")
            geo = np.r_[geo, inst.radius]
        placed.append((inst, geo))
    return dsg.contact_design_space(
        robot, cand, placed, constrained=args.constrained, unknowns=unknowns_from(args), seed=args.seed
    )


def cmd_design(args: argparse.Namespace) -> None:
    from casadical import design as dsg
    from casadical.analysis.gate import MIN_REDUNDANCY
    from casadical.data.measurements import sample_configurations
    from casadical.io.files import check_writable
    from casadical.io.measurements import load_configurations, save_configurations

    robot = load_model(args.robot, args)
    check_writable(args.output)
    rng = np.random.default_rng(args.seed)
    rotational = tuple(j.rotational for j in robot.joints)
    if args.candidate_file and (args.ranges or args.floor is not None):
        raise CalibrationError("--ranges, --floor: shape random candidates; a --candidate-file gives its own")
    if args.candidate_file:
        cand = load_configurations(args.candidate_file, robot.n, args.joint_unit, rotational, named_joints(robot))
        source = f"{cand.shape[0]} candidates of {args.candidate_file}"
    else:
        ranges = _ranges(args.ranges, robot, args.joint_unit) if args.ranges else None
        if args.floor is not None and not np.isfinite(args.floor):
            raise CalibrationError(f"--floor {args.floor}: expected a height in mm")
        cand = dsg.candidates(robot, args.candidates, rng, args.margin, ranges, args.floor)
        source = f"{cand.shape[0]} random candidates (seed {args.seed}, margin {args.margin:g}"
        source += (", sub-ranges" if ranges is not None else "") + (
            f", above z = {args.floor:g} mm)" if args.floor is not None else ")"
        )
    targets = tuple(x.strip() for x in args.targets.split(",")) if args.targets else ()
    noise = noise_from(args)
    if args.poses > cand.shape[0]:
        raise CalibrationError(f"--poses: {args.poses} poses from {cand.shape[0]} candidates")
    dsg.check_size(cand.shape[0], args.poses, 6 * (robot.n + 1))
    t0 = time.perf_counter()
    contacts = bool(args.instruments) and not args.board_pose and (bool(args.geometry) or not _has_camera(args))
    if args.geometry and not args.instruments:
        raise CalibrationError("--geometry: with --instruments (the contact instruments it places)")
    if contacts:
        space = _contact_space(args, robot, cand, targets)
        paired = "" if space.partner is None else " (a length's: pairs)"
        source += f"; {space.motor.shape[0]} contacts{paired} where they reach an instrument"
        cand = space.motor
        if args.poses > cand.shape[0]:
            raise CalibrationError(f"--poses: {args.poses} contacts from {cand.shape[0]} that reach an instrument")
    elif args.instruments or args.board_pose:
        space = _image_space(args, robot, cand, targets)
        source += f"; {space.motor.shape[0]} of them see the board"
        cand = space.motor
        if args.poses > cand.shape[0]:
            raise CalibrationError(f"--poses: {args.poses} images from {cand.shape[0]} candidates that see the board")
    else:
        space = dsg.design_space(
            robot,
            cand,
            noise=noise,
            constrained=args.constrained,
            unknowns=unknowns_from(args),
            position_only=args.position_only,
            targets=targets,
            seed=args.seed,
        )
    bar = _PhaseProgress() if args.poses * cand.shape[0] >= LONG_WORK else None
    try:
        groups, floors = dsg.contact_floors(space) if contacts else (None, None)
        index = dsg.select(space, args.poses, args.criterion, progress=bar, groups=groups, floors=floors)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    chosen = dsg.describe(space, index, args.criterion)
    random_index = rng.choice(cand.shape[0], args.poses, replace=False)
    random = dsg.describe(space, random_index, args.criterion)
    verify = sample_configurations(robot, 500, np.random.default_rng(args.seed + 1))
    out: dict[str, Any] = {
        "robot": args.robot,
        "candidates": source,
        "poses": args.poses,
        "criterion": args.criterion,
        "model_set": "constrained" if args.constrained else "free",
        "dimension": chosen.dimension,
        "rank": chosen.rank,
        "value": chosen.value,
        "random_value": random.value,
        "indices": chosen.indices,
        "random_indices": random.indices,
        "held": sorted(space.hold),
        "time_s": elapsed,
        "output": args.output,
    }
    # calibrate refuses fewer than two equations per direction (casadical.analysis.gate.MIN_REDUNDANCY)
    rows = space.blocks.shape[1]
    # an unknown instrument's geometry takes its own equations first
    own = sum(i.unknowns for i in space.problem.data.instruments) if contacts else 0
    needed = int(np.ceil(MIN_REDUNDANCY * chosen.dimension)) + own
    if args.poses * rows < needed:
        out["warning"] = (
            f"{args.poses} poses give {args.poses * rows - own} equations for {chosen.dimension} directions: "
            f"calibrate refuses fewer than {needed - own} (verdict unidentifiable); design at least "
            f"{-(-needed // rows)} poses"
        )
    near = dsg.points_near_the_last_axis(robot, targets) if args.position_only else []
    if near:
        # calibrate holds such an axis at the start's; better measured (tests/test_precision.py)
        said = ", ".join(f"{name} ({d:.3g} mm)" for name, d in near)
        warn = (
            f"positions only of points within {dsg.TIP_NEAR_MM:g} mm of axis {robot.n}: {said}; they barely see its "
            "direction (calibrate then holds it at the start's): measure a point 50 mm or more from that axis, "
            "several points, or full poses"
        )
        out["warning"] = f"{out['warning']}; {warn}" if "warning" in out else warn
    if chosen.rank == chosen.dimension:
        out["predicted"] = dsg.predicted_metric(space, index, verify, seed=args.seed)
    if random.rank == random.dimension:
        out["random_predicted"] = dsg.predicted_metric(space, random_index, verify, seed=args.seed)
    if args.curve:
        out["curve"] = _curve(space, args, verify, rng)
    data = space.problem.data
    motor, named = chosen.motor, [data.instruments[g].name for g in data.instrument[index]] if contacts else None
    what = f"{args.poses} poses"
    if space.partner is not None:
        # a length's pick is a pair: its second configuration follows the first
        pairs = np.isfinite(space.partner[index, 0])
        rows = zip(chosen.motor, space.partner[index], pairs, named)
        ends = [(m, nm) for a, b, p, nm in rows for m in (a, b)[: 1 + p]]
        motor, named = np.array([m for m, _ in ends]), [nm for _, nm in ends]
        what += f" ({int(pairs.sum())} of them pairs of a length, two rows each: {len(motor)} rows)"
        out["rows"] = len(motor)
    save_configurations(
        motor,
        args.output,
        f"{what} chosen by casadical design ({args.criterion}) from {source} for {args.robot}",
        named_joints(robot),
        # each contact's instrument: touch it there
        named,
        # in the user's unit, as the candidates and --ranges: the file goes to the controller
        joint_unit=args.joint_unit,
        rotational=rotational,
    )
    if args.json:
        print(json.dumps(out, indent=2, default=float))
        return
    lines = [
        f"{args.robot}: {args.poses} poses from {source}, criterion {args.criterion}, {out['model_set']} model set "
        f"({chosen.dimension} directions) in {elapsed:.2f} s",
        f"  information rank {chosen.rank} of {chosen.dimension}; criterion {chosen.value:.6g} "
        f"(random {args.poses} poses: {random.value:.6g})",
        "  observability: " + ", ".join(f"{k} {v:.4g}" for k, v in chosen.indices.items()),
    ]
    for key, name in (("predicted", "designed"), ("random_predicted", "random")):
        if key in out:
            p = out[key]
            lines.append(f"  predicted error metric, {name}: median {p['median_mm']:.4g} mm, p90 {p['p90_mm']:.4g} mm")
    if "curve" in out:
        lines.append(f"  curve: {args.curve}")
    if "warning" in out:
        lines.append(f"  warning: {out['warning']}")
    turn = f" ({out['rows']} rows: a length's pairs in turn)" if "rows" in out else ""
    lines.append(f"  wrote {args.output}{turn}")
    print("\n".join(lines))


def _curve(space: Any, args: argparse.Namespace, verify: np.ndarray, rng: np.random.Generator) -> list[dict]:
    """Predicted median error against the number of poses, designed and random; with a
    figure in ``args.curve``."""
    from casadical import design as dsg
    from casadical.io.figures import design_curve_figure

    r, d = space.blocks.shape[1:]
    start = int(np.ceil(d / r)) + 1
    ks = sorted({int(k) for k in np.unique(np.geomspace(start, max(args.poses, start + 1), 8).round())})
    table = []
    for k in ks:
        idx = dsg.select(space, k, args.criterion, exchange=False)
        rnd = rng.choice(space.motor.shape[0], k, replace=False)
        row = {"poses": k, "designed": dsg.predicted_metric(space, idx, verify, samples=100)}
        if dsg.describe(space, rnd, args.criterion).rank == d:
            row["random"] = dsg.predicted_metric(space, rnd, verify, samples=100)
        table.append(row)
        print(f"curve: {k} poses", file=sys.stderr)
    design_curve_figure(table, args.curve, args.criterion)
    return table
