"""The live view's cost to the plant's tick: lockstep runs with and without ``--view``.

The same lockstep scenario is run ``--repeats`` times each way, interleaved (off, on, off, on,
...) so that a machine's load drifts over both alike; each run's wall time per tick comes from
its own summary (1 / (rate x real_time_factor)). With the view, deploy/live_view.py's LiveView
follows the run (the plant's PlantView frames on plant/view, and its events) and one client
reads its SSE stream as a browser would; the frames that client received are counted, so a
view that drew nothing cannot pass for a free one. Prints a markdown table: per way the median,
the spread (min-max) and the single runs, then the median of the paired differences (each
"on" run less the "off" run just before it) with their spread
(``eciton bench view [--agents 4] [--duration 5] [--repeats 3]``).
"""

from __future__ import annotations

import argparse
import http.client
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from deploy.launcher import Launcher, RunSpec, rim_agents
from deploy.live_view import LiveView


def _reader(port: int, stop: threading.Event, frames: list[int]) -> None:
    """A browser's share of the work: read the SSE stream until told to stop, counting the
    frames in ``frames[0]``."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", "/frames")
    resp = conn.getresponse()
    while not stop.is_set():
        try:
            line = resp.readline()
        except TimeoutError:
            continue
        if not line:
            break
        if line.startswith(b"data: "):
            frames[0] += 1
    conn.close()


def one_run(agents: int, duration: float, view: bool, out: Path) -> tuple[float, int]:
    """One lockstep run; returns its wall time per tick [ms] and the frames the SSE reader
    received (0 without the view)."""
    spec = RunSpec(
        run=f"view-cost-{'on' if view else 'off'}-{time.monotonic_ns()}",
        agents=rim_agents([360.0 * k / agents for k in range(agents)], 0.2),
        out_dir=out,
        clock="lockstep",
        duration=duration,
        end_on_settle=False,
    )
    live = LiveView(0) if view else None
    stop = threading.Event()
    frames = [0]
    reader = None
    if live is not None:
        reader = threading.Thread(
            target=_reader, args=(live.server.port, stop, frames), daemon=True
        )
        reader.start()
    try:
        with Launcher(spec, on_plant_up=None if live is None else live.attach) as launcher:
            launcher.start()
            summary = launcher.wait(timeout=duration * 50 + 60)
    finally:
        stop.set()
        if live is not None:
            live.close()
        if reader is not None:
            reader.join(timeout=10)
    return 1000.0 / (spec.rate * summary["real_time_factor"]), frames[0]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agents", type=int, default=4, help="agents on the rim (4)")
    p.add_argument("--duration", type=float, default=5.0, help="sim seconds per run (5)")
    p.add_argument("--repeats", type=int, default=3, help="runs each way, interleaved (3)")


def run(args: argparse.Namespace) -> int:
    if args.agents < 1 or args.duration <= 0 or args.repeats < 1:
        print("eciton bench view: --agents >= 1, --duration > 0, --repeats >= 1", file=sys.stderr)
        return 2
    times: dict[bool, list[float]] = {False: [], True: []}
    frames: list[int] = []
    with tempfile.TemporaryDirectory(prefix="view-cost-") as tmp:
        for _ in range(args.repeats):
            for view in (False, True):
                ms, n = one_run(args.agents, args.duration, view, Path(tmp))
                times[view].append(ms)
                if view:
                    frames.append(n)
    print(f"lockstep, {args.agents} agents, {args.duration:g} sim s, {args.repeats} runs each\n")
    print("| view | wall per tick [ms], median | spread (min-max) [ms] | runs [ms] |")
    print("| ---- | -------------------------- | --------------------- | --------- |")
    for view in (False, True):
        ms = times[view]
        runs = ", ".join(f"{v:.3f}" for v in ms)
        name = "on (LiveView + one SSE reader)" if view else "off"
        spread = f"{min(ms):.3f}-{max(ms):.3f}"
        print(f"| {name} | {statistics.median(ms):.3f} | {spread} | {runs} |")
    diffs = [on - off for off, on in zip(times[False], times[True], strict=True)]
    print(
        f"\non - off, paired runs: median {statistics.median(diffs):+.3f} ms per tick "
        f"(min {min(diffs):+.3f}, max {max(diffs):+.3f}); frames the SSE reader received per "
        f"run with the view: {', '.join(str(n) for n in frames)}"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "view",
        help="the live view's cost to the lockstep tick: runs with and without --view",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.bench.view_cost", description=__doc__)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
