"""The adaptive law's study: the fixed law against the adaptive one, each compared with the
centralized response (run as ``python -m deploy.adaptive_study``).

Families (the default): RMS pose distance to the centralized response over 0-10 s for the
18-degree arcs N = 2..20 (Fig. 4), evenly spaced N = 4..64, and --per-n seeded random
formations for N = 4..20 (Fig. 7's, deploy.paper_sweeps.fig7_formations; 20 per N by default).
Every run is sampled at --rate with forces held over the period and RK4 at 1 ms, Table 1 gains
unless given, in the batched sampled engine (plant.batched_sampled, equal to plant.reference's
rk4 runs); the centralized response is sampled the same way (with the same --delay and --noise),
so the distance measures the law, not the sampling. --noise (attachment noise, the firmware's
calibration noise [m]) and --delay (control periods between a state and its force) probe
robustness. Prints one markdown row per formation (RMS and settling times [s], "-" where a run
does not settle, inf where it diverged), per random N the median and max, and per family the
worst N >= 4.

--membership: the reference simulator's fault timeline and joins (plant.reference: every agent
modelled as its firmware runs, lockstep): 50 % of the agents killed at t = 1 s, and N doubled
at t = 1 s, for each law; the distance d(t) = |position - centralized position| where the
centralized run has the same kill or join (its coordinator rebuilds J+ over the present agents).
Reported: d at the change, its max after it, and the time after the change from which d stays
within 1 cm to the end of the window ("never" if it does not).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from agent_fw.control_law import Gains
from agent_fw.faults import FaultWindow
from deploy.paper_sweeps import fig7_formations
from plant.batched_sampled import simulate_sampled_batch
from plant.model import rim_points
from plant.reference import Joiner, Scenario, simulate

WINDOW = 10.0  # [s] the comparison window
CHANGE_T = 1.0  # [s] when agents die or join
WITHIN = 0.01  # [m] "returned to the centralized response"
LAWS = ("centralized", "decentralized", "adaptive")


def rms_pose(a: np.ndarray, b: np.ndarray) -> float:
    """RMS over the grid of sqrt(dx^2 + dy^2 + dtheta^2) between two (K, 6) trajectories."""
    if a.shape != b.shape or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return float("inf")  # one stopped early: diverged
    d = a[:, :3] - b[:, :3]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def families(per_n: int, seed: int) -> list[tuple[str, int, int, np.ndarray]]:
    """(family, N, k, angles) of every formation of the study."""
    fam = [("arc18", N, 0, 18.0 * np.arange(N)) for N in range(2, 21)]
    fam += [("even", N, 0, 360.0 / N * np.arange(N)) for N in (4, 6, 8, 12, 16, 24, 32, 48, 64)]
    fam += [("random", f.N, f.k, f.angles_deg) for f in fig7_formations(seed, per_n)]
    return fam


def _scenario(angles: np.ndarray, controller: str, args: argparse.Namespace) -> Scenario:
    return Scenario(
        r=rim_points(angles, 0.2),
        controller=controller,
        gains=Gains(args.kp, args.kd),
        rate=args.rate,
        noise=args.noise,
        seed=args.seed,
        delay=args.delay,
    )


def family_rows(args: argparse.Namespace) -> list[dict[str, object]]:
    """One row per formation; formations of one N are integrated in one batch."""
    todo = [f for f in families(args.per_n, args.seed) if not args.family or f[0] in args.family]
    rows: list[dict[str, object]] = []
    groups: dict[tuple[str, int], list[tuple[str, int, int, np.ndarray]]] = {}
    for f in todo:
        groups.setdefault((f[0], f[1]), []).append(f)
    for group in groups.values():
        scenarios = [_scenario(f[3], c, args) for f in group for c in LAWS]
        res = simulate_sampled_batch(scenarios, t_end=WINDOW)
        for i, (fam, N, k, _) in enumerate(group):
            cen, dec, ada = res[3 * i : 3 * i + 3]
            row = dict(
                family=fam,
                N=N,
                k=k,
                dec_rms=rms_pose(dec.y, cen.y),
                ada_rms=rms_pose(ada.y, cen.y),
                cen_ts=cen.settling_time,
                dec_ts=dec.settling_time,
                ada_ts=ada.settling_time,
            )
            rows.append(row)
            if fam != "random" or args.per_n == 1:
                ts = " | ".join(_seconds(row[c]) for c in ("cen_ts", "dec_ts", "ada_ts"))
                print(
                    f"| {fam} | {N} | {row['dec_rms']:.4f} | {row['ada_rms']:.4f} | {ts} |",
                    flush=True,
                )
        if group[0][0] == "random" and args.per_n > 1:
            these = rows[-len(group) :]
            dec = np.array([r["dec_rms"] for r in these])
            ada = np.array([r["ada_rms"] for r in these])
            print(
                f"| random | {group[0][1]} ({len(group)} formations) | {np.median(dec):.4f} "
                f"[{dec.max():.4f}] | {np.median(ada):.4f} [{ada.max():.4f}] | "
                f"{int(np.sum(ada <= 0.02))} of {len(group)} adaptive <= 0.02; "
                f"adaptive < fixed in {int(np.sum(ada < dec))} | | |",
                flush=True,
            )
    return rows


def print_families(args: argparse.Namespace) -> None:
    print(
        f"noise {args.noise} m, delay {args.delay} periods, rate {args.rate} Hz"
        + (
            f", {args.per_n} random formations per N"
            if not args.family or "random" in args.family
            else ""
        )
        + "\n"
    )
    print("| family | N | RMS fixed | RMS adaptive | ts centralized | ts fixed | ts adaptive |")
    print("|---|---|---|---|---|---|---|")
    rows = family_rows(args)
    for fam in dict.fromkeys(r["family"] for r in rows):
        these = [r for r in rows if r["family"] == fam and r["N"] >= 4]
        if not these:
            continue
        d = max(r["dec_rms"] for r in these)
        a = max(r["ada_rms"] for r in these)
        miss = sorted({r["N"] for r in these if r["ada_rms"] > 0.02})
        print(
            f"\nworst N >= 4, {fam}: fixed {d:.4f}, adaptive {a:.4f}; adaptive above 0.02 at "
            f"N = {', '.join(map(str, miss)) or 'none'} "
            f"({sum(r['ada_rms'] > 0.02 for r in these)} of {len(these)} formations)"
        )


def membership_cases(args: argparse.Namespace) -> list[tuple[str, dict[str, object]]]:
    """(label, Scenario keywords) of the membership changes: halved and doubled swarms."""
    R = 0.2
    cases: list[tuple[str, dict[str, object]]] = []
    for N in (8, 16, 32):
        r = rim_points(360.0 / N * np.arange(N), R)
        ids = [f"a{i}" for i in range(N)]
        every_other = tuple(ids[1::2])
        first_half = tuple(ids[: N // 2])
        cases.append(
            (
                f"even {N}, every other killed",
                dict(r=r, faults=(FaultWindow("kill", CHANGE_T, every_other),)),
            )
        )
        cases.append(
            (
                f"even {N}, a contiguous half killed",
                dict(r=r, faults=(FaultWindow("kill", CHANGE_T, first_half),)),
            )
        )
        mid = rim_points(360.0 / N * (np.arange(N) + 0.5), R)
        joins = tuple(Joiner(CHANGE_T, f"j{i}", tuple(mid[i]), N + i) for i in range(N))
        cases.append((f"even {N}, doubled (joiners between)", dict(r=r, joins=joins)))
    for N in (4, 8):
        f = fig7_formations(args.seed, 1, (N,))[0]
        r = rim_points(f.angles_deg, R)
        ids = [f"a{i}" for i in range(N)]
        cases.append(
            (
                f"random {N}, half killed",
                dict(r=r, faults=(FaultWindow("kill", CHANGE_T, tuple(ids[::2])),)),
            )
        )
        g = fig7_formations(args.seed + 1, 1, (N,))[0]
        extra = rim_points(g.angles_deg, R)
        joins = tuple(Joiner(CHANGE_T, f"j{i}", tuple(extra[i]), N + i) for i in range(N))
        cases.append((f"random {N}, doubled (random joiners)", dict(r=r, joins=joins)))
    return cases


def return_time(
    t: np.ndarray, d: np.ndarray, change: float = CHANGE_T, within: float = WITHIN
) -> float | None:
    """Time after ``change`` from which d <= within to the end; 0.0 if it never left, None if it
    is outside at the last sample."""
    outside = np.flatnonzero((t >= change) & (d > within))
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    return None if last == len(t) - 1 else float(t[last + 1] - change)


def print_membership(args: argparse.Namespace) -> None:
    print(
        f"rate {args.rate} Hz, change at t = {CHANGE_T:g} s, window 0-{WINDOW:g} s; d = position "
        f"distance to the centralized run with the same change [m]; return: time after the "
        f"change from which d <= {WITHIN:g} m to the end\n"
    )
    print(
        "| case | d at change fixed | adaptive | max d after fixed | adaptive | return fixed [s] "
        "| return adaptive [s] |"
    )
    print("|---|---|---|---|---|---|---|")
    gains = Gains(args.kp, args.kd)
    for label, kw in membership_cases(args):
        runs = {
            c: simulate(
                Scenario(
                    controller=c,
                    gains=gains,
                    rate=args.rate,
                    noise=args.noise,
                    seed=args.seed,
                    **kw,
                ),
                t_end=WINDOW,
                method="rk4",
            )
            for c in LAWS
        }
        cen = runs["centralized"]
        cells = {}
        for c in ("decentralized", "adaptive"):
            res = runs[c]
            if res.y.shape != cen.y.shape:
                cells[c] = ("inf", "inf", "never")
                continue
            d = np.linalg.norm(res.y[:, :2] - cen.y[:, :2], axis=1)
            k = int(np.searchsorted(cen.t, CHANGE_T))
            rt = return_time(cen.t, d)
            cells[c] = (f"{d[k]:.4f}", f"{d[k:].max():.4f}", "never" if rt is None else f"{rt:.2f}")
        f, a = cells["decentralized"], cells["adaptive"]
        print(f"| {label} | {f[0]} | {a[0]} | {f[1]} | {a[1]} | {f[2]} | {a[2]} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m deploy.adaptive_study",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--per-n", type=int, default=20, help="random formations per N (20)")
    p.add_argument("--seed", type=int, default=0, help="formation and noise seed (0)")
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--kp", type=float, default=10.0)
    p.add_argument("--kd", type=float, default=5.0)
    p.add_argument("--noise", type=float, default=0.0, help="attachment noise [m] (0)")
    p.add_argument("--delay", type=int, default=0, help="control periods of delay (0)")
    p.add_argument("--family", choices=("arc18", "even", "random"), action="append")
    p.add_argument(
        "--membership", action="store_true", help="the kill and join table instead (no delay)"
    )
    args = p.parse_args(argv)
    if args.per_n < 1:
        p.error("--per-n must be >= 1")
    if args.membership:
        if args.delay:
            p.error("--membership runs the lockstep timeline, which takes no --delay")
        print_membership(args)
    else:
        print_families(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
