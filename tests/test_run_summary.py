"""deploy.run_summary: the summary `eciton run` prints, from hand-written summary dicts."""

from __future__ import annotations

from deploy.run_summary import (
    change_lines,
    dropped,
    dropped_text,
    fault_text,
    faults,
    formation_text,
    membership,
    summary_lines,
)


def base(**extra: object) -> dict:
    return {
        "run": "r", "clock": "lockstep", "end_reason": "settled", "sim_time": 3.3,
        "wall_time": 0.2, "real_time_factor": 16.5, "settling_time": 2.3, "converged": True,
        "final_error": 1e-3, "agents_seen": ["a0", "a1", "a2", "a3"], "agents_dropped": [],
        "latency_p50_ms": 0.5, "latency_p99_ms": 1.0, "control_delay_p50_ms": 0.6,
        "control_delay_p99_ms": 1.1, "fresh_tick_share": 1.0, "agent_overruns": 0,
        "agent_ticks": 660, "plant_stalls": 0, "barrier_timeouts": 0, "late_answers": 0,
        "duplicate_answers": 0, "cold_start_s": 1.0, "rejections": {},
        "record": "runs/r/run.mcap", **extra,
    }  # fmt: skip


def fault(kind: str, *agents: str, at: float, noticed: float | None = None, **kw) -> dict:
    return {
        "kind": kind, "agents": list(agents), "asked_t": at, "applied_t": kw.get("applied", at),
        "noticed_t": noticed, "duration": kw.get("duration"), "params": kw.get("params", {}),
    }  # fmt: skip


def change(kind: str, t: float, agent: str, detail: str = "") -> dict:
    return {"kind": kind, "t": t, "agent_id": agent, "detail": detail}


TOKEN = "liveliness token withdrawn"


def agents_line(s: dict) -> str:
    (line,) = [x for x in summary_lines(s) if x.startswith("  agents          :")]
    return line


def test_dropped_tells_a_crash_a_clean_leave_and_a_stale_agent_that_came_back():
    s = base(
        faults=[
            fault("kill", "a2", at=1.0, noticed=1.01),
            fault("leave", "a1", at=1.5, noticed=1.52),
            fault("freeze", "a3", at=2.0, noticed=2.05, duration=2.0),
        ],
        membership=[
            change("leave", 1.01, "a2", TOKEN),
            change("leave", 1.52, "a1", TOKEN),
            change("stale", 2.05, "a3", "no force for 0.05 s"),
            change("fresh", 4.02, "a3", "forces arrive again"),
        ],
    )
    assert [(d["agent_id"], d["how"]) for d in dropped(s)] == [
        ("a2", "crashed"),
        ("a1", "left"),
        ("a3", "stale_back"),
    ]
    line = agents_line(s)
    assert "dropped: a2 crashed at t = 1.01 s (killed)" in line
    assert "a1 left at t = 1.52 s (clean leave)" in line
    assert "a3 went stale at t = 2.05 s (freeze) and came back at 4.02 s" in line
    assert "none" not in line


def test_a_frozen_agent_is_not_dropped_none():
    s = base(membership=[change("stale", 2.05, "a3"), change("fresh", 4.0, "a3")])
    assert "dropped: a3 went stale at t = 2.05 s and came back at 4.00 s" in agents_line(s)
    assert "dropped: none" in agents_line(base(membership=[change("join", 0.0, "a0")]))
    assert "dropped: none" in agents_line(base())  # nothing known of the membership


def test_a_stale_to_the_end_and_a_stale_that_ends_in_a_kill():
    s = base(
        faults=[fault("kill", "a0", at=1.0)],
        membership=[
            change("stale", 1.05, "a0"),
            change("leave", 1.30, "a0", TOKEN),
            change("stale", 2.0, "a1"),
        ],
    )
    text = dropped_text(dropped(s))
    assert text == (
        "a0 crashed at t = 1.30 s (killed), its forces stale from 1.05 s; "
        "a1 went stale at t = 2.00 s and never came back"
    )


def test_a_leave_without_a_fault_is_no_crash_unless_its_process_failed_or_its_lease_expired():
    s = base(
        agents_failed={"a1": -11},
        membership=[
            change("leave", 1.0, "a0", TOKEN),
            change("leave", 1.0, "a1", TOKEN),
            change("leave", 2.0, "a2", "lease expired"),
        ],
    )
    assert [(d["agent_id"], d["how"], d["why"]) for d in dropped(s)] == [
        ("a0", "left", "token withdrawn, no fault asked"),
        ("a1", "crashed", "exited with code -11"),
        ("a2", "crashed", "lease expired"),
    ]


def test_a_kill_after_the_leave_is_not_its_cause():
    s = base(faults=[fault("kill", "a0", at=2.0)], membership=[change("leave", 1.0, "a0")])
    assert dropped(s)[0]["how"] == "left"


def test_the_plants_own_event_names_are_read_as_the_membership():
    events = [
        {"t": 0.0, "kind": "start", "agent_id": "", "detail": "lockstep", "data": {}},
        {"t": 1.0, "kind": "barrier_timeout", "agent_id": "a2", "detail": "x", "data": {}},
        {"t": 1.5, "kind": "barrier_rejoin", "agent_id": "a2", "detail": "", "data": {}},
        {"t": 2.0, "kind": "recovered", "agent_id": "a1", "detail": "", "data": {}},
    ]
    assert [(e["kind"], e["agent_id"]) for e in membership({"membership_events": events})] == [
        ("stale", "a2"),
        ("fresh", "a2"),
        ("fresh", "a1"),
    ]
    assert membership({"membership": [], "membership_events": events}) == []


def test_faults_in_words_asked_applied_and_noticed():
    assert fault_text(fault("kill", "a2", "a4", at=1.0, noticed=1.02)) == (
        "kill a2, a4 asked at t = 1.000 s, applied at 1.000 s, noticed at 1.020 s (20 ms after)"
    )
    assert fault_text(fault("freeze", "a3", at=2.0, applied=None, duration=2.0)) == (
        "freeze a3 for 2 s asked at t = 2.000 s, never applied"
    )
    assert fault_text(fault("motor_weak", "a1", at=0.5, params={"share": 0.25})) == (
        "motor_weak a1 (share 0.25) asked at t = 0.500 s, applied at 0.500 s, "
        "the plant noticed nothing"
    )


def test_a_fault_of_one_signal_to_one_agent_is_read_as_its_kind():
    old = {"agent_id": "a1", "signal": "SIGKILL", "asked_t": 1.0, "applied_t": 1.0}
    (f,) = faults({"faults": [{**old, "noticed_t": 1.1}]})
    assert f["kind"] == "kill" and f["agents"] == ["a1"]
    s = base(faults=[{**old, "noticed_t": 1.1}], membership=[change("leave", 1.1, "a1")])
    assert "a1 crashed at t = 1.10 s (killed)" in agents_line(s)


def test_faults_from_the_plants_events_when_the_summary_has_none():
    ev = {
        "t": 1.0,
        "kind": "fault",
        "agent_id": "",
        "detail": "motor_dead",
        "data": {
            "fault_kind": "motor_weak",
            "agents": "a0,a3",
            "asked_t": 0.995,
            "duration": None,
            "params": '{"share": 0.3}',
        },
    }  # fmt: skip  (the agents comma-separated, as the plant sends them)
    (f,) = faults({"membership_events": [ev]})
    assert (f["kind"], f["agents"], f["asked_t"], f["applied_t"]) == (
        "motor_weak",
        ["a0", "a3"],
        0.995,
        1.0,
    )
    assert f["params"] == {"share": 0.3}
    assert fault_text(f).startswith("motor_weak a0, a3 (share 0.3) asked at t = 0.995 s")


def test_the_formation_lists_angles_and_the_later_joins():
    formation = [
        {"agent_id": "a0", "angle_deg": 0.0, "r": [0.2, 0.0], "joins_at": None},
        {"agent_id": "a1", "angle_deg": 90.0, "r": [0.0, 0.2], "joins_at": None},
        {"agent_id": "j0", "angle_deg": 45.0, "r": [0.1414213562373095, 0.1414213562373095],
         "joins_at": 1.0},
    ]  # fmt: skip
    assert formation_text(formation) == (
        "2 agents: a0 0°, a1 90° at |r| = 0.2 m; j0 45° joins at t = 1.00 s"
    )
    off = [{**formation[0], "r": [0.1, 0.0]}, formation[1]]
    assert formation_text(off) == "2 agents: a0 0° (|r| = 0.1 m), a1 90° (|r| = 0.2 m)"
    many = [
        {"agent_id": f"a{k}", "angle_deg": 5.0 * k, "r": [0.2, 0.0], "joins_at": None}
        for k in range(64)
    ]
    assert formation_text(many).startswith("64 agents: a0 0°, a1 5°, a2 10°, a3 15°, ..., a62")
    assert "formation" in "".join(summary_lines(base(formation=formation)))
    assert not any("formation" in x for x in summary_lines(base()))


def verdict(t: float, cause: str, acting: list[str], **kw) -> dict:
    return {
        "t": t, "acting": acting, "cause": cause, "n": len(acting),
        "eigenvalues": kw.get("eig", [[1.0, 0.0], [2.3, 0.0], [0.4, 0.0]]),
        "stable": kw.get("stable", True), "sampled_stable": kw.get("sampled", True),
        "spectral_radius": 0.9, "degenerate": kw.get("degenerate", ""), "adaptive": False,
        "delay_s": 0.0, "margin_s": kw.get("margin"), "margin_capped": False,
        "settling_s": kw.get("settling"), "deferred": "done", "rate_hz": 100.0,
    }  # fmt: skip


def test_one_line_per_change_with_its_verdict():
    s = base(
        verdicts=[
            verdict(0.0, "a0, a1, a2, a3, a4, a5 present at the start", ["a0"] * 6, margin=0.05),
            verdict(1.0, "a2, a4 killed", ["a0", "a1", "a3", "a5"], margin=0.038, settling=2.31),
            verdict(
                2.0,
                "a1, a3, a5 left",
                ["a0"],
                eig=[],
                stable=False,
                degenerate="one agent: it cannot hold the object's position and heading at once",
            ),
        ]
    )
    lines = summary_lines(s)
    i = lines.index("  changes of the acting agents, each with its verdict:")
    assert lines[i + 2] == (
        "    t = 1.00 s: a2, a4 killed -> 4 agents, eig(T) = [1, 2.3, 0.4], stable, "
        "margin 38 ms, settles in 2.31 s"
    )
    assert lines[i + 3].startswith("    t = 2.00 s: a1, a3, a5 left -> 1 agent, UNSTABLE")
    assert "one agent: it cannot hold the object's position and heading at once" in lines[i + 3]


def test_without_verdicts_the_membership_changes_are_listed():
    s = base(membership=[change("leave", 1.0, "a0", TOKEN), change("stale", 2.0, "a1")])
    assert change_lines(s) == [
        "t = 1.00 s: a0 left (liveliness token withdrawn)",
        "t = 2.00 s: a1 went stale",
    ]
    assert change_lines(base()) == []


def test_the_summary_shows_the_barrier_figures_in_lockstep_only():
    lockstep = "\n".join(summary_lines(base(barrier_timeouts=2, late_answers=1)))
    assert "barrier timeouts: 2, late answers: 1, duplicate answers: 0" in lockstep
    realtime = "\n".join(summary_lines(base(clock="realtime")))
    assert "barrier" not in realtime and "plant stalls: 0" in realtime


def test_each_leave_takes_the_last_fault_before_it():
    s = base(
        faults=[fault("kill", "a0", at=1.0), fault("leave", "a0", at=3.0)],
        membership=[
            change("leave", 1.01, "a0", TOKEN),
            change("join", 2.0, "a0", "rejoined"),
            change("leave", 3.01, "a0", TOKEN),
        ],
    )
    assert [d["how"] for d in dropped(s)] == ["crashed", "left"]
    hung = base(
        faults=[fault("leave", "a1", at=1.0), fault("kill", "a1", at=1.2)],
        membership=[change("leave", 1.21, "a1", TOKEN)],
    )
    assert dropped(hung)[0]["why"] == "killed"


def test_a_run_too_short_for_any_agent_telemetry_does_not_claim_zero_agent_ticks() -> None:
    assert any("0 of 660 agent ticks" in line for line in summary_lines(base()))
    lines = summary_lines(base(agent_ticks=0))
    [line] = [x for x in lines if x.strip().startswith("overruns")]
    assert "none known" in line and "agent ticks" not in line


# --- a summary of 512 agents stays readable -----------------------------------------------


def test_hundreds_of_drops_are_summed_up_per_kind_and_a_faults_few_are_listed():
    """512 agents of an overloaded run going stale and back, three of them twice, and one
    killed: one part per kind of drop, the kill still named with its time."""
    members = [change("stale", 1.0, f"a{i}") for i in range(512)]
    members += [change("fresh", 1.1, f"a{i}") for i in range(512)]
    members += [change("stale", 2.0, f"a{i}") for i in range(3)]
    members += [change("fresh", 2.1, f"a{i}") for i in range(3)]
    members += [change("leave", 3.0, "a7", TOKEN)]
    s = base(faults=[fault("kill", "a7", at=3.0, noticed=3.0)], membership=members)
    assert len(dropped(s)) == 516
    line = agents_line(s)
    assert len(line) < 300, line
    assert "dropped: 516 times, 512 agents: " in line
    assert "a0..a511 (512 agents) went stale and came back: 515 times from t = 1.00 s to " in line
    assert "a7 crashed at t = 3.00 s (killed)" in line
    # a few drops are still each in words
    few = base(membership=[change("stale", 1.0, "a1"), change("fresh", 1.5, "a1")])
    assert agents_line(few).endswith("dropped: a1 went stale at t = 1.00 s and came back at 1.50 s")


def test_hundreds_of_changes_show_the_first_and_the_last_and_say_where_the_rest_are():
    s = base(verdicts=[verdict(0.01 * k, f"a{k} stale", ["a0"], margin=0.05) for k in range(400)])
    lines = change_lines(s)
    assert len(lines) == 12
    assert lines[0].startswith("t = 0.00 s: a0 stale") and lines[7].startswith("t = 0.07 s: a7")
    assert lines[8] == "... 389 more changes (every one is in the run's summary.json, verdicts)"
    assert lines[-1].startswith("t = 3.99 s: a399 stale")
    short = base(verdicts=[verdict(0.01 * k, f"a{k} stale", ["a0"]) for k in range(12)])
    assert len(change_lines(short)) == 12  # the whole list when it is hardly longer


def test_the_record_line_gives_its_size_per_sim_and_per_wall_second():
    s = base(sim_time=5.0, wall_time=20.0, record_bytes=7_300_000)
    (line,) = [x for x in summary_lines(s) if x.startswith("  record")]
    assert (
        line
        == "  record          : runs/r/run.mcap (7.30 MB: 1.46 MB per sim s, 0.36 MB per wall s)"
    )
    (line,) = [x for x in summary_lines(base()) if x.startswith("  record")]
    assert line == "  record          : runs/r/run.mcap"  # a summary without the size
