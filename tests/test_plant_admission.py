"""Who the plant lets act on the object (no bus, no process): declarations, ratings, seq rules.

Each test drives the plant's pieces directly (plant.presence, plant.lockstep, plant.realtime)
and judges by what the record was given: the forces that acted and the events.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from agent_fw.faults import FaultWindow
from bus.messages import AgentForce, AgentHardware
from plant.actuators import ActuatorModel
from plant.core import PlantConfig, PlantCore
from plant.metrics import RunMetrics
from plant.outlets import EventLog, StatePublisher
from plant.presence import Presence
from plant.realtime import RealtimeStepper
from plant.tick_record import TickRecorder
from tests.test_plant_barrier import R_I, ListOutlet, ListRecord, Rig


def declare(rig: Rig, agent_id: str, r=R_I, f_max: float | None = None) -> None:
    with rig.cond:
        rig.presence.on_hardware(AgentHardware(agent_id, r, f_max))


def token(rig: Rig, agent_id: str) -> None:
    with rig.cond:
        rig.presence.on_alive(agent_id, True)


# --- lockstep ---------------------------------------------------------------------------------


def test_a_force_from_a_token_without_declaration_does_not_act_and_is_counted():
    rig = Rig(["a0"])
    token(rig, "u0")  # a token, no declaration
    rig.open()
    assert rig.barrier.waiting == {"a0"}  # not waited for
    rig.answer("u0", 0, (5.0, 0.0))
    rig.answer("a0", 0, (1.0, 0.0))
    assert rig.acted(0) == {"a0": (1.0, 0.0)}
    assert rig.presence.rejected == {"undeclared": 1}
    assert rig.presence.intruders == {}  # it has a token: not an intruder
    assert "refused" in rig.event_kinds("u0")


def test_a_declaration_held_before_its_token_counts_the_agent_in_when_the_token_comes():
    rig = Rig([])
    declare(rig, "a0", r=(0.0, 0.2))
    assert rig.presence.live == set()  # no token yet
    token(rig, "a0")
    assert rig.presence.live == {"a0"}
    rig.open()
    assert rig.barrier.waiting == {"a0"}
    rig.answer("a0", 0, (1.0, 0.0))
    msg = next(m for m in rig.record.force_msgs if m["seq"] == 0)
    assert tuple(msg["forces"]["a0"]["r"]) == (0.0, 0.2)  # at the declared point
    (join,) = [e for e in rig.record.event_msgs if e["kind"] == "join"]
    assert (join["data"]["r_x"], join["data"]["r_y"], join["data"]["f_max"]) == (0.0, 0.2, None)


def test_a_second_different_declaration_is_refused_and_the_first_holds():
    rig = Rig(["a0"])  # declared at R_I
    declare(rig, "a0", r=R_I)  # the same again: no news
    assert rig.presence.rejected == {}
    declare(rig, "a0", r=(5.0, 5.0))  # an attempt to move the mounting point
    assert rig.presence.rejected == {"redeclared": 1}
    rig.open()
    rig.answer("a0", 0, (1.0, 0.0))
    msg = next(m for m in rig.record.force_msgs if m["seq"] == 0)
    assert tuple(msg["forces"]["a0"]["r"]) == R_I


def claim(rig: Rig, agent_id: str, session: str, r=R_I) -> None:
    """Session ``session`` declares ``agent_id`` and (as Zenoh reports it) its token."""
    with rig.cond:
        rig.presence.on_hardware(AgentHardware(agent_id, r), session)
        rig.presence.on_alive(agent_id, True)


def answer_from(rig: Rig, session: str, agent_id: str, seq: int, f) -> None:
    rig.barrier.on_force(AgentForce(agent_id, seq, f, 0.0, 0.0), time.monotonic(), session)


def test_a_second_session_claiming_a_live_id_is_refused_and_reported_once():
    rig = Rig([])
    claim(rig, "a0", "first")
    claim(rig, "a0", "second")  # the same declaration, from another session
    rig.open()
    answer_from(rig, "second", "a0", 0, (9.0, 0.0))  # comes first: refused, tick still open
    assert rig.barrier.open_tick == 0 and rig.barrier.waiting == {"a0"}
    answer_from(rig, "first", "a0", 0, (1.0, 0.0))
    assert rig.acted(0) == {"a0": (1.0, 0.0)}
    answer_from(rig, "second", "a0", 1, (9.0, 0.0))
    with rig.cond:
        rig.presence.on_hardware(AgentHardware("a0", (0.0, 0.2)), "second")  # moved: no matter
    answer_from(rig, "first", "a0", 1, (2.0, 0.0))
    assert rig.acted(1) == {"a0": (2.0, 0.0)}
    assert rig.presence.rejected == {"duplicate_id": 4}
    assert rig.presence.duplicates == {"a0": {"AgentHardware": 2, "AgentForce": 2}}
    assert rig.metrics.duplicate_answers == 0  # refused before the barrier, never an answer
    assert rig.event_kinds("a0") == ["join", "duplicate_id"]  # one join: no second claim
    [event] = [e for e in rig.record.event_msgs if e["kind"] == "duplicate_id"]
    assert (event["data"]["session"], event["data"]["claimant"]) == ("second", "first")
    assert event["data"]["type"] == "AgentHardware"


def test_once_the_token_goes_the_next_session_to_declare_claims_the_id():
    rig = Rig([])
    claim(rig, "a0", "first")
    rig.open()
    answer_from(rig, "first", "a0", 0, (1.0, 0.0))
    rig.leave("a0")
    claim(rig, "a0", "restarted")  # declaration before the token, as an agent joins
    with rig.cond:
        assert rig.presence.live == {"a0"}
        assert not rig.presence.admit("a0", "AgentForce", "first")
        assert rig.presence.admit("a0", "AgentForce", "restarted")
    assert rig.presence.rejected == {"duplicate_id": 1}


def test_a_force_above_the_rating_acts_clipped_to_it_with_its_direction_kept():
    rig = Rig([])
    declare(rig, "a0", f_max=2.0)
    token(rig, "a0")
    rig.open()
    rig.answer("a0", 0, (3e9, 4e9))  # 5e9 N asked of a 2 N motor
    f = np.array(rig.acted(0)["a0"])
    assert np.linalg.norm(f) == pytest.approx(2.0, rel=1e-12)
    assert f == pytest.approx(np.array([0.6, 0.8]) * 2.0, rel=1e-12)
    assert rig.metrics.forces_clamped == 1
    rig.answer("a0", 1, (0.0, 3.0))  # just above the rating: clipped too
    assert rig.acted(1)["a0"] == pytest.approx((0.0, 2.0), rel=1e-12)


def test_a_force_within_the_rating_acts_unchanged():
    rig = Rig([])
    declare(rig, "a0", f_max=2.0)
    token(rig, "a0")
    rig.open()
    f = (2.0 / math.sqrt(2.0), 2.0 / math.sqrt(2.0))  # |f| = 2 up to rounding
    rig.answer("a0", 0, f)
    assert rig.acted(0)["a0"] == f  # bit for bit
    assert rig.metrics.forces_clamped == 0


def test_an_answer_from_an_id_without_token_is_an_intruder_and_does_not_act():
    rig = Rig(["a0"])
    rig.open()
    rig.answer("ghost", 0, (1e9, 0.0))
    rig.answer("a0", 0, (1.0, 0.0))
    assert rig.acted(0) == {"a0": (1.0, 0.0)}
    assert rig.presence.rejected == {"no_token": 1}
    assert rig.presence.intruders == {"ghost": {"AgentForce": 1}}
    assert rig.event_kinds("ghost") == ["intruder"]


def test_a_silent_token_does_not_hold_the_barrier():
    timeout = 5.0
    rig = Rig(["a0"], timeout=timeout, duration=0.05)
    token(rig, "mute")  # never declares
    answering = threading.Event()

    def answer_every_tick() -> None:  # a0 answers each state as it goes out
        answered = -1
        deadline = time.monotonic() + 10.0
        while not answering.is_set() and time.monotonic() < deadline:
            sent = [s.seq for s in rig.state.sent]
            if sent and sent[-1] > answered:
                answered = sent[-1]
                rig.answer("a0", answered, (0.0, 0.0))
            time.sleep(1e-3)

    thread = threading.Thread(target=answer_every_tick)
    thread.start()
    started = time.monotonic()
    try:
        assert rig.barrier.run() == "duration"
    finally:
        answering.set()
        thread.join(10.0)
    assert time.monotonic() - started < timeout  # no tick waited for the mute token
    assert rig.metrics.barrier_timeouts == 0


def test_a_silent_token_is_reported_once_after_the_declaration_bound():
    rig = Rig([])
    rig.presence.declare_timeout = 0.0
    token(rig, "mute")
    rig.presence.apply()
    rig.presence.apply()
    assert rig.event_kinds("mute") == ["silent_token"]
    assert rig.presence.silent == {"mute"}


def test_at_the_end_of_a_run_every_token_still_undeclared_is_silent():
    """A run shorter than the declaration bound still names the token that never declared."""
    rig = Rig([])
    rig.presence.declare_timeout = 3600.0
    token(rig, "mute")
    rig.presence.apply()
    assert rig.presence.silent == set()  # within the bound: not yet
    rig.presence.apply(final=True)
    assert rig.event_kinds("mute") == ["silent_token"]
    assert rig.presence.silent == {"mute"}


# --- real time --------------------------------------------------------------------------------


class ListInbox:
    """Stands in for bus.session.Inbox: hands out the forces it was given."""

    foreign_stamps = 0

    def __init__(self) -> None:
        self.items: list[tuple[str, AgentForce, float | None, str]] = []

    def drain_forces(self) -> list[tuple[str, int, float, float, float, float | None, str]]:
        items, self.items = self.items, []
        return [
            (m.agent_id, m.seq, *m.f, m.dwell, arrival, sender) for _, m, arrival, sender in items
        ]


class Stepper:
    """A real-time stepper over a real PlantCore whose tick is set by hand."""

    def __init__(self, declared: dict[str, float | None]) -> None:
        self.core = PlantCore(PlantConfig(tick_rate=100.0, stale_timeout=0.05))
        self.cond = threading.Condition()
        self.record = ListRecord()
        self.metrics = RunMetrics(expected_agents=0)
        events = EventLog(self.core, self.record, ListOutlet())
        self.presence = Presence(self.cond, self.core, events)
        self.inbox = ListInbox()
        self.stepper = RealtimeStepper(
            self.core, threading.Event(), self.presence, self.inbox, self.metrics,
            TickRecorder(self.record, self.core.config.tick_period, 1), events,
            StatePublisher(self.core, self.metrics, ListOutlet(), ListOutlet(), lockstep=False),
        )  # fmt: skip
        with self.cond:
            for agent_id, f_max in declared.items():
                self.presence.on_hardware(AgentHardware(agent_id, R_I, f_max))
                self.presence.on_alive(agent_id, True)

    def arrive(self, agent_id: str, seq: int, f=(1.0, 0.0), sender: str = "") -> list[int]:
        """Hand the stepper one force (from session ``sender``); the seqs of the forces it
        admitted."""
        force = AgentForce(agent_id, seq, f, 0.0)
        self.inbox.items.append(("k", force, time.monotonic(), sender))
        return [seq for _, _, seq, _, _ in self.stepper.take_arrivals()]


def test_realtime_refuses_a_seq_the_plant_never_published():
    s = Stepper({"a0": None})
    s.core.seq = 10  # state 10 is the newest out
    assert s.arrive("a0", 10) == [10]
    assert s.arrive("a0", 11) == []
    assert s.arrive("a0", 100_000) == []
    assert s.presence.rejected == {"seq_ahead": 2}


def test_realtime_refuses_a_seq_older_than_the_staleness_bound_in_ticks():
    s = Stepper({"a0": None, "a1": None})
    s.core.seq = 100
    bound = s.core.config.stale_ticks
    assert bound == 5  # 50 ms at 100 Hz
    assert s.arrive("a0", 100 - bound) == [100 - bound]
    assert s.arrive("a1", 100 - bound - 1) == []
    assert s.arrive("a1", 0) == []
    assert s.presence.rejected == {"seq_stale": 2}


def test_realtime_refuses_a_seq_that_goes_backwards_for_its_agent():
    s = Stepper({"a0": None, "a1": None})
    s.core.seq = 20
    assert s.arrive("a0", 19) == [19]
    assert s.arrive("a0", 19) == [19]  # the same state again: allowed
    assert s.arrive("a0", 18) == []
    assert s.arrive("a1", 18) == [18]  # per agent
    assert s.presence.rejected == {"seq_backwards": 1}


def test_realtime_refuses_undeclared_and_tokenless_forces_and_names_the_intruder():
    s = Stepper({"a0": None})
    with s.cond:
        s.presence.on_alive("u0", True)  # token, no declaration
    s.core.seq = 3
    assert s.arrive("u0", 3) == []
    assert s.arrive("ghost", 3) == []
    assert s.arrive("a0", 3) == [3]
    assert s.presence.rejected == {"undeclared": 1, "no_token": 1}
    assert s.presence.intruders == {"ghost": {"AgentForce": 1}}
    s.presence.apply()
    kinds = {(e["kind"], e["agent_id"]) for e in s.record.event_msgs}
    assert {("refused", "u0"), ("intruder", "ghost")} <= kinds


def test_realtime_applies_a_force_at_the_declared_point_clipped_to_the_rating():
    s = Stepper({"a0": 1.5})
    s.core.seq = 0
    s.inbox.items.append(("k", AgentForce("a0", 0, (0.0, -1e9), 0.0), time.monotonic(), ""))
    (arrival,) = s.stepper.take_arrivals()
    s.stepper._apply([arrival])
    slot = s.core.forces["a0"]
    assert slot.r == R_I
    assert slot.f == pytest.approx((0.0, -1.5), rel=1e-12)
    assert s.metrics.forces_clamped == 1


def test_an_answer_admitted_in_time_but_due_only_after_the_plant_stepped_on_does_not_act():
    """A plant catching up after a stall (a plant freeze) steps many ticks in a moment of wall
    time: an answer admitted at tick 100 whose arrival comes due at tick 190 is an answer to
    a state 90 ticks old, not a fresh force."""
    s = Stepper({"a0": None, "a1": None})
    s.core.seq = 100
    s.inbox.items += [("k", AgentForce(a, 99, (1.0, 0.0), 0.0), 1.0, "") for a in ("a0", "a1")]
    due_now, due_later = s.stepper.take_arrivals()  # both within the bound when drained
    s.stepper._apply([due_now])  # due at once: acts
    s.core.seq = 190
    s.stepper._apply([due_later])  # due 90 ticks on: refused as stale
    assert set(s.core.forces) == {"a0"}
    assert s.presence.rejected == {"seq_stale": 1}


def test_realtime_refuses_a_force_for_a_member_from_another_session():
    s = Stepper({"a0": None})  # declared by an unnamed session ("")
    s.core.seq = 3
    assert s.arrive("a0", 3, sender="") == [3]
    assert s.arrive("a0", 3, (1e300, 0.0), sender="babbler") == []
    assert s.arrive("a0", 3, sender="?") == []
    assert s.presence.rejected == {"duplicate_id": 2}
    assert s.presence.duplicates == {"a0": {"AgentForce": 2}}


def test_status_from_a_declaration_waiting_for_its_token_is_no_intruder_but_from_others_is():
    rig = Rig([])
    with rig.cond:
        rig.presence.on_hardware(AgentHardware("a0", (0.0, 0.2)), "first")  # token not in yet
        assert rig.presence.admit_status("a0", "first")  # its put overtook its token
        assert not rig.presence.admit_status("a0", "other")  # another session: no token
        assert not rig.presence.admit_status("ghost", "first")  # no declaration, no token
        rig.presence.on_alive("a0", True)
        assert rig.presence.admit_status("a0", "first")
        assert not rig.presence.admit_status("a0", "other")  # a second session, a member's id
    assert rig.presence.rejected == {"no_token": 2, "duplicate_id": 1}
    assert rig.presence.intruders == {"a0": {"AgentTelemetry": 1}, "ghost": {"AgentTelemetry": 1}}


def test_an_agent_whose_force_went_stale_recovers_with_its_next_force():
    """The stale event when its force expires, and the recovered event when a force of it
    acts again (and none for an agent that never went stale)."""
    s = Stepper({"a0": None, "a1": None})
    s.core.seq = 10
    t0 = time.monotonic() - 1.0  # arrivals in the past (one later than now is taken as now)
    s.inbox.items += [("k", AgentForce(a, 10, (1.0, 0.0), 0.0), t0, "") for a in ("a0", "a1")]
    s.stepper._apply(s.stepper.take_arrivals())
    assert s.core.expire(t0 + 0.01) == []
    s.inbox.items.append(("k", AgentForce("a1", 10, (1.0, 0.0), 0.0), t0 + 0.06, ""))
    s.stepper._apply(s.stepper.take_arrivals())
    for agent_id in s.core.expire(t0 + 0.07):  # a0's force is 70 ms old, a1's 10 ms
        s.presence.went_stale(agent_id, s.core.config.stale_timeout)
    s.core.seq = 11
    s.inbox.items += [
        ("k", AgentForce(a, 11, (1.0, 0.0), 0.0), t0 + 0.08, "") for a in ("a0", "a1")
    ]
    s.stepper._apply(s.stepper.take_arrivals())
    kinds = [(e["kind"], e["agent_id"]) for e in s.record.event_msgs if e["kind"] != "join"]
    assert kinds == [("stale", "a0"), ("recovered", "a0")]
    assert set(s.core.forces) == {"a0", "a1"}


def test_realtime_an_unrated_agent_s_faulty_motor_still_acts_as_its_fault_says():
    s = Stepper({"a0": None, "a1": None})
    s.stepper.actuators = ActuatorModel([FaultWindow("motor_dead", 0.0, ("a0",))])
    s.core.seq = 3
    for agent_id in ("a0", "a1"):
        s.inbox.items.append(("k", AgentForce(agent_id, 3, (1.5, -0.5), 0.0), 1.0, ""))
    s.stepper._apply(s.stepper.take_arrivals())
    assert s.core.forces["a0"].f == (0.0, 0.0)
    assert s.core.forces["a1"].f == (1.5, -0.5)
