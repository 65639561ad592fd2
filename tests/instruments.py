"""Simulated instruments that behave like a laser tracker: a frame metres away and turned, three
reflectors on the tool mounted off their drawing positions, noise of a few hundredths of a
millimetre, a blunder."""

from __future__ import annotations

import dataclasses

import numpy as np

from casadical.data.measurements import NoiseModel, sample_configurations, simulate
from casadical.kinematics.lie import transform_from_twist
from casadical.kinematics.model import Robot, Target
from tests.conftest import load_problem

REFLECTORS = {"A": [80.0, 0.0, 30.0], "B": [-40.0, 70.0, 50.0], "C": [-40.0, -70.0, 60.0]}


NOISE = NoiseModel(0.03, 1e-3)


def point(name: str, p) -> Target:
    T = np.eye(4)
    T[:3, 3] = p
    return Target(name, T)


def frame(rotation_deg: float, distance_mm: float, axis=(0.3, -0.2, 1.0)) -> np.ndarray:
    a = np.array(axis, dtype=float) / np.linalg.norm(axis)
    T = transform_from_twist(np.r_[0.0, 0.0, 0.0, np.radians(rotation_deg) * a])
    T[:3, 3] = distance_mm * np.array([0.8, -0.5, -0.33]) / np.linalg.norm([0.8, -0.5, -0.33])
    return T


def instrument(rng, n_poses=40, blunder=False, base=None, robot="robot6_strict"):
    """The actual robot, seen by a tracker 4 m away turned 170 degrees, with reflectors
    mounted up to 1.5 mm off their drawing positions; its measurements."""
    actual = load_problem(robot)
    mounted = tuple(point(k, np.add(v, rng.uniform(-1.5, 1.5, 3))) for k, v in REFLECTORS.items())
    actual = actual.replace(base=frame(170.0, 4000.0) if base is None else base, targets=mounted)
    motor = sample_configurations(actual, n_poses, rng)
    data = simulate(actual, motor, NOISE, rng, targets=tuple(REFLECTORS))
    if blunder:
        position = data.position.copy()
        position[3 * 7 + 1] += 5.0 * np.array([0.6, 0.0, 0.8])
        data = dataclasses.replace(data, position=position)
    return actual, data


def start_model(name="robot6_nominal") -> Robot:
    return load_problem(name).replace(targets=tuple(point(k, v) for k, v in REFLECTORS.items()))


def target_points(robot: Robot, motor) -> np.ndarray:
    return simulate(robot, motor, targets=tuple(REFLECTORS)).position
