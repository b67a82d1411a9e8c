"""`eciton show NAME` / `eciton plot NAME`: a run found by the name `eciton run` printed."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import pytest

from plant.record import RunRecorder, nearest_runs, resolve_record_path, run_names
from plant.record_cli import register

STATE = {"seq": 0, "t": 0.0, "pose": [0.0, 0.0, 0.0], "velocity": [0.0, 0.0, 0.0], "e": [1.0] * 3}
STATE |= {"e_dot": [0.0, 0.0, 0.0], "error_norm": 1.7, "agents_alive": 1}


def make_run(runs: Path, name: str, age: float = 0.0) -> Path:
    record = runs / name / "run.mcap"
    with RunRecorder(record, {"run": name}) as rec:
        rec.state(STATE)
        rec.summary({"final_error": 1.7, "converged": False})
    then = time.time() - age
    os.utime(record, (then, then))
    return record


def cli(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="eciton")
    register(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(list(argv))


def test_show_takes_the_run_name_under_runs_dir(tmp_path: Path, capsys) -> None:
    make_run(tmp_path / "out", "run-20261223-101500")
    args = cli("show", "run-20261223-101500", "--runs-dir", str(tmp_path / "out"))
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert f"run            {tmp_path / 'out' / 'run-20261223-101500' / 'run.mcap'}" in out


def test_show_takes_the_run_name_under_the_default_runs(tmp_path: Path, monkeypatch, capsys):
    make_run(tmp_path / "runs", "fig3")
    monkeypatch.chdir(tmp_path)
    args = cli("show", "fig3", "--json")
    assert args.func(args) == 0
    assert '"final_error": 1.7' in capsys.readouterr().out


def test_a_name_not_found_is_a_clear_error_naming_the_nearest_runs(tmp_path: Path, capsys):
    runs = tmp_path / "runs"
    make_run(runs, "run-20261223-101500", age=30)
    make_run(runs, "run-20261223-101502", age=20)
    make_run(runs, "kill-two", age=10)
    (runs / "empty-dir").mkdir()
    args = cli("show", "run-20261223-1015", "--runs-dir", str(runs))
    assert args.func(args) == 1
    err = capsys.readouterr().err
    assert err.startswith("eciton show: run-20261223-1015: no such run")
    assert "did you mean: run-20261223-101502, run-20261223-101500?" in err
    assert "kill-two" not in err and "empty-dir" not in err
    args = cli("plot", "kill-tow", "--runs-dir", str(runs))
    assert args.func(args) == 1
    assert "did you mean: kill-two?" in capsys.readouterr().err


def test_a_name_like_none_lists_the_newest_runs(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    for k in range(7):
        make_run(runs, f"r{k}", age=100 - k)
    assert run_names(runs) == ["r6", "r5", "r4", "r3", "r2", "r1", "r0"]
    with pytest.raises(FileNotFoundError) as exc:
        resolve_record_path("zzzzzz", runs)
    assert str(exc.value).endswith("the newest runs there: r6, r5, r4, r3, r2 (and 2 more)")


def test_a_missing_or_empty_runs_dir_is_said(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resolve_record_path("x", tmp_path / "nowhere")
    (tmp_path / "runs").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no recorded run"):
        resolve_record_path("x", tmp_path / "runs")


def test_nearest_runs_prefers_a_shared_start_then_likeness() -> None:
    names = ["fig3-a", "fig3-b", "kill-two", "freeze-a3"]
    assert nearest_runs("fig3", names) == ["fig3-a", "fig3-b"]
    assert nearest_runs("freeze-a4", names) == ["freeze-a3"]
    assert nearest_runs("qqq", names) == []
