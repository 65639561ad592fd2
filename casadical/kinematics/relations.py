"""Joint relations measured: how far a robot's geometry is from its relations and from
valid joints, in rad and mm (:func:`relation_errors`, :func:`joint_errors`), and each
relation as a smooth residual vector (:func:`relation_rows`). The set of robots that keep
a relation set is :mod:`casadical.kinematics.constraints`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from casadical.errors import CalibrationError
from casadical.kinematics.lie import cross, normals_of
from casadical.kinematics.model import Relation, Robot

# --------------------------------------------------------------------------- measurement


@dataclass(frozen=True)
class RelationError:
    """How far a robot is from keeping one relation."""

    relation: Relation
    angle_rad: float
    distance_mm: float

    def broken(self, tolerance: tuple[float, float]) -> bool:
        """True when the angle or the distance exceeds its tolerance."""
        return self.angle_rad > tolerance[0] or self.distance_mm > tolerance[1]


def _unit(d: NDArray[np.float64]) -> NDArray[np.float64]:
    return d / np.linalg.norm(d)


def _parallel_angle(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    c = abs(float(np.dot(_unit(a), _unit(b))))
    s = float(np.linalg.norm(cross(_unit(a), _unit(b))))
    return float(np.arctan2(s, c))


def _line(robot: Robot, j: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Unit direction and the point nearest the origin of a rotational joint's axis."""
    joint = robot.joints[j]
    w = joint.direction
    m = joint.moment
    return _unit(w), cross(w, m) / np.dot(w, w)


def _line_distance(robot: Robot, i: int, j: int) -> float:
    (wi, pi), (wj, pj) = _line(robot, i), _line(robot, j)
    n = cross(wi, wj)
    if np.linalg.norm(n) < 1e-9:  # parallel lines: distance between them
        d = pj - pi
        return float(np.linalg.norm(d - np.dot(d, wi) * wi))
    return float(abs(np.dot(pj - pi, n)) / np.linalg.norm(n))


def common_point(robot: Robot, joints: Sequence[int]) -> NDArray[np.float64]:
    """The point with the least summed squared distance to the axes of ``joints``; for
    parallel axes (coaxial ones share every point of their line) the one of those nearest
    the origin."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for j in joints:
        w, p = _line(robot, j)
        P = np.eye(3) - np.outer(w, w)
        A += P
        b += P @ p
    ev = np.linalg.eigvalsh(A)
    if ev[0] > 1e-9 * ev[-1]:
        return np.linalg.solve(A, b)
    return np.linalg.lstsq(A, b, rcond=1e-9)[0]  # parallel axes: no single nearest point


def relation_errors(robot: Robot, relations: Sequence[Relation] | None = None) -> list[RelationError]:
    """Angle (rad) and distance (mm) by which each relation is broken.

    parallel / coaxial: largest angle between the first axis and the others (sign-free),
    coaxial also the largest distance between the lines; perpendicular: ``|90 deg - angle|``;
    intersecting: the length of the common perpendicular; concurrent: the largest distance
    from the axes to their least-squares common point.
    """
    out = []
    for rel in robot.relations if relations is None else relations:
        js = rel.joints
        d = [robot.joints[j].direction for j in js]
        angle, dist = 0.0, 0.0
        if rel.kind in ("parallel", "coaxial"):
            angle = max(_parallel_angle(d[0], x) for x in d[1:])
            if rel.kind == "coaxial":
                rot = [j for j in js if robot.joints[j].rotational]
                dist = max((_line_distance(robot, rot[0], j) for j in rot[1:]), default=0.0)
        elif rel.kind == "perpendicular":
            c = float(np.dot(_unit(d[0]), _unit(d[1])))
            angle = float(abs(np.arcsin(np.clip(c, -1, 1))))
        elif rel.kind == "intersecting":
            dist = _line_distance(robot, js[0], js[1])
        elif rel.kind == "concurrent":
            c = common_point(robot, js)
            dist = 0.0
            for j in js:
                w, p = _line(robot, j)
                r = c - p
                dist = max(dist, float(np.linalg.norm(r - np.dot(r, w) * w)))
        out.append(RelationError(rel, angle, dist))
    return out


def relation_rows(robot: Robot, relation: Relation):
    """The relation as a smooth residual vector of the joint twists, zero where it holds:
    a function of twists (n, 6) that :mod:`casadical.analysis.verdict` differentiates for its Wald
    test. One row per condition: perpendicular 1 (cosine), parallel 2 per extra axis (the
    cross product on two normals of the first axis, fixed at ``robot``), coaxial also the
    lines' offset on those normals, intersecting 1 (the signed distance of the lines),
    concurrent ``2k`` rows of rank ``2k - 3`` (each axis' distance from the axes'
    least-squares common point, on two normals of the axis fixed at ``robot``: well posed
    also where two of the axes are parallel, as an iiwa's axes 1 and 3 at home). The
    function also takes a batch of twist sets, (..., n, 6), and returns (..., rows)."""
    js = relation.joints
    rot = [j.rotational for j in robot.joints]
    pitch = [j.pitch for j in robot.joints]
    first = robot.joints[js[0]].direction
    u = np.array(normals_of(first / np.linalg.norm(first)))  # (2, 3), fixed
    normals = {j: np.array(normals_of(_unit(robot.joints[j].direction))) for j in js}

    # every helper takes twists of shape (..., n, 6): the Wald test differences them in one batch
    def direction(tw: NDArray[np.float64], j: int) -> NDArray[np.float64]:
        d = tw[..., j, 3:] if rot[j] else tw[..., j, :3]
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def point(tw: NDArray[np.float64], j: int) -> NDArray[np.float64]:
        w = tw[..., j, 3:]
        return cross(w, tw[..., j, :3] - pitch[j] * w) / np.sum(w * w, -1, keepdims=True)

    def dot(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.sum(a * b, -1, keepdims=True)

    def meet(tw: NDArray[np.float64], a: int, b: int) -> NDArray[np.float64]:
        n = cross(direction(tw, a), direction(tw, b))
        return dot(point(tw, b) - point(tw, a), n) / np.linalg.norm(n, axis=-1, keepdims=True)

    def rows(tw: NDArray[np.float64]) -> NDArray[np.float64]:
        out: list[NDArray[np.float64]] = []
        if relation.kind == "perpendicular":
            out.append(dot(direction(tw, js[0]), direction(tw, js[1])))
        elif relation.kind in ("parallel", "coaxial"):
            d0 = direction(tw, js[0])
            for j in js[1:]:
                out.append(cross(d0, direction(tw, j)) @ u.T)
            if relation.kind == "coaxial":
                r = [j for j in js if rot[j]]
                for j in r[1:]:
                    out.append((point(tw, j) - point(tw, r[0])) @ u.T)
        elif relation.kind == "intersecting":
            out.append(meet(tw, js[0], js[1]))
        elif relation.kind == "concurrent":
            A = np.zeros(tw.shape[:-2] + (3, 3))
            b = np.zeros(tw.shape[:-2] + (3,))
            for j in js:
                d = direction(tw, j)
                P = np.eye(3) - d[..., :, None] * d[..., None, :]
                A += P
                b += (P @ point(tw, j)[..., None])[..., 0]
            c = np.linalg.solve(A, b[..., None])[..., 0]
            for j in js:
                d = direction(tw, j)
                r = c - point(tw, j)
                out.append((r - dot(r, d) * d) @ normals[j].T)
        return np.concatenate(out, -1)

    return rows


def relation_rank(robot: Robot, relation: Relation) -> int:
    """How many independent conditions :func:`relation_rows` holds: the codimension of the
    relation (perpendicular and intersecting 1, parallel 2 per extra axis, coaxial also 2
    per extra rotational axis, concurrent ``2k - 3``)."""
    js = relation.joints
    k = len(js)
    if relation.kind in ("perpendicular", "intersecting"):
        return 1
    if relation.kind == "parallel":
        return 2 * (k - 1)
    if relation.kind == "coaxial":
        r = sum(robot.joints[j].rotational for j in js)
        return 2 * (k - 1) + 2 * max(r - 1, 0)
    return 2 * k - 3


@dataclass(frozen=True)
class JointError:
    """How far one joint's twist is from a valid joint of its type."""

    joint: int
    norm_error: float  # | |direction| - 1 |
    pitch_error_mm: float  # |omega.v - h| (rotational) or |omega| * 1000 mm (prismatic)


def joint_errors(robot: Robot) -> list[JointError]:
    """Unit-norm and pitch errors of every joint."""
    out = []
    for i, j in enumerate(robot.joints):
        v, w = j.twist[:3], j.twist[3:]
        if j.rotational:
            out.append(JointError(i, abs(np.linalg.norm(w) - 1), abs(np.dot(w, v) - j.pitch)))
        else:
            out.append(JointError(i, abs(np.linalg.norm(v) - 1), float(np.linalg.norm(w)) * 1000.0))
    return out


def validate_relations(robot: Robot, where: str = "relations") -> None:
    """Raise :class:`CalibrationError` for a relation that cannot apply to its joints."""
    n = robot.n
    for k, rel in enumerate(robot.relations):
        key = f"{where}[{k}] {rel.label()}"
        for j in rel.joints:
            if not 0 <= j < n:
                raise CalibrationError(f"{key}: joint {j + 1} does not exist (the robot has {n})")
        if len(set(rel.joints)) != len(rel.joints):
            raise CalibrationError(f"{key}: a joint is named twice")
        if rel.kind in ("intersecting", "concurrent", "coaxial"):
            for j in rel.joints:
                if not robot.joints[j].rotational:
                    hint = " (use parallel for its direction)" if rel.kind == "coaxial" else ""
                    raise CalibrationError(f"{key}: joint {j + 1} is prismatic, its axis has no position{hint}")
