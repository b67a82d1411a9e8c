"""Clocks that drive firmware: a fixed-rate real-time loop with absolute deadlines, and its stats.

The loop never drifts: deadline k is start + k * period, whatever happened before. A wake-up later
than a whole period skips the missed deadlines (counted as overruns) rather than running a burst
of stale ticks. Like PX4's perf counters, it always knows its loop time, its interval jitter and
its overruns.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

STATS_WINDOW = 6000  # ticks kept for percentiles (a minute at 100 Hz)
MAX_SLEEP = 0.1  # [s] longest single sleep: how long a slow loop may take to see `stop`


@dataclass(frozen=True)
class LoopReport:
    ticks: int
    overruns: int  # deadlines missed by a whole period or more (ticks skipped)
    late_ticks: int  # ticks that woke more than 10% of a period after their deadline
    loop_time_p50_us: float  # time spent inside the tick body
    loop_time_max_us: float
    jitter_p99_us: float  # |interval - period|

    def as_dict(self) -> dict[str, float | int]:
        return dict(self.__dict__)


def percentile(values: np.ndarray, q: float) -> float:
    """``np.percentile(values, q)`` (its default: linear interpolation) by one partial sort.

    np.percentile goes through layers of Python that cost ~125 us for a minute of 100 Hz ticks,
    one np.partition ~12 us; the agent's loop reports its stats once a second, inside its loop.
    tests/test_clock.py checks it against np.percentile.
    """
    n = values.size
    pos = (n - 1) * (q / 100.0)
    lo = math.floor(pos)
    hi = min(lo + 1, n - 1)
    part = np.partition(values, (lo, hi))
    a, b, t = float(part[lo]), float(part[hi]), pos - lo
    return b - (b - a) * (1.0 - t) if t >= 0.5 else a + (b - a) * t  # as numpy interpolates


class _Window:
    """The last STATS_WINDOW values in a preallocated array (no copy to take percentiles)."""

    def __init__(self) -> None:
        self._values = np.zeros(STATS_WINDOW)
        self._next = 0
        self.count = 0

    def append(self, value: float) -> None:
        self._values[self._next] = value
        self._next = (self._next + 1) % STATS_WINDOW
        if self.count < STATS_WINDOW:
            self.count += 1

    def percentile(self, q: float) -> float:
        """Of the values held, in any order (0.0 while empty)."""
        return percentile(self._values[: self.count], q) if self.count else 0.0


class LoopStats:
    """Counters of a fixed-rate loop; cheap to update every tick."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.ticks = 0
        self.overruns = 0
        self.late_ticks = 0
        self.loop_times = _Window()
        self.jitters = _Window()
        self._last_start: float | None = None
        self.loop_time_max = 0.0

    def record(self, deadline: float, started: float, finished: float) -> None:
        self.ticks += 1
        period = self.period
        if started - deadline > 0.1 * period:
            self.late_ticks += 1
        last = self._last_start
        if last is not None:
            self.jitters.append(abs(started - last - period))
        self._last_start = started
        busy = finished - started
        self.loop_times.append(busy)
        if busy > self.loop_time_max:
            self.loop_time_max = busy

    def report(self) -> LoopReport:
        return LoopReport(
            ticks=self.ticks,
            overruns=self.overruns,
            late_ticks=self.late_ticks,
            loop_time_p50_us=self.loop_times.percentile(50) * 1e6,
            loop_time_max_us=float(self.loop_time_max * 1e6),
            jitter_p99_us=self.jitters.percentile(99) * 1e6,
        )


class FixedRateLoop:
    """Calls tick(now) at `rate` Hz on a monotonic clock until `stop` is set."""

    def __init__(
        self,
        rate: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate must be a positive number of Hz, got {rate!r}")
        self.period = 1.0 / rate
        self.clock = clock
        self.sleep = sleep
        self.stats = LoopStats(self.period)

    def run(self, tick: Callable[[float], None], stop: threading.Event) -> None:
        """Run until `stop` is set; it is checked before every tick and every MAX_SLEEP.

        The wait is a plain sleep to the deadline (one clock_nanosleep), not stop.wait(): an
        Event wait with a timeout is a lock-and-condition dance that costs measurably more CPU
        per tick, and the loop sees `stop` within one period (or MAX_SLEEP) anyway.
        """
        clock, sleep, period, stats = self.clock, self.sleep, self.period, self.stats
        is_set = stop.is_set
        start = clock()
        k = 0
        while not is_set():
            deadline = start + k * period
            now = clock()
            if now < deadline:
                sleep(min(deadline - now, MAX_SLEEP))
                now = clock()
                if now < deadline:
                    continue  # a long period: woke early to look at stop
                if is_set():
                    break
            missed = int((now - deadline) / period)
            if missed >= 1:  # woke a whole period late or more: skip, never burst
                stats.overruns += missed
                k += missed
                deadline = start + k * period
            tick(now)
            stats.record(deadline, now, clock())
            k += 1
