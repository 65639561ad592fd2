"""Work that the methods run on one data set share: remembered by the content of its inputs
(:func:`casadical.memo.content_digest`), never by the objects, so that a changed input is a
new computation and an equal one reads the first's answer."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from casadical import NoiseModel, sample_configurations, simulate
from casadical.analysis import fitstats
from casadical.analysis import gate as gate_module
from casadical.calibration import calibrate
from casadical.coordinates import modelset
from casadical.memo import content_digest, digests_held
from casadical.problem import Problem
from casadical.study.trial import STUDY_VERDICT
from tests.conftest import load_problem

RELATION_KEEPING = ("constrained", "explicit", "projection")


def test_the_digest_is_of_the_content_and_every_field_counts():
    robot = load_problem("robot6_nominal")
    twin = robot.with_twists(robot.twists.copy(), tool=robot.tool.copy())  # new arrays, the same values
    assert twin.joints[0].twist is not robot.joints[0].twist and content_digest(twin) == content_digest(robot)
    a = np.arange(12.0).reshape(3, 4)
    assert content_digest(a) == content_digest(a.copy()) == content_digest(np.asfortranarray(a))
    changed = [
        a.reshape(4, 3),  # the same bytes, another shape
        a.astype(np.float32),
        np.where(a == 5.0, 5.0 + 1e-12, a),  # one entry by an ulp-scale change
    ]
    assert len({content_digest(x) for x in [a, *changed]}) == 4
    tw = robot.twists.copy()
    tw[2, 4] += 1e-13
    assert content_digest(robot.with_twists(tw)) != content_digest(robot)
    assert content_digest(robot.replace(name=robot.name + "x")) != content_digest(robot)
    assert content_digest((1, 2.0)) != content_digest((1.0, 2.0)) != content_digest([1.0, 2.0])
    assert content_digest({"a": 1, "b": (1.0,)}) == content_digest({"b": (1.0,), "a": 1})
    assert content_digest(frozenset({"J1.rot_n1", "tool.rz"})) == content_digest(frozenset({"tool.rz", "J1.rot_n1"}))
    # an object whose state is its own: no digest, so nothing is remembered under it
    assert content_digest((robot, object())) is None
    assert content_digest({"x": lambda: 0}) is None


def test_a_calibrations_span_walks_each_instance_once_and_digests_alike():
    """Inside :func:`~casadical.memo.digests_held` an instance's digest is the one it had
    when first met (so one calibration walks its problem once), the same digest as outside;
    outside, an edit in place is seen at once."""
    robot = load_problem("ur5_nominal")
    rng = np.random.default_rng(2)
    data = simulate(robot, sample_configurations(robot, 20, rng), NoiseModel(), rng)
    problem = Problem(nominal=robot, data=data)
    outside = content_digest((problem, True))
    with digests_held():
        assert content_digest((problem, True)) == outside
        data.position[3, 1] += 1.0  # not done inside a calibration: the span keeps what it saw
        assert content_digest((problem, True)) == outside
        # a new instance over the same arrays is walked: it sees the edit
        assert content_digest((Problem(nominal=robot, data=dataclasses.replace(data)), True)) != outside
    assert content_digest((problem, True)) != outside
    data.position[3, 1] -= 1.0
    assert content_digest((problem, True)) == outside


def _forgotten() -> None:
    """Every memo of the shared work emptied: what follows is made afresh."""
    for memo in (gate_module._GATES, gate_module._FACTORS, fitstats._WALDS, fitstats._PROMISES, modelset._PREPARED):
        memo.clear()


@pytest.fixture
def counted(monkeypatch):
    """Counts of the shared computations made (not read back): gate, start factor, Wald
    tests, restart promise, prepared relations."""
    calls = dict.fromkeys(("gate", "factor", "walds", "promise", "prepared"), 0)
    _forgotten()
    for module, name, key in (
        (gate_module, "_gate", "gate"),
        (gate_module, "free_triangular", "factor"),
        (fitstats, "wald", "walds"),
        (fitstats, "project_onto_relations", "promise"),
        (modelset, "_prepared", "prepared"),
    ):
        f = getattr(module, name)

        def spy(*a, _f=f, _key=key, **k):
            calls[_key] += 1
            return _f(*a, **k)

        monkeypatch.setattr(module, name, spy)
    return calls


def _summary(res) -> tuple:
    test = res.relations_test
    return (
        res.verdict,
        res.cost_final,
        res.iterations,
        tuple(res.unobserved),
        tuple(res.unidentified),
        None if res.precision is None else (tuple(res.precision.weak), res.precision.weakest),
        None if test is None else (test.p_value, tuple(test.rejected), tuple(sorted(test.per_relation.items()))),
        tuple(res.notes),
    )


@pytest.mark.parametrize(("nominal", "actual"), [("robot6_nominal", "robot6_relax"), ("ur5_nominal", "ur5_relax")])
def test_the_relation_keeping_methods_share_the_gate_and_the_tests_against_one_free_fit(counted, nominal, actual):
    start, truth = load_problem(nominal), load_problem(actual)
    rng = np.random.default_rng(11)
    data = simulate(truth, sample_configurations(truth, 60, rng), NoiseModel(), rng)
    free = calibrate(start, data, "free", verdict=STUDY_VERDICT)
    results = {m: calibrate(start, data, m, reference=free, verdict=STUDY_VERDICT) for m in RELATION_KEEPING}
    assert all(r.relations_test is not None and r.relations_test.rejected for r in results.values())
    # one gate per model set (free, relations kept) on one start factor; one preparation of
    # the relations; the Wald tests and the restart's projection once against the one free fit
    assert counted["gate"] == 2 and counted["factor"] == 1 and counted["prepared"] == 1
    assert counted["walds"] == len(results["constrained"].relations) and counted["promise"] == 1
    # and what each method reports is what it reports computed afresh
    for m, res in results.items():
        _forgotten()
        assert _summary(calibrate(start, data, m, reference=free, verdict=STUDY_VERDICT)) == _summary(res)


def test_a_changed_input_is_computed_again(counted):
    """The same objects with new content (readings edited in place, another noise) are new
    work: the gate of a degenerate data set is not the gate of the data it was."""
    start = load_problem("robot6_nominal")
    truth = load_problem("robot6_strict")
    rng = np.random.default_rng(5)
    data = simulate(truth, sample_configurations(truth, 40, rng), NoiseModel(), rng)
    first = calibrate(start, data, "constrained", verdict=STUDY_VERDICT)
    assert counted["gate"] == 1 and first.verdict != "unidentifiable"
    data.motor[:, 4] = 0.0  # joint 5 at zero in every row, in place: the wrist is singular
    data.position[:] = truth.forward_kinematics(data.motor)[:, :3, 3]
    data.rotation[:] = truth.forward_kinematics(data.motor)[:, :3, :3]
    second = calibrate(start, data, "constrained", verdict=STUDY_VERDICT)
    assert counted["gate"] == 2 and second.verdict == "unidentifiable"
    calibrate(start, data, "constrained", noise=NoiseModel(position_mm=0.05), verdict=STUDY_VERDICT)
    assert counted["gate"] == 3
