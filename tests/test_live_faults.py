"""Live faults (agent_fw/live_faults.py): the files, the readers, and what the plant and an
agent process do with a new one, without any process or bus."""

from __future__ import annotations

import json
import os
import signal

import pytest

from agent_fw.faults import FaultSpecError
from agent_fw.firmware import AgentConfig
from agent_fw.live_faults import (
    LIVE_SIGNAL,
    LiveFaults,
    ack_path,
    firmware_takes,
    window_at,
    write_live_fault,
)
from agent_fw.process import AgentProcess
from bus.messages import PlantState
from bus.session import BusConfig
from plant.actuators import ActuatorModel, FaultTimeline, emit_due


class Events:
    def __init__(self) -> None:
        self.emitted: list[tuple[str, str, str, dict]] = []

    def emit(self, kind: str, agent_id: str = "", detail: str = "", **data) -> None:
        self.emitted.append((kind, agent_id, detail, data))


def test_faults_are_numbered_in_order_and_a_reader_takes_each_new_one_once(tmp_path):
    assert write_live_fault(tmp_path, {"kind": "kill", "agents": ["a0"]})[0] == 1
    reader = LiveFaults(tmp_path)  # made after fault 1: that one was not for it
    assert write_live_fault(tmp_path, {"kind": "motor_dead", "agents": ["a1"]})[0] == 2
    (tmp_path / "9.a1.ack").write_text("{}")  # not a fault
    assert reader.take() == [(2, {"kind": "motor_dead", "agents": ["a1"]})]
    assert reader.take() == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["1.json", "2.json", "9.a1.ack"]


def test_the_signal_only_sets_a_flag_and_take_clears_it(tmp_path):
    reader = LiveFaults(tmp_path)
    previous = signal.getsignal(LIVE_SIGNAL)
    try:
        reader.install()
        os.kill(os.getpid(), LIVE_SIGNAL)
        assert reader.signalled
        reader.take()
        assert not reader.signalled
    finally:
        signal.signal(LIVE_SIGNAL, previous)


def test_an_acknowledgement_holds_the_sim_time(tmp_path):
    LiveFaults(tmp_path).acknowledge(3, "plant", 1.25)
    assert json.loads(ack_path(tmp_path, 3, "plant").read_text()) == {"t": 1.25}


def test_which_kinds_the_firmware_carries_out():
    assert firmware_takes("link_cut", alone=True) and firmware_takes("sensor_noise", alone=True)
    assert not firmware_takes("calibration_bias", alone=False)  # it acts at boot
    assert not firmware_takes("kill", alone=True)  # a signal to its process
    assert firmware_takes("kill", alone=False) and firmware_takes("freeze", alone=False)
    assert not firmware_takes("motor_dead", alone=False) and not firmware_takes("babbler", True)


def test_a_live_fault_starts_at_the_readers_time():
    w = window_at({"kind": "link_cut", "agents": ["a0"], "duration": 2.0}, 3.5)
    assert (w.t, w.end, w.agents) == (3.5, 5.5, ("a0",))
    with pytest.raises(FaultSpecError, match="needs duration"):
        window_at({"kind": "link_cut", "agents": ["a0"]}, 3.5)


def test_the_plant_records_a_live_fault_runs_its_motor_kind_and_acknowledges(tmp_path):
    live = LiveFaults(tmp_path)
    timeline, motors, events = FaultTimeline(), ActuatorModel(), Events()
    write_live_fault(tmp_path, {"kind": "motor_dead", "agents": ["a1"], "duration": 1.0})
    emit_due(events, timeline, 1.0, live, motors)
    assert events.emitted == []  # not signalled yet: the file waits
    live.signalled = True
    emit_due(events, timeline, 1.25, live, motors)
    [(kind, agent, detail, data)] = events.emitted
    assert (kind, agent, data["fault_kind"], data["asked_t"], data["live"]) == (
        "fault", "a1", "motor_dead", 1.25, True,
    )  # fmt: skip
    assert "injected live" in detail
    assert json.loads(ack_path(tmp_path, 1, "plant").read_text()) == {"t": 1.25}
    assert motors.apply("a1", (1.0, 1.0), None, 1.3) == ((0.0, 0.0), False)
    assert motors.apply("a1", (1.0, 1.0), None, 2.3) == ((1.0, 1.0), False)  # over
    assert motors.apply("a0", (1.0, 1.0), None, 1.3) == ((1.0, 1.0), False)
    emit_due(events, timeline, 2.25, live, motors)
    assert [e[0] for e in events.emitted] == ["fault", "fault_end"]


def state(t: float) -> PlantState:
    return PlantState(round(t * 100), t, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0, 0, 0), (0, 0, 0))


def test_an_agent_process_gives_a_live_fault_to_the_member_it_hits(tmp_path):
    a0, a1 = AgentConfig("a0", (0.2, 0.0)), AgentConfig("a1", (0.0, 0.2))
    proc = AgentProcess([a0, a1], "r1", BusConfig(), "realtime")
    proc.live = LiveFaults(tmp_path)
    for node in proc.nodes:
        node.feed_state(state(2.5), 0.0)
    write_live_fault(tmp_path, {"kind": "link_cut", "agents": ["a1"], "duration": 1.0})
    write_live_fault(tmp_path, {"kind": "motor_dead", "agents": ["a0"]})  # the plant's
    proc.take_live_faults()
    assert all(node.faults.empty for node in proc.nodes)  # not signalled: nothing taken
    proc.live.signalled = True
    proc.take_live_faults()
    n0, n1 = proc.nodes
    assert n0.faults.empty
    [w] = n1.faults.faults
    assert (w.kind, w.t, w.duration) == ("link_cut", 2.5, 1.0)
    assert json.loads(ack_path(tmp_path, 1, "a1").read_text()) == {"t": 2.5}
    assert not ack_path(tmp_path, 2, "a0").exists()
    assert n1.faults.link_in(state(2.6), 0.0) is None  # cut
    assert n0.faults.link_in(state(2.6), 0.0) is not None


def test_in_lockstep_the_firmware_takes_live_faults_on_the_tick():
    proc = AgentProcess(AgentConfig("a0", (0.2, 0.0)), "r1", BusConfig(), "lockstep")
    assert proc.executor.before_answer == proc.take_live_faults


def test_a_lone_agent_leaves_its_process_faults_to_signals(tmp_path):
    proc = AgentProcess(AgentConfig("a0", (0.2, 0.0)), "r1", BusConfig(), "realtime")
    proc.live = LiveFaults(tmp_path)
    write_live_fault(tmp_path, {"kind": "kill", "agents": ["a0"]})
    proc.live.signalled = True
    proc.take_live_faults()
    assert proc.nodes[0].faults.empty and not ack_path(tmp_path, 1, "a0").exists()
