"""The floors: what this machine and the bus leave to any program, with no Eciton on top.

Two floors, because the two clocks ask different things of the machine: real time asks that a
sleeping process wake on time (the loop floor), lockstep asks how fast a barrier of N processes
can turn over the bus (the barrier floor). Neither can stand in for the other.

The loop floor. A bare fixed-rate loop waits on threading.Event.wait to absolute deadlines
start + k * T, T = 1 / rate (as the agents' FixedRateLoop does), and does no work. Deadline k
is *on time* if the loop was running within one period after it: lateness_k <= T, where
lateness_k is the time from deadline k to the loop's first wake-up at or after it. A deadline
passed during a stall counts once, like a plant tick: a stall of d ms makes about d / T - 1
deadlines late. This matches the plant's fresh-tick criterion, which gives the
state -> agent -> plant chain two periods, of which the agent's wait for its own next tick
takes up to one: what is left for wake-ups and transport is one period. `eciton bench runtime`
runs it in this process before a run (`measure_floor`, the idle floor) and in a probe process
beside the run (`start_probe` / `stop_probe`, the concurrent floor):
`python -m deploy.bench.floor --probe-out FILE` is that probe.

The barrier floor. `barrier_ticks_per_s` closes a bare lockstep barrier over the same bus
(`bus.Bus`, a router session like the plant's, the same keys and messages) with N echo agents
(deploy/bench/echo_agent.py under --clock lockstep: each state answered on arrival with a zero
force) and no physics, firmware, record or launcher monitor: the transport's ceiling for
`eciton bench lockstep`. The same barrier with the firmware in place of the echo agents
(``program`` FIRMWARE_PROGRAM, `eciton bench lockstep --firmware-floor`) is what is left of it
with Eciton's agents and none of its plant: it parts the agents' share of a lockstep run's
cost from the plant's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bus.keys import RunKeys
from bus.messages import AgentForce, AgentHardware, PlantEvent, PlantState
from bus.scheduling import set_realtime_priority
from bus.session import Bus, BusConfig, free_loopback_port, loopback_endpoint
from bus.signals import StopSignals

RATE = 100.0  # [Hz] the agents' control rate and the plant's tick rate
PROBE_STOP_TIMEOUT = 5.0  # [s] for the floor probe to write its result after SIGTERM
PROBE_START_TIMEOUT = 60.0  # [s] for the floor probe to start its loop
PROBE_READY = "floor probe: loop started"
BARRIER_START_TIMEOUT = 60.0  # [s] wall for the echo agents to come up
BARRIER_TICK_TIMEOUT = 1.0  # [s] wall per bare-barrier tick
STOP_GRACE = 5.0  # [s] after SIGTERM before SIGKILL


# --- the loop floor: a bare fixed-rate loop ------------------------------------------------


@dataclass(frozen=True)
class Floor:
    """On-time share of a bare loop's deadlines (see the module docstring for the definition)."""

    ticks: int  # deadlines counted
    on_time: int  # of those, woken within one period
    late_p99_ms: float | None
    late_max_ms: float | None

    @property
    def share(self) -> float | None:
        return self.on_time / self.ticks if self.ticks else None


def bare_loop(
    rate: float,
    stop: threading.Event,
    max_seconds: float,
    clock: Callable[[], float] = time.monotonic,
) -> tuple[float, np.ndarray]:
    """Wait to absolute deadlines start + k / rate until stop or max_seconds; no work per tick.

    Returns (start, lateness): lateness[k] is the time [s] from deadline k to the first wake-up
    at or after it (no deadline is skipped: after a stall the passed ones are stamped in turn).
    """
    period = 1.0 / rate
    start = clock()
    end = start + max_seconds
    n_max = int(max_seconds * rate) + 1
    lateness = np.empty(n_max)
    k = 0
    while k < n_max and not stop.is_set():
        deadline = start + k * period
        if deadline > end:
            break
        now = clock()
        if now < deadline:
            if stop.wait(deadline - now):
                break
            now = clock()
        lateness[k] = now - deadline
        k += 1
    return start, lateness[:k]


def floor_from_lateness(
    start: float,
    period: float,
    lateness: np.ndarray,
    window: tuple[float, float] | None = None,
) -> Floor:
    """Count the deadlines (inside window, monotonic [t0, t1], if given) woken within a period."""
    lateness = np.asarray(lateness, dtype=float)
    if window is not None:
        deadlines = start + np.arange(len(lateness)) * period
        lateness = lateness[(deadlines >= window[0]) & (deadlines <= window[1])]
    if len(lateness) == 0:
        return Floor(0, 0, None, None)
    late_ms = lateness * 1e3
    return Floor(
        ticks=len(lateness),
        on_time=int(np.count_nonzero(lateness <= period)),
        late_p99_ms=float(np.percentile(late_ms, 99)),
        late_max_ms=float(late_ms.max()),
    )


def measure_floor(seconds: float, rate: float = RATE, rt_priority: int = 0) -> Floor:
    """The bare loop in this thread for `seconds` (SCHED_FIFO at rt_priority if > 0), and its
    on-time share."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    set_realtime_priority(rt_priority)
    try:
        start, lateness = bare_loop(rate, threading.Event(), seconds)
    finally:
        os.sched_setscheduler(0, policy, param)
    return floor_from_lateness(start, 1.0 / rate, lateness)


def probe_main(argv: Sequence[str] | None = None) -> int:
    """The floor probe process: run the bare loop until SIGTERM, write the lateness as JSON."""
    p = argparse.ArgumentParser(prog="python -m deploy.bench.floor", description=__doc__)
    p.add_argument("--probe-out", type=Path, required=True, metavar="FILE")
    p.add_argument("--rate", type=float, default=RATE)
    p.add_argument("--max-seconds", type=float, default=600.0)
    p.add_argument("--rt-priority", type=int, default=0)
    args = p.parse_args(argv)
    set_realtime_priority(args.rt_priority)  # the plant's: above the agents (see bench_one)
    stop = threading.Event()
    parent = os.getppid()
    result: list[tuple[float, np.ndarray]] = []
    loop = threading.Thread(
        target=lambda: result.append(bare_loop(args.rate, stop, args.max_seconds)),
        name="floor-loop",
    )
    # SIGTERM / SIGINT set `stop` through StopSignals (bus/signals.py): a handler that set it
    # itself could deadlock on the lock of the stop.wait() it interrupted.
    with StopSignals(lambda _name: stop.set()):
        loop.start()
        print(PROBE_READY, flush=True)  # the bench starts the run on this line
        while loop.is_alive() and not stop.wait(1.0):
            if os.getppid() != parent:
                stop.set()  # the bench is gone
        loop.join(timeout=PROBE_STOP_TIMEOUT)
    if not result:
        return 1  # the loop did not end (or failed): nothing to write
    start, lateness = result[0]
    tmp = args.probe_out.with_suffix(".tmp")
    tmp.write_text(
        json.dumps({"start": start, "period": 1.0 / args.rate, "lateness": lateness.tolist()})
    )
    tmp.replace(args.probe_out)
    return 0


def start_probe(probe_file: Path, seconds: float, rt_priority: int) -> subprocess.Popen:
    """Start the floor probe and wait until its loop runs, so that its deadlines cover the
    whole counting window of the run started after it (a probe started with the run could still
    be importing when a short run ends). Its output goes to floor-probe.log beside probe_file.
    Raises RuntimeError if it is not running within PROBE_START_TIMEOUT; the caller stops it
    (stop_probe) in every case."""
    from deploy.launcher import child_environment

    with open(probe_file.with_name("floor-probe.log"), "wb") as log:
        probe = subprocess.Popen(
            [sys.executable, "-m", "deploy.bench.floor",
             "--probe-out", str(probe_file),
             "--rate", repr(RATE),
             "--max-seconds", repr(seconds * 20 + 120),
             "--rt-priority", str(rt_priority)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=log,
            env=child_environment(),  # as the launcher's children
        )  # fmt: skip
    assert probe.stdout is not None
    ready, _, _ = select.select([probe.stdout], [], [], PROBE_START_TIMEOUT)
    line = probe.stdout.readline().decode(errors="replace").strip() if ready else ""
    if line != PROBE_READY:
        exited = probe.poll()
        if ready and not line and exited is None:
            # Its stdout closed: it is exiting. Reap it for its exit code (poll() right after
            # the end of its output can still find it running).
            with contextlib.suppress(subprocess.TimeoutExpired):
                exited = probe.wait(timeout=PROBE_STOP_TIMEOUT)
        stop_probe(probe)
        why = (
            f"did not start its loop within {PROBE_START_TIMEOUT:g} s"
            if exited is None
            else f"exited with code {exited} before its loop started"
        )
        raise RuntimeError(f"the floor probe {why}; see {probe_file.with_name('floor-probe.log')}")
    return probe


def stop_probe(probe: subprocess.Popen) -> bool:
    """SIGTERM the floor probe and reap it (SIGKILL past PROBE_STOP_TIMEOUT); True if it
    stopped on SIGTERM, and so wrote its file."""
    stopped = True
    if probe.poll() is None:
        probe.terminate()
        try:
            probe.wait(timeout=PROBE_STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            stopped = False
            probe.kill()
            probe.wait(timeout=PROBE_STOP_TIMEOUT)
    if probe.stdout is not None:
        probe.stdout.close()
    return stopped


# --- the barrier floor: a bare lockstep barrier over the same bus --------------------------


class _Barrier:
    """The bare plant side: counts the answers to the open tick, wakes the loop at N."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.cond = threading.Condition()
        self.live: set[str] = set()
        self.tick = -1
        self.answered = 0

    def on_force(self, _key: str, msg: AgentForce) -> None:
        with self.cond:
            if msg.seq == self.tick:
                self.answered += 1
                if self.answered == self.n:
                    self.cond.notify()

    def on_alive(self, key: str, alive: bool) -> None:
        with self.cond:
            (self.live.add if alive else self.live.discard)(key)
            self.cond.notify()


ECHO_PROGRAM = "deploy.bench.echo_agent"
FIRMWARE_PROGRAM = "agent_fw"


def echo_command(
    run: str, endpoint: str, agent_id: str | list[str], program: str = ECHO_PROGRAM
) -> list[str]:
    """The command line of one lockstep echo agent process (deploy/bench/echo_agent.py), of
    several agents in one process for a list of ids; with ``program`` FIRMWARE_PROGRAM, the
    same agents running the firmware (agent_fw takes the same options)."""
    ids = [agent_id] if isinstance(agent_id, str) else agent_id
    who = (
        ["--id", ids[0], "--r=0.2,0.0"]
        if len(ids) == 1
        else ["--members", json.dumps([{"id": a, "r": [0.2, 0.0]} for a in ids])]
    )
    return [sys.executable, "-m", program, "--run", run, *who,
            "--rate", repr(RATE), "--clock", "lockstep",
            "--connect", endpoint, "--exit-with-parent"]  # fmt: skip


def barrier_ticks_per_s(
    n: int, ticks: int, run: str, per_process: int = 1, program: str = ECHO_PROGRAM
) -> float:
    """Ticks per wall second of a bare barrier with n echo agents over the same bus, K =
    ``per_process`` to a process, the plant's session as the plant opens it (batched
    transport, plant.process.plant_bus_config). With ``program`` FIRMWARE_PROGRAM the agents
    run the firmware instead (booted, stepping on each state, all of zero error): the
    barrier's floor with Eciton's agents and none of its plant."""
    keys = RunKeys(run)
    endpoint = loopback_endpoint(free_loopback_port())
    barrier = _Barrier(n)
    procs: list[subprocess.Popen] = []
    ids = [f"e{i}" for i in range(n)]
    groups = [ids[i : i + per_process] for i in range(0, n, per_process)]
    with Bus(BusConfig(mode="router", listen=(endpoint,), low_latency=False)) as bus:
        try:
            bus.subscribe(keys.all_forces, AgentForce, barrier.on_force)
            # Taken and dropped: an agent waits for a subscriber before it declares itself.
            bus.subscribe(keys.all_hardware, AgentHardware, lambda _key, _msg: None)
            bus.watch_liveliness(keys.all_alive, barrier.on_alive)
            state_pub = bus.publisher(keys.state)
            events_pub = bus.publisher(keys.events)
            for group in groups:
                procs.append(
                    subprocess.Popen(
                        echo_command(run, endpoint, group, program),
                        stdin=subprocess.DEVNULL,
                        stdout=subprocess.DEVNULL,
                    )
                )
            with barrier.cond:
                if not barrier.cond.wait_for(lambda: len(barrier.live) >= n, BARRIER_START_TIMEOUT):
                    raise RuntimeError(f"only {len(barrier.live)} of {n} agents came up")
            zeros = (0.0, 0.0, 0.0)
            started = time.monotonic()
            for k in range(ticks):
                with barrier.cond:
                    barrier.tick, barrier.answered = k, 0
                state_pub.put(PlantState(k, k / RATE, zeros, zeros, zeros, zeros, True))
                with barrier.cond:
                    if not barrier.cond.wait_for(
                        lambda: barrier.answered >= n, BARRIER_TICK_TIMEOUT
                    ):
                        raise RuntimeError(f"bare barrier: tick {k} timed out")
            elapsed = time.monotonic() - started
            events_pub.put(PlantEvent("end", ticks / RATE))
        finally:
            _stop_all(procs)
    return ticks / elapsed


def _stop_all(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + STOP_GRACE
    for p in procs:
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(2.0)


if __name__ == "__main__":
    sys.exit(probe_main())
