"""`eciton bench runtime`: the real-time swarm at N agent processes, set beside the VM's own floor.

For each N (default 4, 16, 32, 64) it runs the plant and N agent processes at 100 Hz in real time
for --seconds of sim time (end-on-settle off) through deploy.launcher, and reports:

- fresh-tick share: the plant's share of control ticks at which every live agent's applied force
  came from plant state at most two ticks old (plant/metrics.py, FRESH_TICKS);
- latency p50/p99 (plant -> agent -> plant, less the agent's dwell) and control delay p50/p99
  (state published -> its force acting), from the plant's summary;
- loop-interval jitter p99: each agent's own jitter_p99 from its last telemetry in the record;
  the median over agents and the max;
- cold start: launch to the first tick with all N forces (the launcher's cold_start_s);
- RSS per agent: /proc/<pid>/status VmRSS of every agent process at mid-run (MiB = 1024 kB),
  mean and max, with RssAnon (private memory) beside it;
- CPU over the middle half of the run, from /proc: system busy and steal (% of all CPUs), CPU
  pressure (/proc/pressure/cpu "some": share of time in which a runnable task waited), the
  plant's share of a core, each agent's CPU time per agent tick and its run-queue wait per tick
  (/proc/<pid>/task/*/schedstat, all threads: how long they were runnable but not running), and
  the agents' tick-body time p50 from their telemetry (the rest of the CPU is waking up).

The floor. The VM stalls now and then, so the loop floor of deploy/bench/floor.py (a bare
fixed-rate loop that does no work, and the share of its deadlines it wakes within one period)
is measured in the same invocation, twice: in a probe process started alongside the swarm (the
same stalls, plus whatever CPU contention the swarm causes) and, right before the run, in this
process while nothing else of the bench runs (the idle floor). Only the deadlines inside the
plant's counting window (from its first tick with all N forces to the run's end) count for the
concurrent floor. The gap is fresh share - floor, in percentage points.

Gains. For N evenly spaced agents the decentralized law's resultant map is T = (N / 2) I, so
with Table 1's gains the loop gain grows with N and the delay margin falls to ~19 ms at N = 32
and ~10 ms at N = 64, within reach of the control delay the agents' own phase alone causes:
the object diverges, the plant's state goes non-finite, the bus rejects it, and the fresh-tick
share then measures that, not the runtime. By default (--gains scaled) each run uses
K_p, K_d times 4 / N, the N = 4 closed loop at every N; --gains paper keeps 10 and 5.

The echo floor. The bare loop shows what the machine takes from a process that only sleeps.
With --echo-floor each N is run a second time, right after, with echo agents in place of the
firmware (deploy/bench/echo_agent.py: on a 100 Hz loop, answering the newest state with a zero
force, and nothing else), laid out as the firmware ran (--agents-per-process K: K echo agents to
a process, one session and one loop, as a group of firmware agents): what the processes, the
bus and the plant cost here before any firmware runs. Its fresh-tick share and gap, the plant's
rate and stalls and the plant's CPU per force are reported beside the firmware's, and each gap
target says whether the echo agents met it too: where they miss it, no firmware can be expected
to meet it on this machine.

The plant's cost. The plant writes its own CPU time (every thread of its process) over its run,
the valid forces it received and the physics steps it ran beside the record
(plant.process.PlantProcess.cost); the table gives the CPU per received force and per physics
step, and that CPU time over the run's wall time.

Scheduling. By default everything runs time-shared, as `eciton run` does. With --rt-priority P
(auto: 10 where this process may set real-time priorities, else 0) the agents run SCHED_FIFO at
P and the plant at P + 1 (`eciton run --rt-priority`), and both floor loops at P + 1 too, so
that the floor stays what the machine itself takes away. The header of the table says which
ran.

Targets (2-core machine): at N = 32 the fresh share within 1 pp of the floor and latency p50
<= 3 ms; at N = 64 within 3 pp; cold start for 32 agents <= 3 s; RSS per agent <= 60 MiB.
PASS / MISS lines follow the table; a MISS is a measurement, not an error (exit code 0; 1 if a
run failed, 2 for bad options).

With --keep-cpus-awake every run has one SCHED_IDLE busy loop per CPU beside it
(deploy/bench/keep_awake.py); the targets are then not judged.

This module is the bench's runs, targets and table; the floors are in floor.py and the /proc
sampling in proc.py. It is over 400 lines because the table's row specifications and the
targets' verdicts belong together with the one run they read.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bus.scheduling import (
    SchedulingError,
    check_priority,
    not_permitted_message,
    realtime_permitted,
)
from deploy import scenario_args
from deploy.bench import keep_awake
from deploy.bench.floor import (
    PROBE_STOP_TIMEOUT,
    RATE,
    floor_from_lateness,
    measure_floor,
    start_probe,
    stop_probe,
)
from deploy.bench.proc import _Sampler
from deploy.host_cpu import STEAL_NOTE_PCT

DEFAULT_NS = (4, 16, 32, 64)
DEFAULT_SECONDS = 12.0  # [s] of sim time per run
RADIUS = 0.2  # [m] object radius; agents evenly spaced on the rim
PAPER_GAINS = (10.0, 5.0)  # (K_p, K_d) of the paper's Table 1
GAINS_REFERENCE_N = 4  # --gains scaled keeps the closed loop of this N at every N
WALL_LIMIT_FACTOR = 4  # a run is stopped after this many times its sim seconds (+30 s) of wall
AUTO_RT_PRIORITY = 10  # --rt-priority auto: agents and floors SCHED_FIFO 10, the plant 11
BUSY_MACHINE_PCT = 5.0  # [% of all CPUs] used by other processes: the table says so


# --- one run ---------------------------------------------------------------------------------


def _telemetry_by_agent(record_path: Path) -> dict[str, dict]:
    from plant.record import read_record

    latest: dict[str, dict] = {}
    for msg in read_record(record_path).telemetry:
        latest[msg["agent_id"]] = msg  # file order: the last one wins
    return latest


def _pp(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else 100.0 * (a - b)


def bench_gains(n: int, gains: str) -> tuple[float, float]:
    """(K_p, K_d) for a run of n evenly spaced agents.

    "paper": Table 1's gains at every N. "scaled": the paper's gains times 4 / n. For n evenly
    spaced agents the decentralized law's resultant map is T = (n / 2) I, so the loop gain grows
    with n and the closed loop's delay margin shrinks (about 135, 38, 19, 10 ms at n = 4, 16,
    32, 64 with Table 1's gains; the agents' own phase alone adds 0-10 ms); scaling keeps the
    n = 4 loop at every n, so a runtime figure is not a diverging object's.
    """
    kp, kd = PAPER_GAINS
    if gains == "paper":
        return kp, kd
    if gains != "scaled":
        raise ValueError(f"gains must be 'scaled' or 'paper', got {gains!r}")
    k = GAINS_REFERENCE_N / n
    return kp * k, kd * k


def bench_one(
    n: int,
    seconds: float,
    out_dir: Path,
    run: str,
    idle_floor: bool = True,
    gains: str = "scaled",
    progress: bool = False,
    log: Callable[[str], None] = lambda _msg: None,
    per_process: int = 1,
    echo_agents: bool = False,
    keep_cpus_awake: bool = False,
    rt_priority: int = 0,
) -> dict[str, Any]:
    """One swarm run of n agents for `seconds` of sim time, with its floors; returns a flat dict.

    Raises RuntimeError / TimeoutError if the run fails (the launcher reaps everything first).
    """
    from deploy.launcher import Launcher, RunSpec, rim_agents
    from plant.process import PLANT_COST_FILE

    kp, kd = bench_gains(n, gains)
    # Under SCHED_FIFO the floor loops run at the plant's priority, one above the agents: the
    # floor stays what the machine itself takes away (VM stalls, the kernel), as under
    # time-sharing, where a light loop is woken ahead of busy processes. At the agents' own
    # priority it would queue behind them and sink with their load, and the gap with it.
    floor_priority = rt_priority + 1 if rt_priority else 0

    idle = None
    if idle_floor:
        log(f"N={n}: idle floor, bare loop for {seconds:g} s")
        idle = measure_floor(seconds, rt_priority=floor_priority)
    spec = RunSpec(
        run=run,
        agents=rim_agents(list(np.arange(n) * 360.0 / n), RADIUS),
        out_dir=out_dir,
        rate=RATE,
        clock="realtime",
        radius=RADIUS,
        kp=kp,
        kd=kd,
        duration=seconds,
        end_on_settle=False,
        agents_per_process=per_process,
        agent_program="deploy.bench.echo_agent" if echo_agents else "agent_fw",
        rt_priority=rt_priority,
    )
    side = keep_awake.side_processes() if keep_cpus_awake else ()
    probe_file = spec.run_dir / "floor-probe.json"
    spec.run_dir.mkdir(parents=True, exist_ok=True)
    probe = start_probe(probe_file, seconds, floor_priority)
    try:
        log(f"N={n}: swarm run {spec.run}, {seconds:g} s of sim time")
        with Launcher(spec, side_processes=side) as launcher:
            launcher.start()
            with _Sampler(launcher, seconds, RATE, probe.pid) as sampler:
                # A plant this far behind real time has collapsed: stop the run, report what ran.
                summary = launcher.wait(
                    progress=progress,
                    timeout=seconds * WALL_LIMIT_FACTOR + 30,
                    stop_at_timeout=True,
                )
            ended = time.monotonic()
    finally:
        if not stop_probe(probe):
            log(f"N={n}: the floor probe did not stop within {PROBE_STOP_TIMEOUT:g} s")
    # The launcher has reaped every child here, and the probe is stopped.
    concurrent = None
    start_mono = summary.get("all_forces_monotonic")
    # The plant counts fresh ticks from its first tick with all N forces; if it never had all
    # N at once, the probe's whole life (launch to end) is the floor's window instead.
    floor_window = "all forces in -> end" if start_mono is not None else "whole run"
    if probe_file.exists():
        data = json.loads(probe_file.read_text())
        t0 = start_mono if start_mono is not None else data["start"]
        concurrent = floor_from_lateness(
            data["start"], data["period"], np.asarray(data["lateness"]),
            (t0, min(ended, t0 + seconds) if start_mono is not None else ended),
        )  # fmt: skip
    cost_file = spec.record_path.parent / PLANT_COST_FILE
    cost = json.loads(cost_file.read_text()) if cost_file.exists() else {}
    telemetry = _telemetry_by_agent(spec.record_path)
    jitter_ms = [t["jitter_p99_us"] / 1e3 for t in telemetry.values() if "jitter_p99_us" in t]
    body_us = [t["loop_time_p50_us"] for t in telemetry.values() if "loop_time_p50_us" in t]
    # Sampled per process; a process of K agents counts K times at 1/K of its memory.
    rss = [v["VmRSS"] / 1024 / per_process for v in sampler.rss.values() if "VmRSS" in v]
    anon = [v["RssAnon"] / 1024 / per_process for v in sampler.rss.values() if "RssAnon" in v]
    fresh = summary.get("fresh_tick_share")
    floor_share = concurrent.share if concurrent is not None else None
    idle_share = idle.share if idle is not None else None
    return {
        "n": n,
        "agents_per_process": per_process,
        "echo_agents": echo_agents,
        "keep_cpus_awake": keep_cpus_awake,
        "rt_priority": rt_priority,
        "run": spec.run,
        "seconds": seconds,
        "gains": gains,
        "kp": kp,
        "kd": kd,
        "fresh_tick_share": fresh,
        "floor_share": floor_share,
        "gap_pp": _pp(fresh, floor_share),
        "idle_floor_share": idle_share,
        "gap_idle_pp": _pp(fresh, idle_share),
        "floor": None if concurrent is None else {**asdict(concurrent), "share": floor_share},
        "idle_floor": None if idle is None else {**asdict(idle), "share": idle_share},
        "floor_window": floor_window,
        "latency_p50_ms": summary.get("latency_p50_ms"),
        "latency_p99_ms": summary.get("latency_p99_ms"),
        "control_delay_p50_ms": summary.get("control_delay_p50_ms"),
        "control_delay_p99_ms": summary.get("control_delay_p99_ms"),
        "jitter_p99_ms_median": statistics.median(jitter_ms) if jitter_ms else None,
        "jitter_p99_ms_max": max(jitter_ms) if jitter_ms else None,
        "telemetry_agents": len(jitter_ms),
        "agent_loop_time_p50_us": statistics.median(body_us) if body_us else None,
        "cold_start_s": summary.get("cold_start_s"),
        "rss_mib_mean": statistics.fmean(rss) if rss else None,
        "rss_mib_max": max(rss) if rss else None,
        "rss_anon_mib_mean": statistics.fmean(anon) if anon else None,
        "rss_agents_sampled": len(rss),
        "plant_rss_mib": sampler.plant_rss["VmRSS"] / 1024
        if "VmRSS" in sampler.plant_rss
        else None,
        "cpu": sampler.cpu,
        # The plant's own CPU time (every thread) over its whole run, per valid force it
        # received and per physics step (plant.process.PlantProcess.cost).
        "plant_cost": cost or None,
        "plant_cpu_us_per_force": cost.get("cpu_us_per_force"),
        "plant_cpu_us_per_step": cost.get("cpu_us_per_step"),
        "plant_cpu_run_pct": 100.0 * cost["cpu_s"] / cost["wall_s"] if cost.get("wall_s") else None,
        "plant_forces_received": cost.get("forces_received"),
        "agent_overruns": summary.get("agent_overruns"),
        "agent_ticks": summary.get("agent_ticks"),
        "plant_stalls": summary.get("plant_stalls"),
        "ticks": summary.get("ticks"),
        "real_time_factor": summary.get("real_time_factor"),
        "sim_time": summary.get("sim_time"),
        "stopped_at_timeout_s": summary.get("stopped_at_timeout_s"),
        "final_error": summary.get("final_error"),
        "agents_seen": len(summary.get("agents_seen") or []),
        "agents_dropped": list(summary.get("agents_dropped") or []),
        "agents_failed": dict(summary.get("agents_failed") or {}),
        "record": summary.get("record"),
        "error": None,
    }


# --- targets and the table -------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    text: str
    n: int | None  # the run it is judged on; None: every run
    key: str
    limit: float
    at_least: bool  # True: value >= limit passes; False: value <= limit passes
    unit: str
    aggregate: str = "max"  # over runs, when n is None


TARGETS = (
    Target("N=32: fresh-tick share within 1 pp of the floor", 32, "gap_pp", -1.0, True, " pp"),
    Target("N=32: latency p50 <= 3 ms", 32, "latency_p50_ms", 3.0, False, " ms"),
    Target("N=64: fresh-tick share within 3 pp of the floor", 64, "gap_pp", -3.0, True, " pp"),
    Target("N=32: cold start <= 3 s", 32, "cold_start_s", 3.0, False, " s"),
    Target("RSS per agent <= 60 MiB (max over agents and runs)", None, "rss_mib_max", 60.0, False,
           " MiB"),
)  # fmt: skip


NO_VALUE_WHY = {
    "gap_pp": "no value: no tick ever had all N forces, so no tick was counted",
    "cold_start_s": "no value: no tick ever had all N forces",
    "latency_p50_ms": "no value: no force answered a known state",
    "rss_mib_max": "no value: no agent was sampled",
}


def _meets(t: Target, value: float) -> bool:
    return value >= t.limit if t.at_least else value <= t.limit


# Targets the echo agents are judged on too: the fresh-tick gaps only. Not latency (they
# answer with no dwell, so the plant measures none), not RSS (another program's memory) and not
# cold start (they are spawned, not forked by the agent host, so theirs is slower and no floor
# for the firmware's).
ECHO_JUDGED = ("gap_pp",)


def _echo_verdict(t: Target, runs: Sequence[dict]) -> dict:
    """With --echo-floor: the echo agents' value of a per-N target and whether it met it
    (no value from a completed echo run, e.g. never all N forces at once, is a miss)."""
    if t.key not in ECHO_JUDGED:
        return {}
    echoes = [e for e in map(_echo, runs) if e and not e.get("error")]
    if not echoes:
        return {}
    value = echoes[0].get(t.key)
    ok = value is not None and _meets(t, value)
    return {"echo_value": value, "echo_status": "PASS" if ok else "MISS"}


def evaluate_targets(results: Sequence[dict]) -> list[dict]:
    """One dict per target: text, value, limit, status (PASS, MISS or n/a) and why if n/a;
    with --echo-floor also echo_value and echo_status, the echo agents' figure and verdict."""
    out = []
    for t in TARGETS:
        runs = [r for r in results if t.n is None or r.get("n") == t.n]
        values = [r.get(t.key) for r in runs if r.get(t.key) is not None]
        value = None
        if t.n is None and values:
            value = max(values) if t.aggregate == "max" else min(values)
        elif values:
            value = values[0]
        if value is None:
            completed = [r for r in runs if not r.get("error")]
            if completed:  # the run ended normally but never produced the figure: a miss
                status, why = "MISS", NO_VALUE_WHY.get(t.key, "no value")
            else:
                status = "n/a"
                why = f"N={t.n} was not run" if not runs else "the run failed"
            out.append({"target": t.text, "value": None, "limit": t.limit, "status": status,
                        "why": why, "unit": t.unit, **_echo_verdict(t, runs)})  # fmt: skip
            continue
        out.append({"target": t.text, "value": value, "limit": t.limit,
                    "status": "PASS" if _meets(t, value) else "MISS", "why": "", "unit": t.unit,
                    **_echo_verdict(t, runs)})  # fmt: skip
    return out


def _f(v: Any, spec: str = ".2f", sign: bool = False) -> str:
    if v is None:
        return "n/a"
    return f"{v:+{spec}}" if sign else f"{v:{spec}}"


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100.0 * v:.2f}"


def _pct1(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}"


def _pair(a: Any, b: Any, spec: str = ".2f") -> str:
    return f"{_f(a, spec)} / {_f(b, spec)}"


def _echo(r: dict) -> dict:
    """The echo-floor run beside result r (--echo-floor), or {}."""
    return r.get("echo_floor") or {}


def _gap_echo(r: dict) -> float | None:
    """fresh - echo fresh share of one round [pp] (--echo-floor), or None."""
    return _pp(r.get("fresh_tick_share"), _echo(r).get("fresh_tick_share"))


def median_round(rounds: Sequence[dict]) -> dict:
    """The result to show for one N run in several rounds (--repeats): the round with the
    median fresh-tick share (the lower of the two middle ones for an even count; a failed round
    counts as none), with every round's fresh share, its echo floor's and their gap
    (``rounds``) and the median of those paired gaps (``gap_echo_pp_median``)."""
    if len(rounds) == 1:
        return rounds[0]

    def share(r: dict) -> float:
        value = None if r.get("error") else r.get("fresh_tick_share")
        return -1.0 if value is None else value

    chosen = dict(sorted(rounds, key=share)[(len(rounds) - 1) // 2])
    chosen["rounds"] = [
        {
            "run": r.get("run"),
            "error": r.get("error"),
            "fresh_tick_share": r.get("fresh_tick_share"),
            "echo_fresh_tick_share": _echo(r).get("fresh_tick_share"),
            "gap_echo_pp": _gap_echo(r),
        }
        for r in rounds
    ]
    gaps = [g["gap_echo_pp"] for g in chosen["rounds"] if g["gap_echo_pp"] is not None]
    chosen["gap_echo_pp_median"] = float(np.median(gaps)) if gaps else None
    return chosen


def _rounds_text(r: dict) -> str:
    """Each round's fresh share (and its echo floor's) in percent, one decimal, in run
    order."""
    parts = []
    for g in r.get("rounds") or []:
        if g["error"]:
            parts.append("failed")
            continue
        fresh, echo = g["fresh_tick_share"], g["echo_fresh_tick_share"]
        parts.append(_pct1(fresh) + ("" if echo is None else f"/{_pct1(echo)}"))
    return " ".join(parts) or "n/a"


def _cpu(r: dict, key: str, spec: str = ".1f") -> str:
    return _f((r.get("cpu") or {}).get(key), spec)


ROWS: tuple[tuple[str, Callable[[dict], str]], ...] = (
    ("fresh-tick share [%]", lambda r: _pct(r.get("fresh_tick_share"))),
    ("floor: bare loop alongside [%]", lambda r: _pct(r.get("floor_share"))),
    ("  gap fresh - floor [pp]", lambda r: _f(r.get("gap_pp"), ".2f", sign=True)),
    ("floor: bare loop idle, before [%]", lambda r: _pct(r.get("idle_floor_share"))),
    ("  gap fresh - idle floor [pp]", lambda r: _f(r.get("gap_idle_pp"), ".2f", sign=True)),
    ("floor lateness p99 / max [ms]",
     lambda r: _pair((r.get("floor") or {}).get("late_p99_ms"),
                     (r.get("floor") or {}).get("late_max_ms"), ".1f")),
    ("latency p50 / p99 [ms]", lambda r: _pair(r.get("latency_p50_ms"), r.get("latency_p99_ms"))),
    ("control delay p50 / p99 [ms]",
     lambda r: _pair(r.get("control_delay_p50_ms"), r.get("control_delay_p99_ms"))),
    ("jitter p99: agents' median / max [ms]",
     lambda r: _pair(r.get("jitter_p99_ms_median"), r.get("jitter_p99_ms_max"))),
    ("cold start [s]", lambda r: _f(r.get("cold_start_s"))),
    ("RSS per agent: mean / max [MiB]",
     lambda r: _pair(r.get("rss_mib_mean"), r.get("rss_mib_max"), ".1f")),
    ("  of it private (RssAnon), mean [MiB]", lambda r: _f(r.get("rss_anon_mib_mean"), ".1f")),
    ("plant RSS [MiB]", lambda r: _f(r.get("plant_rss_mib"), ".1f")),
    ("CPU: system busy / steal [% all]",
     lambda r: f"{_cpu(r, 'system_busy_pct')} / {_cpu(r, 'steal_pct')}"),
    ("CPU pressure, some [% of time]", lambda r: _cpu(r, "cpu_pressure_pct")),
    ("CPU: plant / all agents [% core]",
     lambda r: f"{_cpu(r, 'plant_core_pct')} / {_cpu(r, 'agents_core_pct')}"),
    ("CPU per agent tick [us]", lambda r: _cpu(r, "agent_cpu_us_per_tick", ".0f")),
    ("agent tick body p50, median [us]", lambda r: _f(r.get("agent_loop_time_p50_us"), ".0f")),
    ("run-queue wait per agent tick [us]",
     lambda r: _cpu(r, "agent_runq_wait_us_per_tick", ".0f")),
    ("agent overruns / ticks",
     lambda r: f"{_f(r.get('agent_overruns'), 'd')} / {_f(r.get('agent_ticks'), 'd')}"),
    ("CPU: other processes [% all]", lambda r: _cpu(r, "other_processes_pct")),
    ("plant CPU per force / per step [us]",
     lambda r: _pair(r.get("plant_cpu_us_per_force"), r.get("plant_cpu_us_per_step"))),
    ("plant CPU over its run [% core]", lambda r: _f(r.get("plant_cpu_run_pct"), ".1f")),
    ("plant sim/wall rate; stalls",
     lambda r: f"{_f(r.get('real_time_factor'), '.3f')}; {_f(r.get('plant_stalls'), 'd')}"),
    ("agents ever stale or gone", lambda r: str(len(r.get("agents_dropped") or []))),
    ("final ||e||", lambda r: _f(r.get("final_error"), ".1e")),
)  # fmt: skip


# --echo-floor: after the gap rows (ROWS[:ECHO_AFTER]), when any run has an echo floor
ECHO_AFTER = 5
ECHO_ROWS: tuple[tuple[str, Callable[[dict], str]], ...] = (
    ("echo agents instead: fresh [%]", lambda r: _pct(_echo(r).get("fresh_tick_share"))),
    ("  gap echo - its floor [pp]", lambda r: _f(_echo(r).get("gap_pp"), ".2f", sign=True)),
    ("  CPU per echo agent tick [us]",
     lambda r: _f((_echo(r).get("cpu") or {}).get("agent_cpu_us_per_tick"), ".0f")),
    ("  plant sim/wall rate; stalls",
     lambda r: f"{_f(_echo(r).get('real_time_factor'), '.3f')}; "
               f"{_f(_echo(r).get('plant_stalls'), 'd')}"),
    ("  plant CPU per force [us]", lambda r: _f(_echo(r).get("plant_cpu_us_per_force"))),
    ("  gap fresh - echo [pp]", lambda r: _f(_gap_echo(r), ".2f", sign=True)),
)  # fmt: skip

# --repeats: at the top, when any N ran in several rounds
ROUND_ROWS: tuple[tuple[str, Callable[[dict], str]], ...] = (
    ("rounds: fresh[/echo] share [%]", _rounds_text),
    ("  gap fresh - echo, median of rounds [pp]",
     lambda r: _f(r.get("gap_echo_pp_median"), ".2f", sign=True)),
    ("  the column below: the round of median fresh share", lambda r: ""),
)  # fmt: skip


def _crowded_note(results: Sequence[dict], key: str, threshold: float, opening: str) -> list[str]:
    """A blank line and a note naming the runs whose cpu[key] [% of all CPUs] exceeded
    threshold (something else took CPU time from them), or no lines."""
    over = [
        f"N={r.get('n')}: {v:.0f} %"
        for r in results
        if (v := (r.get("cpu") or {}).get(key)) is not None and v > threshold
    ]
    if not over:
        return []
    return [
        "",
        f"note: {opening}{', '.join(over)} of all CPUs): the figures for those runs are "
        "pessimistic",
    ]


def format_table(results: Sequence[dict], targets: Sequence[dict], header: str = "") -> str:
    """The results as a table (one column per N) and one PASS/MISS line per target."""
    lines = [header] if header else []
    row_spec = ROWS
    if any(_echo(r) for r in results):
        row_spec = ROWS[:ECHO_AFTER] + ECHO_ROWS + ROWS[ECHO_AFTER:]
    if any(r.get("rounds") for r in results):
        row_spec = ROUND_ROWS + row_spec
    label_w = max(len(label) for label, _ in row_spec)
    cols = []
    for r in results:
        if r.get("error"):
            cells = [f"failed: {r['error']}"[:40]] + [""] * (len(row_spec) - 1)
        else:
            cells = [fn(r) for _, fn in row_spec]
        cols.append([f"N={r.get('n')}", *cells])
    widths = [max(len(c) for c in col) for col in cols]
    rows = [["", *(c[0] for c in cols)]]
    for i, (label, _) in enumerate(row_spec):
        rows.append([label, *(c[i + 1] for c in cols)])
    for row in rows:
        cells = [row[0].ljust(label_w)] + [
            cell.rjust(w) for cell, w in zip(row[1:], widths, strict=True)
        ]
        lines.append("  ".join(cells).rstrip())
    lines += _crowded_note(
        results,
        "other_processes_pct",
        BUSY_MACHINE_PCT,
        "processes outside the bench used CPU during the runs (",
    )
    lines += _crowded_note(
        results,
        "steal_pct",
        STEAL_NOTE_PCT,
        "the VM's host took CPU time from it during the runs (steal: ",
    )
    for r in results:
        if r.get("stopped_at_timeout_s") is not None:
            lines.append("")
            lines.append(
                f"note: N={r.get('n')} was stopped after {r['stopped_at_timeout_s']:.0f} s of wall "
                f"time with {_f(r.get('sim_time'), '.2f')} s simulated: the plant fell behind "
                "real time, and its column covers what ran"
            )
    lines.append("")
    lines.append("targets:")
    for t in targets:
        spec = "+.2f" if t["unit"] == " pp" else ".2f"
        if t["value"] is None:
            line = f"  {t['status']:<4}  {t['target']}: {t['why']}"
        else:
            line = f"  {t['status']:<4}  {t['target']}: {t['value']:{spec}}{t['unit']}"
        if "echo_status" in t:
            echo = t["echo_value"]
            shown = "no value either" if echo is None else f"{echo:{spec}}{t['unit']}"
            line += f" (echo agents: {shown}, {t['echo_status']})"
        lines.append(line)
    if any(t.get("echo_status") == "MISS" for t in targets):
        lines.append(
            "echo agents: agents that only answer with a zero force, laid out as the firmware "
            "(--echo-floor); where they miss a target, this machine misses it before any "
            "firmware runs"
        )
    return "\n".join(lines)


# --- the command -----------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "runtime",
        help="real-time swarm at N = 4..64 agent processes against a bare loop's floor",
        description=(
            "Run the plant and N agent processes at 100 Hz in real time for each N; report the "
            "fresh-tick share beside a bare fixed-rate loop's on-time share measured alongside "
            "(and idle, right before), latency and control delay, the agents' loop jitter, cold "
            "start, RSS and CPU per agent, and PASS/MISS per target. Progress goes to stderr. "
            "Exit code 0 when every run completed, whatever the targets; 1 if a run failed."
        ),
    )
    p.add_argument(
        "--agents",
        type=scenario_args.count_list,
        default=DEFAULT_NS,
        metavar="N,N,...",
        help="agent counts, one run each (4,16,32,64)",
    )
    p.add_argument(
        "--seconds",
        type=scenario_args.positive_float,
        default=DEFAULT_SECONDS,
        metavar="S",
        help=f"sim seconds per run, run in full (no end on settle) ({DEFAULT_SECONDS:g})",
    )
    p.add_argument(
        "--no-idle-floor",
        action="store_true",
        help="skip the idle bare-loop floor before each run (saves S seconds per run)",
    )
    p.add_argument(
        "--gains",
        choices=("scaled", "paper"),
        default="scaled",
        help="scaled (default): K_p, K_d times 4/N, the same closed loop at every N (the "
        "decentralized T is N/2 I here, so with fixed gains the delay margin falls to ~10 ms "
        "at N=64 and the object diverges); paper: K_p=10, K_d=5 at every N",
    )
    p.add_argument(
        "--agents-per-process",
        type=scenario_args.positive_int,
        default=1,
        metavar="K",
        help="run the agents K to a process (agent_fw/group.py); the targets are judged for "
        "K = 1 only, one process per agent (1)",
    )
    p.add_argument(
        "--echo-agents",
        action="store_true",
        help="agents that only answer the newest state with a zero force on a 100 Hz loop "
        "(deploy/bench/echo_agent.py; K to a process with --agents-per-process K): the floor "
        "the processes and the bus leave on this machine; targets are not judged",
    )
    p.add_argument(
        "--echo-floor",
        action="store_true",
        help="after each run, run the same N again with echo agents (as --echo-agents, with "
        "the same --agents-per-process) and report their fresh-tick share, the plant's rate "
        "and its CPU per force beside the firmware's, and on each target line whether they met "
        "it: where they miss, the machine does (doubles the bench's time)",
    )
    p.add_argument(
        "--keep-cpus-awake",
        action="store_true",
        help="run with every CPU kept awake by a SCHED_IDLE busy loop per CPU (for VMs that "
        "halt idle vCPUs; the concurrent floor runs beside them); targets are not judged",
    )
    p.add_argument(
        "--rt-priority",
        default="0",
        metavar="P",
        help="run the agents SCHED_FIFO at real-time priority P, the plant and both floor "
        "loops at P+1 (as eciton run --rt-priority); 0 (default): Linux's time-sharing, as "
        f"eciton run; auto: {AUTO_RT_PRIORITY} where this process may set it (root, "
        "CAP_SYS_NICE or `ulimit -r`), else 0. The table's header says which ran",
    )
    p.add_argument(
        "--repeats",
        type=scenario_args.positive_int,
        default=1,
        metavar="R",
        help="run each N R times, each firmware run followed by its echo agents with "
        "--echo-floor, so the rounds interleave; each column shows the round of median "
        "fresh-tick share, and a row lists every round and the median of the paired gaps "
        "fresh - echo (a shared machine's speed changes from one minute to the next) (1)",
    )
    p.add_argument("--out", default="runs", metavar="DIR", help="where runs are written (runs)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def resolve_rt_priority(text: str, log: Callable[[str], None]) -> int:
    """--rt-priority: "auto" -> AUTO_RT_PRIORITY where permitted, else 0; or an int checked."""
    if text == "auto":
        if realtime_permitted(AUTO_RT_PRIORITY + 1):
            return AUTO_RT_PRIORITY
        log("real-time priority not permitted here: every process time-shared (--rt-priority 0)")
        return 0
    try:
        priority = check_priority(int(text))
    except ValueError:
        raise SchedulingError(f"--rt-priority must be auto or an integer, got {text!r}") from None
    if priority and not realtime_permitted(priority + 1):
        raise SchedulingError(not_permitted_message(priority + 1))
    return priority


def run(args: argparse.Namespace) -> int:
    if args.echo_agents and args.echo_floor:
        print(
            "eciton bench runtime: error: --echo-floor runs echo agents beside the firmware; "
            "with --echo-agents there is no firmware to set them beside",
            file=sys.stderr,
        )
        return 2
    stamp = time.strftime("%Y%m%d-%H%M%S")

    def log(msg: str) -> None:
        if not args.no_progress:
            print(f"bench runtime: {msg}", file=sys.stderr, flush=True)

    try:
        rt_priority = resolve_rt_priority(args.rt_priority, log)
    except SchedulingError as exc:
        print(f"eciton bench runtime: error: {exc}", file=sys.stderr)
        return 2

    from deploy.bench.tick import machine_speed_us, speed_line  # imports the firmware

    def one(n: int, echo_agents: bool, run_name: str, idle_floor: bool) -> dict:
        try:
            r = bench_one(
                n,
                args.seconds,
                Path(args.out),
                run=run_name,
                idle_floor=idle_floor,
                gains=args.gains,
                progress=not args.no_progress,
                log=log,
                per_process=args.agents_per_process,
                echo_agents=echo_agents,
                keep_cpus_awake=args.keep_cpus_awake,
                rt_priority=rt_priority,
            )
        except (RuntimeError, TimeoutError, OSError) as exc:
            log(f"N={n}: run failed: {exc}")
            return {"n": n, "error": str(exc)}
        log(
            f"N={n}{' echo agents' if echo_agents else ''}: fresh {_pct(r['fresh_tick_share'])} "
            f"% beside a floor of {_pct(r['floor_share'])} % (idle {_pct(r['idle_floor_share'])} "
            f"%), latency p50 {_f(r['latency_p50_ms'])} ms, cold start {_f(r['cold_start_s'])} s"
        )
        return r

    results: list[dict] = []
    speed_before = machine_speed_us()
    for n in args.agents:
        rounds = []
        for i in range(args.repeats):
            name = f"bench-rt-{stamp}-n{n}" + (f"-r{i + 1}" if args.repeats > 1 else "")
            r = one(n, args.echo_agents, name, not args.no_idle_floor)
            if args.echo_floor and not r.get("error"):
                # Right after, under the same conditions: the machine has had no time to change.
                r["echo_floor"] = one(n, True, f"{name}-echo", False)
            rounds.append(r)
        results.append(median_round(rounds))
    speed = (speed_before, machine_speed_us())
    per = args.agents_per_process
    targets = evaluate_targets(results)
    why = None
    if per != 1:  # the issue's targets are for one process per agent
        why = f"not judged: {per} agents per process (the targets are for one each)"
    if args.echo_agents:
        why = "not judged: echo agents, not the firmware"
    if args.keep_cpus_awake:
        why = "not judged: CPUs kept awake (--keep-cpus-awake)"
    if why:
        targets = [{**t, "value": None, "status": "n/a", "why": why} for t in targets]
    failed = any(r.get("error") for r in results)
    if args.json:
        print(json.dumps({
            "rate": RATE, "seconds": args.seconds, "cpus": os.cpu_count(), "gains": args.gains,
            "rt_priority": rt_priority, "repeats": args.repeats, "hot_agent_tick_us": speed,
            "results": results,
            "targets": targets,
        }))  # fmt: skip
    else:
        header = (
            f"eciton bench runtime: {RATE:g} Hz, real time, {args.seconds:g} s of sim per run, "
            f"{os.cpu_count()} CPUs, gains {args.gains}"
            + (f", {per} agents per process" if per != 1 else ", one process per agent")
            + (", echo agents (deploy/bench/echo_agent.py)" if args.echo_agents else "")
            + (", each run followed by echo agents (--echo-floor)" if args.echo_floor else "")
            + (f", {args.repeats} rounds per N" if args.repeats > 1 else "")
            + (", CPUs kept awake" if args.keep_cpus_awake else "")
            + (
                f", SCHED_FIFO: agents {rt_priority}, plant and floor loops {rt_priority + 1}"
                if rt_priority
                else ", time-sharing (SCHED_OTHER)"
            )
            + (" (K_p, K_d = 10, 5 times 4/N)" if args.gains == "scaled" else " (K_p=10, K_d=5)")
        )
        print(format_table(results, targets, header + "\n" + speed_line(*speed)))
    return 1 if failed else 0
