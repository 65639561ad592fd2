"""Write the paper's robots (Tables I and II) as model files, as the README's "The robots in problems/" describes.

Run from the repository root: ``python problems/make_paper_robots.py``. The printed
columns are kept in each file's ``[source]`` table; the strict actual models are the printed
columns projected onto their relations (:func:`casadical.project_onto_relations`), which
``tests/test_problems.py`` checks against the stored values.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from casadical.io.models import parse_robot, robot_to_toml
from casadical.kinematics.constraints import project_onto_relations

HERE = Path(__file__).resolve().parent
PI = math.pi

ROBOT6 = {
    "nominal": [
        (0, 0, 0, 0, 0, 1),
        (-450, 0, 150, 0, 1, 0),
        (-1020, 0, 150, 0, 1, 0),
        (0, 1170, 0, 1, 0, 0),
        (-1170, 0, 800, 0, 1, 0),
        (0, 1170, 0, 1, 0, 0),
    ],
    "strict": [
        (0, 0, 0, -0.0069, 0.0110, 0.9999),
        (-456.2702, 7.1714, 153.1302, 0.0120, 0.9998, -0.0109),
        (-1027.0507, 14.7527, 217.8679, 0.0120, 0.9998, -0.0109),
        (15.5054, 1203.4094, -7.6911, 0.9832, -0.0138, -0.1819),
        (-1057.6017, -44.4919, 873.1381, 0.0301, 0.9957, 0.0872),
        (21.0239, 1161.2066, -12.4274, 0.9922, -0.0193, -0.1228),
    ],
    "relax": [
        (0, 0, 0, -0.0069, 0.0110, 0.9999),
        (-456.2685, 7.1912, 153.1345, 0.0121, 0.9999, -0.0110),
        (-1027.06126, 14.7820, 217.8160, 0.0121, 0.9999, -0.0110),
        (15.4571, 1203.4096, -7.7516, 0.9832, -0.0138, -0.1819),
        (-1057.5397, -44.5567, 873.2099, 0.0301, 0.9957, 0.0873),
        (20.9662, 1161.2069, -12.4967, 0.9922, -0.0192, -0.1228),
    ],
}
ROBOT6_TOOL = {
    "nominal": (850, 0, 1170),
    "strict": (932.9693, 3.1212, 1067.1911),
    "relax": (932.9693, 3.1212, 1067.1911),
}
ROBOT6_RANGES = [(-PI, PI), (-PI / 2, PI / 2), (-PI / 2, PI / 2), (-PI, PI), (-PI / 2, PI / 2), (-PI, PI)]
ROBOT6_RELATIONS = [
    ("perpendicular", [1, 2]),
    ("parallel", [2, 3]),
    ("perpendicular", [3, 4]),
    ("perpendicular", [4, 5]),
    ("perpendicular", [5, 6]),
    ("concurrent", [4, 5, 6]),
]

SCARA = {
    "nominal": [(0, 0, 0, 0, 0, 1), (0, -225, 0, 0, 0, 1), (0, 0, 1, 0, 0, 0), (0, -350, 16 / (2 * PI), 0, 0, 1)],
    "strict": [
        (0, 0, 0, -0.0459, -0.0576, 0.9973),
        (16.1511, -225.8596, -12.2966, -0.0459, -0.0576, 0.9973),
        (-0.0459, -0.0576, 0.9973, 0, 0, 0),
        (38.9140, -343.9504, -15.4992, -0.0459, -0.0576, 0.9973),
    ],
    "relax": [
        (0, 0, 0, -0.0456, -0.0576, 0.9973),
        (16.1687, -225.8598, -12.2701, -0.0459, -0.0575, 0.9973),
        (-0.0458, -0.0576, 0.9973, 0, 0, 0),
        (38.9016, -343.9506, -15.5249, -0.0458, -0.0576, 0.9973),
    ],
}
SCARA_TOOL = {"nominal": (350, 0, 217), "strict": (337.2009, 27.3724, 237.0478), "relax": (337.2009, 27.3724, 237.0478)}
SCARA_RATIOS = {"nominal": (1 / 80, 1 / 50, 5 / 6, 1 / 11.4), "strict": (1 / 80.2, 1 / 49.9, 0.85, 1 / 11.27)}
SCARA_RATIOS["relax"] = SCARA_RATIOS["strict"]  # the relax column gives none: the strict ones
DEG = PI / 180
SCARA_RANGES = [(-130 * DEG, 130 * DEG), (-145 * DEG, 145 * DEG), (0, 150), (-360 * DEG, 360 * DEG)]
SCARA_RELATIONS = [("parallel", [1, 2, 3, 4])]


def _pitch(t: tuple[float, ...]) -> float:
    """The table gives no actual pitch: it is omega4 . v4 / |omega4|^2 of the strict column."""
    v, w = np.array(t[:3]), np.array(t[3:])
    return float(w @ v / (w @ w))


def _doc(name, twists, types, tool, ranges, relations, transmission=None):
    doc = {
        "name": name,
        "tool": {"translation": list(tool)},
        "joints": [
            {"type": k, "twist": list(map(float, t)), "range": list(r)} for k, t, r in zip(types, twists, ranges)
        ],
        "relations": [{"kind": k, "joints": j} for k, j in relations],
    }
    if transmission:
        doc["transmission"] = transmission
    return doc


def _source_table(printed, tool, extra=""):
    lines = ["", "# The column as printed in the paper (4 decimals; kept for reference and tests).", "[source]"]
    lines.append(
        "printed_twists = [" + ", ".join("[" + ", ".join(repr(float(x)) for x in t) + "]" for t in printed) + "]"
    )
    lines.append("printed_tool = [" + ", ".join(repr(float(x)) for x in tool) + "]")
    if extra:
        lines.append(extra)
    return "\n".join(lines) + "\n"


def main() -> None:
    for model in ("nominal", "strict", "relax"):
        printed = ROBOT6[model]
        doc = _doc(f"robot6 {model}", printed, ["revolute"] * 6, ROBOT6_TOOL[model], ROBOT6_RANGES, ROBOT6_RELATIONS)
        robot = parse_robot(doc, f"Table I {model}")
        if model == "strict":
            robot = project_onto_relations(robot, target=np.array(printed, dtype=float))
        text = robot_to_toml(
            robot,
            f"6-DoF robot of the paper, Table I, {model} column (see the README, 'The robots in problems/').\n"
            "Written by problems/make_paper_robots.py.",
        )
        (HERE / f"robot6_{model}.toml").write_text(text + _source_table(printed, ROBOT6_TOOL[model]))

    h_nominal = 16 / (2 * PI)
    h_actual = _pitch(SCARA["strict"][3])
    for model in ("nominal", "strict", "relax"):
        printed = SCARA[model]
        h = h_nominal if model == "nominal" else h_actual
        # eq. 46: the screw joint 4 becomes a revolute joint and a travel h r4 theta4 of joint 3
        t4 = np.array(printed[3], dtype=float)
        w = t4[3:] / np.linalg.norm(t4[3:])
        t4[:3] -= (t4[:3] @ w) * w
        twists = [printed[0], printed[1], printed[2], tuple(t4)]
        r = SCARA_RATIOS[model]
        trans = {"ratios": list(r), "coupling": [{"joint": 3, "motor": 4, "value": h * r[3]}]}
        doc = _doc(
            f"scara {model}",
            twists,
            ["revolute", "revolute", "prismatic", "revolute"],
            SCARA_TOOL[model],
            SCARA_RANGES,
            SCARA_RELATIONS,
            trans,
        )
        robot = parse_robot(doc, f"Table II {model}")
        if model == "strict":
            robot = project_onto_relations(robot, target=np.array(twists, dtype=float))
        text = robot_to_toml(
            robot,
            f"SCARA of the paper, Table II, {model} column (see the README, 'The robots in problems/').\n"
            "Joint 4's screw is decomposed (eq. 46): joint 3 travels r3 theta3 + h r4 theta4,\n"
            f"the coupling value is h * r4 with pitch h = {h!r} mm/rad.\n"
            "Written by problems/make_paper_robots.py.",
        )
        (HERE / f"scara_{model}.toml").write_text(
            text + _source_table(printed, SCARA_TOOL[model], f"pitch_mm_per_rad = {h!r}")
        )


if __name__ == "__main__":
    main()
