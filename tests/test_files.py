"""Bad input in files gets one line that names the file, the key or the line: encodings,
values out of bounds, wrong types, huge fields; what loads is a robot that saves and loads back."""

from __future__ import annotations

import numpy as np
import pytest

from casadical import CalibrationError, NoiseModel, load_measurements, load_robot, save_measurements, save_robot
from casadical.calibration import calibrate
from casadical.study import load_study
from tests.conftest import PROBLEMS, load_problem, measured, one_line_error, run_cli

NOMINAL = PROBLEMS / "robot6_nominal.toml"


# ------------------------------------------------------------------------ loaders


ENCODINGS = {
    "binary": bytes(range(256)) * 4,
    "utf-16": 'name = "x"\n'.encode("utf-16"),
    "latin-1": 'name = "caf\u00e9"\n'.encode("latin-1"),
}


@pytest.mark.parametrize("kind", sorted(ENCODINGS))
def test_every_loader_names_a_file_that_is_not_utf8(kind, tmp_path) -> None:
    f = tmp_path / "bad.txt"
    f.write_bytes(ENCODINGS[kind])
    for loader in (load_robot, lambda p: load_measurements(p, 6), load_study):
        with pytest.raises(CalibrationError, match=r"bad\.txt: not UTF-8 text") as e:
            loader(f)
        assert "\n" not in str(e.value)
        assert "UTF-16" in str(e.value) or kind != "utf-16"


def test_a_byte_order_mark_is_accepted(tmp_path) -> None:
    for src, name in ((NOMINAL, "m.toml"), (PROBLEMS.parent / "studies/fig4/study.toml", "study.toml")):
        text = src.read_text().replace('"../../problems/', f'"{PROBLEMS}/')
        (tmp_path / name).write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert load_robot(tmp_path / "m.toml").n == 6
    assert load_study(tmp_path / "study.toml").trials == 1000
    save_measurements(measured(load_problem("robot6_strict"), 3), tmp_path / "d.csv")
    (tmp_path / "b.csv").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "d.csv").read_bytes())
    assert load_measurements(tmp_path / "b.csv", 6).n_poses == 3


MODEL_CASES = {  # replacement in robot6_nominal.toml -> words the error must hold
    "coupling table": ("[[joints]]", "[transmission]\ncoupling = 5\n\n[[joints]]", ["transmission.coupling"]),
    "huge integer": ("range = [-3.141592653589793,", "range = [-" + "9" * 400 + ",", ["beyond the largest magnitude"]),
    "1e300": ("range = [-3.141592653589793,", "range = [-1e300,", ["beyond"]),
    "1e8 rad": ("range = [-3.141592653589793,", "range = [-1e8,", ["range: beyond 1000 rad"]),
    "negative tolerance": ("angle = 1e-06", "angle = -1e-06", ["tolerance.angle", "> 0"]),
}


def _model_text() -> str:
    return NOMINAL.read_text()


@pytest.mark.parametrize("case", sorted(MODEL_CASES))
def test_bad_model_values_are_refused(case, tmp_path) -> None:
    old, new, words = MODEL_CASES[case]
    text = _model_text()
    assert old in text
    f = tmp_path / "m.toml"
    f.write_text(text.replace(old, new, 1))
    with pytest.raises(CalibrationError) as e:
        load_robot(f)
    for w in words:
        assert w in str(e.value), str(e.value)
    r = run_cli("show", f)
    one_line_error(r, "m.toml")


def test_a_fractional_joint_index_is_refused(tmp_path) -> None:
    f = tmp_path / "m.toml"
    text = (PROBLEMS / "scara_nominal.toml").read_text()
    assert "joint = 3" in text
    f.write_text(text.replace("joint = 3", "joint = 3.5"))
    with pytest.raises(CalibrationError, match="coupling.*joint: expected a whole number, got 3.5"):
        load_robot(f)


def test_coaxial_needs_axes_with_a_position(tmp_path) -> None:
    f = tmp_path / "m.toml"
    f.write_text((PROBLEMS / "scara_nominal.toml").read_text() + '\n[[relations]]\nkind = "coaxial"\njoints = [3, 4]\n')
    with pytest.raises(CalibrationError, match="joint 3 is prismatic.*use parallel"):
        load_robot(f)


def test_a_dh_table_whose_kinematics_are_not_finite_is_refused(tmp_path) -> None:
    text = (PROBLEMS / "ur5_nominal.toml").read_text()
    f = tmp_path / "m.toml"
    f.write_text(text.replace("d = 89.159", "d = 1e8", 1))
    with pytest.raises(CalibrationError, match="beyond"):
        load_robot(f)


def test_study_values_of_the_wrong_type_are_refused(tmp_path) -> None:
    base = (PROBLEMS.parent / "studies/fig6/study.toml").read_text().replace('"../../problems/', f'"{PROBLEMS}/')
    cases = {
        "ratios = true": ('ratios = "no"', "calibrate.ratios: expected true or false"),
        "trials = 1000": ('trials = "many"', "trials: expected an integer"),
        "position_mm = 0.02": ("position_mm = -1", "noise.position_mm"),
    }
    for old, (new, words) in cases.items():
        assert old in base, old
        f = tmp_path / "s.toml"
        f.write_text(base.replace(old, new))
        with pytest.raises(CalibrationError, match=words.replace("(", r"\(")):
            load_study(f)


def test_a_huge_csv_field_is_a_one_line_error(tmp_path) -> None:
    save_measurements(measured(load_problem("robot6_strict"), 3), tmp_path / "d.csv")
    lines = (tmp_path / "d.csv").read_text().splitlines()
    lines[3] = "x" * 200_000 + lines[3][1:]  # the first row, below the units' lines and the header
    (tmp_path / "d.csv").write_text("\n".join(lines) + "\n")
    r = run_cli("residuals", PROBLEMS / "robot6_strict.toml", tmp_path / "d.csv")
    one_line_error(r, "line 4", "is not a number")
    assert len(r.stderr) < 400


def test_readings_outside_the_ranges_are_counted() -> None:
    data = measured(load_problem("robot6_strict"), 50, seed=1, noise=NoiseModel())
    data.motor[:7, 1] = np.degrees(data.motor[:7, 1]) + 100  # degrees by mistake
    with pytest.warns(UserWarning, match="7 of 50 poses have joint values outside"):
        calibrate(load_problem("robot6_nominal"), data, "free")


# ---------------------------------------------------------------- command line


def test_model_names_that_need_escaping_round_trip(tmp_path) -> None:
    robot = load_problem("scara_strict")
    for name in ('a "quoted" name', "back\\slash", "tab\tand\x01control", "line\nbreak"):
        save_robot(robot.replace(name=name), tmp_path / "m.toml", header="first\nsecond")
        assert load_robot(tmp_path / "m.toml").name == name


# ------------------------------------------------------------------- interrupts


# ---------------------------------------------------------------- study folders


# ------------------------------------------------------------ threads and caches
