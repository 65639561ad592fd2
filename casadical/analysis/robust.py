"""Robust losses by iteratively reweighted least squares (IRLS).

The loss ``rho`` is scipy.optimize.least_squares' (same names, same meaning), applied to
each measured row: with ``s`` the row's squared weighted residual divided by its number of
components (so ``s = 1`` is one standard deviation per component) and ``C`` the scale in
units of the noise, a row costs ``C^2 rho(s / C^2)`` times its components. A stationary
point of that cost is a weighted least-squares fit with row weights ``rho'(s / C^2)``;
IRLS alternates the weights and the fit until the weights settle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.errors import CalibrationError

LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")

DOWNWEIGHTED = 0.5
"""A row whose final weight is below this counts as down-weighted: it is listed, and the
fit test leaves it out."""

MAX_SET_ASIDE = 0.1
"""Largest fraction of the rows a robust fit may down-weight and still be ``ok``: blunders
are a few rows; more is a model the data do not fit."""


def loss_derivative(loss: str) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """``rho'(z)`` of a named loss (``rho(z) = z`` for ``linear``)."""
    if loss == "linear":
        return np.ones_like
    if loss == "huber":
        return lambda z: np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "soft_l1":
        return lambda z: 1.0 / np.sqrt(1.0 + z)
    if loss == "cauchy":
        return lambda z: 1.0 / (1.0 + z)
    if loss == "arctan":
        return lambda z: 1.0 / (1.0 + z * z)
    raise CalibrationError(f"loss: unknown loss {loss!r} (expected one of: {', '.join(LOSSES)})")


def row_weights(
    residuals: NDArray[np.float64], components: NDArray[np.int_], loss: str, scale: float
) -> NDArray[np.float64]:
    """IRLS weights of the rows.

    Parameters
    ----------
    residuals : ndarray, shape (N, 6)
        Weighted (unit-noise) residuals of each row, zero where not measured.
    components : ndarray of int, shape (N,)
        Measured components per row (3 for a point, 6 for a pose).
    loss : str
    scale : float
        ``C``, in units of the noise.
    """
    if not np.isfinite(scale) or scale <= 0:
        raise CalibrationError(f"loss scale: expected a number > 0, got {scale}")
    s = np.sum(residuals * residuals, axis=1) / components
    return loss_derivative(loss)(s / scale**2)


@dataclass(frozen=True)
class Loss:
    """A robust loss and its scale: ``name`` one of :data:`LOSSES` (``"linear"``: least
    squares), ``scale`` the scale ``C`` in units of the stated noise."""

    name: str = "linear"
    scale: float = 3.0

    def __post_init__(self) -> None:
        loss_derivative(self.name)  # an unknown name is bad input, before any work
        if isinstance(self.scale, bool) or not isinstance(self.scale, (int, float)) or not np.isfinite(self.scale):
            raise CalibrationError(f"loss scale: expected a number > 0, got {self.scale!r}")
        if self.scale <= 0:
            raise CalibrationError(f"loss scale: expected a number > 0, got {self.scale}")

    @staticmethod
    def of(loss: str | Loss) -> Loss:
        """A :class:`Loss` from a name (at the default scale) or a Loss."""
        return loss if isinstance(loss, Loss) else Loss(loss)

    @property
    def robust(self) -> bool:
        """True for any loss but least squares."""
        return self.name != "linear"

    def weights(self, residuals: NDArray[np.float64], components: NDArray[np.int_]) -> NDArray[np.float64]:
        """:func:`row_weights` of this loss."""
        return row_weights(residuals, components, self.name, self.scale)
