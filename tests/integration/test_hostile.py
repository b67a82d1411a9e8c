"""Hostile processes in a run: a babbler flooding its keys, a second process claiming a live id.

A babbler (deploy/hostile.py, a side process of the launcher) sends 1000 malformed or
out-of-range messages a second on the run's keys. The plant drops each by the reason
bus/PROTOCOL.md gives (sections 6 and 7) and counts it in its summary, and the run converges:
in a run without credentials the babbler reaches every agent key; in a secured run it is an
insider with a spare agent credential, which Zenoh's access control holds to its own keys, and
an outsider without credentials cannot open a session at all.

A duplicate is the firmware of a live agent started a second time, with the same id (and in a
secured run the same credentials). The plant keeps the first claimant: the second's declaration
and forces are refused, one `duplicate_id` event names the id, and the run goes on as if the
second did not exist: no second join, and no leave when the duplicate dies.

Real processes through deploy.launcher; every wait is bounded; nothing is left running.
"""

from __future__ import annotations

import json
import sys
import threading
from contextlib import contextmanager

import pytest

from bus.keys import RunKeys
from bus.messages import PlantEvent, PlantState
from bus.security import OBSERVER_USER
from bus.session import Bus, BusConfig, free_loopback_port, loopback_endpoint
from deploy.hostile import babbler_argv
from deploy.launcher import Launcher, SideProcess
from plant.record import read_record
from tests.integration.conftest import started_launcher
from tests.integration.test_lockstep import FIG3, Watch, events_of

pytestmark = pytest.mark.timeout(120)

RATE = 1000.0  # [messages/s] the babbler's
WAIT = 60.0  # [s] wall: bound on a run
AGENTS = [f"a{i}" for i in range(len(FIG3))]

# What each kind of babble is counted as (bus/PROTOCOL.md section 6): decode drops by reason.
DECODE_REASONS = (
    "not_msgpack",  # garbage bytes
    "oversized",  # more than 4096 bytes
    "not_a_map",  # a msgpack array
    "bad_field_type",  # an int key; a str seq
    "old_version",  # schema 1
    "unknown_version",  # schema 99
    "wrong_type",  # a PlantState on a force key
    "missing_field",  # a force without seq, f, t_agent
    "removed_field",  # a force that still carries r
    "non_finite",  # NaN and infinite forces, a NaN mounting point
    "bad_shape",  # a force of three components
    "bad_value",  # a negative seq, negative ticks
    "key_mismatch",  # another agent's id on the babbler's own key
)


class ObserverWatch(Watch):
    """test_lockstep's Watch, logged in as the run's observer (a secured run)."""

    def __init__(self, launcher: Launcher) -> None:  # not super().__init__: a bare client
        assert launcher.secrets is not None
        keys = RunKeys(launcher.spec.run)
        self.lock = threading.Lock()
        self._time_waits = []
        self._event_waits = []
        credentials = str(launcher.secrets.credentials(OBSERVER_USER))
        config = BusConfig(
            mode="client", connect=(launcher.endpoint,), credentials_file=credentials
        )
        self.bus = Bus(config)
        self.bus.subscribe(keys.state, PlantState, self._on_state)
        self.bus.subscribe(keys.events, PlantEvent, self._on_event)


@contextmanager
def observing(launcher: Launcher):
    watch = ObserverWatch(launcher)
    try:
        yield watch
    finally:
        watch.close()


def babbler_report(launcher: Launcher, name: str = "babbler") -> dict:
    """The babbler's own account (its last stdout line), once it has exited."""
    lines = (launcher.spec.run_dir / f"{name}.log").read_text().strip().splitlines()
    return json.loads(lines[-1])


def babble_spec(make_spec, prefix: str, **kw):
    """A real-time Fig. 3 run with a second loopback endpoint for the babbler: its command line
    is fixed before the launcher picks its own port."""
    endpoint = loopback_endpoint(free_loopback_port())
    spec = make_spec(FIG3, prefix=prefix, listen=(endpoint,), **kw)
    return spec, endpoint


def assert_converged_with_its_own_agents(summary: dict, record) -> None:
    assert summary["converged"], summary
    assert summary["agents_seen"] == AGENTS and summary["agents_dropped"] == [], summary
    assert summary["agents_failed"] == {}, summary
    assert {f["agent_id"] for f in record.forces} == set(AGENTS)
    assert max(abs(v) for s in record.states for v in s["velocity"]) < 100.0  # no 1e300 N


def test_a_babbler_is_counted_by_reason_and_the_run_converges(make_spec):
    spec, endpoint = babble_spec(make_spec, "babble")
    side = [
        SideProcess("babbler", babbler_argv(sys.executable, spec.run, endpoint, None, RATE, 60))
    ]
    with started_launcher(spec, side_processes=side) as launcher:
        summary = launcher.wait(timeout=WAIT)
        babbler = launcher.helpers["babbler"]
        assert babbler.poll() is None, "the babbler stopped before the run did"
    assert babbler.returncode == 0  # it stopped on the launcher's SIGTERM, cleanly
    report = babbler_report(launcher)
    record = read_record(summary["record"])
    assert_converged_with_its_own_agents(summary, record)
    rejections = summary["rejections"]
    missing = [r for r in DECODE_REASONS if rejections.get(r, 0) == 0]
    assert not missing, f"no {missing} counted: {rejections}"
    # Well-formed but refused (section 7): a force and telemetry from an id without a token...
    assert summary["intruders"]["babbler"].keys() == {"AgentForce", "AgentTelemetry"}
    # (an aim at a victim before its token is in counts under the victim's id)
    intruders = summary["intruders"]
    assert summary["rejected"]["no_token"] == sum(sum(n.values()) for n in intruders.values())
    assert set(intruders) <= {"babbler", *AGENTS}, intruders
    # ... and forces on a live agent's own key, from the babbler's session: never acted.
    assert summary["rejected"]["duplicate_id"] > 0
    assert set(summary["duplicate_ids"]) <= set(AGENTS) and summary["duplicate_ids"]
    assert events_of(record, "duplicate_id")
    sent = report["sent"]
    assert report["babbler"] == "babbler" and report["failed"] == 0
    assert min(sent.values()) > 0 and len(sent) == 20, sent
    # What the plant counted is what reached it: never more than was sent.
    assert rejections["not_msgpack"] <= sent["garbage_bytes"]
    assert sum(rejections.values()) + sum(summary["rejected"].values()) <= report["messages"]
    print(f"babbler sent {report['messages']} in {report['wall_s']:.1f} s; {rejections}")


def test_a_babbler_with_a_spare_credential_is_held_to_its_own_keys_and_an_outsider_is_refused(
    make_spec,
):
    spec, endpoint = babble_spec(make_spec, "insider", secure=True)
    spare = spec.secrets_dir / "spare" / "hand0.cred"  # written by the launcher's start
    side = [
        SideProcess("babbler", babbler_argv(sys.executable, spec.run, endpoint, spare, RATE, 60)),
        SideProcess(
            "outsider",
            babbler_argv(sys.executable, spec.run, endpoint, None, RATE, 60)
            + ["--connect-timeout", "2"],
        ),
    ]
    with started_launcher(spec, side_processes=side) as launcher:
        summary = launcher.wait(timeout=WAIT)
        outsider = launcher.helpers["outsider"]
        outsider.wait(timeout=20)  # it gives up after its connect timeout
        assert launcher.helpers["babbler"].poll() is None
    assert outsider.returncode == 2
    outsider_log = (spec.run_dir / "outsider.log").read_text()
    assert "cannot open a Zenoh session" in outsider_log, outsider_log[-2000:]
    report = babbler_report(launcher)
    assert report["babbler"] == "hand0" and min(report["sent"].values()) > 0
    record = read_record(summary["record"])
    assert_converged_with_its_own_agents(summary, record)
    rejections = summary["rejections"]
    missing = [r for r in DECODE_REASONS if rejections.get(r, 0) == 0]
    assert not missing, f"no {missing} counted: {rejections}"
    assert summary["intruders"]["hand0"].keys() == {"AgentForce", "AgentTelemetry"}
    # Its forces on the agents' keys never reached the plant: Zenoh's access control drops them.
    assert "duplicate_id" not in summary["rejected"] and summary["duplicate_ids"] == {}
    assert set(summary["intruders"]) == {"hand0"}  # the outsider sent nothing


def test_a_second_process_with_a_live_agents_id_is_refused_and_the_run_goes_on(make_spec):
    spec = make_spec(FIG3, prefix="dup", secure=True, duration=6.0, end_on_settle=False)
    with started_launcher(spec) as launcher, observing(launcher) as watch:
        assert watch.sim_time(0.2).wait(WAIT), "the run did not start"
        refused = watch.event("duplicate_id", "a1")
        duplicate = launcher.start_helper("duplicate", launcher.agent_command(spec.agents[1]))
        assert refused.wait(30), "no duplicate_id event for a1"
        later = watch.sim_time(watch_time(launcher) + 0.5)  # its forces have been refused a while
        assert later.wait(WAIT)
        duplicate.kill()  # its link closes: a1's own token stays
        duplicate.wait(timeout=10)
        summary = launcher.wait(timeout=WAIT)
    record = read_record(summary["record"])
    assert_converged_with_its_own_agents(summary, record)
    assert summary["end_reason"] == "duration"
    [event] = events_of(record, "duplicate_id")
    assert event["agent_id"] == "a1" and event["data"]["session"] != event["data"]["claimant"]
    dup = summary["duplicate_ids"]
    assert set(dup) == {"a1"} and dup["a1"]["AgentHardware"] > 0 and dup["a1"]["AgentForce"] > 0
    assert summary["rejected"]["duplicate_id"] == sum(dup["a1"].values())
    assert sorted(e["agent_id"] for e in events_of(record, "join")) == AGENTS  # one join each
    assert not events_of(record, "leave") and not events_of(record, "stale")
    assert summary["rejections"] == {} and summary["intruders"] == {}


def watch_time(launcher: Launcher) -> float:
    """The sim time the launcher's monitor last saw."""
    assert launcher.monitor is not None
    return launcher.monitor.snapshot()[0]
