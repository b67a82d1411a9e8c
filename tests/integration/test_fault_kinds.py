"""Each fault kind of agent_fw/faults.py, injected by a real run, judged by its outcome.

One short run per kind, through deploy.launcher with the fault in the RunSpec, as a scenario file
would give it. Where the kind is deterministic the run is lockstep and the outcome is exact: the
force on the wire (the test's own bus client hears the agent's AgentForce) against the force the
plant recorded as acting, or the record against the same run without the fault. The real-time
kinds (a frozen agent or plant, a lossy, slow or cut link) are judged by the plant's events and
the ages of the forces it recorded, with bounds that hold on a loaded machine. Last, one lockstep
run with a timeline of seven faults and a join repeats to the bit and equals plant/reference.py.

Covered elsewhere: kill and join over the CLI (test_run_faults.py), a SIGSTOP by hand
(test_runtime.py, test_lockstep.py), kill in a shared process (test_agent_group.py), babbler
and duplicate_id (test_hostile.py).
"""

from __future__ import annotations

import threading
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from agent_fw.faults import FaultWindow
from bus.keys import RunKeys
from bus.messages import AgentForce
from bus.session import Bus, BusConfig
from deploy.launcher import Launcher
from deploy.run_spec import AgentSpec, Join, RunSpec, rim_agents
from plant.record import RunRecord, read_record
from plant.reference import simulate_record
from tests.integration.conftest import started_launcher, unique_run
from tests.integration.test_agent_group import status_lines
from tests.integration.test_lockstep import FIG3, state_matrix

pytestmark = pytest.mark.timeout(120)

RATE = 100.0
TICK = 1.0 / RATE
NOISE, SEED, F_MAX = 0.01, 3, 3.0  # the Fig. 3 start saturates at 3 N for ~0.3 s
SQUARE = (0.0, 90.0, 180.0, 270.0)  # any three of them still hold the object (eq. 10)
WAIT = 90.0  # [s] wall: bound on any single run
STALE = 5 * TICK  # [s] the plant's staleness timeout (its default)
MONITOR_LAG = 0.1  # [s] allowed between the fault's tick and the launcher's signal landing


# --- running ------------------------------------------------------------------------------


class WireForces:
    """The test's own bus client: every AgentForce one agent publishes, by the tick it answers."""

    def __init__(self, launcher: Launcher, agent_id: str) -> None:
        self.lock = threading.Lock()
        self.by_seq: dict[int, tuple[float, float]] = {}
        self.bus = Bus(BusConfig(mode="client", connect=(launcher.endpoint,)))
        self.bus.subscribe(RunKeys(launcher.spec.run).force(agent_id), AgentForce, self._on)

    def _on(self, _key: str, msg: AgentForce) -> None:
        with self.lock:
            self.by_seq[msg.seq] = (float(msg.f[0]), float(msg.f[1]))

    def close(self) -> None:
        self.bus.close(timeout=2.0)


def run(spec: RunSpec) -> tuple[dict[str, Any], RunRecord]:
    with started_launcher(spec) as launcher:
        summary = launcher.wait(timeout=WAIT)
    record = read_record(summary["record"])
    assert record.complete and record.summary is not None
    return summary, record


def run_hearing(spec: RunSpec, agent_id: str) -> tuple[dict[str, Any], RunRecord, dict]:
    """run(), with agent_id's forces on the wire heard from before the first tick."""
    wires: list[WireForces] = []
    try:

        def listen(ln: Launcher) -> None:
            wires.append(WireForces(ln, agent_id))

        with started_launcher(spec, on_plant_up=listen) as ln:
            summary = ln.wait(timeout=WAIT)
    finally:
        for w in wires:
            w.close()
    (wire,) = wires
    record = read_record(summary["record"])
    assert record.complete
    return summary, record, dict(wire.by_seq)


def lockstep(make_spec, prefix: str, *faults: FaultWindow, angles=FIG3, **kw) -> RunSpec:
    kw = {"noise": NOISE, "seed": SEED, "f_max": F_MAX, "duration": 5.0} | kw
    return make_spec(angles, prefix=prefix, clock="lockstep", faults=faults, **kw)


def realtime(make_spec, prefix: str, *faults: FaultWindow, angles=SQUARE, **kw) -> RunSpec:
    kw = {"duration": 6.0} | kw
    return make_spec(angles, prefix=prefix, faults=faults, **kw)


def applied_by_seq(record: RunRecord, agent_id: str) -> dict[int, tuple[float, float]]:
    """Lockstep: the force of agent_id that acted on each tick, by the tick it answered."""
    out = {}
    for f in record.forces:
        if f["agent_id"] == agent_id:
            assert f["seq"] == f["state_seq"], f  # lockstep: an answer acts on its own tick
            out[f["seq"]] = (f["f"][0], f["f"][1])
    return out


def forces_of(record: RunRecord, agent_id: str) -> list[dict]:
    return [f for f in record.forces if f["agent_id"] == agent_id]


def events(record: RunRecord, kind: str, agent_id: str) -> list[dict]:
    return [e for e in record.events if e["kind"] == kind and e["agent_id"] == agent_id]


def first_tick_at(t: float) -> int:
    """The first tick whose sim time is at or past t (the tick a fault acts from)."""
    return int(np.ceil(t * RATE - 1e-9))


def agent_statuses(spec: RunSpec) -> dict[str, dict]:
    """Each agent's counters, the JSON line its process printed at exit."""
    out = {}
    for log in spec.run_dir.glob("agent*-*.log"):
        if log.name == "agent-host.log":
            continue
        for s in status_lines(log.read_text()):
            out[s["agent_id"]] = s
    return out


def assert_nothing_failed(summary: dict) -> None:
    assert summary["agents_failed"] == {}, summary["agents_failed"]


# --- process faults -----------------------------------------------------------------------


def test_a_frozen_agent_goes_stale_within_the_timeout_and_its_old_answer_never_acts(
    make_spec,
):
    """freeze (SIGSTOP for 0.5 s, shorter than the 1 s liveliness lease): only the plant's
    staleness expiry takes a2's force off the object. When a2 wakes, whatever it computed
    before the stop is older than the staleness timeout and is refused; its forces act again
    from fresh states (a `recovered` event)."""
    at, lasting = 1.0, 0.5
    stale_timeout = STALE
    fault = FaultWindow("freeze", at, ("a2",), duration=lasting)
    summary, record = run(realtime(make_spec, "k-freeze", fault, stale_timeout=stale_timeout))
    [fault] = summary["faults"]
    applied = fault["applied_t"]
    assert applied is not None and at <= applied <= at + MONITOR_LAG, fault
    [stale] = [e for e in events(record, "stale", "a2") if e["t"] >= applied]
    # The plant saw it within its timeout of the signal, and its last force before the gap
    # acted no longer than the timeout after that force arrived.
    assert stale["t"] - applied <= stale_timeout + TICK + MONITOR_LAG + 1e-9, stale
    assert fault["noticed_t"] == stale["t"], fault
    mine = forces_of(record, "a2")
    assert max(f["held"] for f in mine) <= stale_timeout + 1e-9
    last_before = max(f["t"] for f in mine if f["t"] < stale["t"])
    assert stale["t"] - last_before <= stale_timeout + TICK + 1e-9
    # Awake again: a `recovered`, no leave, and no force from it older than the timeout acts.
    recovered = [e for e in events(record, "recovered", "a2") if e["t"] > stale["t"]]
    assert recovered, record.events
    assert recovered[0]["t"] >= stale["t"] + lasting - stale_timeout - 2 * TICK
    assert not events(record, "leave", "a2"), "a2 was dropped by its token, not its staleness"
    after = [f for f in mine if f["t"] >= recovered[0]["t"]]
    # Admitted only if computed from one of the last stale_timeout's states, then held at most
    # stale_timeout: no force acts from an older state than that (a tick of slack each way).
    assert after and all(f["age"] - f["held"] <= stale_timeout + 2 * TICK for f in mine)
    assert min(f["state_seq"] for f in after) * TICK >= stale["t"], "a pre-stop answer acted"
    assert summary["converged"], summary
    assert_nothing_failed(summary)


def test_a_member_of_a_shared_process_leaves_cleanly_and_its_group_mate_runs_on(
    make_spec,
):
    """leave in a process of two agents (the kill of one is test_agent_group's): a1's node
    withdraws its token on its tick and says so, a0 in the same process answers every tick to
    the end, and no answer of a1 comes after its leave."""
    at = 0.5
    spec = lockstep(
        make_spec, "k-leave", FaultWindow("leave", at, ("a1",)), angles=(0.0, 72, 144, 216, 288),
        agents_per_process=2, end_on_settle=False, duration=1.5,
    )  # fmt: skip
    with started_launcher(spec) as launcher:
        summary = launcher.wait(timeout=WAIT)
        assert launcher.agents["a0"] is launcher.agents["a1"]
    record = read_record(summary["record"])
    [leave] = events(record, "leave", "a1")
    assert first_tick_at(at) * TICK - 1e-9 <= leave["t"] <= at + TICK + 1e-9, leave
    assert summary["answers_after_leave"] == 0 and summary["barrier_timeouts"] == 0, summary
    ticks = [s["seq"] for s in record.states]
    assert sorted(applied_by_seq(record, "a0")) == ticks[: len(applied_by_seq(record, "a0"))]
    assert max(applied_by_seq(record, "a0")) >= ticks[-2]  # a0 answered to the end
    assert max(applied_by_seq(record, "a1")) < first_tick_at(at)
    statuses = agent_statuses(spec)
    assert "leave" in statuses["a1"]["stop_reason"], statuses["a1"]
    assert statuses["a0"]["stop_reason"].startswith("plant ended the run"), statuses["a0"]
    assert_nothing_failed(summary)


# --- actuator faults (lockstep: the wire against the record) --------------------------------


def test_a_dead_motor_applies_nothing_while_its_agent_still_pushes_and_nothing_shows_it(
    make_spec,
):
    at = 0.5
    spec = lockstep(make_spec, "k-dead", FaultWindow("motor_dead", at, ("a0",)), angles=SQUARE)
    summary, record, wire = run_hearing(spec, "a0")
    k0 = first_tick_at(at)
    applied = applied_by_seq(record, "a0")
    during = [k for k in applied if k >= k0]
    assert during, "a0 answered no tick of the fault"
    assert all(applied[k] == (0.0, 0.0) for k in during)
    assert all(applied[k] == wire[k] for k in applied if k < k0)  # unclamped before (f < 3 N)
    # It believes it pushes: its commands on the wire are those of a working agent.
    pushed = [float(np.hypot(*wire[k])) for k in during]
    assert max(pushed) > 0.1 and all(p > 0 for p in pushed), pushed[:10]
    # Nothing on the wire shows the fault: a0 stays a member, never stale, never late.
    for kind in ("leave", "stale", "barrier_timeout"):
        assert not events(record, kind, "a0"), kind
    assert summary["faults"][0]["noticed_t"] is None, summary["faults"]
    assert summary["verdicts"][-1]["stable"], summary["verdicts"]  # the other three hold it
    assert summary["converged"], summary


def test_a_stuck_motor_holds_the_force_it_applied_before_the_fault_whatever_is_commanded(
    make_spec,
):
    at, lasting = 0.5, 1.0
    fault = FaultWindow("motor_stuck", at, ("a3",), duration=lasting)
    summary, record, wire = run_hearing(lockstep(make_spec, "k-stuck", fault), "a3")
    k0, k1 = first_tick_at(at), first_tick_at(at + lasting)
    applied = applied_by_seq(record, "a3")
    held = applied[k0 - 1]
    during = [k for k in applied if k0 <= k < k1]
    assert len(during) == k1 - k0
    assert {applied[k] for k in during} == {held}
    assert any(wire[k] != held for k in during), "the command never moved: a vacuous test"
    after = [k for k in applied if k >= k1]
    assert after and all(applied[k] == wire[k] for k in after)  # free again (f < 3 N)
    assert summary["converged"], summary


def test_a_weak_motor_applies_at_most_its_share_of_the_rating(make_spec):
    at, share = 0.1, 0.3
    fault = FaultWindow("motor_weak", at, ("a1",), share=share)
    summary, record, wire = run_hearing(lockstep(make_spec, "k-weak", fault), "a1")
    k0 = first_tick_at(at)
    applied = applied_by_seq(record, "a1")
    limit = share * F_MAX
    during = [k for k in applied if k >= k0]
    assert all(np.hypot(*applied[k]) <= limit * (1 + 1e-12) for k in during)
    clipped = [k for k in during if np.hypot(*wire[k]) > limit]
    assert clipped, "a1 never commanded past the weakened rating"
    for k in clipped:  # the command's direction, at the weakened rating
        np.testing.assert_allclose(applied[k], np.multiply(wire[k], limit / np.hypot(*wire[k])))
    assert any(np.hypot(*applied[k]) > limit for k in applied if k < k0)  # full rating before
    assert summary["converged"], summary


def test_an_inverted_motor_pushes_against_its_command(make_spec):
    at = 0.5
    spec = lockstep(
        make_spec, "k-inv", FaultWindow("motor_inverted", at, ("a1",)),
        end_on_settle=False, duration=1.5,
    )  # fmt: skip
    summary, record, wire = run_hearing(spec, "a1")
    k0 = first_tick_at(at)
    applied = applied_by_seq(record, "a1")
    during = [k for k in applied if k >= k0]
    assert len(during) == len(record.states) - k0
    free = [k for k in during if np.hypot(*wire[k]) < F_MAX]
    assert free, "every command was clipped"
    assert all(applied[k] == (-wire[k][0], -wire[k][1]) for k in free)  # exactly the negation
    for k in set(during) - set(free):  # the clamped command, negated
        scale = -F_MAX / np.hypot(*wire[k])
        np.testing.assert_allclose(applied[k], np.multiply(wire[k], scale), rtol=1e-12)
    assert all(applied[k] == wire[k] for k in applied if k0 - 20 <= k < k0)
    assert summary["end_reason"] == "duration", summary


# --- sensing faults (lockstep: against the same run without the fault) -----------------------


@pytest.fixture(scope="module")
def unfaulted(tmp_path_factory) -> RunRecord:
    """The lockstep run the sensing faults are compared with: the same seed, no fault."""
    spec = RunSpec(
        run=unique_run("k-clean"),
        agents=rim_agents(list(FIG3), 0.2),
        out_dir=tmp_path_factory.mktemp("runs"),
        secure=False,
        clock="lockstep",
        noise=NOISE,
        seed=SEED,
        f_max=F_MAX,
        duration=3.0,
        end_on_settle=False,
    )
    _summary, record = run(spec)
    return record


def sensed(make_spec, prefix: str, fault: FaultWindow) -> tuple[dict, RunRecord]:
    spec = lockstep(make_spec, prefix, fault, end_on_settle=False, duration=3.0)
    return run(spec)


def assert_departs_at(record: RunRecord, clean: RunRecord, k0: int) -> float:
    """The faulted run's states equal the clean run's to the bit through tick k0 (a force
    computed on tick k0 acts from k0 to k0 + 1) and differ after; returns the largest gap."""
    a, b = state_matrix(record), state_matrix(clean)
    assert a.shape == b.shape
    np.testing.assert_array_equal(a[: k0 + 1], b[: k0 + 1])
    gap = float(np.abs(a[k0 + 1 :] - b[k0 + 1 :]).max())
    assert gap > 1e-6, gap
    return gap


def test_a_biased_calibration_changes_the_run_from_the_first_tick_and_it_converges(
    make_spec, unfaulted
):
    fault = FaultWindow("calibration_bias", 0.0, ("a2",), offset=(0.05, -0.03))
    summary, record = sensed(make_spec, "k-bias", fault)
    assert_departs_at(record, unfaulted, 0)
    assert summary["converged"], summary


def test_sensor_noise_changes_the_run_from_its_tick_and_the_error_stays_small(make_spec, unfaulted):
    at, sigma = 0.5, 0.02
    fault = FaultWindow("sensor_noise", at, ("a0", "a3"), sigma=sigma)
    summary, record = sensed(make_spec, "k-noise", fault)
    assert_departs_at(record, unfaulted, first_tick_at(at))
    assert summary["final_error"] < 0.05, summary  # noise of 2 cm jitters it, never drives it off
    assert summary["end_reason"] == "duration", summary


def test_sensor_delay_changes_the_run_from_its_tick_and_it_converges(make_spec, unfaulted):
    at, delay = 0.5, 0.05
    fault = FaultWindow("sensor_delay", at, ("a3",), delay=delay)
    summary, record = sensed(make_spec, "k-delay", fault)
    assert_departs_at(record, unfaulted, first_tick_at(at))
    assert summary["converged"], summary


# --- link faults (real time) --------------------------------------------------------------


def ages(record: RunRecord, agent_id: str, t0: float, t1: float) -> np.ndarray:
    return np.array([f["age"] for f in forces_of(record, agent_id) if t0 <= f["t"] < t1])


def test_a_lossy_link_makes_its_agents_forces_older_and_nothing_crashes(make_spec):
    at, lasting, p = 0.5, 2.0, 0.5
    fault = FaultWindow("link_loss", at, ("a1",), probability=p, duration=lasting)
    summary, record = run(realtime(make_spec, "k-loss", fault, end_on_settle=False, duration=4.0))
    window = (at + 0.1, at + lasting)
    lossy = ages(record, "a1", *window)
    others = np.concatenate([ages(record, a, *window) for a in ("a0", "a2", "a3")])
    # Half the states and half the answers lost: the answer acting is ~3 ticks older on average.
    assert lossy.mean() >= others.mean() + 1.0 * TICK, (lossy.mean(), others.mean())
    assert len(lossy) < len(ages(record, "a0", *window))  # stale spells: ticks without a1
    assert not events(record, "leave", "a1")
    assert_nothing_failed(summary)
    assert summary["end_reason"] == "duration" and summary["final_error"] < 0.01, summary


def test_a_slow_link_delays_its_agents_forces_by_both_ways_and_the_run_converges(make_spec):
    at, delay, jitter = 0.5, 0.02, 0.005
    fault = FaultWindow("link_delay", at, ("a2",), delay=delay, jitter=jitter)
    spec = realtime(make_spec, "k-slow", fault, stale_timeout=0.2)
    summary, record = run(spec)
    window = (at + 0.2, summary["sim_time"])
    slow = np.median(ages(record, "a2", *window))
    others = np.median(np.concatenate([ages(record, a, *window) for a in ("a0", "a1", "a3")]))
    # State in and force out each held >= delay: the answer acting is >= 2 delays old.
    assert slow >= 2 * delay - TICK - 1e-9, slow
    assert slow >= others + 2 * delay - 2 * TICK, (slow, others)
    assert not events(record, "leave", "a2")
    assert summary["converged"], summary
    assert_nothing_failed(summary)


def test_a_cut_link_makes_its_agent_stale_and_it_returns_when_the_cut_ends(make_spec):
    at, lasting = 1.0, 0.5
    fault = FaultWindow("link_cut", at, ("a3",), duration=lasting)
    stale_timeout = STALE
    summary, record = run(realtime(make_spec, "k-cut", fault, stale_timeout=stale_timeout))
    [stale] = [e for e in events(record, "stale", "a3") if e["t"] >= at]
    assert stale["t"] <= at + stale_timeout + 2 * TICK + 1e-9, stale
    [back] = [e for e in events(record, "recovered", "a3") if e["t"] > stale["t"]]
    assert at + lasting - 1e-9 <= back["t"] <= at + lasting + 0.5, back
    assert not [f for f in forces_of(record, "a3") if stale["t"] <= f["t"] < back["t"]]
    assert not events(record, "leave", "a3")  # its session and token lived through the cut
    assert summary["converged"], summary
    assert_nothing_failed(summary)


# --- the plant frozen ---------------------------------------------------------------------


def test_a_frozen_plant_sends_every_agent_to_failsafe_and_they_resume(make_spec):
    """plant_freeze (SIGSTOP of the plant, which is also the run's router, for 0.6 s): no
    state reaches any agent, so each one's watchdog (0.2 s) puts it in failsafe for the rest of
    the freeze; when states come again every agent runs and pushes, and the run converges. The
    plant, woken behind wall time, catches up in a burst of ticks: no answer to a state from
    before it may act then as if fresh."""
    at, lasting, watchdog = 1.0, 0.6, 0.2
    spec = realtime(
        make_spec, "k-pfreeze", FaultWindow("plant_freeze", at, duration=lasting),
        watchdog=watchdog, stale_timeout=0.2,
    )  # fmt: skip
    summary, record = run(spec)
    [fault] = summary["faults"]
    assert fault["applied_t"] is not None, fault
    statuses = agent_statuses(spec)
    assert sorted(statuses) == ["a0", "a1", "a2", "a3"]
    for agent_id, s in statuses.items():
        assert s["failsafe_entries"] >= 1, s
        # In failsafe from at most a watchdog (and the slack of a loaded machine) into the
        # freeze: at least half the ticks the rest of it lasts.
        assert s["failsafe_ticks"] >= 0.5 * (lasting - watchdog) * RATE, s
        assert s["running_ticks"] > s["failsafe_ticks"], s
        # Running again after its failsafe: pushing (a failsafe agent commands zero force).
        after = [f["f"] for f in forces_of(record, agent_id) if f["t"] > fault["applied_t"] + 0.5]
        assert any(np.hypot(*f) > 0 for f in after), agent_id
    stale = [f for f in record.forces if f["age"] - f["held"] > 0.2 + 2 * TICK + 1e-9]
    assert not stale, f"{len(stale)} answers to old states acted, e.g. {stale[0]}"
    assert summary["converged"], summary
    assert_nothing_failed(summary)


# --- a whole timeline, repeated and against the reference -----------------------------------


def timeline_spec(make_spec, prefix: str) -> RunSpec:
    r = 0.2 * np.array([np.cos(np.deg2rad(300.0)), np.sin(np.deg2rad(300.0))])
    faults = (
        FaultWindow("calibration_bias", 0.0, ("a2",), offset=(0.03, -0.02)),  # tick 0
        FaultWindow("motor_stuck", 0.2, ("a0",), duration=0.3),  # ticks 20-49
        FaultWindow("motor_weak", 0.35, ("a3",), share=0.5),  # from tick 35
        FaultWindow("kill", 0.45, ("a1",)),  # tick 45
        FaultWindow("motor_inverted", 0.65, ("a3",), duration=0.2),  # ticks 65-84
        FaultWindow("leave", 0.8, ("a2",)),  # tick 80
    )
    joins = (Join(0.55, AgentSpec("j0", (float(r[0]), float(r[1])), 4)),)  # tick 55
    return lockstep(make_spec, prefix, *faults, joins=joins, end_on_settle=False, duration=1.5)


def test_a_faulted_lockstep_run_repeats_to_the_bit_and_equals_the_reference(make_spec):
    spec = timeline_spec(make_spec, "k-tl")
    _, first = run(spec)
    _, second = run(replace(spec, run=unique_run("k-tl2")))
    a, b = state_matrix(first), state_matrix(second)
    np.testing.assert_array_equal(a, b)
    assert [(f["seq"], f["agent_id"], f["f"]) for f in first.forces] == [
        (f["seq"], f["agent_id"], f["f"]) for f in second.forces
    ]
    kinds = [e["data"]["fault_kind"] for e in first.events if e["kind"] == "fault"]
    assert sorted(kinds) == sorted(f.kind for f in spec.faults)
    assert [e["t"] for e in events(first, "join", "j0")] == [pytest.approx(0.55)]
    ref = simulate_record(first.scenario, t_end=first.states[-1]["t"])
    steps = round(TICK / first.scenario["physics_dt"])
    rows = np.arange(len(first.states)) * steps
    deviation = float(np.abs(a - ref.y[rows]).max())
    assert deviation <= 1e-9, f"max |state - reference| = {deviation:.3g}"
    # The applied forces too, agent by agent (the reference's columns are the run's agents).
    for c, agent_id in enumerate(ref.agents):
        for k, f in applied_by_seq(first, agent_id).items():
            np.testing.assert_allclose(f, ref.forces[rows[k], c], rtol=0, atol=1e-9)
