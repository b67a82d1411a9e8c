"""The plant's lockstep barrier alone (no bus, no process): when a tick closes, what acts."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from agent_fw.faults import FaultWindow
from bus.messages import AgentForce, AgentHardware, Message
from plant.actuators import ActuatorModel
from plant.core import PlantConfig, PlantCore
from plant.lockstep import LockstepBarrier
from plant.metrics import RunMetrics
from plant.outlets import EventLog, StatePublisher
from plant.presence import Presence
from plant.record import forces_message
from plant.tick_record import TickRecorder

R_I = (0.2, 0.0)


@dataclass
class ListOutlet:
    sent: list[Message] = field(default_factory=list)

    def put(self, msg: Message) -> None:
        self.sent.append(msg)


@dataclass
class ListRecord:
    """Stands in for plant.record.RunRecorder: keeps what it is given."""

    state_msgs: list[dict] = field(default_factory=list)
    force_msgs: list[dict] = field(default_factory=list)
    event_msgs: list[dict] = field(default_factory=list)

    def state(self, msg: dict) -> None:
        self.state_msgs.append(msg)

    def tick_forces(self, t, seq, forces, period, judged_at=None) -> None:
        self.force_msgs.append(forces_message(t, seq, forces, period, judged_at))

    def event(self, msg: dict) -> None:
        self.event_msgs.append(msg)

    def flush(self) -> None:
        pass


class Rig:
    """A barrier over a real PlantCore, with every output kept in lists."""

    def __init__(self, live: list[str], timeout: float = 1.0, duration: float = 60.0) -> None:
        self.core = PlantCore(
            PlantConfig(tick_rate=100.0, physics_dt=0.01, duration=duration, end_on_settle=False)
        )
        self.cond = threading.Condition()
        self.record = ListRecord()
        self.metrics = RunMetrics(expected_agents=0)
        events = EventLog(self.core, self.record, ListOutlet())
        self.presence = Presence(self.cond, self.core, events)
        self.state = ListOutlet()
        self.barrier = LockstepBarrier(
            self.core,
            self.cond,
            threading.Event(),
            self.presence,
            self.metrics,
            TickRecorder(self.record, self.core.config.tick_period, batch=1),
            events,
            StatePublisher(self.core, self.metrics, self.state, ListOutlet(), lockstep=True),
            timeout,
        )
        with self.cond:
            for agent_id in live:
                self.presence.on_hardware(AgentHardware(agent_id, R_I))
                self.presence.on_alive(agent_id, True)

    def open(self) -> None:
        with self.cond:
            self.barrier.open()

    def answer(self, agent_id: str, seq: int, f: tuple[float, float]) -> None:
        self.barrier.on_force(AgentForce(agent_id, seq, f, 0.0, 0.0), time.monotonic())

    def leave(self, agent_id: str) -> None:
        with self.cond:
            self.presence.on_alive(agent_id, False)
            self.barrier.on_leave(agent_id)

    def acted(self, seq: int) -> dict[str, tuple[float, float]]:
        """The forces the record says acted on tick seq."""
        for msg in self.record.force_msgs:
            if msg["seq"] == seq:
                return {a: tuple(v["f"]) for a, v in msg["forces"].items()}
        return {}

    def event_kinds(self, agent_id: str) -> list[str]:
        return [e["kind"] for e in self.record.event_msgs if e["agent_id"] == agent_id]


def test_the_tick_closes_when_every_live_agent_has_answered():
    rig = Rig(["a0", "a1"])
    rig.open()
    rig.answer("a0", 0, (1.0, 0.0))
    assert (rig.barrier.open_tick, rig.core.seq) == (0, 0)  # a1 is still awaited
    rig.answer("a1", 0, (0.0, 2.0))
    assert (rig.barrier.open_tick, rig.core.seq) == (1, 1)
    assert rig.acted(0) == {"a0": (1.0, 0.0), "a1": (0.0, 2.0)}
    assert [s.seq for s in rig.state.sent] == [0, 1]  # tick 1 went out once tick 0 closed
    assert rig.core.y[3] > 0 and rig.core.y[4] > 0  # the object was pushed by both


def test_the_next_state_goes_out_before_the_closed_tick_is_counted_recorded_and_shown():
    """The agents compute tick k+1 while the plant keeps the books of tick k."""
    rig = Rig(["a0"])
    seen = []  # (tick shown, the states out by then, ticks counted, ticks recorded)
    rig.barrier.tick_observers = (
        lambda tick: seen.append((tick.seq, [s.seq for s in rig.state.sent],
                                  rig.metrics.counted_ticks, len(rig.barrier.record.pending))),
    )  # fmt: skip
    rig.open()
    rig.answer("a0", 0, (1.0, 0.0))
    assert seen == [(0, [0, 1], 1, 1)]  # state 1 was out before tick 0 was shown
    assert rig.acted(0) == {"a0": (1.0, 0.0)}


def test_a_silent_agent_is_released_at_the_deadline_and_the_run_goes_on_without_it():
    timeout = 0.05
    rig = Rig(["a0"], timeout=timeout, duration=0.05)  # five ticks
    started = time.monotonic()
    assert rig.barrier.run() == "duration"
    assert time.monotonic() - started >= timeout  # tick 0 waited for a0 until its deadline
    assert rig.metrics.barrier_timeouts == 1  # then a0 was not waited for again
    assert rig.barrier.released == {"a0"}
    assert rig.event_kinds("a0") == ["join", "barrier_timeout"]
    assert [s["seq"] for s in rig.record.state_msgs] == [0, 1, 2, 3, 4]


def test_a_released_agent_that_answers_in_time_is_waited_for_again():
    rig = Rig(["a0", "a1"])
    rig.open()
    rig.answer("a1", 0, (1.0, 0.0))
    with rig.cond:
        rig.barrier.close_tick()  # what the deadline does
    assert rig.barrier.released == {"a0"} and rig.acted(0) == {"a1": (1.0, 0.0)}
    rig.answer("a1", 1, (1.0, 0.0))  # a1 alone closes tick 1
    assert rig.barrier.open_tick == 2
    rig.answer("a0", 2, (0.5, 0.0))  # a0 in time again (tick 2 still waits for a1)
    rig.answer("a1", 2, (1.0, 0.0))
    assert rig.acted(2) == {"a0": (0.5, 0.0), "a1": (1.0, 0.0)}
    assert rig.barrier.released == set()
    assert rig.event_kinds("a0") == ["join", "barrier_timeout", "barrier_rejoin"]
    rig.answer("a1", 3, (1.0, 0.0))
    assert rig.barrier.open_tick == 3  # tick 3 waits for a0 again


def test_an_answer_to_a_closed_tick_does_not_act_on_the_open_one():
    rig = Rig(["a0", "a1"])
    rig.open()
    rig.answer("a0", 0, (1.0, 0.0))
    rig.answer("a1", 0, (1.0, 0.0))
    assert rig.barrier.open_tick == 1
    rig.answer("a0", 0, (9.0, 9.0))  # tick 0 again, while tick 1 is open
    rig.answer("a1", 1, (2.0, 0.0))
    with rig.cond:
        rig.barrier.close_tick()  # tick 1's deadline: a0 never answered it
    assert rig.acted(0) == {"a0": (1.0, 0.0), "a1": (1.0, 0.0)}
    assert rig.acted(1) == {"a1": (2.0, 0.0)}  # the (9, 9) acted on no tick
    assert rig.metrics.late_answers == 1
    assert "late_answer" in rig.event_kinds("a0")


def test_the_first_answer_to_the_open_tick_acts_and_a_second_is_dropped():
    rig = Rig(["a0", "a1"])
    rig.open()
    rig.answer("a0", 0, (1.0, 0.0))
    rig.answer("a0", 0, (0.0, 0.0))  # e.g. a zero force on shutting down
    rig.answer("a1", 0, (0.0, 1.0))
    assert rig.acted(0) == {"a0": (1.0, 0.0), "a1": (0.0, 1.0)}
    assert rig.metrics.duplicate_answers == 1


def test_an_answer_overtaken_by_its_agents_leave_is_dropped_but_not_called_late():
    """Forces and liveliness reach the plant's code on two zenoh-python hand-off threads, so an
    agent's last answer, sent before its token went, can come after the leave that closed its
    tick."""
    rig = Rig(["a0", "a1"])
    rig.open()
    rig.answer("a0", 0, (1.0, 0.0))
    rig.leave("a1")  # the last one awaited: tick 0 closes without a1
    assert rig.barrier.open_tick == 1 and rig.acted(0) == {"a0": (1.0, 0.0)}
    rig.answer("a1", 0, (5.0, 0.0))  # a1's answer to tick 0, overtaken by its leave
    assert (rig.metrics.answers_after_leave, rig.metrics.late_answers) == (1, 0)
    rig.answer("a0", 1, (1.0, 0.0))
    assert rig.acted(1) == {"a0": (1.0, 0.0)}  # a1's answer acted on no tick
    with rig.cond:
        rig.presence.on_alive("a1", True)  # back: its lateness counts again
    rig.answer("a1", 0, (5.0, 0.0))
    assert (rig.metrics.answers_after_leave, rig.metrics.late_answers) == (1, 1)


def test_a_burst_of_answers_closes_the_tick_where_it_completes_and_the_rest_are_late():
    """on_answers: the answers of a burst in order, as one by one: the one that completes
    tick 0 closes it (the answers before it act on it), and a second answer to tick 0 after
    that is late, never applied to tick 1; a burst with answers to two ticks closes both."""
    rig = Rig(["a0", "a1", "a2"])
    rig.open()

    def row(agent_id: str, seq: int, fx: float) -> tuple:
        return (agent_id, seq, fx, 0.0, 0.0, None, None)  # a ForceRow

    rig.barrier.on_answers([row("a0", 0, 1.0), row("a1", 0, 2.0), row("a2", 0, 3.0),
                            row("a0", 0, 9.0)], time.monotonic())  # fmt: skip
    assert rig.acted(0) == {"a0": (1.0, 0.0), "a1": (2.0, 0.0), "a2": (3.0, 0.0)}
    assert rig.barrier.open_tick == 1 and rig.metrics.late_answers == 1
    rig.barrier.on_answers(
        [row(a, 1, 4.0) for a in ("a0", "a1", "a2")] + [row(a, 2, 5.0) for a in ("a2", "a1", "a0")],
        time.monotonic(),
    )
    assert rig.acted(1) == {a: (4.0, 0.0) for a in ("a0", "a1", "a2")}
    assert rig.acted(2) == {a: (5.0, 0.0) for a in ("a0", "a1", "a2")}
    assert rig.barrier.open_tick == 3 and rig.metrics.late_answers == 1


def test_an_unrated_agent_s_faulty_motor_still_acts_as_its_fault_says():
    """An agent without a rating whose motor is under a fault: what acts is the fault's
    force (a dead motor: none; an inverted one: the command turned round), not the command;
    its unrated, healthy neighbour's command acts as sent."""
    rig = Rig(["a0", "a1", "a2"])
    rig.barrier.actuators = ActuatorModel(
        [FaultWindow("motor_dead", 0.0, ("a0",)), FaultWindow("motor_inverted", 0.0, ("a1",))]
    )
    rig.open()
    for agent_id in ("a0", "a1", "a2"):
        rig.answer(agent_id, 0, (1.5, -0.5))
    assert rig.acted(0) == {"a0": (0.0, 0.0), "a1": (-1.5, 0.5), "a2": (1.5, -0.5)}
