"""The adaptive law's study: RMS pose distance to the centralized response, fixed law against
adaptive, over the paper's formation families (run as ``python -m deploy.adaptive_study``).

Every run is the reference simulator's sampled loop (plant.reference, RK4 at 1 ms, forces held
over the control period) at --rate, Table 1 gains unless given; the centralized response is
sampled the same way, so the distance measures the law, not the sampling. Families: the 18-degree
arcs N = 2..20 (Fig. 4), evenly spaced N = 4..64, and --per-n seeded random formations for
N = 4..20 (Fig. 7's, deploy.paper_sweeps.fig7_formations). --noise and --delay (control periods)
probe robustness. Prints a markdown table (one row per run: RMS and settling times [s],
"-" where a run does not settle) and, per family, the worst N >= 4.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from agent_fw.control_law import Gains
from deploy.paper_sweeps import fig7_formations
from plant.model import rim_points
from plant.reference import Scenario, simulate

WINDOW = 10.0  # [s] the comparison window


def rms_pose(a: np.ndarray, b: np.ndarray) -> float:
    """RMS over the grid of sqrt(dx^2 + dy^2 + dtheta^2) between two (K, 6) trajectories."""
    if a.shape != b.shape:  # one stopped early: diverged
        return float("inf")
    d = a[:, :3] - b[:, :3]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def one(angles: np.ndarray, args: argparse.Namespace) -> dict[str, float | None]:
    kw = dict(
        r=rim_points(angles, 0.2),
        gains=Gains(args.kp, args.kd),
        rate=args.rate,
        noise=args.noise,
        seed=args.seed,
        delay=args.delay,
    )
    out: dict[str, float | None] = {}
    runs = {
        c: simulate(Scenario(controller=c, **kw), t_end=WINDOW, method="rk4")
        for c in ("centralized", "decentralized", "adaptive")
    }
    cen = runs["centralized"].y
    for c in ("decentralized", "adaptive"):
        out[f"{c[:3]}_rms"] = rms_pose(runs[c].y, cen)
        out[f"{c[:3]}_ts"] = runs[c].settling_time
    out["cen_ts"] = runs["centralized"].settling_time
    return out


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def families(per_n: int, seed: int) -> list[tuple[str, int, np.ndarray]]:
    fam = [("arc18", N, 18.0 * np.arange(N)) for N in range(2, 21)]
    fam += [("even", N, 360.0 / N * np.arange(N)) for N in (4, 6, 8, 12, 16, 24, 32, 48, 64)]
    fam += [("random", f.N, f.angles_deg) for f in fig7_formations(seed, per_n)]
    return fam


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.adaptive_study", description=__doc__)
    p.add_argument("--per-n", type=int, default=20, help="random formations per N (20)")
    p.add_argument("--seed", type=int, default=0, help="formation and noise seed (0)")
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--kp", type=float, default=10.0)
    p.add_argument("--kd", type=float, default=5.0)
    p.add_argument("--noise", type=float, default=0.0, help="attachment noise [m] (0)")
    p.add_argument("--delay", type=int, default=0, help="control periods of delay (0)")
    p.add_argument("--family", choices=("arc18", "even", "random"), action="append")
    args = p.parse_args(argv)
    worst: dict[str, tuple[float, float]] = {}
    print(f"noise {args.noise} m, delay {args.delay} periods, rate {args.rate} Hz\n")
    print("| family | N | RMS fixed | RMS adaptive | ts centralized | ts fixed | ts adaptive |")
    print("|---|---|---|---|---|---|---|")
    for fam, N, angles in families(args.per_n, args.seed):
        if args.family and fam not in args.family:
            continue
        row = one(angles, args)
        ts = " | ".join(_seconds(row[k]) for k in ("cen_ts", "dec_ts", "ada_ts"))
        print(f"| {fam} | {N} | {row['dec_rms']:.4f} | {row['ada_rms']:.4f} | {ts} |", flush=True)
        if N >= 4:
            w = worst.get(fam, (0.0, 0.0))
            worst[fam] = (max(w[0], row["dec_rms"]), max(w[1], row["ada_rms"]))
    for fam, (d, a) in worst.items():
        print(f"\nworst N >= 4, {fam}: fixed {d:.4f}, adaptive {a:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
