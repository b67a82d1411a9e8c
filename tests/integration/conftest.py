"""Fixtures for multiprocess tests: start a swarm, always stop it, prove nothing is left.

Each test gets its own run name (its Zenoh namespace) and the launcher picks a free loopback
port, so runs never cross-talk, also when several test sessions share the machine.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import pytest

from deploy.launcher import Launcher, RunSpec, rim_agents


def pid_alive(pid: int) -> bool:
    """True if pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def unique_run(prefix: str) -> str:
    return f"{prefix}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def make_spec(tmp_path: Path) -> Callable[..., RunSpec]:
    """RunSpec factory: make_spec(angles=[...], **RunSpec fields).

    Unsecured unless a test says ``secure=True``: many tests watch or disturb a run with
    their own bare Zenoh clients. tests/integration/test_run_security.py runs secured ones.
    """

    def make(angles=(0.0, 90.0, 100.0, 220.0), prefix: str = "it", **kw) -> RunSpec:
        spec = RunSpec(
            run=unique_run(prefix),
            agents=rim_agents(list(angles), 0.2),
            out_dir=tmp_path / "runs",
            secure=False,
        )
        return replace(spec, **kw)

    return make


@contextmanager
def started_launcher(spec: RunSpec, **options) -> Iterator[Launcher]:
    """A started launcher (``options``: the Launcher's own); on the way out every process it
    started is gone."""
    launcher = Launcher(spec, **options)
    pids: list[int] = []
    try:
        launcher.start()
        yield launcher
    finally:
        pids = [p.pid for p in launcher.children()]
        launcher.close()
    left = [pid for pid in pids if pid_alive(pid)]
    assert not left, f"processes left behind: {left}"


@pytest.fixture
def launch() -> Iterator[Callable[[RunSpec], Launcher]]:
    """Start launchers; on teardown close every one and check that no child survives."""
    started: list[Launcher] = []

    def start(spec: RunSpec) -> Launcher:
        launcher = Launcher(spec)
        started.append(launcher)
        launcher.start()
        return launcher

    yield start
    pids = []
    for launcher in started:
        pids += [p.pid for p in launcher.children()]
        launcher.close()
    left = [pid for pid in pids if pid_alive(pid)]
    assert not left, f"processes left behind: {left}"
