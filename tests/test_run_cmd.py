"""`eciton run` options that need no processes: the run spec and the crowding hint."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import pytest

from deploy import run_cmd


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    run_cmd.register(p.add_subparsers())
    return p.parse_args(["run", *argv])


def test_agents_per_process_reaches_the_run_spec() -> None:
    spec = run_cmd.spec_from_args(parse("--agents", "8", "--agents-per-process", "4"))
    assert (len(spec.agents), spec.agents_per_process) == (8, 4)
    assert run_cmd.spec_from_args(parse()).agents_per_process == 1


@pytest.mark.parametrize("bad", ["0", "-2", "two"])
def test_agents_per_process_must_be_a_positive_integer(
    bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        parse("--agents-per-process", bad)
    assert exc.value.code == 2
    assert "--agents-per-process" in capsys.readouterr().err


def test_a_crowded_real_time_run_suggests_sharing_processes() -> None:
    crowded = run_cmd.spec_from_args(parse("--agents", "64", "--agents-per-process", "1"))
    note = run_cmd.crowding_note(crowded, cpus=2)
    assert note is not None and "64 agent processes on 2 CPUs" in note
    assert "--agents-per-process 32" in note and "--rt-priority 10" in note
    already = run_cmd.crowding_note(replace(crowded, rt_priority=10), cpus=2)
    assert already is not None and "--rt-priority" not in already
    assert run_cmd.crowding_note(crowded, cpus=8) is None
    assert run_cmd.crowding_note(replace(crowded, clock="lockstep"), cpus=2) is None
    assert run_cmd.crowding_note(replace(crowded, agents_per_process=8), cpus=2) is None
    fits = run_cmd.spec_from_args(parse("--agents", "32", "--agents-per-process", "1"))
    assert run_cmd.crowding_note(fits, cpus=2) is None
    slow = run_cmd.spec_from_args(parse("--agents", "64", "--agents-per-process", "1"))
    assert run_cmd.crowding_note(replace(slow, rate=50.0), cpus=2) is None  # budget 64 at 50 Hz


def test_run_spec_checks_agents_per_process() -> None:
    spec = run_cmd.spec_from_args(parse("--agents", "4"))
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError, match="agents_per_process"):
            replace(spec, agents_per_process=bad)
    with pytest.raises(ValueError, match="one agent per process"):
        replace(spec, agents_per_process=2, agent_program="tests.integration.foreign_agent")
    echo = replace(spec, agents_per_process=2, agent_program="deploy.bench.echo_agent")
    assert echo.agents_per_process == 2  # the echo agent runs groups as the firmware does


def test_controller_reaches_the_run_spec(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_cmd.spec_from_args(parse()).controller == "decentralized"
    assert run_cmd.spec_from_args(parse("--controller", "centralized")).controller == "centralized"
    with pytest.raises(SystemExit):
        parse("--controller", "telepathic")
    assert "invalid choice" in capsys.readouterr().err


def test_keep_cpus_awake_is_a_bench_option_not_a_run_option(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        parse("--keep-cpus-awake")
    assert "unrecognized arguments: --keep-cpus-awake" in capsys.readouterr().err
    assert not hasattr(run_cmd.spec_from_args(parse()), "keep_cpus_awake")


def test_a_real_time_plant_that_fell_behind_is_reported() -> None:
    spec = run_cmd.spec_from_args(parse("--agents", "64", "--agents-per-process", "1"))
    note = run_cmd.behind_note(spec, {"real_time_factor": 0.146, "plant_stalls": 56})
    assert note is not None and "0.15x real time" in note and "--agents-per-process" in note
    assert run_cmd.behind_note(spec, {"real_time_factor": 0.999, "plant_stalls": 0}) is None
    assert run_cmd.behind_note(spec, {"real_time_factor": None}) is None
    lockstep = replace(spec, clock="lockstep")
    assert run_cmd.behind_note(lockstep, {"real_time_factor": 0.5, "plant_stalls": 0}) is None
    grouped = replace(spec, agents_per_process=8)
    assert "--agents-per-process" not in run_cmd.behind_note(grouped, {"real_time_factor": 0.5})


def test_a_plant_stopped_by_its_own_plant_freeze_fault_is_not_called_overloaded() -> None:
    frozen = run_cmd.spec_from_args(parse("--fault", "plant_freeze:@2,duration=3"))
    # 10 s of sim in 13 s of wall, 3 of them stopped on purpose: the plant kept up
    assert run_cmd.behind_note(frozen, {"real_time_factor": 10 / 13, "wall_time": 13.0}) is None
    # 5 s of sim in 13 s, 3 stopped: 0.5x real time in the 10 s it ran
    note = run_cmd.behind_note(frozen, {"real_time_factor": 5 / 13, "wall_time": 13.0})
    assert note is not None and "0.50x real time" in note


def test_a_run_that_lost_cpu_time_to_the_vms_host_says_so() -> None:
    note = run_cmd.steal_note({"host_steal_pct": 21.4})
    assert note is not None and "took 21 % of its CPU time" in note
    assert run_cmd.steal_note({"host_steal_pct": 2.0}) is None  # the usual few percent: quiet
    assert run_cmd.steal_note({"host_steal_pct": None}) is None  # no /proc/stat figure
    assert run_cmd.steal_note({}) is None


def test_a_formation_that_cannot_settle_is_warned_about_before_the_run() -> None:
    assert run_cmd.formation_note(run_cmd.spec_from_args(parse())) is None  # Fig. 3
    assert run_cmd.formation_note(run_cmd.spec_from_args(parse("--agents", "3"))) is None
    same_point = run_cmd.spec_from_args(parse("--angles", "0,0"))
    note = run_cmd.formation_note(same_point)
    assert note is not None and "unstable under the decentralized law" in note
    assert "a0, a1" in note and "--duration (30 s)" in note
    alone = run_cmd.spec_from_args(parse("--agents", "1"))
    assert "unstable" in run_cmd.formation_note(alone)
    central = replace(same_point, controller="centralized")
    assert "rank < 3" in run_cmd.formation_note(central)
    assert (
        run_cmd.formation_note(replace(central, agents=run_cmd.spec_from_args(parse()).agents))
        is None
    )


def test_gains_the_firmware_rate_cannot_hold_are_warned_about_with_gains_that_can() -> None:
    # 32 agents on a circle: stable in continuous time and in lockstep (no delay), but the
    # paper's gains tolerate less control delay than real-time firmware has (2 periods).
    realtime = run_cmd.spec_from_args(parse("--agents", "32", "--kp", "10", "--kd", "5"))
    note = run_cmd.formation_note(realtime)
    assert note is not None and "stays stable only up to" in note and "32 agents" in note
    words = note.split()
    kp, kd = float(words[words.index("--kp") + 1]), float(words[words.index("--kd") + 1])
    assert kd / kp == pytest.approx(0.5) and kp < 10.0
    suggested = replace(realtime, kp=kp, kd=kd)
    assert run_cmd.formation_note(suggested) is None
    assert run_cmd.formation_note(replace(realtime, clock="lockstep")) is None
    stiff = replace(realtime, clock="lockstep", kd=40.0)
    note = run_cmd.formation_note(stiff)
    assert note is not None and "unstable as the firmware samples it" in note
    assert run_cmd.formation_note(replace(realtime, rate=1000.0)) is None  # a faster firmware


def test_a_diverged_real_time_run_is_explained_by_its_control_delay() -> None:
    # the paper's gains tolerate 15.3 ms at 100 Hz
    spec = run_cmd.spec_from_args(parse("--agents", "32", "--kp", "10", "--kd", "5"))
    diverged = {**summary_of("realtime"), "end_reason": "diverged", "converged": False}
    note = run_cmd.diverged_note(spec, {**diverged, "control_delay_p99_ms": 26.75})
    assert note is not None and "tolerates 15.3 ms" in note and "p99 was 26.8 ms" in note
    assert run_cmd.diverged_note(spec, {**diverged, "control_delay_p99_ms": 9.0}) is None
    assert (
        run_cmd.diverged_note(spec, {**summary_of("realtime"), "control_delay_p99_ms": 26.75})
        is None
    )
    lockstep = replace(spec, clock="lockstep")
    assert run_cmd.diverged_note(lockstep, {**diverged, "control_delay_p99_ms": 26.75}) is None


def summary_of(clock: str) -> dict:
    return {
        "run": "r", "clock": clock, "end_reason": "settled", "sim_time": 3.3, "wall_time": 0.2,
        "real_time_factor": 16.5, "settling_time": 2.3, "converged": True, "final_error": 1e-3,
        "agents_seen": ["a0", "a1"], "agents_dropped": [], "latency_p50_ms": 0.5,
        "latency_p99_ms": 1.0, "control_delay_p50_ms": 0.6, "control_delay_p99_ms": 1.1,
        "fresh_tick_share": 1.0, "agent_overruns": 0, "agent_ticks": 660, "plant_stalls": 0,
        "barrier_timeouts": 2, "late_answers": 1, "duplicate_answers": 0, "cold_start_s": 1.0,
        "rejections": {}, "record": "runs/r/run.mcap",
    }  # fmt: skip


def test_the_summary_shows_the_barrier_figures_in_lockstep_only(
    capsys: pytest.CaptureFixture[str],
) -> None:
    run_cmd.print_summary(summary_of("lockstep"))
    lockstep = capsys.readouterr().out
    assert "barrier timeouts: 2, late answers: 1, duplicate answers: 0" in lockstep
    run_cmd.print_summary(summary_of("realtime"))
    realtime = capsys.readouterr().out
    assert "barrier" not in realtime and "plant stalls: 0" in realtime


def cli_exit(tmp_path, *argv: str) -> int:
    """`eciton run ARGV` through the CLI's entry point: its exit code (argparse's too)."""
    from deploy import cli

    try:
        return cli.main(["run", "--no-plot", "--out", str(tmp_path / "runs"), *argv])
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--kill", "a0@-1"], "fault kill a0@-1: the time must be within 0-30 s"),
        (["--kill", "a1@50"], "fault kill a1@50: the time must be within 0-30 s (--duration 30)"),
        (["--kill", "a1@5", "--duration", "4"], "within 0-4 s (--duration 4)"),
        (["--kill", "a9@1"], "the run has no agent 'a9' (its agents: a0, a1, a2, a3)"),
        (["--kill", "a0@x"], "--kill a0@x: the time 'x' is not a number"),
        (["--kill", "a0"], "--kill must look like ID@T, got 'a0'"),
        (["--join", "400@1"], "--join 400@1: the angle 400 deg is outside [0, 360) deg"),
        (["--join=-1@1"], "the angle -1 deg is outside [0, 360) deg"),
        (["--join", "abc@1"], "--join abc@1: the angle 'abc' is not a number of degrees"),
        (["--join", "90@40"], "--join j0@40: the time must be within 0-30 s"),
        (["--join", "90@5", "--kill", "j0@2"], "fault kill j0@2: j0 joins only at t = 5 s"),
        (["--rate", "1e9"], "--rate 1e+09 Hz is outside 1-1000 Hz"),
        (["--rate", "0.5"], "--rate 0.5 Hz is outside 1-1000 Hz"),
        (["--physics-dt", "1e-9"], "--physics-dt 1e-09 s is outside 1e-05 s to one tick"),
        (["--physics-dt", "0.02"], "outside 1e-05 s to one tick (0.01 s at --rate 100)"),
        (["--kp", "-10"], "--kp (the gain K_p) must be > 0, got -10.0"),
        (["--kp", "nan"], "--kp (the gain K_p) must be a finite number, got nan"),
        (["--kd", "0"], "--kd (the gain K_d) must be > 0, got 0.0"),
        (["--duration", "0"], "argument --duration: expected a positive number, got '0'"),
        (["--duration", "-5"], "argument --duration: expected a positive number, got '-5'"),
        (["--fmax", "0"], "argument --fmax: expected a positive number, got '0'"),
        (["--noise", "-0.1"], "argument --noise: expected a number >= 0, got '-0.1'"),
    ],
)
def test_bad_input_is_refused_before_anything_starts(
    tmp_path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    assert cli_exit(tmp_path, *argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # no run directory: nothing was started


@pytest.mark.parametrize(
    "argv",
    [
        ["--kill", "a0@0", "--kill", "a3@30"],  # the ends of the duration are inside it
        ["--join", "0@1", "--join", "359.5@2", "--kill", "j1@3"],  # joined agents are j0, j1
        ["--rate", "1", "--physics-dt", "1"],
        ["--rate", "1000", "--physics-dt", "1e-5"],
    ],
)
def test_input_at_the_limits_is_accepted(argv: list[str]) -> None:
    spec = run_cmd.spec_from_args(parse(*argv))
    assert spec.faults or spec.joins or spec.physics_dt is not None


def test_run_spec_checks_its_limits_for_every_caller(tmp_path) -> None:
    """Benches and `eciton compare` build a RunSpec directly: the same limits hold there."""
    from agent_fw.faults import FaultWindow
    from deploy.run_spec import RunSpec, RunSpecError, rim_agents

    base = RunSpec(run="r", agents=rim_agents([0.0, 90.0, 200.0], 0.2), out_dir=tmp_path)
    for field, bad, says in [
        ("rate", 2000.0, "--rate 2000 Hz"),
        ("kp", -10.0, "--kp (the gain K_p) must be > 0, got -10.0"),
        ("duration", 0.0, "--duration must be > 0"),
        ("f_max", 0.0, "--fmax must be > 0"),
        ("noise", -1.0, "--noise must be >= 0"),
        ("physics_dt", 1e-9, "--physics-dt 1e-09 s"),
        ("faults", (FaultWindow("kill", 31.0, ("a0",)),), "within 0-30 s"),
        ("faults", (FaultWindow("kill", 1.0, ("a7",)),), "no agent 'a7'"),
    ]:
        with pytest.raises(RunSpecError) as exc:
            replace(base, **{field: bad})
        assert says in str(exc.value)


# --- the layout `eciton run` chooses when not told (deploy/layout.py) ------------------------


def layout(*argv: str, cpus: int = 2) -> tuple[int, str | None]:
    """(agents per process, the line saying how the run grouped them, or None)."""
    spec, notes = run_cmd.spec_and_notes(parse(*argv), cpus=cpus)
    grouped = [n for n in notes if "to a process" in n]
    return spec.agents_per_process, grouped[0] if grouped else None


def test_a_small_swarm_keeps_one_process_per_agent() -> None:
    for argv in ((), ("--agents", "4"), ("--agents", "32")):
        assert layout(*argv) == (1, None)
    assert layout("--agents", "33")[0] > 1


def test_a_large_swarm_is_grouped_with_one_line_that_says_how_to_undo_it() -> None:
    spec, notes = run_cmd.spec_and_notes(parse("--agents", "256"), cpus=2)
    assert spec.agents_per_process == 32 and len(spec.agent_processes()) == 8
    note = notes[0]  # the layout first, then the gains
    assert "\n" not in note
    assert "256 agents" in note and "32 to a process (8 processes)" in note
    assert "--agents-per-process 1" in note
    # each process costs a round trip per tick in lockstep too
    k, note = layout("--agents", "256", "--clock", "lockstep")
    assert k == 32 and note is not None
    # the budget follows the cores and the rate
    assert layout("--agents", "256", cpus=16)[1] is None
    assert layout("--agents", "64")[0] > 1
    assert layout("--agents", "64", "--rate", "50") == (1, None)  # 2 cores wake 64 at 50 Hz


def test_an_explicit_agents_per_process_is_always_obeyed(tmp_path) -> None:
    for k in ("1", "4", "64"):
        assert layout("--agents", "256", "--agents-per-process", k) == (int(k), None)
    scenario = tmp_path / "big.toml"
    scenario.write_text("agents = 256\nagents_per_process = 1\n")
    spec = run_cmd.spec_from_args(parse(str(scenario)), cpus=2)
    assert (len(spec.agents), spec.agents_per_process) == (256, 1)
    assert layout(str(scenario)) == (1, None)
    scenario.write_text("agents = 256\n")  # a file that does not say is laid out like a flag
    k, note = layout(str(scenario))
    assert k == 32 and note is not None


def test_gains_nobody_gave_are_the_paper_s_scaled_down_until_the_sampled_loop_holds() -> None:
    spec, notes = run_cmd.spec_and_notes(parse("--agents", "256"), cpus=2)
    assert (spec.kp, spec.kd) == (10.0 / 16, 5.0 / 16)
    (note,) = [n for n in notes if "--kp" in n]  # the layout's line, then this one
    assert "K_p = 10, K_d = 5 are too stiff for 256 agents" in note
    assert "--kp 0.625 --kd 0.3125 (the paper's gains times 0.0625)" in note
    assert run_cmd.formation_note(spec) is None  # the loop holds them ...
    twice = replace(spec, kp=2 * spec.kp, kd=2 * spec.kd)
    assert run_cmd.formation_note(twice) is not None  # ... and no larger scale
    assert run_cmd.spec_from_args(parse("--agents", "32")).kp == 5.0  # half is enough there
    # without a control delay (lockstep) larger gains hold
    lockstep = run_cmd.spec_from_args(parse("--agents", "256", "--clock", "lockstep"), cpus=2)
    assert (lockstep.kp, lockstep.kd) == (2.5, 1.25)
    # the paper's where they hold, and every other controller as it is
    small, notes = run_cmd.spec_and_notes(parse("--agents", "4"))
    assert (small.kp, small.kd, notes) == (10.0, 5.0, [])
    for controller in ("centralized", "adaptive"):
        other = run_cmd.spec_from_args(parse("--agents", "256", "--controller", controller))
        assert (other.kp, other.kd) == (10.0, 5.0)


def test_gains_given_anywhere_are_run_as_given(tmp_path) -> None:
    for given in (("--kp", "10"), ("--kd", "5"), ("--kp", "10", "--kd", "5")):
        spec, notes = run_cmd.spec_and_notes(parse("--agents", "256", *given), cpus=2)
        assert (spec.kp, spec.kd) == (10.0, 5.0) and not [n for n in notes if "--kp" in n]
        assert "unstable as the firmware samples it" in run_cmd.formation_note(spec)
    scenario = tmp_path / "stiff.toml"
    scenario.write_text("agents = 256\nkp = 10.0\n")
    assert run_cmd.spec_from_args(parse(str(scenario)), cpus=2).kp == 10.0
    # a replay runs the gains its run chose, recorded in its configuration
    from deploy.launcher import Launcher

    spec = run_cmd.spec_from_args(
        parse("--agents", "256", "--out", str(tmp_path), "--run-name", "scaled"), cpus=2
    )
    config = Launcher(spec).run_configuration()
    assert (config["scenario"]["kp"], config["scenario"]["kd"]) == (0.625, 0.3125)
    spec.run_dir.mkdir(parents=True)
    (spec.run_dir / "config.json").write_text(json.dumps(config))
    again, notes = run_cmd.spec_and_notes(parse("--replay", "scaled", "--out", str(tmp_path)))
    assert (again.kp, again.kd, notes) == (0.625, 0.3125, [])


def test_the_chosen_layout_is_in_the_config_and_a_replay_keeps_it(tmp_path) -> None:
    from deploy.launcher import Launcher

    spec, _ = run_cmd.spec_and_notes(
        parse("--agents", "256", "--out", str(tmp_path), "--run-name", "big"), cpus=2
    )
    config = Launcher(spec).run_configuration()
    assert config["scenario"]["agents_per_process"] == 32
    spec.run_dir.mkdir(parents=True)
    (spec.run_dir / "config.json").write_text(json.dumps(config))
    # replayed on a machine with more cores, the recorded layout still holds
    again, notes = run_cmd.spec_and_notes(parse("--replay", "big", "--out", str(tmp_path)), cpus=64)
    assert (again.agents_per_process, notes) == (32, [])
