"""A real lockstep run's record draws the run: /tf, /scene and /log against /state and /forces.

The plant, its record writer process and four agent processes through deploy.launcher; a1 is
SIGKILLed half-way. The drawing channels are read back with mcap.reader, validated against
their stored schemas (tests/scene_check.py) and compared with the record's own channels.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from deploy.launcher import FaultWindow
from plant.record import read_record
from plant.scene import TOPIC_LOG, TOPIC_SCENE, TOPIC_TF
from tests.scene_check import agents_of, arrow_force, drawing_messages, metadata

pytestmark = pytest.mark.timeout(120)

FIG3 = (0.0, 90.0, 100.0, 220.0)
KILL_T = 0.3


def test_a_lockstep_record_draws_its_agents_forces_and_the_kill(make_spec, launch):
    spec = make_spec(
        FIG3,
        prefix="view-rec",
        clock="lockstep",
        duration=1.0,
        end_on_settle=False,
        faults=(FaultWindow("kill", KILL_T, ("a1",)),),
    )
    summary = launch(spec).wait(timeout=90.0)
    path = Path(summary["record"])
    record = read_record(path)
    assert record.complete
    drawing = drawing_messages(path)

    states = {round(s["t"] * 1e9): s for s in record.states}
    assert len(drawing[TOPIC_TF]) == len(record.states)
    for log_ns, tf in drawing[TOPIC_TF]:
        x, y, theta = states[log_ns]["pose"]
        assert (tf["translation"]["x"], tf["translation"]["y"]) == (x, y)
        assert 2 * math.atan2(tf["rotation"]["z"], tf["rotation"]["w"]) == pytest.approx(theta)

    mounts = {a["agent_id"]: a["r"] for a in record.scenario["agents"]}
    applied: dict[int, dict[str, list[float]]] = {}
    for f in record.forces:
        applied.setdefault(f["seq"], {})[f["agent_id"]] = f["f"]
    (leave,) = [e for e in record.events if e["kind"] == "leave" and e["agent_id"] == "a1"]
    scenes = drawing[TOPIC_SCENE]
    assert len(scenes) >= 10
    for log_ns, update in scenes:
        seq = states[log_ns]["seq"]
        agents = agents_of(update)
        assert sorted(agents) == sorted(mounts), f"tick {seq}: {sorted(agents)}"
        for agent_id, entity in agents.items():
            position = entity["spheres"][0]["pose"]["position"]
            assert [position["x"], position["y"]] == mounts[agent_id]
            force = applied.get(seq, {}).get(agent_id)
            if force is None:
                assert arrow_force(entity) is None
                assert metadata(entity)["state"] in ("stale", "dead")
            else:
                assert arrow_force(entity) == pytest.approx(force, rel=1e-9, abs=1e-12)
                assert metadata(entity)["state"] == "running"
        if log_ns >= round(leave["t"] * 1e9):
            assert metadata(agents["a1"])["state"] == "dead"
    assert metadata(agents_of(scenes[0][1])["a1"])["state"] == "running"

    texts = [m["message"] for _, m in drawing[TOPIC_LOG]]
    assert any(t.startswith("leave a1") for t in texts)
    assert any(t.startswith("fault: kill a1") for t in texts)
