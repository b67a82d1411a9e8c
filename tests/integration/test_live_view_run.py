"""`eciton run --view`'s live feed (deploy/live_view.py) on a real, secured lockstep run.

The plant and four agent processes through deploy.launcher, the LiveView attached with the
observer's credentials once the plant is up. A consumer thread keeps every frame it gets from
the slot; afterwards each frame's agents must sit at the scenario's mounting points and each
arrow must equal the force the record holds for that agent and that tick (the record is the
plant's own account of the forces it applied). The feed's session subscribes to the plant's
view and events keys and to nothing else: no agent's force key (the plant, as the agents'
router, would deliver each force to it a second time), and the observer may read plant/view.
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import pytest

from bus.keys import RunKeys
from deploy.launcher import Launcher
from deploy.live_view import LiveView
from plant.record import read_record
from tests.integration.conftest import pid_alive

pytestmark = pytest.mark.timeout(120)

FIG3 = (0.0, 90.0, 100.0, 220.0)


def test_live_frames_show_the_agents_at_their_mounts_with_the_applied_forces(make_spec):
    spec = make_spec(
        FIG3, prefix="live-view", clock="lockstep", duration=3.0, end_on_settle=False,
        secure=True,
    )  # fmt: skip
    view = LiveView(0)
    frames: list[dict] = []
    done = threading.Event()

    def consume() -> None:
        seq = 0
        while not done.is_set():
            newer = view.slot.wait_newer(seq, timeout=0.2)
            if newer is not None:
                seq, data = newer
                frames.append(json.loads(data))

    consumer = threading.Thread(target=consume, daemon=True)
    consumer.start()
    pids: list[int] = []
    try:
        with Launcher(spec, on_plant_up=view.attach) as launcher:
            launcher.start()
            assert view.feed is not None
            subscribed = view.feed.bus.subscribed_key_exprs
            summary = launcher.wait(timeout=90.0)
            pids = [p.pid for p in launcher.children()]
    finally:
        done.set()
        consumer.join(timeout=5.0)
        view.close()
    assert not [pid for pid in pids if pid_alive(pid)]
    keys = RunKeys(spec.run)
    assert subscribed == [keys.view, keys.events]
    assert len(frames) >= 2, "the view drew nothing"
    record = read_record(Path(summary["record"]))
    applied = {(f["agent_id"], f["state_seq"]): f["f"] for f in record.forces}
    mounts = {
        a.agent_id: (0.2 * math.cos(math.radians(d)), 0.2 * math.sin(math.radians(d)))
        for a, d in zip(spec.agents, FIG3, strict=True)
    }
    checked = 0
    for frame in frames:
        assert frame["R"] == spec.radius and frame["target"] == list(spec.target)
        for agent in frame["agents"]:
            assert agent["r"] == pytest.approx(mounts[agent["id"]], abs=1e-9)
            if agent["state"] == "running":
                key = (agent["id"], agent["force_seq"])
                assert key in applied, key
                assert agent["f"] == pytest.approx(applied[key], abs=1e-9)
                checked += 1
    assert checked >= 4
    assert {a["id"] for a in frames[-1]["agents"]} == set(mounts)
