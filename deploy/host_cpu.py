"""The machine's CPU time as the kernel counts it (/proc/stat, /proc/pressure/cpu).

It sits in deploy/, not deploy/bench/, because `eciton run` reads the steal too (its summary's
one-line steal note); the benches read it from here.

On a VM part of the time can go to the host instead: steal, the time a virtual CPU wanted to
run and the hypervisor ran something else. It is counted as busy in /proc/stat but in no
task's run time (CONFIG_PARAVIRT_TIME_ACCOUNTING), and no code in the guest can get it back: a
real-time run that lost 20 % of the CPUs to its host is late for the host's reasons. The
benches and `eciton run` report it so that a slow figure can be told from slow code.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

STEAL_NOTE_PCT = 5.0  # [% of all CPUs] of steal above which a run or a bench says so


def system_cpu() -> tuple[float, float, float | None]:
    """(idle, steal) CPU-seconds summed over all CPUs since boot, from /proc/stat, and the CPU
    pressure total [s] from /proc/pressure/cpu ("some": time in which at least one runnable
    task waited for a CPU), or None without PSI. Busy time is taken as wall time x CPUs less
    idle: user/system in /proc/stat are sampled at timer ticks, which a workload that wakes on
    a 1 kHz / 100 Hz grid fools (it can sleep through most of them)."""
    hz = os.sysconf("SC_CLK_TCK")
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:9]]
    idle = (fields[3] + fields[4]) / hz
    steal = fields[7] / hz
    psi = None
    try:
        with open("/proc/pressure/cpu") as f:
            for line in f:
                if line.startswith("some"):
                    psi = int(line.rsplit("total=", 1)[1]) * 1e-6
    except (FileNotFoundError, OSError, ValueError, IndexError):
        psi = None
    return idle, steal, psi


def steal_share(steal_s: float, window_s: float, cpus: int | None = None) -> float | None:
    """Steal [CPU-seconds over all CPUs] in a window as a % of all the CPUs' time in it."""
    capacity = window_s * (cpus or os.cpu_count() or 1)
    return 100.0 * steal_s / capacity if capacity > 0 else None


@dataclass(frozen=True)
class StealWindow:
    """Steal from the moment of ``StealWindow.begin()`` on: ``.share()`` in % of all CPUs."""

    wall: float
    steal: float

    @classmethod
    def begin(cls) -> StealWindow:
        return cls(time.monotonic(), system_cpu()[1])

    def share(self) -> float | None:
        return steal_share(system_cpu()[1] - self.steal, time.monotonic() - self.wall)
