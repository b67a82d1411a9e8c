"""What a bench reads from /proc about a run's processes: RSS, CPU and run-queue time.

`_Sampler` samples a running launcher's processes at fixed points of the run (CPU at 1/4 and
3/4 of it, RSS at 1/2); `cpu_figures` turns two samples into the shares `eciton bench runtime`
reports.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from deploy.host_cpu import steal_share, system_cpu

SAMPLE_POLL = 0.05  # [s] the sampler's poll of the plant's sim time


def rss_kib(pid: int) -> dict[str, int]:
    """VmRSS and RssAnon [kB] of a live process ({} if it is gone)."""
    out: dict[str, int] = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "RssAnon"):
                    out[key] = int(value.split()[0])
    except (FileNotFoundError, ProcessLookupError):
        return {}
    return out


def sched_ns(pid: int) -> tuple[int, int] | None:
    """(on-CPU, runnable-waiting) ns summed over the process's threads; None if it is gone."""
    cpu = wait = 0
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except (FileNotFoundError, ProcessLookupError):
        return None
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                fields = f.read().split()
        except (FileNotFoundError, ProcessLookupError):
            continue  # a thread that just ended
        cpu += int(fields[0])
        wait += int(fields[1])
    return cpu, wait


def descendants(pid: int) -> list[int]:
    """The pids of every live process below ``pid`` (children, theirs, ...), from /proc."""
    found: list[int] = []
    todo = [pid]
    while todo:
        parent = todo.pop()
        try:
            tids = os.listdir(f"/proc/{parent}/task")
        except (FileNotFoundError, ProcessLookupError):
            continue
        for tid in tids:
            try:
                with open(f"/proc/{parent}/task/{tid}/children") as f:
                    kids = [int(v) for v in f.read().split()]
            except (FileNotFoundError, ProcessLookupError):
                continue  # a thread that just ended
            found += kids
            todo += kids
    return found


@dataclass
class _CpuSample:
    wall: float
    system: tuple[float, float, float | None]
    plant: tuple[int, int] | None
    agents: dict[int, tuple[int, int]]
    bench: dict[int, tuple[int, int]]  # this process and the floor probe
    # The run's other processes: the plant's record writer, the agent host, a coordinator.
    helpers: dict[int, tuple[int, int]] = field(default_factory=dict)


def _cpu_sample(
    plant_pid: int, agent_pids: list[int], bench_pids: list[int], helper_pids: list[int]
) -> _CpuSample:
    def sample(pids: list[int]) -> dict[int, tuple[int, int]]:
        return {pid: s for pid in pids if (s := sched_ns(pid)) is not None}

    return _CpuSample(
        time.monotonic(),
        system_cpu(),
        sched_ns(plant_pid),
        sample(agent_pids),
        sample(bench_pids),
        sample(helper_pids),
    )


def cpu_figures(
    a: _CpuSample, b: _CpuSample, rate: float, n_agents: int | None = None
) -> dict[str, float | None]:
    """CPU use between two samples: system busy/steal [% of all CPUs], CPU pressure [% of wall
    time], plant [% of a core], agents in total [% of a core], per agent tick [us] of CPU and of
    run-queue wait, and what processes outside the run used [% of all CPUs]: busy time less the
    steal, the plant's, the agents', the run's helpers', this process's and the probe's (other
    users on a shared machine, kernel threads). The steal comes off because the kernel counts
    the time the hypervisor took as busy in /proc/stat but in no task's run time
    (CONFIG_PARAVIRT_TIME_ACCOUNTING): left in, it would read as other processes' use.
    Per agent tick: the agent processes' total over n_agents (default: one agent per process)."""
    wall = b.wall - a.wall
    capacity = wall * (os.cpu_count() or 1)
    idle, steal = b.system[0] - a.system[0], b.system[1] - a.system[1]
    psi = None if a.system[2] is None or b.system[2] is None else b.system[2] - a.system[2]
    both = [pid for pid in b.agents if pid in a.agents]
    agent_cpu = [(b.agents[p][0] - a.agents[p][0]) * 1e-9 for p in both]
    agent_wait = [(b.agents[p][1] - a.agents[p][1]) * 1e-9 for p in both]
    ticks = wall * rate
    per_agent_ticks = ticks * (len(both) if n_agents is None else n_agents)
    plant = None
    if a.plant is not None and b.plant is not None and wall > 0:
        plant = 100.0 * (b.plant[0] - a.plant[0]) * 1e-9 / wall
    bench = sum((b.bench[p][0] - a.bench[p][0]) * 1e-9 for p in b.bench if p in a.bench)
    helpers = sum((b.helpers[p][0] - a.helpers[p][0]) * 1e-9 for p in b.helpers if p in a.helpers)
    ours = sum(agent_cpu) + bench + helpers + (0.0 if plant is None else plant / 100.0 * wall)
    other = None
    if capacity > 0:
        other = 100.0 * max(0.0, (capacity - idle - steal) - ours) / capacity
    return {
        "window_s": wall,
        "system_busy_pct": 100.0 * max(0.0, 1.0 - idle / capacity) if capacity > 0 else None,
        "steal_pct": steal_share(steal, wall),
        "cpu_pressure_pct": 100.0 * psi / wall if psi is not None and wall > 0 else None,
        "other_processes_pct": other,
        "bench_core_pct": 100.0 * bench / wall if wall > 0 else None,
        "helpers_core_pct": 100.0 * helpers / wall if wall > 0 else None,
        "plant_core_pct": plant,
        "agents_core_pct": 100.0 * sum(agent_cpu) / wall if wall > 0 and both else None,
        "agent_cpu_us_per_tick": 1e6 * sum(agent_cpu) / per_agent_ticks
        if both and per_agent_ticks > 0
        else None,
        "agent_runq_wait_us_per_tick": 1e6 * sum(agent_wait) / per_agent_ticks
        if both and per_agent_ticks > 0
        else None,
    }


class _Sampler:
    """A thread that samples /proc at fixed points of the run: CPU at 1/4 and 3/4 of it, RSS at
    1/2. The points are on the wall clock from the plant's first state with t > 0 (sim time
    follows wall time in real time; the monitor's sim time stops if the state goes non-finite,
    which the bus rejects)."""

    def __init__(self, launcher: Any, seconds: float, rate: float, probe_pid: int) -> None:
        self.launcher = launcher
        self.bench_pids = [os.getpid(), probe_pid]
        self.seconds = seconds
        self.rate = rate
        self.stop = threading.Event()
        self.rss: dict[int, dict[str, int]] = {}  # agent process pid -> its RSS
        self.cpu: dict[str, float | None] = {}
        self.plant_rss: dict[str, int] = {}
        self.started = 0.0  # monotonic time of the first state with t > 0
        self.thread = threading.Thread(target=self._run, name="bench-sampler", daemon=True)

    def __enter__(self) -> _Sampler:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=5.0)

    def _sim_time(self) -> float:
        monitor = self.launcher.monitor
        return monitor.snapshot()[0] if monitor is not None else 0.0

    def _wait_until(self, t: float) -> bool:
        """Wait until t [s] of wall time after the sim started; False if stopped first."""
        return not self.stop.wait(max(0.0, self.started + t - time.monotonic()))

    def _helper_pids(self, plant_pid: int, agent_pids: list[int]) -> list[int]:
        """The run's processes that are neither the plant nor an agent: the plant's record
        writer (its child), the agent host, a coordinator."""
        launcher = self.launcher
        extra = [p.pid for p in (launcher.host.proc if launcher.host else None,
                                 launcher.coordinator) if p is not None]  # fmt: skip
        return sorted(set(descendants(plant_pid) + extra) - set(agent_pids) - {plant_pid})

    def _run(self) -> None:
        plant_pid = self.launcher.plant.pid
        # One entry per agent process (agents sharing a process share its pid).
        pids = [p.pid for p in self.launcher.agent_processes()]
        n_agents = len(self.launcher.agents)
        while self._sim_time() <= 0.0:
            if self.stop.wait(SAMPLE_POLL):
                return
        self.started = time.monotonic()
        helpers = self._helper_pids(plant_pid, pids)  # the plant's writer is up by now
        if not self._wait_until(0.25 * self.seconds):
            return
        first = _cpu_sample(plant_pid, pids, self.bench_pids, helpers)
        if not self._wait_until(0.5 * self.seconds):
            return
        self.rss = {pid: rss_kib(pid) for pid in pids}
        self.plant_rss = rss_kib(plant_pid)
        if not self._wait_until(0.75 * self.seconds):
            return
        last = _cpu_sample(plant_pid, pids, self.bench_pids, helpers)
        self.cpu = cpu_figures(first, last, self.rate, n_agents)
