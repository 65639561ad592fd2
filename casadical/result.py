"""The one result type every calibration method returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from casadical.model import Robot


@dataclass(frozen=True, eq=False)
class Result:
    """Outcome of a calibration.

    Attributes
    ----------
    method : str
    robot : Robot
        The calibrated model (saves like any other with :func:`casadical.save_robot`).
    converged : bool
        True only when a stopping rule on step size or cost decrease was met.
    status : str
        Short machine-readable status (``"converged"``, ``"max_iterations"``, IPOPT's
        return status, ...).
    message : str
        What happened, in words.
    iterations : int
    cost_initial, cost_final : float
        ``0.5 * sum |r|^2`` of the weighted residuals at the start and the end.
    residual_position_mm, residual_orientation_rad : ndarray, shape (N,)
        Per-pose residual norms at the end (orientation NaN for position-only poses).
    max_relation_violation : float
        Largest error of the declared relations at the end: the largest angle (rad) or
        distance (mm), whichever is larger.
    time_s : float
        Wall time of the solve.
    covariance : ndarray, shape (k, k)
        Covariance of the identified parameters (in ``parameter_names``' directions),
        ``(J^T J)^+`` of the weighted Jacobian at the solution.
    parameter_names : list of str
    multipliers : dict of str to float
        Lagrange multipliers of the relation constraints (explicit method only).
    """

    method: str
    robot: Robot
    converged: bool
    status: str
    message: str
    iterations: int
    cost_initial: float
    cost_final: float
    residual_position_mm: NDArray[np.float64]
    residual_orientation_rad: NDArray[np.float64]
    max_relation_violation: float
    time_s: float
    covariance: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    parameter_names: list[str] = field(default_factory=list)
    multipliers: dict[str, float] = field(default_factory=dict)

    def _finite(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        return x[np.isfinite(x)]

    @property
    def rms_position_mm(self) -> float:
        """RMS of the per-pose position residuals."""
        return float(np.sqrt(np.mean(self.residual_position_mm**2)))

    @property
    def max_position_mm(self) -> float:
        """Largest per-pose position residual."""
        return float(np.max(self.residual_position_mm))

    @property
    def rms_orientation_rad(self) -> float:
        """RMS of the per-pose orientation residuals (poses with an orientation)."""
        o = self._finite(self.residual_orientation_rad)
        return float(np.sqrt(np.mean(o**2))) if o.size else 0.0

    @property
    def max_orientation_rad(self) -> float:
        """Largest per-pose orientation residual."""
        o = self._finite(self.residual_orientation_rad)
        return float(o.max()) if o.size else 0.0

    @property
    def standard_deviations(self) -> dict[str, float]:
        """Standard deviation of each identified parameter."""
        return dict(zip(self.parameter_names, np.sqrt(np.clip(np.diag(self.covariance), 0, None)).tolist()))

    def summary(self) -> dict[str, Any]:
        """The JSON-ready summary that ``casadical calibrate --json`` prints."""
        return {
            "method": self.method,
            "converged": self.converged,
            "status": self.status,
            "message": self.message,
            "iterations": self.iterations,
            "cost_initial": self.cost_initial,
            "cost_final": self.cost_final,
            "rms_position_mm": self.rms_position_mm,
            "max_position_mm": self.max_position_mm,
            "rms_orientation_rad": self.rms_orientation_rad,
            "max_orientation_rad": self.max_orientation_rad,
            "max_relation_violation": self.max_relation_violation,
            "time_s": self.time_s,
            "parameters": len(self.parameter_names),
            "multipliers": self.multipliers,
        }
