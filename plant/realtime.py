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

The forces come off the bus as plain values (bus.session.Inbox.drain_forces: no message object
per force) and are admitted, queued and applied as such: at hundreds of agents the plant's cost
is its work per force, and each step of it is a few dictionary lookups and one row write.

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
import math
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np

from agent_fw.faults import FaultWindow
from agent_fw.live_faults import LiveFaults
from plant.actuators import ActuatorModel, FaultTimeline, emit_due
from plant.core import DIVERGED, PlantCore
from plant.metrics import RunMetrics
from plant.outlets import EventLog, StatePublisher
from plant.presence import Presence
from plant.tick_record import TickRecord, TickRecorder, snapshot

if TYPE_CHECKING:
    from bus.session import ForceRow

logger = logging.getLogger(__name__)

MAX_CATCH_UP = 1.0  # [s] behind wall time beyond which the plant re-anchors its clock
SEQ_AHEAD = "seq_ahead"  # tagged with a state the plant has not published
SEQ_STALE = "seq_stale"  # tagged with a state older than the staleness timeout in ticks
SEQ_BACKWARDS = "seq_backwards"  # tagged below the agent's last admitted force


class ForceInbox(Protocol):
    """The forces since the last drain, with their arrival times and senders, as plain values
    (bus.session.Inbox.drain_forces: agent_id, seq, f_x, f_y, dwell, arrival, sender)."""

    foreign_stamps: int

    def drain_forces(self) -> list[ForceRow]: ...


Arrival = tuple[float, str, int, float, float]
"""An admitted force: (arrival on the plant's clock, agent_id, seq, f_x, f_y)."""


def _arrived(arrival: Arrival) -> float:
    return arrival[0]


class ArrivalQueue:
    """Admitted forces waiting for the first physics step that starts after their arrival,
    oldest first; a force out of order (rare: Zenoh stamps one session's samples in order) is
    inserted at its place. Each entry is a tuple whose first item is its arrival time and
    second its agent's id (an Arrival)."""

    def __init__(self) -> None:
        self._items: list[Arrival] = []
        self._head = 0  # items before it have been taken

    def __len__(self) -> int:
        return len(self._items) - self._head

    @property
    def kept(self) -> int:
        """Entries held in memory, the taken ones not yet compacted away included."""
        return len(self._items)

    def add(self, arrivals: Iterable[Arrival]) -> None:
        items, append = self._items, self._items.append
        last = items[-1][0] if len(items) > self._head else -math.inf  # newest arrival kept
        for arrival in arrivals:
            if arrival[0] < last:
                bisect.insort(items, arrival, lo=self._head, key=_arrived)
            else:
                append(arrival)
                last = arrival[0]

    def take_until(self, t: float) -> list[Arrival]:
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
        self._items = [a for a in self._items[self._head :] if a[1] not in gone]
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
        self.t0 = 0.0  # monotonic time of sim time 0 (re-anchored on a stall)
        self.pending = ArrivalQueue()
        self.members: set[str] = set()  # the members when the last tick's forces were taken
        self.judged_at = 0.0  # the plant-clock time the last tick's staleness was judged at
        self.forces_received = 0  # valid AgentForce messages drained from the bus

    def run(self) -> str | None:
        """Step until the run ends; returns why ("settled", "duration", "diverged"), or None
        when it was stopped."""
        core, cfg = self.core, self.core.config
        period = cfg.tick_period
        self.state.publish()
        self.t0 = time.monotonic()
        self.pending = ArrivalQueue()
        self.members = self.presence.live_now()
        while not self.stop.is_set():
            tick_start = self.t0 + core.seq * period  # wall time of the current tick's start
            wait = tick_start + period - time.monotonic()
            if wait > 0:
                if self.stop.wait(wait):
                    break
                continue
            reason = self.close_tick(-wait)
            if reason:
                return reason
        return None

    def close_tick(self, behind: float) -> str | None:
        """Run the tick just past (``behind`` s late), show it to the observers and publish
        the next state; why the run ends there, or None."""
        core = self.core
        # The tick's membership changes (a stall's hundreds of stale agents and their
        # recoveries) are one change for the verdict (plant.verdict).
        with self.events.together():
            if not self._tick(behind):
                return "diverged"
        tick = snapshot(core, self.presence.live_now(), time.monotonic(), self.judged_at)
        self.metrics.on_tick(tick)
        self.record.on_tick(tick)
        for observe in self.tick_observers:
            observe(tick)
        self.record.write_due()
        self.state.publish()
        return core.finished()

    def _tick(self, behind: float) -> bool:
        """Integrate the tick just past with the forces that arrived in it and judge their
        staleness; False if the object diverged."""
        core, cfg = self.core, self.core.config
        dt, substeps, period = cfg.physics_dt, cfg.substeps, cfg.tick_period
        if behind > MAX_CATCH_UP:
            self.metrics.stalls += 1
            self.events.emit("stall", detail=f"plant {behind:.2f} s behind wall time")
            self.t0 = time.monotonic() - (core.seq + 1) * period
        tick_start = self.t0 + core.seq * period
        pending = self.pending
        self.presence.apply()
        emit_due(self.events, self.faults, core.t, self.live, self.actuators)
        arrivals = self.take_arrivals()
        was_live, live = self.members, self.presence.live_now()
        self.members = live
        pending.add(a for a in arrivals if a[1] in live)
        # Also drop what is still pending from an agent that has just left: a force that
        # arrived in the last physics step of the previous tick waits here, and applied
        # after the leave it would bring the departed agent back until it went stale.
        gone = was_live - live
        if gone and pending:
            pending.drop_agents(gone)
        for j in range(substeps):
            if pending:
                self._apply(pending.take_until(tick_start + j * dt))
            core.physics_step(core.resultant())
        core.seq += 1
        core.t = core.seq * period
        if not np.all(np.isfinite(core.y)) or core.error_norm() > DIVERGED:
            return False
        core.observe()
        self.judged_at = judged_at = tick_start + period
        for agent_id in core.expire(judged_at):
            self.presence.went_stale(agent_id, cfg.stale_timeout)
        return True

    def take_arrivals(self) -> list[Arrival]:
        """Every force that arrived since the last call and is admitted, with its arrival
        time, in order; each refused one is counted by its reason (``_admit``)."""
        drained = self.inbox.drain_forces()
        self.forces_received += len(drained)
        now = time.monotonic()
        if self.inbox.foreign_stamps and not self.warned_foreign_stamps:
            self.warned_foreign_stamps = True
            logger.warning(
                "forces stamped by another Zenoh node (a router between the agents and the plant "
                "that timestamps, Zenoh's default for routers): their arrival is taken when the "
                "plant reads them, up to one tick late; turn timestamping off on that router"
            )
        arrivals: list[Arrival] = []
        append = arrivals.append
        presence, last_seq, answer = self.presence, self.last_seq, self.metrics.answer
        live, claimant = presence.live, presence.claimant
        newest = self.core.seq  # the newest state published
        oldest = newest - self.core.config.stale_ticks
        with presence.cond:
            for agent_id, seq, fx, fy, dwell, arrived, sender in drained:
                # The common case inline: a member's force from its claimant, tagged with a
                # state between the staleness bound and the newest, not below its last one.
                claimed = claimant.get(agent_id)
                if (
                    agent_id not in live
                    or (claimed is not None and claimed != sender)
                    or not oldest <= seq <= newest
                    or seq < last_seq.get(agent_id, -1)
                ) and not self._admit(agent_id, seq, newest, oldest, sender):
                    continue
                last_seq[agent_id] = seq
                # our session's stamp on arrival (None: stamped elsewhere, see the warning)
                received = now if arrived is None or arrived > now else arrived
                answer(seq, dwell, received)
                append((received, agent_id, seq, fx, fy))
        return arrivals

    def _admit(
        self, agent_id: str, seq: int, newest: int, oldest: int, sender: str | None = None
    ) -> bool:
        """May this force (from session ``sender``) act? The first rule it breaks is its
        reason (the caller holds cond)."""
        presence = self.presence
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
        return True

    def _apply(self, arrivals: list[Arrival]) -> None:
        """Let each of these forces act, in order, through its agent's motor, from now on."""
        core = self.core  # the motor acts at the sim time of the tick the force arrived in
        oldest = core.seq - core.config.stale_ticks
        t = core.seq * core.config.tick_period
        presence, motor, receive = self.presence, self.actuators.apply, core.receive_force
        hardware, dropped, faulted = presence.hardware, presence.dropped, self.actuators.faulted
        for received, agent_id, seq, fx, fy in arrivals:
            if seq < oldest:
                # Admitted within the timeout, but its arrival time came only after the plant
                # stepped on: a plant catching up after a stall (or a freeze) runs many ticks
                # in a moment of wall time, and an answer to an old state must not act as
                # fresh.
                with presence.cond:
                    presence.refuse(agent_id, SEQ_STALE, "AgentForce")
                continue
            hw = hardware[agent_id]  # admitted: declared (never removed)
            if hw.f_max is None and agent_id not in faulted:  # a motor that only obeys
                f = (fx, fy)
            else:
                f, clamped = motor(agent_id, (fx, fy), hw.f_max, t)
                if clamped:
                    self.metrics.forces_clamped += 1
            if receive(agent_id, f, hw.r, seq, received) and agent_id in dropped:
                presence.force_arrived(agent_id)
