"""Smoke tests of `eciton bench runtime`: the floor's on-time definition, the table, one tiny run.

No timing is asserted: a benchmark measures, it does not pass or fail on a noisy VM. The tiny
run (2 agents, 2 s) starts real processes through the launcher and checks none is left.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bus.scheduling import realtime_permitted
from deploy.bench.floor import (
    bare_loop,
    floor_from_lateness,
    measure_floor,
    start_probe,
    stop_probe,
)
from deploy.bench.proc import _CpuSample, cpu_figures, descendants
from deploy.bench.runtime import (
    AUTO_RT_PRIORITY,
    bench_gains,
    evaluate_targets,
    format_table,
    median_round,
)
from deploy.cli import main

pytestmark = pytest.mark.timeout(60)

PERIOD = 0.01


def test_on_time_is_woken_within_one_period_and_a_stall_costs_each_passed_deadline():
    # a 35 ms stall at deadline 1: deadlines 1, 2, 3 are stamped 35, 25, 15 ms late, 4 is 5 ms
    lateness = np.array([0.0005, 0.035, 0.025, 0.015, 0.005, 0.0001])
    floor = floor_from_lateness(0.0, PERIOD, lateness)
    assert (floor.ticks, floor.on_time) == (6, 3)
    assert floor.share == pytest.approx(0.5)
    assert floor.late_max_ms == pytest.approx(35.0)
    assert floor_from_lateness(0.0, PERIOD, np.array([PERIOD])).on_time == 1  # boundary: on time


def test_floor_window_keeps_only_deadlines_inside_it():
    lateness = np.array([0.05, 0.0, 0.0, 0.05])  # deadlines at 10.00, 10.01, 10.02, 10.03
    floor = floor_from_lateness(10.0, PERIOD, lateness, window=(10.005, 10.025))
    assert (floor.ticks, floor.on_time) == (2, 2)
    empty = floor_from_lateness(10.0, PERIOD, lateness, window=(20.0, 21.0))
    assert empty.ticks == 0 and empty.share is None and empty.late_p99_ms is None


def test_bare_loop_runs_to_its_deadlines_and_stops_on_request():
    start, lateness = bare_loop(100.0, threading.Event(), max_seconds=0.2)
    assert 1 <= len(lateness) <= 21 and np.all(lateness >= 0.0)
    stop = threading.Event()
    stop.set()
    assert len(bare_loop(100.0, stop, max_seconds=5.0)[1]) == 0
    floor = measure_floor(0.2)
    assert floor.ticks >= 1 and 0.0 <= floor.share <= 1.0


def test_scaled_gains_keep_the_n4_loop_and_paper_gains_are_table_1():
    assert bench_gains(4, "scaled") == (10.0, 5.0)
    assert bench_gains(32, "scaled") == (1.25, 0.625)
    assert bench_gains(64, "paper") == (10.0, 5.0)
    with pytest.raises(ValueError):
        bench_gains(4, "other")


def test_table_and_targets_with_missing_and_failed_runs():
    results = [
        {"n": 4, "fresh_tick_share": 0.99, "floor_share": 0.995, "gap_pp": -0.5,
         "latency_p50_ms": 0.8, "cold_start_s": 1.2, "rss_mib_max": 44.0, "cpu": {}},
        {"n": 32, "fresh_tick_share": 0.9, "floor_share": 0.97, "gap_pp": -7.0,
         "latency_p50_ms": 2.5, "cold_start_s": None, "rss_mib_max": 70.0,
         "stopped_at_timeout_s": 78.0, "sim_time": 3.25},
        {"n": 64, "error": "the plant exited with code 1"},
    ]  # fmt: skip
    targets = evaluate_targets(results)
    # N=32 gap, N=32 latency, N=64 gap (the run failed: n/a), N=32 cold start (the run
    # completed without one: a miss), RSS (max over the runs)
    assert [t["status"] for t in targets] == ["MISS", "PASS", "n/a", "MISS", "MISS"]
    assert targets[4]["value"] == 70.0
    table = format_table(results, targets, header="hdr")
    assert table.splitlines()[0] == "hdr"
    for text in ("N=4", "N=32", "N=64", "failed: the plant exited", "MISS", "PASS", "n/a"):
        assert text in table
    assert "-7.00" in table and "99.00" in table
    assert "note: N=32 was stopped after 78 s of wall time with 3.25 s simulated" in table
    assert "N=4 was stopped" not in table


def test_targets_say_whether_the_echo_floor_met_them_too():
    # N=32: the firmware misses by 7 pp and the echo agents by 5: the machine misses it.
    # N=64: the firmware misses, the echo agents pass: Eciton's own cost.
    results = [
        {"n": 32, "fresh_tick_share": 0.9, "floor_share": 0.97, "gap_pp": -7.0,
         "latency_p50_ms": 2.5, "cold_start_s": 2.0, "rss_mib_max": 40.0,
         "echo_floor": {"fresh_tick_share": 0.92, "gap_pp": -5.0, "cold_start_s": 2.5,
                        "rss_mib_max": 45.0, "cpu": {"agent_cpu_us_per_tick": 321.0}}},
        {"n": 64, "fresh_tick_share": 0.5, "floor_share": 0.97, "gap_pp": -47.0,
         "latency_p50_ms": 9.0, "cold_start_s": 4.0, "rss_mib_max": 40.0,
         "echo_floor": {"fresh_tick_share": 0.96, "gap_pp": -1.0}},
    ]  # fmt: skip
    targets = {t["target"].split(" (")[0]: t for t in evaluate_targets(results)}
    n32 = targets["N=32: fresh-tick share within 1 pp of the floor"]
    assert (n32["status"], n32["echo_value"], n32["echo_status"]) == ("MISS", -5.0, "MISS")
    n64 = targets["N=64: fresh-tick share within 3 pp of the floor"]
    assert (n64["status"], n64["echo_value"], n64["echo_status"]) == ("MISS", -1.0, "PASS")
    assert "echo_value" not in targets["N=32: cold start <= 3 s"]  # no floor for the firmware's
    # An echo run that completed without the figure (never all N forces at once) misses too;
    # a failed echo run is not judged.
    no_value = {**results[1], "echo_floor": {"fresh_tick_share": None, "gap_pp": None}}
    failed = {**results[0], "echo_floor": {"error": "the plant exited with code 1"}}
    again = {t["target"].split(" (")[0]: t for t in evaluate_targets([failed, no_value])}
    assert "echo_status" not in again["N=32: fresh-tick share within 1 pp of the floor"]
    n64_none = again["N=64: fresh-tick share within 3 pp of the floor"]
    assert (n64_none["echo_value"], n64_none["echo_status"]) == (None, "MISS")
    assert "(echo agents: no value either, MISS)" in format_table([no_value], [n64_none])
    assert "echo_value" not in targets["N=32: latency p50 <= 3 ms"]  # echo agents have none
    assert "echo_value" not in targets["RSS per agent <= 60 MiB"]  # another program's RSS
    table = format_table(results, list(targets.values()))
    assert "echo agents instead: fresh [%]" in table and "321" in table
    assert "-7.00 pp (echo agents: -5.00 pp, MISS)" in table
    assert "-47.00 pp (echo agents: -1.00 pp, PASS)" in table
    assert "this machine misses it before any firmware runs" in table
    plain = format_table([{k: v for k, v in r.items() if k != "echo_floor"} for r in results],
                         evaluate_targets([]))  # fmt: skip
    assert "echo" not in plain  # no echo rows or notes without --echo-floor


@pytest.mark.parametrize(
    ("awake", "rt", "echo", "k"), [(False, None, False, 1), (True, None, False, 1),
                                   (False, "auto", False, 1), (False, None, True, 1),
                                   (False, None, True, 2)],
    ids=["plain", "keep-cpus-awake", "rt-priority-auto", "echo-floor", "echo-floor-grouped"],
)  # fmt: skip
def test_tiny_run_through_the_cli(tmp_path, capsys, awake, rt, echo, k):
    n = 2 * k
    rc = main(
        ["bench", "runtime", "--agents", str(n), "--seconds", "2", "--no-idle-floor",
         "--no-progress", "--json", "--out", str(tmp_path / "runs")]
        + (["--keep-cpus-awake"] if awake else [])
        + (["--rt-priority", rt] if rt else [])
        + (["--echo-floor"] if echo else [])
        + (["--agents-per-process", str(k)] if k > 1 else [])
    )  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    (r,) = out["results"]
    assert r["error"] is None and r["n"] == n and r["agents_seen"] == n
    # The plant's own cost of its run: CPU per valid force received and per physics step.
    cost = r["plant_cost"]
    assert cost["forces_received"] > 0 and cost["physics_steps"] == 10 * cost["ticks"] > 0
    assert r["plant_cpu_us_per_force"] > 0 and r["plant_cpu_us_per_step"] > 0
    assert r["keep_cpus_awake"] is awake
    # Time-shared by default; auto: SCHED_FIFO where this process may set it.
    auto = AUTO_RT_PRIORITY if realtime_permitted(AUTO_RT_PRIORITY + 1) else 0
    assert r["rt_priority"] == out["rt_priority"] == (auto if rt else 0)
    before, after = out["hot_agent_tick_us"]  # the machine's speed, read around the runs
    assert 0 < before < 10_000 and 0 < after < 10_000
    judged = [t["target"] for t in out["targets"] if t["status"] != "n/a"]
    # e.g. RSS is judged on any run of one process per agent, not awake
    assert bool(judged) is not (awake or k > 1), out["targets"]
    assert r["floor"]["ticks"] > 0 and r["rss_agents_sampled"] == n // k  # one per process
    for key in ("fresh_tick_share", "latency_p50_ms", "jitter_p99_ms_max", "cold_start_s"):
        assert r[key] is not None, key
    assert (tmp_path / "runs" / r["run"] / "floor-probe.json").exists()
    table = format_table(out["results"], out["targets"])
    assert f"N={n}" in table and "fresh-tick share" in table
    assert "plant CPU per force / per step [us]" in table
    assert not _live_pids_mentioning(r["run"]), "the run left processes behind"
    assert ("echo_floor" in r) is echo
    if echo:  # the same N again, right after, with echo agents in place of the firmware
        e = r["echo_floor"]
        assert e["error"] is None and e["echo_agents"] is True and e["n"] == n
        assert e["agents_per_process"] == k and e["agents_seen"] == n  # laid out the same
        assert e["fresh_tick_share"] is not None and e["run"] == r["run"] + "-echo"
        assert e["plant_cpu_us_per_force"] > 0
        assert "echo agents instead" in table


def _live_pids_mentioning(text: str) -> list[int]:
    """Live (non-zombie) processes whose command line contains text: the plant, agents and
    probe of a run all carry its name (--run NAME, or the probe's file under OUT/NAME/)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text in cmdline and state != "Z":
            found.append(int(entry.name))
    return found


def test_cpu_per_agent_tick_counts_agents_not_processes() -> None:
    """Two processes of 4 agents each, 0.8 s of CPU each over 2 s at 100 Hz: 1 ms per agent
    tick; the same samples read as one agent per process would say 4 ms."""
    a = _CpuSample(10.0, (0.0, 0.0, None), (0, 0), {1: (0, 0), 2: (0, 0)}, {})
    ms = 1_000_000
    b = _CpuSample(12.0, (2.0, 0.0, None), (0, 0), {1: (800 * ms, 0), 2: (800 * ms, 0)}, {})
    grouped = cpu_figures(a, b, rate=100.0, n_agents=8)
    assert grouped["agent_cpu_us_per_tick"] == pytest.approx(1000.0)
    assert grouped["agents_core_pct"] == pytest.approx(80.0)
    assert cpu_figures(a, b, rate=100.0)["agent_cpu_us_per_tick"] == pytest.approx(4000.0)


def test_the_floor_probe_runs_before_it_returns_and_a_failed_one_says_why(tmp_path) -> None:
    before = time.monotonic()
    probe = start_probe(tmp_path / "floor-probe.json", 1.0, 0)
    assert probe.poll() is None  # its loop runs: the run may start
    assert stop_probe(probe) and probe.returncode == 0
    data = json.loads((tmp_path / "floor-probe.json").read_text())
    # Its loop began after it was started, before it was stopped (one monotonic clock).
    assert data["period"] == PERIOD and before < data["start"] < time.monotonic()
    with pytest.raises(RuntimeError, match=r"exited with code 1 before its loop started; see "):
        start_probe(tmp_path / "floor-probe.json", 1.0, 1000)  # not a priority: exits at once
    assert "0..99" in (tmp_path / "floor-probe.log").read_text()


def test_steal_and_the_runs_helpers_are_not_counted_as_other_processes(monkeypatch) -> None:
    """2 CPUs over 2 s: 1 s idle, 0.8 s stolen by the host, 1.6 s of agents, 0.3 s of plant and
    0.3 s of the plant's record writer: nothing else ran (busy 3 s = steal + ours), so other
    processes used 0 %; 0.2 s more busy time is 5 % of all CPUs."""
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    s = 1_000_000_000
    a = _CpuSample(10.0, (0.0, 0.0, None), (0, 0), {1: (0, 0)}, {}, {7: (0, 0)})
    b = _CpuSample(12.0, (1.0, 0.8, None), (3 * s // 10, 0), {1: (16 * s // 10, 0)}, {},
                   {7: (3 * s // 10, 0)})  # fmt: skip
    figures = cpu_figures(a, b, rate=100.0)
    assert figures["steal_pct"] == pytest.approx(20.0)
    assert figures["other_processes_pct"] == pytest.approx(0.0, abs=1e-9)
    assert figures["helpers_core_pct"] == pytest.approx(15.0)
    b_busier = _CpuSample(12.0, (0.8, 0.8, None), b.plant, b.agents, b.bench, b.helpers)
    assert cpu_figures(a, b_busier, rate=100.0)["other_processes_pct"] == pytest.approx(5.0)


def test_descendants_finds_children_and_grandchildren() -> None:
    """A child that starts a grandchild: both are found below this process, and the
    grandchild below the child."""
    code = (
        "import subprocess, sys\n"
        "g = subprocess.Popen([sys.executable, '-c', 'import sys; sys.stdin.read()'],"
        " stdin=subprocess.PIPE)\n"
        "print(g.pid, flush=True)\n"
        "sys.stdin.read()\n"
        "g.stdin.close(); g.wait(10)\n"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    try:
        grandchild = int(child.stdout.readline())
        assert set(descendants(child.pid)) == {grandchild}
        assert {child.pid, grandchild} <= set(descendants(os.getpid()))
        assert descendants(grandchild) == []
    finally:
        child.stdin.close()
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait(5)
        child.stdout.close()


def test_table_notes_a_host_that_stole_cpu_time() -> None:
    results = [
        {"n": 4, "fresh_tick_share": 1.0, "floor_share": 1.0, "gap_pp": 0.0,
         "cpu": {"steal_pct": 20.0, "other_processes_pct": 0.0}},
        {"n": 16, "fresh_tick_share": 1.0, "floor_share": 1.0, "gap_pp": 0.0,
         "cpu": {"steal_pct": 1.0, "other_processes_pct": 0.0}},
    ]  # fmt: skip
    table = format_table(results, evaluate_targets(results))
    assert "steal: N=4: 20 % of all CPUs" in table
    assert "N=16: 1 %" not in table
    assert "processes outside the bench" not in table


def test_bench_tick_times_the_plant_and_an_agent(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "tick", "--agents", "1,3", "--ticks", "30", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["plant_tick_us"]) == set(out["realtime_plant_tick_us"]) == {"1", "3"}
    assert all(us > 0 for us in out["plant_tick_us"].values()) and out["agent_tick_us"] > 0
    # (realtime_plant_tick_us checked that every force was taken and held, none stale)
    assert all(us > 0 for us in out["realtime_plant_tick_us"].values())
    assert out["agent_tick_after_sleep_us"] > 0  # (AgentProcess.tick answered every tick)


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--echo-floor", "--echo-agents"], "there is no firmware to set them beside"),
    ],
)
def test_echo_options_that_cannot_go_together_are_refused_before_any_run(
    tmp_path, capsys, extra, says
):
    out = tmp_path / "runs"
    rc = main(["bench", "runtime", "--agents", "2", "--no-progress", "--out", str(out), *extra])
    assert rc == 2 and says in capsys.readouterr().err
    assert not out.exists()  # refused before anything was started or written


def _round(run: str, fresh: float | None, echo: float | None, error: str | None = None) -> dict:
    r = {"n": 512, "run": run, "error": error, "fresh_tick_share": fresh}
    if echo is not None:
        r["echo_floor"] = {"fresh_tick_share": echo}
    return r


def test_several_rounds_show_the_round_of_median_fresh_share_and_the_median_paired_gap():
    rounds = [_round("r1", 0.90, 1.0), _round("r2", 0.999, 0.998), _round("r3", 0.95, 0.97)]
    shown = median_round(rounds)
    assert shown["run"] == "r3"  # 0.95: the middle of 0.90, 0.95, 0.999
    assert [g["run"] for g in shown["rounds"]] == ["r1", "r2", "r3"]  # in run order
    # paired gaps -10, +0.1, -2 pp: median -2 (not the gap of the medians, 95 - 99.8)
    assert shown["gap_echo_pp_median"] == pytest.approx(-2.0)
    table = format_table([shown], [])
    assert "90.0/100.0 99.9/99.8 95.0/97.0" in table
    assert "gap fresh - echo, median of rounds [pp]" in table and "-2.00" in table
    # an even count shows the lower middle; a failed round counts as none and is listed
    even = median_round([_round("a", 0.5, None), _round("b", None, None, "boom"),
                         _round("c", 0.7, None), _round("d", 0.9, None)])  # fmt: skip
    assert even["run"] == "a" and even["gap_echo_pp_median"] is None
    assert "50.0 failed 70.0 90.0" in format_table([even], [])
    single = _round("s", 0.8, 0.9)
    assert median_round([single]) is single and "rounds" not in single


def test_repeats_through_the_cli_interleave_the_firmware_and_its_echo_agents(tmp_path, capsys):
    rc = main(
        ["bench", "runtime", "--agents", "2", "--seconds", "1", "--no-idle-floor", "--echo-floor",
         "--repeats", "2", "--no-progress", "--json", "--out", str(tmp_path / "runs")]
    )  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["repeats"] == 2
    (r,) = out["results"]
    names = [g["run"] for g in r["rounds"]]
    assert [name.rsplit("-", 1)[1] for name in names] == ["r1", "r2"]
    made = sorted(d.name for d in (tmp_path / "runs").iterdir())
    assert made == sorted([*names, *(name + "-echo" for name in names)])
    assert all(g["echo_fresh_tick_share"] is not None for g in r["rounds"])
    assert r["run"] in names and r["gap_echo_pp_median"] is not None
