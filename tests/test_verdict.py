"""plant.verdict: the acting set from a fake event sequence, and the verdict of each change."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent_fw.control_law import Gains
from plant.model import ObjectParams
from plant.outlets import EventLog
from plant.reference import Scenario, simulate
from plant.stability import sampled_stability
from plant.verdict import VerdictObserver, VerdictSettings, resultant_T, summary_line

R = 0.2
SETTINGS = VerdictSettings(Gains(10.0, 5.0), ObjectParams(), rate=100.0, delay=0.0)


def rim(deg: float) -> tuple[float, float]:
    a = math.radians(deg)
    return (R * math.cos(a), R * math.sin(a))


def expected_eig(points: list[tuple[float, float]]) -> np.ndarray:
    """eig(sum_i J_i K_i), K_i the first two rows of pinv of the local J_i (eq. 9), by numpy."""
    T = np.zeros((3, 3))
    for rx, ry in points:
        J_i = np.array([[1.0, 0.0], [0.0, 1.0], [-ry, rx]])
        local = np.array([[1.0, 0, 1, 0], [0, 1.0, 0, 1], [-ry, rx, ry, -rx]])  # a_i = -r_i
        K_i = np.linalg.pinv(local)[:2]
        T += J_i @ K_i
    return np.sort_complex(np.linalg.eigvals(T).astype(complex))


class Run:
    """A fake plant: a clock, an event list, and an observer fed like EventLog feeds it."""

    def __init__(self, settings: VerdictSettings = SETTINGS) -> None:
        self.t = 0.0
        self.y = np.zeros(6)
        self.events: list[dict] = []
        self.observer = VerdictObserver(settings, self.emit, lambda: self.y.copy())

    def emit(self, kind: str, agent_id: str = "", detail: str = "", **data) -> None:
        ev = {"t": self.t, "kind": kind, "agent_id": agent_id, "detail": detail, "data": data}
        self.events.append(ev)
        self.observer.on_event(ev)

    def join(self, agent: str, deg: float | None = None, r=None) -> None:
        rx, ry = rim(deg) if r is None else r
        self.emit("join", agent, "first join", r_x=rx, r_y=ry, f_max=None)

    def fault(self, kind: str, *agents: str, end: bool = False) -> None:
        self.emit(
            "fault_end" if end else "fault",
            "",
            kind,
            fault_kind=kind,
            agents=",".join(agents),  # as the plant sends it (bus/PROTOCOL.md, PlantEvent)
            asked_t=self.t,
            duration=None,
            params={},
        )

    def verdicts(self) -> list[dict]:
        return [e for e in self.events if e["kind"] == "verdict"]


def eig_of(event: dict) -> np.ndarray:
    return np.sort_complex(np.array([complex(re, im) for re, im in event["data"]["eigenvalues"]]))


ANGLES = {"a0": 0.0, "a1": 90.0, "a2": 100.0, "a3": 220.0}


def started(angles: dict[str, float] = ANGLES) -> Run:
    run = Run()
    for a, deg in angles.items():
        run.join(a, deg)
    run.emit("start", "", "lockstep", agents=len(angles))
    return run


def test_no_verdict_before_the_start_then_one_for_the_starting_formation():
    run = Run()
    run.join("a0", 0.0)
    run.join("a1", 90.0)
    assert run.verdicts() == []
    run.join("a2", 100.0)
    run.join("a3", 220.0)
    run.emit("start", "", "lockstep")
    (v,) = run.verdicts()
    assert v["data"]["acting"] == ["a0", "a1", "a2", "a3"]
    np.testing.assert_allclose(eig_of(v), expected_eig([rim(d) for d in ANGLES.values()]))
    assert v["data"]["stable"] is True and v["data"]["sampled_stable"] is True


def test_a_kill_then_its_leave_is_a_verdict_caused_by_the_kill():
    run = started()
    run.t = 1.0
    run.fault("kill", "a2", "a3")
    assert len(run.verdicts()) == 1  # a kill is not a change until the plant sees it
    run.emit("leave", "a2", "liveliness token withdrawn")
    run.emit("leave", "a3", "liveliness token withdrawn")
    first, second = run.verdicts()[1:]
    assert first["data"]["cause"] == "a2 killed"
    assert second["data"]["acting"] == ["a0", "a1"]
    np.testing.assert_allclose(eig_of(second), expected_eig([rim(0.0), rim(90.0)]))
    assert second["t"] == 1.0


def test_same_tick_changes_merge_in_the_summary_with_margin_and_prediction():
    eight = {f"a{k}": 45.0 * k for k in range(8)}
    run = started(eight)
    run.t = 1.0
    run.y = np.array([0.5, 0.4, 0.3, 0.1, 0.0, 0.0])
    run.fault("kill", "a2", "a3")
    run.emit("leave", "a2")
    run.emit("leave", "a3")
    start, kill = run.observer.finish()
    assert kill["cause"] == "a2, a3 killed" and kill["n"] == 6 and kill["t"] == 1.0
    assert start["n"] == 8
    left = [rim(45.0 * k) for k in (0, 1, 4, 5, 6, 7)]
    np.testing.assert_allclose(
        np.sort_complex([complex(*x) for x in kill["eigenvalues"]]), expected_eig(left)
    )
    # The margin is where the sampled loop turns unstable:
    margin = kill["margin_s"]
    assert margin is not None and 0 < margin < 0.1 and not kill["margin_capped"]
    T = resultant_T(np.array(left), "decentralized")
    p = SETTINGS.params
    assert sampled_stability(T, SETTINGS.gains, p.m, p.I, 0.01, 0.98 * margin).stable
    assert not sampled_stability(T, SETTINGS.gains, p.m, p.I, 0.01, 1.02 * margin).stable
    # Predicted from the state at the change, not from rest:
    scenario = Scenario(r=np.array(sorted_points(eight, kill["acting"])), gains=SETTINGS.gains)
    expected = simulate(scenario, y0=run.y, max_horizon=120.0).settling_time
    assert kill["settling_s"] == pytest.approx(expected)
    from_rest = simulate(scenario, max_horizon=120.0).settling_time
    assert abs(kill["settling_s"] - from_rest) > 1e-3
    line = summary_line(kill)
    assert line.startswith("t = 1.00 s: a2, a3 killed -> 6 agents, eig(T) = [")
    assert ", stable, margin " in line and " ms, settles in " in line


def sorted_points(angles: dict[str, float], ids: list[str]) -> list[tuple[float, float]]:
    return [rim(angles[a]) for a in sorted(ids)]


def test_a_clean_leave_is_left_and_a_frozen_agent_is_frozen_then_recovered():
    run = started()
    run.t = 0.5
    run.emit("leave", "a1")
    run.t = 1.0
    run.fault("freeze", "a3")
    run.emit("stale", "a3", "no force for 0.05 s")
    run.t = 2.0
    run.emit("recovered", "a3", "forces arrive again")
    causes = [v["data"]["cause"] for v in run.verdicts()[1:]]
    assert causes == ["a1 left", "a3 frozen", "a3 recovered"]
    assert run.verdicts()[2]["data"]["acting"] == ["a0", "a2"]
    assert run.verdicts()[3]["data"]["acting"] == ["a0", "a2", "a3"]
    run.t = 3.0
    run.emit("stale", "a3")  # no fault due any more: plain stale
    assert run.verdicts()[-1]["data"]["cause"] == "a3 stale"


def test_a_dead_motor_stops_acting_until_its_window_ends():
    run = started()
    run.t = 1.0
    run.fault("motor_dead", "a0")
    dead = run.verdicts()[-1]["data"]
    assert dead["cause"] == "a0 motor dead" and dead["acting"] == ["a1", "a2", "a3"]
    np.testing.assert_allclose(
        eig_of(run.verdicts()[-1]), expected_eig([rim(90.0), rim(100.0), rim(220.0)])
    )
    run.fault("motor_stuck", "a1")  # still acting: no verdict
    assert len(run.verdicts()) == 2
    run.t = 2.0
    run.fault("motor_dead", "a0", end=True)
    assert run.verdicts()[-1]["data"]["acting"] == ["a0", "a1", "a2", "a3"]


def test_lockstep_barrier_release_and_rejoin_count_as_stale_and_recovered():
    run = started()
    run.t = 1.0
    run.emit("barrier_timeout", "a2", "no answer", tick=100)
    run.t = 1.5
    run.emit("barrier_rejoin", "a2", "answered tick 150 in time")
    assert [v["data"]["cause"] for v in run.verdicts()[1:]] == ["a2 stale", "a2 recovered"]


@pytest.mark.parametrize(
    ("angles", "words"),
    [
        ({"a0": 10.0}, "one agent"),
        ({"a0": 0.0, "a1": 30.0, "a2": 60.0}, "one side of the centre"),
    ],
)
def test_degenerate_formations_are_said_in_words_at_once(angles, words):
    run = started(angles)
    (v,) = run.verdicts()
    assert words in v["data"]["degenerate"] and words in v["detail"]


def test_one_agent_is_unstable_and_no_agent_left_is_said():
    run = started({"a0": 10.0})
    assert run.verdicts()[0]["data"]["stable"] is False
    np.testing.assert_allclose(eig_of(run.verdicts()[0]), expected_eig([rim(10.0)]), atol=1e-12)
    run.t = 1.0
    run.emit("leave", "a0")
    last = run.verdicts()[-1]
    assert "no agent left" in last["detail"] and last["data"]["acting"] == []


def test_an_agent_on_the_centre_of_mass_is_named():
    run = Run()
    run.join("a0", 0.0)
    run.join("a1", 120.0)
    run.join("a2", 240.0)
    run.join("c", r=(0.0, 0.0))
    run.emit("start")
    (v,) = run.verdicts()
    assert "c on the centre of mass" in v["detail"]
    # The others are still judged:
    np.testing.assert_allclose(eig_of(v), expected_eig([rim(0.0), rim(120.0), rim(240.0)]))


def test_an_unstable_sampled_loop_is_said_unstable():
    slow = VerdictSettings(Gains(2000.0, 200.0), ObjectParams(), rate=10.0, delay=0.0)
    run = Run(slow)
    for a, deg in ANGLES.items():
        run.join(a, deg)
    run.emit("start")
    v = run.verdicts()[0]
    assert v["data"]["stable"] is True and v["data"]["sampled_stable"] is False
    assert "UNSTABLE as the firmware samples it at 10 Hz" in v["detail"]


def test_events_after_the_end_are_ignored():
    run = started()
    run.t = 5.0
    run.emit("end", "", "settled")
    run.emit("leave", "a0")
    assert len(run.verdicts()) == 1


class FakeCore:
    t = 0.25


class Sink:
    def __init__(self) -> None:
        self.events: list[dict] = []

    def event(self, msg: dict) -> None:
        self.events.append(msg)


class Outlet:
    def put(self, msg) -> None:
        pass


def test_the_event_log_shows_every_event_to_its_listeners_and_survives_a_failing_one():
    sink = Sink()
    log = EventLog(FakeCore(), sink, Outlet())  # type: ignore[arg-type]
    seen: list[str] = []

    def broken(_ev: dict) -> None:
        raise RuntimeError("a bug in a listener")

    log.listeners += [broken, lambda ev: seen.append(ev["kind"])]
    observer = VerdictObserver(SETTINGS, log.emit, lambda: np.zeros(6))
    log.listeners.append(observer.on_event)
    for a, deg in ANGLES.items():
        log.emit("join", a, "first join", r_x=rim(deg)[0], r_y=rim(deg)[1], f_max=None)
    log.emit("start")
    assert seen == ["join"] * 4 + ["start", "verdict"]
    assert [e["kind"] for e in sink.events][-1] == "verdict"  # recorded like any event
    assert sink.events[-1]["t"] == 0.25


def test_the_plant_reads_the_gains_of_the_launchers_scenario():
    import argparse

    from plant.process import add_arguments, config_from_args

    p = argparse.ArgumentParser()
    add_arguments(p)
    scenario = '{"gains": {"K_p": 3.0, "K_d": 2.0}, "controller": "centralized"}'
    argv = ["--run", "r", "--listen", "tcp/127.0.0.1:7447", "--record", "x.mcap"]
    config = config_from_args(p.parse_args([*argv, "--scenario-json", scenario]))
    assert config.gains == Gains(3.0, 2.0) and config.controller == "centralized"
    assert config_from_args(p.parse_args(argv)).gains is None


@pytest.mark.parametrize(
    ("degrees", "is_one_side"),
    [
        ([0.0, 90.0], True),
        ([10.0, 170.0], True),
        ([0.0, 179.0], True),
        ([350.0, 20.0, 100.0], True),  # across the x axis, still within half a turn
        ([0.0, 180.0], False),  # mirrored: on a line through the centre, not on one side
        ([0.0, 90.0, 180.0], False),  # a closed half-plane only
        ([0.0, 120.0, 240.0], False),
        ([0.0, 90.0, 100.0, 220.0], False),  # the paper's Fig. 3 formation
    ],
)
def test_one_side_is_an_open_half_plane_through_the_centre(degrees, is_one_side):
    run = started({f"a{k}": d for k, d in enumerate(degrees)})
    said = "one side of the centre" in run.verdicts()[0]["data"]["degenerate"]
    assert said is is_one_side


def test_one_side_does_not_depend_on_how_far_out_the_agents_are():
    run = Run()
    run.join("a0", r=(0.02, 0.0))
    run.join("a1", r=(0.0, 0.3))
    run.emit("start")
    assert "one side of the centre" in run.verdicts()[0]["detail"]


def test_eig_T_is_the_corrected_closed_form_of_eqs_18_19():
    """lambda = 1/2 [N, N + delta, N - delta], delta^2 = sum(r_y/|r|^2) sum(r_y)
    + sum(r_x/|r|^2) sum(r_x), for mounting points off a circle too."""
    points = [(0.2, 0.0), (0.0, 0.1), (-0.05, 0.15), (0.1, -0.3)]
    run = Run()
    for k, p in enumerate(points):
        run.join(f"a{k}", r=p)
    run.emit("start")
    sx = sum(x for x, _ in points)
    sy = sum(y for _, y in points)
    sx_over = sum(x / (x * x + y * y) for x, y in points)
    sy_over = sum(y / (x * x + y * y) for x, y in points)
    delta = np.sqrt(complex(sy_over * sy + sx_over * sx))
    n = len(points)
    expected = np.sort_complex(0.5 * np.array([n, n + delta, n - delta]))
    np.testing.assert_allclose(eig_of(run.verdicts()[0]), expected, atol=1e-12)


def test_real_time_judges_the_sampled_loop_two_periods_late_and_still_gives_its_margin():
    # Gains that the 100 Hz loop holds with no delay but not two periods late.
    gains = Gains(150.0, 30.0)
    lockstep = VerdictSettings.for_run(gains, ObjectParams(), 100.0, True, "decentralized")
    realtime = VerdictSettings.for_run(gains, ObjectParams(), 100.0, False, "decentralized")
    assert lockstep.delay == 0.0 and realtime.delay == pytest.approx(0.02)
    T = resultant_T(np.array([rim(d) for d in ANGLES.values()]), "decentralized")
    p = ObjectParams()
    assert sampled_stability(T, gains, p.m, p.I, 0.01, 0.0).stable
    assert not sampled_stability(T, gains, p.m, p.I, 0.01, 0.02).stable
    verdicts = {}
    for name, settings in (("lockstep", lockstep), ("realtime", realtime)):
        run = Run(settings)
        for a, deg in ANGLES.items():
            run.join(a, deg)
        run.emit("start")
        verdicts[name] = (run.verdicts()[0], run.observer.finish()[0])
    event, final = verdicts["realtime"]
    assert event["data"]["stable"] is True and event["data"]["sampled_stable"] is False
    assert "UNSTABLE as the firmware samples it at 100 Hz with 20 ms delay" in event["detail"]
    margin = final["margin_s"]
    assert margin is not None and 0 < margin < 0.02 and final["settling_s"] is None
    assert sampled_stability(T, gains, p.m, p.I, 0.01, 0.98 * margin).stable
    assert not sampled_stability(T, gains, p.m, p.I, 0.01, 1.02 * margin).stable
    assert f"margin {1e3 * margin:.0f} ms" in summary_line(final)
    event, final = verdicts["lockstep"]
    assert event["data"]["sampled_stable"] is True and final["margin_s"] == pytest.approx(margin)


def test_a_killed_agent_whose_forces_stop_before_its_token_goes_is_killed():
    run = started()
    run.t = 1.0
    run.fault("kill", "a1")
    run.emit("stale", "a1", "no force for 0.05 s")
    run.emit("leave", "a1", "liveliness token withdrawn")
    assert [v["data"]["cause"] for v in run.verdicts()[1:]] == ["a1 killed"]


def test_the_changes_of_one_held_stretch_are_one_verdict_with_every_cause():
    """A tick's stale agents and their recoveries (EventLog.together): one verdict at the
    release, for the set as it is then, naming every cause; none if the set came back."""
    run = started()
    n = len(run.verdicts())
    run.observer.hold()
    run.emit("stale", "a1", "no force")
    run.emit("stale", "a2", "no force")
    run.observer.hold()  # nested: only the outermost release concludes
    run.t = 0.5
    run.emit("stale", "a3", "no force")
    run.observer.release()
    assert len(run.verdicts()) == n  # still held
    run.observer.release()
    (v,) = run.verdicts()[n:]
    assert v["data"]["acting"] == ["a0"]
    assert run.observer.verdicts[-1].t == 0.5  # at the last change held
    assert v["data"]["cause"] == "a1, a2, a3 stale"
    run.observer.hold()
    run.emit("recovered", "a1", "forces arrive again")
    run.emit("stale", "a1", "no force")  # back where it was: no change, no verdict
    run.observer.release()
    assert len(run.verdicts()) == n + 1
    run.observer.hold()
    for a in ("a1", "a2", "a3"):
        run.emit("recovered", a, "forces arrive again")
    run.observer.release()
    assert run.verdicts()[-1]["data"]["acting"] == ["a0", "a1", "a2", "a3"]
    assert run.observer.verdicts[-1].t == 0.5


def test_a_start_inside_a_held_stretch_is_the_starting_verdict():
    run = Run()
    run.observer.hold()
    run.join("a0", 0.0)
    run.join("a1", 120.0)
    run.join("a2", 240.0)
    run.emit("start", "", "realtime")
    run.observer.release()
    (v,) = run.verdicts()
    assert v["data"]["acting"] == ["a0", "a1", "a2"]
    assert v["data"]["cause"].endswith("present at the start")
