"""`eciton plot RUN --animate out.gif`: the run drawn from above, frame by frame, for a slide.

Each frame shows the object (a disc of radius R, filled OBJECT_FILL, with a heading mark on its
rim along the body x axis), the target pose (dashed outline), each agent at its mounting point
coloured by its state (plant/scene.py's states and colours) with its applied force as an arrow,
the trajectory so far, the events so far (joins, leaves, stale agents, faults: a marker on the
trajectory where each happened and the latest few listed), and a clock.

What is drawn comes from the record alone, through the same SceneBuilder that writes the
record's /scene channel, fed with the record's own messages: so an animation and Foxglove show
the same states, and records written before /scene animate too. Frames are taken every 1/fps
of sim time (the run plays at real speed), from the first state to the last: floor(duration *
fps) + 1 frames: a run of 10 s at the default 12 fps is 121. The still parts (axes, grid, labels)
are drawn once and the moving ones blitted onto them per frame, so a frame costs a few ms; the
GIF is written by Pillow with one palette for all frames, an .mp4 by ffmpeg where it is
installed.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import subprocess
from bisect import bisect_right
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, FancyArrow, Patch
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from PIL import Image

from plant.record import RunRecord, read_record, resolve_record_path
from plant.scene import STATE_COLOURS, TOPIC_SCENE, SceneBuilder

log = logging.getLogger(__name__)

FPS = 12
FIGSIZE = (8.0, 4.5)  # [in] 16:9, a slide
DPI = 100  # 800 x 450 px
OBJECT_FILL = "#1f77b4"  # no other element uses this colour (tests find the disc by it)
TRAJECTORY_COLOUR = "#7f7f7f"
EVENT_MARKS = {"join": ("^", "tab:green"), "leave": ("v", "tab:orange"),
               "stale": ("x", "tab:red"), "fault": ("X", "black")}  # fmt: skip
EVENT_LINES = 4  # the latest events listed on a frame
AGENT_RADIUS = 0.02  # [m] the agents' dots
GIF_COLOURS = 64
AXES_RECT = (0.08, 0.11, 0.9, 0.8)  # figure fraction: left, bottom, width, height
FFMPEG_TIMEOUT = 120.0  # [s]


@dataclass(frozen=True)
class AgentDrawn:
    agent_id: str
    state: str
    r: tuple[float, float]  # mounting point, object frame [m]
    f: tuple[float, float] | None  # applied force, object frame [N]; None: none acted


def _scene_updates(path: Path) -> tuple[list[int], list[list[AgentDrawn]]]:
    """(log_ns, agents) of every scene update, rebuilt from the record's own messages."""
    builder = SceneBuilder()
    times: list[int] = []
    frames: list[list[AgentDrawn]] = []

    def take(drawn) -> None:
        for topic, log_ns, data in drawn:
            if topic != TOPIC_SCENE:
                continue
            agents = []
            for entity in json.loads(data)["entities"]:
                if not entity["id"].startswith("agent/"):
                    continue
                meta = {kv["key"]: kv["value"] for kv in entity["metadata"]}
                p = entity["spheres"][0]["pose"]["position"]
                f = json.loads(meta["f"]) if entity["arrows"] else None
                agents.append(
                    AgentDrawn(meta["agent_id"], meta["state"], (p["x"], p["y"]),
                               None if f is None else (f[0], f[1]))
                )  # fmt: skip
            times.append(log_ns)
            frames.append(agents)

    topics: dict[int, str] = {}
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    take(builder.feed(topics.get(record.channel_id, ""), record.log_time,
                                      record.data))  # fmt: skip
        except Exception as exc:  # a truncated record: draw what is there (read_record warns)
            log.debug("%s: stopped reading at %r", path, exc)
    take(builder.finish())
    return times, frames


def frame_times(record: RunRecord, fps: float) -> np.ndarray:
    """The sim times of the frames: every 1/fps from the first state to the last."""
    t0 = float(record.states[0]["t"])
    n = math.floor(record.duration * fps + 1e-9) + 1
    return t0 + np.arange(n) / fps


def _world(pose: list[float], r: tuple[float, float]) -> tuple[float, float]:
    x, y, theta = pose
    c, s = math.cos(theta), math.sin(theta)
    return x + c * r[0] - s * r[1], y + s * r[0] + c * r[1]


def _rotate(theta: float, v: tuple[float, float]) -> tuple[float, float]:
    c, s = math.cos(theta), math.sin(theta)
    return c * v[0] - s * v[1], s * v[0] + c * v[1]


def _event_list(record: RunRecord) -> list[tuple[float, str, str]]:
    """(t, kind, text) of the events worth marking, the scheduled faults among them."""
    out = [
        (float(e["t"]), str(e["kind"]), f"{float(e['t']):6.2f} s  {e['kind']} {e['agent_id']}")
        for e in record.events
        if e.get("kind") in EVENT_MARKS
    ]
    for fault in record.scenario.get("faults") or []:
        if isinstance(fault, dict) and "t" in fault:
            t = float(fault["t"])
            who = "+".join(fault.get("agents") or [])
            out.append((t, "fault", f"{t:6.2f} s  {fault.get('kind', 'fault')} {who}"))
    return sorted(out)


def animate(run: str | Path, out: str | Path, fps: float = FPS) -> Path:
    """Write the run's animation to ``out`` (.gif, or .mp4 where ffmpeg exists). Returns out."""
    path = resolve_record_path(run)
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"{out}: the animation is written as .gif or .mp4")
    ffmpeg = shutil.which("ffmpeg")
    if suffix == ".mp4" and ffmpeg is None:
        raise ValueError(f"{out}: .mp4 needs ffmpeg (apt-get install ffmpeg); or write a .gif")
    record = read_record(path)
    if len(record.states) < 2:
        raise ValueError(f"{path}: fewer than two /state messages to animate")
    frames = _render(path, record, frame_times(record, fps))
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        _write_gif(out, frames, fps)
    else:
        assert ffmpeg is not None
        _write_mp4(ffmpeg, out, frames, fps)
    log.info("wrote %s: %d frames", out, len(frames))
    return out


def _write_gif(out: Path, frames: list[np.ndarray], fps: float) -> None:
    """One palette for every frame (from the first), no dithering: flat colours, small files."""
    images = [Image.fromarray(f[:, :, :3]) for f in frames]
    palette = images[0].quantize(colors=GIF_COLOURS, dither=Image.Dither.NONE)
    quantized = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    quantized[0].save(out, save_all=True, append_images=quantized[1:], loop=0,
                      duration=round(1000 / fps), optimize=False)  # fmt: skip


def _write_mp4(ffmpeg: str, out: Path, frames: list[np.ndarray], fps: float) -> None:
    height, width = frames[0].shape[:2]
    cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgba",
           "-s", f"{width}x{height}", "-r", f"{fps:g}", "-i", "-", "-pix_fmt", "yuv420p",
           "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
    assert proc.stdin is not None
    try:
        for frame in frames:
            proc.stdin.write(frame.tobytes())
    finally:
        proc.stdin.close()
        code = proc.wait(FFMPEG_TIMEOUT)
    if code != 0:
        raise RuntimeError(f"ffmpeg exited {code} writing {out}")


def _render(path: Path, record: RunRecord, times: np.ndarray) -> list[np.ndarray]:
    """The frames as RGBA arrays: the still parts drawn once, the moving ones blitted on."""
    state_t = record.state_array("t").tolist()
    poses = record.state_array("pose")
    error_norm = record.state_array("error_norm")
    scene_ns, scene_agents = _scene_updates(path)
    obj = record.scenario.get("object")
    R = float(obj["R"]) if isinstance(obj, dict) and "R" in obj else 0.2
    target = record.scenario.get("target")
    events = _event_list(record)

    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes(AXES_RECT)
    reach = 1.6 * R
    xs = [float(poses[:, 0].min()), float(poses[:, 0].max())]
    ys = [float(poses[:, 1].min()), float(poses[:, 1].max())]
    if isinstance(target, list) and len(target) == 3:
        xs.append(float(target[0]))
        ys.append(float(target[1]))
    # limits widened to the axes' own aspect, so that a metre is as long in x as in y
    x0, x1, y0, y1 = min(xs) - reach, max(xs) + reach, min(ys) - reach, max(ys) + reach
    ratio = (AXES_RECT[2] * FIGSIZE[0]) / (AXES_RECT[3] * FIGSIZE[1])
    if (x1 - x0) < ratio * (y1 - y0):
        pad = (ratio * (y1 - y0) - (x1 - x0)) / 2
        x0, x1 = x0 - pad, x1 + pad
    else:
        pad = ((x1 - x0) / ratio - (y1 - y0)) / 2
        y0, y1 = y0 - pad, y1 + pad
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    # arrows: the run's 90th percentile force is R long (1 N = scale m), noted on the frame
    norms = [math.hypot(*a.f) for agents in scene_agents for a in agents if a.f is not None]
    scale = R / max(float(np.percentile(norms, 90)) if norms else 1.0, 1e-9)
    ax.text(0.99, 0.98, f"arrows: 1 N = {scale:.3g} m", transform=ax.transAxes, va="top",
            ha="right", fontsize=8)  # fmt: skip
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    name = record.scenario.get("run") or path.parent.name
    agents = len(record.scenario.get("agents") or [])
    ax.set_title(f"{name}: {record.scenario.get('clock', '')}, {agents} agents", fontsize=10)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)

    disc = Circle((0, 0), R, facecolor=OBJECT_FILL, edgecolor="none", zorder=2)
    ax.add_patch(disc)
    moving: list = [disc]
    if isinstance(target, list) and len(target) == 3:
        tx, ty, ttheta = (float(v) for v in target)
        hx, hy = _world([tx, ty, ttheta], (R, 0.0))
        moving.append(ax.add_patch(Circle((tx, ty), R, fill=False, ls="--", color="black",
                                          lw=1, alpha=0.7, zorder=3)))  # fmt: skip
        moving += ax.plot([tx, hx], [ty, hy], ls="--", color="black", lw=1, alpha=0.7, zorder=3)
    trajectory = ax.plot([], [], color=TRAJECTORY_COLOUR, lw=1.2, zorder=1)[0]
    heading = ax.plot([], [], "o", color="white", ms=4, zorder=3)[0]
    clock = ax.text(0.01, 0.98, "", transform=ax.transAxes, va="top", family="monospace")
    event_text = ax.text(0.99, 0.02, "", transform=ax.transAxes, va="bottom", ha="right",
                         family="monospace", fontsize=8)  # fmt: skip
    moving += [trajectory, heading, clock, event_text]

    frames = []
    for t in times.tolist():
        i = max(0, bisect_right(state_t, t + 1e-9) - 1)
        pose = poses[i].tolist()
        trajectory.set_data(poses[: i + 1, 0], poses[: i + 1, 1])
        disc.set_center((pose[0], pose[1]))
        heading.set_data(*([v] for v in _world(pose, (0.8 * R, 0.0))))
        shown = [e for e in events if e[0] <= t + 1e-9]
        event_text.set_text("\n".join(text for _, _, text in shown[-EVENT_LINES:]))
        clock.set_text(f"t = {t:5.2f} s   ||e|| = {error_norm[i]:.3g}")
        extra = []
        j = bisect_right(scene_ns, round(t * 1e9) + 1) - 1
        for agent in scene_agents[j] if j >= 0 else []:
            colour = STATE_COLOURS[agent.state][:3]
            px, py = _world(pose, agent.r)
            if agent.f is not None and any(agent.f):
                fx, fy = _rotate(pose[2], agent.f)
                arrow = FancyArrow(px, py, scale * fx, scale * fy, width=0.006,
                                   head_width=0.025, head_length=0.02,
                                   length_includes_head=True, color=colour, zorder=4)  # fmt: skip
                extra.append(arrow)
            extra.append(Circle((px, py), AGENT_RADIUS, color=colour, zorder=5))
        for te, kind, _ in shown:
            k = max(0, bisect_right(state_t, te + 1e-9) - 1)
            marker, colour = EVENT_MARKS[kind]
            extra += ax.plot([poses[k, 0]], [poses[k, 1]], marker, color=colour, ms=8, zorder=6)
        for artist in extra:
            if isinstance(artist, Patch):
                ax.add_patch(artist)
        canvas.restore_region(background)
        for artist in [*moving, *extra]:
            ax.draw_artist(artist)
        frames.append(np.asarray(canvas.buffer_rgba()).copy())
        for artist in extra:
            artist.remove()
    return frames
