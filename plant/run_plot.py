"""The plot of one recorded run (`eciton plot`, and the PNG `eciton run` writes): a figure for a
report.

A title with N, the formation (mounting angles) and the gains; x, y, theta, ||e|| and each
agent's applied force against sim time (beyond AGENTS_DRAWN agents, the median and the
10-90 % band over the agents, with the agents hit by faults drawn one by one); the object's
x-y path; every fault drawn at the time
it was asked for (the plant's `fault` events: data.asked_t, agents, fault_kind) with its kind
and agents, and its detection (the first leave or stale of one of its agents after it) beside
it; the other changes of who acts (a join after the start, a leave, a stale, a return) and the
stability verdict of each (the plant's `verdict` events); the legend in an axes of its own, off
the curves.

``event_marks`` (what is marked, and its label), ``label_rows`` (where each label goes, so that
labels close in time are never drawn over one another or merged) and ``plot_title`` are pure
functions of the record's contents; ``figure`` draws them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from plant.actuators import fault_event_agents
from plant.record import RunRecord
from plant.verdict import ids_text

SETTLING_THRESHOLD = 0.01  # ||e|| below which a run counts as settled (the dashed line)
ANGLES_SHOWN = 12  # mounting angles listed in the title; more are shortened
AGENTS_IN_LEGEND = 12  # beyond this many agents their forces share one legend entry
AGENTS_DRAWN = 32  # beyond this many agents, their forces' median and 10-90 % band instead
FAULTED_DRAWN = 12  # at most this many agents hit by faults drawn one by one over the band
CHARS_ACROSS = 120  # characters of label text that fit across the time axis
MAX_ROWS = 14  # label rows in the event strip; beyond, labels share the row freed first

# How each mark is drawn: (colour, line style) of its vertical line across the time axes.
MARK_STYLE = {
    "fault": ("tab:red", "-"),
    "fault_end": ("tab:red", ":"),
    "detected": ("tab:orange", "--"),
    "join": ("tab:green", "-"),
    "leave": ("tab:orange", ":"),
    "stale": ("tab:orange", ":"),
    "recovered": ("tab:green", "--"),
    "verdict": ("tab:gray", ":"),
    "unstable": ("tab:purple", "-"),
}
MARK_LEGEND = {
    "fault": "fault, when asked",
    "fault_end": "fault window ends",
    "detected": "fault detected by the plant",
    "join": "agent joins",
    "leave": "agent leaves / goes stale",
    "stale": "agent leaves / goes stale",
    "recovered": "agent back",
    "verdict": "verdict: stable",
    "unstable": "verdict: unstable or degenerate",
}
DETECTED_BY = {"leave": "left", "stale": "stale", "barrier_timeout": "no answer"}


@dataclass(frozen=True)
class Mark:
    """One thing marked on the time axis."""

    t: float  # [s sim]
    kind: str  # a key of MARK_STYLE
    label: str
    agents: tuple[str, ...] = ()


def _verdict_mark(t: float, data: dict) -> Mark:
    n = len(data.get("acting") or [])
    if data.get("adaptive"):
        word = "not analysed"
    elif data.get("stable") is None:
        word = "no verdict"
    elif not data["stable"]:
        word = "UNSTABLE"
    elif not data.get("sampled_stable", True):
        word = "UNSTABLE as sampled"
    else:
        word = "stable"
    degenerate = str(data.get("degenerate") or "").split(":")[0]
    if degenerate:
        word += f" ({degenerate})"
    kind = "verdict" if word == "stable" else "unstable"
    return Mark(t, kind, f"-> {n} acting: {word}", tuple(data.get("acting") or ()))


def event_marks(events: Iterable[dict]) -> list[Mark]:
    """The marks of a run's events, in time order, one per event (never merged).

    A `fault` is marked at data.asked_t with its kind, its agents and its duration; the first
    leave, stale or barrier_timeout of one of its agents after it is its detection, labelled
    with the delay; other leaves, stales and returns are marked as they are, joins only after
    the run's start (the starting formation is the title's), and each `verdict` after the
    start (the starting one only when it is not plainly stable).
    """
    marks: list[Mark] = []
    due: dict[str, tuple[str, float]] = {}  # agent -> (fault kind, its time) not yet detected
    started = False
    first_verdict = True  # the starting formation's
    for ev in events:
        kind = str(ev.get("kind") or "")
        t = float(ev.get("t") or 0.0)
        agent = str(ev.get("agent_id") or "")
        data = ev.get("data") or {}
        if kind == "start":
            started = True
        elif kind in ("fault", "fault_end"):
            fault_kind = str(data.get("fault_kind") or ev.get("detail") or "fault")
            agents = tuple(fault_event_agents(data, agent))
            who = f" {ids_text(agents)}" if agents else ""
            if kind == "fault_end":
                marks.append(Mark(t, "fault_end", f"{fault_kind}{who} ends", agents))
                continue
            at = data.get("asked_t")
            at = t if at is None else float(at)
            duration = data.get("duration")
            span = "" if duration is None else f" for {float(duration):g} s"
            marks.append(Mark(at, "fault", f"{fault_kind}{who}{span}", agents))
            for a in agents:
                due[a] = (fault_kind, at)
        elif kind in DETECTED_BY and agent:
            if agent in due:
                fault_kind, at = due.pop(agent)
                late = f" +{1e3 * (t - at):.0f} ms" if t >= at else ""
                label = f"{agent} {DETECTED_BY[kind]}{late} ({fault_kind})"
                marks.append(Mark(t, "detected", label, (agent,)))
            else:
                marks.append(
                    Mark(t, "leave" if kind == "leave" else "stale", f"{agent} "
                         f"{DETECTED_BY[kind]}", (agent,))
                )  # fmt: skip
        elif kind in ("recovered", "barrier_rejoin") and agent:
            marks.append(Mark(t, "recovered", f"{agent} back", (agent,)))
        elif kind == "join" and started and agent:
            marks.append(Mark(t, "join", f"{agent} joined", (agent,)))
        elif kind == "verdict" and started:
            mark = _verdict_mark(t, data)
            if not (first_verdict and mark.kind == "verdict"):  # a plain "stable" at the start
                marks.append(mark)  # is not marked: the title gives that formation
            first_verdict = False
    return sorted(marks, key=lambda m: m.t)


MARKS_LABELLED = 60  # beyond this many marks, the churn of who acts is drawn unlabelled
# What goes unlabelled first, tier by tier, until no more than MARKS_LABELLED are left; faults
# are always labelled.
CHURN_TIERS = (("leave", "stale", "recovered", "verdict"), ("unstable",), ("detected", "join"))
CHURN_TEXT = "changes of who acts and their verdicts, unlabelled (eciton show lists them)"


def split_marks(marks: list[Mark]) -> tuple[list[Mark], list[Mark]]:
    """(the marks labelled one by one, the churn drawn as unlabelled ticks). Up to
    MARKS_LABELLED marks every one is labelled; beyond (an overloaded swarm's agents going
    stale and back by the thousand), first the leaves, stales, returns and stable verdicts
    go unlabelled, then the unstable verdicts, then the detections and joins, until few
    enough are left: the faults themselves are always labelled."""
    churn_kinds: set[str] = set()
    for tier in CHURN_TIERS:
        if sum(m.kind not in churn_kinds for m in marks) <= MARKS_LABELLED:
            break
        churn_kinds.update(tier)
    return (
        [m for m in marks if m.kind not in churn_kinds],
        [m for m in marks if m.kind in churn_kinds],
    )


def label_rows(
    marks: Sequence[Mark], span: float, chars_across: int = CHARS_ACROSS, max_rows: int = MAX_ROWS
) -> list[int]:
    """The row of each mark's label in the event strip (``marks`` in time order).

    A label takes len(label) + 2 characters of the time axis, ``span`` seconds being
    ``chars_across`` characters; each goes to the first row free at its time, so labels that
    would overlap (simultaneous events among them) go to different rows. Past ``max_rows`` a
    label goes to the row that frees first.
    """
    per_char = (span if span > 0 else 1.0) / chars_across
    ends: list[float] = []  # the time at which each row is free again
    rows = []
    for m in marks:
        end = m.t + (len(m.label) + 2) * per_char
        free = [r for r, e in enumerate(ends) if e <= m.t]
        if free:
            row = free[0]
        elif len(ends) < max_rows:
            row = len(ends)
            ends.append(0.0)
        else:
            row = min(range(len(ends)), key=lambda r: ends[r])
        ends[row] = end
        rows.append(row)
    return rows


def _angle(r: Sequence[float]) -> float:
    return math.degrees(math.atan2(float(r[1]), float(r[0]))) % 360.0


def _angles_text(angles: list[str]) -> str:
    if len(angles) > ANGLES_SHOWN:
        angles = [*angles[:4], "...", *angles[-2:]]
    return ", ".join(angles)


def plot_title(scenario: dict, name: str, complete: bool = True) -> str:
    """ "NAME: N = 4, decentralized, K_p = 10, K_d = 5, lockstep at 100 Hz" over "formation:
    0°, 90°, 100°, 220°; j0 at 45° joins at t = 1 s" (what the scenario says of them)."""
    agents = scenario.get("agents")
    listed = agents if isinstance(agents, list) else []
    n = len(listed) if listed else agents if isinstance(agents, int) else None
    head = [f"{name}" + ("" if complete else " (truncated record)") + ":"]
    parts = [] if n is None else [f"N = {n}"]
    if scenario.get("controller"):
        parts.append(str(scenario["controller"]))
    gains = scenario.get("gains") or {}
    kp, kd = gains.get("K_p", scenario.get("kp")), gains.get("K_d", scenario.get("kd"))
    if kp is not None and kd is not None:
        parts.append(f"K_p = {float(kp):g}, K_d = {float(kd):g}")
    clock, rate = scenario.get("clock"), scenario.get("rate")
    if clock or rate:
        parts.append(" ".join(x for x in (clock, None if rate is None else f"at {rate:g} Hz") if x))
    lines = [" ".join(head + [", ".join(parts)]).rstrip(":")]
    with_r = [a for a in listed if isinstance(a, dict) and a.get("r") is not None]
    if with_r:
        formation = "formation: " + _angles_text([f"{_angle(a['r']):.4g}°" for a in with_r])
        radii = {round(math.hypot(*map(float, a["r"])), 9) for a in with_r}
        if len(radii) == 1:
            formation += f" at |r| = {radii.pop():.3g} m"
        joins = [j for j in scenario.get("joins") or [] if isinstance(j, dict) and "r" in j]
        if joins:
            formation += "; " + ", ".join(
                f"{j.get('agent_id', '?')} at {_angle(j['r']):.4g}° joins at "
                f"t = {float(j.get('t', 0.0)):g} s"
                for j in joins
            )
        lines.append(formation)
    return "\n".join(lines)


@dataclass
class PlotInfo:
    """What ``figure`` drew, for its caller and its tests."""

    title: str
    marks: list[Mark]
    rows: list[int]
    time_axes: list[Axes] = field(default_factory=list)
    path_axes: Axes | None = None
    legend_axes: Axes | None = None
    force_agents: list[str] = field(default_factory=list)  # agents whose |f_i| is a line
    churn: list[Mark] = field(default_factory=list)  # marks drawn unlabelled (split_marks)


def force_matrix(record: RunRecord) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(t of each state, the agents that acted, |f| of shape (len(t), len(agents))): each
    agent's applied |f_i| at each tick, NaN where it did not act."""
    times = record.state_array("t")
    row = {float(t): i for i, t in enumerate(times)}
    agents = sorted({str(f["agent_id"]) for f in record.forces})
    col = {a: j for j, a in enumerate(agents)}
    out = np.full((len(times), len(agents)), np.nan)
    for f in record.forces:
        i = row.get(float(f["t"]))
        if i is not None:
            out[i, col[str(f["agent_id"])]] = float(np.hypot(*f["f"][:2]))
    return times, agents, out


def _force_panel(ax: Axes, record: RunRecord, marks: list[Mark]) -> list[str]:
    """Each agent's applied |f_i| against sim time, up to AGENTS_DRAWN of them; more are drawn
    as the median and the 10-90 % band over the agents acting at each tick, with the agents a
    fault hit drawn one by one over them. Returns the agents drawn one by one."""
    t, agents, f = force_matrix(record)
    if len(agents) <= AGENTS_DRAWN:
        colours = _agent_colours(agents)
        for j, agent in enumerate(agents):
            label = agent if len(agents) <= AGENTS_IN_LEGEND else None
            ax.plot(t, f[:, j], lw=0.9, color=colours[agent], label=label)
        if len(agents) > AGENTS_IN_LEGEND:
            ax.plot([], [], color="tab:gray", label=f"|f_i| of {len(agents)} agents")
        return agents
    acting = np.isfinite(f).any(axis=1)
    low, median, high = np.full((3, len(t)), np.nan)
    if acting.any():
        low[acting], median[acting], high[acting] = np.nanpercentile(
            f[acting], (10.0, 50.0, 90.0), axis=1
        )
    ax.fill_between(t, low, high, color="tab:gray", alpha=0.35, lw=0,
                    label=f"|f_i|, 10-90 % of {len(agents)} agents")  # fmt: skip
    ax.plot(t, median, color="black", lw=1.0, label="|f_i|, median over the agents")
    hit = [a for a in dict.fromkeys(a for m in marks if m.kind == "fault" for a in m.agents)]
    hit = [a for a in hit if a in agents][:FAULTED_DRAWN]
    colours = _agent_colours(hit)
    for a in hit:
        ax.plot(t, f[:, agents.index(a)], lw=0.9, color=colours[a],
                label=f"{a} (hit by a fault)")  # fmt: skip
    return hit


def figure(record: RunRecord, name: str) -> tuple[Figure, PlotInfo]:
    """The run's figure (not yet saved) and what is on it."""
    if not record.states:
        raise ValueError("no /state messages to plot")
    t = record.state_array("t")
    pose = record.state_array("pose")
    error_norm = record.state_array("error_norm")
    target = record.scenario.get("target")
    has_target = isinstance(target, list | tuple) and len(target) == 3
    span = float(t[-1] - t[0]) if len(t) > 1 else 1.0
    marks, churn = split_marks(event_marks(record.events))
    rows = label_rows(marks, span)
    n_rows = max(rows, default=0) + 1
    title = plot_title(record.scenario, name, record.complete)

    fig = Figure(figsize=(16, 12 + 0.15 * n_rows), layout="constrained")
    grid = fig.add_gridspec(
        6, 2, width_ratios=[3.0, 1.4], height_ratios=[0.35 + 0.22 * n_rows, 1, 1, 1, 1, 1.2]
    )
    ax_ev = fig.add_subplot(grid[0, 0])
    axes = [fig.add_subplot(grid[i, 0], sharex=ax_ev) for i in range(1, 6)]
    for i, (ax, label) in enumerate(zip(axes[:3], ("x [m]", "y [m]", "theta [rad]"), strict=True)):
        ax.plot(t, pose[:, i], color="tab:blue", label="object")
        if has_target:
            ax.axhline(float(target[i]), color="black", linestyle="--", lw=1, label="target")
        ax.set_ylabel(label)
    ax_e, ax_f = axes[3], axes[4]
    ax_e.plot(t, error_norm, color="tab:purple", label="||e||")
    ax_e.set_yscale("log")
    ax_e.axhline(SETTLING_THRESHOLD, color="black", linestyle="--", lw=1,
                 label=f"settled (||e|| < {SETTLING_THRESHOLD})")  # fmt: skip
    settling = (record.summary or {}).get("settling_time")
    if isinstance(settling, int | float):
        ax_e.axvline(float(settling), color="black", linestyle=":", lw=1, label="settling time")
    ax_e.set_ylabel("||e||")

    drawn = _force_panel(ax_f, record, marks)
    ax_f.set_ylabel("applied |f_i| [N]")
    ax_f.set_xlabel("sim time [s]")

    for kind in dict.fromkeys(m.kind for m in marks):
        colour, style = MARK_STYLE[kind]
        at = [m.t for m in marks if m.kind == kind]
        for ax in axes:  # one collection per kind: thousands of marks stay cheap to draw
            ax.vlines(at, 0, 1, transform=ax.get_xaxis_transform(), colors=colour,
                      linestyles=style, lw=0.9, alpha=0.8)  # fmt: skip
    _event_strip(ax_ev, marks, rows, n_rows, churn)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    ax_ev.set_xlim(float(t[0]), float(t[-1]) if span > 0 else float(t[0]) + 1.0)

    ax_xy = fig.add_subplot(grid[0:3, 1])
    _path(ax_xy, t, pose, target if has_target else None, marks)

    ax_leg = fig.add_subplot(grid[3:6, 1])
    ax_leg.axis("off")
    handles, labels = _legend_entries([ax_xy, *axes], [*marks, *churn])
    ax_leg.legend(handles, labels, loc="upper left", fontsize="small", frameon=False)
    fig.suptitle(title)
    info = PlotInfo(title, marks, rows, axes, ax_xy, ax_leg, drawn, churn)
    return fig, info


def _agent_colours(agents: list[str]) -> dict[str, tuple]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if len(agents) <= 10 else "viridis"]
    n = max(1, len(agents) - 1)
    return {a: cmap(i % 10 if len(agents) <= 10 else i / n) for i, a in enumerate(agents)}


def _event_strip(
    ax: Axes, marks: list[Mark], rows: list[int], n_rows: int, churn: Sequence[Mark] = ()
) -> None:
    """Each mark's label on its own row, at its time, in its colour; the churn (split_marks)
    as unlabelled ticks on a row below them, with one line saying how many."""
    if churn:
        n_rows += 1
        for kind in dict.fromkeys(m.kind for m in churn):
            colour, _ = MARK_STYLE[kind]
            at = [m.t for m in churn if m.kind == kind]
            ax.vlines(at, n_rows - 1.4, n_rows - 0.6, colors=colour, lw=0.6, alpha=0.6)
        ax.text(0.0, n_rows - 1, f" {len(churn)} {CHURN_TEXT}", color="tab:gray",
                fontsize="small", va="center", ha="left",
                transform=ax.get_yaxis_transform())  # fmt: skip
    for m, row in zip(marks, rows, strict=True):
        colour, _ = MARK_STYLE[m.kind]
        ax.plot([m.t], [row], marker="v" if m.kind == "fault" else "|", color=colour, ms=6)
        ax.text(m.t, row, f" {m.label}", color=colour, fontsize="small", va="center",
                ha="left", clip_on=True)  # fmt: skip
    ax.set_ylim(n_rows - 0.5, -0.5)
    ax.set_yticks([])
    ax.tick_params(labelbottom=False)
    ax.set_ylabel("events", rotation=0, ha="right", va="center")
    if not marks and not churn:
        ax.text(0.5, 0.5, "no faults or membership changes", transform=ax.transAxes,
                ha="center", va="center", color="tab:gray")  # fmt: skip


def _path(ax: Axes, t: np.ndarray, pose: np.ndarray, target, marks: list[Mark]) -> None:
    """The object's x-y path, its start, end and target, and where it was at each fault."""
    x, y = pose[:, 0], pose[:, 1]
    ax.plot(x, y, color="tab:blue", lw=1.2, label="object's path (x, y)")
    ax.plot(x[:1], y[:1], "o", color="tab:blue", label="start")
    ax.plot(x[-1:], y[-1:], "s", color="tab:blue", label="end")
    if target is not None:
        ax.plot([float(target[0])], [float(target[1])], "*", color="black", ms=10,
                label="target")  # fmt: skip
    at = [m.t for m in marks if m.kind == "fault"]
    if at:
        ax.plot(np.interp(at, t, x), np.interp(at, t, y), "v", color="tab:red",
                label="object at a fault")  # fmt: skip
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)


def _legend_entries(axes: list[Axes], marks: list[Mark]) -> tuple[list, list[str]]:
    """Every labelled curve of ``axes`` once, then one entry per kind of mark drawn."""
    handles, labels = [], []
    for ax in axes:
        for h, label in zip(*ax.get_legend_handles_labels(), strict=True):
            if label not in labels:
                handles.append(h)
                labels.append(label)
    for kind in dict.fromkeys(m.kind for m in marks):
        label = MARK_LEGEND[kind]
        if label not in labels:
            colour, style = MARK_STYLE[kind]
            handles.append(Line2D([], [], color=colour, linestyle=style))
            labels.append(label)
    return handles, labels
