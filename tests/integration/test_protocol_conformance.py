"""bus/PROTOCOL.md is precise enough to write a compatible agent from it alone.

tests/integration/foreign_agent.py is such an agent: standard library, zenoh and msgpack only.
Two of them join a lockstep run of four firmware agents, each pushing with a constant force at
its own mounting point; x0 stays to the end of the run, x1 is sent SIGTERM halfway. The plant's
record must show that the plant counted them in from tick 0, waited for them at every tick
(no barrier timeout, no late answer), applied exactly their force at exactly their mounting
point on every tick they were present (the recorded states follow the plant's RK4 step under
the recorded forces), and rejected nothing; and each foreign agent must exit cleanly (code 0) on
its own, x0 on the plant's end event, x1 on SIGTERM.

Real processes through deploy.launcher (the `launch` fixture reaps them, helpers included, and
checks that none is left); every wait is bounded.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plant.model import ObjectParams, resultant, rk4_step
from plant.record import read_record
from tests.integration.test_lockstep import FIG3, events_of, watching

pytestmark = pytest.mark.timeout(120)

FOREIGN_AGENT = Path(__file__).with_name("foreign_agent.py")
# agent id -> (mounting point r [m], force f [N]), object frame; not round numbers on purpose.
FOREIGN = {
    "x0": ((-0.137, 0.0925), (0.4125, -0.3)),
    "x1": ((0.05, -0.1875), (-0.21, 0.33)),
}
SIGTERM_AT = 0.5  # [s] sim: x1 is sent SIGTERM once the run gets here
DURATION = 2.0  # [s] sim
WAIT = 60.0  # [s] wall: bound on the run
EXIT_WAIT = 15.0  # [s] wall: for a foreign agent to exit once the run is over


def foreign_command(run: str, endpoint: str, agent_id: str) -> list[str]:
    (rx, ry), (fx, fy) = FOREIGN[agent_id]
    return [
        sys.executable, str(FOREIGN_AGENT), run, endpoint, agent_id,
        "--mount", repr(rx), repr(ry), "--force", repr(fx), repr(fy),
    ]  # fmt: skip


def test_foreign_agent_help_runs():
    out = subprocess.run(
        [sys.executable, str(FOREIGN_AGENT), "--help"], capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 0, out.stderr
    assert "--mount" in out.stdout and "--force" in out.stdout


def test_foreign_agents_take_part_in_a_lockstep_run(make_spec, launch):
    firmware = len(FIG3)
    spec = make_spec(
        FIG3,
        prefix="conform",
        clock="lockstep",
        duration=DURATION,
        end_on_settle=False,
        # The plant starts its clock once the firmware agents and both foreign ones are present.
        extra_plant_args=("--agents", str(firmware + len(FOREIGN))),
    )
    launcher = launch(spec)
    foreign = {
        agent_id: launcher.start_helper(
            f"foreign-{agent_id}", foreign_command(spec.run, launcher.endpoint, agent_id)
        )
        for agent_id in FOREIGN
    }
    with watching(launcher) as watch:
        assert watch.sim_time(SIGTERM_AT).wait(WAIT), f"the run did not get to t = {SIGTERM_AT}"
        foreign["x1"].send_signal(signal.SIGTERM)
    summary = launcher.wait(timeout=WAIT)
    codes = {agent_id: proc.wait(timeout=EXIT_WAIT) for agent_id, proc in foreign.items()}
    logs = {a: (spec.run_dir / f"foreign-{a}.log").read_text(errors="replace") for a in FOREIGN}
    assert codes == {"x0": 0, "x1": 0}, logs  # x0 left on the end event, x1 on SIGTERM
    record = read_record(summary["record"])
    assert record.complete and record.summary is not None

    # The plant saw them join before it started its clock, and rejected nothing from anyone.
    (start,) = events_of(record, "start")
    assert start["data"]["agents"] == firmware + len(FOREIGN), start
    for agent_id in FOREIGN:
        assert [e["t"] for e in events_of(record, "join", agent_id)] == [0.0]
        assert agent_id in summary["agents_seen"]
    assert sum(summary["rejections"].values()) == 0, summary["rejections"]
    # It waited for every live agent at every tick, and no answer came too late.
    assert summary["barrier_timeouts"] == 0 and not events_of(record, "barrier_timeout")
    assert summary["late_answers"] == 0 and not events_of(record, "late_answer")
    # x1's last answer may reach the plant's code after its leave (bus/PROTOCOL.md section 7)
    assert summary["answers_after_leave"] <= 1, summary
    assert summary["duplicate_answers"] == 0  # one answer per agent per tick
    assert summary["end_reason"] == "duration" and summary["sim_time"] == pytest.approx(DURATION)

    ticks = [s["seq"] for s in record.states]
    assert ticks == list(range(summary["ticks"]))
    acted: dict[str, list[int]] = {a: [] for a in FOREIGN}
    for f in record.forces:
        if f["agent_id"] in FOREIGN:
            r, force = FOREIGN[f["agent_id"]]
            # exactly its force at exactly its mounting point
            assert (tuple(f["r"]), tuple(f["f"])) == (r, force), f
            acted[f["agent_id"]].append(f["seq"])
    # x0 acted on every tick; x1 on every tick until it left, and on none after.
    assert acted["x0"] == ticks
    (leave,) = events_of(record, "leave", "x1")
    assert not events_of(record, "leave", "x0")
    last = acted["x1"][-1]
    assert acted["x1"] == list(range(last + 1))
    assert SIGTERM_AT <= leave["t"] <= record.states[last + 1]["t"], (leave, last)
    assert all(s["agents_alive"] == firmware + 1 for s in record.states[last + 2 :])

    # The plant's physics used exactly these forces: every recorded state is one RK4 step
    # (one step per tick in lockstep) from the previous one under the recorded forces; without
    # a foreign agent's force the step would differ.
    params = ObjectParams(m=spec.mass, I=spec.inertia, R=spec.radius, target=spec.target)
    dt = record.scenario["physics_dt"]
    by_tick: dict[int, list[dict]] = {}
    for f in record.forces:
        by_tick.setdefault(f["seq"], []).append(f)
    worst = 0.0
    for k in range(len(record.states) - 1):
        acting = sorted(by_tick[k], key=lambda f: f["agent_id"])
        F = resultant(np.array([f["f"] for f in acting]), np.array([f["r"] for f in acting]))
        y = np.array(record.states[k]["pose"] + record.states[k]["velocity"])
        y_next = np.array(record.states[k + 1]["pose"] + record.states[k + 1]["velocity"])
        worst = max(worst, float(np.abs(rk4_step(y, F, dt, params) - y_next).max()))
    assert worst <= 1e-12, f"max |recorded state - RK4 step under recorded forces| = {worst:.3g}"
    r0, f0 = FOREIGN["x0"]
    x0_alone = resultant(np.array([f0]), np.array([r0]))  # (F_x, F_y, M_z) of x0
    assert np.abs(x0_alone).min() * dt > 1e6 * 1e-12  # its share of a step is no rounding
