"""The real-time stepper: the plant's physics on the wall clock, waking once per tick.

Sim time t corresponds to wall time t0 + t. At each tick boundary the stepper integrates the
tick just past in physics steps, and a force that arrived during it acts from the first step
that starts after its arrival: the same as waking every physics step, at a tenth of the
wake-ups. The forces wait in a Zenoh ring channel until then, each stamped by Zenoh as it
arrived (bus.session.BusConfig.stamp_arrivals), so no Python thread wakes per force: at 64
agents that would be 6400 thread wake-ups a second.

A force is admitted when it is drained: only from a member (live token and hardware declaration,
plant.presence), tagged with a state the plant published (not ahead of the newest, ``seq_ahead``)
and at most the staleness timeout in ticks behind it (``seq_stale``), and never tagged below the
agent's last admitted force (``seq_backwards``); every refusal is counted by its reason. Each
agent's latest force is held and applied at its declared mounting point, clipped to its rated
force, until it is replaced, the agent leaves, or it is older than the staleness timeout, judged
at each tick's nominal wall time, so a late wake-up of the plant itself does not make every
agent look stale. A plant that falls more than MAX_CATCH_UP behind
wall time re-anchors its clock (a `stall` event) instead of racing to catch up.

The forces waiting for their physics step are kept in arrival order (ArrivalQueue): Zenoh's
stamps on one session come in order, so a tick's arrivals are appended, not sorted in, and the
work per force does not grow with what is waiting. What waits is bounded by the forces of
MAX_CATCH_UP of wall time (beyond that the clock is re-anchored and everything waiting acts at
once), and the Zenoh ring holding the forces between two drains by its capacity
(plant.process): nothing is kept per message beyond those bounds.
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Protocol

import numpy as np

from agent_fw.faults import FaultWindow
from agent_fw.live_faults import LiveFaults
from bus.messages import AgentForce
from plant.actuators import ActuatorModel, FaultTimeline, emit_due
from plant.core import PlantCore
from plant.metrics import RunMetrics
from plant.outlets import EventLog, StatePublisher
from plant.presence import Presence
from plant.tick_record import TickRecord, TickRecorder, snapshot

logger = logging.getLogger(__name__)

MAX_CATCH_UP = 1.0  # [s] behind wall time beyond which the plant re-anchors its clock
DIVERGED = 1e6  # ||e|| beyond which a run is ended as diverged
SEQ_AHEAD = "seq_ahead"  # tagged with a state the plant has not published
SEQ_STALE = "seq_stale"  # tagged with a state older than the staleness timeout in ticks
SEQ_BACKWARDS = "seq_backwards"  # tagged below the agent's last admitted force


class ForceInbox(Protocol):
    """The forces since the last drain, with their arrival times (bus.session.Inbox)."""

    foreign_stamps: int

    def drain_stamped(self) -> list[tuple[str, AgentForce, float | None, str]]: ...


def _arrived(arrival: tuple[float, AgentForce]) -> float:
    return arrival[0]


class ArrivalQueue:
    """Admitted forces waiting for the first physics step that starts after their arrival,
    oldest first; a force out of order (rare: Zenoh stamps one session's samples in order) is
    inserted at its place."""

    def __init__(self) -> None:
        self._items: list[tuple[float, AgentForce]] = []
        self._head = 0  # items before it have been taken

    def __len__(self) -> int:
        return len(self._items) - self._head

    @property
    def kept(self) -> int:
        """Entries held in memory, the taken ones not yet compacted away included."""
        return len(self._items)

    def add(self, arrivals: Iterable[tuple[float, AgentForce]]) -> None:
        items = self._items
        for arrival in arrivals:
            if len(items) > self._head and arrival[0] < items[-1][0]:
                bisect.insort(items, arrival, lo=self._head, key=_arrived)
            else:
                items.append(arrival)

    def take_until(self, t: float) -> list[tuple[float, AgentForce]]:
        """The forces that arrived at or before t, in order, taken off the queue."""
        items, head = self._items, self._head
        end = bisect.bisect_right(items, t, lo=head, key=_arrived)
        out = items[head:end]
        if end == len(items):
            items.clear()
            self._head = 0
        elif end > 1024 and end > len(items) // 2:
            del items[:end]  # compact: the taken ones are not kept
            self._head = 0
        else:
            self._head = end
        return out

    def drop_agents(self, gone: set[str]) -> None:
        """Forget the waiting forces of agents that are no longer members."""
        self._items = [a for a in self._items[self._head :] if a[1].agent_id not in gone]
        self._head = 0


class RealtimeStepper:
    """Drives PlantCore on the monotonic clock."""

    def __init__(
        self,
        core: PlantCore,
        stop: threading.Event,
        presence: Presence,
        inbox: ForceInbox,
        metrics: RunMetrics,
        record: TickRecorder,
        events: EventLog,
        state: StatePublisher,
        faults: Sequence[FaultWindow] = (),
        live: LiveFaults | None = None,
        tick_observers: Sequence[Callable[[TickRecord], None]] = (),
    ) -> None:
        self.core = core
        self.stop = stop
        self.actuators = ActuatorModel(faults)  # each force acts through its agent's motor
        self.faults = FaultTimeline(faults)  # fault / fault_end events at each tick
        self.live = live  # faults injected while the run goes (agent_fw.live_faults)
        self.presence = presence
        self.inbox = inbox
        self.metrics = metrics
        self.record = record
        self.events = events
        self.state = state
        # Shown each tick after the metrics and the record; each must return at once.
        self.tick_observers = tuple(tick_observers)
        self.warned_foreign_stamps = False
        self.last_seq: dict[str, int] = {}  # agent -> seq of its last admitted force

    def run(self) -> str | None:
        """Step until the run ends; returns why ("settled", "duration", "diverged"), or None
        when it was stopped."""
        core, cfg = self.core, self.core.config
        dt, substeps, period = cfg.physics_dt, cfg.substeps, cfg.tick_period
        self.state.publish()
        t0 = time.monotonic()
        pending = ArrivalQueue()
        live = self.presence.live_now()
        while not self.stop.is_set():
            tick_start = t0 + core.seq * period  # wall time of the current tick's start
            wait = tick_start + period - time.monotonic()
            if wait > 0:
                if self.stop.wait(wait):
                    break
                continue
            if -wait > MAX_CATCH_UP:
                self.metrics.stalls += 1
                self.events.emit("stall", detail=f"plant {-wait:.2f} s behind wall time")
                t0 = time.monotonic() - (core.seq + 1) * period
                tick_start = t0 + core.seq * period
            self.presence.apply()
            emit_due(self.events, self.faults, core.t, self.live, self.actuators)
            arrivals = self.take_arrivals()
            was_live, live = live, self.presence.live_now()
            pending.add(a for a in arrivals if a[1].agent_id in live)
            # Also drop what is still pending from an agent that has just left: a force that
            # arrived in the last physics step of the previous tick waits here, and applied
            # after the leave it would bring the departed agent back until it went stale.
            gone = was_live - live
            if gone and pending:
                pending.drop_agents(gone)
            apply = self._apply
            for j in range(substeps):
                for arrival in pending.take_until(tick_start + j * dt):
                    apply(*arrival)
                core.physics_step(core.resultant())
            core.seq += 1
            core.t = core.seq * period
            if not np.all(np.isfinite(core.y)) or core.error_norm() > DIVERGED:
                return "diverged"
            core.observe()
            judged_at = tick_start + period
            for agent_id in core.expire(judged_at):
                self.presence.went_stale(agent_id, cfg.stale_timeout)
            tick = snapshot(core, self.presence.live_now(), time.monotonic(), judged_at)
            self.metrics.on_tick(tick)
            self.record.on_tick(tick)
            for observe in self.tick_observers:
                observe(tick)
            self.record.write_due()
            self.state.publish()
            reason = core.finished()
            if reason:
                return reason
        return None

    def take_arrivals(self) -> list[tuple[float, AgentForce]]:
        """Every force that arrived since the last call, with its arrival time."""
        drained = self.inbox.drain_stamped()
        now = time.monotonic()
        if self.inbox.foreign_stamps and not self.warned_foreign_stamps:
            self.warned_foreign_stamps = True
            logger.warning(
                "forces stamped by another Zenoh node (a router between the agents and the plant "
                "that timestamps, Zenoh's default for routers): their arrival is taken when the "
                "plant reads them, up to one tick late; turn timestamping off on that router"
            )
        arrivals = []
        presence = self.presence
        newest = self.core.seq  # the newest state published
        oldest = newest - self.core.config.stale_ticks
        with presence.cond:
            for _key, msg, arrived, sender in drained:
                if not self._admit(msg, newest, oldest, sender):
                    continue
                # our session's stamp on arrival (None: stamped elsewhere, see the warning)
                received = now if arrived is None else min(arrived, now)
                self.metrics.answer_received(msg, received)
                arrivals.append((received, msg))
        return arrivals

    def _admit(self, msg: AgentForce, newest: int, oldest: int, sender: str | None = None) -> bool:
        """May this force (from session ``sender``) act? The first rule it breaks is its
        reason (the caller holds cond)."""
        presence, agent_id, seq = self.presence, msg.agent_id, msg.seq
        if not presence.admit(agent_id, "AgentForce", sender):
            return False
        reason = None
        if seq > newest:
            reason = SEQ_AHEAD
        elif seq < oldest:
            reason = SEQ_STALE
        elif seq < self.last_seq.get(agent_id, -1):
            reason = SEQ_BACKWARDS
        if reason is not None:
            presence.refuse(agent_id, reason, "AgentForce")
            return False
        self.last_seq[agent_id] = seq
        return True

    def _apply(self, received: float, msg: AgentForce) -> None:
        core = self.core  # the motor acts at the sim time of the tick the force arrived in
        if msg.seq < core.seq - core.config.stale_ticks:
            # Admitted within the timeout, but its arrival time came only after the plant
            # stepped on: a plant catching up after a stall (or a freeze) runs many ticks in a
            # moment of wall time, and an answer to an old state must not act as fresh.
            with self.presence.cond:
                self.presence.refuse(msg.agent_id, SEQ_STALE, "AgentForce")
            return
        hw = self.presence.hardware[msg.agent_id]  # admitted: declared (never removed)
        f, clamped = self.actuators.apply(
            msg.agent_id, msg.f, hw.f_max, core.seq * core.config.tick_period
        )
        self.metrics.forces_clamped += clamped
        if self.core.receive_force(msg.agent_id, f, hw.r, msg.seq, received):
            self.presence.force_arrived(msg.agent_id)
