"""Write perturbed actual models of the UR5-type and Panda arms that keep their relations.

Run from the repository root: ``python problems/make_arm_robots.py`` (``--relax-only``:
only the relax models). Each joint of the
nominal model gets a random Adjoint error (1 mm and 0.01 rad standard deviation, seeded),
the tool one too, and the result is projected onto the declared relations
(:func:`casadical.project_onto_relations`): an actual robot that differs from its nominal
model by a few mm and tenths of a degree but keeps every relation exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from casadical.io import load_robot, save_robot
from casadical.kinematics.constraints import project_onto_relations
from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist

HERE = Path(__file__).resolve().parent


def perturbed(name: str, seed: int) -> None:
    nominal = load_robot(HERE / f"{name}_nominal.toml")
    rng = np.random.default_rng(seed)
    tw = nominal.twists.copy()
    for i in range(nominal.n):
        eta = np.r_[rng.normal(0, 1.0, 3), rng.normal(0, 0.01, 3)]
        tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
    tool = transform_from_twist(np.r_[rng.normal(0, 1.0, 3), rng.normal(0, 0.01, 3)]) @ nominal.tool
    actual = project_onto_relations(nominal.with_twists(tw).replace(tool=tool, name=f"{name} actual"))
    save_robot(
        actual,
        HERE / f"{name}_actual.toml",
        f"{name}: a perturbed actual model that keeps the nominal relations (seed {seed}).\n"
        "Written by problems/make_arm_robots.py.",
    )


def relaxed(name: str, seed: int) -> None:
    """The actual model with its relations broken by amounts like the paper's relax column
    (Table I: up to about 0.006 degree and 0.04 mm): a random Adjoint error of 0.015 mm and
    5e-5 rad per joint on top of the actual model, not projected back."""
    actual = load_robot(HERE / f"{name}_actual.toml")
    rng = np.random.default_rng(seed)
    tw = actual.twists.copy()
    for i in range(actual.n):
        eta = np.r_[rng.normal(0, 0.015, 3), rng.normal(0, 5e-5, 3)]
        tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
    save_robot(
        actual.with_twists(tw).replace(name=f"{name} relax"),
        HERE / f"{name}_relax.toml",
        f"{name}: the actual model with its relations broken like the paper's relax column (seed {seed}).\n"
        "Written by problems/make_arm_robots.py.",
    )


if __name__ == "__main__":
    import sys

    if "--relax-only" not in sys.argv:  # the actual models are recorded; rewrite them on request
        perturbed("ur5", 5)
        perturbed("panda", 7)
        perturbed("iiwa14", 11)
    for name, seed in (("ur5", 15), ("panda", 17), ("iiwa14", 21)):
        relaxed(name, seed)
