"""What the plant keeps of each tick, and the recorder adapter that writes it into the run record.

A driver (plant.lockstep, plant.realtime) takes a TickRecord of every tick it closes, before the
state moves on, and hands it to its observers: plant.metrics counts it, TickRecorder writes it.
TickRecorder queues the ticks and writes them when the driver says there is time: real time
writes each tick at once; lockstep writes them in batches while the agents compute the next
tick (a batch is about four times cheaper per tick than one at a time: the caches stay warm).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from plant.core import ForceSlot, PlantCore


@dataclass(frozen=True)
class TickRecord:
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


def snapshot(
    core: PlantCore, live: set[str], wall: float, judged_at: float | None = None
) -> TickRecord:
    """The current tick of core, taken before its state moves on."""
    e, e_dot = core.error()
    return TickRecord(
        core.seq, core.t, core.y, e, e_dot, core.error_norm(), dict(core.forces), live, wall,
        judged_at,
    )  # fmt: skip


class TickSink(Protocol):
    """Where the ticks go: plant.record.RunRecorder, or a fake in a test."""

    def state(self, msg: dict) -> None: ...
    def tick_forces(
        self,
        t: float,
        seq: int,
        forces: dict[str, ForceSlot],
        period: float,
        judged_at: float | None = None,
    ) -> None: ...
    def flush(self) -> None: ...


class TickRecorder:
    """Writes the ticks the plant ran into the record: one /state and one /forces per tick."""

    def __init__(self, sink: TickSink, tick_period: float, batch: int) -> None:
        if batch < 1:
            raise ValueError(f"batch must be at least 1, got {batch}")
        self.sink = sink
        self.tick_period = tick_period
        self.batch = batch
        self.pending: list[TickRecord] = []

    def on_tick(self, tick: TickRecord) -> None:
        """A tick closed: queue it."""
        self.pending.append(tick)

    def write_due(self) -> None:
        """Write the queued ticks once a whole batch is queued."""
        if len(self.pending) >= self.batch:
            self.write_pending()

    def write_pending(self) -> None:
        """Write every queued tick, in order."""
        for tick in self.pending:
            self._write(tick)
        self.pending.clear()

    def flush(self) -> None:
        """Write every queued tick and put the record on disk (before a long wait)."""
        self.write_pending()
        self.sink.flush()

    def _write(self, tick: TickRecord) -> None:
        seq, t, forces = tick.seq, tick.t, tick.forces
        y = tick.y.tolist()  # plain floats: json writes them without a numpy fallback
        self.sink.state(
            {
                "seq": seq,
                "t": t,
                "pose": y[:3],
                "velocity": y[3:],
                "e": tick.e.tolist(),
                "e_dot": tick.e_dot.tolist(),
                "error_norm": tick.error_norm,
                "agents_alive": len(tick.live),
            }
        )
        if forces:  # the /forces message is built by the sink (RunRecorder.tick_forces)
            self.sink.tick_forces(t, seq, forces, self.tick_period, tick.judged_at)
