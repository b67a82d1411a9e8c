"""The agent host: agents forked from one pre-imported interpreter behave like spawned ones.

The host must never have started a Zenoh runtime (no thread but its main one, no socket) when
it forks; a forked agent's lockstep run must equal a spawned agent's bit for bit; the launcher's
handles must offer what a Popen offers (pid, poll, returncode, wait, signals) with the exit code
the host reaped; and nothing may be left behind, also when the launcher or the host goes away.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from deploy.launcher import (
    AGENT_HOST_ENV,
    LOST_EXIT_CODE,
    AgentHost,
    FaultWindow,
    HostedAgent,
    Launcher,
)
from tests.integration.conftest import pid_alive

pytestmark = pytest.mark.timeout(240)

FIG3 = (0.0, 90.0, 100.0, 220.0)
WAIT = 120.0  # [s] wall: bound on any single run


def threads_of(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/task"))


def sockets_of(pid: int) -> list[str]:
    links = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            links.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
        except FileNotFoundError:
            continue
    return [link for link in links if link.startswith("socket:")]


def state_of(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def last_json_line(path: Path) -> dict:
    return json.loads(path.read_text().strip().splitlines()[-1])


def wait_until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def unreachable_agent_argv(run: str) -> list[str]:
    """An agent that sits in its connect phase (nothing listens there) for a long time."""
    return ["--run", run, "--id", "lonely", "--r=0.2,0.0", "--connect", "tcp/127.0.0.1:9",
            "--connect-timeout", "60", "--exit-with-parent"]  # fmt: skip


def test_host_has_no_zenoh_runtime_when_it_forks(make_spec, launch):
    launcher = launch(make_spec(FIG3, prefix="host-clean", clock="lockstep"))
    assert launcher.host is not None
    assert launcher.host.info["threads"] == 1  # reported before the first fork
    assert all(isinstance(a, HostedAgent) for a in launcher.agents.values())
    host_pid = launcher.host.proc.pid
    assert wait_until(lambda: launcher.monitor.snapshot()[2] == 4, 30.0)  # all tokens are up
    # After forking 4 agents that each opened a session, the host itself has still none.
    assert threads_of(host_pid) == 1
    assert sockets_of(host_pid) == []
    for handle in launcher.agents.values():
        assert os.getpgid(handle.pid) == launcher.plant.pid  # killpg(plant) covers them
        with open(f"/proc/{handle.pid}/stat") as f:
            assert int(f.read().rsplit(")", 1)[1].split()[1]) == host_pid  # ppid: the host
        assert threads_of(handle.pid) > 1  # its own Zenoh runtime, started after the fork
    summary = launcher.wait(timeout=WAIT)
    assert summary["converged"], summary
    launcher.close()
    assert all(a.returncode == 0 for a in launcher.agents.values())
    assert launcher.host.proc.returncode == 0


def test_forked_and_spawned_agents_give_identical_lockstep_records(make_spec, launch):
    from plant.record import read_record

    spec = make_spec(FIG3, prefix="host-eq", clock="lockstep", noise=0.01, seed=3, f_max=3.0)
    forked = launch(spec)
    s_forked = forked.wait(timeout=WAIT)
    spawned = launch(replace(spec, run=spec.run.replace("host-eq", "spawn-eq"), agent_host=False))
    assert spawned.host is None
    assert all(isinstance(a, subprocess.Popen) for a in spawned.agents.values())
    s_spawned = spawned.wait(timeout=WAIT)
    rec_a, rec_b = read_record(s_forked["record"]), read_record(s_spawned["record"])
    assert s_forked["converged"] and s_spawned["converged"]
    assert rec_a.states == rec_b.states
    assert [(f["seq"], f["agent_id"], f["f"]) for f in rec_a.forces] == [
        (f["seq"], f["agent_id"], f["f"]) for f in rec_b.forces
    ]
    assert s_forked["settling_time"] == s_spawned["settling_time"]
    # The agents' own status lines (their last output) agree too.
    for agent_id in forked.agents:
        a, b = (last_json_line(launcher.spec.run_dir / f"agent-{agent_id}.log")
                for launcher in (forked, spawned))  # fmt: skip
        assert (a["ticks"], a["forces_published"]) == (b["ticks"], b["forces_published"])
        assert a["session_closed"] and b["session_closed"]


def test_env_switch_spawns_one_process_per_agent(make_spec, launch, monkeypatch):
    monkeypatch.setenv(AGENT_HOST_ENV, "0")
    launcher = launch(make_spec((0.0, 120.0, 240.0), prefix="host-off", clock="lockstep"))
    assert launcher.host is None
    assert all(isinstance(a, subprocess.Popen) for a in launcher.agents.values())
    assert launcher.wait(timeout=WAIT)["converged"]


def test_sigkilled_hosted_agent_reports_minus_sigkill(make_spec, launch):
    spec = make_spec(
        FIG3,
        prefix="host-kill",
        clock="lockstep",
        barrier_timeout=30.0,
        settle_hold=2.0,
        faults=(FaultWindow("kill", 0.5, ("a1",)),),
    )
    launcher = launch(spec)
    summary = launcher.wait(timeout=WAIT)
    assert summary["converged"] and summary["agents_dropped"] == ["a1"], summary
    a1 = launcher.agents["a1"]
    assert a1.wait(timeout=5.0) == -signal.SIGKILL == a1.returncode
    assert not pid_alive(a1.pid)  # reaped by the host, not a zombie


def test_hosted_agent_handle_is_popen_like(tmp_path: Path):
    with open(tmp_path / "host.log", "wb") as log:
        host = AgentHost(sys.executable, log, process_group=0)
        try:
            assert host.await_ready()
            bad, lonely = host.start_many(
                [(["--no-such-option"], tmp_path / "bad.log"),
                 (unreachable_agent_argv("host-popen"), tmp_path / "lonely.log")]
            )  # fmt: skip
            assert isinstance(bad, HostedAgent) and isinstance(lonely, HostedAgent)
            assert bad.wait(timeout=20.0) == 2  # argparse's exit code, as `python -m agent_fw`
            assert "python -m agent_fw: error:" in (tmp_path / "bad.log").read_text()
            assert lonely.poll() is None
            with pytest.raises(subprocess.TimeoutExpired):
                lonely.wait(timeout=0.1)
            lonely.send_signal(signal.SIGSTOP)
            assert wait_until(lambda: state_of(lonely.pid) == "T", 5.0)
            lonely.send_signal(signal.SIGCONT)
            lonely.kill()  # (SIGTERM waits for zenoh.open to give up, in a spawned agent too)
            assert lonely.wait(timeout=10.0) == -signal.SIGKILL == lonely.returncode
            assert not pid_alive(lonely.pid)
        finally:
            host.close(timeout=10.0)
    assert host.proc.returncode == 0


def test_closing_the_host_stops_and_reaps_its_agents(tmp_path: Path):
    with open(tmp_path / "host.log", "wb") as log:
        host = AgentHost(sys.executable, log, process_group=0)
        (lonely,) = host.start_many([(unreachable_agent_argv("host-eof"), tmp_path / "a.log")])
        assert isinstance(lonely, HostedAgent) and lonely.poll() is None
        host.close(timeout=10.0)  # stdin closes, as when the launcher dies
    assert host.proc.returncode == 0
    assert lonely.returncode is not None and not pid_alive(lonely.pid)


def test_agents_of_a_dead_host_are_still_tracked_by_pid(tmp_path: Path):
    with open(tmp_path / "host.log", "wb") as log:
        host = AgentHost(sys.executable, log, process_group=0)
        (lonely,) = host.start_many([(unreachable_agent_argv("host-dead"), tmp_path / "a.log")])
        assert isinstance(lonely, HostedAgent)
        try:
            host.proc.kill()
            host.proc.wait(timeout=5.0)
            assert wait_until(lambda: host.lost, 5.0)
            assert lonely.poll() is None  # an orphan now, still running
            lonely.kill()
            assert lonely.wait(timeout=10.0) in (LOST_EXIT_CODE, -signal.SIGKILL)
        finally:
            if pid_alive(lonely.pid):
                os.kill(lonely.pid, signal.SIGKILL)
            host.close(timeout=5.0)
    assert not pid_alive(lonely.pid)


def test_launcher_falls_back_to_spawning_when_the_host_fails(make_spec):
    spec = make_spec((0.0, 120.0, 240.0), prefix="host-fail", clock="lockstep")
    spec.run_dir.mkdir(parents=True)
    launcher = Launcher(spec)
    try:
        launcher.start_plant()
        launcher.start_agent_host()
        assert launcher.host is not None
        launcher.host.proc.kill()
        launcher.host.proc.wait(timeout=5.0)
        assert wait_until(lambda: launcher.host.lost, 5.0)
        (agent,) = launcher.start_agents(spec.agents[:1])
        assert isinstance(agent, subprocess.Popen)
    finally:
        pids = [p.pid for p in launcher.children()]
        launcher.close()
    assert not [pid for pid in pids if pid_alive(pid)]
