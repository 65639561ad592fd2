"""casadical: kinematic calibration of serial robots in product-of-exponentials form."""

from casadical.analysis.detection import detect_relations
from casadical.analysis.robust import Loss
from casadical.analysis.validation import Validation, holdout_split, validate
from casadical.analysis.verdict import VerdictOptions
from casadical.calibration import calibrate
from casadical.coordinates.modelset import independent_relations
from casadical.data.frames import registration, rigid_fit
from casadical.data.measurements import Measurements, NoiseModel, sample_configurations, simulate
from casadical.data.metrics import pose_errors, residual_stats
from casadical.errors import CalibrationError
from casadical.io import load_measurements, load_robot, save_measurements, save_robot
from casadical.io.measurements import ReadOptions
from casadical.kinematics.constraints import project_onto_relations
from casadical.kinematics.model import Joint, Relation, Robot, Target
from casadical.kinematics.relations import relation_errors
from casadical.result import Result, Solution
from casadical.unknowns import Unknowns
from casadical.version import __version__

__all__ = [
    "__version__",
    "CalibrationError",
    "Loss",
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
    "Unknowns",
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
