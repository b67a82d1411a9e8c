"""Agents sharing a process (`--agents-per-process K`, agent_fw/group.py) are still K agents.

The plant, the record and the protocol cannot tell: a lockstep run with the agents grouped is
bit for bit the run with one process per agent; a real-time run converges with every agent
seen; a fault that kills a group's process drops every agent in it and only those.

Real processes through deploy.launcher (the `launch` fixture reaps them and checks that none is
left); every wait is bounded.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from dataclasses import replace

import numpy as np
import pytest

from bus.keys import RunKeys
from bus.session import Bus, BusConfig
from deploy.launcher import FaultWindow
from plant.record import read_record
from tests.integration.conftest import pid_alive

pytestmark = pytest.mark.timeout(240)

FIG3 = (0.0, 90.0, 100.0, 220.0)
WAIT = 120.0  # [s] wall: bound on any single run


def status_lines(log_text: str) -> list[dict]:
    """The JSON status lines the agents of one process printed at exit."""
    return [json.loads(line) for line in log_text.splitlines() if line.startswith('{"agent_id"')]


def test_grouped_agents_give_the_same_lockstep_record_as_one_process_each(make_spec, launch):
    spec = make_spec(FIG3, prefix="grp-ls", clock="lockstep", noise=0.01, seed=3, f_max=3.0)
    alone_launcher = launch(spec)
    alone = alone_launcher.wait(timeout=WAIT)
    # Groups of 3 and 1: a shared process and a single one in the same run.
    grouped_launcher = launch(
        replace(spec, run=spec.run.replace("grp-ls", "grp-ls3"), agents_per_process=3)
    )
    grouped = grouped_launcher.wait(timeout=WAIT)
    assert len(alone_launcher.agent_processes()) == 4
    assert len(grouped_launcher.agent_processes()) == 2
    for s in (alone, grouped):
        assert s["converged"] and s["barrier_timeouts"] == 0 and s["late_answers"] == 0, s
    rec_alone, rec_grouped = read_record(alone["record"]), read_record(grouped["record"])
    assert rec_alone.states == rec_grouped.states  # bit for bit
    assert [(f["seq"], f["agent_id"], f["f"]) for f in rec_alone.forces] == [
        (f["seq"], f["agent_id"], f["f"]) for f in rec_grouped.forces
    ]
    assert sorted(grouped["agents_seen"]) == ["a0", "a1", "a2", "a3"]
    assert (
        rec_alone.scenario["agents_per_process"],
        rec_grouped.scenario["agents_per_process"],
    ) == (1, 3)


def test_grouped_agents_run_in_real_time_and_each_reports_its_own_counters(make_spec, launch):
    spec = make_spec(FIG3, prefix="grp-rt", agents_per_process=2)
    launcher = launch(spec)
    summary = launcher.wait(timeout=WAIT)
    assert summary["converged"], summary
    assert sorted(summary["agents_seen"]) == ["a0", "a1", "a2", "a3"]
    # No token went during the run (a stale spell on a loaded machine is no leave).
    assert "left" not in summary["agents_gone"].values(), summary["agents_gone"]
    assert len(launcher.agent_processes()) == 2
    assert launcher.agents["a0"] is launcher.agents["a1"] is not launcher.agents["a2"]
    launcher.close()
    statuses = []
    for log in sorted(spec.run_dir.glob("agents-*.log")):
        statuses += status_lines(log.read_text())
    assert sorted(s["agent_id"] for s in statuses) == ["a0", "a1", "a2", "a3"]
    for s in statuses:
        assert s["forces_published"] > 0 and s["session_closed"], s
        assert s["stop_reason"].startswith("plant ended the run"), s
    # Each agent's own calibration: the recorded contact points are each agent's own.
    record = read_record(summary["record"])
    r_by_agent = {f["agent_id"]: f["r"] for f in record.forces}
    expected = {a.agent_id: list(a.r_i) for a in spec.agents}
    assert r_by_agent == expected


def test_a_kill_fault_on_one_member_drops_it_alone_and_its_group_mate_runs_on(make_spec, launch):
    angles = tuple(np.arange(6) * 60.0)
    spec = make_spec(
        angles,
        prefix="grp-kill",
        agents_per_process=2,
        stale_timeout=0.2,
        faults=(FaultWindow("kill", 1.0, ("a0",)),),
    )
    launcher = launch(spec)
    summary = launcher.wait(timeout=WAIT)
    assert summary["agents_dropped"] == ["a0"], summary  # a1 shares its process, not its fate
    assert summary["agents_failed"] == {}, summary
    assert summary["converged"], summary  # the other five carried on and settled
    assert launcher.agents["a1"] is launcher.agents["a0"]  # one process for both
    record = read_record(summary["record"])
    left = {e["agent_id"] for e in record.events if e["kind"] == "leave"}
    assert left == {"a0"}, record.events
    (leave,) = [e for e in record.events if e["kind"] == "leave"]
    assert leave["t"] >= 1.0
    assert any(f["agent_id"] == "a1" and f["t"] > leave["t"] + 0.5 for f in record.forces)
    assert not any(f["agent_id"] == "a0" and f["t"] > leave["t"] for f in record.forces)


def test_a_group_joined_by_hand_leaves_cleanly_on_ctrl_c(make_spec, launch):
    spec = make_spec(FIG3, prefix="grp-hand", end_on_settle=False, duration=30.0)
    launcher = launch(spec)
    keys = RunKeys(spec.run)
    members = [{"id": "h1", "r": [0.2, 0.0]}, {"id": "h2", "r": [0.0, -0.2]}]
    joined = {m["id"]: threading.Event() for m in members}

    def on_alive(key: str, alive: bool) -> None:
        for agent_id, ev in joined.items():
            if alive and key == keys.alive(agent_id):
                ev.set()

    with Bus(BusConfig(mode="client", connect=(launcher.endpoint,))) as watcher:
        watcher.watch_liveliness(keys.all_alive, on_alive)
        group = subprocess.Popen(
            [sys.executable, "-m", "agent_fw", "--run", spec.run, "--members",
             json.dumps(members), "--runs-dir", str(spec.out_dir)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            for agent_id, ev in joined.items():
                assert ev.wait(30), f"{agent_id} never joined"
            group.send_signal(signal.SIGINT)
            out, _ = group.communicate(timeout=15)
        finally:
            if group.poll() is None:
                group.kill()
                group.wait(5)
    assert group.returncode == 0, out
    statuses = status_lines(out.decode())
    assert [s["agent_id"] for s in statuses] == ["h1", "h2"], out
    assert all(s["stop_reason"] == "SIGINT" and s["session_closed"] for s in statuses), out
    launcher.plant.send_signal(signal.SIGTERM)  # end the run early; the plant writes its record
    summary = launcher.wait(timeout=60)
    record = read_record(summary["record"])
    for agent_id in ("h1", "h2"):
        kinds = {e["kind"] for e in record.events if e["agent_id"] == agent_id}
        assert {"join", "leave"} <= kinds, record.events
    assert not pid_alive(group.pid)


def test_centralized_lockstep_with_groups_never_misses_a_tick(make_spec, launch):
    """The coordinator drains attachments before answering a state: every agent of a group
    that went live together is commanded on tick 0 (as callbacks, a group's last agent lost
    that race in 2 of 8 runs), and the run is the one-process-per-agent run bit for bit."""
    angles = tuple(np.arange(8) * 45.0 + 10.0)
    spec = make_spec(angles, prefix="grp-cen", clock="lockstep", controller="centralized")
    alone = launch(spec).wait(timeout=WAIT)
    grouped = launch(
        replace(spec, run=spec.run.replace("grp-cen", "grp-cen4"), agents_per_process=4)
    ).wait(timeout=WAIT)
    for s in (alone, grouped):
        assert s["converged"] and s["barrier_timeouts"] == 0 and s["late_answers"] == 0, s
    assert read_record(alone["record"]).states == read_record(grouped["record"]).states
