"""`eciton fault` (deploy/fault_cmd.py): its arguments, the run it finds and what it refuses,
and whom it would signal, without a run (the processes it checks are this test's own)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import pytest

from deploy import fault_cmd
from deploy.cli import build_parser
from deploy.fault_cmd import LiveRun, RefusedError, find_run, plan, run_command, window_of


def args_of(*argv: str):
    return build_parser().parse_args(["fault", *argv])


def window(*argv: str):
    return window_of(args_of("RUN", *argv))


def test_agents_kind_and_parameters_become_one_window():
    w = window("a1,a2", "link_delay", "--delay", "0.05", "--jitter", "0.01", "--for", "2")
    assert (w.kind, w.agents, w.delay, w.jitter, w.duration) == (
        "link_delay", ("a1", "a2"), 0.05, 0.01, 2.0,
    )  # fmt: skip
    assert window("plant_freeze", "--for", "1").agents == ()
    assert window("a0", "motor_weak", "--share", "0.3").share == 0.3


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (("a1", "freez", "--for", "1"), "unknown fault kind 'freez'; valid kinds: kill, leave"),
        (("a1", "freeze"), "a freeze fault needs duration"),
        (("a1", "kill", "--for", "1"), "a kill fault takes no duration"),
        (("a1", "plant_freeze", "--for", "1"), "hits no agent"),
        (("motor_dead",), "names the agents it hits"),
        (("a1", "motor_weak", "--share", "2"), r"share: .* \[0, 1\]"),
        (("a1", "calibration_bias", "--offset", "0.01", "0"), "acts at boot"),
        (("a1", "duplicate_id"), "not injected live"),
        (("a1", "kill", "now"), "expected AGENT"),
    ],
)
def test_bad_faults_are_refused_with_what_is_valid(argv, message):
    with pytest.raises(RefusedError, match=message):
        window(*argv)


def fake_run(tmp_path, name: str, plant: int) -> None:
    d = tmp_path / name
    d.mkdir(parents=True)
    (d / "pids.json").write_text(json.dumps({"plant": plant, "agents": {"a0": plant}}))
    config = {"scenario": {"run": name}, "launch": {"connect": "tcp/127.0.0.1:1"}}
    (d / "config.json").write_text(json.dumps(config))


def test_a_run_is_found_by_name_or_directory_and_a_wrong_name_names_the_nearest(tmp_path):
    fake_run(tmp_path, "demo", 1)
    assert find_run("demo", tmp_path) == tmp_path / "demo"
    assert find_run(str(tmp_path / "demo"), tmp_path / "elsewhere") == tmp_path / "demo"
    with pytest.raises(RefusedError, match="did you mean: demo"):
        find_run("dmeo", tmp_path)
    with pytest.raises(RefusedError, match="runs under .*: none"):
        find_run("demo", tmp_path / "elsewhere")


def test_a_run_whose_plant_is_gone_or_is_another_process_is_not_running(tmp_path):
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    fake_run(tmp_path, "ended", int(done.stdout))
    fake_run(tmp_path, "reused", os.getpid())  # alive, but not a plant of that run
    for name in ("ended", "reused"):
        with pytest.raises(RefusedError, match=f"run {name} is not running"):
            LiveRun.open(tmp_path / name)


def test_refusals_exit_with_code_2_and_say_why(tmp_path, capsys):
    fake_run(tmp_path, "demo", os.getpid())
    assert run_command(args_of("dem", "a0", "kill", "--runs-dir", str(tmp_path))) == 2
    assert "did you mean: demo?" in capsys.readouterr().err
    assert run_command(args_of("demo", "a0", "kil", "--runs-dir", str(tmp_path))) == 2
    assert "unknown fault kind 'kil'" in capsys.readouterr().err
    assert not (tmp_path / "demo" / "live_faults").exists()


def test_a_process_catches_the_live_signal_only_with_a_handler():
    previous = signal.signal(signal.SIGUSR1, lambda *_: None)
    try:
        assert fault_cmd.catches(os.getpid(), signal.SIGUSR1)
    finally:
        signal.signal(signal.SIGUSR1, previous)
    assert not fault_cmd.catches(os.getpid(), signal.SIGUSR1)


@pytest.fixture
def live_run(tmp_path, monkeypatch) -> LiveRun:
    """A run of plant 100, a0 alone in 101, a1 and a2 sharing 102; every pid alive."""
    monkeypatch.setattr(fault_cmd, "pid_alive", lambda pid: pid != 999)
    monkeypatch.setattr(fault_cmd, "comm", lambda pid: f"eciton-{pid}")
    monkeypatch.setattr(fault_cmd, "catches", lambda pid, sig: pid != 103)
    agents = {"a0": 101, "a1": 102, "a2": 102, "a3": 999, "a4": 103}
    return LiveRun(tmp_path, "demo", 100, agents, "tcp/127.0.0.1:1", None)


def test_whom_each_kind_signals(live_run):
    p = plan(live_run, window("a0", "freeze", "--for", "1"))  # lone: SIGSTOP from here
    assert (p.notify, p.acks, p.direct) == ({100: "plant"}, ("plant",), (("a0", 101),))
    p = plan(live_run, window("a1", "freeze", "--for", "1"))  # grouped: its firmware
    assert (p.notify, p.acks, p.direct) == ({100: "plant", 102: "a1"}, ("plant", "a1"), ())
    p = plan(live_run, window("a0,a2", "link_cut", "--for", "1"))
    assert p.notify == {100: "plant", 101: "a0", 102: "a2"} and p.direct == ()
    p = plan(live_run, window("a0", "motor_dead"))  # the plant's motor model only
    assert (p.notify, p.acks, p.direct) == ({100: "plant"}, ("plant",), ())
    p = plan(live_run, window("plant_freeze", "--for", "1"))
    assert (p.notify, p.direct) == ({100: "plant"}, (("plant", 100),))
    assert live_run.mates("a1") == ["a2"] and not live_run.grouped("a0")


def test_what_the_run_cannot_hold_is_refused(live_run):
    lockstep = replace(live_run, clock="lockstep")
    for kind in ("link_cut", "plant_freeze"):
        target = () if kind == "plant_freeze" else ("a0",)
        with pytest.raises(RefusedError, match=f"{kind} needs a real-time run"):
            plan(lockstep, window(*target, kind, "--for", "1"))
    plan(lockstep, window("a0", "sensor_noise", "--sigma", "0.1"))
    with pytest.raises(RefusedError, match="motor_weak lowers the rated force"):
        plan(live_run, window("a0", "motor_weak", "--share", "0.5"))
    plan(replace(live_run, f_max=2.0), window("a0", "motor_weak", "--share", "0.5"))


def test_agents_that_are_unknown_gone_or_deaf_are_refused(live_run):
    with pytest.raises(RefusedError, match="agent a9 is not in run demo; its agents: a0, a1"):
        plan(live_run, window("a0,a9", "kill"))
    with pytest.raises(RefusedError, match=r"agent a3 \(pid 999\) is not running"):
        plan(live_run, window("a3", "kill"))
    with pytest.raises(RefusedError, match=r"a4 \(pid 103\) does not take live faults"):
        plan(live_run, window("a4", "link_cut", "--for", "1"))


def test_a_freeze_is_continued_also_when_the_wait_is_cut_short(monkeypatch, capsys):
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:

        def ctrl_c(_seconds: float) -> None:
            deadline = time.monotonic() + 10.0  # a signal is delivered, not done, by kill()
            while state(child.pid) != "T":
                assert time.monotonic() < deadline, "never stopped"
            raise KeyboardInterrupt

        monkeypatch.setattr(fault_cmd, "hold", ctrl_c)
        with pytest.raises(KeyboardInterrupt):
            fault_cmd.signal_all(
                (("a0", child.pid),), window("a0", "freeze", "--for", "5"), 1.5, sys.stdout
            )
        assert state(child.pid) != "T"
        assert capsys.readouterr().out == (
            f"a0 (pid {child.pid}): freeze for 5 s at t = 1.50 s (SIGSTOP) ..."
            " continued (SIGCONT)\n"
        )
    finally:
        child.kill()
        child.wait(timeout=10)


def state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[-1].split()[0]
