"""What the plant sends out: its state every tick, and its events (to the record and the bus).

Both take their publishers as plain objects with a ``put(msg)`` (a bus.session.Publisher, or a
fake in a test or a benchmark), so the drivers that use them run without a bus.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

from bus.messages import Message, PlantEvent, PlantState
from plant.core import PlantCore
from plant.metrics import RunMetrics

logger = logging.getLogger(__name__)

PROGRESS_PERIOD = 0.05  # [s] wall: the state goes to plant/progress at most this often


class Outlet(Protocol):
    def put(self, msg: Message) -> None: ...


class EventSink(Protocol):
    def event(self, msg: dict) -> None: ...


class EventLog:
    """The plant's events (join, leave, stale, barrier_timeout, ...): recorded, then published.

    The record keeps an event's ``data`` as it is given; on the wire (PlantEvent's ``data``
    holds flat scalars) a value that is not one, such as a verdict's list of acting agents or
    its eigenvalues, goes as its JSON text (``wire_data``). A publication that fails is logged
    and dropped: the record is the authority. Each of
    ``listeners`` (e.g. plant.verdict.VerdictObserver.on_event) is then shown the event, on the
    emitting thread; it must return at once, and one that fails is logged, never raised.
    """

    def __init__(self, core: PlantCore, sink: EventSink, outlet: Outlet) -> None:
        self.core = core
        self.sink = sink
        self.outlet = outlet
        self.listeners: list[Callable[[dict], None]] = []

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


def wire_data(data: dict[str, Any]) -> dict[str, Any]:
    """An event's data as PlantEvent carries it: scalars as they are, anything else (a list,
    a map) as its JSON text."""
    return {
        k: v if v is None or isinstance(v, bool | int | float | str) else json.dumps(v)
        for k, v in data.items()
    }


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
