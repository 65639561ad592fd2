"""Calibration methods, one module each, every one ``solve(problem, options) -> Solution``.

:data:`REGISTRY` holds each method's record: its ``solve``, its options class, whether it
keeps the problem's relations, and which optional unknowns it can solve for. Adding a
method is one new module and one record here; :func:`casadical.calibrate` checks options
and capabilities against the record before any work, and the tests run every registered
method through the same cases.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from casadical.errors import CalibrationError
from casadical.methods import constrained, explicit, free, projection
from casadical.methods.explicit import ExplicitOptions
from casadical.methods.lm import Options
from casadical.methods.projection import ProjectionOptions
from casadical.problem import Problem
from casadical.result import Solution
from casadical.unknowns import Unknowns


@dataclass(frozen=True)
class Method:
    """A calibration method's record.

    Attributes
    ----------
    name : str
    solve : callable
        ``solve(problem, options=None) -> Solution``.
    options : type
        The class of its options (``None`` means the defaults).
    keeps_relations : bool
        It keeps the problem's relations (the verdict then tests them against a free fit).
    needs_relations : bool
        It cannot run without a relation to keep.
    calibrates : frozenset of str
        The optional unknowns (:data:`casadical.unknowns.Unknowns.FLAGS`) it can solve for.
    least_squares : bool
        Its answer is a least-squares optimum of its model set (so it has a covariance).
    contacts : bool
        It takes contact rows (planes, spheres, points: :mod:`casadical.data.instruments`),
        their instruments' geometry eliminated from its steps.
    holds_axes : bool
        It holds a joint axis' direction named in the problem's hold (``Ji.rot_n1``,
        ``Ji.rot_n2``: a step basis' coordinates; the explicit method's variables are the
        axes' directions themselves).
    watched : bool
        Its solver asks a stopping rule after every accepted step (its options are
        :class:`~casadical.methods.lm.Options`, ``stop_when``): the front end stops a walk
        along a loose axis' valley there (:class:`~casadical.analysis.gate.LooseAxisWatch`).
    """

    name: str
    solve: Callable[..., Solution]
    options: type
    keeps_relations: bool
    needs_relations: bool
    calibrates: frozenset[str]
    least_squares: bool = True
    contacts: bool = True
    holds_axes: bool = True

    @property
    def watched(self) -> bool:
        return issubclass(self.options, Options)

    def __call__(self, problem: Problem, options: Any = None) -> Solution:
        """``solve(problem, options)``."""
        return self.solve(problem) if options is None else self.solve(problem, options)

    def check(self, unknowns: Unknowns, options: Any, contacts: bool = False) -> None:
        """Raise :class:`CalibrationError` for options of another method, an unknown this
        method cannot solve for, or contact rows (``contacts``) it does not take."""
        if contacts and not self.contacts:
            able = [m.name for m in REGISTRY.values() if m.contacts]
            raise CalibrationError(
                f"method {self.name}: it does not take contact rows (planes, spheres, points) yet; methods that "
                f"do: {', '.join(able)}"
            )
        if options is not None and not isinstance(options, self.options):
            raise CalibrationError(
                f"options: the {self.name} method takes {self.options.__name__}, got {type(options).__name__}"
            )
        for flag in unknowns.flags:
            if flag not in self.calibrates:
                able = [m.name for m in REGISTRY.values() if flag in m.calibrates]
                raise CalibrationError(
                    f"unknowns.{flag}: the {self.name} method does not calibrate it "
                    f"(methods that do: {', '.join(able)})"
                )


_GEOMETRY = frozenset({"ratios", "couplings", "screw_pitch", "compliance"})

REGISTRY: dict[str, Method] = {
    "free": Method("free", free.solve, Options, False, False, _GEOMETRY | {"offsets"}),
    "constrained": Method("constrained", constrained.solve, Options, True, True, _GEOMETRY),
    "projection": Method("projection", projection.solve, ProjectionOptions, True, True, _GEOMETRY, False),
    "explicit": Method("explicit", explicit.solve, ExplicitOptions, True, False, _GEOMETRY, holds_axes=False),
}


def method(name: str) -> Method:
    """The record of a method by name; an unknown name is a :class:`CalibrationError`."""
    if name not in REGISTRY:
        raise CalibrationError(f"method: unknown method {name!r} (expected one of: {', '.join(REGISTRY)})")
    return REGISTRY[name]
