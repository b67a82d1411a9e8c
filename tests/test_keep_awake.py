"""deploy/bench/keep_awake.py: a SCHED_IDLE busy loop on one CPU that ends when its parent does."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from deploy.bench import keep_awake
from tests.integration.conftest import pid_alive

WAIT = 10.0  # [s] bound on every wait below


def _wait_until(condition, what: str) -> None:
    """Poll a process property that no event announces, within WAIT seconds."""
    deadline = time.monotonic() + WAIT
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {WAIT:g} s waiting until {what}")
        time.sleep(0.01)


PARENT = (
    "import subprocess, sys\n"
    "p = subprocess.Popen([sys.executable, '-m', 'deploy.bench.keep_awake', *sys.argv[1:]])\n"
    "print(p.pid, flush=True)\n"
    "sys.stdin.readline()\n"  # exit (without stopping the spinner) when the test says so
)


@pytest.mark.parametrize("how", ["exits", "sigkill"])
def test_spinner_idles_on_its_cpu_and_exits_when_its_parent_is_gone(how: str):
    """The parent exits on its own, or is SIGKILLed (it cannot stop the spinner either way)."""
    cpu = max(os.sched_getaffinity(0))
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, str(cpu)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    spinner = None
    try:
        spinner = int(parent.stdout.readline())
        _wait_until(lambda: os.sched_getscheduler(spinner) == os.SCHED_IDLE, "it is SCHED_IDLE")
        assert os.sched_getaffinity(spinner) == {cpu}
        assert pid_alive(spinner)
        if how == "sigkill":
            parent.kill()
        else:
            parent.stdin.close()  # the parent exits and leaves the spinner behind
        parent.wait(timeout=WAIT)
        _wait_until(lambda: not pid_alive(spinner), "the orphaned spinner has exited")
    finally:
        if spinner is not None and pid_alive(spinner):
            os.kill(spinner, 9)
        if parent.poll() is None:
            parent.kill()
            parent.wait(timeout=WAIT)


def test_a_cpu_this_process_may_not_use_is_refused(capsys):
    bad = max(os.sched_getaffinity(0)) + 1
    with pytest.raises(SystemExit) as exc:
        keep_awake.main([str(bad)])
    assert exc.value.code == 2
    assert f"CPU {bad} is not one this process may run on" in capsys.readouterr().err


def test_a_spinner_whose_parent_is_already_not_the_one_named_exits_at_once():
    """--parent names the launcher: a spinner started after it died (re-parented) never spins."""
    not_my_parent = os.getpid() + 1_000_000  # no such PID is this child's parent
    spinner = subprocess.run(
        [sys.executable, "-m", "deploy.bench.keep_awake", str(min(os.sched_getaffinity(0))),
         "--parent", str(not_my_parent)],
        timeout=WAIT,
    )  # fmt: skip
    assert spinner.returncode == 0


def test_side_processes_are_one_spinner_per_cpu_naming_this_process_as_parent():
    sides = keep_awake.side_processes("python3")
    cpus = sorted(os.sched_getaffinity(0))
    assert [s.name for s in sides] == [f"keep-awake-cpu{c}" for c in cpus]
    for side, cpu in zip(sides, cpus, strict=True):
        assert side.argv == (
            "python3",
            "-m",
            "deploy.bench.keep_awake",
            str(cpu),
            "--parent",
            str(os.getpid()),
        )
