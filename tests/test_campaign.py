"""Fault campaigns without processes: expanding a campaign file, planning runs and baselines over
seeds, each per-run check on hand-built summaries and records, and the aggregation."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest

from agent_fw.faults import FaultWindow
from deploy import campaign, campaign_report
from deploy.campaign import CampaignError, Scenario
from deploy.run_spec import RunSpec, rim_agents
from plant.record import RunRecord
from plant.reference import simulate_record

SCENARIOS = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def states(ts, errors) -> list[dict]:
    return [
        {"t": float(t), "error_norm": float(e), "pose": [0.0, 0.0, 0.0]}
        for t, e in zip(ts, errors, strict=True)
    ]


def record(states_=(), forces=(), scenario=None, summary=None) -> RunRecord:
    return RunRecord(
        scenario=scenario or {},
        states=list(states_),
        forces=list(forces),
        events=[],
        telemetry=[],
        summary={"converged": True} if summary is None else summary,
        complete=True,
    )


def no_pid_alive(_pid: int) -> bool:
    return False


# --- campaign files ---------------------------------------------------------------------------


def test_the_study_expands_into_every_n_kind_and_share_with_one_no_fault_scenario_per_n():
    source = campaign.load_source(SCENARIOS / "study.toml")
    assert source.error is None
    names = [s.name for s in source.scenarios]
    assert len(names) == 3 * (1 + 3 * 2)
    assert {"none-N4", "kill-N8-25pct", "freeze-N16-50pct", "motor_stuck-N4-50pct"} <= set(names)
    by_name = {s.name: s for s in source.scenarios}
    assert "faults" not in by_name["none-N16"].doc and by_name["none-N16"].doc["random"] == 16
    [freeze] = by_name["freeze-N8-25pct"].doc["faults"]
    assert freeze == {"kind": "freeze", "t": 1.0, "fraction": 0.25, "duration": 10.0}
    assert all(s.seeds == 3 and s.doc["clock"] == "lockstep" for s in source.scenarios)


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("[campaign]\nagents = [4]\nkinds = ['kill']\nfractions = [0.5]\nsize = 3\n",
         "campaign.size: not a campaign key"),
        ("[campaign]\nagents = [4]\nkinds = ['kill']\nfractions = [1.5]\n", "campaign.fractions"),
        ("[campaign]\nagents = [0]\nkinds = ['kill']\nfractions = [0.5]\n", "campaign.agents"),
        ("[campaign]\nagents = [4]\nkinds = ['melt']\nfractions = [0.5]\n",
         "melt-N4-50pct: faults[0].kind: unknown fault kind 'melt'"),
        ("[campaign]\nagents = [4]\nkinds = ['freeze']\nfractions = [0.5]\n",
         "a freeze fault needs duration"),
        ("[campaign]\nagents = [4]\nkinds = ['kill']\nfractions = [0.5]\n[base]\nrandom = 3\n",
         "base.random"),
    ],
)  # fmt: skip
def test_a_campaign_file_that_cannot_expand_is_refused_naming_the_file_and_key(
    tmp_path, text, says
):
    path = write(tmp_path, text)
    source = campaign.load_source(path)
    assert source.scenarios == ()
    assert source.error is not None and str(path) in source.error and says in source.error


def test_a_scenario_file_is_one_scenario_and_a_bad_one_says_why(tmp_path):
    good = campaign.load_source(SCENARIOS / "kill.toml")
    assert [s.name for s in good.scenarios] == ["kill"] and good.error is None
    bad = campaign.load_source(write(tmp_path, "agents = 4\ncolour = 'red'\n", "bad.toml"))
    assert "bad.toml: colour: not a scenario key" in bad.error
    missing = campaign.load_source(tmp_path / "none.toml")
    assert "none.toml: cannot read" in missing.error


# --- planning ----------------------------------------------------------------------------------

RANDOM_KILL = {
    "random": 8,
    "clock": "lockstep",
    "duration": 5.0,
    "faults": [{"kind": "kill", "t": 1.0, "fraction": 0.25}],
}


def test_seeds_draw_the_formation_and_the_fraction_again_and_the_baseline_is_the_run_unfaulted(
    tmp_path,
):
    sc = Scenario("k", RANDOM_KILL, "k.toml")
    planned = campaign.plan([sc], 3, tmp_path)
    assert [(p.run, p.baseline) for p in planned] == [
        ("k-s0-base", True), ("k-s0", False), ("k-s1-base", True), ("k-s1", False),
        ("k-s2-base", True), ("k-s2", False),
    ]  # fmt: skip
    runs = [p for p in planned if not p.baseline]
    assert [p.spec.seed for p in runs] == [0, 1, 2]
    assert len({p.spec.agents for p in runs}) == 3  # a new random formation per seed
    assert len({p.spec.faults[0].agents for p in runs}) > 1  # the killed pair drawn again
    for base, run in zip(planned[::2], planned[1::2], strict=True):
        assert run.baseline_run == base.run
        assert base.spec.agents == run.spec.agents and base.spec.seed == run.spec.seed
        assert base.spec.faults == () and base.spec.joins == ()
        assert len(run.spec.faults[0].agents) == 2


def test_identical_baselines_run_once_and_a_no_fault_scenario_is_its_own(tmp_path):
    none = Scenario("none", {k: v for k, v in RANDOM_KILL.items() if k != "faults"}, "n")
    kill = Scenario("kill", RANDOM_KILL, "k")
    stuck = Scenario("stuck", RANDOM_KILL | {"faults": [{"kind": "motor_stuck", "t": 1.0,
                                                         "agents": ["a0"]}]}, "s")  # fmt: skip
    planned = campaign.plan([none, kill, stuck], 1, tmp_path)
    assert [(p.run, p.baseline_run) for p in planned] == [
        ("none-s0", "none-s0"), ("kill-s0", "none-s0"), ("stuck-s0", "none-s0"),
    ]  # fmt: skip
    again = campaign.plan([none, Scenario("none2", none.doc, "n2")], 1, tmp_path)
    assert again[1].spec is None and again[1].baseline_run == "none-s0"


def test_the_clock_override_reaches_every_run_and_a_run_it_cannot_hold_says_which(tmp_path):
    link = Scenario(
        "link",
        {
            "agents": 4,
            "faults": [{"kind": "link_loss", "t": 1.0, "agents": ["a0"], "probability": 0.2}],
        },
        "link.toml",
    )
    kill = Scenario("kill", RANDOM_KILL | {"clock": "realtime"}, "k.toml")  # fmt: skip
    planned = campaign.plan([link, kill], 1, tmp_path, clock="lockstep")
    [bad] = [p for p in planned if p.error]
    assert bad.run == "link-s0" and bad.spec is None
    assert "link.toml" in bad.error and "fault link_loss: needs --clock realtime" in bad.error
    assert all(p.spec.clock == "lockstep" for p in planned if p.spec is not None)


# --- checks on one run -------------------------------------------------------------------------


def test_error_after_the_fault_and_the_time_to_recover_to_one_centimetre():
    st = states([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0], [1.0, 0.2, 0.05, 0.3, 0.02, 0.009, 0.004])
    assert campaign.max_error_after(st, 1.0) == 0.3
    assert campaign.recovery_time(st, 1.0) == pytest.approx(1.5)  # inside from t = 2.5 on
    assert campaign.recovery_time(st, 2.5) == 0.0  # never left the band
    assert campaign.recovery_time(st[:-2], 1.0) is None  # still outside at the end
    assert campaign.recovery_time(st, None) is None and campaign.max_error_after(st, None) is None


def test_forces_of_a_killed_agent_count_only_past_the_staleness_timeout():
    faults = [{"kind": "kill", "agents": ["a1"], "applied_t": 1.0, "asked_t": 1.0},
              {"kind": "freeze", "agents": ["a2"], "applied_t": 1.0, "asked_t": 1.0}]  # fmt: skip
    forces = [
        {"t": 1.04, "agent_id": "a1"},  # within 0.05 s: the plant may still hold it
        {"t": 1.06, "agent_id": "a1"},
        {"t": 2.00, "agent_id": "a1"},
        {"t": 2.00, "agent_id": "a0"},  # alive
        {"t": 2.00, "agent_id": "a2"},  # frozen and back: not dead
    ]
    assert campaign.forces_after_death(forces, faults, 0.05) == {"a1": 2}
    assert campaign.stale_timeout({"rate": 100.0, "stale_timeout": None}) == pytest.approx(0.05)
    assert campaign.stale_timeout({"rate": 100.0, "stale_timeout": 0.2}) == 0.2


def test_an_answer_computed_from_a_state_too_old_when_it_arrived_is_a_stale_answer_applied():
    forces = [  # timeout 0.05 s at 100 Hz: a state may be 0.05 + 2 ticks old on arrival
        {"t": 1.00, "agent_id": "a0", "age": 0.02, "held": 0.01},
        {"t": 1.10, "agent_id": "a0", "age": 0.09, "held": 0.04},  # 0.05 old on arrival: fine
        {"t": 1.00, "agent_id": "a2", "age": 0.08, "held": 0.0},  # 0.08 on arrival: stale
        {"t": 3.00, "agent_id": "a2", "age": 2.10, "held": 0.01},  # woke with a 2 s old answer
        {"t": 3.00, "agent_id": "a3"},  # a record without ages: not judged
    ]
    assert campaign.stale_answers_applied(forces, 0.05, 100.0) == {"a2": 2}


def realtime_summary(converged: bool, stable: bool | None, **kw) -> dict:
    verdicts = [] if stable is None else [
        {"t": 0.0, "stable": True, "sampled_stable": True},
        {"t": 1.0, "stable": stable, "sampled_stable": stable},
    ]  # fmt: skip
    return {
        "converged": converged,
        "settling_time": 2.0 if converged else None,
        "faults": [{"kind": "freeze", "agents": ["a1"], "duration": 2.0, "asked_t": 1.0,
                    "applied_t": 1.01, "noticed_t": 1.06}],
        "verdicts": verdicts,
        "rejections": {"bad_schema": 3},
        "formation": [{"agent_id": f"a{i}", "joins_at": None} for i in range(4)]
        + [{"agent_id": "j0", "joins_at": 2.0}],
        **kw,
    }  # fmt: skip


@pytest.mark.parametrize(
    ("converged", "stable", "flag"),
    [
        (True, True, None),
        (False, False, None),
        (True, False, "converged where the verdict said unstable"),
        (False, True, "did not converge where the verdict said stable"),
    ],
)
def test_a_run_whose_outcome_contradicts_the_last_verdict_is_flagged(converged, stable, flag):
    rec = record(states([0.0, 1.0, 2.0], [1.0, 0.1, 0.005]), scenario={"clock": "realtime"})
    c = campaign.check_run(realtime_summary(converged, stable), rec, {}, no_pid_alive)
    assert c["prediction"] == "verdict"
    assert c["prediction_agrees"] is (flag is None)
    assert c["flags"] == ([] if flag is None else [flag])
    assert c["detection_latency"] == pytest.approx(0.05)
    assert c["rejections"] == {"bad_schema": 3}
    assert c["share_lost"] == 0.25  # of the four starting agents, the joiner not counted
    assert c["fault_windows"] == [[1.01, 3.01]]


def test_no_verdict_no_prediction():
    c = campaign.check_run(realtime_summary(True, None), record(), {}, no_pid_alive)
    assert (c["prediction"], c["prediction_agrees"], c["flags"]) == ("none", None, [])


def test_processes_left_behind_and_a_record_without_its_summary_are_flagged():
    pids = {"plant": 11, "agent_host": None, "coordinator": None,
            "agents": {"a0": 12, "a1": 13}, "side": {"babbler-0": 14}}  # fmt: skip
    rec = record(summary={})
    incomplete = RunRecord(**{**rec.__dict__, "summary": None})
    c = campaign.check_run(realtime_summary(True, True), incomplete, pids, {13, 14}.__contains__)
    assert c["leftovers"] == [13, 14]
    assert "processes left behind: [13, 14]" in c["flags"]
    assert "record incomplete: no summary in it" in c["flags"]
    assert not campaign.check_run(realtime_summary(True, True), None, pids, no_pid_alive)[
        "record_complete"
    ]


def lockstep_scenario(tmp_path: Path) -> dict:
    spec = RunSpec(
        run="ref",
        agents=rim_agents([0.0, 90.0, 100.0, 220.0], 0.2),
        out_dir=tmp_path,
        clock="lockstep",
        f_max=3.0,
        duration=2.0,
        faults=(FaultWindow("kill", 0.5, ("a1",)),),
    )
    return spec.to_dict() | {"physics_dt": 0.01}


def test_a_lockstep_run_is_held_to_the_reference_trajectory(tmp_path):
    scenario = lockstep_scenario(tmp_path)
    ref = simulate_record(scenario, t_end=1.5)
    rows = np.arange(150)
    st = [{"t": float(ref.t[k]), "pose": ref.y[k, :3].tolist(),
           "error_norm": float(ref.error_norm[k])} for k in rows]  # fmt: skip
    summary = {"converged": False, "faults": [{"kind": "kill", "agents": ["a1"],
               "asked_t": 0.5, "applied_t": 0.5, "noticed_t": 0.5}]}  # fmt: skip
    same = campaign.check_run(summary, record(st, scenario=scenario), {}, no_pid_alive)
    assert same["prediction"] == "reference" and same["prediction_agrees"]
    assert same["prediction_detail"] <= 1e-12
    st[100]["pose"] = [st[100]["pose"][0] + 1e-5, *st[100]["pose"][1:]]
    off = campaign.check_run(summary, record(st, scenario=scenario), {}, no_pid_alive)
    assert not off["prediction_agrees"] and off["prediction_detail"] == pytest.approx(1e-5)
    assert any("differs from the reference by 1e-05" in f for f in off["flags"])


def test_the_reference_is_used_only_for_lockstep_runs_of_kinds_it_models():
    assert campaign.reference_applies({"clock": "lockstep", "faults": [{"kind": "kill"}]})
    assert campaign.reference_applies({"clock": "lockstep", "faults": []})
    assert not campaign.reference_applies({"clock": "realtime", "faults": [{"kind": "kill"}]})
    assert not campaign.reference_applies({"clock": "lockstep", "faults": [{"kind": "freeze"}]})


# --- aggregation --------------------------------------------------------------------------------


def result(run, scenario, kinds, converged, settling, recovery, n=4, share=0.25, **kw) -> dict:
    return {
        "run": run, "scenario": scenario, "seed": 0, "baseline": False, "baseline_run": "b",
        "n_agents": n, "status": "ok", "kinds": kinds, "share_lost": share,
        "converged": converged, "settling_time": settling, "recovery_time": recovery,
        "max_error_after_fault": 0.3, "detection_latency": 0.01, "forces_after_death": 0,
        "rejections": {"x": 1}, "prediction": "verdict", "prediction_agrees": True,
        "leftovers": [], "record_complete": True, "flags": [], **kw,
    }  # fmt: skip


RESULTS = [
    result("b", "none", "none", True, 2.0, None, share=0.0),
    result("k0", "kill", "kill", True, 2.5, 1.5),
    result("k1", "kill", "kill", True, 3.5, 2.5, rejections={"x": 2, "y": 1}),
    result("s0", "stuck", "motor_stuck", False, None, None, flags=["did not converge ..."]),
    result("s1", "stuck", "motor_stuck", True, 4.0, 3.0),
    {"run": "f0", "scenario": "stuck", "seed": 1, "baseline": False, "status": "failed",
     "error": "RuntimeError: the plant did not come up", "n_agents": 4},
]  # fmt: skip


def test_a_scenario_row_aggregates_its_runs_beside_its_baselines():
    rows = {r["scenario"]: r for r in campaign_report.aggregate(RESULTS)}
    kill, stuck = rows["kill"], rows["stuck"]
    assert (kill["finished"], kill["converged_share"]) == (2, 1.0)
    assert kill["settling_median"] == 3.0 and kill["settling_p90"] == pytest.approx(3.4)
    assert kill["baseline_settling_median"] == 2.0
    assert kill["rejections"] == {"x": 3, "y": 1}
    assert (stuck["runs"], stuck["finished"], stuck["failed"]) == (3, 2, 1)
    assert stuck["converged_share"] == 0.5 and stuck["flagged"] == 1
    assert stuck["recovered"] == 1 and stuck["recovery_median"] == 3.0


def test_the_answers_compare_kinds_at_equal_share_and_name_the_one_that_hurts_most():
    a = campaign_report.answers(RESULTS)
    assert a["kinds"] == ["kill", "motor_stuck"] and a["shares"] == [0.0, 0.25]
    assert a["by_share"]["kill"][0.0]["surviving"] == 1.0  # the no-fault runs
    assert a["by_share"]["motor_stuck"][0.25]["surviving"] == 0.5
    assert a["by_n"]["kill"][4]["recovery_median"] == 2.0
    assert a["worst"] == {0.25: "motor_stuck"}
    text = campaign_report.answers_markdown(a)
    assert "25% lost: **motor_stuck**" in text


def test_the_files_hold_every_run_and_the_report_names_the_flagged_and_failed_ones():
    rows = list(csv.DictReader(io.StringIO(campaign_report.csv_text(RESULTS))))
    assert [r["run"] for r in rows] == [r["run"] for r in RESULTS]
    assert rows[2]["rejections"] == '{"x": 2, "y": 1}'
    md = campaign_report.report_markdown(RESULTS, {"bad_input": ["x.toml: not valid TOML"]})
    assert "- bad input: x.toml: not valid TOML" in md
    assert "`s0`: did not converge ..." in md
    assert "`f0` failed: RuntimeError: the plant did not come up" in md
    table = campaign_report.text_table(
        campaign_report.TABLE_HEAD, campaign_report.table_rows(campaign_report.aggregate(RESULTS))
    )
    assert "2/3 (1 failed)" in table


def test_campaign_error_is_a_value_error():
    assert issubclass(CampaignError, ValueError)


# --- the runner, with a launcher that fails ------------------------------------------------------


class FailingLauncher:
    """Stands in for deploy.launcher.Launcher: its plant never comes up."""

    closed: list[str] = []

    def __init__(self, spec) -> None:
        self.spec = spec
        self.plant = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        FailingLauncher.closed.append(self.spec.run)

    def start(self) -> None:
        raise RuntimeError("the plant did not come up: plant exited with code 1")


def test_a_run_that_fails_says_which_and_why_and_the_others_still_run(tmp_path, monkeypatch):
    from deploy import faults_cmd

    monkeypatch.setattr(faults_cmd, "Launcher", FailingLauncher)
    FailingLauncher.closed = []
    sc = Scenario("k", RANDOM_KILL, "k.toml")
    planned = campaign.plan([sc], 2, tmp_path / "runs") + [
        campaign.PlannedRun("bad-s0", "bad", 0, False, None, error="bad.toml: not valid TOML")
    ]
    results, stopped = faults_cmd.execute(planned, 2, tmp_path, progress=False)
    assert stopped is None
    assert [r["status"] for r in results] == ["failed"] * 4 + ["bad input"]
    assert all("RuntimeError: the plant did not come up" in r["error"] for r in results[:4])
    assert sorted(FailingLauncher.closed) == sorted(p.run for p in planned[:4])
    lines = (tmp_path / faults_cmd.RESULTS_STREAM).read_text().splitlines()
    assert len(lines) == 4  # each run's line as it ended
