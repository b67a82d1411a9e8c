"""`eciton paper`: reproduce the paper's Figs. 3-7 and measure what it only claims.

Faal, Kalat, Onal, "Towards Collective Manipulation Without Inter-Agent Communication".
Writes PNGs, per-figure CSVs and report.md to --out (default ./paper_out):

- Fig. 3: 4 agents at 0, 90, 100, 220 deg, target (1, 1, 1): x, y, theta against time and the
  planar trajectory with orientation arrows.
- Fig. 4 (table): for the 18-degree formations, delta (eq. 19, root over the whole sum) and the
  eigenvalues of T, 1/2 [N, N + delta, N - delta] (eq. 18 with its missing 1/2).
- Figs. 5-6: agents at 18-degree increments from 0, N = 2..20; decentralized responses (eq. 10)
  colour-mapped by N, the centralized one (eq. 8) dashed black; Fig. 6 the x-y trajectories.
- Fig. 7: N = 4..20, --per-n uniformly random formations each (angles uniform on the rim,
  seeded by (--seed, N, k) so a smaller sweep is a subset of the full one); settling-time box
  plot (median, quartiles, whiskers to the most extreme point within 1.5 IQR, outliers as red +).
- A measurement of the paper's claim that the decentralized response approaches the centralized
  one as N grows: on a common grid over 0-10 s, the RMS pose distance between each decentralized
  run and (a) the centralized run, (b) the centralized law with gains scaled by N/2 (the response
  the decentralized law would give if T were exactly (N/2) I, which eq. 17 tends to), and (c) the
  largest distance of the decentralized x-y path from the centralized path (the straight
  start-target line).

- The adaptive law as a third column (adaptive_runs.csv, adaptive.png, its section of
  report.md): the arcs and the random formations with the fixed, centralized and adaptive laws
  sampled at 100 Hz (the adaptive law exists only sampled), RMS to the centralized run.

Every continuous closed loop runs in one call of the batched engine (plant.batched), with
solve_ivp's tolerances of plant.reference (rtol 1e-8, atol 1e-10) and its adaptive horizon; the
sampled ones in the batched sampled engine (plant.batched_sampled), one call per N.

The sweeps and measurements are deploy/paper_sweeps.py, the figures deploy/paper_figures.py, the
CSV and report writers deploy/paper_files.py; this module is the command.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from deploy.paper_figures import write_figures
from deploy.paper_files import write_csvs, write_report
from deploy.paper_sweeps import (
    FIG7_NS,
    FIG7_PER_N,
    FIG56_NS,
    Measurements,
    PaperRuns,
    measure,
    run_sweeps,
)


@dataclass
class PaperOutput:
    files: list[Path]
    runs: PaperRuns
    measurements: Measurements
    wall_s: float


def make_paper(
    out: Path,
    *,
    seed: int = 0,
    per_n: int = FIG7_PER_N,
    show_progress: bool = True,
) -> PaperOutput:
    """Run every sweep, then write the CSVs, figures and report.md into `out`."""
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    n_runs = 1 + 3 * len(FIG56_NS) + 2 * per_n * len(FIG7_NS)
    n_runs += 3 * len(FIG56_NS) + 3 * per_n * len(FIG7_NS)  # the adaptive column, sampled
    n_files = 6 + 7 + 1
    with tqdm(
        total=n_runs + n_files,
        desc="eciton paper",
        unit="task",
        file=sys.stderr,
        disable=not show_progress,
    ) as bar:
        runs = run_sweeps(seed, per_n, progress=bar.update)
        m = measure(runs)
        files = write_csvs(out, runs, m)
        bar.update(len(files))
        files += write_figures(out, runs, m, per_n, seed, lambda: bar.update(1))
        files.append(write_report(out, runs, m, seed, per_n, time.perf_counter() - t0))
        bar.update(1)
    return PaperOutput(files, runs, m, time.perf_counter() - t0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper",
        help="reproduce the paper's Figs. 3-7 and measure its convergence claim",
        description=(
            "Integrate every closed loop of the paper's Figs. 3-7 with the batched engine and "
            "write PNGs, per-figure CSVs and report.md (settling times per N, Fig. 7 "
            "statistics, eigenvalues of T, and how far the decentralized response is from the "
            "centralized one as N grows)."
        ),
    )
    p.add_argument(
        "--out", type=Path, default=Path("paper_out"), help="output directory (./paper_out)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of Fig. 7's random formations (0)")
    p.add_argument(
        "--per-n",
        type=int,
        default=FIG7_PER_N,
        metavar="K",
        help=f"random formations per N in Fig. 7 (default {FIG7_PER_N}, as in the paper)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.per_n < 1:
        print("eciton paper: error: --per-n must be >= 1", file=sys.stderr)
        return 2
    result = make_paper(
        args.out, seed=args.seed, per_n=args.per_n, show_progress=not args.no_progress
    )
    print(f"eciton paper: {len(result.files)} files in {args.out} ({result.wall_s:.1f} s)")
    for f in result.files:
        print(f"  {f}")
    return 0
