"""One node's own faults (agent_fw/node_faults.py), without a bus: what its sensor hands the
firmware, what its link lets through, and the process faults due on it."""

from __future__ import annotations

import numpy as np
import pytest

from agent_fw.faults import FaultWindow, fault_stream_seed
from agent_fw.node_faults import NodeFaults
from bus.messages import AgentForce, PlantState

RATE = 100.0


def state(k: int) -> PlantState:
    """Tick k's state, its error e = (k, 2k, 3k) so that a reading tells its tick."""
    e = (float(k), 2.0 * k, 3.0 * k)
    return PlantState(k, k / RATE, e, (-float(k), 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def force(k: int) -> AgentForce:
    return AgentForce(agent_id="a0", seq=k, f=(1.0, 0.0), t_agent=k / RATE)


def node(*faults: FaultWindow, seed: int = 3, index: int = 0, own_freeze=False) -> NodeFaults:
    return NodeFaults(tuple(faults), seed, index, own_freeze)


def test_without_faults_the_node_is_empty_and_the_state_passes_untouched() -> None:
    n = node()
    assert n.empty
    assert n.sense(state(5)) == state(5)
    assert n.link_in(state(5), 0.0) == state(5) and n.link_out(force(5), 0.0) == force(5)


def test_a_delayed_sensor_hands_the_old_reading_under_this_ticks_seq_and_time() -> None:
    n = node(FaultWindow("sensor_delay", 0.5, ("a0",), delay=0.1))
    seen = [n.sense(state(k)) for k in range(80)]
    for k in range(50):  # before t = 0.5 s: the state as it is
        assert seen[k] == state(k)
    for k in range(50, 80):  # from 0.5 s: e and e_dot of the tick 10 periods older
        assert (seen[k].seq, seen[k].t) == (k, k / RATE)
        assert seen[k].e == state(k - 10).e and seen[k].e_dot == state(k - 10).e_dot
        assert seen[k].pose == state(k).pose


def test_a_delay_longer_than_the_run_so_far_hands_the_oldest_reading() -> None:
    n = node(FaultWindow("sensor_delay", 0.0, ("a0",), delay=1.0))
    assert [n.sense(state(k)).e for k in range(5)] == [state(0).e] * 5


def test_sensor_noise_has_its_sigma_is_seeded_and_ends_with_its_window() -> None:
    window = FaultWindow("sensor_noise", 0.0, ("a0",), sigma=0.01, duration=2.0)
    readings = [node(window).sense(state(0)) for _ in range(2)]
    assert readings[0] == readings[1]  # the same (seed, agent, kind) stream
    assert node(window, index=1).sense(state(0)).e != readings[0].e  # another agent's stream
    rng = np.random.default_rng(fault_stream_seed(3, 0, "sensor_noise"))
    assert readings[0].e == pytest.approx(0.01 * rng.standard_normal(3), abs=1e-15)
    n = node(window)
    e = np.array([n.sense(state(k)).e for k in range(200)]) - [state(k).e for k in range(200)]
    assert 0.008 < e.std() < 0.012  # 600 draws of std 0.01
    assert n.sense(state(250)) == state(250)  # t = 2.5 s: the window is over


def test_a_lossy_link_drops_about_its_share_in_both_directions_and_counts_them() -> None:
    n = node(FaultWindow("link_loss", 0.0, ("a0",), probability=0.3))
    passed_in = sum(n.link_in(state(k), k / RATE) is not None for k in range(2000))
    passed_out = sum(n.link_out(force(k), k / RATE) is not None for k in range(2000))
    assert 0.25 < 1 - passed_in / 2000 < 0.35 and 0.25 < 1 - passed_out / 2000 < 0.35
    assert (n.dropped_in, n.dropped_out) == (2000 - passed_in, 2000 - passed_out)


def test_a_cut_link_passes_nothing_for_its_duration_then_everything() -> None:
    n = node(FaultWindow("link_cut", 1.0, ("a0",), duration=0.5))
    got = [n.link_in(state(k), k / RATE) for k in range(200)]
    lost = [k for k, m in enumerate(got) if m is None]
    assert lost == list(range(100, 150))
    assert n.link_out(force(160), 1.6) == force(160)


def test_a_delaying_link_holds_each_message_and_releases_it_when_due() -> None:
    n = node(FaultWindow("link_delay", 0.0, ("a0",), delay=0.05, jitter=0.02))
    assert n.link_in(state(0), 10.0) is None
    assert n.link_out(force(0), 10.0) is None
    assert n.due_in(10.049) == [] and n.due_out(10.049) == []
    assert n.due_in(10.071) == [state(0)] and n.due_out(10.071) == [force(0)]
    assert n.due_in(11.0) == []  # released once


def test_process_faults_are_due_once_from_their_time_and_a_freeze_only_on_its_own() -> None:
    kill = FaultWindow("kill", 1.0, ("a0",))
    freeze = FaultWindow("freeze", 0.5, ("a0",), duration=1.0)
    outside = node(kill, freeze)  # a lone agent: its freeze is a SIGSTOP from outside
    assert outside.due_process(0.99) is None
    assert outside.due_process(1.0) is kill and outside.due_process(1.01) is None
    inside = node(freeze, own_freeze=True)  # a member of a group freezes its node itself
    assert inside.due_process(0.5) is freeze and inside.due_process(0.6) is None


def test_a_fault_added_while_running_acts_from_its_time() -> None:
    n = node()
    n.add(FaultWindow("link_cut", 2.0, ("a0",), duration=1.0))
    assert not n.empty
    assert n.link_in(state(150), 1.5) is not None and n.link_in(state(250), 2.5) is None
