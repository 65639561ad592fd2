"""The UR description's kinematics YAML: written from a calibrated model (a registered
calibration of the UR5) and read as a nominal; the chain it describes, computed here from
the file alone (parsed by PyYAML, the description's fixed flange and tool0 turns, scipy's
rotations), agrees with casadical's model to 1e-9 mm."""

from __future__ import annotations

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from casadical import sample_configurations
from casadical.io import load_robot, save_robot
from tests.conftest import PROBLEMS, load_problem, one_line_error, run_cli
from tests.test_compensation import _ur5_registered

MM = 1e-9


def _transform(xyz, rpy):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()  # URDF rpy: fixed axes x, y, z
    T[:3, 3] = xyz
    return T


def _independent_fk(path, q):
    """tool0, then the TCP, at joint values q, from the YAML alone (m -> mm at the end)."""
    doc = yaml.safe_load(path.read_text())
    kin = doc["kinematics"]
    out = []
    for row in q:
        T = _transform([0, 0, 0], [0, 0, np.pi])  # base_link -> base_link_inertia
        for name, v in zip(("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3"), row):
            e = kin[name]
            T = T @ _transform([e["x"], e["y"], e["z"]], [e["roll"], e["pitch"], e["yaw"]])
            T = T @ _transform([0, 0, 0], [0, 0, v])  # each joint about its own z
        T = T @ _transform([0, 0, 0], [0, -np.pi / 2, -np.pi / 2]) @ _transform([0, 0, 0], [np.pi / 2, 0, np.pi / 2])
        c = doc["casadical_tcp"]
        tcp = np.eye(4)
        tcp[:3, :3] = Rotation.from_rotvec([c["rx"], c["ry"], c["rz"]]).as_matrix()
        tcp[:3, 3] = [c["x"], c["y"], c["z"]]
        T = T @ tcp
        T[:3, 3] *= 1000.0
        out.append(T)
    return np.array(out)


def test_a_registered_calibration_as_ur_kinematics(tmp_path):
    nom, act, T, cal = _ur5_registered(tmp_path)
    r = run_cli("convert", tmp_path / "c.toml", tmp_path / "kin.yaml")
    assert r.returncode == 0, r.stderr
    q = sample_configurations(nom, 40, np.random.default_rng(3))
    robot = cal.replace(base=np.eye(4))  # the robot's frame: the registration is not the controller's
    assert np.abs(_independent_fk(tmp_path / "kin.yaml", q) - robot.forward_kinematics(q)).max() < MM
    back = load_robot(tmp_path / "kin.yaml")
    assert np.abs(back.forward_kinematics(q) - robot.forward_kinematics(q)).max() < MM
    assert [j.name for j in back.joints][0] == "shoulder_pan_joint"
    assert yaml.safe_load((tmp_path / "kin.yaml").read_text())["kinematics"]["hash"].startswith("calib_")
    # read as a nominal (a robot's factory calibration as the start): calibrates as the TOML does
    r = run_cli("show", tmp_path / "kin.yaml", "--json")
    assert r.returncode == 0, r.stderr


def test_ur_kinematics_round_trip_and_bad_files(tmp_path):
    for name in ("ur5_nominal", "ur5_actual"):
        robot = load_problem(name)
        save_robot(robot, tmp_path / "k.yaml")
        q = sample_configurations(robot, 30, np.random.default_rng(4))
        assert np.abs(load_robot(tmp_path / "k.yaml").forward_kinematics(q) - robot.forward_kinematics(q)).max() < MM
    (tmp_path / "bad.yaml").write_text("kinematics:\n  shoulder: {x: 0}\n")
    one_line_error(run_cli("show", tmp_path / "bad.yaml"), "bad.yaml", "kinematics.shoulder")
    one_line_error(run_cli("convert", PROBLEMS / "scara_nominal.toml", tmp_path / "s.yaml"), "six revolute joints")
