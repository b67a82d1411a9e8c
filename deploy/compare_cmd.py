"""`eciton compare`: the decentralized laws against the paper's centralized benchmark, over the bus.

For each N three controllers run in lockstep on the same formation (same seed, same noise): the
paper's fixed decentralized law (10), its centralized benchmark (8) and the adaptive
decentralized law (docs/adaptive.md). The table puts side by side what the paper only claims:
settling time, the RMS distance of each decentralized trajectory to the centralized one,
messages and bytes per tick on the bus (the centralized one pays for its attachment reports and
per-agent commands), and compute time per tick — the coordinator's J+ phi(e) for all N agents
against one agent's K_i phi(e) and one adaptive agent's step, timed in-process on the same
functions the processes run (so the figure is not drowned in bus noise).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from agent_fw.control_law import Gains
from agent_fw.coordinator import CentralizedLaw
from agent_fw.firmware import AgentConfig, Firmware, Inputs, PlantSample
from deploy import scenario_args
from deploy.launcher import Launcher, RunSpec, rim_agents
from plant.record import read_record

FORMATIONS = ("random", "even")
CONTROLLERS = ("decentralized", "centralized", "adaptive")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare",
        help="fixed and adaptive decentralized vs centralized over the bus, as N grows",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--agents",
        type=scenario_args.count_list,
        default=(4, 8, 16, 32, 64),
        metavar="N,N,...",
        help="the swarm sizes to compare (4,8,16,32,64)",
    )
    p.add_argument(
        "--formation",
        choices=FORMATIONS,
        default="random",
        help="random: uniform angles on the rim (seeded); even: evenly spaced",
    )
    p.add_argument("--rate", type=scenario_args.positive_float, default=100.0, metavar="HZ")
    p.add_argument(
        "--duration",
        type=scenario_args.positive_float,
        default=8.0,
        metavar="S",
        help="sim seconds per run, the same for every controller (8)",
    )
    p.add_argument("--out", default="runs", metavar="DIR")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    scenario_args.add_object_args(p)
    scenario_args.add_actuator_args(p)
    p.set_defaults(func=run)


def formation(n: int, kind: str, seed: int) -> list[float]:
    if kind == "even":
        return list(np.arange(n) * 360.0 / n)
    return list(np.random.default_rng([seed, n]).uniform(0.0, 360.0, n))


def compute_times_us(
    r: np.ndarray, gains: Gains, repeats: int = 2000
) -> tuple[float, float, float]:
    """Median time of one tick's control computation: (coordinator for all N, one agent, one
    adaptive agent: its estimator's update from successive states and its command)."""
    law = CentralizedLaw(gains)
    for i, r_i in enumerate(r):
        law.set_attachment(f"a{i}", r_i)
        law.set_present(f"a{i}", True)
    law.rebuild()
    fw = Firmware(AgentConfig("a0", tuple(r[0]), gains=gains))
    fw.calibrate()
    e, e_dot = np.array([0.3, -0.2, 0.1]), np.array([0.01, 0.02, -0.03])
    sample = PlantSample(0, e, e_dot, 0.0)

    def median_us(fn) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return float(np.median(times) * 1e6)

    coordinator = median_us(lambda: law.forces(e, e_dot))
    agent = median_us(lambda: fw.step(0.0, Inputs(sample)))
    ada = Firmware(AgentConfig("a0", tuple(r[0]), gains=gains, controller="adaptive"))
    ada.calibrate()
    seqs = itertools.count()
    adaptive = median_us(lambda: ada.step(0.0, Inputs(PlantSample(next(seqs), e, e_dot, 0.0))))
    return coordinator, agent, adaptive


def rms_distance(rec_a, rec_b) -> float:
    """RMS over common ticks of |(x, y, theta)_a - (x, y, theta)_b|."""
    pa = {s["seq"]: np.asarray(s["pose"]) for s in rec_a.states}
    pb = {s["seq"]: np.asarray(s["pose"]) for s in rec_b.states}
    common = sorted(set(pa) & set(pb))
    d = np.array([np.linalg.norm(pa[k] - pb[k]) for k in common])
    return float(np.sqrt(np.mean(d**2))) if d.size else float("nan")


def compare_one(n: int, args: argparse.Namespace, stamp: str) -> dict:
    angles = formation(n, args.formation, args.seed)
    base = RunSpec(
        run=f"cmp-{stamp}-n{n}-dec",
        agents=rim_agents(angles, args.radius),
        out_dir=Path(args.out),
        rate=args.rate,
        clock="lockstep",
        **scenario_args.run_spec_fields(args),
        duration=args.duration,
        end_on_settle=False,
    )
    row: dict = {"N": n, "angles_deg": [round(a, 3) for a in angles]}
    records = {}
    for controller in CONTROLLERS:
        spec = replace(
            base, run=base.run.replace("-dec", f"-{controller[:3]}"), controller=controller
        )
        with Launcher(spec, count_traffic=True) as launcher:
            launcher.start()
            summary = launcher.wait(timeout=args.duration * 60 + 120)
        records[controller] = read_record(summary["record"])
        key = controller[:3]
        row[f"{key}_settling_time"] = summary["settling_time"]
        row[f"{key}_final_error"] = summary["final_error"]
        row[f"{key}_msgs_per_tick"] = summary["bus_messages_per_tick"]
        row[f"{key}_bytes_per_tick"] = summary["bus_bytes_per_tick"]
        row[f"{key}_real_time_factor"] = summary["real_time_factor"]
    row["rms_distance"] = rms_distance(records["decentralized"], records["centralized"])
    row["ada_rms_distance"] = rms_distance(records["adaptive"], records["centralized"])
    coord_us, agent_us, ada_us = compute_times_us(
        rim_points_of(angles, args.radius), Gains(K_p=args.kp, K_d=args.kd)
    )
    row["coordinator_compute_us"] = coord_us
    row["agent_compute_us"] = agent_us
    row["ada_agent_compute_us"] = ada_us
    return row


def rim_points_of(angles: list[float], radius: float) -> np.ndarray:
    return np.array([a.r_i for a in rim_agents(angles, radius)])


def _f(v, spec=".3f") -> str:
    return "-" if v is None else f"{v:{spec}}"


def print_table(rows: list[dict]) -> None:
    print(
        f"{'N':>3} | {'settle dec':>10} {'cen':>6} {'ada':>6} | {'RMS dec':>7} {'ada':>7} | "
        f"{'msg/tick dec':>12} {'cen':>6} | {'B/tick dec':>10} {'cen':>7} | "
        f"{'compute us coord':>16} {'agent':>6} {'ada':>6}"
    )
    for r in rows:
        print(
            f"{r['N']:>3} | {_f(r['dec_settling_time']):>10} {_f(r['cen_settling_time']):>6} "
            f"{_f(r['ada_settling_time']):>6} | {_f(r['rms_distance'], '.4f'):>7} "
            f"{_f(r['ada_rms_distance'], '.4f'):>7} | {r['dec_msgs_per_tick']:>12.1f} "
            f"{r['cen_msgs_per_tick']:>6.1f} | {r['dec_bytes_per_tick']:>10.0f} "
            f"{r['cen_bytes_per_tick']:>7.0f} | {r['coordinator_compute_us']:>16.1f} "
            f"{r['agent_compute_us']:>6.1f} {r['ada_agent_compute_us']:>6.1f}"
        )
    if len(rows) >= 2:
        a, b = rows[0], rows[-1]
        grow = b["N"] / a["N"]
        print(
            f"from N={a['N']} to N={b['N']} (x{grow:g}): coordinator compute "
            f"x{b['coordinator_compute_us'] / a['coordinator_compute_us']:.2f}, one agent's "
            f"x{b['agent_compute_us'] / a['agent_compute_us']:.2f}; bus bytes per tick "
            f"dec x{b['dec_bytes_per_tick'] / a['dec_bytes_per_tick']:.2f}, "
            f"cen x{b['cen_bytes_per_tick'] / a['cen_bytes_per_tick']:.2f}"
        )


def run(args: argparse.Namespace) -> int:
    sizes = list(args.agents)
    if any(n < 2 for n in sizes):
        print(
            "eciton compare: error: every N must be at least 2 (the centralized law needs "
            "two agents)",
            file=sys.stderr,
        )
        return 2
    try:
        scenario_args.gains(args)  # a bad gain is named before any run starts
    except ValueError as exc:
        print(f"eciton compare: error: {exc}", file=sys.stderr)
        return 2
    stamp = time.strftime("%Y%m%d-%H%M%S")
    rows = []
    from tqdm import tqdm

    for n in tqdm(sizes, desc="compare", unit="N", file=sys.stderr, disable=None):
        try:
            rows.append(compare_one(n, args, stamp))
        except (RuntimeError, TimeoutError) as exc:
            print(f"eciton compare: N={n} failed: {exc}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(rows))
    else:
        print_table(rows)
    return 0
