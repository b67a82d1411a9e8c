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
from collections import deque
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


class LoopStats:
    """Counters of a fixed-rate loop; cheap to update every tick."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.ticks = 0
        self.overruns = 0
        self.late_ticks = 0
        self.loop_times: deque[float] = deque(maxlen=STATS_WINDOW)
        self.jitters: deque[float] = deque(maxlen=STATS_WINDOW)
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
        lt = np.fromiter(self.loop_times, float) if self.loop_times else np.zeros(1)
        jt = np.fromiter(self.jitters, float) if self.jitters else np.zeros(1)
        return LoopReport(
            ticks=self.ticks,
            overruns=self.overruns,
            late_ticks=self.late_ticks,
            loop_time_p50_us=float(np.percentile(lt, 50) * 1e6),
            loop_time_max_us=float(self.loop_time_max * 1e6),
            jitter_p99_us=float(np.percentile(jt, 99) * 1e6),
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
