"""Lockstep over the bus: determinism, equality with the reference simulator, faults.

`eciton run --clock lockstep`: the plant publishes tick k, every live agent's firmware steps once
on tick k's data and answers with a force tagged k, and the plant integrates when all have
answered. So a run is a pure function of its scenario and seed: two runs give the same /state
record bit for bit, and the record equals the in-process reference simulator (sampled control at
the control rate, the plant's RK4 step) to rounding, measurement noise and saturation included.
An agent that dies is released by its liveliness token, one that freezes by the per-tick
deadline; neither hangs the run.

Real processes through deploy.launcher (the `launch` fixture reaps them and checks that none is
left); every wait is bounded.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from agent_fw.control_law import Gains
from bus.keys import RunKeys
from bus.messages import PlantEvent, PlantState
from bus.session import Bus, BusConfig
from deploy.bench import keep_awake
from deploy.launcher import FaultWindow, Launcher
from plant.model import ObjectParams
from plant.record import RunRecord, read_record
from plant.reference import Scenario, simulate
from tests.integration.conftest import pid_alive
from tests.processes import await_exit, children

pytestmark = pytest.mark.timeout(240)

FIG3 = (0.0, 90.0, 100.0, 220.0)
NOISE, SEED, F_MAX = 0.01, 3, 3.0  # the Fig. 3 start saturates at 3 N for ~0.3 s
WAIT = 120.0  # [s] wall: bound on any single run


def lockstep_spec(make_spec, prefix: str, **kw):
    return make_spec(FIG3, prefix=prefix, clock="lockstep", **kw)


def events_of(record: RunRecord, kind: str, agent_id: str | None = None) -> list[dict]:
    return [
        e
        for e in record.events
        if e["kind"] == kind and (agent_id is None or e["agent_id"] == agent_id)
    ]


def reference_of(record: RunRecord, t_end: float):
    """The in-process reference run of a lockstep record's scenario (rk4, same physics_dt)."""
    sc = record.scenario
    agents = sorted(sc["agents"], key=lambda a: a["index"])
    assert [a["index"] for a in agents] == list(range(len(agents)))
    obj = sc["object"]
    scenario = Scenario(
        r=np.array([a["r"] for a in agents]),
        controller=sc["controller"],
        params=ObjectParams(m=obj["m"], I=obj["I"], R=obj["R"], target=tuple(sc["target"])),
        gains=Gains(K_p=sc["gains"]["K_p"], K_d=sc["gains"]["K_d"]),
        f_max=sc["f_max"],
        noise=sc["noise"],
        seed=sc["seed"],
        rate=sc["rate"],
    )
    return simulate(scenario, t_end=t_end, method="rk4", physics_dt=sc["physics_dt"])


def at_ticks(record: RunRecord, ref) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference's (t, y, forces) at the record's ticks (it has one row per physics step)."""
    steps = round(1.0 / (record.scenario["rate"] * record.scenario["physics_dt"]))
    rows = np.arange(len(record.states)) * steps
    return ref.t[rows], ref.y[rows], ref.forces[rows]


def state_matrix(record: RunRecord) -> np.ndarray:
    return np.array([s["pose"] + s["velocity"] for s in record.states])


class Watch:
    """The test's own bus client: Events for 'sim time reached' and 'event seen'."""

    def __init__(self, launcher: Launcher) -> None:
        keys = RunKeys(launcher.spec.run)
        self.lock = threading.Lock()
        self._time_waits: list[tuple[float, threading.Event]] = []
        self._event_waits: list[tuple[str, str, threading.Event]] = []
        self.bus = Bus(BusConfig(mode="client", connect=(launcher.endpoint,)))
        self.bus.subscribe(keys.state, PlantState, self._on_state)
        self.bus.subscribe(keys.events, PlantEvent, self._on_event)

    def _on_state(self, _key: str, msg: PlantState) -> None:
        with self.lock:
            for t, ev in self._time_waits:
                if msg.t >= t:
                    ev.set()

    def _on_event(self, _key: str, msg: PlantEvent) -> None:
        with self.lock:
            for kind, agent_id, ev in self._event_waits:
                if msg.kind == kind and msg.agent_id == agent_id:
                    ev.set()

    def sim_time(self, t: float) -> threading.Event:
        ev = threading.Event()
        with self.lock:
            self._time_waits.append((t, ev))
        return ev

    def event(self, kind: str, agent_id: str) -> threading.Event:
        ev = threading.Event()
        with self.lock:
            self._event_waits.append((kind, agent_id, ev))
        return ev

    def close(self) -> None:
        self.bus.close(timeout=2.0)


@contextmanager
def watching(launcher: Launcher):
    watch = Watch(launcher)
    try:
        yield watch
    finally:
        watch.close()


def run_once(launch: Callable[..., Launcher], spec) -> tuple[dict[str, Any], RunRecord]:
    summary = launch(spec).wait(timeout=WAIT)
    record = read_record(summary["record"])
    assert record.complete and record.summary is not None
    return summary, record


def test_two_lockstep_runs_give_identical_records(make_spec, launch):
    """Also when the second run keeps the CPUs awake (the benches' keep-awake spinners, side
    processes of the launcher): only time changes."""
    spec = lockstep_spec(make_spec, "det-a", noise=NOISE, seed=SEED, f_max=F_MAX)
    first, rec_a = run_once(launch, spec)
    awake = replace(spec, run=spec.run.replace("det-a", "det-b"))
    pids: list[int] = []
    with Launcher(awake, side_processes=keep_awake.side_processes()) as launcher:
        launcher.start()
        pids = [p.pid for p in launcher.children()]
        second = launcher.wait(timeout=WAIT)
        spinners = {name: p.pid for name, p in launcher.helpers.items()}
        assert set(spinners) == {f"keep-awake-cpu{c}" for c in os.sched_getaffinity(0)}
        for name, pid in spinners.items():
            assert launcher.helpers[name].poll() is None, f"{name} is not running"
            assert os.sched_getscheduler(pid) == os.SCHED_IDLE, name
    left = [pid for pid in pids if pid_alive(pid)]
    assert not left, f"processes left behind: {left}"
    rec_b = read_record(second["record"])
    assert rec_b.complete
    for s in (first, second):
        assert s["converged"] and s["barrier_timeouts"] == 0 and s["late_answers"] == 0, s
    assert rec_a.states == rec_b.states  # the /state channel, bit for bit
    assert len(rec_a.states) == first["ticks"] == second["ticks"]
    assert [(f["seq"], f["agent_id"], f["f"]) for f in rec_a.forces] == [
        (f["seq"], f["agent_id"], f["f"]) for f in rec_b.forces
    ]
    assert first["settling_time"] == second["settling_time"]


def test_lockstep_run_equals_the_reference_simulator(make_spec, launch):
    spec = lockstep_spec(make_spec, "ref", noise=NOISE, seed=SEED, f_max=F_MAX)
    summary, record = run_once(launch, spec)
    assert summary["converged"], summary
    assert record.scenario["physics_dt"] == pytest.approx(1.0 / spec.rate)  # lockstep default
    ref = reference_of(record, summary["sim_time"])
    n = len(record.states)
    assert n == summary["ticks"] and ref.y.shape[0] == n + 1
    t_ref, y_ref, f_ref = at_ticks(record, ref)
    np.testing.assert_allclose([s["t"] for s in record.states], t_ref, rtol=0, atol=1e-12)
    deviation = np.abs(state_matrix(record) - y_ref).max()
    assert deviation <= 1e-9, f"max |state - reference| = {deviation:.3g}"
    # The run really exercised saturation: the first forces sit on |f| = f_max.
    first = [f for f in record.forces if f["seq"] == 0]
    assert len(first) == 4
    assert max(np.hypot(*f["f"]) for f in first) == pytest.approx(F_MAX, rel=1e-12)
    # The applied forces are the reference's too.
    by_tick = {(f["seq"], f["agent_id"]): f["f"] for f in record.forces}
    applied = np.array([[by_tick[(k, f"a{i}")] for i in range(4)] for k in range(n)])
    assert np.abs(applied - f_ref).max() <= 1e-9


def run_with_a1_stopped(make_spec, launch, prefix: str, kind: str):
    """A Fig. 3 lockstep run in which a1 suffers a ``kind`` fault (kill, leave) at t = 0.5 s:
    (launcher, summary, record).

    A long barrier deadline: a release by the deadline would show as a barrier_timeout.
    """
    spec = lockstep_spec(
        make_spec,
        prefix,
        barrier_timeout=30.0,
        settle_hold=2.0,
        faults=(FaultWindow(kind, 0.5, ("a1",)),),
    )
    launcher = launch(spec)
    summary = launcher.wait(timeout=WAIT)
    return launcher, summary, read_record(summary["record"])


def test_sigkilled_agent_is_released_by_liveliness_and_run_converges(make_spec, launch):
    launcher, summary, record = run_with_a1_stopped(make_spec, launch, "ls-kill", "kill")
    assert launcher.agents["a1"].returncode == -signal.SIGKILL
    assert summary["converged"], summary
    assert summary["barrier_timeouts"] == 0 and not events_of(record, "barrier_timeout")
    assert summary["agents_dropped"] == ["a1"]
    (leave,) = events_of(record, "leave", "a1")
    after = [s for s in record.states if s["t"] > leave["t"]]
    assert after, "the run did not go on after the kill"
    assert all(s["agents_alive"] == 3 for s in after)
    # a1's force acted on no tick after its leave (tests/integration/test_stale_answers.py
    # checks by force values that no answer acts on another tick than its own)
    assert all(f["t"] <= leave["t"] for f in record.forces if f["agent_id"] == "a1")


def test_sigstopped_agent_is_released_by_the_deadline_and_its_late_answer_dropped(
    make_spec, launch
):
    spec = lockstep_spec(
        make_spec, "ls-stop", barrier_timeout=0.3, end_on_settle=False, duration=6.0
    )
    launcher = launch(spec)
    stopped = False
    try:
        with watching(launcher) as watch:
            timed_out = watch.event("barrier_timeout", "a2")
            late = watch.event("late_answer", "a2")
            assert watch.sim_time(0.5).wait(30), "the run did not get to t = 0.5 s"
            launcher.signal_agent("a2", signal.SIGSTOP)
            stopped = True
            assert timed_out.wait(10), "no barrier_timeout for the stopped agent"
            launcher.signal_agent("a2", signal.SIGCONT)  # well within its 1 s link lease
            stopped = False
            assert late.wait(10), "the resumed agent's late answer was not seen"
        summary = launcher.wait(timeout=WAIT)
    finally:
        if stopped:
            launcher.signal_agent("a2", signal.SIGCONT)
    record = read_record(summary["record"])
    assert summary["end_reason"] == "duration" and summary["sim_time"] == pytest.approx(6.0)
    assert summary["barrier_timeouts"] >= 1 and summary["late_answers"] >= 1, summary
    timeouts = events_of(record, "barrier_timeout", "a2")
    assert timeouts
    tick = timeouts[0]["data"]["tick"]
    acted = {f["agent_id"] for f in record.forces if f["seq"] == tick}
    assert acted == {"a0", "a1", "a3"}, acted  # tick k went on without a2
    assert events_of(record, "late_answer", "a2")


def test_sigtermed_agent_leaves_without_a_second_answer(make_spec, launch):
    """A firmware agent stopped mid-run leaves by its token and sends no final zero force:
    in lockstep it would be a second answer to the tick it last answered (dropped or late)."""
    launcher, summary, record = run_with_a1_stopped(make_spec, launch, "ls-term", "leave")
    assert launcher.agents["a1"].returncode == 0
    assert summary["converged"], summary
    assert summary["late_answers"] == 0 and not events_of(record, "late_answer"), summary
    assert summary["duplicate_answers"] == 0 and summary["barrier_timeouts"] == 0, summary
    assert summary["answers_after_leave"] <= 1, summary  # a1's last, overtaken by its leave
    (leave,) = events_of(record, "leave", "a1")
    a1 = [f for f in record.forces if f["agent_id"] == "a1"]
    assert a1 and all(s["agents_alive"] == 3 for s in record.states if s["t"] > leave["t"])
    assert all(f["seq"] <= round(leave["t"] * launcher.spec.rate) for f in a1)  # none after leaving


def test_a_sigkilled_plant_leaves_a_complete_record_and_no_writer(make_spec, launch):
    """The record writer process outlives the plant only to finish the file."""
    spec = lockstep_spec(make_spec, "ls-plant-kill", end_on_settle=False, duration=600.0)
    launcher = launch(spec)
    assert launcher.plant is not None
    with watching(launcher) as watch:
        assert watch.sim_time(2.0).wait(60), "the run did not get to t = 2 s"
    (writer,) = children(launcher.plant.pid)
    os.kill(launcher.plant.pid, signal.SIGKILL)
    assert launcher.plant.wait(10) == -signal.SIGKILL
    assert await_exit(writer, 30), "the record writer outlived the plant"
    record = read_record(spec.record_path)
    assert record.complete and record.summary is None
    seqs = [s["seq"] for s in record.states]
    # 200 ticks were out; unsent at the kill: at most one record batch and 16 KiB of frames
    assert seqs == list(range(len(seqs))) and len(seqs) >= 100, seqs[-3:]
