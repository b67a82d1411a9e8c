"""`eciton faults` for real: a tiny campaign of two short lockstep scenarios, two runs side by
side, every run checked and reported; and Ctrl-C in the middle of a campaign, which leaves no
process behind and keeps the runs that had finished."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.integration.conftest import pid_alive
from tests.integration.test_run_cli_signals import descendants, gone_within
from tests.processes import await_exit

pytestmark = pytest.mark.timeout(150)

WAIT = 60.0  # [s] bound on every wait
STOP_BOUND = 30.0  # [s] from SIGINT until every process of the campaign is gone

KILL = """# a1 of four dies at 0.5 s
agents = 4
clock = "lockstep"
duration = DURATION
[[faults]]
kind = "kill"
t = 0.5
agents = ["a1"]
"""
STUCK = """# one of four random agents' motor jams for 0.5 s
random = 4
clock = "lockstep"
f_max = 3.0
duration = 2.0
[[faults]]
kind = "motor_stuck"
t = 0.5
fraction = 0.25
duration = 0.5
"""
LONG = """# runs far longer than the test: in real time for a minute
agents = 4
clock = "realtime"
duration = 60.0
end_on_settle = false
[[faults]]
kind = "kill"
t = 30.0
agents = ["a1"]
"""


def campaign(out: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "faults", *args, "--out", str(out)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        process_group=0,  # a shell job of its own: SIGINT reaches it, not the test
    )


def all_pids(out: Path) -> set[int]:
    found: set[int] = set()
    for path in (out / "runs").glob("*/pids.json"):
        d = json.loads(path.read_text())
        for v in d.values():
            found |= set(v.values()) if isinstance(v, dict) else {v} if v else set()
    return found


def test_a_tiny_campaign_runs_checks_and_reports_every_run_and_names_a_bad_file(tmp_path):
    (tmp_path / "kill.toml").write_text(KILL.replace("DURATION", "3.0"))
    (tmp_path / "stuck.toml").write_text(STUCK)
    (tmp_path / "bad.toml").write_text("agents = 4\n[[faults]]\nkind = 'melt'\nt = 1\n")
    out = tmp_path / "out"
    files = [str(tmp_path / n) for n in ("kill.toml", "stuck.toml", "bad.toml")]
    proc = campaign(out, *files, "--seeds", "1", "--jobs", "2", "--json")
    try:
        stdout, stderr = proc.communicate(timeout=WAIT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, stderr[-3000:]  # the bad file; the rest ran
    assert "bad.toml: faults[0].kind: unknown fault kind 'melt'" in stderr
    doc = json.loads(stdout.splitlines()[-1])
    runs = {r["run"]: r for r in doc["runs"]}
    assert set(runs) == {"kill-s0-base", "kill-s0", "stuck-s0-base", "stuck-s0"}
    for r in runs.values():
        assert r["status"] == "ok", r
        assert r["prediction"] == "reference" and r["prediction_agrees"], r
        assert r["leftovers"] == [] and r["record_complete"] and r["flags"] == []
    kill = runs["kill-s0"]
    assert kill["baseline_run"] == "kill-s0-base" and kill["share_lost"] == 0.25
    assert kill["fault_t"] == pytest.approx(0.5) and kill["detection_latency"] is not None
    assert kill["forces_after_death"] == 0 and kill["max_error_after_fault"] > 0.01
    assert runs["stuck-s0"]["kinds"] == "motor_stuck"
    rows = {r["scenario"]: r for r in doc["scenarios"]}
    assert rows["kill"]["finished"] == 1 and rows["kill"]["baseline_settling_median"] is not None
    assert doc["meta"]["bad_input"] and "bad.toml" in doc["meta"]["bad_input"][0]
    for name in ("results.csv", "results.json", "report.md", "plots/kill.png",
                 "plots/stuck.png", "plots/settling_vs_share.png"):  # fmt: skip
        assert (out / name).is_file(), name
    assert "bad input:" in (out / "report.md").read_text()
    left = sorted(p for p in all_pids(out) if pid_alive(p))
    assert not left, f"processes left behind: {left}"


def test_ctrl_c_mid_campaign_leaves_no_process_and_keeps_the_finished_runs(tmp_path):
    (tmp_path / "quick.toml").write_text(KILL.replace("DURATION", "1.5"))
    (tmp_path / "long.toml").write_text(LONG)
    out = tmp_path / "out"
    files = [str(tmp_path / "quick.toml"), str(tmp_path / "long.toml")]
    proc = campaign(out, *files, "--seeds", "1", "--jobs", "1", "--no-plots")
    seen: set[int] = set()
    try:
        stream = out / "results.jsonl"
        long_pids = out / "runs" / "long-s0-base" / "pids.json"
        deadline = time.monotonic() + WAIT
        # Nothing announces a finished run but its line in results.jsonl: look, bounded.
        while not (stream.exists() and stream.read_text().strip() and long_pids.exists()):
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            if time.monotonic() > deadline:
                pytest.fail(f"no finished run and no long run within {WAIT:g} s")
            time.sleep(0.05)
        seen = descendants(proc.pid)
        assert seen, "the long run has no process"
        os.kill(proc.pid, signal.SIGINT)
        if not await_exit(proc.pid, STOP_BOUND):
            proc.terminate()
            pytest.fail(f"the campaign did not stop: {proc.communicate(timeout=WAIT)[1][-3000:]}")
        _, stderr = proc.communicate(timeout=WAIT)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, stderr[-3000:]
    gone_within(seen | all_pids(out), 5.0)
    doc = json.loads((out / "results.json").read_text())
    assert doc["meta"]["interrupted"]
    status = {r["run"]: r["status"] for r in doc["runs"]}
    assert status["quick-s0-base"] == "ok"
    assert status["long-s0-base"] == "interrupted" and status["long-s0"] == "interrupted"
    assert "Interrupted" in (out / "report.md").read_text()
    finished = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert finished[0]["run"] == "quick-s0-base" and finished[0]["record_complete"]
