"""`eciton run` stopped from outside (Ctrl-C, SIGTERM, SIGHUP) stops everything it started.

The command runs as a user runs it, in its own process group like a shell job; Ctrl-C is
SIGINT to that group (the plant leads a group of its own, as the launcher arranges, so only the
launcher gets it). Every descendant seen while the run was live must be gone afterwards.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bus.keys import RunKeys
from bus.messages import PlantState
from bus.session import Bus, BusConfig
from plant.record import read_record
from tests.integration.conftest import pid_alive, unique_run

pytestmark = pytest.mark.timeout(120)

WAIT = 60.0  # [s] bound on every wait
STOP_BOUND = 5.0  # [s] from the signal until every process of the run is gone (about 1 s idle)


def descendants(root: int) -> set[int]:
    """Every live process below root, from /proc's parent links."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry.name))
    found, todo = set(), [root]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def wait_for_file(path: Path) -> None:
    """The launcher writes run.json as it starts; nothing announces it, so look, bounded."""
    deadline = time.monotonic() + WAIT
    while not path.exists():
        if time.monotonic() > deadline:
            pytest.fail(f"{path} did not appear within {WAIT:g} s")
        time.sleep(0.02)


def gone_within(pids: set[int], bound: float) -> float:
    """Seconds until none of ``pids`` is alive; fails past ``bound`` (nothing announces an exit
    of a process that is not our child, so look, bounded)."""
    t0 = time.monotonic()
    while any(pid_alive(pid) for pid in pids):
        if time.monotonic() - t0 > bound:
            left = sorted(pid for pid in pids if pid_alive(pid))
            pytest.fail(f"still running {bound:g} s after the signal: {left}")
        time.sleep(0.01)
    return time.monotonic() - t0


def start_run(run: str, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "run", "--duration", "60", "--no-end-on-settle",
         "--no-plot", "--run-name", run, "--out", str(out), *extra],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        process_group=0,
    )  # fmt: skip


def wait_until_ticking(run: str, run_file: Path, t: float) -> None:
    """Block until the plant publishes a state at sim time >= t."""
    connect = tuple(json.loads(run_file.read_text())["connect"])
    reached = threading.Event()

    def on_state(_key: str, msg: PlantState) -> None:
        if msg.t >= t:
            reached.set()

    # `eciton run` secures the run: watch it as its observer (the monitor's credentials).
    observer = run_file.parent / "secrets" / "monitor.cred"
    config = BusConfig(
        mode="client",
        connect=connect,
        connect_timeout_ms=10000,
        credentials_file=str(observer),
    )
    with Bus(config) as bus:
        bus.subscribe(RunKeys(run).state, PlantState, on_state)
        assert reached.wait(WAIT), f"the run did not reach t = {t} s within {WAIT:g} s"


def kill_what_is_left(cli: subprocess.Popen, seen: set[int]) -> None:
    """On any way out of a test: SIGKILL the run's processes still alive, then the CLI."""
    for pid in seen | descendants(cli.pid):
        if pid_alive(pid):
            os.kill(pid, signal.SIGKILL)
    if cli.poll() is None:
        cli.kill()
        cli.communicate(timeout=WAIT)


@pytest.mark.parametrize(
    ("sig", "to_group", "code", "extra"),
    [
        (signal.SIGINT, True, 130, []),  # Ctrl-C in the terminal: the job's whole group
        (signal.SIGTERM, False, 128 + signal.SIGTERM, ["--agents", "3"]),
        (signal.SIGHUP, False, 128 + signal.SIGHUP, []),
    ],
    ids=["ctrl-c", "sigterm", "sighup"],
)
def test_eciton_run_stopped_from_outside_leaves_no_process_behind(
    tmp_path, sig, to_group, code, extra
):
    run = unique_run("sig")
    out = tmp_path / "runs"
    cli = start_run(run, out, *extra)
    seen: set[int] = set()
    try:
        wait_for_file(out / run / "run.json")
        wait_until_ticking(run, out / run / "run.json", 0.3)
        seen = descendants(cli.pid)
        assert len(seen) >= 5, f"expected the plant and 4 agents below the launcher: {seen}"
        if to_group:
            os.killpg(cli.pid, sig)
        else:
            cli.send_signal(sig)
        took = gone_within(seen | {cli.pid}, STOP_BOUND)
        print(f"{signal.Signals(sig).name}: every process gone after {took:.2f} s")
        _, err = cli.communicate(timeout=WAIT)
        assert cli.returncode == code, err.decode(errors="replace")[-2000:]
        left = sorted(pid for pid in seen if pid_alive(pid))
        assert not left, f"processes left behind after {signal.Signals(sig).name}: {left}"
        record = read_record(out / run / "run.mcap")  # the plant still finished its record
        assert record.summary is not None and record.summary["end_reason"] == "SIGTERM"
    finally:
        kill_what_is_left(cli, seen)


def test_a_killed_launcher_leaves_no_orphan_and_the_pid_map_names_every_robot(tmp_path):
    """SIGKILL to `eciton run` (no clean-up runs in it): the plant watches its parent, the
    agent host sees its stdin close, and every agent is gone within STOP_BOUND. Before that,
    OUT/RUN/pids.json names the live processes, each agent's carrying its id in its comm."""
    run = unique_run("orphan")
    out = tmp_path / "runs"
    cli = start_run(run, out, "--agents", "3")
    seen: set[int] = set()
    try:
        wait_for_file(out / run / "run.json")
        wait_until_ticking(run, out / run / "run.json", 0.3)
        seen = descendants(cli.pid)
        pids = json.loads((out / run / "pids.json").read_text())
        assert sorted(pids["agents"]) == ["a0", "a1", "a2"]
        for agent_id, pid in pids["agents"].items():
            assert pid in seen
            assert Path(f"/proc/{pid}/comm").read_text().strip() == f"eciton-{agent_id}"
            title = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode()
            assert title == f"eciton-agent {agent_id} run {run}"  # `ps -o args` finds the robot
        assert {pids["plant"], pids["agent_host"]} <= seen
        cli.kill()
        cli.communicate(timeout=WAIT)
        took = gone_within(seen, STOP_BOUND)
        print(f"SIGKILL: the plant and every agent gone after {took:.2f} s")
    finally:
        kill_what_is_left(cli, seen)


def test_a_second_ctrl_c_never_leaves_the_plant_running_alone(tmp_path):
    """Ctrl-C twice, the second while the launcher is stopping the run: whatever the second
    cuts short, every process of the run is gone within STOP_BOUND."""
    run = unique_run("twice")
    out = tmp_path / "runs"
    cli = start_run(run, out)
    seen: set[int] = set()
    try:
        wait_for_file(out / run / "run.json")
        wait_until_ticking(run, out / run / "run.json", 0.3)
        seen = descendants(cli.pid)
        os.killpg(cli.pid, signal.SIGINT)
        time.sleep(0.1)  # a person's second press, while the first one's stop is under way
        with contextlib.suppress(ProcessLookupError):
            os.killpg(cli.pid, signal.SIGINT)
        took = gone_within(seen | {cli.pid}, STOP_BOUND)
        print(f"Ctrl-C twice: every process gone after {took:.2f} s")
        cli.communicate(timeout=WAIT)
    finally:
        kill_what_is_left(cli, seen)
