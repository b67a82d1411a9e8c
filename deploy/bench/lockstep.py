"""`eciton bench lockstep`: how much faster than real time the lockstep barrier runs.

For each swarm size N (default 1, 4, 16, 64) one `eciton run --clock lockstep` is started
through the launcher: the plant and N agent processes, N agents evenly spaced on the rim, 100 Hz
control, the whole duration (no end on settling). The figure is the plant's own
`real_time_factor`: sim seconds integrated per wall second of its tick loop (the start-up of the
processes is reported apart, as `cold_start_s`). Targets on a 2-core machine: >= 20x at N = 4
and >= 2x at N = 64. Beyond 4 agents the gains are Table 1's times 4 / N (bench_gains), the
N = 4 closed loop at every N: with fixed gains the loop diverges past 64 agents.

With --agents-per-process K,K,... each N is run once per K with the agents K to a process
(agent_fw/group.py); the targets are judged for K = 1 only.

With --floor, each N is also measured without Eciton on top: a bare barrier over the same bus
with N echo agents and no physics, firmware, record or launcher monitor (the barrier floor of
deploy/bench/floor.py). That is the transport's ceiling on this machine; the lockstep figure
can only sit below it. Its "of bare" column is the run's RTF as a share of it.

With --firmware-floor (and --floor), the same bare barrier is measured once more with the
firmware in place of the echo agents (booted, stepping on every state, K to a process): no
physics, record or launcher monitor. Its share of the bare barrier is the agents' own cost;
what the run loses below it is the plant's (physics, bookkeeping, the record writer).

The lines under the table then say, for each target, whether the bare barrier met it too:
where it did not, no change to Eciton's own code can be expected to meet it on this machine.

With --keep-cpus-awake, each N is also run with one SCHED_IDLE busy loop per CPU
(deploy/bench/keep_awake.py), reported beside the plain figure. On a VM that halts idle vCPUs
it shows how much of a tick is spent waking them. The targets are judged on the plain figure.

The steal column is the share of all CPUs' time the VM's host took during each run
(/proc/stat, deploy/host_cpu.py).

Measures and reports; it asserts nothing.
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

from deploy import scenario_args
from deploy.bench import keep_awake
from deploy.bench.floor import FIRMWARE_PROGRAM, barrier_ticks_per_s
from deploy.bench.tick import machine_speed_us, speed_line
from deploy.host_cpu import StealWindow
from deploy.launcher import Launcher, RunSpec, rim_agents
from plant.process import PLANT_COST_FILE

DEFAULT_AGENTS = (1, 4, 16, 64)
TARGETS = {4: 20.0, 64: 2.0}  # N -> minimum real-time factor on a 2-core machine
RATE = 100.0  # [Hz] control and tick rate
PAPER_GAINS = (10.0, 5.0)  # (K_p, K_d) of the paper's Table 1
GAINS_REFERENCE_N = 4  # beyond this many agents the gains are scaled down (bench_gains)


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
        type=scenario_args.count_list,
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
        "--floor",
        action="store_true",
        help="also measure a bare barrier over the same bus with N echo agents",
    )
    p.add_argument(
        "--firmware-floor",
        action="store_true",
        help="with --floor: also measure the bare barrier with the firmware in place of the "
        "echo agents (the agents' share of the cost, apart from the plant's)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="keep the runs' records and logs here (default: a temporary directory)",
    )
    p.add_argument(
        "--agents-per-process",
        type=scenario_args.count_list,
        default=[1],
        metavar="K,K,...",
        help="measure each N with the agents K to a process, for each K given (agent_fw/group.py;"
        " 1: one process per agent, the case the targets are for) (1)",
    )
    p.add_argument(
        "--keep-cpus-awake",
        action="store_true",
        help="also run each N with every CPU kept awake by a SCHED_IDLE busy loop per CPU "
        "(for VMs that halt idle vCPUs); the targets are judged without",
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
    target: float | None  # None: no target for this N, or several agents per process
    floor_real_time_factor: float | None = None  # the bare barrier's, with --floor
    agents_per_process: int = 1
    awake_real_time_factor: float | None = None  # with every CPU kept awake, --keep-cpus-awake
    steal_pct: float | None = None  # [% of all CPUs] the VM's host took during the run (steal)
    # The plant's own CPU time over its run (plant.process.PlantProcess.cost): per answer
    # received, per physics step (one a tick by default), and as a share of a core.
    plant_cpu_us_per_force: float | None = None
    plant_cpu_us_per_step: float | None = None
    plant_cpu_pct: float | None = None
    # The bare barrier with the firmware in place of the echo agents, with --firmware-floor.
    firmware_floor_real_time_factor: float | None = None

    @property
    def floor_share(self) -> float | None:
        """The run's RTF as a share of the bare barrier's."""
        return _share(self.real_time_factor, self.floor_real_time_factor)

    @property
    def firmware_floor_share(self) -> float | None:
        """The bare barrier's RTF with the firmware, as a share of its RTF with echo agents."""
        return _share(self.firmware_floor_real_time_factor, self.floor_real_time_factor)

    @property
    def meets_target(self) -> bool | None:
        if self.target is None or self.real_time_factor is None:
            return None
        return self.real_time_factor >= self.target

    @property
    def floor_meets_target(self) -> bool | None:
        """Whether the bare barrier alone (--floor) reached this N's target."""
        if self.target is None or self.floor_real_time_factor is None:
            return None
        return self.floor_real_time_factor >= self.target

    def as_dict(self) -> dict[str, Any]:
        return {
            **self.__dict__,
            "meets_target": self.meets_target,
            "floor_meets_target": self.floor_meets_target,
            "floor_share": self.floor_share,
            "firmware_floor_share": self.firmware_floor_share,
        }


def _share(value: float | None, of: float | None) -> float | None:
    return None if value is None or not of else value / of


def bench_gains(n: int) -> tuple[float, float]:
    """(K_p, K_d) of a run of n agents: Table 1's up to GAINS_REFERENCE_N agents, times
    GAINS_REFERENCE_N / n beyond. The decentralized law's T is (n / 2) I for n evenly spaced
    agents, so with fixed gains the loop gain grows with n until the sampled loop diverges
    (past 64 agents at 100 Hz): the object's state goes non-finite, the agents refuse it and
    every tick then waits out the barrier's deadline. Scaled, every n > 4 runs the n = 4 loop,
    as `eciton bench runtime --gains scaled` does."""
    kp, kd = PAPER_GAINS
    k = min(1.0, GAINS_REFERENCE_N / n)
    return kp * k, kd * k


def _run_name(kind: str, n: int) -> str:
    return f"bench-{kind}-{n}-{os.getpid()}-{time.monotonic_ns() % 1_000_000}"


def measure(
    n: int,
    seconds: float,
    out_dir: Path,
    physics_dt: float | None = None,
    per_process: int = 1,
    keep_cpus_awake: bool = False,
) -> Result:
    """One lockstep run of n agents (per_process to a process) for `seconds` of sim time."""
    angles = list(np.arange(n) * 360.0 / n)
    extra = () if physics_dt is None else ("--physics-dt", repr(physics_dt))
    kp, kd = bench_gains(n)
    spec = RunSpec(
        run=_run_name("lockstep", n),
        agents=rim_agents(angles, 0.2),
        out_dir=out_dir,
        rate=RATE,
        clock="lockstep",
        duration=seconds,
        end_on_settle=False,
        extra_plant_args=extra,
        agents_per_process=per_process,
        kp=kp,
        kd=kd,
    )
    side = keep_awake.side_processes() if keep_cpus_awake else ()
    with Launcher(spec, side_processes=side) as launcher:
        launcher.start()
        steal = StealWindow.begin()
        s = launcher.wait(timeout=seconds * 20 + 120)
        steal_pct = steal.share()
    rtf = s.get("real_time_factor")
    wall = float(s["wall_time"])
    cost_file = spec.record_path.parent / PLANT_COST_FILE
    cost = json.loads(cost_file.read_text()) if cost_file.exists() else {}
    return Result(
        agents=n,
        real_time_factor=rtf,
        ticks_per_s=s["ticks"] / wall if wall > 0 else None,
        sim_time=float(s["sim_time"]),
        wall_time=wall,
        barrier_timeouts=int(s["barrier_timeouts"]),
        cold_start_s=s.get("cold_start_s"),
        target=TARGETS.get(n) if per_process == 1 else None,
        agents_per_process=per_process,
        steal_pct=steal_pct,
        plant_cpu_us_per_force=cost.get("cpu_us_per_force"),
        plant_cpu_us_per_step=cost.get("cpu_us_per_step"),
        plant_cpu_pct=100.0 * cost["cpu_s"] / cost["wall_s"] if cost.get("wall_s") else None,
    )


# --- reporting ------------------------------------------------------------------------------


def _fmt(v: float | None, spec: str) -> str:
    """``v`` formatted by ``spec`` (e.g. '8.2f'), or 'n/a' right-aligned to the same width."""
    if v is None:
        width = spec.split(".")[0]
        return f"{'n/a':>{width}}" if width.isdigit() else "n/a"
    return format(v, spec)


def print_table(results: list[Result], seconds: float) -> None:
    floor = any(r.floor_real_time_factor is not None for r in results)
    firmware = any(r.firmware_floor_real_time_factor is not None for r in results)
    awake = any(r.awake_real_time_factor is not None for r in results)
    print(f"lockstep real-time factor, {RATE:g} Hz control, {seconds:g} sim s per run, "
          f"{os.cpu_count()} CPUs")  # fmt: skip
    print(f"{'N':>4} {'K':>3} {'RTF':>8} {'ticks/s':>9} {'wall s':>8} {'timeouts':>9} "
          f"{'cold start s':>13} {'steal %':>8}"
          + (f" {'bare bus RTF':>13} {'of bare %':>10}" if floor else "")
          + (f" {'bare + firmware RTF':>20} {'of bare %':>10}" if firmware else "")
          + (f" {'RTF awake':>10}" if awake else "")
          + f" {'plant us/answer':>16} {'plant % core':>13} {'target':>12}")  # fmt: skip
    for r in results:
        verdict = "" if r.target is None else (
            f">={r.target:g}x " + ("ok" if r.meets_target else "MISSED")
        )  # fmt: skip
        print(
            f"{r.agents:>4} {r.agents_per_process:>3} {_fmt(r.real_time_factor, '8.2f')} "
            f"{_fmt(r.ticks_per_s, '9.0f')} "
            f"{r.wall_time:8.2f} {r.barrier_timeouts:9d} {_fmt(r.cold_start_s, '13.2f')} "
            f"{_fmt(r.steal_pct, '8.1f')}"
            + (
                f" {_fmt(r.floor_real_time_factor, '13.2f')} {_fmt(_pct(r.floor_share), '10.0f')}"
                if floor
                else ""
            )
            + (
                f" {_fmt(r.firmware_floor_real_time_factor, '20.2f')}"
                f" {_fmt(_pct(r.firmware_floor_share), '10.0f')}"
                if firmware
                else ""
            )
            + (f" {_fmt(r.awake_real_time_factor, '10.2f')}" if awake else "")
            + f" {_fmt(r.plant_cpu_us_per_force, '16.1f')} {_fmt(r.plant_cpu_pct, '13.1f')}"
            + f" {verdict:>12}"
        )
    print("K: agents per process (the targets are for K = 1, one process per agent)")
    print("steal %: the share of this VM's CPU time its host took during the run (/proc/stat)")
    print("plant us/answer, % core: the plant process's CPU time over its run (every thread) "
          "per answer received, and over the run's wall time")  # fmt: skip
    if floor:
        print("bare bus RTF: the same barrier over bus.Bus with echo agents and no physics, "
              "firmware, record or launcher monitor, K to a process as the run (the "
              "transport's ceiling here); of bare: the run's RTF as a share of it")  # fmt: skip
    if firmware:
        print("bare + firmware RTF: the same bare barrier with the firmware in place of the echo "
              "agents (no physics, record or launcher monitor); of bare: its share of the bare "
              "bus RTF, the agents' own cost apart from the plant's")  # fmt: skip
    if awake:
        print("RTF awake: the same run with every CPU kept awake by a SCHED_IDLE busy loop "
              "(--keep-cpus-awake); targets are judged on RTF")  # fmt: skip
    judged = [r for r in results if r.floor_meets_target is not None]
    if judged:
        print("targets, beside the bare bus:")
        status = {True: "PASS", False: "MISS", None: "n/a"}
        for r in judged:
            print(f"  {status[r.meets_target]:<4}  N={r.agents}: >= {r.target:g}x real time: "
                  f"{_fmt(r.real_time_factor, '.2f')}x (bare bus: "
                  f"{r.floor_real_time_factor:.2f}x, {status[r.floor_meets_target]})")  # fmt: skip
        if not all(r.floor_meets_target for r in judged):
            print("where the bare bus misses a target, the transport alone misses it on this "
                  "machine, before any physics, firmware or record")  # fmt: skip


def _pct(share: float | None) -> float | None:
    return None if share is None else 100.0 * share


def run(args: argparse.Namespace) -> int:
    if not (np.isfinite(args.seconds) and args.seconds > 0):
        print("eciton bench lockstep: error: --seconds must be > 0", file=sys.stderr)
        return 2
    if args.firmware_floor and not args.floor:
        print("eciton bench lockstep: error: --firmware-floor is measured beside --floor; "
              "give both", file=sys.stderr)  # fmt: skip
        return 2
    results: list[Result] = []
    ticks = max(1, round(args.seconds * RATE))
    speed_before = machine_speed_us()
    with tempfile.TemporaryDirectory(prefix="eciton-bench-lockstep-") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        for n in args.agents:
            # K > N would be one process of N agents, the same as K = N.
            sizes = sorted({min(k, n) for k in args.agents_per_process})
            for k in sizes:
                if not args.json:
                    print(f"N = {n}, K = {k} ...", file=sys.stderr, flush=True)
                try:
                    result = measure(n, args.seconds, out, args.physics_dt, per_process=k)
                    if args.keep_cpus_awake:
                        awake = measure(
                            n, args.seconds, out, args.physics_dt, k, keep_cpus_awake=True
                        ).real_time_factor
                        result = Result(**{**result.__dict__, "awake_real_time_factor": awake})
                    if args.floor:  # laid out as the run: K echo agents to a process
                        floor = barrier_ticks_per_s(n, ticks, _run_name("floor", n), k) / RATE
                        result = Result(**{**result.__dict__, "floor_real_time_factor": floor})
                    if args.firmware_floor:  # the same, with the firmware K to a process
                        fw = barrier_ticks_per_s(n, ticks, _run_name("fwfloor", n), k,
                                                 FIRMWARE_PROGRAM) / RATE  # fmt: skip
                        result = Result(
                            **{**result.__dict__, "firmware_floor_real_time_factor": fw}
                        )
                except (RuntimeError, TimeoutError) as exc:
                    print(f"eciton bench lockstep: N = {n}, K = {k} failed: {exc}", file=sys.stderr)
                    return 1
                results.append(result)
    speed = (speed_before, machine_speed_us())
    if args.json:
        print(json.dumps({"seconds": args.seconds, "rate": RATE, "hot_agent_tick_us": speed,
                          "results": [r.as_dict() for r in results]}))  # fmt: skip
    else:
        print_table(results, args.seconds)
        print(speed_line(*speed))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.bench.lockstep", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
