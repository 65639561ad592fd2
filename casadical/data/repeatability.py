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

One blunder group (a repeat that measured something else) must not decide the spread:
:func:`robust_spread` pools the configurations' sums of squares leaving out those whose own
spread stands out from the others' (an F test per configuration, Bonferroni over them, at
:data:`BLUNDER_ALPHA`), and names them. The same pooling decides the calibration's repeat
test (:func:`casadical.calibration.calibrate`), so that ``--noise-repeatability`` passes its
own test on data whose repeats are the noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from casadical.data.measurements import Measurements, groups_by_readings
from casadical.errors import CalibrationError
from casadical.kinematics.lie import rotvec_from_rotation

BLUNDER_ALPHA = 1e-3
"""Family-wise level at which a configuration's repeats are named as a blunder group."""

COPY_SPREAD = 1e-6
"""A spread below this, per component (a millionth of the stated noise in a calibration's
units, a nanometre in a repeatability report's mm), is rounding: repeats that are copies of
one another (a file passed twice), whose spreads differ by rounding alone, are no blunders."""


def robust_spread(
    ss: NDArray[np.float64], dof: NDArray[np.float64], alpha: float = BLUNDER_ALPHA
) -> tuple[float, NDArray[np.bool_]]:
    """The pooled variance of groups with sums of squares ``ss`` on ``dof`` degrees of
    freedom each, without the groups whose variance stands out from the rest's (F test,
    Bonferroni-adjusted over the groups, iterated until the set settles); and those
    groups' mask. Groups with no degree of freedom take no part."""
    from scipy.special import fdtrc

    dof = np.asarray(dof, float)
    # the rounding of exact copies is no spread (their ratios to one another are noise of 1e-30)
    ss = np.maximum(np.asarray(ss, float), COPY_SPREAD**2 * dof)
    live = dof > 0
    out = np.zeros(ss.size, bool)
    G = int(live.sum())
    if G == 0:
        return 1.0, out
    for _ in range(10):
        keep = live & ~out
        rest_ss, rest_dof = ss[keep].sum(), dof[keep].sum()
        if rest_dof <= 0:
            break
        pooled = rest_ss / rest_dof
        # each group against the others (leave-one-out), so a blunder does not hide itself
        others_ss = rest_ss - np.where(keep, ss, 0.0)
        others_dof = rest_dof - np.where(keep, dof, 0.0)
        ratio = (ss / np.maximum(dof, 1e-300)) / np.maximum(others_ss / np.maximum(others_dof, 1e-300), 1e-300)
        p = np.where(live & (others_dof > 0), fdtrc(np.maximum(dof, 1e-300), np.maximum(others_dof, 1e-300), ratio), 1)
        new = live & (p * G < alpha)
        if np.array_equal(new, out):
            break
        out = new
    keep = live & ~out
    pooled = float(ss[keep].sum() / dof[keep].sum()) if dof[keep].sum() > 0 else float(ss[live].sum() / dof[live].sum())
    return pooled, out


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
    blunders : list of list of int
        Configurations (their rows, 0-based) whose repeats spread far beyond the others'
        (:func:`robust_spread`): left out of the figures, named.
    """

    targets: list[TargetRepeatability]
    noise_position_mm: float
    noise_orientation_rad: float | None
    blunders: list[list[int]] = field(default_factory=list)

    @property
    def rp_mm(self) -> dict[str, float]:
        """The robot's RP: the median and the largest over every target's configurations."""
        rp = np.concatenate([t.rp_mm for t in self.targets])
        return {"median": float(np.median(rp)), "max": float(rp.max())}

    def as_dict(self) -> dict[str, Any]:
        return {
            "rp_mm": self.rp_mm | {"per_target": {t.target: float(np.median(t.rp_mm)) for t in self.targets}},
            "targets": [t.as_dict() for t in self.targets],
            "noise_position_mm": self.noise_position_mm,
            "noise_orientation_rad": self.noise_orientation_rad,
            "blunders": [list(b) for b in self.blunders],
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
        rp = self.rp_mm
        out.insert(0, f"robot: RP median {rp['median']:.4g} mm, max {rp['max']:.4g} mm over every target")
        for rows in self.blunders:
            shown = ", ".join(map(str, rows[:8])) + (" ..." if len(rows) > 8 else "")
            out.append(
                f"left out: rows {shown} (0-based), one configuration whose repeats spread far beyond the others'"
            )
        return out


def repeatability(data: Measurements, rotational: tuple[bool, ...] | None = None) -> Repeatability:
    """:class:`Repeatability` of the data's repeated configurations (module docstring);
    a :class:`CalibrationError` when no configuration is repeated. Configurations whose
    repeats spread far beyond the others' (:func:`robust_spread`) are left out of the
    spread and the RP figures, and named (:attr:`Repeatability.blunders`)."""
    groups = groups_by_readings(data, rotational=rotational)
    count = np.bincount(groups)
    out, sq, dof, osq, odof = [], 0.0, 0, 0.0, 0
    blunders: list[list[int]] = []
    names = list(data.target_names) + ["tool"]
    for t in np.unique(data.target):
        cfg = [g for g in np.unique(groups[data.target == t]) if count[g] >= 2]
        if not cfg:
            continue
        parts = []
        for g in cfg:
            rows = np.flatnonzero(groups == g)
            d = data.position[rows] - data.position[rows].mean(axis=0)
            parts.append((rows, d))
        ss = np.array([float(np.sum(d * d)) for _, d in parts])
        df = np.array([3.0 * (rows.size - 1) for rows, _ in parts])
        _, bad = robust_spread(ss, df)
        blunders += [[int(r) for r in parts[i][0]] for i in np.flatnonzero(bad)]
        rp, sums, n_cfg, n_rows, o_sum, o_dof = [], np.zeros(3), 0, 0, 0.0, 0
        for i, (rows, d) in enumerate(parts):
            if bad[i]:
                continue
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
    return Repeatability(out, float(np.sqrt(sq / dof)), float(np.sqrt(osq / odof)) if odof else None, blunders)
