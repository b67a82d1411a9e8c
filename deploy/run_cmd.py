"""`eciton run`: the plant and N agent processes over Zenoh, with live progress and a summary.

What it prints around a run (the summary, the notes before and after) is deploy/run_summary.py;
``register`` is long only because it is the flat list of the command's flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from agent_fw.faults import KINDS as FAULT_KINDS
from agent_fw.faults import FaultSpecError, FaultWindow
from bus.scheduling import SchedulingError, not_permitted_message, realtime_permitted
from deploy import layout, scenario_args, scenario_file
from deploy.host_cpu import StealWindow
from deploy.launcher import (
    AgentSpec,
    Join,
    Launcher,
    RunSpec,
    rim_agents,
    write_atomically,
)
from deploy.layout import PROCESSES_PER_CPU
from deploy.run_summary import (
    behind_note,
    crowding_note,
    diverged_note,
    formation_note,
    gains_note,
    held_gains,
    print_summary,
    sampled_note,
    steal_note,
)

__all__ = [
    "PROCESSES_PER_CPU",
    "behind_note",
    "crowding_note",
    "diverged_note",
    "formation_note",
    "print_summary",
    "register",
    "run",
    "sampled_note",
    "spec_from_args",
    "steal_note",
]


VIEW_PORT = 8766


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run a swarm: the plant and one process per agent, over Zenoh",
        description=(
            "Start the plant and one firmware process per agent, each on its own clock, "
            "meeting only through the object. Shows live progress, prints a summary, writes "
            "an MCAP record and a plot to OUT/RUN/, and leaves no process behind. With no "
            "formation option it runs the paper's Fig. 3 formation (0, 90, 100, 220 deg). "
            "A swarm that one process per agent would overload is grouped, and the paper's "
            "gains, where the firmware's sampled loop cannot hold them for this many agents "
            "and no --kp / --kd is given, are scaled down until it can; one line says each. "
            "OUT/RUN/pids.json maps each agent id to its process id, and `ps -o pid,comm,args` "
            "shows each agent process as eciton-<id>, titled `eciton-agent <id> run <run>`."
        ),
    )
    p.add_argument(
        "scenario",
        nargs="?",
        default=None,
        metavar="SCENARIO.toml",
        help="a scenario file (deploy/scenarios/ has one per fault kind; deploy/scenario_file.py "
        "describes the format); the flags below override its fields",
    )
    p.add_argument(
        "--replay",
        default=None,
        metavar="RUN",
        help="run again exactly what run RUN ran (a name under --out, its directory, or its "
        "config.json), under a new name; the flags below override its fields",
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
        default=None,
        metavar="HZ",
        help="control rate of every agent and tick rate of the plant, 1-1000 (100)",
    )
    p.add_argument(
        "--clock",
        choices=("realtime", "lockstep"),
        default=None,
        help="realtime (default): every agent on its own wall clock; lockstep: "
        "the plant waits for every agent each tick, deterministic",
    )
    p.add_argument(
        "--controller",
        choices=("decentralized", "centralized", "adaptive"),
        default=None,
        help="decentralized (default): each agent's own K_i phi(e), no communication; "
        "centralized: the paper's benchmark, a coordinator process computes J+ phi(e) from every "
        "agent's reported attachment and commands each agent's force; adaptive: each agent "
        "learns how the swarm answers its signal and feeds K_i G_hat^-1 phi(e), plus a term "
        "that tracks the centralized loop's response from the first state it saw, no "
        "communication; experimental: see docs/adaptive.md for where it fails",
    )
    p.add_argument(
        "--duration",
        type=scenario_args.positive_float,
        default=None,
        metavar="S",
        help="end after S sim seconds at the latest (30); a run also ends 1 s after it settles",
    )
    p.add_argument(
        "--no-end-on-settle",
        action="store_const",
        const=True,
        default=None,
        help="run the whole duration even after settling",
    )
    p.add_argument(
        "--physics-dt",
        type=scenario_args.positive_float,
        default=None,
        metavar="S",
        help="the plant's fixed integration step [s], 1e-5 to one tick (default: one tick in "
        "lockstep, where forces are held for the whole tick; 1 ms in real time)",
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
        help="fault injection: SIGKILL agent ID (a0, a1, ..., j0 for the first --join) on the "
        "first tick at or past sim time T (0 <= T <= --duration); the summary lists when it "
        "was asked, applied and noticed. Short for --fault kill:ID@T",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND:IDS@T[,PARAM=V...]",
        help="inject a fault of any kind at sim time T on agents IDS (a1 or a1+a3; none for "
        "babbler and plant_freeze), e.g. freeze:a1@2,duration=1.5  motor_weak:a2@1,share=0.3  "
        "link_loss:a0@1,probability=0.2,duration=3  calibration_bias:a1@0,offset=0.05/0  "
        "plant_freeze:@2,duration=0.5. Kinds: " + ", ".join(FAULT_KINDS),
    )
    p.add_argument(
        "--join",
        action="append",
        default=[],
        metavar="DEG@T",
        help="start an extra agent at DEG (0 <= DEG < 360) on the rim at sim time T; joined "
        "agents are j0, j1, ... (--kill j0@T stops one)",
    )
    p.add_argument(
        "--agents-per-process",
        type=scenario_args.positive_int,
        default=None,
        metavar="K",
        help="run the agents K to a process, sharing its Zenoh session and clock, for swarms "
        "too large for one process each (1: every agent its own process). Default: 1 while "
        "this machine's CPUs can wake one process per agent every tick at --rate, else the run "
        "groups them itself and says so (deploy/layout.py). A fault still hits "
        "only the agent it names: its node crashes, leaves or freezes, its group-mates run "
        "on; see agent_fw/group.py",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=None,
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
    p.add_argument(
        "--join-slots",
        type=int,
        default=None,
        metavar="K",
        help="spare agent credentials left in OUT/RUN/secrets for agents joined by hand (3)",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="also listen here for agents on other hosts, e.g. tls/10.0.0.1:7447 (needs "
        "--tls-cert and --tls-key off loopback)",
    )
    p.add_argument("--tls-cert", default=None, metavar="PEM", help="the plant's TLS certificate")
    p.add_argument("--tls-key", default=None, metavar="PEM", help="its private key")
    p.add_argument(
        "--insecure",
        action="store_const",
        const=True,
        default=None,
        help="no credentials and no access control, and --listen allowed off loopback without "
        "TLS: anyone who can reach the plant's port can then push the object and read the run",
    )
    p.add_argument(
        "--view",
        nargs="?",
        type=int,
        const=VIEW_PORT,
        default=None,
        metavar="PORT",
        help=f"watch the run live in a browser at http://127.0.0.1:PORT/ ({VIEW_PORT}; 0: a free "
        "port); see docs/view.md",
    )
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plot")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    scenario_args.add_object_args(p, defaults=False)
    scenario_args.add_actuator_args(p, defaults=False)
    p.set_defaults(func=run)


def _at(text: str, what: str, meta: str) -> tuple[str, float]:
    """Split ``X@T`` into X and the number T, or say which part is wrong."""
    name, sep, t = text.partition("@")
    if not sep or not name:
        raise ValueError(f"{what} must look like {meta}@T, got {text!r}")
    try:
        value = float(t)
    except ValueError:
        raise ValueError(f"{what} {text}: the time {t!r} is not a number") from None
    if not np.isfinite(value):
        raise ValueError(f"{what} {text}: the time {t!r} is not a finite number")
    return name, value


def _join_angle(text: str, deg: str) -> float:
    """A --join angle: a number in [0, 360) degrees."""
    try:
        a = float(deg)
    except ValueError:
        raise ValueError(f"--join {text}: the angle {deg!r} is not a number of degrees") from None
    if not 0.0 <= a < 360.0:
        raise ValueError(f"--join {text}: the angle {deg} deg is outside [0, 360) deg")
    return a


def _fault_flag(text: str) -> FaultWindow:
    """``--fault KIND:IDS@T[,PARAM=V...]`` (offset as DX/DY) as a FaultWindow."""
    head, _, params = text.partition(",")
    kind, sep, rest = head.partition(":")
    if not sep:
        raise ValueError(
            f"--fault {text}: expected KIND:IDS@T[,PARAM=V...], e.g. freeze:a1@2,duration=1"
        )
    ids, sep, t_text = rest.partition("@")
    if not sep:
        raise ValueError(f"--fault {text}: expected KIND:IDS@T, the @T is missing")
    try:
        t = float(t_text)
    except ValueError:
        raise ValueError(f"--fault {text}: the time {t_text!r} is not a number") from None
    d: dict = {"kind": kind, "t": t, "agents": [a for a in ids.split("+") if a]}
    for item in (p for p in params.split(",") if p):
        name, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"--fault {text}: expected PARAM=VALUE, got {item!r}")
        try:
            d[name] = [float(v) for v in value.split("/")] if name == "offset" else float(value)
        except ValueError:
            raise ValueError(f"--fault {text}: {name}={value!r} is not a number") from None
    try:
        return FaultWindow.from_dict(d)
    except FaultSpecError as exc:
        raise ValueError(f"--fault {text}: {exc}") from None


def replay_fields(run: str, out: str) -> dict:
    """The fields of the run ``run`` ran (a name under ``out``, its directory, or a
    config.json), for ``--replay``; ValueError naming what is missing."""
    path = Path(run)
    candidates = [path, path / "config.json", Path(out) / run / "config.json"]
    config = next((c for c in candidates if c.is_file()), None)
    if config is None:
        raise ValueError(
            f"--replay {run}: no run config found (looked for {candidates[-1]} and "
            f"{path / 'config.json'})"
        )
    spec = RunSpec.from_dict(json.loads(config.read_text())["scenario"])
    return {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)}


def _flag_fields(args: argparse.Namespace) -> dict:
    """The RunSpec fields the flags give (a flag not given overrides nothing)."""
    given = {
        "rate": args.rate,
        "clock": args.clock,
        "controller": args.controller,
        "rate_limit": args.rate_limit,
        "duration": args.duration,
        "end_on_settle": None if args.no_end_on_settle is None else False,
        "physics_dt": args.physics_dt,
        "agents_per_process": args.agents_per_process,
        "rt_priority": args.rt_priority,
        "secure": None if args.insecure is None else False,
        "join_slots": args.join_slots,
        "tls_certificate": args.tls_cert,
        "tls_private_key": args.tls_key,
        **scenario_args.run_spec_fields(args),
    }
    out = {k: v for k, v in given.items() if v is not None}
    if args.listen:
        out["listen"] = tuple(args.listen)
    return out


def spec_from_args(args: argparse.Namespace, cpus: int | None = None) -> RunSpec:
    """The run's RunSpec: the scenario file's or the replayed run's fields, then the flags;
    ``agents_per_process`` chosen for ``cpus`` (default: this machine's), and the gains, when
    none of them gives them (``spec_and_notes``)."""
    return spec_and_notes(args, cpus)[0]


def spec_and_notes(args: argparse.Namespace, cpus: int | None = None) -> tuple[RunSpec, list[str]]:
    """``spec_from_args``, and one line for each thing the run chose itself, in this order:
    how the agents were grouped, where nothing gives ``agents_per_process`` (deploy/layout.py);
    the gains, where neither --kp / --kd nor the scenario or the replayed run gives them and
    the paper's would make the loop diverge as the firmware samples it (the paper's scaled
    down until the loop holds, run_summary.held_gains). Both are recorded in the run's
    configuration: a replay runs them again as they are."""
    if args.replay is not None and args.scenario is not None:
        raise ValueError("give a scenario file or --replay RUN, not both")
    fields: dict = {}
    if args.replay is not None:
        fields = replay_fields(args.replay, args.out)
        for name in ("run", "out_dir"):
            fields.pop(name)
    elif args.scenario is not None:
        fields = scenario_file.load(args.scenario)
    fields |= _flag_fields(args)
    R = fields.get("radius", RunSpec.__dataclass_fields__["radius"].default)
    seed = fields.get("seed", RunSpec.__dataclass_fields__["seed"].default)
    angles = None
    if args.agents is not None:
        if args.agents < 1:
            raise ValueError("--agents must be at least 1")
        angles = list(np.arange(args.agents) * 360.0 / args.agents)
    elif args.random is not None:
        if args.random < 1:
            raise ValueError("--random must be at least 1")
        angles = list(np.random.default_rng(seed).uniform(0.0, 360.0, args.random))
    elif args.angles:
        angles = list(args.angles)
    elif "agents" not in fields:
        angles = list(scenario_args.FIG3_ANGLES)
    if angles is not None:
        fields["agents"] = rim_agents(angles, R)
    agents = fields["agents"]
    faults = list(fields.get("faults", ()))
    faults += [
        FaultWindow("kill", t, (agent_id,))
        for agent_id, t in (_at(k, "--kill", "ID") for k in args.kill)
    ]
    faults += [_fault_flag(text) for text in args.fault]
    joins = list(fields.get("joins", ()))
    for text in args.join:
        deg, t = _at(text, "--join", "DEG")
        a = np.deg2rad(_join_angle(text, deg))
        k = len(joins)
        joins.append(
            Join(
                t, AgentSpec(f"j{k}", (R * float(np.cos(a)), R * float(np.sin(a))), len(agents) + k)
            )
        )
    fields["faults"], fields["joins"] = tuple(faults), tuple(joins)
    notes = []
    if "agents_per_process" not in fields and fields.get("agent_program", "agent_fw") == (
        "agent_fw"
    ):
        cpus = cpus or layout.usable_cpus()
        rate = fields.get("rate", RunSpec.__dataclass_fields__["rate"].default)
        k = layout.auto_agents_per_process(len(agents), rate, cpus)
        fields["agents_per_process"] = k  # recorded: --replay runs the same layout
        if k > 1:
            notes.append(layout.layout_note(len(agents), k, rate, cpus))
    try:
        spec = RunSpec(
            run=args.run_name or time.strftime("run-%Y%m%d-%H%M%S"),
            out_dir=Path(args.out),
            **fields,
        )
    except ValueError as exc:
        if args.scenario is not None:
            raise ValueError(f"{args.scenario}: {exc}") from None
        raise
    if "kp" not in fields and "kd" not in fields:  # gains nobody gave: ones the loop holds
        held = held_gains(spec)
        if held is not None and held[0] < 1.0:
            scale, margin = held
            spec = dataclasses.replace(spec, kp=spec.kp * scale, kd=spec.kd * scale)
            notes.append(gains_note(spec, scale, margin))
    return spec, notes


def run(args: argparse.Namespace) -> int:
    try:
        spec, chosen = spec_and_notes(args)
        if spec.rt_priority and not realtime_permitted(spec.rt_priority + 1):
            raise SchedulingError(not_permitted_message(spec.rt_priority + 1))
    except ValueError as exc:
        print(f"eciton run: error: {exc}", file=sys.stderr)
        return 2
    for note in (*chosen, formation_note(spec)):
        if note:
            print(note, file=sys.stderr)
    if not args.json:
        per = spec.agents_per_process
        note = crowding_note(spec, layout.usable_cpus())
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
    view = None
    if args.view is not None:
        from deploy.live_view import LiveView

        try:
            view = LiveView(args.view)
        except OSError as exc:
            print(f"eciton run: error: --view: {exc}", file=sys.stderr)
            return 2
        print(f"live view: {view.url}", file=sys.stderr, flush=True)
    try:
        with Launcher(spec, on_plant_up=None if view is None else view.attach) as launcher:
            launcher.start()
            steal = StealWindow.begin()
            summary = launcher.wait(progress=not args.json)
            summary["host_steal_pct"] = steal.share()  # the VM's host's share of the CPUs
    except (RuntimeError, TimeoutError) as exc:
        print(f"eciton run: error: {exc}", file=sys.stderr)
        return 1
    finally:
        if view is not None:
            view.close()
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
