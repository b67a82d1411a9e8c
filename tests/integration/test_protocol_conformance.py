"""Conformance: an agent implementation takes part in a run as bus/PROTOCOL.md says.

Each implementation under test runs as two agents, x0 and x1, beside the four firmware agents of
Fig. 3 in a lockstep run; x0 stays to the end, x1 is sent SIGTERM halfway. Whatever the agent
computes, the plant's record must show that it declared its hardware and was counted in from
tick 0 (its `join` event carries the declared mounting point and rating), that the plant waited
for it at every tick (no barrier timeout, no late answer, no duplicate), applied its forces at
exactly the declared mounting point and never above the declared rating, refused nothing of
anyone (no decode rejection, no refusal, no intruder), that its leave came once it was asked to
stop, and that the recorded states follow the plant's RK4 step under the recorded forces; and
each agent must exit 0 on its own, x0 on the plant's end event, x1 on SIGTERM.

The implementations: the Python reference agent (`python -m agent_fw`), the agent written from
PROTOCOL.md alone (foreign_agent.py: a constant force, so the record must show exactly that
force, clipped to the rating for x0, whose force is above it), and, if the environment variable
ECITON_CONFORMANCE_AGENT is set, the command it gives (PROTOCOL.md section 10).

Real processes through deploy.launcher (the `launch` fixture reaps them, helpers included, and
checks that none is left); every wait is bounded.
"""

from __future__ import annotations

import math
import os
import shlex
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from plant.model import ObjectParams, resultant, rk4_step
from plant.record import read_record
from tests.integration.test_lockstep import FIG3, events_of, watching

pytestmark = pytest.mark.timeout(120)

FOREIGN_AGENT = Path(__file__).with_name("foreign_agent.py")
AGENT_ENV = "ECITON_CONFORMANCE_AGENT"
# agent id -> (mounting point r [m], rated force f_max [N] or None, constant force f [N] of the
# foreign agent); object frame, not round numbers on purpose. x0's force is above its rating.
UNDER_TEST = {
    "x0": ((-0.137, 0.0925), 0.45, (0.4125, -0.3)),
    "x1": ((0.05, -0.1875), None, (-0.21, 0.33)),
}
SIGTERM_AT = 0.5  # [s] sim: x1 is sent SIGTERM once the run gets here
DURATION = 2.0  # [s] sim
WAIT = 60.0  # [s] wall: bound on the run
EXIT_WAIT = 15.0  # [s] wall: for an agent under test to exit once the run is over
RATING_MARGIN = 1e-9  # plant.core.RATING_TOLERANCE: the plant leaves |f| within it as it is


@dataclass(frozen=True)
class Implementation:
    name: str
    template: str  # a command line with {python} {run} {endpoint} {id} {rx} {ry} {fmax_opt}
    constant_force: bool  # it pushes with UNDER_TEST's f: the record must show exactly that

    def command(self, run: str, endpoint: str, agent_id: str) -> list[str]:
        (rx, ry), f_max, (fx, fy) = UNDER_TEST[agent_id]
        line = self.template.format(
            python=shlex.quote(sys.executable),
            foreign=shlex.quote(str(FOREIGN_AGENT)),
            run=run, endpoint=endpoint, id=agent_id, rx=repr(rx), ry=repr(ry),
            fx=repr(fx), fy=repr(fy),
            fmax="" if f_max is None else repr(f_max),
            fmax_opt="" if f_max is None else f"--fmax {f_max!r}",
        )  # fmt: skip
        return shlex.split(line)


IMPLEMENTATIONS = [
    Implementation(
        "foreign",
        "{python} {foreign} {run} {endpoint} {id} --mount {rx} {ry} --force {fx} {fy} {fmax_opt}",
        constant_force=True,
    ),
    Implementation(
        "reference",
        "{python} -m agent_fw --run {run} --connect {endpoint} --id {id} --r={rx},{ry} "
        "--clock lockstep {fmax_opt}",
        constant_force=False,
    ),
]
if os.environ.get(AGENT_ENV):
    IMPLEMENTATIONS.append(Implementation("env", os.environ[AGENT_ENV], constant_force=False))


def test_foreign_agent_help_runs():
    out = subprocess.run(
        [sys.executable, str(FOREIGN_AGENT), "--help"], capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 0, out.stderr
    assert "--mount" in out.stdout and "--force" in out.stdout and "--fmax" in out.stdout


@pytest.mark.parametrize("impl", IMPLEMENTATIONS, ids=lambda i: i.name)
def test_an_implementation_takes_part_in_a_lockstep_run(make_spec, launch, impl):
    firmware = len(FIG3)
    spec = make_spec(
        FIG3,
        prefix=f"conform-{impl.name}",
        clock="lockstep",
        duration=DURATION,
        end_on_settle=False,
        # The plant starts its clock once the firmware agents and both under test are declared.
        extra_plant_args=("--agents", str(firmware + len(UNDER_TEST))),
    )
    launcher = launch(spec)
    procs = {
        agent_id: launcher.start_helper(
            f"{impl.name}-{agent_id}", impl.command(spec.run, launcher.endpoint, agent_id)
        )
        for agent_id in UNDER_TEST
    }
    with watching(launcher) as watch:
        assert watch.sim_time(SIGTERM_AT).wait(WAIT), f"the run did not get to t = {SIGTERM_AT}"
        procs["x1"].send_signal(signal.SIGTERM)
    summary = launcher.wait(timeout=WAIT)
    codes = {agent_id: proc.wait(timeout=EXIT_WAIT) for agent_id, proc in procs.items()}
    logs = {
        a: (spec.run_dir / f"{impl.name}-{a}.log").read_text(errors="replace") for a in UNDER_TEST
    }
    assert codes == {"x0": 0, "x1": 0}, logs  # x0 left on the end event, x1 on SIGTERM
    record = read_record(summary["record"])
    assert record.complete and record.summary is not None

    # Both declared and were counted in before the clock started; nothing was refused.
    (start,) = events_of(record, "start")
    assert start["data"]["agents"] == firmware + len(UNDER_TEST), start
    for agent_id, (r, f_max, _) in UNDER_TEST.items():
        (join,) = events_of(record, "join", agent_id)
        assert join["t"] == 0.0
        assert (join["data"]["r_x"], join["data"]["r_y"], join["data"]["f_max"]) == (*r, f_max)
        assert agent_id in summary["agents_seen"]
    assert sum(summary["rejections"].values()) == 0, summary["rejections"]
    assert summary["rejected"] == {} and summary["intruders"] == {}, summary
    assert summary["silent_tokens"] == []
    # It waited for every member at every tick, and no answer came too late or twice.
    assert summary["barrier_timeouts"] == 0 and not events_of(record, "barrier_timeout")
    assert summary["late_answers"] == 0 and not events_of(record, "late_answer")
    # x1's last answer may reach the plant's code after its leave (bus/PROTOCOL.md section 7)
    assert summary["answers_after_leave"] <= 1, summary
    assert summary["duplicate_answers"] == 0
    assert summary["end_reason"] == "duration" and summary["sim_time"] == pytest.approx(DURATION)
    assert summary["agents_gone"] == {"x1": "left"}, summary

    ticks = [s["seq"] for s in record.states]
    assert ticks == list(range(summary["ticks"]))
    acted: dict[str, list[int]] = {a: [] for a in UNDER_TEST}
    for f in record.forces:
        if f["agent_id"] not in UNDER_TEST:
            continue
        r, f_max, force = UNDER_TEST[f["agent_id"]]
        assert tuple(f["r"]) == r, f  # exactly at its declared mounting point
        if f_max is not None:
            assert math.hypot(*f["f"]) <= f_max * (1 + RATING_MARGIN), f
        if impl.constant_force:
            expected = np.asarray(force)
            if f_max is not None and np.linalg.norm(expected) > f_max:
                expected = expected * (f_max / np.linalg.norm(expected))  # clipped, same way
            assert np.allclose(f["f"], expected, rtol=0, atol=1e-15), (f, expected)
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
    # (one step per tick in lockstep) from the previous one under the recorded forces.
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
