"""Calibration methods, one module each, every one ``solve(problem, options) -> Result``.

:data:`REGISTRY` maps a method's name to its module's ``solve``; adding a method is one
new module and one line here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from casadical.methods import constrained, free, projection
from casadical.problem import Problem
from casadical.result import Result

REGISTRY: dict[str, Callable[..., Result]] = {
    "free": free.solve,
    "constrained": constrained.solve,
    "projection": projection.solve,
}


def register(name: str, solve: Callable[[Problem, Any], Result]) -> None:
    """Add a method to the registry (the explicit method registers itself lazily)."""
    REGISTRY[name] = solve
