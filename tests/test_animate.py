"""Tests for plant/animate.py (`eciton plot RUN --animate out.gif`), checked on the image.

A record is written in-process (a straight-line run of known poses), animated, and the GIF read
back with Pillow: its frame count and size, and where the object's disc (the only pixels of
OBJECT_FILL) sits on the first and the last frame against where the record says it is.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from plant.animate import DPI, FIGSIZE, OBJECT_FILL
from plant.record import RunRecorder
from plant.record_cli import register

DT = 0.01
TICKS = 200  # 0 .. 1.99 s
FPS = 10.0
R = 0.25
MOUNTS = {f"a{i}": [R * math.cos(a), R * math.sin(a)] for i, a in enumerate((0.8, 2.4, 3.9, 5.5))}
END = (1.2, 0.6)  # where the straight line ends [m]


def pose(k: int) -> list[float]:
    s = k / (TICKS - 1)
    return [END[0] * s, END[1] * s, 0.0]


def write_run(path: Path) -> None:
    scenario = {
        "agents": [{"agent_id": a, "r": r, "index": i} for i, (a, r) in enumerate(MOUNTS.items())],
        "object": {"R": R},
        "target": [*END, 0.0],
        "clock": "lockstep",
    }
    with RunRecorder(path, scenario) as rec:
        for agent_id in MOUNTS:
            rec.event({"t": 0.0, "kind": "join", "agent_id": agent_id, "detail": ""})
        for k in range(TICKS):
            t = k * DT
            rec.state(
                {"seq": k, "t": t, "pose": pose(k), "velocity": [0.0] * 3, "e": [0.0] * 3,
                 "e_dot": [0.0] * 3, "error_norm": 1.0 - k / TICKS}
            )  # fmt: skip
            forces = {
                a: {"f": [-r[1] * 4, r[0] * 4], "r": r, "state_seq": k} for a, r in MOUNTS.items()
            }
            rec.forces({"t": t, "seq": k, "forces": forces})
        rec.event({"t": 1.0, "kind": "leave", "agent_id": "a3", "detail": ""})


def disc_box(frame: Image.Image) -> tuple[float, float, float, float]:
    """(centre x, centre y, width, height) [px] of the pixels of the object's fill colour."""
    rgb = np.asarray(frame.convert("RGB")).astype(int)
    fill = np.array([int(OBJECT_FILL[i : i + 2], 16) for i in (1, 3, 5)])
    ys, xs = np.nonzero(np.abs(rgb - fill).sum(axis=2) <= 12)
    assert xs.size > 100, "no disc on this frame"
    return (xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2, np.ptp(xs) + 1, np.ptp(ys) + 1


@pytest.fixture
def gif(tmp_path: Path) -> Path:
    record = tmp_path / "run" / "run.mcap"
    write_run(record)
    out = tmp_path / "run.gif"
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["plot", str(record.parent), "--animate", str(out), "--fps", "10"])
    assert args.func(args) == 0
    return out


def test_the_gif_has_a_frame_per_tenth_of_a_second_at_slide_size(gif):
    with Image.open(gif) as im:
        assert im.format == "GIF"
        # frames at 0, 0.1, ..., 1.9 s: the run's last state is at 1.99 s
        assert im.n_frames == math.floor((TICKS - 1) * DT * FPS) + 1 == 20
        assert im.size == (round(FIGSIZE[0] * DPI), round(FIGSIZE[1] * DPI))
        assert im.info["duration"] == 1000 / FPS


def test_the_disc_is_where_the_record_puts_the_object(gif):
    with Image.open(gif) as im:
        im.seek(0)
        x0, y0, w0, h0 = disc_box(im)
        im.seek(im.n_frames - 1)
        x1, y1, w1, h1 = disc_box(im)
        last_t = (im.n_frames - 1) / FPS
    # one scale in x and y (a circle stays round), the same on both frames
    assert w0 == pytest.approx(h0, abs=3) and w1 == pytest.approx(w0, abs=3)
    px_per_m = w0 / (2 * R)
    x_end, y_end, _ = pose(round(last_t / DT))
    # image y grows downwards
    assert x1 - x0 == pytest.approx(px_per_m * x_end, abs=3)
    assert y1 - y0 == pytest.approx(-px_per_m * y_end, abs=3)


def test_an_unknown_format_is_a_clear_error(tmp_path, capsys):
    record = tmp_path / "run.mcap"
    write_run(record)
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["plot", str(record), "--animate", str(tmp_path / "x.avi")])
    assert args.func(args) == 1
    assert ".gif or .mp4" in capsys.readouterr().err
