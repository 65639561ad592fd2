"""File formats: model files (TOML) and measurement files (CSV). The only code that
touches files."""

from casadical.io.measurements import load_measurements, save_measurements
from casadical.io.models import RelationWarning, load_robot, robot_to_toml, save_robot

__all__ = [
    "RelationWarning",
    "load_measurements",
    "load_robot",
    "robot_to_toml",
    "save_measurements",
    "save_robot",
]
