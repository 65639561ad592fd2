"""Write ``heavy6_actual.toml``: the 165 kg-class arm with geometric errors and joint
compliance under gravity, of the sizes measured on real arms of its class; and
``heavy6_rigid.toml``: the same geometry without the compliance (what the compliance
terms cost where there is none).

Run from the repository root: ``python problems/make_heavy_robot.py``. The geometry is
perturbed as the other arms' (``make_arm_robots.py``: a random Adjoint error of 1 mm and
0.01 rad per joint and on the tool, seeded, projected onto the relations). The compliance
is lumped masses on joints 2 and 3, each joint's stiffness times the masses it carries:
the upper arm's mass at the elbow (joint 3's axis point), the forearm and wrist at the
wrist centre (joint 5's), the tool and a 165 kg rated payload at the flange, with joint
stiffnesses that give joint 2 about 1.5 mrad and joint 3 about 0.7 mrad RMS over the
ranges (a real arm of this class: 1.7 mrad RMS on joint 2).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from casadical.io import load_robot, save_robot
from casadical.kinematics.compliance import Compliance, Term
from casadical.kinematics.constraints import project_onto_relations
from casadical.kinematics.lie import adjoint_from_transform, transform_from_twist

HERE = Path(__file__).resolve().parent

MASSES_KG = {"J3": 280.0, "J5": 120.0, "tool": 190.0}
"""Lumped masses: the upper arm at the elbow, forearm and wrist at the wrist centre, tool
and rated payload at the flange."""

STIFFNESS_NM_PER_RAD = {1: 3.5e6, 2: 4.5e6}
"""Joint stiffness of joints 2 and 3 (0-based keys), N m/rad."""


def heavy_actual(seed: int = 23) -> None:
    nominal = load_robot(HERE / "heavy6_nominal.toml")
    rng = np.random.default_rng(seed)
    tw = nominal.twists.copy()
    for i in range(nominal.n):
        eta = np.r_[rng.normal(0, 1.0, 3), rng.normal(0, 0.01, 3)]
        tw[i] = adjoint_from_transform(transform_from_twist(eta)) @ tw[i]
    tool = transform_from_twist(np.r_[rng.normal(0, 1.0, 3), rng.normal(0, 0.01, 3)]) @ nominal.tool
    geometry = project_onto_relations(nominal.with_twists(tw).replace(tool=tool, name="heavy6 actual"))
    terms, coefficients = [], []
    for j, k in STIFFNESS_NM_PER_RAD.items():
        for point, mass in MASSES_KG.items():
            if point.startswith("J") and int(point[1:]) - 1 <= j:
                continue  # a mass point before the joint loads it not
            terms.append(Term(j, point))
            coefficients.append(mass / k)
    actual = geometry.replace(compliance=Compliance(tuple(terms), np.array(coefficients)))
    save_robot(
        actual,
        HERE / "heavy6_actual.toml",
        f"heavy6: a perturbed actual model that keeps the nominal relations (seed {seed}) and deflects under\n"
        "gravity on joints 2 and 3 (lumped masses over joint stiffnesses).\n"
        "Written by problems/make_heavy_robot.py.",
    )
    save_robot(
        geometry.replace(name="heavy6 rigid"),
        HERE / "heavy6_rigid.toml",
        f"heavy6: the actual geometry of heavy6_actual.toml (seed {seed}) without its compliance.\n"
        "Written by problems/make_heavy_robot.py.",
    )


if __name__ == "__main__":
    heavy_actual()
