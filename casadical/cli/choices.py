"""The choices and limits the command line offers, as plain constants: the parser needs
them before any numerics are imported. Each equals the library's own (``tests/test_cli.py``
checks it): the method registry, the robust losses, the design criteria, the default
accuracy, the optional unknowns, the row limit and the position units."""

from __future__ import annotations

METHODS = ("free", "constrained", "projection", "explicit")
"""``casadical.methods.REGISTRY``'s names."""

LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")
"""``casadical.analysis.robust.LOSSES``."""

CRITERIA = ("d", "a", "e", "o1", "metric")
"""``casadical.design.CRITERIA``."""

ACCURACY_SIGMAS = 10.0
"""``casadical.analysis.precision.ACCURACY_SIGMAS``."""

UNKNOWN_FLAGS = ("ratios", "couplings", "screw_pitch", "offsets", "compliance")
"""``casadical.unknowns.Unknowns.FLAGS``."""

MAX_POSES = 1_000_000
"""``casadical.io.measurements.MAX_POSES``."""

POSITION_UNITS = ("mm", "m", "cm", "um", "in")
"""``casadical.data.measurements.POSITION_UNITS``' keys."""
