"""`eciton bench faults`: its figures on hand-built passes, the table, and one tiny campaign.

No timing is asserted: the tiny campaign (a 2-agent lockstep scenario of 1 s, two runs per
pass) only checks that both passes and the bare barrier report.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy import campaign
from deploy.bench.faults import (
    LockstepRow,
    Pass,
    RunSample,
    bare_bound,
    format_report,
    lockstep_rows,
    lockstep_sizes,
    loop_share,
    others_share,
    pooled_ticks_per_s,
    runs_per_minute,
    samples_of,
    share_of_bound,
    speed_up,
)
from deploy.cli import main
from deploy.faults_cmd import SCENARIOS_DIR, STUDY

pytestmark = pytest.mark.timeout(120)


def sample(
    n: int, ticks: int, loop: float, wall: float, timeouts=0, clock="lockstep", dropped=0
) -> RunSample:
    return RunSample(n, clock, ticks, loop, wall, timeouts, dropped)


def test_runs_per_minute_and_speed_up():
    assert runs_per_minute(63, 110.0) == pytest.approx(34.3636, rel=1e-4)
    assert runs_per_minute(5, 0.0) is None
    assert speed_up(200.0, 110.0) == pytest.approx(200 / 110)  # wall J=1 over wall J
    assert speed_up(200.0, 0.0) is None and speed_up(0.0, 10.0) is None


def test_others_share_is_busy_time_less_steal_and_our_own_cpu():
    # 10 s on 2 CPUs: 20 CPU-s, of which 5 idle, 1 stolen, 8 ours: 6 CPU-s by others
    assert others_share(10.0, 2, idle=5.0, steal=1.0, ours=8.0) == pytest.approx(30.0)
    assert others_share(10.0, 2, idle=5.0, steal=1.0, ours=16.0) == 0.0  # never below 0
    assert others_share(0.0, 2, idle=0.0, steal=0.0, ours=0.0) is None


def test_tick_rate_is_pooled_over_the_runs_not_a_mean_of_rates():
    runs = [sample(4, 1000, 1.0, 4.0), sample(4, 1000, 3.0, 6.0)]
    assert pooled_ticks_per_s(runs) == pytest.approx(500.0)  # 2000 ticks / 4 s, not 666
    assert loop_share(runs) == pytest.approx(0.4)  # 4 s of tick loop in 10 s of runs
    assert pooled_ticks_per_s([]) is None and loop_share([]) is None
    assert share_of_bound(500.0, 2000.0) == pytest.approx(0.25)
    assert share_of_bound(None, 2000.0) is None and share_of_bound(500.0, None) is None


def test_rows_per_n_beside_the_bare_barrier_with_timed_out_runs_apart():
    serial = Pass(1, 100.0, 5, 0, 0.1, (
        sample(4, 1000, 1.0, 4.0), sample(4, 1000, 1.0, 4.0),
        sample(8, 1000, 2.0, 5.0), sample(8, 1000, 8.0, 12.0, timeouts=6),
        sample(8, 1000, 99.0, 100.0, clock="realtime"),  # not lockstep: not in the rows
        sample(16, 1000, 4.0, 8.0), sample(16, 500, 0.5, 2.0, dropped=4),  # a kill: N - 4 left
    ))  # fmt: skip
    side = Pass(2, 60.0, 5, 0, 0.2, (
        sample(4, 1000, 2.0, 5.0), sample(4, 1000, 2.0, 5.0),
        sample(8, 1000, 4.0, 8.0), sample(8, 1000, 16.0, 20.0, timeouts=6),
        sample(16, 1000, 4.0, 8.0), sample(16, 500, 0.5, 2.0, dropped=4),
    ))  # fmt: skip
    rows = lockstep_rows([serial, side], {4: 4000.0, 8: 2000.0, 16: 500.0})
    assert [(r.agents, r.subset, r.runs) for r in rows] == [
        (4, "all", 2),
        (8, "all", 2),
        (8, "all N to the end", 1),  # every N = 4 run kept its agents: no second row
        (16, "all", 2),
        (16, "all N to the end", 1),
    ]
    four, eight, eight_paced, sixteen, sixteen_full = rows
    assert four.ticks_per_s == pytest.approx((1000.0, 500.0))
    assert four.share == pytest.approx((0.25, 0.125))
    assert four.loop_share == pytest.approx((0.25, 0.4))
    assert eight.ticks_per_s == pytest.approx((200.0, 100.0))  # 2000 ticks / 10 s, / 20 s
    assert eight.share == pytest.approx((0.1, 0.05))
    assert eight_paced.ticks_per_s == pytest.approx((500.0, 250.0))
    assert eight_paced.share == pytest.approx((0.25, 0.125))
    assert sixteen.ticks_per_s == pytest.approx((1500 / 4.5,) * 2)
    assert sixteen_full.share == pytest.approx((0.5, 0.5))  # 250 ticks/s of the bare 500
    assert lockstep_rows([serial], {})[0].share == (None,)  # no bare figure: no share


def test_the_bound_is_the_best_bare_barrier_at_each_n():
    assert bare_bound({4: [2100.0, 2700.0, 2400.0], 16: [640.0], 8: []}) == {
        4: 2700.0,
        16: 640.0,
        8: None,
    }


def test_bare_barrier_sizes_are_the_study_runs_length_at_each_n(tmp_path):
    source = campaign.load_source(SCENARIOS_DIR / STUDY)
    planned = campaign.plan(source.scenarios, 1, tmp_path)
    assert lockstep_sizes(planned) == {4: 1000, 8: 1000, 16: 1000}  # 10 s at 100 Hz


def test_samples_come_from_the_ok_runs_summaries(tmp_path):
    source = campaign.load_source(SCENARIOS_DIR / "kill.toml")
    planned = campaign.plan(source.scenarios, 2, tmp_path)
    assert len(planned) == 4  # two seeds, each a baseline and a kill
    results = []
    for k, p in enumerate(planned):
        assert p.spec is not None
        p.spec.run_dir.mkdir(parents=True)
        summary = {"ticks": 100 * (k + 1), "wall_time": 0.5, "barrier_timeouts": k,
                   "agents_dropped": ["a1"] * k}  # fmt: skip
        (p.spec.run_dir / "summary.json").write_text(json.dumps(summary))
        results.append({"run": p.run, "status": "failed" if k == 3 else "ok", "wall_s": 2.0})
    got = samples_of(planned, results)
    assert [(s.n_agents, s.clock, s.ticks, s.barrier_timeouts, s.dropped) for s in got] == [
        (6, "lockstep", 100, 0, 0),
        (6, "lockstep", 200, 1, 1),
        (6, "lockstep", 300, 2, 2),  # the failed fourth run is left out
    ]
    assert all(s.loop_wall == 0.5 and s.run_wall == 2.0 for s in got)


def test_report_keeps_its_columns_when_a_figure_is_missing():
    passes = [Pass(1, 120.0, 63, 0, None, ()), Pass(2, 70.0, 63, 1, 0.4, ())]
    rows = [
        LockstepRow(4, "all", 21, 2400.0, (900.0, 700.0), (0.375, 0.29), (0.2, 0.15)),
        LockstepRow(16, "all", 21, None, (None, 100.0), (None, None), (None, 0.1)),
    ]
    text = format_report("title", passes, rows, bare_count=3)
    assert "speed-up J=2 over J=1: 1.71x" in text
    assert "31.5" in text and "54.0" in text  # runs per minute: 63 in 120 s, in 70 s
    lines = text.splitlines()
    header = next(line for line in lines if line.lstrip().startswith("N "))
    table = [line for line in lines if line.lstrip()[:2] in ("4 ", "16")]
    assert [len(line) for line in table] == [len(header)] * 2, "\n".join([header, *table])
    assert "37.5 %" in table[0] and "n/a" not in table[0]
    assert table[1].count("n/a") == 5
    assert "all N to the end:" not in text  # no such rows: no such footnote


def test_a_bad_campaign_file_is_refused_before_any_run(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[campaign]\nagents = []\n")
    assert main(["bench", "faults", str(bad)]) == 2
    assert "campaign.agents" in capsys.readouterr().err


def test_tiny_campaign_through_the_cli(tmp_path: Path, capsys):
    scenario = tmp_path / "tiny.toml"
    scenario.write_text(
        'agents = 2\nclock = "lockstep"\nduration = 1.0\n'
        '[[faults]]\nkind = "kill"\nt = 0.5\nagents = ["a1"]\n'
    )
    out = tmp_path / "out"
    rc = main(["bench", "faults", "--campaign", str(scenario), "--jobs", "2",
               "--floor-repeats", "1", "--no-progress", "--json", "--out", str(out)])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert [(p["jobs"], p["runs"], p["failed"]) for p in doc["passes"]] == [(1, 2, 0), (2, 2, 0)]
    assert len(doc["speed_up"]) == 1 and doc["speed_up"][0] > 0
    assert all(0.0 <= p["others_pct"] <= 100.0 for p in doc["passes"]), doc["passes"]
    assert list(doc["bare_ticks_per_s"]) == ["2"] and doc["bare_ticks_per_s"]["2"] > 0
    samples = doc["bare_samples_ticks_per_s"]["2"]  # before, between and after the passes
    assert len(samples) == 3 and doc["bare_ticks_per_s"]["2"] == max(samples)
    rows = doc["lockstep"]  # the kill drops a1: its baseline alone kept both agents
    assert [(r["agents"], r["subset"], r["runs"]) for r in rows] == [
        (2, "all", 2),
        (2, "all N to the end", 1),
    ]
    assert all(s is not None and s > 0 for r in rows for s in r["share"]), rows
    assert (out / "bench.json").exists() and (out / "j1" / "results.json").exists()
