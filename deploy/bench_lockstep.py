"""`eciton bench lockstep`: how much faster than real time the lockstep barrier runs.

For each swarm size N (default 1, 4, 16, 64) one `eciton run --clock lockstep` is started
through the launcher: the plant and N agent processes, N agents evenly spaced on the rim, 100 Hz
control, the whole duration (no end on settling). The figure is the plant's own
`real_time_factor`: sim seconds integrated per wall second of its tick loop (the start-up of the
processes is reported apart, as `cold_start_s`). Targets on a 2-core machine: >= 20x at N = 4
and >= 2x at N = 64. Measures and reports; it asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.launcher import Launcher, RunSpec, rim_agents

DEFAULT_AGENTS = (1, 4, 16, 64)
TARGETS = {4: 20.0, 64: 2.0}  # N -> minimum real-time factor on a 2-core machine
RATE = 100.0  # [Hz] control and tick rate


def _int_list(text: str) -> list[int]:
    try:
        values = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N,N,... (ints), got {text!r}") from None
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"every N must be >= 1, got {text!r}")
    return values


def register(sub: argparse._SubParsersAction) -> None:
    """Add `lockstep` to the `eciton bench` sub-commands."""
    p = sub.add_parser(
        "lockstep",
        help="lockstep real-time factor for N agent processes",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--agents",
        type=_int_list,
        default=list(DEFAULT_AGENTS),
        metavar="N,N,...",
        help="swarm sizes to measure (1,4,16,64)",
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=10.0,
        metavar="S",
        help="sim seconds per run (10, i.e. 1000 ticks at 100 Hz)",
    )
    p.add_argument(
        "--physics-dt",
        type=float,
        default=None,
        metavar="S",
        help="the plant's physics step [s] (default: the plant's lockstep default, one tick)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="keep the runs' records and logs here (default: a temporary directory)",
    )
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")


@dataclass(frozen=True)
class Result:
    agents: int
    real_time_factor: float | None
    ticks_per_s: float | None
    sim_time: float
    wall_time: float
    barrier_timeouts: int
    cold_start_s: float | None
    target: float | None

    @property
    def meets_target(self) -> bool | None:
        if self.target is None or self.real_time_factor is None:
            return None
        return self.real_time_factor >= self.target

    def as_dict(self) -> dict[str, Any]:
        return {**self.__dict__, "meets_target": self.meets_target}


def measure(n: int, seconds: float, out_dir: Path, physics_dt: float | None = None) -> Result:
    """One lockstep run of n agents for `seconds` of sim time; its real-time factor."""
    angles = list(np.arange(n) * 360.0 / n)
    extra = () if physics_dt is None else ("--physics-dt", repr(physics_dt))
    spec = RunSpec(
        run=f"bench-lockstep-{n}-{os.getpid()}-{time.monotonic_ns() % 1_000_000}",
        agents=rim_agents(angles, 0.2),
        out_dir=out_dir,
        rate=RATE,
        clock="lockstep",
        duration=seconds,
        end_on_settle=False,
        extra_plant_args=extra,
    )
    with Launcher(spec) as launcher:
        launcher.start()
        s = launcher.wait(timeout=seconds * 20 + 120)
    rtf = s.get("real_time_factor")
    wall = float(s["wall_time"])
    return Result(
        agents=n,
        real_time_factor=rtf,
        ticks_per_s=s["ticks"] / wall if wall > 0 else None,
        sim_time=float(s["sim_time"]),
        wall_time=wall,
        barrier_timeouts=int(s["barrier_timeouts"]),
        cold_start_s=s.get("cold_start_s"),
        target=TARGETS.get(n),
    )


def _fmt(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def print_table(results: list[Result], seconds: float) -> None:
    print(f"lockstep real-time factor, {RATE:g} Hz control, {seconds:g} sim s per run, "
          f"{os.cpu_count()} CPUs")  # fmt: skip
    print(f"{'N':>4} {'RTF':>8} {'ticks/s':>9} {'wall s':>8} {'timeouts':>9} "
          f"{'cold start s':>13} {'target':>8}")  # fmt: skip
    for r in results:
        verdict = "" if r.target is None else (
            f">={r.target:g}x " + ("ok" if r.meets_target else "MISSED")
        )  # fmt: skip
        print(
            f"{r.agents:>4} {_fmt(r.real_time_factor, '8.2f')} {_fmt(r.ticks_per_s, '9.0f')} "
            f"{r.wall_time:8.2f} {r.barrier_timeouts:9d} {_fmt(r.cold_start_s, '13.2f')} "
            f"{verdict:>8}"
        )


def run(args: argparse.Namespace) -> int:
    if not (np.isfinite(args.seconds) and args.seconds > 0):
        print("eciton bench lockstep: error: --seconds must be > 0", file=sys.stderr)
        return 2
    results: list[Result] = []
    with tempfile.TemporaryDirectory(prefix="eciton-bench-lockstep-") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        for n in args.agents:
            if not args.json:
                print(f"N = {n} ...", file=sys.stderr, flush=True)
            try:
                results.append(measure(n, args.seconds, out, args.physics_dt))
            except (RuntimeError, TimeoutError) as exc:
                print(f"eciton bench lockstep: N = {n} failed: {exc}", file=sys.stderr)
                return 1
    if args.json:
        print(json.dumps({"seconds": args.seconds, "rate": RATE,
                          "results": [r.as_dict() for r in results]}))  # fmt: skip
    else:
        print_table(results, args.seconds)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.bench_lockstep", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
