"""The plant process: integrates the carried object, publishes its state, aggregates the forces.

Real time: physics steps at a fixed rate on the monotonic clock (late wake-ups catch up, so sim
time follows wall time), each agent's latest force held and applied at its true contact point
from the physics step after it arrived (Zenoh stamps each on arrival; the loop reads them once a
tick); every tick period the state is published. A force older than the staleness timeout
stops acting; presence comes from the agents' liveliness tokens.

Lockstep: the plant publishes tick k and waits until every live agent has answered with a force
tagged k, or until the per-tick wall-clock deadline; only answers tagged k, received while tick k
is open, act on tick k. An agent that dies or stalls is released by its liveliness withdrawal
(`leave`) or by the deadline (`barrier_timeout`), so the run never hangs. A timed-out agent is
not waited for again until one of its answers makes it in time (`barrier_rejoin`); its late
answers are counted and dropped (`late_answer`). The callbacks keep the barrier's bookkeeping:
the answer that empties the set of awaited agents wakes the loop, once. Forces are applied in
agent-id order (plant.core), so a lockstep run is reproducible bit for bit.

The run ends on settling (||e|| in the band for settle_hold) or at the duration; the plant then
publishes an `end` event, on which agents shut down, and writes the summary into the record.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from bus.keys import RunKeys
from bus.messages import AgentForce, AgentTelemetry, PlantEvent, PlantState
from bus.scheduling import set_realtime_priority
from bus.session import Bus, BusConfig, Inbox
from bus.signals import StopSignals
from plant.core import ForceSlot, PlantConfig, PlantCore
from plant.model import ObjectParams
from plant.record import RunRecorder
from plant.record_writer import RecordWriterError, WriterProcess

logger = logging.getLogger(__name__)

CLOCKS = ("realtime", "lockstep")
RECORD_WRITERS = ("process", "inline")  # where the MCAP writing runs (plant.record_writer)
FRESH_TICKS = 2  # a force is fresh if computed from state at most this many ticks old
MAX_CATCH_UP = 1.0  # [s] behind wall time beyond which the plant re-anchors its clock
DIVERGED = 1e6  # ||e|| beyond which a run is ended as diverged
LATENCY_SAMPLES = 200_000  # latency / control-delay samples kept for the percentiles
RECORD_BATCH = 25  # lockstep ticks recorded together
PROGRESS_PERIOD = 0.05  # [s] wall: the state goes to plant/progress at most this often
BARRIER_FLUSH_AFTER = 0.1  # [s] wall: a lockstep barrier waiting longer flushes the record
REALTIME_PHYSICS_DT = 1e-3  # [s] default physics step on the wall clock
FORCE_INBOX_TICKS = 32  # real time: forces kept per agent between two drains (a stalled plant)


@dataclass(frozen=True)
class PlantRunConfig:
    run: str
    bus: BusConfig
    record_path: Path
    plant: PlantConfig = field(default_factory=PlantConfig)
    clock: str = "realtime"
    expected_agents: int = 0  # start the clock once this many agents are present
    start_timeout: float = 30.0  # [s] wall; start anyway after this, recording who is missing
    barrier_timeout: float = 1.0  # [s] wall per lockstep tick
    scenario: dict = field(default_factory=dict)
    record_writer: str = "process"  # MCAP writing in a writer process, or inline in this one

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        if self.record_writer not in RECORD_WRITERS:
            raise ValueError(
                f"record_writer must be one of {RECORD_WRITERS}, got {self.record_writer!r}"
            )


@dataclass(frozen=True)
class _TickRecord:
    """One tick as the record keeps it (lockstep writes it while the next tick is out)."""

    seq: int
    t: float
    y: np.ndarray
    e: np.ndarray
    e_dot: np.ndarray
    error_norm: float
    forces: dict[str, ForceSlot]  # the forces that acted on this tick (a copy)
    live: set[str]
    wall: float  # monotonic time when the tick's forces were complete
    # Real time: the plant-clock time this tick's staleness was judged at, against which each
    # held force's time since arrival is recorded; None in lockstep (forces act on their tick).
    judged_at: float | None = None


def _percentiles_ms(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    a = np.asarray(values) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


class PlantProcess:
    """One run of the plant: the bus callbacks feed it, one loop drives PlantCore."""

    def __init__(self, config: PlantRunConfig) -> None:
        self.config = config
        self.keys = RunKeys(config.run)
        self.core = PlantCore(config.plant)
        self.stop = threading.Event()
        self.stop_reason = ""
        self.cond = threading.Condition()
        # Shared with the Zenoh callbacks, guarded by self.cond:
        self.live: set[str] = set()
        # Real time: the forces wait in a Zenoh ring channel, stamped by Zenoh on arrival, until
        # the loop drains them once a tick (see _run_realtime); set by run().
        self.force_inbox: Inbox[AgentForce] | None = None
        self.warned_foreign_stamps = False
        self.presence: list[tuple[str, bool, float]] = []
        self.telemetry: dict[str, AgentTelemetry] = {}
        self.sent_at: dict[int, float] = {}
        # The most recent LATENCY_SAMPLES of each (bounded: a long run must not grow memory).
        self.latency: deque[float] = deque(maxlen=LATENCY_SAMPLES)  # less the agent's dwell [s]
        self.control_delay: deque[float] = deque(maxlen=LATENCY_SAMPLES)  # publish -> acting
        # Lockstep barrier, also guarded by self.cond:
        self.open_tick = -1  # the tick whose answers count, -1 while none is open
        self.answers: dict[str, tuple[AgentForce, float]] = {}  # answers tagged open_tick
        self.waiting: set[str] = set()  # agents the open tick still waits for
        self.late_answers = 0  # answers that came after their tick closed (dropped)
        self.late_from: set[str] = set()  # who sent them, since the loop last looked
        # An answer that reaches _on_force after its agent's leave: sent before the token was
        # withdrawn, but zenoh-python hands each subscription's samples to a thread of its own,
        # so the two are handled here in either order. Its tick closed without it (dropped,
        # bus/PROTOCOL.md section 7): not the agent's lateness.
        self.answers_after_leave = 0
        self.left: set[str] = set()  # agents whose token went, until they come back
        self.duplicate_answers = 0  # second answers from one agent to the open tick (dropped)
        self.tick_deadline = 0.0  # monotonic time at which the open tick closes regardless
        self.lockstep_result: str | None = None  # why the run ended (set by whoever ended it)
        self.lockstep_done = False  # the loop is over: no callback may advance the plant
        self._unrecorded: list[_TickRecord] = []  # lockstep ticks waiting to be recorded
        self._next_progress = 0.0  # monotonic time of the next state on plant/progress
        # Main-loop only:
        self.seen: dict[str, float] = {}  # agent -> sim time first seen
        self.dropped: dict[str, str] = {}  # agent -> why, while it is gone
        self.fresh_ticks = 0
        self.counted_ticks = 0
        self.all_in_wall: float | None = None  # monotonic time of the first tick with all N
        self.barrier_timeouts = 0
        self.released: set[str] = set()  # timed out: not waited for until answering in time
        self.late_reported: set[str] = set()
        self.stalls = 0

    # --- Zenoh callbacks: store and signal --------------------------------------------------
    def _note_latency(self, msg: AgentForce, received: float) -> None:
        """Control delay and plant -> agent -> plant latency of one answer (cond held)."""
        sent = self.sent_at.get(msg.seq)
        if sent is not None and msg.dwell > 0:
            self.control_delay.append(received - sent)
            self.latency.append(max(0.0, received - sent - msg.dwell))

    def _on_force(self, _key: str, msg: AgentForce) -> None:
        """Lockstep: an answer (on Zenoh's callback thread); the one that completes the tick
        runs it."""
        now = time.monotonic()
        agent_id = msg.agent_id
        with self.cond:
            self._note_latency(msg, now)
            if msg.seq == self.open_tick:
                if agent_id in self.answers:  # the first answer to a tick is the one that acts
                    self.duplicate_answers += 1
                    return
                self.answers[agent_id] = (msg, now)
                waiting = self.waiting
                if agent_id in waiting:
                    waiting.discard(agent_id)
                    if not waiting:
                        self._lockstep_advance()
            elif agent_id in self.left:  # overtaken here by its own leave: dropped
                self.answers_after_leave += 1
            else:  # tagged with a tick that is closed: never applied to another one
                self.late_answers += 1
                self.late_from.add(agent_id)

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            agent_id = self.keys.agent_id_from_key(key)
        except ValueError:
            return
        with self.cond:
            if alive:
                self.live.add(agent_id)
                self.left.discard(agent_id)
                self.presence.append((agent_id, alive, time.monotonic()))
            else:
                self.live.discard(agent_id)
                self.left.add(agent_id)
                self.answers.pop(agent_id, None)
                self.presence.append((agent_id, alive, time.monotonic()))
                if agent_id in self.waiting:
                    self.waiting.discard(agent_id)
                    if not self.waiting and self.open_tick >= 0:
                        self._lockstep_advance()  # it was the last one awaited
            self.cond.notify_all()

    def _on_telemetry(self, _key: str, msg: AgentTelemetry) -> None:
        with self.cond:
            self.telemetry[msg.agent_id] = msg

    def request_stop(self, reason: str) -> None:
        self.stop_reason = reason
        self.stop.set()
        with self.cond:
            self.cond.notify_all()

    # --- events ---------------------------------------------------------------------------
    def _event(self, kind: str, agent_id: str = "", detail: str = "", **data: Any) -> None:
        t = self.core.t
        self.recorder.event(
            {"t": t, "kind": kind, "agent_id": agent_id, "detail": detail, "data": data}
        )
        try:
            self.events_pub.put(PlantEvent(kind, t, agent_id, detail, data))
        except Exception:
            logger.warning("could not publish %s event", kind, exc_info=True)

    def _process_presence(self) -> None:
        with self.cond:
            changes, self.presence = self.presence, []
        for agent_id, alive, _wall in changes:
            if alive:
                first = agent_id not in self.seen
                self.seen.setdefault(agent_id, self.core.t)
                self.dropped.pop(agent_id, None)
                self._event("join", agent_id, "first join" if first else "rejoined")
            else:
                self.core.drop(agent_id)
                self.dropped[agent_id] = "left"
                self.released.discard(agent_id)
                self._event("leave", agent_id, "liveliness token withdrawn")

    def _take_arrivals(self) -> tuple[list[tuple[float, AgentForce]], set[str]]:
        """Real time: every force that arrived since the last call, with its arrival time."""
        inbox = self.force_inbox
        assert inbox is not None
        drained = inbox.drain_stamped()
        now = time.monotonic()
        if inbox.foreign_stamps and not self.warned_foreign_stamps:
            self.warned_foreign_stamps = True
            logger.warning(
                "forces stamped by another Zenoh node (a router between the agents and the plant "
                "that timestamps, Zenoh's default for routers): their arrival is taken when the "
                "plant reads them, up to one tick late; turn timestamping off on that router"
            )
        arrivals = []
        with self.cond:
            for _key, msg, arrived in drained:
                # our session's stamp on arrival (None: stamped elsewhere, see the warning)
                received = now if arrived is None else min(arrived, now)
                self._note_latency(msg, received)
                arrivals.append((received, msg))
            return arrivals, set(self.live)

    def _apply(self, received: float, msg: AgentForce) -> None:
        agent_id = msg.agent_id
        if self.core.receive_force(agent_id, msg.f, msg.r, msg.seq, received) and (
            self.dropped.get(agent_id) == "stale"
        ):
            del self.dropped[agent_id]
            self._event("recovered", agent_id, "forces arrive again")

    # --- one control tick's bookkeeping -----------------------------------------------------
    @property
    def lockstep(self) -> bool:
        return self.config.clock == "lockstep"

    def _publish_state(self, lockstep: bool) -> None:
        core = self.core
        e, e_dot = core.error()
        y = core.y.tolist()
        now = time.monotonic()
        with self.cond:
            self.sent_at[core.seq] = now
            self.sent_at.pop(core.seq - 1000, None)
        state = PlantState(
            seq=core.seq,
            t=core.t,
            e=tuple(e.tolist()),
            e_dot=tuple(e_dot.tolist()),
            pose=tuple(y[:3]),
            velocity=tuple(y[3:]),
            lockstep=lockstep,
        )
        self.state_pub.put(state)
        if now >= self._next_progress:
            self.progress_pub.put(state)
            self._next_progress = now + PROGRESS_PERIOD

    def _tick_snapshot(self, live: set[str], judged_at: float | None = None) -> _TickRecord:
        """What the record keeps of the current tick, taken before the state moves on."""
        core = self.core
        e, e_dot = core.error()
        return _TickRecord(
            core.seq, core.t, core.y, e, e_dot, core.error_norm(), dict(core.forces), live,
            time.monotonic(), judged_at,
        )  # fmt: skip

    def _record_tick(self, judged_at: float) -> None:
        with self.cond:
            live = set(self.live)
        self._write_tick(self._tick_snapshot(live, judged_at))

    def _write_unrecorded(self) -> None:
        """Record the lockstep ticks not recorded yet (in batches: warm caches, ~4x cheaper)."""
        ticks = self._unrecorded
        for tick in ticks:
            self._write_tick(tick)
        ticks.clear()

    def _write_tick(self, tick: _TickRecord) -> None:
        """Record one tick (its state and the forces that acted on it); count fresh ticks."""
        seq, t, forces, live = tick.seq, tick.t, tick.forces, tick.live
        y = tick.y.tolist()  # plain floats: json writes them without a numpy fallback
        self.recorder.state(
            {
                "seq": seq,
                "t": t,
                "pose": y[:3],
                "velocity": y[3:],
                "e": tick.e.tolist(),
                "e_dot": tick.e_dot.tolist(),
                "error_norm": tick.error_norm,
                "agents_alive": len(live),
            }
        )
        if forces:
            period = self.config.plant.tick_period
            judged_at = tick.judged_at
            self.recorder.forces(
                {
                    "t": t,
                    "seq": seq,
                    "forces": {
                        agent_id: {
                            "f": slot.f,
                            "r": slot.r,
                            "state_seq": slot.seq,
                            "age": (seq - slot.seq) * period,
                            "held": 0.0 if judged_at is None else judged_at - slot.received_at,
                        }
                        for agent_id, slot in forces.items()
                    },
                }
            )
        # Fresh-tick share: every live agent's force from state at most FRESH_TICKS old.
        expected = self.config.expected_agents
        if self.all_in_wall is None:
            if len(forces) >= max(expected, 1):
                self.all_in_wall = tick.wall
            else:
                return
        if live:
            self.counted_ticks += 1
            fresh = forces.keys() >= live and all(seq - forces[a].seq <= FRESH_TICKS for a in live)
            self.fresh_ticks += int(fresh)

    def _expire(self, now: float) -> None:
        for agent_id in self.core.expire(now):
            self.dropped[agent_id] = "stale"
            self._event("stale", agent_id, f"no force for {self.config.plant.stale_timeout:g} s")

    # --- drivers --------------------------------------------------------------------------
    def _wait_for_agents(self) -> None:
        n = self.config.expected_agents
        if n <= 0:
            return
        with self.cond:
            ok = self.cond.wait_for(
                lambda: len(self.live) >= n or self.stop.is_set(), self.config.start_timeout
            )
            present = len(self.live)
        if not ok:
            self._event("start_timeout", detail=f"{present} of {n} agents present")

    def _run_realtime(self) -> str:
        """Physics on the wall clock, waking once per tick.

        Sim time t corresponds to wall time t0 + t. At each tick boundary the loop integrates
        the tick just past in physics steps, and a force that arrived during it acts from the
        first step that starts after its arrival: the same as waking every physics step, at a
        tenth of the wake-ups. The forces wait in a Zenoh ring channel until then, each stamped
        by Zenoh as it arrived (BusConfig.stamp_arrivals), so no Python thread wakes per force:
        at 64 agents that was 6400 thread wake-ups a second. Staleness is judged at each tick's
        nominal wall time, so a late wake-up of the plant itself does not make every agent look
        stale.
        """
        core, cfg = self.core, self.config.plant
        dt, substeps, period = cfg.physics_dt, cfg.substeps, cfg.tick_period
        self._publish_state(lockstep=False)
        t0 = time.monotonic()
        pending: list[tuple[float, AgentForce]] = []
        while not self.stop.is_set():
            tick_start = t0 + core.seq * period  # wall time of the current tick's start
            wait = tick_start + period - time.monotonic()
            if wait > 0:
                if self.stop.wait(wait):
                    break
                continue
            if -wait > MAX_CATCH_UP:
                self.stalls += 1
                self._event("stall", detail=f"plant {-wait:.2f} s behind wall time")
                t0 = time.monotonic() - (core.seq + 1) * period
                tick_start = t0 + core.seq * period
            self._process_presence()
            arrivals, live = self._take_arrivals()
            # Also drop what is still pending from an agent that has just left: a force that
            # arrived in the last physics step of the previous tick waits here, and applied
            # after the leave it would bring the departed agent back until it went stale.
            pending = [a for a in [*pending, *arrivals] if a[1].agent_id in live]
            pending.sort(key=lambda arrival: arrival[0])
            for j in range(substeps):
                step_start = tick_start + j * dt
                while pending and pending[0][0] <= step_start:
                    self._apply(*pending.pop(0))
                core.physics_step(core.resultant())
            core.seq += 1
            core.t = core.seq * period
            if not np.all(np.isfinite(core.y)) or core.error_norm() > DIVERGED:
                return "diverged"
            core.observe()
            self._expire(now=tick_start + period)
            self._record_tick(judged_at=tick_start + period)
            self._publish_state(lockstep=False)
            reason = core.finished()
            if reason:
                return reason
        return self.stop_reason or "stopped"

    def _run_lockstep(self) -> str:
        """Open tick 0, then let the answers drive the ticks; this thread only keeps time.

        The callback whose answer completes tick k (or the liveliness change that does)
        integrates it and publishes k+1 on its own thread: no thread hand-off per tick. This
        thread wakes at the open tick's deadline to close it without the missing answers, and
        on a long wait records what is pending and flushes the record.
        """
        timeout = self.config.barrier_timeout
        with self.cond:
            self.core.observe()
            self._lockstep_open()
            self._lockstep_run_free()
            flushed_tick = -1
            while self.lockstep_result is None and not self.stop.is_set():
                tick, remaining = self.open_tick, self.tick_deadline - time.monotonic()
                if remaining <= 0:
                    self._lockstep_step()  # the deadline passed: close the tick as it is
                    continue
                if self.cond.wait(min(remaining, BARRIER_FLUSH_AFTER, timeout)):
                    continue
                if self.open_tick == tick and tick != flushed_tick and self.lockstep_result is None:
                    # The same tick open for a while: put everything on disk before waiting on.
                    flushed_tick = tick
                    self._write_unrecorded()
                    self.recorder.flush()
            self.lockstep_done = True  # from now on no callback advances the plant
            self._write_unrecorded()
        return self.lockstep_result or self.stop_reason or "stopped"

    def _lockstep_open(self) -> None:
        """Open the current tick: whom to wait for, its deadline; publish its state."""
        if self.presence:
            self._process_presence()
        self.open_tick = self.core.seq
        self.answers = {}
        self.waiting = self.live - self.released
        self.tick_deadline = time.monotonic() + self.config.barrier_timeout
        self._publish_state(lockstep=True)

    def _lockstep_run_free(self) -> None:
        """With nobody to wait for, the ticks follow one another at once."""
        while not self.waiting and self.lockstep_result is None and not self.stop.is_set():
            self._lockstep_step()

    def _lockstep_advance(self) -> None:
        """The open tick's last awaited answer is in (or its agent left): run the tick."""
        if self.lockstep_done or self.lockstep_result is not None or self.stop.is_set():
            return
        self._lockstep_step()
        self._lockstep_run_free()

    def _lockstep_step(self) -> None:
        """Close the open tick k, apply its answers, integrate to k+1 and open it (or end).

        Called with self.cond held, on whichever thread closed the tick.
        """
        core = self.core
        k = self.open_tick
        answers, missing = self.answers, sorted(self.waiting)
        late, self.late_from = self.late_from, set()
        live = set(self.live)
        self.open_tick = -1
        self.answers = {}
        self.waiting = set()
        if missing or late or self.presence:
            self._process_presence()
            self._release(k, missing)
            self._report_late(late)
        # Only answers tagged k act on tick k (answers holds nothing else), in agent-id order.
        core.set_forces(
            {
                agent_id: ForceSlot(msg.f, msg.r, k, received)
                for agent_id, (msg, received) in sorted(answers.items())
            }
        )
        if self.released and not self.released.isdisjoint(answers):
            for agent_id in sorted(self.released.intersection(answers)):
                self.released.discard(agent_id)
                self._event("barrier_rejoin", agent_id, f"answered tick {k} in time")
        self._unrecorded.append(self._tick_snapshot(live))
        core.advance_tick(core.resultant(only_seq=k))
        core.observe()
        reason = core.finished()
        if reason:
            self.lockstep_result = reason
            self.cond.notify_all()
            return
        self._lockstep_open()
        # The record of the ticks so far is written while the agents compute k+1.
        if len(self._unrecorded) >= RECORD_BATCH:
            self._write_unrecorded()

    def _release(self, k: int, missing: list[str]) -> None:
        """Stop waiting for agents that missed tick k's deadline, until they answer in time."""
        timeout = self.config.barrier_timeout
        for agent_id in missing:
            self.barrier_timeouts += 1
            self.released.add(agent_id)
            self.late_reported.discard(agent_id)
            self._event(
                "barrier_timeout",
                agent_id,
                f"no answer to tick {k} within {timeout:g} s; not waited for until it answers "
                "in time again",
                tick=k,
            )

    def _report_late(self, late: set[str]) -> None:
        for agent_id in sorted(late - self.late_reported):
            self.late_reported.add(agent_id)
            self._event("late_answer", agent_id, "answer to a closed tick, dropped")

    def run(self) -> dict[str, Any]:
        cfg = self.config
        cfg.record_path.parent.mkdir(parents=True, exist_ok=True)
        wall_start = time.monotonic()
        # The writer process is started before the session opens: a child is never started
        # from a process that holds one, even with exec (ZENOH-NOTES on fork).
        writer = WriterProcess if cfg.record_writer == "process" else None
        with (
            RunRecorder(cfg.record_path, cfg.scenario, writer=writer) as recorder,
            # Real time: Zenoh stamps each force as it arrives (see _run_realtime).
            Bus(cfg.bus if self.lockstep else replace(cfg.bus, stamp_arrivals=True)) as bus,
        ):
            self.recorder = recorder
            self.state_pub = bus.publisher(self.keys.state)
            self.progress_pub = bus.publisher(self.keys.progress)
            self.events_pub = bus.publisher(self.keys.events)
            if self.lockstep:
                bus.subscribe(self.keys.all_forces, AgentForce, self._on_force)
            else:
                capacity = max(FORCE_INBOX_TICKS * cfg.expected_agents, 1024)
                self.force_inbox = bus.inbox(self.keys.all_forces, AgentForce, capacity=capacity)
            bus.subscribe(self.keys.all_telemetry, AgentTelemetry, self._on_telemetry)
            bus.watch_liveliness(self.keys.all_alive, self._on_alive)
            bus.declare_token(self.keys.plant_alive)
            self._wait_for_agents()
            self._process_presence()
            self._event("start", detail=cfg.clock, agents=len(self.seen))
            sim_wall_start = time.monotonic()
            run = self._run_lockstep if cfg.clock == "lockstep" else self._run_realtime
            reason = run()
            sim_wall = time.monotonic() - sim_wall_start
            self._process_presence()
            summary = self.summary(reason, sim_wall, wall_start, bus.rejections.snapshot())
            self._event("end", detail=reason)
            for t in self.telemetry.values():
                recorder.telemetry({"t": self.core.t, **asdict(t)})
            recorder.summary(summary)
            bus.close(timeout=2.0)
        return summary

    def summary(
        self, reason: str, sim_wall: float, wall_start: float, rejections: dict[str, int]
    ) -> dict[str, Any]:
        core = self.core
        settled = core.settle.entered_at
        with self.cond:
            latency = list(self.latency)
            delay = list(self.control_delay)
            telemetry = dict(self.telemetry)
        lat50, lat99 = _percentiles_ms(latency)
        del50, del99 = _percentiles_ms(delay)
        return {
            "run": self.config.run,
            "clock": self.config.clock,
            "end_reason": reason,
            "settling_time": settled,
            # settled: ended by settling, or ran its full duration and ended inside the band
            "converged": reason == "settled" or (reason == "duration" and settled is not None),
            "final_error": core.error_norm(),
            "final_pose": core.y[:3].tolist(),
            "sim_time": core.t,
            "wall_time": sim_wall,
            "real_time_factor": core.t / sim_wall if sim_wall > 0 else None,
            "ticks": core.seq,
            "agents_seen": sorted(self.seen),
            "agents_dropped": sorted(self.dropped),
            "fresh_tick_share": self.fresh_ticks / self.counted_ticks
            if self.counted_ticks
            else None,
            "latency_p50_ms": lat50,
            "latency_p99_ms": lat99,
            "control_delay_p50_ms": del50,
            "control_delay_p99_ms": del99,
            "cold_start_plant_s": None
            if self.all_in_wall is None
            else self.all_in_wall - wall_start,
            "all_forces_monotonic": self.all_in_wall,
            "barrier_timeouts": self.barrier_timeouts,
            "late_answers": self.late_answers,
            "answers_after_leave": self.answers_after_leave,
            "duplicate_answers": self.duplicate_answers,
            "physics_dt": self.config.plant.physics_dt,
            "plant_stalls": self.stalls,
            "agent_overruns": int(sum(t.overruns for t in telemetry.values())),
            "agent_ticks": int(sum(t.ticks for t in telemetry.values())),
            "rejections": rejections,
        }


# --- command line (the launcher starts `python -m plant` with these options) ----------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run name: the Zenoh namespace eciton/<run>/")
    p.add_argument(
        "--listen",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="where agents connect, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument(
        "--mode",
        choices=("router", "peer"),
        default="router",
        help="Zenoh mode of the plant's session (router: routes for its clients)",
    )
    p.add_argument("--record", required=True, type=Path, help="MCAP file to write")
    p.add_argument(
        "--clock",
        choices=CLOCKS,
        default="realtime",
        help="realtime (physics on the wall clock) or lockstep (tick barrier)",
    )
    p.add_argument(
        "--agents",
        type=int,
        default=0,
        help="start the clock once this many agents are present (0: at once)",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=30.0,
        help="start anyway after this long without all agents [s] (30)",
    )
    p.add_argument(
        "--barrier-timeout",
        type=float,
        default=1.0,
        help="lockstep: per-tick wall-clock deadline for the answers [s] (1)",
    )
    p.add_argument("--rate", type=float, default=100.0, help="tick (state) rate [Hz]")
    p.add_argument(
        "--physics-dt",
        type=float,
        default=None,
        help="fixed integration step [s] (default: one tick period in lockstep, where forces "
        f"are held for the whole tick; {REALTIME_PHYSICS_DT:g} s in real time)",
    )
    p.add_argument(
        "--stale-timeout",
        type=float,
        default=None,
        help="a force older than this stops acting [s] (5 tick periods)",
    )
    p.add_argument("--duration", type=float, default=60.0, help="end at this sim time [s]")
    p.add_argument(
        "--settle-hold",
        type=float,
        default=1.0,
        help="end once ||e|| <= 0.01 held this long [s sim] (1)",
    )
    p.add_argument("--no-end-on-settle", action="store_true", help="run the whole duration")
    p.add_argument("--target", default="1,1,1", help="X,Y,THETA; write --target=-1,0,0")
    p.add_argument("--mass", type=float, default=1.0, help="m [kg]")
    p.add_argument("--inertia", type=float, default=1.0, help="I [kg m^2]")
    p.add_argument("--radius", type=float, default=0.2, help="R [m] (recorded only)")
    p.add_argument("--scenario-json", default="{}", help="scenario to record (JSON)")
    p.add_argument("--summary-out", type=Path, default=None, help="also write the summary here")
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="P",
        help="run the plant SCHED_FIFO at real-time priority P (1-99; `eciton run --rt-priority` "
        "gives it one above the agents); its record writer inherits it (0: time-sharing, default)",
    )
    p.add_argument(
        "--record-writer",
        choices=RECORD_WRITERS,
        default="process",
        help="process: the MCAP writing runs in a writer process beside the plant, off the "
        "tick (default); inline: in the plant's own tick",
    )


def config_from_args(args: argparse.Namespace) -> PlantRunConfig:
    target = tuple(float(v) for v in args.target.split(","))
    params = ObjectParams(m=args.mass, I=args.inertia, R=args.radius, target=target)
    stale = args.stale_timeout if args.stale_timeout is not None else 5.0 / args.rate
    physics_dt = args.physics_dt
    if physics_dt is None:
        physics_dt = 1.0 / args.rate if args.clock == "lockstep" else REALTIME_PHYSICS_DT
    scenario = json.loads(args.scenario_json)
    scenario["physics_dt"] = physics_dt  # what the reference simulator needs to reproduce it
    plant = PlantConfig(
        params=params,
        tick_rate=args.rate,
        physics_dt=physics_dt,
        stale_timeout=stale,
        settle_hold=args.settle_hold,
        duration=args.duration,
        end_on_settle=not args.no_end_on_settle,
    )
    return PlantRunConfig(
        run=args.run,
        bus=BusConfig(mode=args.mode, listen=tuple(args.listen)),
        record_path=args.record,
        plant=plant,
        clock=args.clock,
        expected_agents=args.agents,
        start_timeout=args.start_timeout,
        barrier_timeout=args.barrier_timeout,
        scenario=scenario,
        record_writer=args.record_writer,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m plant", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    return run_from_args(args)


def run_from_args(args: argparse.Namespace) -> int:
    """Run the plant from parsed options (`python -m plant` and `eciton plant`)."""
    try:
        config = config_from_args(args)
        set_realtime_priority(args.rt_priority)  # before any thread starts
    except ValueError as exc:
        print(f"plant: error: {exc}", file=sys.stderr)
        return 2
    plant = PlantProcess(config)
    try:
        with StopSignals(plant.request_stop):  # SIGTERM / SIGINT end the run early
            summary = plant.run()
    except RecordWriterError as exc:  # the record is not whole: the run failed
        print(f"plant: error: {exc}", file=sys.stderr)
        return 1
    text = json.dumps(summary)
    if args.summary_out:
        args.summary_out.write_text(text)
    print(text, flush=True)
    return 0
