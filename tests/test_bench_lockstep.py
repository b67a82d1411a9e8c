"""`eciton bench lockstep`: a tiny run through the CLI, and its table."""

from __future__ import annotations

import json

import pytest

from deploy.bench.floor import FIRMWARE_PROGRAM, echo_command
from deploy.bench.lockstep import Result, print_table
from deploy.cli import main


def test_tiny_bench_through_the_cli_with_floor_and_cpus_kept_awake(tmp_path, capsys):
    rc = main(
        ["bench", "lockstep", "--agents", "1,4", "--seconds", "0.5", "--floor",
         "--keep-cpus-awake", "--json", "--out", str(tmp_path / "runs")]
    )  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    one, four = out["results"]
    assert (one["agents"], four["agents"]) == (1, 4)
    for r in (one, four):
        assert r["sim_time"] == pytest.approx(0.5, abs=0.011), r
        assert r["barrier_timeouts"] == 0, r
        for key in ("real_time_factor", "floor_real_time_factor", "awake_real_time_factor"):
            assert r[key] is not None and r[key] > 0, (key, r)
        assert 0.0 <= r["steal_pct"] <= 100.0, r
    assert one["target"] is None and one["meets_target"] is None
    assert four["target"] == 20.0 and four["meets_target"] is (four["real_time_factor"] >= 20.0)
    assert four["floor_meets_target"] is (four["floor_real_time_factor"] >= 20.0)
    assert one["floor_meets_target"] is None  # no target at N = 1
    before, after = out["hot_agent_tick_us"]  # the machine's speed, read around the runs
    assert 0 < before < 10_000 and 0 < after < 10_000


def test_grouped_run_with_its_grouped_floor_and_the_plant_s_cost(tmp_path, capsys):
    """K agents to a process, and the bare barrier's echo agents (and, for the firmware floor,
    the firmware) K to a process too; the plant's CPU per answer and per step from its own
    counters."""
    rc = main(
        ["bench", "lockstep", "--agents", "4", "--agents-per-process", "2", "--seconds", "0.5",
         "--floor", "--firmware-floor", "--json", "--out", str(tmp_path / "runs")]
    )  # fmt: skip
    assert rc == 0
    (r,) = json.loads(capsys.readouterr().out)["results"]
    assert r["agents_per_process"] == 2 and r["target"] is None
    assert r["floor_real_time_factor"] > 0 and r["barrier_timeouts"] == 0
    assert r["floor_share"] == r["real_time_factor"] / r["floor_real_time_factor"]
    fw = r["firmware_floor_real_time_factor"]  # the firmware answered every bare tick
    assert fw > 0 and r["firmware_floor_share"] == fw / r["floor_real_time_factor"]
    assert r["plant_cpu_us_per_force"] > 0 and r["plant_cpu_us_per_step"] > 0
    assert 0 < r["plant_cpu_pct"] < 100 * 2  # (the plant's threads on at most 2 CPUs here)


def test_table_keeps_its_columns_when_a_figure_is_missing(capsys):
    def result(floor: float | None, awake: float | None, steal: float | None) -> Result:
        cost = {} if floor is None else {"plant_cpu_us_per_force": 8.5, "plant_cpu_pct": 41.0}
        fw = {} if floor is None else {"firmware_floor_real_time_factor": 16.2}
        return Result(
            4, 12.5, 1250.0, 10.0, 0.8, 0, 1.1, 20.0, floor, 1, awake, steal, **cost, **fw
        )

    print_table([result(18.0, 16.0, 21.5), result(None, None, None)], seconds=10.0)
    lines = capsys.readouterr().out.splitlines()
    header = next(line for line in lines if line.lstrip().startswith("N "))
    rows = [line for line in lines if line.lstrip().startswith("4 ")]
    assert len(rows) == 2
    assert "bare bus RTF" in header and "RTF awake" in header and "steal %" in header
    assert "bare + firmware RTF" in header and header.count("of bare %") == 2
    assert [len(row) for row in rows] == [len(header)] * 2, "\n".join([header, *rows])
    assert "21.5" in rows[0] and "n/a" not in rows[0]
    # 12.5 of the bare bus's 18.0 is 69 %; the firmware's 16.2 of it, 90 %
    assert rows[0].split()[8:12] == ["18.00", "69", "16.20", "90"]
    assert rows[1].count("n/a") == 8


def test_the_firmware_floor_runs_the_firmware_with_the_echo_agents_options():
    echo = echo_command("r", "tcp/127.0.0.1:7447", ["a0", "a1"])
    firmware = echo_command("r", "tcp/127.0.0.1:7447", ["a0", "a1"], FIRMWARE_PROGRAM)
    assert echo[1:3] == ["-m", "deploy.bench.echo_agent"] and firmware[1:3] == ["-m", "agent_fw"]
    assert firmware[3:] == echo[3:]


def test_the_firmware_floor_is_measured_beside_the_bare_bus_only(capsys):
    assert main(["bench", "lockstep", "--agents", "4", "--firmware-floor"]) == 2
    assert "--firmware-floor is measured beside --floor" in capsys.readouterr().err


def test_seconds_must_be_positive(capsys):
    assert main(["bench", "lockstep", "--seconds", "0"]) == 2
    assert "--seconds must be > 0" in capsys.readouterr().err


def test_targets_say_whether_the_bare_bus_met_them_too(capsys):
    def result(n: int, rtf: float, floor: float | None) -> Result:
        return Result(n, rtf, rtf * 100, 10.0, 10.0 / rtf, 0, 1.0, {4: 20.0, 64: 2.0}[n], floor)

    print_table([result(4, 12.5, 25.0), result(64, 0.6, 0.8)], seconds=10.0)
    out = capsys.readouterr().out
    assert "MISS  N=4: >= 20x real time: 12.50x (bare bus: 25.00x, PASS)" in out
    assert "MISS  N=64: >= 2x real time: 0.60x (bare bus: 0.80x, MISS)" in out
    assert "the transport alone misses it on this machine" in out
    print_table([result(4, 21.0, 25.0)], seconds=10.0)
    out = capsys.readouterr().out
    assert "PASS  N=4: >= 20x real time: 21.00x (bare bus: 25.00x, PASS)" in out
    assert "transport alone misses" not in out  # the bare bus met every target
    print_table([result(4, 12.5, None)], seconds=10.0)
    assert "beside the bare bus" not in capsys.readouterr().out  # no --floor: no such lines


def test_gains_are_the_paper_s_up_to_4_agents_and_scaled_beyond():
    from deploy.bench.lockstep import bench_gains

    assert bench_gains(1) == bench_gains(4) == (10.0, 5.0)
    assert bench_gains(256) == (10.0 * 4 / 256, 5.0 * 4 / 256)
