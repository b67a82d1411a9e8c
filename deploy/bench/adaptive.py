"""`eciton bench adaptive`: the adaptive law in real time, beside the fixed and centralized laws.

Two parts, each run by the launcher as `eciton run` runs it (the commands are printed, so any
one run can be repeated by hand), at 100 Hz with Table 1 gains (K_p 10, K_d 5) on evenly spaced
formations of radius 0.2 m:

- Settling (--agents, default 32,64): for each N --repeats rounds (3) of one run per law
  (centralized, the paper's fixed decentralized law, adaptive), until settled or --seconds of
  sim time; the launcher groups the agents as it would for `eciton run --agents N`. Reported:
  each run's settling time or the sim time of divergence and its control delay's median; per
  law the runs that settled and the median settling time (a run that did not settle counts as
  infinite); adaptive / centralized medians, with the goal of 10 % either way.
- Membership (--membership-agents, default 8; 0 skips it): half the swarm killed (every other
  agent) and the swarm doubled (joiners half-way between) at t = 1 s, --repeats rounds of one
  run per law over 0-10 s. d(t) is the position distance to the centralized run of the same
  round with the same change, on the sim-time grid (the centralized run interpolated at the
  other run's ticks). Reported: d at the change, its largest value after it, and the return
  time: from the change to the first tick after which d stays within 1 cm to the end ("never"
  if it is outside at the end); per law the medians over the rounds (a run that diverged or
  never came back counts as infinite).
  The centralized law runs twice: the distance between its two runs is the floor of the others
  (two real-time runs of one law differ by their timing).

Real time on a shared machine: each figure is one run, and the plant's real-time factor and
the host's steal are printed beside it so that a run the machine held back can be told apart.
Measures and reports; it asserts nothing. Exit code 1 if a run failed to start or end, 130 on
Ctrl-C (every process of the run in progress is stopped first).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deploy.adaptive_study import CHANGE_T, WINDOW, WITHIN, return_time
from deploy.scenario_args import count_list, positive_float, positive_int

LAWS = ("centralized", "decentralized", "adaptive")
LAW_NAMES = {"centralized": "centralized", "decentralized": "fixed", "adaptive": "adaptive"}
GOAL = 1.10  # adaptive settling time within 10 % of the centralized one (median over runs)
# Table 1's gains, given: `eciton run` would scale down gains nobody gave for a large swarm.
TABLE_1 = ("--kp", "10", "--kd", "5")


@dataclass(frozen=True)
class Case:
    """One run: its label, its law, its `eciton run` arguments and its name in the tables."""

    label: str
    law: str
    argv: tuple[str, ...]
    again: bool = False  # a second centralized run: the floor of the distance between runs
    round: int = 0  # which round of the membership part (compared within its round)

    @property
    def name(self) -> str:
        return "centralized, again" if self.again else LAW_NAMES[self.law]


def settling_cases(agents: Sequence[int], seconds: float, repeats: int = 1) -> list[Case]:
    """Per N, ``repeats`` rounds of one run per law (interleaved: a burst of load from elsewhere
    falls on every law alike)."""
    return [
        Case(
            f"N = {n}",
            law,
            ("--agents", str(n), "--controller", law, "--duration", f"{seconds:g}", *TABLE_1),
        )
        for n in agents
        for _ in range(repeats)
        for law in LAWS
    ]


def membership_cases(n: int, repeats: int = 1) -> list[Case]:
    """Every other agent killed, and n joiners half-way between the agents, at CHANGE_T; each
    change run ``repeats`` rounds of once per law and the centralized law once more (two
    real-time runs of one law differ too: that distance is the floor of the others)."""
    killed = "+".join(f"a{i}" for i in range(1, n, 2))
    joins: list[str] = []
    for i in range(n):
        joins += ["--join", f"{360.0 / n * (i + 0.5):g}@{CHANGE_T:g}"]
    changes = {
        f"N = {n}, every other killed": ("--fault", f"kill:{killed}@{CHANGE_T:g}"),
        f"N = {n}, doubled (joiners between)": tuple(joins),
    }
    base = ("--agents", str(n), "--duration", f"{WINDOW:g}", "--no-end-on-settle", *TABLE_1)
    cases = []
    for label, extra in changes.items():
        for r in range(repeats):
            argv = {law: (*base, "--controller", law, *extra) for law in LAWS}
            cases += [Case(label, law, argv[law], round=r) for law in LAWS]
            cases.append(Case(label, "centralized", argv["centralized"], True, r))
    return cases


def distance_to(t: np.ndarray, xy: np.ndarray, t_ref: np.ndarray, xy_ref: np.ndarray) -> np.ndarray:
    """|xy(t) - xy_ref(t)| at the times t, xy_ref interpolated linearly on its own grid t_ref
    (held at its ends)."""
    ref = np.stack([np.interp(t, t_ref, xy_ref[:, 0]), np.interp(t, t_ref, xy_ref[:, 1])], axis=1)
    return np.linalg.norm(xy - ref, axis=1)


def _run(case: Case, out_dir: Path, name: str, log: Callable[[str], None]) -> dict:
    """One `eciton run` through the launcher; its summary and its record's (t, x, y)."""
    from deploy import run_cmd
    from deploy.host_cpu import StealWindow
    from deploy.launcher import Launcher
    from plant.record import read_record

    parser = argparse.ArgumentParser()
    run_cmd.register(parser.add_subparsers())
    argv = [*case.argv, "--run-name", name, "--out", str(out_dir), "--no-plot", "--json"]
    spec, notes = run_cmd.spec_and_notes(parser.parse_args(["run", *argv]))
    log(f"{case.label}, {case.name}: eciton run {' '.join(case.argv)}")
    for note in notes:
        log(f"  {note}")
    with Launcher(spec) as launcher:
        launcher.start()
        steal = StealWindow.begin()
        summary = launcher.wait(progress=False, timeout=spec.duration * 4 + 60.0)
        summary["host_steal_pct"] = steal.share()
    record = read_record(spec.record_path)
    summary["_t"] = record.state_array("t")
    summary["_xy"] = record.state_array("pose")[:, :2]
    summary["_per_process"] = spec.agents_per_process
    return summary


def _settled_text(s: dict) -> str:
    if s.get("end_reason") == "diverged":
        return f"**diverged** at {s['sim_time']:.2f} s"
    if s.get("settling_time") is None:
        return f"not settled in {s['sim_time']:.1f} s"
    return f"settled {s['settling_time']:.2f} s"


def _conditions(s: dict) -> str:
    steal = s.get("host_steal_pct")
    steal_text = "" if steal is None else f", steal {steal:.0f} %"
    return (
        f"rt {s['real_time_factor']:.3f}, delay p50 {s['control_delay_p50_ms']:.1f} ms{steal_text}"
    )


def settling_of(s: dict) -> float:
    """The run's settling time, inf if it diverged or did not settle."""
    t = s.get("settling_time")
    return math.inf if t is None or s.get("end_reason") == "diverged" else float(t)


def settling_verdicts(cases: Sequence[Case], runs: Sequence[dict]) -> list[str]:
    """Per N: each law's runs settled and median settling time, and adaptive / centralized
    medians against the goal |ratio - 1| <= GOAL - 1."""
    lines = []
    for label in dict.fromkeys(c.label for c in cases):
        times = {
            law: [
                settling_of(s)
                for c, s in zip(cases, runs, strict=True)
                if c.label == label and c.law == law
            ]  # fmt: skip
            for law in LAWS
        }
        parts = []
        for law in LAWS:
            ts = times[law]
            settled = sum(math.isfinite(t) for t in ts)
            med = statistics.median(ts)
            parts.append(f"{LAW_NAMES[law]} settled in {settled} of {len(ts)}, median {med:.2f} s")
        ratio = statistics.median(times["adaptive"]) / statistics.median(times["centralized"])
        verdict = "met" if abs(ratio - 1.0) <= GOAL - 1.0 else "missed"
        lines.append(f"{label}: {'; '.join(parts)}")
        lines.append(
            f"{label}: adaptive / centralized median settling {ratio:.2f} "
            f"(goal within {(GOAL - 1.0) * 100:.0f} %: {verdict})"
        )
    return lines


def settling_table(cases: Sequence[Case], runs: Sequence[dict]) -> list[str]:
    lines = [
        "| N | per process | law | result | conditions |",
        "|---|---|---|---|---|",
    ]
    for case, s in zip(cases, runs, strict=True):
        lines.append(
            f"| {case.label} | {s['_per_process']} | {LAW_NAMES[case.law]} | {_settled_text(s)} "
            f"| {_conditions(s)} |"
        )
    return [*lines, "", *settling_verdicts(cases, runs)]


def membership_table(cases: Sequence[Case], runs: Sequence[dict]) -> list[str]:
    lines = [
        f"| change | law | d at change [m] | max d after [m] | back within {WITHIN * 100:g} cm "
        "after [s] | conditions |",
        "|---|---|---|---|---|---|",
    ]
    figures: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for case, s in zip(cases, runs, strict=True):
        if case.law == "centralized" and not case.again:
            continue
        cen = next(r for c, r in zip(cases, runs, strict=True)
                   if c.label == case.label and c.round == case.round
                   and c.law == "centralized" and not c.again)  # fmt: skip
        t, d = s["_t"], distance_to(s["_t"], s["_xy"], cen["_t"], cen["_xy"])
        if s.get("end_reason") == "diverged" or t.size == 0 or t[-1] < CHANGE_T:
            cells = f"{_settled_text(s)} | | "
            figure = (math.inf, math.inf)
        else:
            k = int(np.searchsorted(t, CHANGE_T))
            rt = return_time(t, d, CHANGE_T, WITHIN)
            back = "never" if rt is None else f"{rt:.2f}"
            cells = f"{d[k]:.4f} | {d[k:].max():.4f} | {back}"
            figure = (float(d[k:].max()), math.inf if rt is None else rt)
        figures.setdefault((case.label, case.name), []).append(figure)
        lines.append(f"| {case.label} | {case.name} | {cells} | {_conditions(s)} |")
    lines.append("")
    for (label, name), values in figures.items():
        worst = statistics.median(v[0] for v in values)
        back = statistics.median(v[1] for v in values)
        lines.append(
            f"{label}, {name}: median over {len(values)} runs: max d after {worst:.4f} m, "
            f"back within {WITHIN * 100:g} cm after {back:.2f} s"
        )
    return lines


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "adaptive",
        help="the adaptive law in real time: settling at 32 and 64 agents, agents killed "
        "and joined, beside the fixed and centralized laws",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--agents", type=count_list, default=(32, 64), metavar="N,N,...",
                   help="swarm sizes of the settling part (32,64)")  # fmt: skip
    p.add_argument("--repeats", type=positive_int, default=3,
                   help="rounds of runs per law, N and change (3)")  # fmt: skip
    p.add_argument("--seconds", type=positive_float, default=15.0,
                   help="sim time limit of a settling run [s] (15)")  # fmt: skip
    p.add_argument("--membership-agents", type=int, default=8, metavar="N",
                   help="swarm size of the membership part; 0 skips it (8)")  # fmt: skip
    p.add_argument("--out", default=None, metavar="DIR",
                   help="keep the runs in DIR (default: a temporary one, removed)")  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.membership_agents < 0 or args.membership_agents == 1:
        print(
            "eciton bench adaptive: error: --membership-agents must be 0 or >= 2", file=sys.stderr
        )
        return 2

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory(prefix="eciton-bench-adaptive-") as tmp:
        out_dir = Path(args.out) if args.out else Path(tmp)
        settling = settling_cases(args.agents, args.seconds, args.repeats)
        n_m = args.membership_agents
        membership = membership_cases(n_m, args.repeats) if n_m else []
        runs = []
        try:
            for i, case in enumerate([*settling, *membership]):
                # the run name is its Zenoh namespace too: this process's own
                runs.append(_run(case, out_dir, f"bench-adaptive-{os.getpid()}-{i}", log))
        except (RuntimeError, TimeoutError, ValueError) as exc:
            print(f"eciton bench adaptive: error: {exc}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:  # the launcher has stopped the run's processes
            print("eciton bench adaptive: interrupted", file=sys.stderr)
            return 130
    print("eciton bench adaptive: real time, 100 Hz, K_p 10, K_d 5, evenly spaced, radius 0.2 m")
    print("conditions: the plant's real-time factor (rt), the control delay's median, the "
          "host's steal")  # fmt: skip
    print()
    print(f"Settling (until settled or {args.seconds:g} s of sim time):")
    print()
    print("\n".join(settling_table(settling, runs[: len(settling)])))
    if membership:
        print()
        print(f"Membership (change at t = {CHANGE_T:g} s, 0-{WINDOW:g} s; d = position distance "
              "to the centralized run with the same change):")  # fmt: skip
        print()
        print("\n".join(membership_table(membership, runs[len(settling) :])))
    return 0
