"""Pose repeatability from repeated configurations (ISO 9283), and the noise it implies.

Rows that measure the same target at readings within
:data:`~casadical.data.measurements.REPEAT_TOLERANCE` are one configuration's repeats
(:func:`~casadical.data.measurements.groups_by_readings`). For each configuration with
``n >= 2`` repeats, ISO 9283's position repeatability is ``RP = l_mean + 3 s_l``: ``l_j``
the distance of repeat ``j`` from the repeats' barycentre, ``l_mean`` their mean and
``s_l`` their standard deviation (``n - 1``). The per-axis spread is pooled over the
configurations (``sum (x - x_mean)^2 / sum (n - 1)``), and its RMS over the axes is the
noise figure the repeats imply for one position component: what a calibration of that
robot can be judged against (``calibrate --noise-repeatability``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from casadical.data.measurements import Measurements, groups_by_readings
from casadical.errors import CalibrationError
from casadical.kinematics.lie import rotvec_from_rotation


@dataclass(frozen=True)
class TargetRepeatability:
    """One target's repeatability.

    Attributes
    ----------
    target : str
        Its name ("tool" for rows without one).
    configurations : int
        Configurations with at least two repeats.
    repeats : int
        Their rows.
    rp_mm : ndarray, shape (configurations,)
        ISO 9283 RP per configuration.
    std_mm : ndarray, shape (3,)
        Pooled per-axis standard deviation of the repeats about their barycentres.
    orientation_mrad : float or None
        Pooled RMS per axis of the orientation repeats' rotation vectors about their mean
        (rows with an orientation).
    """

    target: str
    configurations: int
    repeats: int
    rp_mm: NDArray[np.float64]
    std_mm: NDArray[np.float64]
    orientation_mrad: float | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "target": self.target,
            "configurations": self.configurations,
            "repeats": self.repeats,
            "rp_mm": {"median": float(np.median(self.rp_mm)), "max": float(self.rp_mm.max())},
            "std_mm": {"x": float(self.std_mm[0]), "y": float(self.std_mm[1]), "z": float(self.std_mm[2])},
            "orientation_mrad": self.orientation_mrad,
        }


@dataclass(frozen=True)
class Repeatability:
    """The repeatability of every target, and the noise figure the repeats imply.

    Attributes
    ----------
    targets : list of TargetRepeatability
    noise_position_mm : float
        The pooled per-axis spread's RMS over the axes and targets: one position
        component's noise.
    noise_orientation_rad : float or None
    """

    targets: list[TargetRepeatability]
    noise_position_mm: float
    noise_orientation_rad: float | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "targets": [t.as_dict() for t in self.targets],
            "noise_position_mm": self.noise_position_mm,
            "noise_orientation_rad": self.noise_orientation_rad,
        }

    def lines(self) -> list[str]:
        out = []
        for t in self.targets:
            s = t.std_mm
            line = (
                f"{t.target}: {t.configurations} configurations, {t.repeats} repeats: RP median "
                f"{np.median(t.rp_mm):.4g} mm, max {t.rp_mm.max():.4g} mm; spread per axis {s[0]:.3g}, {s[1]:.3g}, "
                f"{s[2]:.3g} mm"
            )
            if t.orientation_mrad is not None:
                line += f"; orientation {t.orientation_mrad:.3g} mrad"
            out.append(line)
        o = self.noise_orientation_rad
        out.append(
            f"noise the repeats imply: {self.noise_position_mm:.4g} mm per position component"
            + (f", {o:.3g} rad per orientation component" if o is not None else "")
            + " (calibrate --noise-repeatability uses it)"
        )
        return out


def repeatability(data: Measurements, rotational: tuple[bool, ...] | None = None) -> Repeatability:
    """:class:`Repeatability` of the data's repeated configurations (module docstring);
    a :class:`CalibrationError` when no configuration is repeated."""
    groups = groups_by_readings(data, rotational=rotational)
    count = np.bincount(groups)
    out, sq, dof, osq, odof = [], 0.0, 0, 0.0, 0
    names = list(data.target_names) + ["tool"]
    for t in np.unique(data.target):
        rp, sums, n_cfg, n_rows, o_sum, o_dof = [], np.zeros(3), 0, 0, 0.0, 0
        for g in np.unique(groups[data.target == t]):
            rows = np.flatnonzero(groups == g)
            if count[g] < 2:
                continue
            x = data.position[rows]
            d = x - x.mean(axis=0)
            l = np.linalg.norm(d, axis=1)
            rp.append(l.mean() + 3 * l.std(ddof=1))
            sums += np.sum(d * d, axis=0)
            n_cfg += 1
            n_rows += rows.size
            oriented = rows[data.has_orientation[rows]]
            if oriented.size >= 2:
                R0 = data.rotation[oriented[0]]
                w = rotvec_from_rotation(np.swapaxes(R0, 0, 1) @ data.rotation[oriented])
                dw = w - w.mean(axis=0)
                o_sum += float(np.sum(dw * dw))
                o_dof += 3 * (oriented.size - 1)
        if not n_cfg:
            continue
        std = np.sqrt(sums / (n_rows - n_cfg))
        out.append(
            TargetRepeatability(
                names[t], n_cfg, n_rows, np.array(rp), std, 1e3 * np.sqrt(o_sum / o_dof) if o_dof else None
            )
        )
        sq += float(np.sum(sums))
        dof += 3 * (n_rows - n_cfg)
        osq += o_sum
        odof += o_dof
    if not out:
        raise CalibrationError(
            "repeatability: no configuration is measured twice (the same target, readings within 0.001 rad)"
        )
    return Repeatability(out, float(np.sqrt(sq / dof)), float(np.sqrt(osq / odof)) if odof else None)
