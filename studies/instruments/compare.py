"""Which instrument calibrates how well: a tracker's full poses, its positions only, a touch
probe on three planes and a datum sphere, a pivot cone with a datum sphere, a ballbar about a
pivot with a datum sphere, a scale bar, a wire-draw sensor, an eye-in-hand camera seeing a
chessboard, on the paper's 6-DoF robot and the UR5, by every method that takes the instrument.

    python studies/instruments/compare.py [--draws 30] [--kinds camera,...] [--robots ur5,...]
        [--methods free,...] [--ratio-within 0.1 [--max-draws 400]] [--out study-out/instruments]
    python studies/instruments/compare.py --merge A/instruments.csv B/instruments.csv [--out ...]

The scale bar: a 400 mm bar at 80 places, its nests touched in turn (160 rows), 0.005 mm.
The wire: a wire-draw sensor's distances from an unknown pivot 300 mm below the rows' points
(160 rows), 0.02 mm.
The camera: 30 images, each of at least 30 corners of a 9 x 6 chessboard of 40 mm squares
about 1 m from a 1280 x 960 camera (f = 900 px, with distortion), 1 px noise per coordinate;
the board's pose unknown, the camera's on the flange the model's tool.

Each instrument measures the same number of rows at configurations fixed per robot and
instrument (a designed set, the same in every draw); each draw adds the instrument's noise
(tracker 0.02 mm and 0.0002 rad, probe 0.01 mm, ballbar 0.005 mm) and calibrates from the
nominal model. Per instrument and method, over the draws:

* ``held_out_mm``: the RMS over 500 configurations in the ranges of the calibrated model's tool
  origin against the actual robot's, after the best rigid motion (an instrument whose
  geometry is unknown leaves the robot's place in its frame a gauge, held at the first axes),
  over the draws that reached an optimum (every verdict but unidentifiable and not-converged),
  and ``held_out_accepted_max_mm`` its largest over the draws given ok, imprecise or
  model-limited;
* ``spread_mm``: the RMS over those configurations of the calibrated tool origins' spread
  across draws (all in the same gauge), against ``predicted_mm``, the Cramer-Rao prediction:
  the RMS over those draws of each one's own (from its fit's covariance,
  ``sqrt(mean trace(J C J^T))``; ``predicted_min_mm`` and ``predicted_max_mm`` the smallest
  and largest of them): their ratio is 1 when the stated covariance is the true one.
  ``ratio_low`` and ``ratio_high`` bound where a right prediction puts the ratio over these
  draws (95 %; ``spread_dof`` degrees of freedom, Satterthwaite's, from how the predicted
  spread is shared between directions): a spread along one direction needs about 160 draws
  for a range of 1 +- 0.1, one over many directions far fewer. ``--ratio-within 0.1`` draws on
  past ``--draws`` until the range is that narrow (at most ``--max-draws``). ``restarted``:
  the draws a relation-keeping fit of contacts solved again from the free fit.

Writes ``instruments.csv`` (one row per robot, instrument and method) and ``instruments.png``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
import warnings
from pathlib import Path

import numpy as np

from casadical import NoiseModel, load_robot, sample_configurations, simulate
from casadical.calibration import calibrate
from casadical.coordinates.jacobian import free_basis, weighted_jacobian
from casadical.data.camera import Camera, chessboard
from casadical.data.frames import rigid_fit
from casadical.data.instruments import Instrument, touching
from casadical.data.measurements import (
    Measurements,
    simulate_contacts,
    simulate_distances,
    simulate_images,
    simulate_lengths,
)
from casadical.kinematics.lie import transform_from_twist
from casadical.problem import Problem
from casadical.study.analysis import spread_dof, spread_ratio_range

ROOT = Path(__file__).resolve().parents[2]
ROBOTS = {"robot6": ("robot6_nominal", "robot6_strict"), "ur5": ("ur5_nominal", "ur5_actual")}
ROWS = 160
"""Rows per instrument set (the tracker's poses, the contacts over all instruments)."""
KINDS = ("tracker", "positions", "probe", "pivot", "ballbar", "bar", "wire", "camera")
METHODS = ("free", "constrained", "projection", "explicit")
IMAGES = 30
"""Images per camera set."""
SIZE = {False: f"{ROWS} rows", True: f"{IMAGES} images"}
CAMERA = Instrument(
    "camera",
    "camera",
    1.0,
    camera=Camera("hand", (900.0, 900.0, 640.0, 480.0), (-0.1, 0.02, 0, 0, 0), (1280, 960), chessboard(9, 6, 40.0)),
)


def placed_instruments(actual, kind: str) -> list[tuple[Instrument, np.ndarray]]:
    """The instruments of a kind of set, about the middle of the workspace, with their true
    geometry (unknown to the calibration but for the sphere's radius and the ballbar's
    length)."""
    p = actual.forward_kinematics(sample_configurations(actual, 400, np.random.default_rng(11)))[:, :3, 3]
    c = p.mean(axis=0)
    reached = p[np.argsort(np.linalg.norm(p - c, axis=1))[:10]]
    if kind == "probe":
        planes = [(f"plane {a}", n) for a, n in zip("zxy", np.eye(3)[[2, 0, 1]])]
        out = [(Instrument(nm, "plane", 0.01), np.r_[n, n @ c]) for nm, n in planes]
        return out + [(Instrument("datum sphere", "sphere", 0.01, radius=25.0), np.r_[reached[0] - [0, 0, 25.0], 25.0])]
    if kind == "pivot":
        # a pivot cone the probe tip sits in, touched in many orientations, and a datum sphere
        # beside it (a pivot states no length: the sphere's radius does)
        return [
            (Instrument("pivot cone", "point", 0.01), reached[2]),
            (Instrument("datum sphere", "sphere", 0.01, radius=25.0), np.r_[reached[0] - [0, 0, 25.0], 25.0]),
        ]
    # a ballbar of 150 mm about a pivot (its length known), and a datum sphere beside it
    return [
        (Instrument("ballbar", "sphere", 0.005, radius=150.0), np.r_[reached[1] - [0, 0, 150.0], 150.0]),
        (Instrument("datum sphere", "sphere", 0.01, radius=25.0), np.r_[reached[0] - [0, 0, 25.0], 25.0]),
    ]


def camera_images(actual, noisy: np.random.Generator | None) -> Measurements:
    """The camera's images: the board 1 m along the camera's view at a first configuration,
    then the first of random configurations that see at least 30 of its corners."""
    motor = sample_configurations(actual, 20000, np.random.default_rng(7))
    board = actual.forward_kinematics(motor[:1])[0] @ transform_from_twist(np.r_[-160.0, -100.0, 1000.0, 0, 0, 0])
    seen = simulate_images(actual, motor, CAMERA, board, min_points=30)
    first = np.unique(seen.pose_groups(), return_index=True)[1][:IMAGES]
    return simulate_images(actual, seen.motor[np.sort(first)], CAMERA, board, noisy, min_points=1)


def data_for(actual, kind: str, noisy: np.random.Generator | None) -> Measurements:
    """One draw of an instrument set's rows (configurations fixed by the kind and robot)."""
    pick = np.random.default_rng(7)
    if kind == "camera":
        return camera_images(actual, noisy)
    if kind == "wire":
        # a wire-draw sensor's distances from an unknown pivot 300 mm below the points' centre,
        # at 160 random configurations, 0.02 mm
        motor = sample_configurations(actual, ROWS, pick)
        pivot = actual.forward_kinematics(motor)[:, :3, 3].mean(axis=0) - [0.0, 0.0, 300.0]
        return simulate_distances(actual, motor, Instrument("wire", "distance", 0.02), pivot, noisy)
    if kind == "bar":
        # a 400 mm scale bar at 80 places, its two nests touched in turn, 0.005 mm
        bar = Instrument("scale bar", "length", 0.005, radius=400.0)
        return simulate_lengths(actual, bar, ROWS // 2, pick, noisy)
    if kind in ("tracker", "positions"):
        motor = sample_configurations(actual, ROWS, pick)
        data = simulate(actual, motor, NoiseModel() if noisy else None, noisy)
        return data if kind == "tracker" else dataclasses.replace(data, has_orientation=np.zeros(ROWS, bool))
    placed = placed_instruments(actual, kind)
    clean = simulate_contacts(actual, placed, ROWS // len(placed), pick)
    if noisy is None:
        return clean
    motor = clean.motor.copy()
    for g, (inst, geo) in enumerate(placed):
        rows = np.flatnonzero(clean.instrument == g)
        motor[rows] = touching(actual, clean.motor[rows], inst, geo, rng=noisy)
    return dataclasses.replace(clean, motor=motor)


def aligned_rms(actual, model, q: np.ndarray) -> float:
    pa, pm = actual.forward_kinematics(q)[:, :3, 3], model.forward_kinematics(q)[:, :3, 3]
    T = rigid_fit(pm, pa)
    return float(np.sqrt(np.mean(np.sum((pm @ T[:3, :3].T + T[:3, 3] - pa) ** 2, axis=1))))


def predicted_rms(res, q: np.ndarray) -> tuple[float, np.ndarray]:
    """The Cramer-Rao RMS of the tool origin over ``q`` from a result's covariance, and the
    eigenvalues (descending) of the tool origins' predicted covariance over ``q`` divided
    by ``len(q)``: how the spread's square is shared between directions."""
    robot = res.robot.replace(base=np.eye(4))
    rows = dataclasses.replace(simulate(robot, q), has_orientation=np.zeros(len(q), bool))
    problem = Problem(nominal=robot, data=rows, noise=NoiseModel(1.0, 1.0), unknowns=res.unknowns)
    J = weighted_jacobian(robot, problem, free_basis(robot, problem))[1].reshape(len(q), 6, -1)[:, :3]
    w, V = np.linalg.eigh(res.covariance)
    JS = J.reshape(-1, w.size) @ (V * np.sqrt(np.clip(w, 0.0, None)))  # J C^(1/2)
    shares = np.linalg.eigvalsh(JS.T @ JS)[::-1] / len(q)
    return float(np.sqrt(shares.sum())), shares


def _range_wider(shares: list[np.ndarray], used: int, within: float | None) -> bool:
    """Whether a right prediction's 95 % range of the spread over prediction, over ``used``
    draws, reaches further than ``within`` from 1 (never without ``within``, nor for a method
    with no covariance: the projection method's rows keep ``--draws``)."""
    if within is None or not shares:
        return False
    if used < 3:
        return True
    lo, hi = spread_ratio_range(np.mean(shares, axis=0), used)
    return max(hi - 1.0, 1.0 - lo) > within


def run(
    draws: int,
    kinds: tuple[str, ...] = KINDS,
    robots: tuple[str, ...] = tuple(ROBOTS),
    methods: tuple[str, ...] = METHODS,
    ratio_within: float | None = None,
    max_draws: int = 400,
) -> list[dict]:
    """Every row of the study; with ``ratio_within``, a row's draws go on past ``draws`` (to
    ``max_draws``) until the range a right prediction puts its spread over prediction in
    (95 %) is at most that wide on either side: a row whose spread lies along one
    direction needs several times the draws of one spread over many."""
    q = None
    out = []
    for robot in robots:
        nominal, actual = ROBOTS[robot]
        nom, act = (load_robot(ROOT / "problems" / f"{x}.toml") for x in (nominal, actual))
        q = sample_configurations(act, 500, np.random.default_rng(5))
        for kind in kinds:
            for method in methods:
                errors, accepted, points, verdicts, predictions, shares = [], [], [], [], [], []
                restarted = 0
                k = 0
                while k < draws or _range_wider(shares, len(points), ratio_within) and k < max_draws:
                    k += 1
                    data = data_for(act, kind, np.random.default_rng(1000 + k - 1))
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        res = calibrate(nom, data, method)
                    verdicts.append(res.verdict)
                    restarted += any("solved again from the free fit" in n for n in res.notes)
                    if res.verdict in ("unidentifiable", "not-converged"):
                        continue
                    errors.append(aligned_rms(act, res.robot, q))
                    if res.verdict in ("ok", "imprecise", "model-limited"):
                        accepted.append(errors[-1])
                    points.append(res.robot.forward_kinematics(q)[:, :3, 3])
                    if res.covariance.size:
                        rms, share = predicted_rms(res, q)
                        predictions.append(rms)
                        shares.append(share)
                spread = (
                    float(np.sqrt(np.mean(np.var(np.array(points), axis=0, ddof=1).sum(axis=1))))
                    if len(points) > 2
                    else float("nan")
                )
                # each draw's own prediction, their RMS: a covariance varies with its fit
                predicted = float(np.sqrt(np.mean(np.square(predictions)))) if predictions else float("nan")
                # where a right prediction puts the ratio (95 %): the draws' luck, stated
                low, high = (
                    spread_ratio_range(np.mean(shares, axis=0), len(points))
                    if shares and len(points) > 2
                    else (float("nan"), float("nan"))
                )
                row = {
                    "robot": robot,
                    "instrument": kind,
                    "method": method,
                    "draws": k,
                    "verdicts": " ".join(f"{v}:{verdicts.count(v)}" for v in sorted(set(verdicts))),
                    "restarted": restarted,
                    "held_out_mm": float(np.sqrt(np.mean(np.square(errors)))) if errors else float("nan"),
                    "held_out_accepted_max_mm": max(accepted) if accepted else float("nan"),
                    "spread_mm": spread,
                    "predicted_mm": predicted,
                    "predicted_min_mm": min(predictions, default=float("nan")),
                    "predicted_max_mm": max(predictions, default=float("nan")),
                    "spread_over_predicted": spread / predicted if predicted > 0 else float("nan"),
                    "spread_dof": spread_dof(np.mean(shares, axis=0), len(points)) if shares else float("nan"),
                    "ratio_low": low,
                    "ratio_high": high,
                }
                out.append(row)
                print(
                    f"{robot:<7} {kind:<10} {method:<12} held-out {row['held_out_mm']:.4f} mm  spread "
                    f"{spread:.4f} predicted {predicted:.4f} ({row['spread_over_predicted']:.3f}, a right "
                    f"prediction {low:.3f}-{high:.3f}; {k} draws, {restarted} solved again)  {row['verdicts']}",
                    file=sys.stderr,
                    flush=True,
                )
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.4), sharey=True)
    shown = [r[k] for r in rows if r["method"] == "free" for k in ("spread_mm", "predicted_mm", "held_out_mm")]
    shown = [v for v in shown if np.isfinite(v) and v > 0]
    for ax, robot in zip(axes, ROBOTS):
        mine = [r for r in rows if r["robot"] == robot and r["method"] == "free"]
        if not mine:
            ax.set_visible(False)
            continue
        x = np.arange(len(mine))
        ax.bar(x - 0.2, [r["spread_mm"] for r in mine], 0.4, label="Monte Carlo spread")
        pred = np.array([r["predicted_mm"] for r in mine])
        # the whisker: where the spread falls (95 %) over these draws if the prediction is right
        whisker = np.abs(pred * np.array([[r["ratio_low"] for r in mine], [r["ratio_high"] for r in mine]]) - pred)
        ax.bar(x + 0.2, pred, 0.4, yerr=whisker, capsize=2, label="Cramer-Rao prediction, 95 % range")
        ax.plot(x, [r["held_out_mm"] for r in mine], "kD", label="held-out error vs truth (aligned)")
        ax.set_xticks(
            x, [f"{r['instrument']}\n({SIZE[r['instrument'] == 'camera']},\n{r['draws']} draws)" for r in mine]
        )
        ax.tick_params(axis="x", labelsize=8)
        ax.set_yscale("log")
        ax.set_title(f"{robot}, free method")
        ax.grid(True, which="both", axis="y", alpha=0.3)
    if shown:
        # a decade below the least bar and above the largest: on a log axis a bar's height
        # is read from its foot, and the legend above the bars
        axes[0].set_ylim(min(shown) / 10, max(shown) * 10)
    drawn = [ax for ax in axes if ax.has_data()]  # a run of one robot leaves the other empty
    if drawn:
        drawn[0].set_ylabel("tool-origin RMS over the ranges (mm)")
        drawn[0].legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=30)
    ap.add_argument("--kinds", default=",".join(KINDS), help="instrument sets, comma-separated")
    ap.add_argument("--robots", default=",".join(ROBOTS), help="robots, comma-separated")
    ap.add_argument("--methods", default=",".join(METHODS), help="methods, comma-separated")
    ap.add_argument(
        "--ratio-within",
        type=float,
        metavar="F",
        help="draw on past --draws until a right prediction's 95 %% range of spread over prediction is within 1 +- F",
    )
    ap.add_argument("--max-draws", type=int, default=400, help="the most draws --ratio-within takes for a row")
    ap.add_argument(
        "--merge",
        nargs="+",
        metavar="CSV",
        help="no run: the rows of earlier runs' instruments.csv (robots or methods run apart), in one table and figure",
    )
    ap.add_argument("--out", default="study-out/instruments")
    args = ap.parse_args()
    if args.merge:
        rows = [_typed(r) for path in args.merge for r in _read_rows(Path(path))]
        _write(rows, Path(args.out))
        return
    chosen = {}
    for flag, allowed in (("kinds", KINDS), ("robots", tuple(ROBOTS)), ("methods", METHODS)):
        chosen[flag] = tuple(getattr(args, flag).split(","))
        if not set(chosen[flag]) <= set(allowed):
            ap.error(f"--{flag}: expected some of {', '.join(allowed)}")
    if args.ratio_within is not None and not 0 < args.ratio_within < 1:
        ap.error(f"--ratio-within {args.ratio_within}: expected a fraction between 0 and 1")
    if args.draws < 3 or args.max_draws < args.draws:
        ap.error(f"--draws {args.draws}, --max-draws {args.max_draws}: at least 3 draws, and no more than the most")
    rows = run(args.draws, chosen["kinds"], chosen["robots"], chosen["methods"], args.ratio_within, args.max_draws)
    _write(rows, Path(args.out))


def _read_rows(path: Path) -> list[dict]:
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except OSError as e:
        sys.exit(f"compare.py: --merge {path}: {e.strerror}")


def _typed(row: dict) -> dict:
    """A CSV row with its numbers as numbers (the figure reads them)."""
    text = ("robot", "instrument", "method", "verdicts")
    return {k: v if k in text else int(v) if k in ("draws", "restarted") else float(v) for k, v in row.items()}


def _write(rows: list[dict], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "instruments.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, out / "instruments.png")
    print(f"wrote {out / 'instruments.csv'} and {out / 'instruments.png'}")


if __name__ == "__main__":
    main()
