"""What the plant sends out: its state every tick, its events (to the record and the bus), and
a live view's frames.

They take their publishers as plain objects with a ``put(msg)`` (a bus.session.Publisher, or a
fake in a test or a benchmark), so the drivers that use them run without a bus.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol

from bus.messages import (
    MAX_PAYLOAD_BYTES,
    VIEW_BASE_BYTES,
    Message,
    PlantEvent,
    PlantState,
    PlantView,
    ViewForce,
    view_force_bytes,
)
from plant.core import PlantCore
from plant.metrics import RunMetrics
from plant.tick_record import TickRecord

logger = logging.getLogger(__name__)

PROGRESS_PERIOD = 0.05  # [s] wall: the state goes to plant/progress at most this often
VIEW_PERIOD = 1.0 / 30  # [s] wall: a tick goes to plant/view at most this often
VIEW_IDLE_WAIT = 0.5  # [s] the view's publisher thread looks at its stop flag this often


class Outlet(Protocol):
    def put(self, msg: Message) -> None: ...


class EventSink(Protocol):
    def event(self, msg: dict) -> None: ...


class Holder(Protocol):
    """A listener that can merge the events of one stretch (VerdictObserver)."""

    def hold(self) -> None: ...
    def release(self) -> None: ...


class EventLog:
    """The plant's events (join, leave, stale, barrier_timeout, ...): recorded, then published.

    The record keeps an event's ``data`` as it is given; on the wire (PlantEvent's ``data``
    holds flat scalars) a value that is not one, such as a verdict's list of acting agents or
    its eigenvalues, goes as its JSON text (``wire_data``). A publication that fails is logged
    and dropped: the record is the authority. Each of
    ``listeners`` (e.g. plant.verdict.VerdictObserver.on_event) is then shown the event, on the
    emitting thread; it must return at once, and one that fails is logged, never raised.
    Inside ``together()`` (a driver's tick) each of ``holders`` holds what it concludes from
    the events until the block ends.
    """

    def __init__(self, core: PlantCore, sink: EventSink, outlet: Outlet) -> None:
        self.core = core
        self.sink = sink
        self.outlet = outlet
        self.listeners: list[Callable[[dict], None]] = []
        self.holders: list[Holder] = []

    @contextmanager
    def together(self) -> Iterator[None]:
        """The events emitted inside are one stretch for the holders (one tick's changes)."""
        for h in self.holders:
            h.hold()
        try:
            yield
        finally:
            for h in self.holders:
                try:
                    h.release()
                except Exception:
                    logger.warning("an event holder failed on its release", exc_info=True)

    def emit(self, kind: str, agent_id: str = "", detail: str = "", **data: Any) -> None:
        t = self.core.t
        ev = {"t": t, "kind": kind, "agent_id": agent_id, "detail": detail, "data": data}
        self.sink.event(ev)
        try:
            self.outlet.put(PlantEvent(kind, t, agent_id, detail, wire_data(data)))
        except Exception:
            logger.warning("could not publish %s event", kind, exc_info=True)
        for listener in self.listeners:
            try:
                listener(ev)
            except Exception:
                logger.warning("an event listener failed on %s", kind, exc_info=True)


WIRE_LIST_MAX = 64  # a longer list (a verdict's acting agents in a large swarm) goes as its length


def wire_data(data: dict[str, Any]) -> dict[str, Any]:
    """An event's data as PlantEvent carries it: scalars as they are, anything else (a list,
    a map) as its JSON text, and a list of more than WIRE_LIST_MAX items as its length, so that
    the event stays within a message's bound (the record keeps it whole)."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        if v is None or isinstance(v, bool | int | float | str):
            out[k] = v
        elif isinstance(v, list | tuple) and len(v) > WIRE_LIST_MAX:
            out[k] = len(v)
        else:
            out[k] = json.dumps(v)
    return out


EVENT_QUEUE = 4096  # events waiting for QueuedOutlet's thread, at most


class QueuedOutlet:
    """An outlet whose puts go out in order on a thread of its own, off the plant's tick.

    For the events: each put costs Zenoh a send to every session of the swarm, and a stall's
    hundreds of stale agents and their recoveries held the tick up long enough for the next
    stall. The record has every event at once (EventLog writes it first); the wire gets them
    a moment later, in the same order. Bounded: beyond ``capacity`` waiting messages a put is
    dropped and counted (``dropped``). ``close()`` sends what waits, at most ``timeout`` s,
    and ends the thread; a put after it goes out at once, on the caller's thread.
    """

    def __init__(self, outlet: Outlet, capacity: int = EVENT_QUEUE) -> None:
        self.outlet = outlet
        self.capacity = capacity
        self._cond = threading.Condition()
        self._queue: deque[Message] = deque()
        self._closed = False
        self.dropped = 0
        self.failed = 0
        self._thread = threading.Thread(target=self._run, name="plant-events", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def put(self, msg: Message) -> None:
        with self._cond:
            if not self._closed:
                if len(self._queue) >= self.capacity:
                    self.dropped += 1
                    return
                self._queue.append(msg)
                self._cond.notify()
                return
        self.outlet.put(msg)  # closed: at once

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closed:
                    self._cond.wait()
                if not self._queue:
                    return
                batch = list(self._queue)
                self._queue.clear()
            for msg in batch:
                try:
                    self.outlet.put(msg)
                except Exception:
                    self.failed += 1
                    if self.failed == 1:
                        logger.warning("could not publish an event", exc_info=True)

    def close(self, timeout: float = 2.0) -> bool:
        """Send what waits and end the thread; False if that took longer than ``timeout``."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if not self._thread.is_alive() and self._thread.ident is None:
            for msg in self._queue:  # never started: send here
                self.outlet.put(msg)
            self._queue.clear()
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()


class StatePublisher:
    """Publishes the current state on plant/state (every tick) and plant/progress (throttled).

    Notes each publication's time in the metrics, for the latency of the answers to it.
    """

    def __init__(
        self,
        core: PlantCore,
        metrics: RunMetrics,
        state: Outlet,
        progress: Outlet,
        lockstep: bool,
    ) -> None:
        self.core = core
        self.metrics = metrics
        self.state = state
        self.progress = progress
        self.lockstep = lockstep
        self.next_progress = 0.0  # monotonic time of the next state on plant/progress

    def publish(self) -> None:
        core = self.core
        e, e_dot = core.error()
        y = core.y.tolist()
        now = time.monotonic()
        self.metrics.state_sent(core.seq, now)
        state = PlantState(
            seq=core.seq,
            t=core.t,
            e=tuple(e.tolist()),
            e_dot=tuple(e_dot.tolist()),
            pose=tuple(y[:3]),
            velocity=tuple(y[3:]),
            lockstep=self.lockstep,
        )
        self.state.put(state)
        if now >= self.next_progress:
            self.progress.put(state)
            self.next_progress = now + PROGRESS_PERIOD


def view_message(tick: TickRecord) -> PlantView:
    """The PlantView of one tick: its pose, error and the forces that acted on it, as many as
    fit in one payload (in agent-id order; the rest counted in ``omitted``)."""
    y, e = tick.y, tick.e
    forces: dict[str, ViewForce] = {}
    room = MAX_PAYLOAD_BYTES - VIEW_BASE_BYTES
    omitted = 0
    for agent_id in sorted(tick.forces):
        room -= view_force_bytes(agent_id)
        if room < 0:
            omitted += 1
            continue
        slot = tick.forces[agent_id]
        forces[agent_id] = ViewForce(slot.f, slot.r, slot.seq)
    return PlantView(
        seq=tick.seq,
        t=tick.t,
        pose=(float(y[0]), float(y[1]), float(y[2])),
        e=(float(e[0]), float(e[1]), float(e[2])),
        forces=forces,
        omitted=omitted,
    )


class ViewPublisher:
    """A live view's frames, off the plant's tick: at most one tick per ``period`` of wall
    time goes out on plant/view as a PlantView.

    ``on_tick`` (a tick observer, on the driver's thread) only compares the clock and, when a
    frame is due, puts the tick (a TickRecord the driver built anyway) into a one-place slot
    and wakes this publisher's own thread, which builds and publishes the message. A tick
    offered while the previous one is still in the slot replaces it (``replaced``): the newest
    tick only, nothing queued, nothing waited for. A thread that cannot publish (an outlet
    that blocks or fails) holds up only itself. With ``skip_unmatched``, the thread builds
    nothing while the outlet has no subscriber (a bus.session.Publisher's ``matched``).
    ``start()`` starts the thread; ``close()`` ends it and then publishes the run's last tick
    if it has not gone out, so a view ends on the final state.
    """

    def __init__(
        self,
        outlet: Outlet,
        period: float = VIEW_PERIOD,
        clock: Callable[[], float] = time.monotonic,
        skip_unmatched: bool = False,
    ) -> None:
        if not period > 0:
            raise ValueError(f"the view's period must be > 0 s, got {period!r}")
        self.outlet = outlet
        self.period = period
        self.clock = clock
        self.skip_unmatched = skip_unmatched
        self.next_due = 0.0  # clock time from which the next tick is taken
        self._lock = threading.Lock()
        self._pending: TickRecord | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last: TickRecord | None = None  # the newest tick shown, taken or not
        self.sent: TickRecord | None = None  # the newest tick published
        self.offered = 0  # ticks put into the slot
        self.replaced = 0  # of those, taken out of the slot unpublished by a newer one
        self.published = 0
        self.unmatched = 0  # taken from the slot while nobody subscribed: not built
        self.failed = 0

    def on_tick(self, tick: TickRecord) -> None:
        """A tick closed (the driver's thread): keep it if a frame is due. Never blocks."""
        self.last = tick  # for close(): the run's last tick is drawn too
        now = self.clock()
        if now < self.next_due:
            return
        self.next_due = now + self.period
        with self._lock:  # held for two assignments by either thread
            if self._pending is not None:
                self.replaced += 1
            self._pending = tick
            self.offered += 1
        self._wake.set()

    def take(self) -> TickRecord | None:
        """The tick in the slot, emptying it (None if it is empty)."""
        with self._lock:
            tick, self._pending = self._pending, None
        return tick

    def publish_pending(self) -> bool:
        """Build and publish the tick in the slot, if any; whether one went out."""
        tick = self.take()
        if tick is None:
            return False
        try:
            if self.skip_unmatched and not getattr(self.outlet, "matched", True):
                self.unmatched += 1
                return False
            self.outlet.put(view_message(tick))
            self.sent = tick
        except Exception:
            self.failed += 1
            if self.failed == 1:
                logger.warning("could not publish a view frame", exc_info=True)
            return False
        self.published += 1
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._wake.wait(VIEW_IDLE_WAIT):
                self._wake.clear()
                self.publish_pending()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="plant-view", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 2.0) -> None:
        """End the thread, then publish the last tick shown if it has not gone out (the run
        is over: this no longer holds up a tick)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                return  # its put is stuck: leave the outlet to it
            self._thread = None
        if self.last is not None and self.last is not self.sent:
            with self._lock:
                self._pending = self.last
            self.publish_pending()
