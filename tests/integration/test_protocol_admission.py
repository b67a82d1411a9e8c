"""Over the real bus, what an outsider with the run's endpoint and no credentials can no longer do.

The test's own bus client joins a Fig. 3 lockstep run as three outsiders at once: `ghost`
answers every state with a 1e9 N force but never declares a token, `mute` declares a token but
never its hardware, and a schema-1 sender puts a v1 force (with its own `r`) on `ghost`'s key.
The plant must start with the four declared agents only, never wait for `mute` (no barrier
timeout: the run takes its normal wall time), never apply `ghost`'s force, and name them:
`ghost` in `intruders` and an `intruder` event, `mute` in `silent_tokens`, the v1 force in
`rejections` as `old_version`.
"""

from __future__ import annotations

import threading

import msgpack
import pytest

from bus.keys import RunKeys
from bus.messages import AgentForce, PlantState
from bus.session import Bus, BusConfig
from plant.record import read_record
from tests.integration.test_lockstep import FIG3, events_of

pytestmark = pytest.mark.timeout(120)

DURATION = 1.0  # [s] sim
WAIT = 60.0  # [s] wall
BARRIER_TIMEOUT = 5.0  # [s] wall per tick: one wait for `mute` would be this long
DECLARE_TIMEOUT = 0.2  # [s] wall: `mute` is reported as silent after this


class Outsiders:
    """One bus client: a tokenless force sender, a silent token, a schema-1 sender."""

    def __init__(self, run: str, endpoint: str) -> None:
        self.keys = keys = RunKeys(run)
        self.lock = threading.Lock()
        self.sent = 0
        self.bus = Bus(BusConfig(mode="client", connect=(endpoint,)))
        self.force = self.bus.publisher(keys.force("ghost"))
        self.bus.subscribe(keys.state, PlantState, self._on_state)
        self.bus.declare_token(keys.alive("mute"))

    def _on_state(self, _key: str, msg: PlantState) -> None:
        with self.lock:
            self.force.put(AgentForce("ghost", msg.seq, (1e9, 0.0), msg.t))
            if self.sent == 0:
                v1 = {"v": 1, "type": "AgentForce", "agent_id": "ghost", "seq": msg.seq,
                      "f": [1e9, 0.0], "r": [0.2, 0.0], "t_agent": 0.0}  # fmt: skip
                self.force.put_raw(msgpack.packb(v1))
            self.sent += 1

    def close(self) -> None:
        self.bus.close(timeout=2.0)


def test_outsiders_are_refused_named_and_do_not_stall_the_run(make_spec, launch):
    spec = make_spec(
        FIG3,
        prefix="outsiders",
        clock="lockstep",
        duration=DURATION,
        end_on_settle=False,
        extra_plant_args=(
            "--agents", str(len(FIG3)),
            "--barrier-timeout", repr(BARRIER_TIMEOUT),
            "--declare-timeout", repr(DECLARE_TIMEOUT),
        ),
    )  # fmt: skip
    launcher = launch(spec)
    outsiders = Outsiders(spec.run, launcher.endpoint)
    try:
        summary = launcher.wait(timeout=WAIT)
    finally:
        outsiders.close()
    record = read_record(summary["record"])
    assert summary["end_reason"] == "duration", summary
    assert outsiders.sent > 0  # ghost did answer states
    # Only the declared agents took part, and nobody waited for the mute token.
    assert sorted(summary["agents_seen"]) == [f"a{i}" for i in range(len(FIG3))]
    assert summary["barrier_timeouts"] == 0 and not events_of(record, "barrier_timeout")
    assert summary["wall_time"] < BARRIER_TIMEOUT, summary  # not one tick's deadline waited
    # ghost's force never acted, and ghost is named.
    assert all(f["agent_id"] != "ghost" for f in record.forces)
    assert summary["intruders"] == {"ghost": {"AgentForce": summary["rejected"]["no_token"]}}
    assert summary["rejected"]["no_token"] >= 1
    assert [e["data"]["reason"] for e in events_of(record, "intruder", "ghost")] == ["no_token"]
    # mute is reported as a token that never declared; the v1 force by its reason.
    assert summary["silent_tokens"] == ["mute"]
    assert events_of(record, "silent_token", "mute")
    assert summary["rejections"].get("old_version") == 1, summary["rejections"]
    assert max(abs(x) for s in record.states for x in s["velocity"]) < 100.0  # not 1e9 N
