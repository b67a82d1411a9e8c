"""What the real-time plant keeps per message is bounded, and its vector sum is the plain one.

Judged on synthetic streams of many ticks (no bus, no timing): the metrics' samples, the forces
waiting for their physics step, the Zenoh ring's capacity; and the force rows' resultant against
a plain sequential sum written out here.
"""

from __future__ import annotations

import json
import random

from bus.messages import AgentForce
from plant.core import PlantConfig, PlantCore
from plant.metrics import LATENCY_SAMPLES, RunMetrics
from plant.process import force_inbox_capacity
from plant.realtime import ArrivalQueue

RECEIVE_BUFFER = 64 * 1024  # [B] what one sample waiting in Zenoh's ring may keep alive


def force(agent_id: str, seq: int = 0, f=(0.0, 0.0)) -> AgentForce:
    return AgentForce(agent_id, seq, f, t_agent=0.0, dwell=0.001)


def test_the_latency_samples_kept_have_a_maximum_over_a_long_stream():
    m = RunMetrics(expected_agents=256)
    msg = force("a0")
    for k in range(LATENCY_SAMPLES // 256 + 50):  # more ticks of 256 answers than are kept
        m.state_sent(0, now=float(k))
        for _ in range(256):
            m.answer_received(msg, received=k + 0.003)
    assert len(m.latency) == LATENCY_SAMPLES
    assert len(m.control_delay) == LATENCY_SAMPLES


def test_the_force_ring_keeps_at_most_a_few_ticks_of_forces_per_agent():
    for n in (4, 64, 256, 512, 1024):
        assert force_inbox_capacity(n) <= max(4 * n, 256)
        assert force_inbox_capacity(n) >= n  # one tick of every agent's answer fits
    assert force_inbox_capacity(256) * RECEIVE_BUFFER <= 64 * 1024 * 1024


def arrival(t: float, agent_id: str, seq: int = 0) -> tuple[float, str, int, float, float]:
    """An admitted force as the real-time stepper queues it (plant.realtime.Arrival)."""
    return (t, agent_id, seq, 0.0, 0.0)


def test_the_arrival_queue_holds_only_what_has_not_acted_over_a_long_stream():
    q = ArrivalQueue()
    dt = 0.001
    for k in range(2000):  # ticks of 10 physics steps, 64 forces arriving spread over each
        t0 = k * 0.01
        q.add(arrival(t0 + i * 0.01 / 64, f"a{i}", k) for i in range(64))
        for j in range(10):
            q.take_until(t0 + j * dt)
        assert len(q) <= 64  # only what arrived after the tick's last step start waits
        assert q.kept <= 2 * 1024 + 64


def test_the_arrival_queue_gives_forces_in_arrival_order_even_when_added_out_of_order():
    q = ArrivalQueue()
    q.add([arrival(1.0, "a0"), arrival(3.0, "a1"), arrival(2.0, "a2"), arrival(0.5, "a3")])
    assert [a[0] for a in q.take_until(2.0)] == [0.5, 1.0, 2.0]
    q.add([arrival(2.5, "a4")])
    q.drop_agents({"a1"})
    assert [(a[0], a[1]) for a in q.take_until(10.0)] == [(2.5, "a4")]
    assert len(q) == 0 and q.kept == 0


def plain_sum(forces: dict[str, tuple[tuple[float, float], tuple[float, float]]]):
    Fx = Fy = Mz = 0.0
    for agent_id in sorted(forces):
        (fx, fy), (rx, ry) = forces[agent_id]
        Fx += fx
        Fy += fy
        Mz += rx * fy - ry * fx
    return (Fx, Fy, Mz)


def test_the_resultant_of_the_force_rows_is_the_plain_sum_in_agent_id_order_to_the_bit():
    rng = random.Random(7)
    core = PlantCore(PlantConfig())
    held: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {}
    ids = [f"a{i}" for i in range(300)]  # more than the rows start with: they grow
    for step in range(3000):
        agent_id = rng.choice(ids)
        if rng.random() < 0.05:
            core.drop(agent_id)
            held.pop(agent_id, None)
        else:
            f = (rng.uniform(-1, 1), rng.choice([rng.uniform(-1, 1), -0.0]))
            r = (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3))
            core.receive_force(agent_id, f, r, step, now=0.0)
            held[agent_id] = (f, r)
        if step % 97 == 0:
            assert tuple(core.resultant().tolist()) == plain_sum(held)
    assert tuple(core.resultant().tolist()) == plain_sum(held)


def test_expiry_on_the_rows_removes_exactly_the_forces_older_than_the_timeout():
    core = PlantCore(PlantConfig(stale_timeout=0.05))
    for i in range(40):
        core.receive_force(f"a{i}", (1.0, 0.0), (0.0, 0.2), 0, now=0.01 * i)
    gone = core.expire(now=0.3)  # older than 0.05 s: received before 0.25
    assert gone == sorted(f"a{i}" for i in range(40) if 0.3 - 0.01 * i > 0.05)
    assert sorted(core.forces) == sorted(f"a{i}" for i in range(40) if 0.3 - 0.01 * i <= 0.05)
    assert core.resultant().tolist()[0] == float(len(core.forces))


def test_the_plant_session_is_batched_and_stamps_forces_in_real_time(tmp_path) -> None:
    """Every link to the plant batched (a group's forces in one read); arrival stamps only
    where the real-time stepper reads them."""
    from bus.session import BusConfig
    from plant.process import PlantRunConfig, plant_bus_config

    bus = BusConfig(listen=("tcp/127.0.0.1:7447",))
    assert bus.low_latency and not bus.stamp_arrivals
    for clock in ("realtime", "lockstep"):
        cfg = plant_bus_config(PlantRunConfig("r", bus, tmp_path / "r.mcap", clock=clock))
        assert cfg.low_latency is False
        assert cfg.stamp_arrivals is (clock == "realtime")
        assert cfg.listen == bus.listen
        assert json.loads(cfg.to_zenoh().get_json("transport/unicast/lowlatency")) is False
