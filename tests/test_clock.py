"""The fixed-rate loop: absolute deadlines (never early, no drift), overruns skip, stats."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agent_fw.clock import STATS_WINDOW, FixedRateLoop, LoopStats, percentile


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


@settings(max_examples=200, deadline=None)
@given(
    arrays(float, st.integers(1, 300), elements=st.floats(-1e6, 1e6)),
    st.floats(0.0, 100.0),
)
def test_percentile_is_numpys_linear_percentile(values, q):
    assert percentile(values, q) == pytest.approx(
        float(np.percentile(values, q)), rel=1e-12, abs=1e-9
    )


def test_stats_keep_the_last_window_of_ticks():
    stats = LoopStats(0.01)
    for k in range(STATS_WINDOW + 10):  # busy time k us at tick k
        stats.record(k * 0.01, k * 0.01, k * 0.01 + k * 1e-6)
    assert stats.loop_times.count == STATS_WINDOW
    assert stats.loop_times.percentile(0) == pytest.approx(10e-6)  # the first 10 fell out
    assert stats.report().loop_time_p50_us == pytest.approx((10 + STATS_WINDOW + 9) / 2, rel=1e-9)
    assert LoopStats(0.01).report().jitter_p99_us == 0.0  # nothing recorded yet
