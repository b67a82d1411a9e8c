"""How many agents share a process when a run does not say: the rule `eciton run` applies.

A firmware tick is cheap (about 10-25 us of Python); waking a process for it is not. `eciton
bench runtime` at N = 16, one process per agent, 100 Hz on 2 cores (docs/benchmarks.md): 341 us
of CPU per agent tick, of which the tick body is about 20 us hot; the rest is the wake-up, the
cold caches and the scheduler. `eciton bench lockstep` at N = 16, K = 1 ran 172 ticks/s on the
same 2 cores: about 5.8 ms a tick, 360 us per process per tick again, a round trip each. So one
process costs about ``PROCESS_TICK_COST`` of CPU per tick, in real time and in lockstep alike,
and at a rate of r Hz it takes r x 340 us of a core: at 100 Hz one core is full with about 29
processes. Half of each core is left to the plant (which receives every force), the record
writer and the rest of the machine, which makes ``PROCESSES_PER_CPU`` = 16 agent processes per
core at 100 Hz, and proportionally more at a lower rate, fewer at a higher one. It agrees with
what one process per agent did on this 2-core machine (bus notes: 98 % of ticks complete at 32
processes, 92-97 % at 64, collapse at 128).

Beyond that budget the agents are grouped ``GROUP_SIZE`` to a process (agent_fw/group.py: one
session, one clock, one wake-up per tick for all of them; 12-18 us per agent-tick measured with
16-32 agents to a process), in as few processes as that takes and never more than the budget,
with the agents spread evenly over them. An ``agents_per_process`` given by a flag, a scenario
file or a replayed run is always obeyed; the chosen K is written into the RunSpec, so the run's
config.json and its record hold it and ``--replay`` runs the same layout.
"""

from __future__ import annotations

import math
import os

PROCESS_TICK_COST = 340e-6  # [s of CPU] one agent process's tick: wake-up, tick, answer
PROCESSES_PER_CPU = 16  # agent processes one core holds at REFERENCE_RATE (see the top)
REFERENCE_RATE = 100.0  # [Hz] the rate PROCESSES_PER_CPU was measured at
GROUP_SIZE = 32  # agents to a process when grouped (fewer when the budget allows)


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity), which its children inherit."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def process_budget(cpus: int, rate: float) -> int:
    """How many agent processes ``cpus`` cores can wake every tick at ``rate`` Hz (>= 1)."""
    return max(1, math.floor(PROCESSES_PER_CPU * max(1, cpus) * REFERENCE_RATE / rate))


def auto_agents_per_process(n: int, rate: float, cpus: int) -> int:
    """K for ``n`` agents at ``rate`` Hz on ``cpus`` cores: 1 while n processes fit the
    budget, else the agents spread evenly over ceil(n / GROUP_SIZE) processes (at most the
    budget's)."""
    budget = process_budget(cpus, rate)
    if n <= budget:
        return 1
    processes = min(budget, math.ceil(n / GROUP_SIZE))
    return math.ceil(n / processes)


def layout_note(n: int, k: int, rate: float, cpus: int) -> str:
    """The one line `eciton run` prints when it grouped ``n`` agents ``k`` to a process."""
    processes = math.ceil(n / k)
    return (
        f"note: {n} agents, one process each, is more processes than {cpus} CPUs can wake "
        f"every tick at {rate:g} Hz (about {process_budget(cpus, rate)}): running them {k} to "
        f"a process ({processes} processes); --agents-per-process 1 forces one process per agent"
    )
