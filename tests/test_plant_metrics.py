"""The plant's run metrics alone: latency from publication to answer, fresh ticks, the summary."""

from __future__ import annotations

import numpy as np
import pytest

from bus.messages import AgentForce, AgentTelemetry
from plant.core import ForceSlot, PlantConfig, PlantCore
from plant.metrics import FRESH_TICKS, SENT_KEPT, RunMetrics
from plant.tick_record import TickRecord

R_HAT = (0.2, 0.0)


def answer(seq: int, dwell: float) -> AgentForce:
    return AgentForce("a0", seq, (0.0, 0.0), t_agent=0.0, dwell=dwell)


def tick(seq: int, forces: dict[str, int], live: set[str], wall: float = 0.0) -> TickRecord:
    """A tick on which each agent in forces acted with a force from the given state seq."""
    z = np.zeros(3)
    slots = {a: ForceSlot((0.0, 0.0), (0.2, 0.0), s, 0.0) for a, s in forces.items()}
    return TickRecord(seq, seq * 0.01, np.zeros(6), z, z, 0.0, slots, live, wall)


def summary(metrics: RunMetrics, core: PlantCore, reason: str = "duration") -> dict:
    return metrics.summary(
        run="unit", clock="lockstep", end_reason=reason, core=core, sim_wall=2.0,
        wall_start=100.0, agents_seen=["a0"], agents_dropped=[], rejections={},
    )  # fmt: skip


def test_latency_is_publication_to_answer_less_the_agents_dwell():
    m = RunMetrics(expected_agents=1)
    m.state_sent(5, now=10.0)
    m.answer_received(answer(5, dwell=0.002), received=10.010)
    m.answer_received(answer(5, dwell=0.0), received=10.020)  # no dwell reported: not counted
    m.answer_received(answer(6, dwell=0.002), received=10.030)  # a state never sent
    assert list(m.control_delay) == [pytest.approx(0.010)]
    assert list(m.latency) == [pytest.approx(0.008)]


def test_the_publication_times_kept_are_bounded():
    m = RunMetrics(expected_agents=1)
    for seq in range(3 * SENT_KEPT):
        m.state_sent(seq, now=float(seq))
    assert len(m.sent_at) <= SENT_KEPT


def test_fresh_ticks_are_counted_from_the_first_tick_with_every_expected_force():
    m = RunMetrics(expected_agents=2)
    live = {"a0", "a1"}
    m.on_tick(tick(0, {"a0": 0}, live, wall=100.5))  # one of two: the clock has not started
    assert m.all_in_wall is None and m.counted_ticks == 0
    m.on_tick(tick(1, {"a0": 1, "a1": 1}, live, wall=100.75))  # fresh
    m.on_tick(tick(2, {"a0": 2 - FRESH_TICKS, "a1": 2}, live))  # still fresh
    m.on_tick(tick(3, {"a0": 3 - FRESH_TICKS - 1, "a1": 3}, live))  # a0's is too old
    m.on_tick(tick(4, {"a1": 4}, live))  # a0's is missing
    assert (m.fresh_ticks, m.counted_ticks) == (2, 4)
    s = summary(m, PlantCore(PlantConfig()))
    assert s["fresh_tick_share"] == pytest.approx(0.5)
    assert s["cold_start_plant_s"] == pytest.approx(0.75)


def test_the_summary_reports_the_percentiles_counters_and_telemetry():
    m = RunMetrics(expected_agents=1)
    m.latency.extend([0.001, 0.002, 0.003])
    m.late_answers, m.barrier_timeouts, m.stalls = 3, 2, 1
    for agent_id, overruns in (("a0", 1), ("a1", 4)):
        m.on_telemetry(AgentTelemetry(agent_id, "run", 100, overruns, 0, 0, 1.0, 1.0, 1.0, R_HAT))
    core = PlantCore(PlantConfig())
    s = summary(m, core)
    assert s["latency_p50_ms"] == pytest.approx(2.0)
    assert s["latency_p99_ms"] == pytest.approx(2.98)  # linear between the two largest
    assert s["control_delay_p50_ms"] is None  # no samples
    assert (s["late_answers"], s["barrier_timeouts"], s["plant_stalls"]) == (3, 2, 1)
    assert (s["agent_overruns"], s["agent_ticks"]) == (5, 200)
    assert s["converged"] is False  # never inside the band
    core.settle.update(0.0, 0.0)
    assert summary(m, core)["converged"] is True  # ran its duration and ended inside the band
    assert summary(m, core, reason="stopped")["converged"] is False
