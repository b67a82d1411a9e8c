"""Tests for deploy/live_view.py without a browser: the page's frames and their delivery.

A record written as in tests/test_scene.py is played into a FrameSlot; each frame must carry
the agents at their mounting points, the forces and states the scenario there gives in closed
form, and the pose of its tick. The slot and the server's SSE stream must skip frames for a
consumer that does not keep up, judged by counts: the producer finishes whatever the consumer
does, and the consumer receives far fewer frames than were published, the newest last.
"""

from __future__ import annotations

import http.client
import json
import math
from pathlib import Path

import pytest

from deploy.live_view import FrameSlot, RecordFeed, ViewServer, page_html
from deploy.view import record_messages
from tests.test_scene import MOUNTS, TARGET, R, expected_state, force, pose, write_run

pytestmark = pytest.mark.timeout(60)


def frames_of(path: Path) -> list[dict]:
    slot = FrameSlot()
    frames: list[dict] = []
    original = slot.publish

    def keep(frame: dict) -> int:
        frames.append(json.loads(json.dumps(frame)))
        return original(frame)

    slot.publish = keep  # type: ignore[method-assign]
    RecordFeed(record_messages(path), slot).play(speed=1e6)
    return frames


def test_record_frames_carry_agents_at_their_mounts_with_their_forces(tmp_path: Path):
    path = tmp_path / "run.mcap"
    write_run(path)
    frames = frames_of(path)
    assert len(frames) >= 5
    for frame in frames:
        k = frame["seq"]
        assert frame["R"] == R and frame["target"] == TARGET
        assert frame["pose"] == pytest.approx(pose(k), abs=1e-9)
        by_id = {a["id"]: a for a in frame["agents"]}
        assert set(by_id) == set(MOUNTS)
        for i, agent_id in enumerate(MOUNTS):
            agent = by_id[agent_id]
            assert agent["r"] == pytest.approx(MOUNTS[agent_id])
            state = expected_state(agent_id, k)
            assert agent["state"] == state, (agent_id, k)
            acting = state in ("running", "failsafe")
            assert agent["f"] == pytest.approx(force(i, k) if acting else [0.0, 0.0])
        assert math.isfinite(frame["view"][0]) and frame["view"][2] > frame["view"][0]
    assert any("dead" in [a["state"] for a in f["agents"]] for f in frames)
    assert any(line.startswith("leave a1") for line in frames[-1]["events"])


def test_a_slot_gives_a_slow_consumer_the_newest_frame_and_never_waits_for_it():
    slot = FrameSlot()
    got: list[int] = []
    seq = 0
    for n in range(500):
        slot.publish({"n": n})
        if n % 100 == 0:  # the consumer looks only now and then
            newer = slot.wait_newer(seq, timeout=1.0)
            assert newer is not None
            seq, data = newer
            got.append(json.loads(data)["n"])
    newer = slot.wait_newer(seq, timeout=1.0)
    assert newer is not None
    got.append(json.loads(newer[1])["n"])
    assert slot.published == 500
    assert got == [0, 100, 200, 300, 400, 499]
    assert slot.wait_newer(newer[0], timeout=0.01) is None


def test_the_sse_stream_skips_frames_for_a_client_that_does_not_read():
    slot = FrameSlot()
    server = ViewServer(slot)
    server.start()
    pad = "x" * 1_000_000  # a frame this big fills the socket's buffers in a few
    try:
        slot.publish({"n": 0, "pad": pad})
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=20)
        conn.request("GET", "/frames")
        resp = conn.getresponse()
        assert resp.getheader("Content-Type") == "text/event-stream"

        def next_frame() -> dict:
            while True:
                line = resp.readline()
                assert line, "the stream ended"
                if line.startswith(b"data: "):
                    return json.loads(line[6:])

        assert next_frame()["n"] == 0
        published = 200
        for n in range(1, published):  # the client reads none of these as they come
            slot.publish({"n": n, "pad": pad})
        received = [next_frame()["n"]]
        while received[-1] != published - 1:
            received.append(next_frame()["n"])
        assert received == sorted(received)
        assert len(received) < published / 4, len(received)
        conn.close()
    finally:
        server.stop()


def test_the_page_and_the_polled_frame_are_served_on_loopback():
    slot = FrameSlot()
    server = ViewServer(slot, title="eciton test-run")
    server.start()
    try:
        assert server.url.startswith("http://127.0.0.1:")
        slot.publish({"n": 7})
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
        conn.request("GET", "/frame.json")
        assert json.loads(conn.getresponse().read()) == {"n": 7}
        conn.request("GET", "/")
        page = conn.getresponse().read()
        assert b"<title>eciton test-run</title>" in page
        assert b"<script src" not in page and b"http://" not in page.replace(b"http://127", b"")
        conn.close()
    finally:
        server.stop()
    assert b"EventSource" in page_html()


def test_a_live_frame_says_how_many_acting_agents_did_not_fit_its_message():
    from bus.messages import PlantView, ViewForce
    from deploy.live_view import FrameComposer, compose_view

    scenario = {"agents": [{"agent_id": "a0", "r": [0.2, 0.0], "index": 0}],
                "object": {"m": 1.0, "I": 1.0, "R": 0.2}, "target": [1.0, 1.0, 0.0]}  # fmt: skip
    force = ViewForce((1.0, 0.0), (0.2, 0.0), 0)
    frames = [
        compose_view(FrameComposer(scenario), PlantView(1, 0.01, (0.0,) * 3, (1.0,) * 3, f, n))
        for f, n in (({"a0": force}, 0), ({"a0": force}, 511))
    ]
    assert [f["omitted"] for f in frames if f is not None] == [0, 511]
    assert b"more acting agents not drawn" in page_html()
