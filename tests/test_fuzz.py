"""Fuzzing the loaders with the repository's own files, mutated at the byte and at the
structure level: only CalibrationError escapes, and whatever loads is a usable robot."""

from __future__ import annotations

import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from casadical import CalibrationError, load_measurements, load_robot, save_measurements, save_robot
from casadical.data.measurements import sample_configurations, simulate
from casadical.study import load_study
from tests.conftest import PROBLEMS, ROOT, load_problem

MODEL_FILES = sorted(PROBLEMS.glob("*.toml"))
STUDY_FILES = sorted((ROOT / "studies").glob("*/study.toml"))
SCARA = load_problem("scara_strict")
SETTINGS = settings(max_examples=500, deadline=None, suppress_health_check=list(HealthCheck))


def _byte_mutation(data: bytes, draw) -> bytes:
    kind = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "bom", "utf16", "latin1", "huge"]))
    if kind == "flip" and data:
        i = draw(st.integers(0, len(data) - 1))
        return data[:i] + bytes([draw(st.integers(0, 255))]) + data[i + 1 :]
    if kind == "insert":
        i = draw(st.integers(0, len(data)))
        return data[:i] + draw(st.binary(min_size=1, max_size=8)) + data[i:]
    if kind == "delete" and data:
        i = draw(st.integers(0, len(data) - 1))
        return data[:i] + data[i + draw(st.integers(1, 40)) :]
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data)))]
    if kind == "bom":
        return b"\xef\xbb\xbf" + data
    if kind == "utf16":
        return data.decode("utf-8").encode("utf-16")
    if kind == "latin1":
        return data.decode("utf-8").replace("e", "\u00e9").encode("latin-1")
    i = draw(st.integers(0, len(data)))  # a huge number or a long field
    return data[:i] + draw(st.sampled_from([b"1" * 400, b"9e999", b"1e300", b"-1e308", b"x" * 200000])) + data[i:]


_VALUES = st.one_of(
    st.integers(-(10**30), 10**30),
    st.floats(allow_nan=False, allow_infinity=False),
    st.booleans(),
    st.text(max_size=5),
    st.lists(st.integers(-3, 9), max_size=4),
    st.just([]),
    st.just({}),
    st.floats(-1e3, 1e3),
)


def _structure_mutation(doc, draw):
    """Replace, delete or retype one value somewhere in a TOML document."""
    paths = []

    def walk(node, path):
        if isinstance(node, dict):
            for k, v in node.items():
                paths.append(path + (k,))
                walk(v, path + (k,))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                paths.append(path + (i,))
                walk(v, path + (i,))

    walk(doc, ())
    path = draw(st.sampled_from(paths))
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if draw(st.booleans()) and isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent[path[-1]] = draw(_VALUES)
    return doc


def _check_robot(robot) -> None:
    m = sample_configurations(robot, 20, np.random.default_rng(0))
    assert np.all(np.isfinite(robot.forward_kinematics(m)))


def _round_trip(robot, tmp: Path) -> None:
    save_robot(robot, tmp)
    back = load_robot(tmp)
    m = sample_configurations(robot, 20, np.random.default_rng(1))
    assert back.name == robot.name and back.relations == robot.relations
    assert np.allclose(back.forward_kinematics(m), robot.forward_kinematics(m), rtol=1e-9, atol=1e-6)


@SETTINGS
@given(data=st.data())
def test_model_loader_takes_any_bytes(data, tmp_path_factory) -> None:
    tmp = tmp_path_factory.mktemp("fuzz")
    src = data.draw(st.sampled_from(MODEL_FILES))
    raw = src.read_bytes()
    if data.draw(st.booleans()):
        raw = _byte_mutation(raw, data.draw)
    else:
        doc = _structure_mutation(tomllib.loads(raw.decode()), data.draw)
        try:
            raw = tomli_w.dumps(doc).encode()
        except (TypeError, ValueError):
            return
    f = tmp / "m.toml"
    f.write_bytes(raw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            robot = load_robot(f)
        except CalibrationError as e:
            assert str(f) in str(e) and "\n" not in str(e)
            return
        _check_robot(robot)
        _round_trip(robot, tmp / "back.toml")


@pytest.fixture(scope="module")
def good_csv(tmp_path_factory) -> bytes:
    """A valid measurement file of the SCARA (5 poses), made once."""
    good = tmp_path_factory.mktemp("good") / "good.csv"
    save_measurements(simulate(SCARA, sample_configurations(SCARA, 5, np.random.default_rng(2))), good)
    return good.read_bytes()


@settings(max_examples=500, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_measurement_loader_takes_any_bytes(data, tmp_path_factory, good_csv) -> None:
    tmp = tmp_path_factory.mktemp("fuzz")
    raw = _byte_mutation(good_csv, data.draw)
    f = tmp / "d.csv"
    f.write_bytes(raw)
    try:
        m = load_measurements(f, SCARA.n)
    except CalibrationError as e:
        assert str(f) in str(e) and "\n" not in str(e)
        return
    assert np.all(np.isfinite(m.motor)) and np.all(np.isfinite(m.position))


@settings(max_examples=600, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_study_loader_takes_any_bytes(data, tmp_path_factory) -> None:
    tmp = tmp_path_factory.mktemp("fuzz")
    src = data.draw(st.sampled_from(STUDY_FILES))
    text = src.read_text().replace('"../../problems/', f'"{PROBLEMS}/')
    if data.draw(st.booleans()):
        raw = _byte_mutation(text.encode(), data.draw)
    else:
        doc = _structure_mutation(tomllib.loads(text), data.draw)
        try:
            raw = tomli_w.dumps(doc).encode()
        except (TypeError, ValueError):
            return
    f = tmp / "study.toml"
    f.write_bytes(raw)
    try:
        cfg = load_study(f)
    except CalibrationError as e:
        assert "\n" not in str(e)
        return
    assert cfg.trials >= 1 and cfg.noise.position_mm > 0 and isinstance(cfg.unknowns.ratios, bool)
