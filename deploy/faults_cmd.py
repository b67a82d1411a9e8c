"""`eciton faults`: a fault campaign, scenarios x seeds with a baseline each, J runs side by
side, every run checked against a model (deploy/campaign.py), the results aggregated and
written (deploy/campaign_report.py). docs/campaigns.md describes the command and its report.

A thread pool drives one Launcher per run (each run hermetic: its own run name, so its own
Zenoh namespace, and its own port). Ctrl-C or SIGTERM stops the campaign cleanly: no new run
starts, every running plant is asked to end (SIGTERM, as `eciton run` on Ctrl-C), every
launcher closes and reaps its processes, and the runs that had finished are written and
reported as usual.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import dataclasses
import json
import os
import shlex
import sys
import threading
import time
from pathlib import Path
from typing import Any

from deploy import campaign, campaign_report
from deploy.campaign import PlannedRun
from deploy.launcher import STOP_GRACE, Launcher, write_atomically
from deploy.scenario_args import positive_int

SCENARIOS_DIR = Path(__file__).resolve().parent / "scenarios"
STUDY = "study.toml"  # the paper's campaign: run only when named
RESULTS_STREAM = "results.jsonl"  # one line per run as it finishes
STOP_BOUND = 4 * STOP_GRACE + 30.0  # [s] for running launchers to close after a stop


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "faults",
        help="a fault campaign: scenarios x seeds, each with its baseline, checked and reported",
        description=(
            "Run every SCENARIO (a scenario file, or a campaign file with a [campaign] table "
            "that expands into many) under K seeds, each beside its baseline (the same run "
            "with no faults or joins), J runs side by side. Each run is checked against a "
            "model: the lockstep reference simulator where it models the faults, else the "
            "plant's stability verdict; and for forces after death, leftover processes and a "
            "complete record. Prints a table per scenario and writes OUT/results.csv, "
            "OUT/results.json, OUT/report.md and OUT/plots/. Exit code 0 when every run ran "
            "(flagged runs included), 1 if a scenario could not be read, a run failed, left a "
            "process behind or has no summary in its record, 130 on Ctrl-C (finished runs "
            "kept). See docs/campaigns.md."
        ),
    )
    p.add_argument(
        "scenarios",
        nargs="*",
        metavar="SCENARIO.toml",
        help=f"scenario or campaign files (default: every file in deploy/scenarios/ but {STUDY})",
    )
    p.add_argument(
        "--seeds",
        type=positive_int,
        default=None,
        metavar="K",
        help="K seeds per scenario, from its own seed on (default: a campaign file's seeds, "
        "else 1)",
    )
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=None,
        metavar="J",
        help="runs side by side (default: the number of CPUs)",
    )
    p.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default=None,
        help="override every scenario's clock",
    )
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="where the runs and the report go (default: campaigns/campaign-<time>)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=run)


def pid_alive(pid: int) -> bool:
    """True if pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


class StoppedError(Exception):
    """The campaign was stopped before this run could finish."""


class CampaignRunner:
    """Runs PlannedRuns on a thread pool, one Launcher each; ``stop()`` ends them all."""

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs
        self.stopping = threading.Event()
        self._lock = threading.Lock()
        self._active: dict[str, Launcher] = {}

    def stop(self) -> None:
        """No new run starts; every running plant is asked to end its run (the worker then
        closes its launcher as on any end)."""
        self.stopping.set()
        with self._lock:
            active = list(self._active.values())
        for launcher in active:
            if launcher.plant is not None and launcher.plant.poll() is None:
                with contextlib.suppress(OSError):
                    launcher.plant.terminate()

    def close_all(self) -> None:
        """Last resort (a second Ctrl-C): close every launcher still registered, from here."""
        with self._lock:
            active = list(self._active.values())
        for launcher in active:
            with contextlib.suppress(Exception):
                launcher.close()

    def run_one(self, p: PlannedRun) -> dict[str, Any]:
        """One run and its checks, as a result dict (campaign_report's row)."""
        assert p.spec is not None
        t0 = time.monotonic()
        out = identity(p)
        summary = None
        try:
            if self.stopping.is_set():
                raise StoppedError("stopped before it started")
            with Launcher(p.spec) as launcher:
                with self._lock:
                    self._active[p.run] = launcher
                try:
                    launcher.start()
                    if self.stopping.is_set():
                        raise StoppedError("stopped while starting")
                    summary = launcher.wait()
                finally:
                    with self._lock:
                        self._active.pop(p.run, None)
            if self.stopping.is_set():
                raise StoppedError("stopped before it ended")
        except StoppedError as exc:
            out |= {"status": "interrupted", "error": str(exc)}
        except (RuntimeError, TimeoutError, OSError, ValueError) as exc:
            status = "interrupted" if self.stopping.is_set() else "failed"
            out |= {"status": status, "error": f"{type(exc).__name__}: {exc}"}
        out["wall_s"] = time.monotonic() - t0
        pids = _read_json(p.spec.run_dir / "pids.json")
        if out["status"] is not None:  # interrupted or failed: not checked, but no leftovers
            out["leftovers"] = campaign.leftover_pids(pids, pid_alive)
            return out
        write_atomically(p.spec.run_dir / "summary.json", json.dumps(summary, indent=2))
        record = None
        try:
            from plant.record import read_record

            record = read_record(p.spec.record_path)
        except ValueError as exc:
            out["error"] = f"record unreadable: {exc}"
        out |= campaign.check_run(summary, record, pids, pid_alive)
        out["status"] = "ok"
        return out


def identity(p: PlannedRun) -> dict[str, Any]:
    return {
        "run": p.run,
        "scenario": p.scenario,
        "seed": p.seed,
        "baseline": p.baseline,
        "baseline_run": p.baseline_run,
        "n_agents": p.n_agents,
        "clock": None if p.spec is None else p.spec.clock,
        "status": "bad input" if p.error else None,
        "error": p.error,
        "record": None if p.spec is None else str(p.spec.record_path),
    }


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def execute(
    planned: list[PlannedRun], jobs: int, out_dir: Path, progress: bool = True
) -> tuple[list[dict[str, Any]], BaseException | None]:
    """Run every planned run, J at a time; the results in plan order and the stop signal that
    cut the campaign short (None: it ran to the end). Each finished run's result is appended
    to OUT/results.jsonl as it comes."""
    runner = CampaignRunner(jobs)
    results: dict[str, dict[str, Any]] = {p.run: identity(p) for p in planned}
    todo = [p for p in planned if p.spec is not None]
    stream = out_dir / RESULTS_STREAM
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="run", disable=None, file=sys.stderr, mininterval=0.5)
    pool = cf.ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="campaign")
    futures = {pool.submit(runner.run_one, p): p for p in todo}
    pending = set(futures)
    stopped: BaseException | None = None

    def collect(done: set[cf.Future]) -> None:
        for fut in done:
            p = futures[fut]
            if fut.cancelled():
                results[p.run] |= {"status": "interrupted", "error": "not started"}
                continue
            exc = fut.exception()
            if exc is None:
                r = results[p.run] | fut.result()
            else:  # a launcher closed under its worker at a stop is no failure of the run
                status = "interrupted" if runner.stopping.is_set() else "failed"
                r = results[p.run] | {"status": status, "error": repr(exc)}
            results[p.run] = r
            with stream.open("a") as f:
                f.write(json.dumps(r) + "\n")
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{p.run}: {r['status']}", refresh=False)
            if r["status"] == "failed":
                _say(bar, f"run {p.run} ({p.scenario}, seed {p.seed}) failed: {r['error']}")

    try:
        try:
            while pending:
                done, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
                collect(done)
        except BaseException as exc:  # KeyboardInterrupt, deploy.cli.Terminated
            stopped = exc
            _say(bar, f"stopping the campaign ({type(exc).__name__}): closing every run")
            pool.shutdown(wait=False, cancel_futures=True)
            runner.stop()
            # A future cancelled in the queue never counts as done for cf.wait: take it out.
            cancelled = {f for f in pending if f.cancelled()}
            collect(cancelled)
            pending -= cancelled
            deadline = time.monotonic() + STOP_BOUND
            try:
                while pending and time.monotonic() < deadline:
                    done, pending = cf.wait(pending, timeout=0.5)
                    collect(done)
            except BaseException:  # a second signal: no more waiting for the plants
                _say(bar, "stopping now: closing every launcher")
                runner.close_all()
            else:
                if pending:
                    runner.close_all()
            collect({f for f in pending if f.done()})
            for p in todo:
                if results[p.run]["status"] is None:
                    results[p.run] |= {"status": "interrupted", "error": "closed at the stop"}
    finally:
        pool.shutdown(wait=stopped is None)
        if bar is not None:
            bar.close()
    for p in planned:  # a no-fault scenario whose spec another already ran
        if p.spec is None and p.error is None and p.baseline_run in results:
            same = results[p.baseline_run]
            results[p.run] = (
                same
                | identity(p)
                | {
                    "status": same.get("status"),
                    "error": same.get("error"),
                    "same_as": p.baseline_run,
                    "record": same.get("record"),
                    "n_agents": same.get("n_agents"),
                    "clock": same.get("clock"),
                }
            )
    return [results[p.run] for p in planned], stopped


def _say(bar: Any, text: str) -> None:
    if bar is not None:
        bar.write(text, file=sys.stderr)
    else:
        print(text, file=sys.stderr, flush=True)


def default_scenarios() -> list[str]:
    return [str(p) for p in sorted(SCENARIOS_DIR.glob("*.toml")) if p.name != STUDY]


def run(args: argparse.Namespace) -> int:
    t0 = time.monotonic()
    paths = args.scenarios or default_scenarios()
    out_dir = Path(args.out or time.strftime("campaigns/campaign-%Y%m%d-%H%M%S"))
    jobs = args.jobs or os.cpu_count() or 1
    bad_input: list[str] = []
    scenarios: list[campaign.Scenario] = []
    for path in paths:
        source = campaign.load_source(path)
        if source.error:
            bad_input.append(source.error)
            print(f"eciton faults: error: {source.error}", file=sys.stderr)
        scenarios += source.scenarios
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / RESULTS_STREAM).unlink(missing_ok=True)
    planned = campaign.plan(scenarios, args.seeds, out_dir / "runs", args.clock)
    for p in planned:
        if p.error:
            bad_input.append(f"run {p.run}: {p.error}")
            print(f"eciton faults: error: run {p.run}: {p.error}", file=sys.stderr)
    runnable = sum(p.spec is not None for p in planned)
    print(
        f"campaign {out_dir}: {len(scenarios)} scenarios, {runnable} runs "
        f"({len({p.baseline_run for p in planned if p.baseline_run})} of them baselines), "
        f"{jobs} side by side",
        file=sys.stderr,
        flush=True,
    )
    results, stopped = execute(planned, jobs, out_dir, progress=not args.json)
    meta = {
        "command": shlex.join(["eciton", "faults", *sys.argv[2:]])
        if len(sys.argv) > 1 and sys.argv[1] == "faults"
        else "eciton faults " + shlex.join(paths),
        "scenarios": [dataclasses.asdict(s) for s in scenarios],
        "seeds": args.seeds or "per scenario",
        "jobs": jobs,
        "clock": args.clock,
        "wall_s": time.monotonic() - t0,
        "interrupted": stopped is not None,
        "bad_input": bad_input,
        "out": str(out_dir),
    }
    write_results(results, meta, out_dir, plots=not args.no_plots)
    rows = campaign_report.aggregate(results)
    if args.json:
        print(json.dumps(results_document(results, meta), default=str))
    else:
        table = campaign_report.table_rows(rows)
        print(campaign_report.text_table(campaign_report.TABLE_HEAD, table))
        print(f"report: {out_dir / 'report.md'}", file=sys.stderr)
    if stopped is not None:
        print("interrupted: the runs that had finished are kept", file=sys.stderr)
        signum = getattr(stopped, "signum", None)
        return 128 + signum if signum else 130
    failed = [r for r in results if r.get("status") not in ("ok",)]
    harness = [
        r for r in results
        if r.get("status") == "ok" and (r.get("leftovers") or not r.get("record_complete"))
    ]  # fmt: skip
    return 1 if bad_input or failed or harness else 0


def results_document(results: list[dict[str, Any]], meta: dict[str, Any]) -> dict[str, Any]:
    return {
        "meta": meta,
        "scenarios": campaign_report.aggregate(results),
        "answers": campaign_report.answers(results),
        "runs": results,
    }


def write_results(
    results: list[dict[str, Any]], meta: dict[str, Any], out_dir: Path, plots: bool = True
) -> None:
    """OUT/results.csv, OUT/results.json, OUT/plots/ and OUT/report.md."""
    write_atomically(out_dir / "results.csv", campaign_report.csv_text(results))
    doc = results_document(results, meta)
    write_atomically(out_dir / "results.json", json.dumps(doc, indent=1, default=str))
    written: list[str] = []
    if plots:
        try:
            written = campaign_report.write_plots(results, out_dir)
        except (OSError, ValueError) as exc:
            print(f"eciton faults: plots not written: {exc}", file=sys.stderr)
    write_atomically(out_dir / "report.md", campaign_report.report_markdown(results, meta, written))
