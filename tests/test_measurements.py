"""Measurements: simulation, the CSV format and its errors, the error metric."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from casadical.data.measurements import NoiseModel, sample_configurations, simulate
from casadical.data.metrics import pose_errors, residual_stats
from casadical.errors import CalibrationError
from casadical.io import load_measurements, save_measurements
from casadical.io.measurements import ReadOptions
from tests.conftest import load_problem


def test_sampling_is_seeded_and_in_range() -> None:
    r = load_problem("scara_nominal")
    a = sample_configurations(r, 1000, np.random.default_rng(5))
    b = sample_configurations(r, 1000, np.random.default_rng(5))
    assert np.array_equal(a, b)
    q = a * r.ratios
    assert np.all(q >= r.ranges[:, 0]) and np.all(q <= r.ranges[:, 1])


def test_noise_free_round_trip(tmp_path: Path) -> None:
    for name in ("robot6_strict", "scara_strict"):
        r = load_problem(name)
        m = sample_configurations(r, 50, np.random.default_rng(1))
        save_measurements(simulate(r, m), tmp_path / "d.csv")
        d = load_measurements(tmp_path / "d.csv", r.n)
        g = r.forward_kinematics(d.motor)
        assert np.abs(d.position - g[:, :3, 3]).max() < 1e-9
        assert np.abs(d.rotation - g[:, :3, :3]).max() < 1e-9


def test_noise_statistics() -> None:
    r = load_problem("robot6_strict")
    m = sample_configurations(r, 4000, np.random.default_rng(2))
    d = simulate(r, m, NoiseModel(0.02, 0.0002), np.random.default_rng(3))
    s = residual_stats(r, d)
    # rms of a 3-D Gaussian norm is sqrt(3) sigma; 4000 samples give about 1% spread
    assert s.rms_position_mm == pytest.approx(0.02 * np.sqrt(3), rel=0.05)
    assert s.rms_orientation_rad == pytest.approx(0.0002 * np.sqrt(3), rel=0.05)


HEADER = "q1,q2,x,y,z,qw,qx,qy,qz\n"
BAD_CSV = [
    ("q1,q2,x,y\n", "line 1: header"),
    ("q1,q2,x,y,z,a,b,c\n0,0,1,2,3,0,0,0\n", "need their convention"),
    ("q1,q2,x,y,z,target\n0,0,1,2,3,\n", "column target: empty"),
    (HEADER + "0,0,1,2,3,1,0,0\n", "line 2: 8 columns, expected 9"),
    (HEADER + "0,0,1,2,3,1,0,0,0\n0,zero,1,2,3,1,0,0,0\n", "line 3, column q2: 'zero' is not a number"),
    (HEADER + "0,0,nan,2,3,1,0,0,0\n", "line 2, column x: 'nan' is not finite"),
    (HEADER + "0,0,1,inf,3,1,0,0,0\n", "line 2, column y: 'inf' is not finite"),
    (HEADER + "0,0,1,2,3,1.001,0,0,0\n", "line 2, columns qw..qz: quaternion norm 1.001"),
    (HEADER + "0,0,1,2,3,1,,0,0\n", "line 2: give all 4 orientation cells or none"),
    (HEADER, "no data rows"),
    # the line of the file, comment lines counted (they were not: "line 3")
    ("# tracker session 2\n# mm\n" + HEADER + "0,0,1,2,3,1,0,0,0\n0,zero,1,2,3,1,0,0,0\n", "line 5, column q2:"),
    (HEADER + "0,0,1,2,3,1,0,0,0\n# a remark\n\n0,0,1,2,x,1,0,0,0\n", "line 5, column z: 'x'"),
]


@pytest.mark.parametrize(("text", "message"), BAD_CSV)
def test_bad_measurements_are_named(text: str, message: str, tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    p.write_text(text)
    with pytest.raises(CalibrationError) as e:
        load_measurements(p)
    assert str(e.value).startswith(f"{p}: ") and message in str(e.value)


def test_wrong_joint_count(tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    p.write_text(HEADER + "0,0,1,2,3,1,0,0,0\n")
    with pytest.raises(CalibrationError, match="2 joint columns, the model has 6 joints"):
        load_measurements(p, 6)


def test_quaternion_normalised_and_position_only(tmp_path: Path) -> None:
    p = tmp_path / "m.csv"
    p.write_text(HEADER + "0,0,1,2,3,1.0000005,0,0,0\n0,0,1,2,3,,,,\n")
    d = load_measurements(p)
    assert np.allclose(d.rotation[0], np.eye(3), atol=0) and list(d.has_orientation) == [True, False]


def test_metric_on_known_offset() -> None:
    """A pure tool translation of 1 mm moves every tool point by 1 mm."""
    r = load_problem("robot6_strict")
    tool = r.tool.copy()
    tool[:3, 3] += [0.6, 0.8, 0.0]
    e = pose_errors(r, r.replace(tool=tool), sample_configurations(r, 20, np.random.default_rng(0)))
    assert np.allclose(e, 1.0)


def test_metric_takes_the_worst_tool_point() -> None:
    """A tool rotation by a small angle a about z moves (100,0,0) and (0,100,0) by 100 a."""
    r = load_problem("robot6_strict")
    a = 1e-3
    tool = r.tool.copy()
    tool[:3, :3] = tool[:3, :3] @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    e = pose_errors(r, r.replace(tool=tool), np.zeros((1, 6)))
    assert e[0] == pytest.approx(2 * 100 * np.sin(a / 2), rel=1e-9)


def test_degrees_rotation_vectors_and_euler_angles_read_as_quaternions(tmp_path):
    robot = load_problem("robot6_strict")
    rng = np.random.default_rng(17)
    data = simulate(robot, sample_configurations(robot, 5, rng))
    ref = tmp_path / "q.csv"
    save_measurements(data, ref)
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_matrix(data.rotation)
    deg = np.degrees(data.motor)
    forms = {
        "rotvec": (["rx", "ry", "rz"], rot.as_rotvec(degrees=True), ReadOptions("deg", None, "deg")),
        "euler": (["a", "b", "c"], rot.as_euler("ZYX", degrees=True), ReadOptions("deg", "ZYX", "deg")),
    }
    for name, (cols, values, opts) in forms.items():
        path = tmp_path / f"{name}.csv"
        header = ",".join([f"q{i + 1}" for i in range(6)] + ["x", "y", "z"] + cols)
        rows = [",".join(repr(float(v)) for v in [*deg[i], *data.position[i], *values[i]]) for i in range(5)]
        path.write_text(header + "\n" + "\n".join(rows) + "\n")
        got = load_measurements(path, 6, opts)
        assert np.allclose(got.motor, data.motor, atol=1e-12)
        assert np.allclose(got.rotation, data.rotation, atol=1e-12), name


def test_a_measurement_file_declares_its_joint_unit_and_is_held_to_it(tmp_path: Path) -> None:
    """``save_measurements`` writes the joint unit's comment line before the header; read
    in that unit the file is the data, read in another it is refused in one line naming
    the file, the line and the flag (on a robot with a prismatic joint, whose reading is mm
    either way, too). A file without the line, or with it after the header, is read in
    the unit asked for."""
    for name in ("robot6_strict", "scara_strict"):
        r = load_problem(name)
        rot = tuple(j.rotational for j in r.joints)
        data = simulate(r, sample_configurations(r, 20, np.random.default_rng(4)))
        f = tmp_path / f"{name}.csv"
        save_measurements(data, f, joint_unit="deg", rotational=rot, comment="from the tracker")
        lines = f.read_text().splitlines(keepends=True)
        assert lines[0] == "# from the tracker\n" and lines[1].startswith("# joint unit: deg")
        back = load_measurements(f, r.n, ReadOptions(joint_unit="deg"), rot)
        np.testing.assert_allclose(back.motor, data.motor, rtol=1e-13, atol=1e-13)
        said = rf"{name}.csv: line 2: its readings are in deg, read here as rad: give --joint-unit deg$"
        with pytest.raises(CalibrationError, match=said):
            load_measurements(f, r.n, None, rot)
        save_measurements(data, f, rotational=rot)
        assert f.read_text().startswith("# joint unit: rad")
        with pytest.raises(CalibrationError, match="give --joint-unit rad"):
            load_measurements(f, r.n, ReadOptions(joint_unit="deg"), rot)
        np.testing.assert_allclose(load_measurements(f, r.n, None, rot).motor, data.motor, rtol=1e-13)
        # undeclared, or declared after the header (not searched for in the rows): as asked
        body = f.read_text().splitlines(keepends=True)[2:]  # below the joint and position units' lines
        f.write_text("".join(body))
        assert np.allclose(load_measurements(f, r.n, ReadOptions(joint_unit="deg"), rot).motor[:, rot],
                           np.radians(data.motor[:, rot]))  # fmt: skip
        f.write_text(body[0] + "# joint unit: deg\n" + "".join(body[1:]))
        np.testing.assert_allclose(load_measurements(f, r.n, None, rot).motor, data.motor, rtol=1e-13)


def test_positions_are_read_in_their_unit_and_a_declared_position_unit_is_held_to_it(tmp_path: Path) -> None:
    """Positions written in metres, centimetres, micrometres or inches (the unit's comment
    line after the joint unit's) read back in that unit are the data in mm, and the data
    say which unit they were given in; read in mm the file is refused in one line naming
    the file, the line and the flag; without the line, read as asked. On the paper's robot
    and the SCARA (a prismatic joint, whose reading stays mm)."""
    from casadical.data.measurements import POSITION_UNITS

    for name in ("robot6_strict", "scara_strict"):
        r = load_problem(name)
        data = simulate(r, sample_configurations(r, 20, np.random.default_rng(4)))
        for unit in ("m", "cm", "um", "in"):
            f = tmp_path / f"{name}_{unit}.csv"
            save_measurements(data, f, position_unit=unit)
            lines = f.read_text().splitlines(keepends=True)
            assert lines[1] == f"# position unit: {unit}\n"
            x = float(lines[3].split(",")[r.n])  # the first row's x, as written
            assert x == pytest.approx(data.position[0, 0] / POSITION_UNITS[unit][0], rel=1e-15)
            back = load_measurements(f, r.n, ReadOptions(position_unit=unit))
            np.testing.assert_allclose(back.position, data.position, rtol=1e-14)
            np.testing.assert_allclose(back.motor, data.motor, rtol=1e-15)
            np.testing.assert_allclose(back.rotation, data.rotation, atol=1e-14)
            assert back.position_unit == unit
            said = rf"{f.name}: line 2: its positions are in {unit}, read here as mm: give --position-unit {unit}$"
            with pytest.raises(CalibrationError, match=said):
                load_measurements(f, r.n)
            f.write_text(lines[0] + "".join(lines[2:]))  # undeclared: read as asked
            np.testing.assert_allclose(load_measurements(f, r.n, ReadOptions(position_unit=unit)).position,
                                       data.position, rtol=1e-14)  # fmt: skip
            plain = load_measurements(f, r.n)
            np.testing.assert_allclose(plain.position * POSITION_UNITS[unit][0], data.position, rtol=1e-14)
            assert plain.position_unit == "mm"
        save_measurements(data, tmp_path / "mm.csv")
        assert "# position unit: mm\n" in (tmp_path / "mm.csv").read_text()
        refused = r"line 2: its positions are in mm, read here as m: give --position-unit mm$"
        with pytest.raises(CalibrationError, match=refused):
            load_measurements(tmp_path / "mm.csv", r.n, ReadOptions(position_unit="m"))
    with pytest.raises(CalibrationError, match=r"^position_unit: expected one of mm, m, cm, um, in, got 'km'$"):
        ReadOptions(position_unit="km")


def test_reflector_rows_beside_contacts_round_trip_and_a_tool_origin_row_is_refused_before_writing(tmp_path):
    """A tracker's rows at three reflectors with payloads beside a touch probe's contacts
    with a plane (their target cells empty: the tool origin touched) read back as written,
    in mm and in cm; before, the reader refused the contacts' empty target cells, so the
    file casadical wrote could not be read. A measured row of the tool origin beside named
    targets cannot be written (its empty cell would read as a missing label): refused,
    nothing written."""
    import dataclasses

    from casadical.data.instruments import Instrument
    from casadical.data.measurements import Measurements, contact_rows
    from tests.instruments import instrument

    _, d = instrument(np.random.default_rng(1), n_poses=10)
    d = dataclasses.replace(d, payload=np.linspace(0.0, 3.0, d.n_poses))
    plane = Instrument("table", "plane", 0.01)
    c = contact_rows([plane], [np.random.default_rng(2).uniform(-1, 1, (5, 6))])
    both = Measurements(
        np.concatenate([d.motor, c.motor]),
        np.concatenate([d.position, c.position]),
        np.concatenate([d.rotation, c.rotation]),
        np.concatenate([d.has_orientation, c.has_orientation]),
        np.concatenate([d.target, np.full(5, -1)]),
        d.target_names,
        np.concatenate([d.payload, np.zeros(5)]),
        np.concatenate([np.full(d.n_poses, -1), c.instrument]),
        (plane,),
    )
    for unit in ("mm", "cm"):
        f = tmp_path / f"{unit}.csv"
        save_measurements(both, f, position_unit=unit)
        back = load_measurements(f, 6, ReadOptions(position_unit=unit), instruments=(plane,))
        np.testing.assert_allclose(back.position, both.position, rtol=1e-14)
        np.testing.assert_allclose(back.motor, both.motor, rtol=1e-15)
        assert back.target_names == both.target_names and np.array_equal(back.target, both.target)
        assert np.array_equal(back.instrument, both.instrument) and np.array_equal(back.payload, both.payload)
    origin = dataclasses.replace(both, target=np.where(np.arange(both.n_poses) == 4, -1, both.target))
    with pytest.raises(CalibrationError, match=r"row 4 measured the tool origin beside rows of named targets"):
        save_measurements(origin, tmp_path / "origin.csv")
    assert not (tmp_path / "origin.csv").exists()
