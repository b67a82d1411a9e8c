"""The browser page of deploy/live_view.py in a real browser: headless Chromium's screenshot.

A record (written as in tests/test_scene.py) is played into the page's server and its last
frame held; Chromium loads the page and saves a screenshot, and the image must show the object's
fill around the centre the frame gives and each agent's state colour at its mounting point,
mapped with the page's documented layout (the scene in a square of side min(floor(0.62 W), H)
at the top left, from the frame's view box, y up). Chromium runs in its own process group with
a timeout, and the group is killed whatever happens. Skipped where Chromium is not installed
(Debian: ``apt-get install -y chromium``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import urllib.request
from pathlib import Path

import pytest
from PIL import Image

from deploy.live_view import FrameSlot, RecordFeed, ViewServer
from deploy.view import record_messages
from tests.test_scene import write_run

pytestmark = pytest.mark.timeout(120)

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
W, H = 800, 600
CHROMIUM_TIMEOUT = 60.0  # [s]
OBJECT_FILL = (166, 199, 224)
STATE_RGB = {
    "running": (43, 161, 43),
    "failsafe": (255, 128, 13),
    "stale": (214, 38, 41),
    "dead": (26, 26, 26),
    "left": (140, 140, 140),
}


def screenshot(url: str, out: Path, profile: Path) -> None:
    assert CHROMIUM is not None
    cmd = [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", f"--user-data-dir={profile}", f"--screenshot={out}",
        f"--window-size={W},{H}", "--virtual-time-budget=5000", url,
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        proc.wait(timeout=CHROMIUM_TIMEOUT)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # Chromium's own helpers too
        proc.wait(timeout=10)


def near(pixel: tuple[int, ...], rgb: tuple[int, int, int], tol: int = 16) -> bool:
    return all(abs(int(p) - c) <= tol for p, c in zip(pixel[:3], rgb, strict=True))


def share(img: Image.Image, cx: float, cy: float, radius: float, rgb) -> float:
    """The share of pixels within ``radius`` of (cx, cy) that are of colour ``rgb``."""
    hits = total = 0
    r = int(radius)
    for dx in range(-r, r + 1):
        for dy in range(-r, r + 1):
            if dx * dx + dy * dy <= radius * radius:
                total += 1
                hits += near(img.getpixel((int(cx) + dx, int(cy) + dy)), rgb)
    return hits / max(1, total)


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium: apt-get install -y chromium")
def test_the_page_draws_the_object_and_the_agents_where_the_frame_says(tmp_path: Path):
    path = tmp_path / "run.mcap"
    write_run(path)
    slot = FrameSlot()
    server = ViewServer(slot)
    server.start()
    try:
        RecordFeed(record_messages(path), slot).play(speed=1e6)
        with urllib.request.urlopen(server.url + "frame.json", timeout=10) as resp:
            frame = json.loads(resp.read())
        shot = tmp_path / "page.png"
        screenshot(server.url + "?poll", shot, tmp_path / "profile")  # SSE would hold it
    finally:
        server.stop()
    assert shot.exists(), "chromium wrote no screenshot"
    img = Image.open(shot).convert("RGB")
    S = min(math.floor(0.62 * img.width), img.height)
    x0, y0, x1, y1 = frame["view"]
    k = S / (x1 - x0)

    def pixel(x: float, y: float) -> tuple[float, float]:
        return (x - x0) * k, S - (y - y0) * k

    ox, oy, th = frame["pose"]
    cx, cy = pixel(ox, oy)
    R_px = frame["R"] * k
    # the disc's fill around its centre (the heading line and arrows cover a little of it)
    assert share(img, cx, cy, 0.5 * R_px, OBJECT_FILL) > 0.5
    # and not where the object is not: the opposite corner of the scene
    assert (
        share(img, S - cx, S - cy, 0.2 * R_px, OBJECT_FILL) < 0.05
        or math.hypot(S - 2 * cx, S - 2 * cy) < 2 * R_px
    )
    states = set()
    for agent in frame["agents"]:
        rx, ry = agent["r"]
        wx = ox + math.cos(th) * rx - math.sin(th) * ry
        wy = oy + math.sin(th) * rx + math.cos(th) * ry
        ax, ay = pixel(wx, wy)
        assert share(img, ax, ay, 4, STATE_RGB[agent["state"]]) > 0.6, agent
        states.add(agent["state"])
    assert {"running", "dead", "stale"} <= states
