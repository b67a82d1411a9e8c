"""`eciton bench faults`: what running a fault campaign side by side buys, and how close its
lockstep runs come to the bus's bound.

One invocation runs the same campaign (default: the shipped study, deploy/scenarios/study.toml;
or the SCENARIO / --campaign files given, as `eciton faults` reads them) twice through
`eciton faults`' own runner (deploy/faults_cmd.py `execute`): once with J = 1, one run at a
time, and once with J = --jobs (default: the number of CPUs) runs side by side. For each pass
it reports the wall time of the runs (plan and report excluded), runs per minute, the steal
and the CPU other processes used meanwhile (busy time less the steal, this process's and its
reaped children's: on a shared machine, other users' load); the speed-up is
wall(J = 1) / wall(J). `--seeds K` or `--quick` (one seed) shrinks the campaign for a quick
look.

The campaign's lockstep runs are set beside the barrier floor (deploy/bench/floor.py
`barrier_ticks_per_s`, the floor of `eciton bench lockstep --floor`): a bare barrier over the
same bus with N echo agents and no physics, firmware, record or launcher monitor. It is
measured at every N of the campaign's lockstep runs, over the ticks of a full run of that N
(duration x rate), --floor-repeats times before the first pass, between the passes and after
the last; the bound is the best of these (load from elsewhere only slows a barrier down, and
spreading the measurements keeps one burst of it from setting the bound). Per N and pass the
campaign's figure is the plant's tick rate pooled over its runs: all their ticks over all
their tick-loop wall time (the summary's `wall_time`, from the first tick on, as the bare
barrier counts). Its share of the bound is that over the bare barrier's ticks per second; the
J = 1 share is the like-for-like one (the bare barrier runs alone too), the J > 1 share says
what a run keeps while others run beside it. Ticks per second do not depend on the control
rate in lockstep, so runs at another rate compare the same way. A faulted run's barrier is
not the bare barrier's: a killed agent leaves it (fewer answers per tick), a frozen one holds
ticks until the plant drops it. So the runs in which all N agents answered every tick to the
end (no agent dropped, no barrier timeout: the no-fault runs and the motor faults) are shown
again apart, as "all N to the end"; those are like for like with the bare barrier. `loop`
is the share of the runs' own wall time (launch to close) spent in the tick loop; the rest is
start-up, the checks and the stop.

Measures and reports; it asserts nothing. Exit code 1 if a run failed (its figures would be
missing from the table), 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from deploy import campaign
from deploy.bench.floor import barrier_ticks_per_s
from deploy.bench.tick import machine_speed_us, speed_line
from deploy.campaign import PlannedRun
from deploy.host_cpu import StealWindow, system_cpu
from deploy.scenario_args import positive_int

FLOOR_REPEATS = 1  # bare-barrier measurements per N before, between and after the passes
MIN_FLOOR_TICKS = 100
FULL = "all N to the end"  # the rows of the runs that kept every agent in their barrier


def register(sub: argparse._SubParsersAction) -> None:
    """Add `faults` to the `eciton bench` sub-commands."""
    p = sub.add_parser(
        "faults",
        help="a fault campaign at J = 1 and J = CPUs, and its lockstep runs beside the bare "
        "barrier",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenarios",
        nargs="*",
        metavar="SCENARIO.toml",
        help="scenario or campaign files, as `eciton faults` takes them (default: the study, "
        "deploy/scenarios/study.toml)",
    )
    p.add_argument(
        "--campaign",
        action="append",
        default=[],
        metavar="FILE",
        help="a campaign or scenario file to run (may be given more than once; the same as "
        "naming it as SCENARIO)",
    )
    p.add_argument(
        "--seeds",
        type=positive_int,
        default=None,
        metavar="K",
        help="K seeds per scenario (default: each campaign file's own seeds)",
    )
    p.add_argument("--quick", action="store_true", help="one seed per scenario (--seeds 1)")
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=None,
        metavar="J",
        help="runs side by side in the second pass (default: the number of CPUs); the first "
        "pass runs one at a time",
    )
    p.add_argument(
        "--floor-repeats",
        type=positive_int,
        default=FLOOR_REPEATS,
        metavar="R",
        help="bare-barrier measurements per N before the first pass, between the passes and "
        f"after the last; the best is the bound ({FLOOR_REPEATS})",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="keep both passes' runs (DIR/j1, DIR/jJ) and the figures (DIR/bench.json) here "
        "(default: a temporary directory)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")


# --- the figures, from plain inputs ---------------------------------------------------------


@dataclass(frozen=True)
class RunSample:
    """One finished run of a pass, as the figures need it."""

    n_agents: int
    clock: str
    ticks: int
    loop_wall: float  # [s] the plant's tick loop (summary wall_time)
    run_wall: float  # [s] the run from launch to close (the campaign's wall_s)
    barrier_timeouts: int
    dropped: int = 0  # agents the plant dropped from the barrier (left, killed, stale)


@dataclass(frozen=True)
class Pass:
    """One pass of the campaign at J runs side by side."""

    jobs: int
    wall: float  # [s] all its runs, first start to last close
    runs: int  # runs made (shared baselines count once)
    failed: int  # runs not ok (failed or interrupted)
    steal_pct: float | None
    samples: tuple[RunSample, ...]
    others_pct: float | None = None  # [% of all CPUs] used outside this bench and its runs


@dataclass(frozen=True)
class LockstepRow:
    """One N (and subset of its runs) beside the bare barrier, per pass."""

    agents: int
    subset: str  # "all" or "all N to the end"
    runs: int  # of the first pass
    bare_ticks_per_s: float | None
    ticks_per_s: tuple[float | None, ...]  # per pass
    share: tuple[float | None, ...]  # per pass, of the bare barrier's
    loop_share: tuple[float | None, ...]  # per pass: tick loop / run wall


def others_share(wall: float, cpus: int, idle: float, steal: float, ours: float) -> float | None:
    """[% of all CPUs] busy outside this process and its children over ``wall`` seconds: the
    machine's busy time (capacity less idle) less the steal (the kernel counts it as busy but
    in no task) and less ``ours`` (this process's and its reaped children's CPU seconds)."""
    capacity = wall * cpus
    if capacity <= 0:
        return None
    return 100.0 * max(0.0, capacity - idle - steal - ours) / capacity


def _our_cpu_s() -> float:
    """CPU seconds of this process and of every child it has reaped (the runs' plants, agent
    hosts and agents, each reaped up its own chain)."""
    me, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def runs_per_minute(runs: int, wall: float) -> float | None:
    return 60.0 * runs / wall if wall > 0 else None


def speed_up(serial_wall: float, parallel_wall: float) -> float | None:
    """wall(J = 1) / wall(J): how many times faster the side-by-side pass finished."""
    return serial_wall / parallel_wall if serial_wall > 0 and parallel_wall > 0 else None


def pooled_ticks_per_s(samples: Sequence[RunSample]) -> float | None:
    """All the runs' ticks over all their tick-loop wall time (None: no tick-loop time)."""
    wall = sum(s.loop_wall for s in samples)
    return sum(s.ticks for s in samples) / wall if wall > 0 else None


def loop_share(samples: Sequence[RunSample]) -> float | None:
    """The share of the runs' wall time (launch to close) their tick loops took."""
    wall = sum(s.run_wall for s in samples)
    return sum(s.loop_wall for s in samples) / wall if wall > 0 else None


def bare_bound(samples: dict[int, list[float]]) -> dict[int, float | None]:
    """N -> the best (highest) bare-barrier ticks/s measured at N (None: none measured)."""
    return {n: max(v) if v else None for n, v in samples.items()}


def share_of_bound(ticks_per_s: float | None, bare_ticks_per_s: float | None) -> float | None:
    if ticks_per_s is None or not bare_ticks_per_s:
        return None
    return ticks_per_s / bare_ticks_per_s


def lockstep_sizes(planned: Sequence[PlannedRun]) -> dict[int, int]:
    """N -> the ticks a bare barrier at N should run: the median of the planned lockstep runs'
    full length (duration x rate) at N."""
    by_n: dict[int, list[int]] = {}
    for p in planned:
        if p.spec is not None and p.spec.clock == "lockstep":
            by_n.setdefault(p.n_agents, []).append(round(p.spec.duration * p.spec.rate))
    return {n: max(MIN_FLOOR_TICKS, round(statistics.median(t))) for n, t in sorted(by_n.items())}


def lockstep_rows(passes: Sequence[Pass], bare: dict[int, float | None]) -> list[LockstepRow]:
    """Per N of the lockstep runs: every run, then (where some run lost an agent from its
    barrier) the runs in which all N answered every tick to the end (no agent dropped, no
    barrier timeout); each beside the bare barrier's ticks/s at that N."""
    subsets = (("all", lambda s: True), (FULL, lambda s: s.barrier_timeouts == 0 == s.dropped))
    rows: list[LockstepRow] = []
    sizes = sorted({s.n_agents for p in passes for s in p.samples if s.clock == "lockstep"})
    for n in sizes:
        per_pass_all = [[s for s in p.samples if s.clock == "lockstep" and s.n_agents == n]
                        for p in passes]  # fmt: skip
        for subset, keep in subsets:
            chosen = [[s for s in runs if keep(s)] for runs in per_pass_all]
            if subset != "all" and all(
                len(c) == len(a) for c, a in zip(chosen, per_pass_all, strict=True)
            ):
                continue  # every run kept its N: the same runs as "all"
            tps = tuple(pooled_ticks_per_s(c) for c in chosen)
            rows.append(
                LockstepRow(
                    agents=n,
                    subset=subset,
                    runs=len(chosen[0]) if chosen else 0,
                    bare_ticks_per_s=bare.get(n),
                    ticks_per_s=tps,
                    share=tuple(share_of_bound(t, bare.get(n)) for t in tps),
                    loop_share=tuple(loop_share(c) for c in chosen),
                )
            )
    return rows


# --- the table ------------------------------------------------------------------------------


def _fmt(v: float | None, spec: str, scale: float = 1.0) -> str:
    if v is None:
        width = spec.split(".")[0]
        return f"{'n/a':>{width}}" if width.isdigit() else "n/a"
    return format(v * scale, spec)


def format_report(
    title: str, passes: Sequence[Pass], rows: Sequence[LockstepRow], bare_count: int
) -> str:
    lines = [title, ""]
    heads = [f"J={p.jobs}" for p in passes]
    lines.append(f"{'campaign':<20}" + "".join(f"{h:>10}" for h in heads))
    lines.append(f"{'  runs':<20}" + "".join(f"{p.runs:>10d}" for p in passes))
    lines.append(f"{'  wall [s]':<20}" + "".join(f"{p.wall:>10.1f}" for p in passes))
    lines.append(
        f"{'  runs per minute':<20}"
        + "".join(f"{_fmt(runs_per_minute(p.runs, p.wall), '10.1f')}" for p in passes)
    )
    lines.append(
        f"{'  steal [% all]':<20}" + "".join(f"{_fmt(p.steal_pct, '10.1f')}" for p in passes)
    )
    lines.append(
        f"{'  others [% all]':<20}" + "".join(f"{_fmt(p.others_pct, '10.1f')}" for p in passes)
    )
    lines.append(f"{'  runs not ok':<20}" + "".join(f"{p.failed:>10d}" for p in passes))
    for p in passes[1:]:
        s = speed_up(passes[0].wall, p.wall)
        lines.append(
            f"speed-up J={p.jobs} over J={passes[0].jobs}: {_fmt(s, '.2f')}x "
            f"(wall J={passes[0].jobs} / wall J={p.jobs}; at most {p.jobs / passes[0].jobs:g}x "
            f"with {p.jobs} runs side by side)"
        )
    lines.append(
        "others: CPU used outside this bench and its runs during the pass (other users of a "
        "shared machine); above a few % the pass's figures are pessimistic"
    )
    lines.append("")
    if not rows:
        lines.append("no lockstep runs: nothing to set beside the bare barrier")
        return "\n".join(lines)
    lines.append(
        "lockstep runs beside the bare barrier (ticks per wall second of the tick loop, "
        f"pooled over the runs; bare: the best of {bare_count})"
    )
    head = f"{'N':>4}  {'runs':<18} {'n':>3} {'bare ticks/s':>12}"
    for h in heads:
        head += f" {h + ' ticks/s':>12} {h + ' share':>10} {h + ' loop':>9}"
    lines.append(head)
    for r in rows:
        line = f"{r.agents:>4}  {r.subset:<18} {r.runs:>3} {_fmt(r.bare_ticks_per_s, '12.0f')}"
        for tps, share, loop in zip(r.ticks_per_s, r.share, r.loop_share, strict=True):
            line += (
                f" {_fmt(tps, '12.0f')} {_fmt(share, '8.1f', 100)} % {_fmt(loop, '7.1f', 100)} %"
            )
        lines.append(line)
    lines.append(
        "bare: a bare barrier over the same bus with N echo agents, no physics, firmware, "
        "record or launcher monitor (deploy/bench/floor.py): the transport's bound"
    )
    lines.append("share: the runs' ticks/s over the bare barrier's at the same N")
    lines.append("loop: the share of the runs' wall time (launch to close) spent in the tick loop")
    if any(r.subset != "all" for r in rows):
        lines.append(
            f"{FULL}: the runs in which all N agents answered every tick (no agent dropped, "
            "no barrier timeout), like for like with the bare barrier; a killed agent leaves "
            "the barrier, a frozen one holds ticks until it is dropped"
        )
    return "\n".join(lines)


# --- running it -----------------------------------------------------------------------------


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def samples_of(planned: Sequence[PlannedRun], results: Sequence[dict[str, Any]]) -> list[RunSample]:
    """The ok runs that were made (shared baselines once), each with its summary's figures."""
    out: list[RunSample] = []
    for p, r in zip(planned, results, strict=True):
        if p.spec is None or r.get("status") != "ok":
            continue
        summary = _read_json(p.spec.run_dir / "summary.json")
        if summary is None or not summary.get("wall_time"):
            continue
        out.append(
            RunSample(
                n_agents=p.n_agents,
                clock=p.spec.clock,
                ticks=int(summary.get("ticks") or 0),
                loop_wall=float(summary["wall_time"]),
                run_wall=float(r.get("wall_s") or 0.0),
                barrier_timeouts=int(summary.get("barrier_timeouts") or 0),
                dropped=len(summary.get("agents_dropped") or ()),
            )
        )
    return out


def run_pass(
    scenarios: Sequence[campaign.Scenario],
    seeds: int | None,
    jobs: int,
    out_dir: Path,
    progress: bool,
) -> tuple[Pass, BaseException | None]:
    """The campaign once, J = jobs, into out_dir (its runs and results.json)."""
    from deploy.faults_cmd import RESULTS_STREAM, execute, results_document

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / RESULTS_STREAM).unlink(missing_ok=True)
    planned = campaign.plan(scenarios, seeds, out_dir / "runs")
    todo = [p for p in planned if p.spec is not None]
    steal = StealWindow.begin()
    (idle0, steal0, _), cpu0 = system_cpu(), _our_cpu_s()
    t0 = time.monotonic()
    results, stopped = execute(planned, jobs, out_dir, progress=progress)
    wall = time.monotonic() - t0
    steal_pct = steal.share()
    (idle1, steal1, _), cpu1 = system_cpu(), _our_cpu_s()
    others = others_share(wall, os.cpu_count() or 1, idle1 - idle0, steal1 - steal0, cpu1 - cpu0)
    meta = {"jobs": jobs, "seeds": seeds or "per scenario", "wall_s": wall}
    (out_dir / "results.json").write_text(
        json.dumps(results_document(results, meta), indent=1, default=str)
    )
    made = {p.run for p in todo}
    failed = sum(1 for r in results if r["run"] in made and r.get("status") != "ok")
    samples = tuple(samples_of(planned, results))
    return Pass(jobs, wall, len(todo), failed, steal_pct, samples, others), stopped


def measure_bare(
    sizes: dict[int, int], repeats: int, into: dict[int, list[float]], say=lambda text: None
) -> None:
    """Append to into[N] the ticks/s of `repeats` bare barriers of N echo agents over sizes[N]
    ticks, for every N of sizes."""
    for n, ticks in sizes.items():
        say(f"bare barrier: N = {n}, {repeats} x {ticks} ticks ...")
        for _ in range(repeats):
            run = f"bench-faults-floor-{n}-{os.getpid()}-{len(into.setdefault(n, []))}"
            into[n].append(barrier_ticks_per_s(n, ticks, run))


def run(args: argparse.Namespace) -> int:
    from deploy.faults_cmd import SCENARIOS_DIR, STUDY

    def say(text: str) -> None:
        if not args.json:
            print(text, file=sys.stderr, flush=True)

    paths = [*args.scenarios, *args.campaign] or [str(SCENARIOS_DIR / STUDY)]
    seeds = 1 if args.quick else args.seeds
    jobs = args.jobs or os.cpu_count() or 1
    scenarios: list[campaign.Scenario] = []
    for path in paths:
        source = campaign.load_source(path)
        if source.error:
            print(f"eciton bench faults: error: {source.error}", file=sys.stderr)
            return 2
        scenarios += source.scenarios
    planned = campaign.plan(scenarios, seeds, Path("runs"))
    bad = [p for p in planned if p.error]
    if bad:
        print(f"eciton bench faults: error: run {bad[0].run}: {bad[0].error}", file=sys.stderr)
        return 2
    speed_before = machine_speed_us()
    sizes = lockstep_sizes(planned)
    bare_samples: dict[int, list[float]] = {}
    try:  # first: a bare barrier that cannot run fails the bench before the long passes
        measure_bare(sizes, args.floor_repeats, bare_samples, say)
    except (RuntimeError, TimeoutError) as exc:
        print(f"eciton bench faults: the bare barrier failed: {exc}", file=sys.stderr)
        return 1
    passes: list[Pass] = []
    with tempfile.TemporaryDirectory(prefix="eciton-bench-faults-") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        for j in dict.fromkeys((1, jobs)):  # J = 1, then J (once if J is 1)
            say(f"campaign, J = {j} ...")
            p, stopped = run_pass(scenarios, seeds, j, out / f"j{j}", not args.no_progress)
            if stopped is not None:
                print("eciton bench faults: interrupted", file=sys.stderr)
                signum = getattr(stopped, "signum", None)
                return 128 + signum if signum else 130
            passes.append(p)
            try:  # between the passes and after the last
                measure_bare(sizes, args.floor_repeats, bare_samples, say)
            except (RuntimeError, TimeoutError) as exc:  # the earlier ones still stand
                print(f"eciton bench faults: a bare barrier failed: {exc}", file=sys.stderr)
        speed = (speed_before, machine_speed_us())
        bare = bare_bound(bare_samples)
        rows = lockstep_rows(passes, bare)
        doc = {
            "campaign": paths,
            "seeds": seeds,
            "passes": [
                asdict(p) | {"runs_per_minute": runs_per_minute(p.runs, p.wall)} for p in passes
            ],  # fmt: skip
            "speed_up": [speed_up(passes[0].wall, p.wall) for p in passes[1:]],
            "bare_ticks_per_s": bare,
            "bare_samples_ticks_per_s": bare_samples,
            "lockstep": [asdict(r) for r in rows],
            "hot_agent_tick_us": speed,
        }
        if args.out:
            (out / "bench.json").write_text(json.dumps(doc, indent=1))
    if args.json:
        print(json.dumps(doc))
    else:
        names = ", ".join(Path(p).name for p in paths)
        seeds_text = "each file's seeds" if seeds is None else f"{seeds} seed(s)"
        title = (
            f"eciton bench faults: {names} ({len(scenarios)} scenarios, {seeds_text}), "
            f"{os.cpu_count()} CPUs"
        )
        count = max((len(v) for v in bare_samples.values()), default=0)
        print(format_report(title, passes, rows, count))
        print(speed_line(*speed))
    failed = sum(p.failed for p in passes)
    if failed:
        print(f"eciton bench faults: {failed} run(s) not ok: their figures are missing",
              file=sys.stderr)  # fmt: skip
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.bench.faults", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
