"""`eciton bench paper`: the Fig. 7 sweep batched against one run at a time with solve_ivp.

Runs the sweep of `eciton paper` (N = 4..20, --per-n random decentralized formations each,
settling times included) twice in one invocation: with plant.batched.simulate_batch and with
plant.reference.simulate once per formation. Prints both wall times, their ratio and the
largest |difference of settling time| over the runs.

Both sides use solve_ivp's RK45 with plant.reference's tolerances (rtol 1e-8, atol 1e-10):
against DOP853 at rtol 1e-13, atol 1e-15 the settling times of this sweep (seed 0) are then
accurate to well under 1e-6 s, so 1e-6 s agreement is a statement about accuracy, not only
about two copies of one algorithm agreeing.

Wall times are the headline; CPU times (process_time) are printed too, because on a shared
machine other processes' load lands on the short batched run. Exit code 1 if the settling times
disagree by more than 1e-6 s (or one side settles where the other does not); timings never
fail it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from tqdm import tqdm

from deploy.paper_sweeps import ATOL, FIG7_NS, FIG7_PER_N, RTOL, fig7_formations
from plant.batched import simulate_batch
from plant.model import ObjectParams, rim_points
from plant.reference import Scenario, simulate

AGREEMENT = 1e-6  # [s] required agreement of settling times
TARGET_RATIO = 30.0  # the speed-up the batched engine is meant to reach on the full sweep


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper",
        help="Fig. 7 sweep: batched engine against one solve_ivp run at a time",
        description=(
            "Integrate the Fig. 7 sweep (N = 4..20, --per-n random formations each) with the "
            "batched engine and one run at a time with solve_ivp; print both wall times, the "
            "ratio and the largest settling-time difference."
        ),
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random formations (0)")
    p.add_argument(
        "--per-n",
        type=int,
        default=FIG7_PER_N,
        metavar="K",
        help=f"formations per N (default {FIG7_PER_N}: 17 x 20 = 340 runs)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.per_n < 1:
        print("eciton bench paper: error: --per-n must be >= 1", file=sys.stderr)
        return 2
    params = ObjectParams()
    scenarios = [
        Scenario(r=rim_points(f.angles_deg, params.R), params=params)
        for f in fig7_formations(args.seed, args.per_n)
    ]

    t0, c0 = time.perf_counter(), time.process_time()
    batched = simulate_batch(scenarios, rtol=RTOL, atol=ATOL)
    t_batched, c_batched = time.perf_counter() - t0, time.process_time() - c0

    reference = []
    t0, c0 = time.perf_counter(), time.process_time()
    for s in tqdm(
        scenarios, desc="one at a time", file=sys.stderr, disable=args.no_progress, leave=False
    ):
        reference.append(simulate(s, rtol=RTOL, atol=ATOL))
    t_reference, c_reference = time.perf_counter() - t0, time.process_time() - c0

    deltas = [
        abs(b.settling_time - r.settling_time)
        for b, r in zip(batched, reference, strict=True)
        if b.settling_time is not None and r.settling_time is not None
    ]
    one_sided = sum(
        (b.settling_time is None) != (r.settling_time is None)
        for b, r in zip(batched, reference, strict=True)
    )
    max_delta = max(deltas, default=0.0)
    ratio = t_reference / t_batched if t_batched > 0 else float("inf")
    cpu_ratio = c_reference / c_batched if c_batched > 0 else float("inf")
    agree = one_sided == 0 and max_delta <= AGREEMENT
    out = {
        "runs": len(scenarios),
        "N": [FIG7_NS[0], FIG7_NS[-1]],
        "per_n": args.per_n,
        "seed": args.seed,
        "rtol": RTOL,
        "atol": ATOL,
        "batched_s": t_batched,
        "one_at_a_time_s": t_reference,
        "ratio": ratio,
        "batched_cpu_s": c_batched,
        "one_at_a_time_cpu_s": c_reference,
        "cpu_ratio": cpu_ratio,
        "max_abs_delta_settling_time_s": max_delta,
        "settled_on_one_side_only": one_sided,
        "settled_batched": sum(b.settling_time is not None for b in batched),
        "settled_one_at_a_time": sum(r.settling_time is not None for r in reference),
        "max_horizon_s": max(b.horizon for b in batched),
        "agree_to_1e-6_s": agree,
        "target_ratio": TARGET_RATIO,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"Fig. 7 sweep: {out['runs']} decentralized runs (N = {FIG7_NS[0]}..{FIG7_NS[-1]}, "
            f"{args.per_n} random formations each, seed {args.seed}), RK45 rtol {RTOL:g} "
            f"atol {ATOL:g}, adaptive horizon (longest {out['max_horizon_s']:g} s)"
        )
        print(
            f"  batched (plant.batched)              : {t_batched:8.3f} s  (CPU {c_batched:.3f} s)"
        )
        print(
            f"  one at a time (solve_ivp, reference) : {t_reference:8.3f} s  "
            f"(CPU {c_reference:.3f} s)"
        )
        print(
            f"  ratio                                : {ratio:8.1f}x "
            f"(target >= {TARGET_RATIO:g}x on the full sweep; CPU-time ratio {cpu_ratio:.1f}x)"
        )
        print(
            f"  max |delta settling time|            : {max_delta:.3g} s over {len(deltas)} runs "
            f"settled on both sides; {one_sided} settled on one side only"
        )
        print(f"  agree to {AGREEMENT:g} s                     : {agree}")
    return 0 if agree else 1
