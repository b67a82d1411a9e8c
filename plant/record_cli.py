"""`eciton show RUN` and `eciton plot RUN`: read a run record and summarise or plot it.

The CLI dispatcher (deploy/cli.py) calls ``register(subparsers)``; each subcommand sets
``func``, which takes the parsed ``argparse.Namespace`` and returns an exit code (0, or 1 with a
one-line message on stderr when the run cannot be found or read). ``show`` and ``plot`` are plain
functions as well, for notebooks and tests. RUN is a .mcap file, a run directory or a run's name
under ./runs (see ``plant.record.resolve_record_path``); a crashed run's truncated record works too.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg

from plant.record import RUNS_DIR, RunRecord, read_record, resolve_record_path
from plant.run_plot import SETTLING_THRESHOLD, figure
from plant.verdict import IDS_SHOWN, first_and_last, ids_text, summary_line

log = logging.getLogger(__name__)

PRESENCE_KINDS = ("join", "leave", "stale", "recovered", "barrier_rejoin")
BACK_KINDS = ("join", "recovered", "barrier_rejoin")  # an agent acting (again)
MAX_EVENT_ROWS = 100
MAX_VALUE_CHARS = 90

_RUN_HELP = (
    "a run record (.mcap), a run directory holding run.mcap (or the newest *.mcap), or the run's "
    "name as `eciton run` printed it (its directory under --runs-dir)"
)
_RUNS_DIR_HELP = "where `eciton run` wrote its runs (its --out; default ./runs)"


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the "show" and "plot" subcommands to the eciton CLI."""
    show_p = subparsers.add_parser(
        "show",
        help="summarise a recorded run",
        description=(
            "Summarise a recorded run: scenario, duration and ticks, final error, settling "
            "time, agents seen and dropped, the event table (join/leave/stale/end) and "
            "rejections. Works on a crashed run's truncated record."
        ),
    )
    show_p.add_argument("run", metavar="RUN", help=_RUN_HELP)
    show_p.add_argument("--runs-dir", type=Path, default=RUNS_DIR, help=_RUNS_DIR_HELP)
    show_p.add_argument(
        "--json",
        dest="as_json",
        action="store_true",
        help="print the run's /summary object as JSON instead (null if the run crashed)",
    )
    show_p.set_defaults(func=_show_command)

    plot_p = subparsers.add_parser(
        "plot",
        help="plot a recorded run to a PNG",
        description=(
            "Plot x, y, theta (dashed: the scenario's target), ||e|| on a log axis (dashed: "
            f"the {SETTLING_THRESHOLD} settling threshold) and each agent's applied force "
            "against sim time, and the object's x-y path; each fault is marked when it was "
            "asked for, with its kind and agents, and its detection beside it, with every "
            "other change of the acting agents and its stability verdict. The title gives N, "
            "the formation and the gains."
        ),
    )
    plot_p.add_argument("run", metavar="RUN", help=_RUN_HELP)
    plot_p.add_argument("--runs-dir", type=Path, default=RUNS_DIR, help=_RUNS_DIR_HELP)
    plot_p.add_argument(
        "--out",
        metavar="PNG",
        type=Path,
        default=None,
        help="where to write the PNG (default: next to the record, <stem>.png)",
    )
    plot_p.add_argument(
        "--animate",
        metavar="GIF",
        type=Path,
        default=None,
        help="instead, write the run drawn from above as an animation (.gif; .mp4 where ffmpeg "
        "is installed): the object, agents and force arrows, the trajectory, events, a clock",
    )
    plot_p.add_argument(
        "--fps",
        type=float,
        default=None,
        help="animation frames per second of sim time (default 12; fewer: a smaller file)",
    )
    plot_p.set_defaults(func=_plot_command)


def _show_command(args: argparse.Namespace) -> int:
    try:
        print(show(args.run, as_json=args.as_json, runs_dir=args.runs_dir))
    except (FileNotFoundError, ValueError) as exc:
        print(f"eciton show: {exc}", file=sys.stderr)
        return 1
    return 0


def _plot_command(args: argparse.Namespace) -> int:
    try:
        if args.animate is not None:
            from plant.animate import FPS, animate  # matplotlib's Agg and Pillow, only here

            run = resolve_record_path(args.run, args.runs_dir)
            out = animate(run, args.animate, fps=args.fps or FPS)
        else:
            out = plot(args.run, out=args.out, runs_dir=args.runs_dir)
    except (FileNotFoundError, ValueError) as exc:
        print(f"eciton plot: {exc}", file=sys.stderr)
        return 1
    print(out)
    return 0


# -- show -------------------------------------------------------------------------------------


def show(run: str | Path, as_json: bool = False, runs_dir: str | Path = RUNS_DIR) -> str:
    """A readable summary of a recorded run, or (as_json) its /summary object as JSON. RUN is a
    record, a run directory or a run's name under ``runs_dir``."""
    path = resolve_record_path(run, runs_dir)
    record = read_record(path)
    if as_json:
        return json.dumps(record.summary, indent=2, sort_keys=True)
    summary = record.summary or {}
    lines = [f"run            {path}"]
    if record.complete:
        lines.append("record         complete")
    else:
        lines.append("record         TRUNCATED (no footer: the run crashed or is still running)")

    lines.append("scenario")
    for key, value in record.scenario.items():
        lines.append(f"  {key:<12} {_short(value)}")

    lines.append(f"duration       {record.duration:.3f} s sim")
    if record.states:
        first, last = record.states[0], record.states[-1]
        lines.append(f"ticks          {len(record.states)} (seq {first['seq']}..{last['seq']})")
    else:
        lines.append("ticks          0")

    if "final_error" in summary:
        lines.append(f"final error    {_num(summary['final_error'])}")
    elif record.states:
        lines.append(f"final error    {_num(record.states[-1]['error_norm'])} (last state)")
    else:
        lines.append("final error    n/a")

    if record.summary is None:
        lines.append("settling time  n/a (no summary: the run did not finish)")
    else:
        settling = summary.get("settling_time")
        settled = "not settled" if settling is None else f"{_num(settling)} s"
        lines.append(f"settling time  {settled}")
        if "converged" in summary:
            lines.append(f"converged      {'yes' if summary['converged'] else 'no'}")

    seen = _agents_seen(record)
    dropped = _agents_dropped(record.events)
    lines.append(f"agents seen    {len(seen)}: {ids_text(seen) or '-'}")
    lines.append(f"agents dropped {len(dropped)}: {_dropped_text(dropped) or '-'}")

    if record.forces:
        ages = [float(f["age"]) for f in record.forces if "age" in f]
        age = f", state age mean {_num(sum(ages) / len(ages))} s, max {_num(max(ages))} s"
        lines.append(f"forces         {len(record.forces)}{age if ages else ''}")
    lines.append(f"telemetry      {len(record.telemetry)} messages")

    if "rejections" in summary:
        lines.append(f"rejections     {_short(summary['rejections'])}")
    verdicts = summary.get("verdicts") or []
    if verdicts:
        lines.append("changes of the acting agents, each with its verdict")
        changes = [summary_line(d) for d in verdicts]
        where = "every one is in `eciton show --json`, verdicts"
        lines.extend(f"  {line}" for line in first_and_last(changes, where))
    shown = {"final_error", "settling_time", "converged", "rejections", "verdicts"}
    for key, value in summary.items():
        if key not in shown:
            lines.append(f"  {key:<12} {_short(value)}")

    lines.append(f"events         {len(record.events)}")
    if record.events:
        lines.extend(_event_table(record.events))
    return "\n".join(lines)


def _event_table(events: list[dict]) -> list[str]:
    rows = [f"  {'t [s]':>10}  {'kind':<8} {'agent':<10} detail"]
    for ev in events[:MAX_EVENT_ROWS]:
        detail = ev.get("detail", "")
        if ev.get("data"):
            detail = f"{detail} {_short(ev['data'])}".strip()
        row = f"  {float(ev['t']):>10.3f}  {ev.get('kind', ''):<8} "
        rows.append(f"{row}{ev.get('agent_id', '') or '-':<10} {detail}".rstrip())
    if len(events) > MAX_EVENT_ROWS:
        rows.append(f"  ... and {len(events) - MAX_EVENT_ROWS} more")
    return rows


def _agents_seen(record: RunRecord) -> list[str]:
    """The members of the run: the agents the plant counted in (a `join` event) or took a
    force or telemetry from; an id that was only refused (an intruder's) is not one."""
    ids: set[str] = {str(e["agent_id"]) for e in record.events if e.get("kind") == "join"}
    for msgs in (record.forces, record.telemetry):
        ids.update(str(m["agent_id"]) for m in msgs if m.get("agent_id"))
    return sorted(ids)


def _agents_dropped(events: Iterable[dict]) -> dict[str, tuple[str, float]]:
    """Agents whose last presence event is a leave or a stale (not a return after it):
    agent -> (kind, t)."""
    last: dict[str, tuple[str, float]] = {}
    for ev in events:
        if ev.get("kind") in PRESENCE_KINDS and ev.get("agent_id"):
            last[str(ev["agent_id"])] = (str(ev["kind"]), float(ev["t"]))
    return {a: kt for a, kt in sorted(last.items()) if kt[0] not in BACK_KINDS}


def _dropped_text(dropped: dict[str, tuple[str, float]]) -> str:
    """Each dropped agent with its last presence event; beyond IDS_SHOWN of them, the agents
    of each kind together (ids_text) with the span of those events' times."""
    if len(dropped) <= IDS_SHOWN:
        return ", ".join(f"{a} ({kind} at {t:.3f} s)" for a, (kind, t) in dropped.items())
    kinds: dict[str, list[tuple[str, float]]] = {}
    for a, (kind, t) in dropped.items():
        kinds.setdefault(kind, []).append((a, t))
    parts = []
    for kind, at in kinds.items():
        first, last = min(t for _, t in at), max(t for _, t in at)
        when = f"at {first:.3f} s" if first == last else f"at {first:.3f}-{last:.3f} s"
        parts.append(f"{ids_text([a for a, _ in at])} ({kind} {when})")
    return "; ".join(parts)


def _num(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, int | float) else str(value)


def _short(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))
    return text if len(text) <= MAX_VALUE_CHARS else text[: MAX_VALUE_CHARS - 3] + "..."


# -- plot -------------------------------------------------------------------------------------


def plot(run: str | Path, out: Path | None = None, runs_dir: str | Path = RUNS_DIR) -> Path:
    """Plot a run (plant.run_plot.figure) to a PNG; default next to the record. Returns the
    path."""
    path = resolve_record_path(run, runs_dir)
    record = read_record(path)
    if not record.states:
        raise ValueError(f"{path}: no /state messages to plot")
    out = path.with_suffix(".png") if out is None else Path(out)
    name = record.scenario.get("run") or record.scenario.get("name") or path.parent.name
    fig, _info = figure(record, str(name))
    FigureCanvasAgg(fig)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    log.info("wrote %s", out)
    return out
