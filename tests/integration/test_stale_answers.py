"""A lockstep answer tagged with an old tick never acts on the tick that is open.

The test's own bus client is a fifth agent of a Fig. 3 lockstep run. On every state k it first
sends a distinctive force tagged k - 1 (a tick the plant has already closed: it published state k
only after closing it), then its real answer tagged k. The old-tagged force reaches the plant
while tick k is open, before the answer that closes it (one publisher, one link: in order). Judged
by the force values the plant recorded: the distinctive force never acted, the real one acted on
every tick.
"""

from __future__ import annotations

import threading

import pytest

from bus.keys import RunKeys
from bus.messages import AgentForce, AgentHardware, PlantState
from bus.session import Bus, BusConfig
from plant.record import read_record
from tests.integration.test_lockstep import FIG3

pytestmark = pytest.mark.timeout(120)

AGENT = "x9"
MOUNT = (-0.137, 0.0925)  # [m] object frame
ANSWER = (0.0125, -0.0375)  # [N] its real answer, small: the run still settles
OLD_TAGGED = (2.71828, -3.14159)  # [N] sent tagged with the closed tick, must never act
DURATION = 1.5  # [s] sim
WAIT = 60.0  # [s] wall


class OldTickAgent:
    """A bus client that answers each state twice: an old-tagged force, then its real one."""

    def __init__(self, run: str, endpoint: str) -> None:
        keys = RunKeys(run)
        self.old_sent = 0
        self.answered = 0
        self.lock = threading.Lock()
        self.bus = Bus(BusConfig(mode="client", connect=(endpoint,)))
        self.force = self.bus.publisher(keys.force(AGENT))
        self.bus.subscribe(keys.state, PlantState, self._on_state)
        hardware = self.bus.publisher(keys.hardware(AGENT))
        hardware.wait_for_subscribers(10.0)
        hardware.put(AgentHardware(AGENT, MOUNT))  # before the token (bus/PROTOCOL.md)
        self.bus.declare_token(keys.alive(AGENT))

    def _on_state(self, _key: str, msg: PlantState) -> None:
        with self.lock:
            if msg.seq >= 1:
                self.force.put(AgentForce(AGENT, msg.seq - 1, OLD_TAGGED, msg.t))
                self.old_sent += 1
            self.force.put(AgentForce(AGENT, msg.seq, ANSWER, msg.t))
            self.answered += 1

    def close(self) -> None:
        self.bus.close(timeout=2.0)


def test_an_answer_tagged_with_a_closed_tick_never_acts_on_the_open_one(make_spec, launch):
    spec = make_spec(
        FIG3,
        prefix="oldtick",
        clock="lockstep",
        duration=DURATION,
        end_on_settle=False,
        extra_plant_args=("--agents", str(len(FIG3) + 1)),  # the clock starts with x9 present
    )
    launcher = launch(spec)
    agent = OldTickAgent(spec.run, launcher.endpoint)
    try:
        summary = launcher.wait(timeout=WAIT)
    finally:
        agent.close()
    record = read_record(summary["record"])
    assert summary["end_reason"] == "duration", summary
    ticks = [s["seq"] for s in record.states]
    assert ticks == list(range(summary["ticks"])) and len(ticks) >= 100
    mine = [f for f in record.forces if f["agent_id"] == AGENT]
    assert all(tuple(f["f"]) != OLD_TAGGED for f in mine), "an old-tagged force acted"
    # Its real answer acted on every tick: the plant did take this agent's forces.
    assert [f["seq"] for f in mine] == ticks
    assert {tuple(f["f"]) for f in mine} == {ANSWER}
    # The old-tagged forces did reach the plant (dropped as answers to closed ticks).
    assert agent.old_sent >= len(ticks) - 1
    assert summary["late_answers"] >= (len(ticks) - 1) // 2, summary
