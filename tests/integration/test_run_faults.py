"""Injected faults as `eciton run --json` reports them: asked, sent and noticed, on the tick.

In lockstep the launcher's monitor follows every tick's state and sends the fault on the first
tick at or past its time, so the signal goes out at exactly that sim time in every repeat, and
the plant, which cannot close the next tick without the dead agent's answer, sees it leave on
that tick or the next.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.integration.conftest import unique_run

pytestmark = pytest.mark.timeout(120)

RATE = 100.0
KILL_AT = 0.5  # [s sim] a tick boundary at RATE


def run_json(tmp_path, run: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "run", "--clock", "lockstep",
         "--angles", "0,120,240", "--duration", "1.5", "--no-end-on-settle", "--no-plot",
         "--json", "--kill", f"a1@{KILL_AT}", "--join", "60@0.2", "--run-name", run,
         "--out", str(tmp_path / "runs")],
        capture_output=True, text=True, timeout=100, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.splitlines()[-1])


def test_a_lockstep_kill_is_sent_on_its_tick_in_every_repeat(tmp_path):
    for repeat in range(2):
        s = run_json(tmp_path, unique_run(f"fault{repeat}"))
        [fault] = s["faults"]
        assert (fault["kind"], fault["agents"], fault["asked_t"]) == ("kill", ["a1"], KILL_AT)
        assert fault["applied_t"] == pytest.approx(KILL_AT, abs=1e-9)  # the tick itself
        noticed = fault["noticed_t"]
        assert noticed is not None and KILL_AT - 1e-9 <= noticed <= KILL_AT + 1.0 / RATE + 1e-9
        print(f"repeat {repeat}: sent at {fault['applied_t']}, the plant saw it at {noticed}")
        formation = {a["agent_id"]: a for a in s["formation"]}
        assert formation["a1"]["angle_deg"] == pytest.approx(120.0)
        assert formation["j0"]["angle_deg"] == pytest.approx(60.0)
        assert formation["j0"]["joins_at"] == 0.2
        # (j0's join is started at the launcher's next poll, which a fast lockstep run may
        # outrun: only the starting agents' joins and a1's leave are certain)
        changes = [(m["kind"], m["agent_id"]) for m in s["membership"]]
        assert {("join", "a0"), ("join", "a1"), ("join", "a2"), ("leave", "a1")} <= set(changes)
        assert changes.index(("join", "a1")) < changes.index(("leave", "a1"))
