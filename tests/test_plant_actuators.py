"""The plant's actuator model: each motor fault at the sim time of a tick, and no fault = the
rating clamp to the bit."""

from __future__ import annotations

import json

import pytest

from agent_fw.faults import FaultSpecError, FaultWindow
from plant.actuators import ActuatorModel, FaultTimeline, check_ratings, fault_event_data
from plant.core import clamp_to_rating

PERIOD = 0.01


def ticks(n: int) -> list[float]:
    return [k * PERIOD for k in range(n)]


def test_without_faults_it_is_the_rating_clamp_to_the_bit():
    model = ActuatorModel(
        [FaultWindow("motor_dead", 0.0, ("a9",)), FaultWindow("kill", 0, ("a0",))]
    )
    for f in [(1.0, 2.0), (3.0, -4.0), (0.1 + 0.2, 1e-300), (-7.5, 2.25)]:
        for f_max in (None, 5.0, 2.0):
            assert model.apply("a0", f, f_max, 1.0) == clamp_to_rating(f, f_max)


def test_only_actuator_windows_are_kept():
    model = ActuatorModel(
        [FaultWindow("kill", 1.0, ("a0",)), FaultWindow("motor_dead", 1.0, ("a1",))]
    )
    assert [w.kind for w in model.windows] == ["motor_dead"]


def test_a_dead_motor_applies_nothing_from_its_first_tick_to_its_end():
    model = ActuatorModel([FaultWindow("motor_dead", 0.02, ("a0",), duration=0.02)])
    applied = [model.apply("a0", (1.0, 1.0), None, t)[0] for t in ticks(6)]
    assert applied == [(1.0, 1.0)] * 2 + [(0.0, 0.0)] * 2 + [(1.0, 1.0)] * 2
    assert model.apply("a1", (1.0, 1.0), None, 0.03)[0] == (1.0, 1.0)  # only the agent named


def test_a_stuck_motor_holds_the_force_it_applied_before_the_window():
    model = ActuatorModel([FaultWindow("motor_stuck", 0.02, ("a0",), duration=0.03)])
    commands = [(float(k), -float(k)) for k in range(7)]
    applied = [model.apply("a0", f, None, t)[0] for f, t in zip(commands, ticks(7), strict=True)]
    assert applied == [(0.0, 0.0), (1.0, -1.0), (1.0, -1.0), (1.0, -1.0), (1.0, -1.0)] + [
        (5.0, -5.0),
        (6.0, -6.0),
    ]


def test_a_motor_stuck_before_it_ever_pushed_holds_nothing():
    model = ActuatorModel([FaultWindow("motor_stuck", 0.0, ("a0",))])
    assert model.apply("a0", (3.0, 0.0), None, 0.0)[0] == (0.0, 0.0)
    assert model.apply("a0", (3.0, 0.0), None, 5.0)[0] == (0.0, 0.0)


def test_a_weak_motor_is_clamped_to_its_share_of_the_rating():
    model = ActuatorModel([FaultWindow("motor_weak", 0.01, ("a0",), share=0.25)])
    assert model.apply("a0", (3.0, 4.0), 10.0, 0.0) == ((3.0, 4.0), False)
    f, clamped = model.apply("a0", (3.0, 4.0), 10.0, 0.01)
    assert clamped and f == pytest.approx((1.5, 2.0), abs=1e-15)
    assert model.apply("a0", (0.3, 0.4), 10.0, 0.02) == ((0.3, 0.4), False)  # within 2.5 N
    assert model.apply("a0", (3.0, 4.0), None, 0.02) == ((0.75, 1.0), False)  # no rating: share


def test_a_weak_motor_with_its_whole_rating_is_no_fault():
    model = ActuatorModel([FaultWindow("motor_weak", 0.0, ("a0",), share=1.0)])
    for f in [(3.0, 4.0), (30.0, 40.0), (0.1, -0.2)]:
        assert model.apply("a0", f, 5.0, 1.0) == clamp_to_rating(f, 5.0)


def test_an_inverted_motor_pushes_the_other_way_after_the_clamp():
    model = ActuatorModel([FaultWindow("motor_inverted", 0.0, ("a0",))])
    assert model.apply("a0", (30.0, 40.0), 5.0, 0.0) == ((-3.0, -4.0), True)
    assert model.apply("a0", (1.0, -2.0), None, 0.0) == ((-1.0, 2.0), False)


def test_overlapping_windows_compose():
    model = ActuatorModel(
        [
            FaultWindow("motor_inverted", 0.0, ("a0",)),
            FaultWindow("motor_weak", 0.0, ("a0",), share=0.1),
            FaultWindow("motor_dead", 0.02, ("a0",), duration=0.01),
        ]
    )
    f, clamped = model.apply("a0", (30.0, 40.0), 10.0, 0.0)
    assert clamped and f == pytest.approx((-0.6, -0.8), abs=1e-15)
    assert model.apply("a0", (30.0, 40.0), 10.0, 0.02) == ((0.0, 0.0), False)


def test_motor_weak_without_a_rating_is_refused_where_the_run_is_built():
    weak = [FaultWindow("motor_weak", 1.0, ("a0",), share=0.5)]
    check_ratings(weak, 2.0)
    with pytest.raises(FaultSpecError, match="f_max"):
        check_ratings(weak, None)


def test_the_timeline_reports_each_window_at_its_first_tick_and_its_end():
    timeline = FaultTimeline(
        [
            FaultWindow("freeze", 0.015, ("a1",), duration=0.02),
            FaultWindow("motor_dead", 0.02, ("a0", "a2")),
        ]
    )
    due = [[(kind, w.kind) for kind, w in timeline.due(t)] for t in ticks(6)]
    assert due == [
        [],
        [],
        [("fault", "freeze"), ("fault", "motor_dead")],  # tick 2: the first at t >= 0.015
        [],
        [("fault_end", "freeze")],  # tick 4: 0.015 + 0.02 = 0.035 <= 0.04
        [],
    ]


def test_the_event_data_is_scalar_and_names_the_window():
    data = fault_event_data(FaultWindow("calibration_bias", 0.0, ("a0", "a3"), offset=(0.01, 0)))
    assert data == {
        "fault_kind": "calibration_bias",
        "agents": "a0,a3",
        "asked_t": 0.0,
        "duration": None,
        "params": '{"offset": [0.01, 0.0]}',
    }
    weak = fault_event_data(FaultWindow("motor_weak", 1.5, ("a1",), share=0.5, duration=2.0))
    assert (weak["duration"], json.loads(weak["params"])) == (2.0, {"share": 0.5})
