"""Real-time scheduling of Eciton's processes (bus/scheduling.py) and the options for it."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import textwrap

import pytest

from agent_fw import main as agent_main
from bus import scheduling
from bus.scheduling import (
    SchedulingError,
    check_priority,
    current_scheduling,
    realtime_permitted,
    set_realtime_priority,
)
from deploy import run_cmd
from deploy.bench import runtime as bench_runtime
from deploy.cli import main
from deploy.launcher import Launcher, RunSpec, rim_agents
from plant import process as plant_process

PERMITTED = realtime_permitted(scheduling.MAX_PRIORITY + 1)


@pytest.mark.parametrize("priority", [0, 1, 10, 98])
def test_usable_agent_priorities_are_accepted(priority: int) -> None:
    assert check_priority(priority) == priority


@pytest.mark.parametrize("priority", [-1, 99, 100, True, 10.0, "10"])
def test_other_priorities_are_refused_with_the_range(priority: object) -> None:
    with pytest.raises(SchedulingError, match="0 .*1..98|integer"):
        check_priority(priority)  # type: ignore[arg-type]


def test_priority_zero_leaves_the_scheduling_alone() -> None:
    before = current_scheduling()
    set_realtime_priority(0)
    assert current_scheduling() == before


def test_a_refused_priority_says_what_to_do(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(SchedulingError, match=r"ulimit -r 12.*--rt-priority at 0"):
        set_realtime_priority(12)


@pytest.mark.parametrize(
    ("cap", "rlimit", "priority", "permitted"),
    [
        (True, 0, 50, True),
        (False, 0, 1, False),
        (False, 20, 20, True),
        (False, 20, 21, False),
        (False, resource.RLIM_INFINITY, 99, True),
    ],
)
def test_permission_is_cap_sys_nice_or_the_rtprio_limit(
    monkeypatch: pytest.MonkeyPatch, cap: bool, rlimit: int, priority: int, permitted: bool
) -> None:
    monkeypatch.setattr(scheduling, "_has_cap_sys_nice", lambda: cap)
    monkeypatch.setattr(resource, "getrlimit", lambda _which: (rlimit, rlimit))
    assert realtime_permitted(priority) is permitted


@pytest.mark.skipif(not PERMITTED, reason="real-time priorities are not permitted here")
def test_threads_started_after_it_inherit_the_priority() -> None:
    # In a child: its policy is its own, and Zenoh's threads are started the same way, after.
    code = textwrap.dedent(
        """
        import json, threading
        from bus.scheduling import current_scheduling, set_realtime_priority
        before = current_scheduling()
        set_realtime_priority(7)
        seen = []
        t = threading.Thread(target=lambda: seen.append(current_scheduling()))
        t.start(); t.join(5)
        print(json.dumps([before, current_scheduling(), seen[0]]))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    ).stdout
    before, main_thread, started = (tuple(x) for x in json.loads(out))
    assert before[0] != "SCHED_FIFO"
    assert main_thread == ("SCHED_FIFO", 7) and started == ("SCHED_FIFO", 7)


def _spec(tmp_path, **kw) -> RunSpec:
    return RunSpec(run="rt-cmd", agents=rim_agents([0.0, 90.0], 0.2), out_dir=tmp_path, **kw)


def test_the_launcher_puts_the_plant_one_above_the_agents(tmp_path) -> None:
    def priorities(spec: RunSpec) -> tuple[int, int]:
        """(plant, agent a0) priorities as each reads them from the run's configuration."""
        launcher = Launcher(spec)
        path = tmp_path / f"config-{spec.rt_priority}.json"
        path.write_text(json.dumps(launcher.run_configuration()))
        plant = plant_process.options_from_config(path)["rt_priority"]
        return plant, agent_main.options_from_config(path, ["a0"])["rt_priority"]

    assert priorities(_spec(tmp_path, rt_priority=10)) == (11, 10)
    assert priorities(_spec(tmp_path)) == (0, 0)
    with pytest.raises(SchedulingError):
        _spec(tmp_path, rt_priority=99)


def test_eciton_run_passes_the_priority_and_refuses_bad_ones(tmp_path, capsys, monkeypatch):
    parser = run_cmd_parser()
    assert run_cmd.spec_from_args(parser.parse_args(["run"])).rt_priority == 0
    assert run_cmd.spec_from_args(parser.parse_args(["run", "--rt-priority", "5"])).rt_priority == 5
    assert main(["run", "--rt-priority", "99", "--out", str(tmp_path)]) == 2
    assert "1..98" in capsys.readouterr().err
    monkeypatch.setattr(run_cmd, "realtime_permitted", lambda _p: False)
    assert main(["run", "--rt-priority", "10", "--out", str(tmp_path)]) == 2
    assert "not permitted" in capsys.readouterr().err
    assert not list(tmp_path.iterdir()), "a refused run must start nothing"


def run_cmd_parser():
    import argparse

    parser = argparse.ArgumentParser()
    run_cmd.register(parser.add_subparsers())
    return parser


def test_bench_runtime_priority_auto_falls_back_to_time_sharing(monkeypatch) -> None:
    said = []
    monkeypatch.setattr(bench_runtime, "realtime_permitted", lambda _p: False)
    assert bench_runtime.resolve_rt_priority("auto", said.append) == 0
    assert said and "not permitted" in said[0]
    with pytest.raises(SchedulingError, match="not permitted"):
        bench_runtime.resolve_rt_priority("10", said.append)
    assert bench_runtime.resolve_rt_priority("0", said.append) == 0
    with pytest.raises(SchedulingError, match="auto or an integer"):
        bench_runtime.resolve_rt_priority("high", said.append)
    monkeypatch.setattr(bench_runtime, "realtime_permitted", lambda _p: True)
    assert bench_runtime.resolve_rt_priority("auto", said.append) == bench_runtime.AUTO_RT_PRIORITY
