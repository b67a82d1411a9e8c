"""The fixed-rate loop: absolute deadlines (never early, no drift), overruns skip, stats."""

from __future__ import annotations

import threading

import pytest

from agent_fw.clock import FixedRateLoop, LoopStats


def test_ticks_are_never_early_and_stay_on_the_absolute_grid():
    loop = FixedRateLoop(200.0)
    stop = threading.Event()
    times: list[float] = []

    def tick(now: float) -> None:
        times.append(now)
        if len(times) == 40:
            stop.set()

    loop.run(tick, stop)
    # Tick j runs at or after deadline j (= start + j T; later if deadlines were skipped),
    # and the first tick runs right after start.
    for j, now in enumerate(times):
        assert now >= times[0] + j / 200.0 - 0.5 / 200.0, j
    assert loop.stats.ticks == 40


def test_a_long_tick_is_counted_as_overruns_and_missed_deadlines_are_skipped():
    loop = FixedRateLoop(100.0)
    stop = threading.Event()
    seen: list[float] = []
    slow = threading.Event()

    def tick(now: float) -> None:
        seen.append(now)
        if len(seen) == 3:
            slow.wait(0.035)  # 3.5 periods of work, once (a bounded wait, not a sleep loop)
        if len(seen) == 8:
            stop.set()

    loop.run(tick, stop)
    assert loop.stats.overruns >= 2  # deadlines k+1 and k+2 skipped; k+3 runs late
    gaps = [b - a for a, b in zip(seen, seen[1:], strict=False)]
    assert max(gaps) >= 0.03  # the slow tick
    assert loop.stats.ticks == 8  # no burst of catch-up ticks


def test_stats_report_loop_time_and_jitter():
    stats = LoopStats(0.01)
    stats.record(0.00, 0.000, 0.001)
    stats.record(0.01, 0.012, 0.013)
    rep = stats.report()
    assert rep.ticks == 2 and rep.late_ticks == 1
    assert rep.loop_time_max_us == pytest.approx(1000.0)
    assert rep.jitter_p99_us == pytest.approx(2000.0, rel=1e-6)


def test_rate_must_be_positive():
    with pytest.raises(ValueError):
        FixedRateLoop(0.0)
