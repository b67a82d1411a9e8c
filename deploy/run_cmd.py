"""`eciton run`: the plant and N agent processes over Zenoh, with live progress and a summary."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from agent_fw.control_law import (
    DegenerateFormationError,
    Gains,
    centralized_pinv,
    resultant_map,
)
from bus.scheduling import SchedulingError, not_permitted_message, realtime_permitted
from deploy import scenario_args
from deploy.host_cpu import STEAL_NOTE_PCT, StealWindow
from deploy.launcher import (
    AgentSpec,
    Fault,
    Join,
    Launcher,
    RunSpec,
    rim_agents,
    write_atomically,
)
from plant.stability import delay_margin, sampled_stability, stability

# Real time, one process per agent: beyond this many per CPU the machine is mostly waking
# processes (see `eciton bench runtime`), so `eciton run` suggests --agents-per-process.
PROCESSES_PER_CPU = 16


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run a swarm: the plant and one process per agent, over Zenoh",
        description=(
            "Start the plant and one firmware process per agent, each on its own clock, "
            "meeting only through the object. Shows live progress, prints a summary, writes "
            "an MCAP record and a plot to OUT/RUN/, and leaves no process behind. With no "
            "formation option it runs the paper's Fig. 3 formation (0, 90, 100, 220 deg)."
        ),
    )
    form = p.add_mutually_exclusive_group()
    form.add_argument("--agents", type=int, metavar="N", help="N agents evenly spaced on the rim")
    form.add_argument(
        "--angles",
        type=scenario_args.float_list,
        metavar="A,B,...",
        help="agent angles on the rim [deg]",
    )
    form.add_argument(
        "--random", type=int, metavar="N", help="N agents at uniformly random angles (see --seed)"
    )
    p.add_argument(
        "--rate",
        type=scenario_args.positive_float,
        default=100.0,
        metavar="HZ",
        help="control rate of every agent and tick rate of the plant (100)",
    )
    p.add_argument(
        "--clock",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="realtime (default): every agent on its own wall clock; lockstep: "
        "the plant waits for every agent each tick, deterministic",
    )
    p.add_argument(
        "--controller",
        choices=("decentralized", "centralized", "adaptive"),
        default="decentralized",
        help="decentralized (default): each agent's own K_i phi(e), no communication; "
        "centralized: the paper's benchmark, a coordinator process computes J+ phi(e) from every "
        "agent's reported attachment and commands each agent's force; adaptive: each agent "
        "learns how the swarm answers its signal and feeds K_i G_hat^-1 phi(e), no "
        "communication (agent_fw/adaptive.py)",
    )
    p.add_argument(
        "--duration",
        type=scenario_args.positive_float,
        default=30.0,
        metavar="S",
        help="end after S sim seconds at the latest (30); a run also ends 1 s after it settles",
    )
    p.add_argument(
        "--no-end-on-settle", action="store_true", help="run the whole duration even after settling"
    )
    p.add_argument(
        "--physics-dt",
        type=scenario_args.positive_float,
        default=None,
        metavar="S",
        help="the plant's fixed integration step [s] (default: one tick in lockstep, where "
        "forces are held for the whole tick; 1 ms in real time)",
    )
    p.add_argument(
        "--rate-limit",
        type=scenario_args.positive_float,
        default=None,
        metavar="N_PER_S",
        help="actuator slew-rate limit [N/s]",
    )
    p.add_argument(
        "--kill",
        action="append",
        default=[],
        metavar="ID@T",
        help="fault injection: SIGKILL agent ID (a0, a1, ...) at sim time T",
    )
    p.add_argument(
        "--join",
        action="append",
        default=[],
        metavar="DEG@T",
        help="start an extra agent at DEG on the rim at sim time T",
    )
    p.add_argument(
        "--agents-per-process",
        type=scenario_args.positive_int,
        default=1,
        metavar="K",
        help="run the agents K to a process, sharing its Zenoh session and clock, for swarms "
        "too large for one process each (1: every agent its own process). --kill then stops "
        "the agent's whole process; see agent_fw/group.py",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="P",
        help="run every agent process SCHED_FIFO at real-time priority P (1-98) and the plant "
        "at P+1, as firmware runs its loop: a woken agent no longer waits behind the others, "
        "so fewer late ticks while the CPUs keep up, a harder collapse once they do not. "
        "Needs root, CAP_SYS_NICE or `ulimit -r` "
        ">= P+1 (0: Linux's time-sharing, default); see bus/scheduling.py",
    )
    p.add_argument(
        "--run-name",
        default=None,
        metavar="NAME",
        help="run name, also its Zenoh namespace (default: run-<time>)",
    )
    p.add_argument("--out", default="runs", metavar="DIR", help="where runs are written (runs)")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plot")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    scenario_args.add_object_args(p)
    scenario_args.add_actuator_args(p)
    p.set_defaults(func=run)


def _at(text: str, what: str) -> tuple[str, float]:
    name, sep, t = text.partition("@")
    try:
        if not sep:
            raise ValueError
        return name, float(t)
    except ValueError:
        raise ValueError(f"{what} must look like X@T, got {text!r}") from None


def spec_from_args(args: argparse.Namespace) -> RunSpec:
    R = args.radius
    if args.agents is not None:
        if args.agents < 1:
            raise ValueError("--agents must be at least 1")
        angles = list(np.arange(args.agents) * 360.0 / args.agents)
    elif args.random is not None:
        if args.random < 1:
            raise ValueError("--random must be at least 1")
        angles = list(np.random.default_rng(args.seed).uniform(0.0, 360.0, args.random))
    else:
        angles = list(args.angles or scenario_args.FIG3_ANGLES)
    agents = rim_agents(angles, R)
    ids = {a.agent_id for a in agents}
    faults = []
    for text in args.kill:
        agent_id, t = _at(text, "--kill")
        if agent_id not in ids:
            raise ValueError(f"--kill names {agent_id!r}, but the agents are {sorted(ids)}")
        faults.append(Fault(t, agent_id))
    joins = []
    for k, text in enumerate(args.join):
        deg, t = _at(text, "--join")
        a = np.deg2rad(float(deg))
        joins.append(
            Join(
                t, AgentSpec(f"j{k}", (R * float(np.cos(a)), R * float(np.sin(a))), len(agents) + k)
            )
        )
    physics_args = () if args.physics_dt is None else ("--physics-dt", repr(args.physics_dt))
    return RunSpec(
        run=args.run_name or time.strftime("run-%Y%m%d-%H%M%S"),
        agents=agents,
        out_dir=Path(args.out),
        rate=args.rate,
        clock=args.clock,
        controller=args.controller,
        rate_limit=args.rate_limit,
        **scenario_args.run_spec_fields(args),
        duration=args.duration,
        end_on_settle=not args.no_end_on_settle,
        faults=tuple(faults),
        joins=tuple(joins),
        extra_plant_args=physics_args,
        agents_per_process=args.agents_per_process,
        rt_priority=args.rt_priority,
    )


def _fmt(v: object, unit: str = "", spec: str = ".3f") -> str:
    return "n/a" if v is None else f"{v:{spec}}{unit}"


def print_summary(s: dict) -> None:
    print(
        f"run {s['run']} ({s['clock']}): ended by {s['end_reason']} at "
        f"t = {s['sim_time']:.2f} s after {s['wall_time']:.2f} s of wall time "
        f"(x{_fmt(s.get('real_time_factor'), '', '.2f')} real time)"
    )
    print(
        f"  settling time   : {_fmt(s['settling_time'], ' s')}   converged: {s['converged']}"
        f"   final ||e|| = {s['final_error']:.3g}"
    )
    print(
        f"  agents          : {len(s['agents_seen'])} seen, dropped: "
        f"{', '.join(s['agents_dropped']) or 'none'}"
    )
    print(
        f"  latency p50/p99 : {_fmt(s['latency_p50_ms'], ' ms', '.2f')} / "
        f"{_fmt(s['latency_p99_ms'], ' ms', '.2f')} (plant -> agent -> plant, less"
        " the agent's hold from arrival to answer)"
    )
    print(
        f"  control delay   : {_fmt(s['control_delay_p50_ms'], ' ms', '.2f')} / "
        f"{_fmt(s['control_delay_p99_ms'], ' ms', '.2f')} (state published -> its force acts)"
    )
    share = s.get("fresh_tick_share")
    print(
        f"  fresh ticks     : {_fmt(None if share is None else 100 * share, ' %', '.1f')} "
        f"(every live agent's force from state <= 2 ticks old)"
    )
    barrier = ""
    if s["clock"] == "lockstep":
        barrier = (
            f"; barrier timeouts: {s['barrier_timeouts']}, late answers: "
            f"{s.get('late_answers', 0)}, duplicate answers: {s.get('duplicate_answers', 0)}"
        )
        if s.get("answers_after_leave"):
            barrier += f", answers after their agent left: {s['answers_after_leave']}"
    print(
        f"  overruns        : {s['agent_overruns']} of {s['agent_ticks']} agent ticks; "
        f"plant stalls: {s['plant_stalls']}{barrier}"
    )
    print(f"  cold start      : {_fmt(s.get('cold_start_s'), ' s', '.2f')}")
    rej = s.get("rejections") or {}
    print(f"  rejected msgs   : {sum(rej.values())} {rej if rej else ''}")
    print(
        f"  record          : {s['record']}"
        + (f"\n  plot            : {s['plot']}" if s.get("plot") else "")
    )


def crowding_note(spec: RunSpec, cpus: int) -> str | None:
    """A hint when a real-time run has more agent processes than the machine can wake in time."""
    n = len(spec.agents)
    if spec.clock != "realtime" or spec.agents_per_process != 1 or n <= PROCESSES_PER_CPU * cpus:
        return None
    rt = (
        ""
        if spec.rt_priority
        else "; --rt-priority 10 (root or `ulimit -r 11`) runs them as real-time tasks: "
        "on time more often, but a harder collapse when the CPUs run out"
    )
    return (
        f"note: {n} agent processes on {cpus} CPUs: in real time expect late ticks (waking "
        f"each process costs CPU time at every tick); --agents-per-process 8 runs them 8 "
        f"to a process{rt}"
    )


def steal_note(summary: dict) -> str | None:
    """One line when the VM's host took more than STEAL_NOTE_PCT of its CPUs during the run
    (steal); nothing below it, where it does not change what the run's figures mean."""
    steal = summary.get("host_steal_pct")
    if steal is None or steal <= STEAL_NOTE_PCT:
        return None
    return (
        f"note: this VM's host took {steal:.0f} % of its CPU time during the run (steal in "
        f"/proc/stat): late ticks and delays above are partly the host's, not the swarm's"
    )


def formation_note(spec: RunSpec) -> str | None:
    """A warning when the starting formation can never settle under the run's controller.

    Decentralized: the closed loop linearized at the target with the true mounting points
    (``plant.stability.stability``, what `eciton sim` refuses to run open-ended); centralized: the
    full Jacobian must have rank 3 (``centralized_pinv``). The run still goes ahead: watching
    firmware fail is a use too. Agents that join later are not counted.
    """
    r = np.array([a.r_i for a in spec.agents], dtype=float)
    ids = ", ".join(a.agent_id for a in spec.agents)
    until = f"it runs until --duration ({spec.duration:g} s)"
    try:
        if spec.controller == "centralized":
            centralized_pinv(r)
            return None
        verdict = stability(resultant_map(r), Gains(spec.kp, spec.kd), spec.mass, spec.inertia)
    except DegenerateFormationError as exc:
        return f"warning: the formation ({ids}) cannot be controlled: {exc}; {until}"
    if verdict.stable:
        return sampled_note(spec, resultant_map(r))
    eig = np.array2string(np.real_if_close(verdict.T_eigenvalues, tol=1e3), precision=3)
    return (
        f"warning: the formation ({ids}) is unstable under the decentralized law (eig(T) = "
        f"{eig}; closed-loop poles not all in the left half-plane), so it will not settle; "
        f"{until}"
    )


# A real-time firmware's force acts up to two periods after the state it was computed from
# while its ticks are fresh (the fresh-tick criterion), and later on a loaded machine.
DELAY_BUDGET_PERIODS = 2.0
GAIN_SCALES = tuple(2.0**-k for k in range(1, 9))  # what sampled_note tries: 1/2 .. 1/256


def _tolerates(spec: RunSpec, T: np.ndarray, gains: Gains) -> tuple[bool, float | None]:
    """Whether the sampled loop survives this run's clock with gains; and its delay margin."""
    period = 1.0 / spec.rate
    if spec.clock == "lockstep":  # the force tagged k acts on tick k: no delay
        return sampled_stability(T, gains, spec.mass, spec.inertia, period).stable, None
    margin = delay_margin(T, gains, spec.mass, spec.inertia, period)
    return margin is not None and margin >= DELAY_BUDGET_PERIODS * period, margin


def sampled_note(spec: RunSpec, T: np.ndarray) -> str | None:
    """A warning when the firmware's rate (and in real time its control delay) would make a
    formation that is stable in continuous time diverge, with gains that would not.

    The more agents, the larger T and the stiffer the loop the same gains make: at 100 Hz the
    paper's K_p = 10, K_d = 5 tolerate less than a tenth of the control delay with 64 agents on
    a circle that they tolerate with 8 (``plant.stability.delay_margin``).
    """
    gains = Gains(spec.kp, spec.kd)
    ok, margin = _tolerates(spec, T, gains)
    if ok:
        return None
    period = 1.0 / spec.rate
    n = len(spec.agents)
    what = f"at {spec.rate:g} Hz with K_p = {spec.kp:g}, K_d = {spec.kd:g} the loop of {n} agents"
    if spec.clock == "lockstep" or margin is None:
        rho = sampled_stability(T, gains, spec.mass, spec.inertia, period).spectral_radius
        problem = (
            f"{what} is unstable as the firmware samples it (spectral radius {rho:.3f} per "
            f"period): the object will diverge"
        )
    else:
        problem = (
            f"{what} stays stable only up to {1e3 * margin:.1f} ms of control delay "
            f"({margin / period:.2f} periods); real-time firmware acts up to "
            f"{DELAY_BUDGET_PERIODS:g} periods late, later on a loaded machine (control delay "
            f"in the summary), so the object may diverge"
        )
    for scale in GAIN_SCALES:
        scaled = Gains(spec.kp * scale, spec.kd * scale)
        ok, scaled_margin = _tolerates(spec, T, scaled)
        if ok:
            keeps = (
                "would keep it stable"
                if scaled_margin is None
                else f"would tolerate {1e3 * scaled_margin:.1f} ms"
            )
            return (
                f"warning: {problem}; --kp {scaled.K_p:.4g} --kd {scaled.K_d:.4g} (the gains "
                f"times {scale:g}) {keeps}"
            )
    return f"warning: {problem}; a higher --rate would help"


BEHIND_RATE = 0.95  # a real-time plant below this sim/wall rate fell behind real time


def behind_note(spec: RunSpec, summary: dict) -> str | None:
    """A warning when a real-time run's plant could not keep up with the wall clock."""
    rate = summary.get("real_time_factor")
    if spec.clock != "realtime" or rate is None or rate >= BEHIND_RATE:
        return None
    hint = (
        "; --agents-per-process 8 runs them 8 to a process"
        if spec.agents_per_process == 1 and len(spec.agents) > 1
        else ""
    )
    return (
        f"warning: the plant ran at {rate:.2f}x real time (stalls: "
        f"{summary.get('plant_stalls')}): the machine could not keep up with "
        f"{len(spec.agents)} agents, and the run's timing figures show the overload{hint}"
    )


def diverged_note(spec: RunSpec, summary: dict) -> str | None:
    """Why a decentralized real-time run diverged, when its control delay says why."""
    p99 = summary.get("control_delay_p99_ms")
    if summary.get("end_reason") != "diverged" or spec.clock != "realtime" or p99 is None:
        return None
    if spec.controller != "decentralized":
        return None
    try:
        T = resultant_map(np.array([a.r_i for a in spec.agents], dtype=float))
    except DegenerateFormationError:
        return None
    margin = delay_margin(T, Gains(spec.kp, spec.kd), spec.mass, spec.inertia, 1.0 / spec.rate)
    if margin is None or 1e3 * margin >= p99:
        return None
    return (
        f"note: the loop of these gains tolerates {1e3 * margin:.1f} ms of control delay and "
        f"this run's p99 was {p99:.1f} ms: lower gains or a higher rate hold it "
        f"(see the warning before the run)"
    )


def run(args: argparse.Namespace) -> int:
    try:
        spec = spec_from_args(args)
        if spec.rt_priority and not realtime_permitted(spec.rt_priority + 1):
            raise SchedulingError(not_permitted_message(spec.rt_priority + 1))
    except ValueError as exc:
        print(f"eciton run: error: {exc}", file=sys.stderr)
        return 2
    note = formation_note(spec)
    if note:
        print(note, file=sys.stderr)
    if not args.json:
        per = spec.agents_per_process
        note = crowding_note(spec, os.cpu_count() or 1)
        if note:
            print(note, file=sys.stderr)
        print(
            f"run {spec.run}: {len(spec.agents)} agents"
            + (f", {per} per process" if per > 1 else "")
            + f" at {spec.rate:g} Hz ({spec.clock}, {spec.controller}"
            + (
                f", SCHED_FIFO agents {spec.rt_priority} / plant {spec.rt_priority + 1}"
                if spec.rt_priority
                else ""
            )
            + "); "
            f"join it with: eciton agent --run {spec.run} --angle DEG --runs-dir {args.out}",
            file=sys.stderr,
        )
    try:
        with Launcher(spec) as launcher:
            launcher.start()
            steal = StealWindow.begin()
            summary = launcher.wait(progress=not args.json)
            summary["host_steal_pct"] = steal.share()  # the VM's host's share of the CPUs
    except (RuntimeError, TimeoutError) as exc:
        print(f"eciton run: error: {exc}", file=sys.stderr)
        return 1
    if not args.no_plot:
        from plant.record_cli import plot

        summary["plot"] = str(plot(spec.record_path))
    write_atomically(spec.run_dir / "summary.json", json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary))
    else:
        print_summary(summary)
        for note in (
            behind_note(spec, summary),
            diverged_note(spec, summary),
            steal_note(summary),
        ):
            if note:
                print(note, file=sys.stderr)
    return 0 if summary["converged"] or not spec.end_on_settle else 1
