"""The lockstep barrier: the plant's tick advances when every live agent has answered it.

The barrier publishes tick k and waits until every member (an agent with a live token and a
hardware declaration, plant.presence) has answered with a force tagged k, or until the per-tick
wall-clock deadline; only answers tagged k, received while tick k is open, from members, act on
tick k, each at its agent's declared mounting point and clipped to its rated force. An answer
from anyone else is refused and counted (no token: an intruder; a token without declaration:
undeclared), and a token that never declares is never waited for. An agent that dies or
stalls is released by its liveliness withdrawal (on_leave) or by the deadline (a
`barrier_timeout` event), so the run never hangs. A timed-out agent is not waited for again
until one of its answers makes it in time (`barrier_rejoin`); its late answers are counted and
dropped (`late_answer`). The answer that empties the set of
awaited agents runs the tick on the thread that delivered it, once: no thread hand-off per
tick. Forces are applied in agent-id order (plant.core), so a lockstep run is reproducible bit
for bit.

Every method but on_force, on_answers and run expects the plant's lock (cond) held; those take
it themselves.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from agent_fw.faults import FaultWindow
from agent_fw.live_faults import LiveFaults
from bus.messages import AgentForce
from plant.actuators import ActuatorModel, FaultTimeline, emit_due
from plant.core import ForceSlot, PlantCore, clamp_to_rating
from plant.metrics import RunMetrics
from plant.outlets import EventLog, StatePublisher
from plant.presence import Presence
from plant.tick_record import TickRecord, TickRecorder, snapshot

if TYPE_CHECKING:
    from bus.session import ForceRow

BARRIER_FLUSH_AFTER = 0.1  # [s] wall: a barrier waiting longer flushes the record
JOIN_WAIT = 30.0  # [s] wall: how long a tick waits for an agent due to join at it


class LockstepBarrier:
    """Drives PlantCore one tick per round of answers."""

    def __init__(
        self,
        core: PlantCore,
        cond: threading.Condition,
        stop: threading.Event,
        presence: Presence,
        metrics: RunMetrics,
        record: TickRecorder,
        events: EventLog,
        state: StatePublisher,
        timeout: float,
        faults: Sequence[FaultWindow] = (),
        joins: Sequence[tuple[float, str]] = (),
        join_wait: float = JOIN_WAIT,
        live: LiveFaults | None = None,
        tick_observers: Sequence[Callable[[TickRecord], None]] = (),
    ) -> None:
        self.core = core
        self.cond = cond
        self.stop = stop
        self.presence = presence
        self.metrics = metrics
        self.record = record
        self.events = events
        self.state = state
        self.timeout = timeout  # [s] wall per tick
        self.actuators = ActuatorModel(faults)  # each answer acts through its agent's motor
        self.faults = FaultTimeline(faults)  # fault / fault_end events as their ticks open
        self.live = live  # faults injected while the run goes (agent_fw.live_faults)
        self.joins = sorted((float(t), a) for t, a in joins)  # (sim time, agent) not yet due
        self.join_wait = join_wait  # [s] wall
        # Shown each closed tick after the metrics and the record; each must return at once.
        self.tick_observers = tuple(tick_observers)
        self.holding_until: float | None = None  # a tick held for its joiners, until then
        # Guarded by cond:
        self.open_tick = -1  # the tick whose answers count, -1 while none is open
        # Tagged open_tick: agent -> its answer as it acts (through its motor on arrival, or
        # as commanded where the motor has a fault, which acts when the tick closes).
        self.answers: dict[str, ForceSlot] = {}
        self.waiting: set[str] = set()  # agents the open tick still waits for
        self.late_from: set[str] = set()  # who sent late answers, since the last tick closed
        self.tick_deadline = 0.0  # monotonic time at which the open tick closes regardless
        self.result: str | None = None  # why the run ended (set by whoever ended it)
        self.done = False  # the loop is over: no callback may advance the plant
        self.forces_received = 0  # valid AgentForce messages handed to on_force
        self.released: set[str] = set()  # timed out: not waited for until answering in time
        self.late_reported: set[str] = set()

    # --- Zenoh callbacks ----------------------------------------------------------------
    def on_force(self, msg: AgentForce, now: float, sender: str | None = None) -> None:
        """An answer (from session ``sender``; None: any); the one that completes the open
        tick runs it."""
        with self.cond:
            self._answer(msg.agent_id, msg.seq, msg.f, msg.dwell, now, sender)

    def on_answers(self, rows: Sequence[ForceRow], now: float) -> None:
        """on_force of every answer of a burst (bus.session.Bus.subscribe_force_batches's
        rows: agent_id, seq, f_x, f_y, dwell, arrival, sender), all received at ``now``, in
        order, under one hold of the lock; the one that completes the open tick runs it, and
        those after it are answers to the next."""
        answer = self._answer
        with self.cond:
            for agent_id, seq, fx, fy, dwell, _arrival, sender in rows:
                answer(agent_id, seq, (fx, fy), dwell, now, sender)

    def _answer(
        self,
        agent_id: str,
        seq: int,
        f: tuple[float, float],
        dwell: float,
        now: float,
        sender: str | None,
    ) -> None:
        """One answer (the caller holds cond)."""
        self.forces_received += 1
        presence = self.presence
        if sender is not None and not presence.from_claimant(agent_id, sender, "AgentForce"):
            return  # a second session claiming a member's id: counted, never acts
        if agent_id not in presence.live:
            if agent_id in presence.left and agent_id not in presence.tokens:
                # Sent before its agent's token was withdrawn, but zenoh-python hands each
                # subscription's samples to a thread of its own, so the answer and the
                # leave are handled here in either order. Its tick closed without it
                # (dropped, bus/PROTOCOL.md section 7): not the agent's lateness.
                self.metrics.answers_after_leave += 1
            else:
                presence.admit(agent_id, "AgentForce")  # counted: no token, or undeclared
            return
        self.metrics.answer(seq, dwell, now)
        if seq == self.open_tick:
            if agent_id in self.answers:  # the first answer to a tick is the one that acts
                self.metrics.duplicate_answers += 1
                return
            hw = presence.hardware[agent_id]  # a member: declared
            if agent_id not in self.actuators.faulted:  # a motor that clips to its rating
                f, clamped = clamp_to_rating(f, hw.f_max)
                self.metrics.forces_clamped += clamped
            self.answers[agent_id] = ForceSlot(f, hw.r, seq, now)
            waiting = self.waiting
            if agent_id in waiting:
                waiting.discard(agent_id)
                if not waiting:
                    self.advance()
        else:  # tagged with a tick that is closed: never applied to another one
            self.metrics.late_answers += 1
            self.late_from.add(agent_id)

    def on_leave(self, agent_id: str) -> None:
        """An agent's token went: its answer is void and the open tick no longer waits for it."""
        self.answers.pop(agent_id, None)
        if agent_id in self.waiting:
            self.waiting.discard(agent_id)
            if not self.waiting and self.open_tick >= 0:
                self.advance()  # it was the last one awaited

    # --- the loop -----------------------------------------------------------------------
    def run(self) -> str | None:
        """Open tick 0, then let the answers drive the ticks; this thread only keeps time.

        It wakes at the open tick's deadline to close it without the missing answers, and on a
        long wait writes what is pending and flushes the record. Returns why the run ended, or
        None when it was stopped.
        """
        with self.cond:
            self.core.observe()
            self.open()
            self.run_free()
            flushed_tick = -1
            while self.result is None and not self.stop.is_set():
                if self.holding_until is not None:  # a joiner is due: wait for it, or give up
                    wait = self.holding_until - time.monotonic()
                    if wait > 0 and not self.cond.wait(min(wait, BARRIER_FLUSH_AFTER)):
                        self.record.flush()
                    self.open()
                    self.run_free()
                    continue
                tick, remaining = self.open_tick, self.tick_deadline - time.monotonic()
                if remaining <= 0:
                    self.close_tick()  # the deadline passed: close the tick as it is
                    continue
                if self.cond.wait(min(remaining, BARRIER_FLUSH_AFTER, self.timeout)):
                    continue
                if self.open_tick == tick and tick != flushed_tick and self.result is None:
                    # The same tick open for a while: put everything on disk before waiting on.
                    flushed_tick = tick
                    self.record.flush()
            self.done = True  # from now on no callback advances the plant
            self.record.write_pending()
        return self.result

    def open(self) -> None:
        """Open the current tick: whom to wait for, its deadline; publish its state.

        A tick at which an agent is due to join (``joins``) is held, nothing published, until
        that agent is a member or ``join_wait`` has passed (then a `join_missed` event): the
        loop in run() opens it.
        """
        if self.presence.pending:
            self._apply_presence()
        if self.joins and self._hold_for_joiners():
            return
        emit_due(self.events, self.faults, self.core.t, self.live, self.actuators)
        self.open_tick = self.core.seq
        self.answers = {}
        self.waiting = self.presence.live - self.released
        self.tick_deadline = time.monotonic() + self.timeout
        self.state.publish()

    def run_free(self) -> None:
        """With nobody to wait for, the ticks follow one another at once."""
        while (
            not self.waiting
            and self.holding_until is None
            and self.result is None
            and not self.stop.is_set()
        ):
            self.close_tick()

    def advance(self) -> None:
        """The open tick's last awaited answer is in (or its agent left): run the tick."""
        if self.done or self.result is not None or self.stop.is_set():
            return
        self.close_tick()
        self.run_free()

    def close_tick(self) -> None:
        """Close the open tick k, apply its answers, integrate to k+1 and open it (or end).

        Called on whichever thread closed the tick. Agents still awaited are released. Tick
        k+1's state is published before tick k is counted, recorded and shown, so that the
        agents compute while the plant keeps its books.
        """
        core = self.core
        k = self.open_tick
        answers, missing = self.answers, sorted(self.waiting)
        late, self.late_from = self.late_from, set()
        live = set(self.presence.live)
        self.open_tick = -1
        self.answers = {}
        self.waiting = set()
        with self.events.together():  # the tick's releases and rejoins: one verdict
            if self.presence.pending:
                self._apply_presence()
            self._release(k, missing)
            self._report_late(late)
            # Only answers tagged k act on tick k (answers holds nothing else), in id order,
            # and their resultant is summed as they are taken: model.resultant_floats, bit
            # for bit (the same products and sums in the same order). A faulty motor acts now,
            # at tick k's sim time, in id order (its fault may hold the force it last applied).
            hardware, slots, apply, t = self.presence.hardware, {}, self.actuators.apply, core.t
            faulted = self.actuators.faulted
            Fx = Fy = Mz = 0.0
            for agent_id, slot in sorted(answers.items()):
                if agent_id in faulted:
                    f, clamped = apply(agent_id, slot.f, hardware[agent_id].f_max, t)
                    self.metrics.forces_clamped += clamped
                    slot = ForceSlot(f, slot.r, k, slot.received_at)
                slots[agent_id] = slot
                (fx, fy), (rx, ry) = slot.f, slot.r
                Fx += fx
                Fy += fy
                Mz += rx * fy - ry * fx
            core.set_forces(slots)
            for agent_id in sorted(self.released.intersection(answers)):
                self.released.discard(agent_id)
                self.events.emit("barrier_rejoin", agent_id, f"answered tick {k} in time")
        tick = snapshot(core, live, time.monotonic())
        core.advance_tick(np.array((Fx, Fy, Mz)))
        core.observe()
        reason = core.finished()
        if not reason:
            self.open()  # tick k+1's state goes out first: the agents compute while ...
        # ... tick k is counted, recorded and shown.
        self.metrics.on_tick(tick)
        self.record.on_tick(tick)
        for observe in self.tick_observers:
            observe(tick)
        if reason:
            self.result = reason
            self.cond.notify_all()
            return
        self.record.write_due()

    def _hold_for_joiners(self) -> bool:
        """Whether the current tick must wait for an agent due to join by its sim time."""
        t, live = self.core.t, self.presence.live
        due = [a for t_join, a in self.joins if t_join <= t]
        if not due:
            return False
        missing = [a for a in due if a not in live]
        now = time.monotonic()
        if missing:
            if self.holding_until is None:
                self.holding_until = now + self.join_wait
                self.cond.notify_all()  # the loop in run() keeps the time of the hold
            if now < self.holding_until:
                return True
            for agent_id in missing:
                self.events.emit(
                    "join_missed",
                    agent_id,
                    f"due to join at tick {self.core.seq}; not a member after "
                    f"{self.join_wait:g} s, the run goes on without it",
                    tick=self.core.seq,
                )
        self.joins = [(t_join, a) for t_join, a in self.joins if t_join > t]
        self.holding_until = None
        return False

    def _apply_presence(self) -> None:
        for agent_id in self.presence.apply():
            self.released.discard(agent_id)

    def _release(self, k: int, missing: list[str]) -> None:
        """Stop waiting for agents that missed tick k's deadline, until they answer in time."""
        for agent_id in missing:
            self.metrics.barrier_timeouts += 1
            self.released.add(agent_id)
            self.late_reported.discard(agent_id)
            self.events.emit(
                "barrier_timeout",
                agent_id,
                f"no answer to tick {k} within {self.timeout:g} s; not waited for until it "
                "answers in time again",
                tick=k,
            )

    def _report_late(self, late: set[str]) -> None:
        for agent_id in sorted(late - self.late_reported):
            self.late_reported.add(agent_id)
            self.events.emit("late_answer", agent_id, "answer to a closed tick, dropped")
