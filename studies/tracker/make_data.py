"""Write a simulated laser-tracker data set of the paper's 6-DoF robot.

Run from the repository root: ``python studies/tracker/make_data.py``. It writes, into
``studies/tracker/``:

* ``nominal.toml``: the 6-DoF nominal model (problems/robot6_nominal.toml) with three
  reflectors A, B, C on the tool at their drawing positions, 50 to 100 mm from the flange;
  no ``[base]``: where the tracker stands is what registration finds;
* ``actual.toml``: the robot the data come from: the strict model (problems/robot6_strict
  .toml) seen from a tracker 4 m away and turned 170 degrees, its reflectors mounted up to
  1.5 mm off their drawing positions;
* ``data.csv``: 40 poses, each measured at the three reflectors (positions only, readings in
  degrees), noise 0.03 mm per axis, and one 5 mm blunder (pose 7, reflector B);
* ``validation.csv``: 20 other poses, the same instrument, no blunder.

Everything is seeded; the files are written again identically.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from casadical.data.measurements import NoiseModel, sample_configurations, simulate
from casadical.io import save_robot
from casadical.io.measurements import save_measurements
from casadical.io.models import load_robot
from casadical.kinematics.lie import transform_from_twist
from casadical.kinematics.model import Target

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
DRAWING = {"A": [80.0, 0.0, 30.0], "B": [-40.0, 70.0, 50.0], "C": [-40.0, -70.0, 60.0]}
MOUNTED = {"A": [0.8, -0.5, 1.2], "B": [-1.5, 0.3, 0.4], "C": [0.2, 1.1, -0.9]}
NOISE = NoiseModel(position_mm=0.03, orientation_rad=1e-3)


def _point(name: str, p: list[float]) -> Target:
    T = np.eye(4)
    T[:3, 3] = p
    return Target(name, T)


def tracker_base() -> np.ndarray:
    """The robot's base in the tracker's frame: 4.0 m away, turned 170 degrees."""
    axis = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    B = transform_from_twist(np.r_[0.0, 0.0, 0.0, np.radians(170.0) * axis])
    B[:3, 3] = [3200.0, -2100.0, -1200.0]
    return B


def main() -> None:
    nominal = load_robot(ROOT / "problems" / "robot6_nominal.toml")
    nominal = nominal.replace(
        name="robot6 with three reflectors", targets=tuple(_point(k, v) for k, v in DRAWING.items())
    )
    strict = load_robot(ROOT / "problems" / "robot6_strict.toml")
    mounted = tuple(_point(k, np.add(v, MOUNTED[k]).tolist()) for k, v in DRAWING.items())
    actual = strict.replace(name="robot6 actual, seen by the tracker", base=tracker_base(), targets=mounted)
    save_robot(nominal, HERE / "nominal.toml", "Written by studies/tracker/make_data.py.")
    save_robot(actual, HERE / "actual.toml", "The truth behind data.csv. Written by studies/tracker/make_data.py.")
    rng = np.random.default_rng(9283)
    names = tuple(DRAWING)
    for file, n in (("data.csv", 40), ("validation.csv", 20)):
        motor = sample_configurations(nominal, n, rng)
        data = simulate(actual, motor, NOISE, rng, targets=names)
        if file == "data.csv":
            row = 7 * len(names) + 1  # pose 7, reflector B
            position = data.position.copy()
            position[row] += 5.0 * np.array([0.6, 0.0, 0.8])
            data = dataclasses.replace(data, position=position)
        save_measurements(
            data,
            HERE / file,
            orientation=False,
            joint_unit="deg",
            comment="simulated laser tracker: readings in degrees (--joint-unit deg), positions in mm",
        )


if __name__ == "__main__":
    main()
