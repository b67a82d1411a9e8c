"""The swarm over the bus: plant and agent processes, real Zenoh on 127.0.0.1, on 2 cores.

Each test starts real processes through deploy.launcher and reads the MCAP record the plant
wrote. Waits are bounded (the launcher's wait has a timeout; the fixture reaps everything).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from bus.keys import RunKeys
from bus.messages import AgentForce, PlantState, encode
from bus.scheduling import current_scheduling, realtime_permitted
from bus.session import Bus, BusConfig
from deploy.launcher import AgentSpec, FaultWindow, Join
from plant.model import ObjectParams, rim_points
from plant.record import read_record
from plant.reference import SETTLE_THRESHOLD, Scenario, simulate
from tests.integration.conftest import pid_alive

pytestmark = pytest.mark.timeout(180)

FIG3 = (0.0, 90.0, 100.0, 220.0)
RATE = 100.0


def reference_settling(angles, rate=RATE) -> float:
    scenario = Scenario(r=rim_points(angles, 0.2), params=ObjectParams(), rate=rate)
    return simulate(scenario).settling_time


def forces_by_agent(record) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for f in record.forces:
        out.setdefault(f["agent_id"], []).append(f)
    return out


def events_of(record, kind: str, agent_id: str | None = None) -> list[dict]:
    return [
        e
        for e in record.events
        if e["kind"] == kind and (agent_id is None or e["agent_id"] == agent_id)
    ]


FRESH_ENOUGH = 0.95  # share of fresh ticks below which a real-time run is not judged by timing


def no_agent_left(summary: dict) -> bool:
    """No agent's token went during the run (a stale spell on a loaded machine is no leave)."""
    return not [a for a, why in summary["agents_gone"].items() if why == "left"]


def test_fig3_over_the_bus_matches_the_sampled_reference(make_spec, launch):
    spec = make_spec(FIG3, prefix="fig3")
    summary = launch(spec).wait(timeout=120)
    assert summary["converged"], summary
    assert sorted(summary["agents_seen"]) == ["a0", "a1", "a2", "a3"]
    assert no_agent_left(summary)
    # The record reads back complete, and the summary's settling time is the record's: the
    # last entry into ||e|| <= 0.01, recomputed here from the recorded error vectors.
    record = read_record(summary["record"])
    assert record.complete and record.summary is not None
    seqs = [s["seq"] for s in record.states]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "a tick is missing in /state"
    assert len(record.states) == summary["ticks"]
    t = record.state_array("t")
    outside = np.flatnonzero(np.linalg.norm(record.state_array("e"), axis=1) > SETTLE_THRESHOLD)
    assert outside.size and outside[-1] + 1 < len(t), "the record never settled"
    assert t[outside[-1]] <= summary["settling_time"] <= t[outside[-1] + 1], summary
    assert {f["agent_id"] for f in record.forces} == {"a0", "a1", "a2", "a3"}
    assert [e["kind"] for e in record.events][-1] == "end"
    assert record.scenario["run"] == spec.run
    # The sampled reference assumes forces that act within about a period of their state: on
    # a machine too loaded to keep the agents' ticks fresh that comparison says nothing.
    if summary["fresh_tick_share"] < FRESH_ENOUGH or summary["plant_stalls"]:
        pytest.skip(
            f"machine too loaded to compare with the sampled reference: fresh ticks "
            f"{summary['fresh_tick_share']:.1%}, plant stalls {summary['plant_stalls']}"
        )
    ref = reference_settling(FIG3)
    assert abs(summary["settling_time"] - ref) <= 0.10 * ref, (summary["settling_time"], ref)


def test_sigkilled_agent_is_dropped_and_the_others_converge(make_spec, launch):
    stale = 0.05
    spec = make_spec(
        FIG3, prefix="kill", stale_timeout=stale, faults=(FaultWindow("kill", 1.0, ("a1",)),)
    )
    launcher = launch(spec)
    summary = launcher.wait(timeout=120)
    assert launcher.agents["a1"].returncode == -signal.SIGKILL
    assert summary["converged"], summary
    assert "a1" in summary["agents_dropped"]
    record = read_record(summary["record"])
    leave = events_of(record, "leave", "a1") + events_of(record, "stale", "a1")
    assert leave, record.events
    last = forces_by_agent(record)["a1"][-1]
    # The last tick a1's force acted: held no longer than the staleness timeout since it
    # arrived (a1's last sign of life). Measured from the state it was computed from instead,
    # this bound failed under load, where that force could itself be 20-30 ms late.
    assert last["held"] <= stale + 1e-9, last
    assert all(f["t"] <= leave[0]["t"] for f in forces_by_agent(record)["a1"])
    # The three survivors went on and settled.
    assert max(s["t"] for s in record.states) > last["t"] + 1.0


def test_a_frozen_agents_force_stops_acting_within_the_staleness_timeout(make_spec, launch):
    """SIGSTOP one agent: its link stays up (its liveliness lease is 1 s), so only the plant's
    staleness expiry can take its last force off the object. Judged by the recorded forces: no
    tick applied a2's force longer than the timeout after it arrived, and ticks with a2 still
    counted alive went on without it. Then SIGCONT, and a2 ends with the run."""
    stale = 0.05
    stop_at, stopped_for = 1.0, 0.4  # [s] sim
    spec = make_spec(FIG3, prefix="stop", stale_timeout=stale, end_on_settle=False, duration=3.0)
    launcher = launch(spec)
    keys = RunKeys(spec.run)
    reached = {stop_at: threading.Event(), stop_at + stopped_for: threading.Event()}

    def on_state(_key: str, msg: PlantState) -> None:
        for t, ev in reached.items():
            if msg.t >= t:
                ev.set()

    stopped = False
    try:
        with Bus(BusConfig(mode="client", connect=(launcher.endpoint,))) as watch:
            watch.subscribe(keys.state, PlantState, on_state)
            assert reached[stop_at].wait(60), "the run did not get to the stop time"
            launcher.signal_agent("a2", signal.SIGSTOP)
            stopped = True
            assert reached[stop_at + stopped_for].wait(60), "the run stalled with a2 stopped"
            launcher.signal_agent("a2", signal.SIGCONT)
            stopped = False
            watch.close(timeout=2.0)
        summary = launcher.wait(timeout=120)
    finally:
        if stopped:
            launcher.signal_agent("a2", signal.SIGCONT)
    record = read_record(summary["record"])
    a2 = forces_by_agent(record)["a2"]
    worst = max(a2, key=lambda f: f["held"])
    assert worst["held"] <= stale + 1e-9, worst
    # a2's force was off the object for the stop, while a2 was still counted alive: the
    # expiry took it off, not its leave.
    acted = sorted(f["t"] for f in a2)
    gaps = [(a, b) for a, b in zip(acted, acted[1:], strict=False) if b - a > stopped_for / 2]
    assert gaps, "a2's force never stopped acting"
    gap_start, gap_end = gaps[0]
    during = [s for s in record.states if gap_start < s["t"] < gap_end]
    assert any(s["agents_alive"] == 4 for s in during), "a2 was dropped by its leave instead"
    launcher.close()
    assert launcher.agents["a2"].poll() is not None, "a2 still runs after the run"


def test_agent_started_mid_run_joins_and_is_recorded(make_spec, launch):
    join_at = 1.0
    newcomer = AgentSpec("j0", tuple(rim_points([45.0], 0.2)[0]), 4)
    spec = make_spec(FIG3, prefix="join", joins=(Join(join_at, newcomer),))
    summary = launch(spec).wait(timeout=120)
    assert "j0" in summary["agents_seen"]
    record = read_record(summary["record"])
    joins = events_of(record, "join", "j0")
    assert joins and joins[0]["t"] >= join_at
    j0_forces = forces_by_agent(record)["j0"]
    assert j0_forces and min(f["t"] for f in j0_forces) >= joins[0]["t"]
    assert summary["converged"], summary


def test_two_runs_in_parallel_do_not_cross_talk(make_spec, launch):
    spec_a = make_spec((0.0, 180.0), prefix="para")
    spec_b = make_spec((90.0, 270.0), prefix="parb", target=(-1.0, 0.5, -0.5))
    spec_b = replace(
        spec_b, agents=tuple(replace(a, agent_id=f"b{i}") for i, a in enumerate(spec_b.agents))
    )
    la, lb = launch(spec_a), launch(spec_b)
    results: dict[str, dict] = {}

    def wait(name, launcher):
        results[name] = launcher.wait(timeout=120)

    t = threading.Thread(target=wait, args=("a", la))
    t.start()
    wait("b", lb)
    t.join(timeout=130)
    assert not t.is_alive()
    assert sorted(results["a"]["agents_seen"]) == ["a0", "a1"]
    assert sorted(results["b"]["agents_seen"]) == ["b0", "b1"]
    for name, target in (("a", (1.0, 1.0, 1.0)), ("b", (-1.0, 0.5, -0.5))):
        assert results[name]["converged"], results[name]
        np.testing.assert_allclose(results[name]["final_pose"], target, atol=0.02)
        assert sum(results[name]["rejections"].values()) == 0
        record = read_record(results[name]["record"])
        assert {f["agent_id"] for f in record.forces} == set(results[name]["agents_seen"])


def test_malformed_messages_are_rejected_and_counted_while_the_run_goes_on(make_spec, launch):
    spec = make_spec(FIG3, prefix="bad", end_on_settle=False, duration=4.0)
    launcher = launch(spec)
    keys = RunKeys(spec.run)
    good = AgentForce("a0", 1, (0.0, 0.0), 0.0)
    wrong_version = msgpack.packb({**msgpack.unpackb(encode(good)), "v": 99})
    bad = {
        "not_msgpack": b"\xc1\xc1\xc1",
        "not_a_map": msgpack.packb([1, 2, 3]),
        "unknown_version": wrong_version,
        "non_finite": encode(good).replace(msgpack.packb(0.0), msgpack.packb(float("nan")), 1),
        "oversized": b"\x00" * 10_000,
        "missing_field": msgpack.packb({"v": 2, "type": "AgentForce", "agent_id": "a0"}),
    }
    with Bus(BusConfig(mode="client", connect=(launcher.endpoint,))) as intruder:
        pub_key = keys.force("a0")
        for _ in range(3):
            for payload in bad.values():
                intruder.put_raw(pub_key, payload)
        summary = launcher.wait(timeout=120)
    rejections = summary["rejections"]
    for reason in bad:
        assert rejections.get(reason, 0) >= 3, (reason, rejections)
    assert summary["final_error"] < 0.01, summary  # the run went on and settled
    assert no_agent_left(summary), summary


def test_agent_joined_by_hand_leaves_cleanly_on_ctrl_c(make_spec, launch, tmp_path):
    spec = make_spec(FIG3, prefix="hand", end_on_settle=False, duration=30.0)
    launcher = launch(spec)
    keys = RunKeys(spec.run)
    joined = threading.Event()

    def on_alive(key: str, alive: bool) -> None:
        if alive and key == keys.alive("hand"):
            joined.set()

    with Bus(BusConfig(mode="client", connect=(launcher.endpoint,))) as watcher:
        watcher.watch_liveliness(keys.all_alive, on_alive)
        agent = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "agent_fw",
                "--run",
                spec.run,
                "--angle",
                "45",
                "--id",
                "hand",
                "--runs-dir",
                str(spec.out_dir),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        try:
            assert joined.wait(30), "the hand-started agent never joined"
            agent.send_signal(signal.SIGINT)
            out, _ = agent.communicate(timeout=15)
        finally:
            if agent.poll() is None:
                agent.kill()
                agent.wait(5)
    assert agent.returncode == 0, out
    assert b'"stop_reason": "SIGINT"' in out and b'"session_closed": true' in out
    launcher.plant.send_signal(signal.SIGTERM)  # end the run early; the plant writes its record
    summary = launcher.wait(timeout=60)
    record = read_record(summary["record"])
    assert events_of(record, "join", "hand") and events_of(record, "leave", "hand")
    assert "hand" in summary["agents_seen"]
    assert not pid_alive(agent.pid)


def test_echo_agents_for_the_benchmark_floor_answer_every_tick(make_spec, launch):
    """deploy/bench/echo_agent.py, the least an agent process can do: spawned, answers on its own
    clock with a zero force tagged with the newest state's seq, and leaves on the end event."""
    spec = make_spec(
        (0.0, 120.0, 240.0),
        prefix="echo",
        agent_program="deploy.bench.echo_agent",
        end_on_settle=False,
        duration=1.5,
    )
    launcher = launch(spec)
    assert not launcher.uses_agent_host  # the agent host forks agent_fw only
    summary = launcher.wait(timeout=120)
    assert sorted(summary["agents_seen"]) == ["a0", "a1", "a2"]
    assert summary["fresh_tick_share"] is not None and summary["fresh_tick_share"] > 0.5, summary
    record = read_record(summary["record"])
    assert {f["agent_id"] for f in record.forces} == {"a0", "a1", "a2"}
    assert all(f["f"] == [0.0, 0.0] for f in record.forces)
    launcher.close()
    assert all(p.returncode == 0 for p in launcher.agent_processes()), launcher.agent_processes()


def test_a_run_past_its_wall_limit_fails_or_is_stopped_with_its_summary(make_spec, launch):
    launcher = launch(make_spec(FIG3, prefix="wall", duration=60.0, end_on_settle=False))
    with pytest.raises(TimeoutError):
        launcher.wait(timeout=1.0)  # the default: a run that overstays is an error
    summary = launcher.wait(timeout=1.0, stop_at_timeout=True)  # benches: stop it, keep figures
    assert summary["stopped_at_timeout_s"] == 1.0
    assert summary["end_reason"] == "SIGTERM" and 0 < summary["sim_time"] < 60.0, summary
    record = read_record(summary["record"])
    assert record.complete and len(record.states) == summary["ticks"]


def _threads_scheduling(pid: int) -> set[tuple[str, int]]:
    """(policy, priority) of every thread of a process."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(ProcessLookupError):  # a thread may end meanwhile
            out.add(current_scheduling(int(tid)))
    return out


@pytest.mark.skipif(
    not realtime_permitted(11), reason="real-time priorities are not permitted here"
)
def test_rt_priority_runs_every_agent_thread_fifo_and_the_plant_one_above(make_spec, launch):
    spec = make_spec(FIG3, prefix="rt", rt_priority=10)
    launcher = launch(spec)
    keys = RunKeys(spec.run)
    with Bus(BusConfig(mode="client", connect=(launcher.endpoint,))) as bus:
        for agent in spec.agents:  # each agent's session (and its Zenoh threads) is up
            assert bus.wait_for_liveliness(keys.alive(agent.agent_id), timeout=30)
        assert launcher.plant is not None
        plant = _threads_scheduling(launcher.plant.pid)
        with open(f"/proc/{launcher.plant.pid}/task/{launcher.plant.pid}/children") as f:
            writers = [int(pid) for pid in f.read().split()]  # the record writer
        agents = [_threads_scheduling(p.pid) for p in launcher.agent_processes()]
        # Zenoh's threads are among them: an agent process has more than its main thread.
        assert all(len(os.listdir(f"/proc/{p.pid}/task")) > 1 for p in launcher.agent_processes())
        bus.close(timeout=2.0)
    assert plant == {("SCHED_FIFO", 11)}, plant
    assert writers and all(_threads_scheduling(w) == {("SCHED_FIFO", 11)} for w in writers)
    assert len(agents) == 4 and all(a == {("SCHED_FIFO", 10)} for a in agents), agents
    summary = launcher.wait(timeout=120)
    assert summary["converged"], summary
