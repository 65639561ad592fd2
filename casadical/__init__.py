"""casadical: kinematic calibration of serial robots in product-of-exponentials form."""

from casadical.calibration import calibrate
from casadical.constraints import project_onto_relations
from casadical.detection import detect_relations
from casadical.errors import CalibrationError
from casadical.frames import registration, rigid_fit
from casadical.io import load_measurements, load_robot, save_measurements, save_robot
from casadical.io.measurements import ReadOptions
from casadical.measurements import Measurements, NoiseModel, sample_configurations, simulate
from casadical.metrics import pose_errors, residual_stats
from casadical.model import Joint, Relation, Robot, Target
from casadical.modelset import independent_relations
from casadical.relations import relation_errors
from casadical.result import Result, Solution
from casadical.validation import Validation, holdout_split, validate
from casadical.verdict import VerdictOptions

__version__ = "0.1.0"

__all__ = [
    "CalibrationError",
    "Result",
    "Solution",
    "VerdictOptions",
    "calibrate",
    "detect_relations",
    "independent_relations",
    "Joint",
    "Measurements",
    "NoiseModel",
    "ReadOptions",
    "Relation",
    "Robot",
    "Target",
    "Validation",
    "holdout_split",
    "registration",
    "rigid_fit",
    "validate",
    "load_measurements",
    "load_robot",
    "pose_errors",
    "project_onto_relations",
    "relation_errors",
    "residual_stats",
    "sample_configurations",
    "save_measurements",
    "save_robot",
    "simulate",
]
