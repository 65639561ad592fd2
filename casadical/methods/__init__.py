"""Calibration methods, one module each, every one ``solve(problem, options) -> Solution``.

:data:`REGISTRY` maps a method's name to its module's ``solve``; adding a method is one
new module and one line here, and the tests run every registered method through the same
cases.
"""

from __future__ import annotations

from collections.abc import Callable

from casadical.methods import constrained, explicit, free, projection
from casadical.result import Solution

REGISTRY: dict[str, Callable[..., Solution]] = {
    "free": free.solve,
    "constrained": constrained.solve,
    "projection": projection.solve,
    "explicit": explicit.solve,
}

KEEPS_RELATIONS: dict[str, bool] = {"free": False, "constrained": True, "projection": True, "explicit": True}
"""Whether a method keeps the problem's relations (the verdict then tests them)."""
