"""``casadical design``: choose the poses to measure (see :mod:`casadical.design`)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np


def cmd_design(args: argparse.Namespace) -> None:
    from casadical import design as dsg
    from casadical.gate import MIN_REDUNDANCY
    from casadical.io import load_robot
    from casadical.io.files import check_writable
    from casadical.io.measurements import load_configurations, save_configurations
    from casadical.measurements import NoiseModel, sample_configurations

    robot = load_robot(args.robot, args.base_link, args.tip_link)
    check_writable(args.output)
    rng = np.random.default_rng(args.seed)
    rotational = tuple(j.rotational for j in robot.joints)
    if args.candidate_file:
        cand = load_configurations(args.candidate_file, robot.n, args.joint_unit, rotational)
        source = f"{cand.shape[0]} candidates of {args.candidate_file}"
    else:
        cand = dsg.candidates(robot, args.candidates, rng, args.margin)
        source = f"{cand.shape[0]} random candidates (seed {args.seed}, margin {args.margin:g})"
    targets = tuple(x.strip() for x in args.targets.split(",")) if args.targets else ()
    noise = NoiseModel(args.noise_position, args.noise_orientation)
    t0 = time.perf_counter()
    space = dsg.design_space(
        robot,
        cand,
        noise=noise,
        constrained=args.constrained,
        ratios=args.ratios,
        couplings=args.pitch,
        screw_pitch=args.screw_pitch,
        position_only=args.position_only,
        targets=targets,
        seed=args.seed,
    )
    index = dsg.select(space, args.poses, args.criterion)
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
    # calibrate refuses fewer than two equations per direction (casadical.gate.MIN_REDUNDANCY)
    rows = space.blocks.shape[1]
    needed = int(np.ceil(MIN_REDUNDANCY * chosen.dimension))
    if args.poses * rows < needed:
        out["warning"] = (
            f"{args.poses} poses give {args.poses * rows} equations for {chosen.dimension} directions: calibrate "
            f"refuses fewer than {needed} (verdict unidentifiable); design at least {-(-needed // rows)} poses"
        )
    if chosen.rank == chosen.dimension:
        out["predicted"] = dsg.predicted_metric(space, index, verify, seed=args.seed)
    if random.rank == random.dimension:
        out["random_predicted"] = dsg.predicted_metric(space, random_index, verify, seed=args.seed)
    if args.curve:
        out["curve"] = _curve(space, args, verify, rng)
    save_configurations(
        chosen.motor,
        args.output,
        f"{args.poses} poses chosen by casadical design ({args.criterion}) from {source} for {args.robot}",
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
    lines.append(f"  wrote {args.output}")
    print("\n".join(lines))


def _curve(space: Any, args: argparse.Namespace, verify: np.ndarray, rng: np.random.Generator) -> list[dict]:
    """Predicted median error against the number of poses, designed and random; with a
    figure in ``args.curve``."""
    from casadical import design as dsg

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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from casadical.io.files import atomic_target

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for key, color in (("designed", "#1b9e77"), ("random", "#d95f02")):
        pts = [(t["poses"], t[key]["median_mm"], t[key]["p90_mm"]) for t in table if key in t]
        if pts:
            k, med, p90 = map(np.array, zip(*pts))
            ax.plot(k, med, "o-", color=color, label=f"{key} (median)")
            ax.plot(k, p90, "--", color=color, alpha=0.7, label=f"{key} (90th percentile)")
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks([t["poses"] for t in table])
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.set_xlabel("poses measured")
    ax.set_ylabel("predicted error metric (mm)")
    ax.set_title(f"How many poses are enough ({args.criterion}-optimal against random)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_target(args.curve) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return table
