"""The ``[compliance]`` table of a model file: joint deflection under gravity.

.. code-block:: toml

    [compliance]
    gravity = [0, 0, -1]          # unit direction in the base frame (default -z)
    payload_point = [0, 0, 120]   # the payload's centre of mass in the tool frame ([units])
    terms = [                     # or terms = "lumped": the default lumped model, zeros
      { joint = 2, point = "tool", coefficient = 2.1e-5 },
      { joint = 2, point = "J3", coefficient = 0.8e-5 },
      { joint = 3, point = "tool" },
    ]

``joint`` is 1-based; ``point`` is ``J<m>`` (the axis point of a rotational joint beyond),
``tool`` or ``payload``; ``coefficient`` (default 0) is in rad per N m (mm per N for a
prismatic joint) whatever ``[units]`` say.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from casadical.errors import CalibrationError
from casadical.io.reader import MAX_LENGTH_MM, Reader
from casadical.kinematics.compliance import Compliance, Term, default_compliance
from casadical.kinematics.model import Robot


def read_compliance(rd: Reader, doc: Any, robot: Robot, L: float) -> Compliance:
    """``[compliance]`` of a model file, checked against the robot."""
    table = rd.table(doc, "compliance")
    rd.keys(table, "compliance", {"gravity", "payload_point", "terms"})
    gravity = rd.vector(table.get("gravity", [0.0, 0.0, -1.0]), "compliance.gravity", 3)
    if np.linalg.norm(gravity) == 0:
        raise rd.fail("compliance.gravity", "expected a non-zero direction")
    point = rd.vector(table.get("payload_point", [0.0, 0.0, 0.0]), "compliance.payload_point", 3) * L
    if np.abs(point).max() > MAX_LENGTH_MM:
        raise rd.fail("compliance.payload_point", f"beyond {MAX_LENGTH_MM:g} mm")
    items = table.get("terms", [])
    if items == "lumped":
        c = default_compliance(robot.twists, robot.rotational, robot.tool, robot.ranges, gravity)
        return c.replace(payload_point=point)
    if not isinstance(items, list):
        raise rd.fail("compliance.terms", 'expected an array of {joint, point, coefficient} tables or "lumped"')
    terms, coefficients = [], []
    for k, item in enumerate(items):
        key = f"compliance.terms[{k}]"
        t = rd.table(item, key)
        rd.keys(t, key, {"joint", "point", "coefficient"})
        if "joint" not in t or "point" not in t:
            raise rd.fail(key, "expected joint and point")
        joint = rd.integer(t["joint"], f"{key}.joint")
        if not 1 <= joint <= robot.n:
            raise rd.fail(f"{key}.joint", f"expected 1 to {robot.n}, got {joint}")
        terms.append(Term(joint - 1, rd.string(t["point"], f"{key}.point")))
        coefficients.append(rd.number(t.get("coefficient", 0.0), f"{key}.coefficient"))
    try:
        c = Compliance(tuple(terms), np.array(coefficients), gravity, point)
        c.check(robot.rotational)
    except CalibrationError as e:
        raise CalibrationError(f"{rd.source}: {e}") from None
    return c


def compliance_document(robot: Robot) -> dict[str, Any]:
    """``{"compliance": ...}`` for a robot with a compliance (mm), else empty."""
    c = robot.compliance
    if c is None:
        return {}
    return {
        "compliance": {
            "gravity": c.gravity.tolist(),
            "payload_point": c.payload_point.tolist(),
            "terms": [
                {"joint": t.joint + 1, "point": t.point, "coefficient": float(v)}
                for t, v in zip(c.terms, c.coefficients)
            ],
        }
    }
