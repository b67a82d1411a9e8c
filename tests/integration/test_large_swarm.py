"""`eciton run --agents 256` as typed, on two CPUs: the run groups the agents itself and
scales the paper's gains down to ones its sampled loop holds, says each in one line, records
both, and its summary, record and plot come out usable."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.conftest import unique_run
from tests.integration.test_run_cli_signals import descendants, gone_within, kill_what_is_left

pytestmark = pytest.mark.timeout(180)

N = 256
WAIT = 150.0  # [s] bound on the run (about 20-40 s on a loaded 2-core machine)
# The CLI on two CPUs whatever the machine has (its children inherit the affinity), so the
# layout it chooses is the same everywhere: 256 agents 32 to a process.
ON_TWO_CPUS = (
    "import os, sys; os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:2]); "
    "from deploy.cli import main; sys.exit(main(sys.argv[1:]))"
)


def test_256_agents_as_typed_run_grouped_with_one_note(tmp_path: Path) -> None:
    run, out = unique_run("big"), tmp_path / "runs"
    cli = subprocess.Popen(
        [sys.executable, "-c", ON_TWO_CPUS, "run", "--agents", str(N), "--duration", "0.3",
         "--no-end-on-settle", "--run-name", run,
         "--out", str(out), "--json"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    seen: set[int] = set()
    try:
        stdout, stderr = cli.communicate(timeout=WAIT)
    finally:
        seen |= descendants(cli.pid) if cli.poll() is None else set()
        kill_what_is_left(cli, seen)
    err = stderr.decode()
    assert cli.returncode in (0, 1), err  # 1: not settled in 0.3 s, which is no failure
    notes = [line for line in err.splitlines() if "to a process" in line]
    assert len(notes) == 1, err
    assert "running them 32 to a process (8 processes)" in notes[0]
    assert "--agents-per-process 1" in notes[0]
    (gains,) = [line for line in err.splitlines() if "are too stiff for 256 agents" in line]
    assert "--kp 0.625 --kd 0.3125" in gains, err
    # the loop holds the gains it runs: no warning about them before the run
    assert "unstable as the firmware samples it" not in err, err
    assert "stays stable only up to" not in err, err
    summary = json.loads(stdout)
    assert len(summary["agents_seen"]) == N
    run_dir = out / run
    config = json.loads((run_dir / "config.json").read_text())
    assert config["scenario"]["agents_per_process"] == 32
    assert (config["scenario"]["kp"], config["scenario"]["kd"]) == (0.625, 0.3125)
    pids = json.loads((run_dir / "pids.json").read_text())
    assert len(pids["agents"]) == N and len(set(pids["agents"].values())) == 8
    gone_within(set(pids["agents"].values()) | {pids["plant"]}, 5.0)
    assert summary["record_bytes"] == (run_dir / "run.mcap").stat().st_size > 0
    assert Path(summary["plot"]).stat().st_size > 20_000
    assert summary["cold_start_s"] is not None
