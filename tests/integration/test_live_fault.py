"""`eciton fault`: faults injected into a running real-time run from another process.

Each test starts a long real-time run through the launcher (the `launch` fixture reaps it and
checks that nothing is left), waits until the plant's clock has run a little, runs `eciton
fault` as a subprocess, waits for some sim time after the fault, ends the run (SIGTERM to the
plant: it finishes its record and summary) and reads what the plant recorded. So a loaded
machine, on which the command takes seconds to start, only makes a test slower. Every wait
is bounded.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time

import pytest

from agent_fw.live_faults import live_dir
from deploy.cli import main as cli_main
from plant.record import read_record
from tests.integration.conftest import pid_alive

pytestmark = pytest.mark.timeout(90)

FIG3 = (0.0, 90.0, 100.0, 220.0)
RUN_FOR = 120.0  # [s sim] longer than any test: each ends its run itself
WAIT = 60.0  # [s] wall: bound on any run's end


def fault_cli(run_dir, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", "fault", str(run_dir), *args],
        capture_output=True, text=True, timeout=40, stdin=subprocess.DEVNULL,
    )  # fmt: skip


def await_sim_time(launcher, t: float, timeout: float = 30.0) -> None:
    """Until the plant's published sim time reaches t (its state, as the launcher hears it)."""
    deadline = time.monotonic() + timeout
    while launcher.monitor.snapshot()[0] < t:
        assert time.monotonic() < deadline, f"the plant did not reach t = {t} s"
        assert launcher.plant.poll() is None, "the plant exited"
        time.sleep(0.02)


def fault_t(stdout: str) -> float:
    """The sim time the command says the fault was taken at."""
    return float(re.search(r"at t = ([\d.]+) s", stdout).group(1))


def finish(launcher) -> dict:
    """End the run now, as Ctrl-C does: the plant writes its summary; the launcher's."""
    launcher.plant.terminate()
    return launcher.wait(timeout=WAIT)


def state_of(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[-1].split()[0]


def live_events(record, kind: str = "fault") -> list[dict]:
    return [e for e in record.events if e["kind"] == kind and e["data"].get("live")]


def test_a_live_freeze_of_a_lone_agent_is_seen_stale_then_recovered(make_spec, launch):
    spec = make_spec(FIG3, prefix="live-frz", end_on_settle=False, duration=RUN_FOR)
    launcher = launch(spec)
    await_sim_time(launcher, 0.5)
    pid = launcher.agents["a1"].pid
    # Shorter than the agent's link lease (1 s): it comes back as it was, not as a new join.
    out = fault_cli(spec.run_dir, "a1", "freeze", "--for", "0.5")
    assert out.returncode == 0, out.stderr
    line = rf"a1 \(pid {pid}\): freeze for 0.5 s at t = [\d.]+ s \(SIGSTOP\) \.\.\. continued"
    assert re.fullmatch(line + r" \(SIGCONT\)\n", out.stdout), out.stdout
    assert pid_alive(pid) and state_of(pid) != "T"  # continued
    await_sim_time(launcher, max(fault_t(out.stdout), 2.0) + 2.0)
    summary = finish(launcher)
    assert summary["settling_time"] is not None, summary  # back in the band, and stayed
    record = read_record(summary["record"])
    [fault] = live_events(record)
    assert (fault["agent_id"], fault["data"]["fault_kind"]) == ("a1", "freeze")
    t = fault["t"]
    assert f"at t = {t:.2f} s" in out.stdout  # the plant's time, as the command printed it
    stale = [e["t"] for e in record.events if e["kind"] == "stale" and e["agent_id"] == "a1"]
    back = [e["t"] for e in record.events if e["kind"] == "recovered" and e["agent_id"] == "a1"]
    assert stale and back and t <= stale[0] < back[0], record.events
    assert any(f["agent_id"] == "a1" and f["t"] > back[0] for f in record.forces)
    [entry] = [f for f in summary["faults"] if f.get("live")]
    assert entry["applied_t"] == t and entry["noticed_t"] == stale[0], entry


def test_a_live_kill_of_a_grouped_member_drops_it_alone(make_spec, launch):
    spec = make_spec(
        FIG3, prefix="live-grp", agents_per_process=2, end_on_settle=False, duration=RUN_FOR
    )
    launcher = launch(spec)
    await_sim_time(launcher, 0.5)
    proc = launcher.agents["a0"]
    assert proc is launcher.agents["a1"]
    out = fault_cli(spec.run_dir, "a0", "kill")
    assert out.returncode == 0, out.stderr
    assert re.fullmatch(
        rf"a0 \(pid {proc.pid}, with a1\): kill at t = [\d.]+ s \(its firmware\)\n", out.stdout
    ), out.stdout
    await_sim_time(launcher, max(fault_t(out.stdout), 2.0) + 2.0)
    summary = finish(launcher)
    assert summary["agents_dropped"] == ["a0"], summary  # its group-mate runs on
    assert summary["agents_failed"] == {}, summary
    assert summary["settling_time"] is not None, summary
    record = read_record(summary["record"])
    [fault] = live_events(record)
    [leave] = [e for e in record.events if e["kind"] == "leave"]
    assert leave["agent_id"] == "a0" and leave["t"] >= fault["t"]
    assert any(f["agent_id"] == "a1" and f["t"] > leave["t"] + 0.5 for f in record.forces)
    assert not any(f["agent_id"] == "a0" and f["t"] > leave["t"] for f in record.forces)


def test_a_live_motor_fault_acts_in_the_plant_and_a_lone_kill_is_no_failure(make_spec, launch):
    spec = make_spec(FIG3, prefix="live-mot", end_on_settle=False, duration=RUN_FOR)
    launcher = launch(spec)
    await_sim_time(launcher, 0.2)
    out = fault_cli(spec.run_dir, "a3", "motor_dead")
    assert out.returncode == 0, out.stderr
    assert re.fullmatch(
        r"a3 \(pid \d+\): motor_dead at t = [\d.]+ s \(the plant's motor model\)\n", out.stdout
    ), out.stdout
    killed = launcher.agents["a2"].pid
    out = fault_cli(spec.run_dir, "a2", "kill")
    assert out.returncode == 0, out.stderr
    assert re.fullmatch(rf"a2 \(pid {killed}\): kill at t = [\d.]+ s \(SIGKILL\)\n", out.stdout)
    await_sim_time(launcher, fault_t(out.stdout) + 0.5)
    summary = finish(launcher)
    assert summary["agents_failed"] == {}, summary  # a kill asked for is no crash
    assert summary["agents_dropped"] == ["a2"], summary
    assert launcher.agents["a2"].returncode == -9
    record = read_record(summary["record"])
    motor, kill = live_events(record)
    assert (motor["agent_id"], motor["data"]["fault_kind"]) == ("a3", "motor_dead")
    assert (kill["agent_id"], kill["data"]["fault_kind"]) == ("a2", "kill")
    after = [f for f in record.forces if f["t"] > motor["t"] + 0.05]
    assert after and all(f["f"] == [0.0, 0.0] for f in after if f["agent_id"] == "a3")
    assert any(f["f"] != [0.0, 0.0] for f in after if f["agent_id"] == "a0")


def test_bad_input_is_refused_and_nothing_is_sent(make_spec, launch, capsys):
    spec = make_spec(FIG3, prefix="live-bad", end_on_settle=False, duration=RUN_FOR)
    launcher = launch(spec)
    await_sim_time(launcher, 0.2)
    cases = {  # the command in this process (a subprocess each would take seconds to start)
        ("a9", "freeze", "--for", "1"): "agent a9 is not in run .*; its agents: a0, a1, a2, a3",
        ("a1", "freez", "--for", "1"): "unknown fault kind 'freez'; valid kinds: kill, ",
        ("a1", "kill", "--for", "1"): "a kill fault takes no duration",
    }
    for args, message in cases.items():
        assert cli_main(["fault", str(spec.run_dir), *args]) == 2, args
        out = capsys.readouterr()
        assert re.search(message, out.err) and out.out == "", (args, out)
    argv = ["fault", spec.run + "x", "a1", "kill", "--runs-dir", str(spec.out_dir)]
    assert cli_main(argv) == 2
    assert f"did you mean: {spec.run}?" in capsys.readouterr().err
    assert not live_dir(spec.run_dir).exists()  # nothing written, so nothing signalled
    procs = launcher.children()
    assert all(p.poll() is None and state_of(p.pid) != "T" for p in procs)  # as they were
    launcher.close()  # the run ends (the plant finishes its record)
    out = fault_cli(spec.run_dir, "a1", "kill")
    assert out.returncode == 2 and "is not running" in out.stderr, out.stderr
    assert not live_dir(spec.run_dir).exists()
    record = read_record(spec.record_path)
    assert record.summary["agents_dropped"] == [] and not live_events(record)
