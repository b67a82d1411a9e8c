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

Every closed loop runs in one call of the batched engine (plant.batched), with solve_ivp's
tolerances of plant.reference (rtol 1e-8, atol 1e-10) and its adaptive horizon.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from agent_fw.control_law import Gains, T_eigenvalues, delta, resultant_map
from deploy import scenario_args
from plant.batched import BatchResult, simulate_batch
from plant.model import ObjectParams, rim_points
from plant.reference import SETTLE_THRESHOLD, Scenario
from plant.stability import stability

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.colors import Colormap, Normalize

log = logging.getLogger(__name__)

FIG56_NS = tuple(range(2, 21))
FIG56_STEP_DEG = 18.0  # Fig. 4: agents at 18-degree increments starting on the Ox axis
FIG7_NS = tuple(range(4, 21))
FIG7_PER_N = 20
WINDOW = 10.0  # [s] plotted and compared window
GRID_DT = 0.01  # [s] common output grid
RTOL, ATOL = 1e-8, 1e-10  # plant.reference's solve_ivp tolerances (see bench_paper)
BOX_WHIS = 1.5  # whiskers: most extreme point within 1.5 IQR of the box (MATLAB boxplot)
DEC, CEN, SCALED = "decentralized", "centralized", "centralized_gains_N/2"


@dataclass(frozen=True)
class Formation:
    """One random formation of the Fig. 7 sweep."""

    N: int
    k: int  # index among the formations of this N
    angles_deg: np.ndarray  # (N,) sorted, uniform on [0, 360)


def fig56_angles(N: int) -> np.ndarray:
    """Fig. 4's formation: the first agent on Ox, the others at 18-degree increments."""
    return FIG56_STEP_DEG * np.arange(N, dtype=float)


def fig7_formations(seed: int, per_n: int, Ns: Iterable[int] = FIG7_NS) -> list[Formation]:
    """per_n uniformly random formations for every N; formation (N, k) depends only on
    (seed, N, k), so a reduced sweep is a subset of the full one."""
    if per_n < 1:
        raise ValueError(f"per_n must be >= 1, got {per_n}")
    out = []
    for N in Ns:
        for k in range(per_n):
            rng = np.random.default_rng([seed, N, k])
            out.append(Formation(N, k, np.sort(rng.uniform(0.0, 360.0, N))))
    return out


def scaled_gains(gains: Gains, N: int) -> Gains:
    """The PD gains times N/2: T = (N/2) I (eq. 17 with the sums zero) applied to phi."""
    return Gains(K_p=gains.K_p * N / 2.0, K_d=gains.K_d * N / 2.0)


def time_grid(window: float = WINDOW, dt: float = GRID_DT) -> np.ndarray:
    return np.linspace(0.0, window, int(round(window / dt)) + 1)


@dataclass
class PaperRuns:
    """Every closed loop of the paper's figures, integrated on one common grid."""

    grid: np.ndarray
    params: ObjectParams
    gains: Gains
    fig3: BatchResult
    fig56: dict[str, dict[int, BatchResult]]  # controller -> N -> run (18-degree formations)
    fig7: list[tuple[Formation, BatchResult, BatchResult]]  # (formation, decentralized, central)
    wall_s: float = 0.0


def run_sweeps(
    seed: int,
    per_n: int,
    params: ObjectParams | None = None,
    gains: Gains | None = None,
    progress: Callable[[int], None] | None = None,
) -> PaperRuns:
    """Build every scenario of Figs. 3, 5-7 and integrate them in one batched call."""
    params = params or ObjectParams()
    gains = gains or Gains()
    grid = time_grid()
    scenarios: list[Scenario] = [
        Scenario(r=rim_points(scenario_args.FIG3_ANGLES, params.R), params=params, gains=gains)
    ]
    tags: list[tuple[str, int]] = [("fig3", 4)]
    for N in FIG56_NS:
        r = rim_points(fig56_angles(N), params.R)
        scenarios += [
            Scenario(r=r, controller=DEC, params=params, gains=gains),
            Scenario(r=r, controller=CEN, params=params, gains=gains),
            Scenario(r=r, controller=CEN, params=params, gains=scaled_gains(gains, N)),
        ]
        tags += [(DEC, N), (CEN, N), (SCALED, N)]
    formations = fig7_formations(seed, per_n)
    for f in formations:
        r = rim_points(f.angles_deg, params.R)
        scenarios += [
            Scenario(r=r, controller=DEC, params=params, gains=gains),
            Scenario(r=r, controller=CEN, params=params, gains=gains),
        ]
    t0 = time.perf_counter()
    results = simulate_batch(scenarios, t_eval=grid, rtol=RTOL, atol=ATOL, progress=progress)
    wall = time.perf_counter() - t0
    log.info("%d closed loops integrated in %.2f s", len(scenarios), wall)
    fig56: dict[str, dict[int, BatchResult]] = {DEC: {}, CEN: {}, SCALED: {}}
    for (name, N), res in zip(tags[1:], results[1 : len(tags)], strict=True):
        fig56[name][N] = res
    rest = results[len(tags) :]
    fig7 = [(f, rest[2 * i], rest[2 * i + 1]) for i, f in enumerate(formations)]
    return PaperRuns(grid, params, gains, results[0], fig56, fig7, wall)


# ----------------------------------------------------------------------------------------------
# Measurements


def rms_pose_distance(a: BatchResult, b: BatchResult) -> float:
    """RMS over the common grid of the pose distance sqrt(dx^2 + dy^2 + dtheta^2) [m, rad]."""
    d = a.y[:, :3] - b.y[:, :3]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def lateral_deviation(res: BatchResult, start: np.ndarray, target: np.ndarray) -> float:
    """Largest distance of a run's x-y path from the straight line through start and target.

    That line is the centralized path: with e_dot = -(body velocity) the centralized closed loop
    is, in the world frame, m p'' = K_p (p_d - p) - K_d p' (plant.model), which from rest moves
    only along it. Time-free: it compares the shape of a path, not when it is traversed.
    """
    d = np.asarray(target, dtype=float)[:2] - start[:2]
    rel = res.y[:, :2] - start[:2]
    cross = rel[:, 0] * d[1] - rel[:, 1] * d[0]
    return float(np.max(np.abs(cross)) / np.linalg.norm(d))


@dataclass
class Comparison:
    """How far one decentralized run is from the centralized responses (0-10 s window)."""

    rms_vs_centralized: float
    rms_vs_scaled: float
    lateral: float  # largest distance of the x-y path from the centralized path [m]


def compare(dec: BatchResult, cen: BatchResult, scaled: BatchResult) -> Comparison:
    return Comparison(
        rms_vs_centralized=rms_pose_distance(dec, cen),
        rms_vs_scaled=rms_pose_distance(dec, scaled),
        lateral=lateral_deviation(dec, dec.y[0], dec.scenario.params.target),
    )


@dataclass
class EigenRow:
    """Fig. 4's formation with N agents: eqs. 17-19 and the linearized closed loop."""

    N: int
    delta: float
    eigenvalues: np.ndarray  # 1/2 [N, N + delta, N - delta] (eq. 18, corrected)
    eig_check: float  # max |eig(T numeric) - eq. 18|, sorted
    slowest_pole: float  # max real part of the linearized closed-loop poles
    paper_condition: bool
    stable: bool


def eigen_rows(params: ObjectParams, gains: Gains) -> list[EigenRow]:
    rows = []
    for N in FIG56_NS:
        r = rim_points(fig56_angles(N), params.R)
        T = resultant_map(r)
        lam = T_eigenvalues(r)
        verdict = stability(T, gains, params.m, params.I)
        numeric = np.sort_complex(np.linalg.eigvals(T).astype(complex))
        rows.append(
            EigenRow(
                N=N,
                delta=float(delta(r).real),
                eigenvalues=lam.real,
                eig_check=float(np.max(np.abs(numeric - np.sort_complex(lam)))),
                slowest_pole=float(verdict.closed_loop_poles.real.max()),
                paper_condition=verdict.paper_condition,
                stable=verdict.stable,
            )
        )
    return rows


@dataclass
class BoxRow:
    """Fig. 7 statistics of one N, as the box plot draws them."""

    N: int
    runs: int
    settled: int
    unconverged: int
    median: float
    q1: float
    q3: float
    whisker_lo: float
    whisker_hi: float
    max: float
    outliers: int
    stats: dict = field(repr=False)  # matplotlib.cbook.boxplot_stats entry, for bxp


def box_rows(runs: PaperRuns) -> list[BoxRow]:
    from matplotlib.cbook import boxplot_stats

    rows = []
    for N in FIG7_NS:
        these = [dec for f, dec, _ in runs.fig7 if f.N == N]
        if not these:
            continue
        ts = np.array([d.settling_time for d in these if d.settling_time is not None])
        unconverged = sum(not d.converged for d in these)
        if ts.size:
            st = boxplot_stats(ts, whis=BOX_WHIS)[0]
            st["label"] = str(N)
            rows.append(
                BoxRow(
                    N,
                    len(these),
                    int(ts.size),
                    unconverged,
                    float(st["med"]),
                    float(st["q1"]),
                    float(st["q3"]),
                    float(st["whislo"]),
                    float(st["whishi"]),
                    float(ts.max()),
                    int(len(st["fliers"])),
                    st,
                )
            )
        else:
            nan = float("nan")
            rows.append(BoxRow(N, len(these), 0, unconverged, *[nan] * 6, 0, {}))
    return rows


@dataclass
class Measurements:
    eigen: list[EigenRow]
    fig56: dict[int, Comparison]
    fig7: list[Comparison]
    boxes: list[BoxRow]
    central_spread: float  # max pose difference between any two centralized runs
    central_lateral: float  # max distance of a centralized path from the start-target line


def measure(runs: PaperRuns) -> Measurements:
    dec, cen, sc = (runs.fig56[k] for k in (DEC, CEN, SCALED))
    first = cen[FIG56_NS[0]]
    spread = max(float(np.max(np.abs(cen[N].y - first.y))) for N in FIG56_NS)
    spread = max(
        [spread] + [float(np.max(np.abs(c.y - first.y))) for _, _, c in runs.fig7],
    )
    return Measurements(
        eigen=eigen_rows(runs.params, runs.gains),
        fig56={N: compare(dec[N], cen[N], sc[N]) for N in FIG56_NS},
        fig7=[compare(d, c, sc[f.N]) for f, d, c in runs.fig7],
        boxes=box_rows(runs),
        central_spread=spread,
        central_lateral=max(
            lateral_deviation(c, c.y[0], c.scenario.params.target)
            for c in [*cen.values(), *(c for _, _, c in runs.fig7)]
        ),
    )


# ----------------------------------------------------------------------------------------------
# Output files


def _fmt(x: float | None, spec: str = ".4f") -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return ""
    return format(x, spec)


def _write_lines(path: Path, header: str, lines: Iterable[str]) -> None:
    with path.open("w", encoding="utf-8") as fh:
        fh.write(header + "\n")
        for line in lines:
            fh.write(line + "\n")


def _trajectory_lines(label: str, res: BatchResult) -> Iterable[str]:
    for t, (x, y, th) in zip(res.t, res.y[:, :3], strict=True):
        yield f"{label},{t:.4f},{x:.9g},{y:.9g},{th:.9g}"


def write_csvs(out: Path, runs: PaperRuns, m: Measurements) -> list[Path]:
    paths = []
    p = out / "fig3.csv"
    r3 = runs.fig3
    _write_lines(
        p,
        "t,x,y,theta,error_norm",
        (
            f"{t:.4f},{x:.9g},{y:.9g},{th:.9g},{en:.9g}"
            for t, (x, y, th), en in zip(r3.t, r3.y[:, :3], r3.error_norm, strict=True)
        ),
    )
    paths.append(p)

    p = out / "fig5_6_trajectories.csv"
    lines = (
        line
        for name in (DEC, CEN, SCALED)
        for N in FIG56_NS
        for line in _trajectory_lines(f"{N},{name}", runs.fig56[name][N])
    )
    _write_lines(p, "N,controller,t,x,y,theta", lines)
    paths.append(p)

    p = out / "fig5_6_summary.csv"
    _write_lines(
        p,
        "N,angles_deg,delta,settling_time_decentralized,settling_time_centralized,"
        "settling_time_centralized_gains_N/2,rms_vs_centralized,rms_vs_scaled,"
        "lateral_deviation_m",
        (
            f"{N},{' '.join(f'{a:g}' for a in fig56_angles(N))},{e.delta:.9g},"
            f"{_fmt(runs.fig56[DEC][N].settling_time, '.9g')},"
            f"{_fmt(runs.fig56[CEN][N].settling_time, '.9g')},"
            f"{_fmt(runs.fig56[SCALED][N].settling_time, '.9g')},"
            f"{c.rms_vs_centralized:.9g},{c.rms_vs_scaled:.9g},{c.lateral:.9g}"
            for e, (N, c) in zip(m.eigen, m.fig56.items(), strict=True)
        ),
    )
    paths.append(p)

    p = out / "fig4_eigenvalues.csv"
    _write_lines(
        p,
        "N,delta,delta_over_N,lambda_1,lambda_2,lambda_3,eig_check,slowest_pole,"
        "paper_condition,stable",
        (
            f"{e.N},{e.delta:.9g},{e.delta / e.N:.9g},"
            + ",".join(f"{v:.9g}" for v in e.eigenvalues)
            + f",{e.eig_check:.3g},{e.slowest_pole:.9g},{e.paper_condition},{e.stable}"
            for e in m.eigen
        ),
    )
    paths.append(p)

    p = out / "fig7_runs.csv"
    _write_lines(
        p,
        "N,k,angles_deg,settling_time,converged,horizon,final_error,delta,"
        "rms_vs_centralized,rms_vs_scaled,lateral_deviation_m",
        (
            f"{f.N},{f.k},{' '.join(f'{a:.6f}' for a in f.angles_deg)},"
            f"{_fmt(d.settling_time, '.9g')},{d.converged},{d.horizon:g},{d.final_error:.3g},"
            f"{delta(d.scenario.r).real:.9g},{c.rms_vs_centralized:.9g},"
            f"{c.rms_vs_scaled:.9g},{c.lateral:.9g}"
            for (f, d, _), c in zip(runs.fig7, m.fig7, strict=True)
        ),
    )
    paths.append(p)

    p = out / "fig7_stats.csv"
    _write_lines(
        p,
        "N,runs,settled,unconverged,median,q1,q3,whisker_lo,whisker_hi,max,outliers",
        (
            f"{b.N},{b.runs},{b.settled},{b.unconverged},"
            + ",".join(
                _fmt(v, ".9g") for v in (b.median, b.q1, b.q3, b.whisker_lo, b.whisker_hi, b.max)
            )
            + f",{b.outliers}"
            for b in m.boxes
        ),
    )
    paths.append(p)
    return paths


def _pyplot() -> ModuleType:
    """matplotlib.pyplot with the Agg backend, imported only when figures are drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_fig3(plt: ModuleType, runs: PaperRuns, path: Path) -> None:
    from matplotlib.colors import Normalize

    res, R = runs.fig3, runs.params.R
    target = runs.params.target
    fig, (ax_t, ax_p) = plt.subplots(1, 2, figsize=(12, 5))
    for j, (name, colour) in enumerate(zip(("x", "y", "θ"), ("C0", "C1", "C2"), strict=True)):
        ax_t.plot(res.t, res.y[:, j], color=colour, label=name)
        ax_t.axhline(target[j], color="k", ls="--", lw=0.8)
    ax_t.set(xlabel="time [s]", ylabel="x, y [m]; θ [rad]", title="Fig. 3: response")
    ax_t.legend()
    # Snapshots every 0.25 s while the object moves (until it settles), coloured by time.
    moving = float(res.t[-1]) if res.settling_time is None else res.settling_time
    t_snap = min(float(res.t[-1]), np.ceil(moving / 0.25) * 0.25)
    norm = Normalize(0.0, t_snap)
    cmap = plt.get_cmap("viridis")
    ax_p.plot(res.y[:, 0], res.y[:, 1], color="0.6", lw=0.8)
    angles = np.deg2rad(np.asarray(scenario_args.FIG3_ANGLES))
    snaps = np.searchsorted(res.t, np.arange(0.0, t_snap + 1e-9, 0.25) - 1e-9)
    snaps = np.unique(np.minimum(snaps, res.t.size - 1))
    for i in snaps:
        x, y, th = res.y[i, :3]
        c = cmap(norm(res.t[i]))
        ax_p.add_patch(plt.Circle((x, y), R, fill=False, color=c, lw=0.8))
        for a in angles:
            ax_p.plot([x, x + R * np.cos(th + a)], [y, y + R * np.sin(th + a)], "r-", lw=0.8)
        ax_p.annotate(
            "",
            xy=(x + 1.6 * R * np.cos(th), y + 1.6 * R * np.sin(th)),
            xytext=(x, y),
            arrowprops={"arrowstyle": "->", "color": c, "lw": 1.0},
        )
    ax_p.plot(*target[:2], "k+", ms=12)
    ax_p.set_aspect("equal")
    ax_p.set(xlabel="x [m]", ylabel="y [m]", title="planar trajectory, arrows: Ox axis")
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax_p, label="time [s]")
    fig.suptitle("4 agents at 0°, 90°, 100°, 220°, decentralized controller (eq. 10)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _n_colours(plt: ModuleType) -> tuple[Normalize, Colormap]:
    from matplotlib.colors import Normalize

    norm = Normalize(FIG56_NS[0], FIG56_NS[-1])
    cmap = plt.get_cmap("viridis")
    return norm, cmap


def _draw_fig5(plt: ModuleType, runs: PaperRuns, path: Path) -> None:
    norm, cmap = _n_colours(plt)
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    cen = runs.fig56[CEN][FIG56_NS[-1]]
    for j, (ax, name) in enumerate(zip(axes, ("x [m]", "y [m]", "θ [rad]"), strict=True)):
        for N in FIG56_NS:
            res = runs.fig56[DEC][N]
            ax.plot(res.t, res.y[:, j], color=cmap(norm(N)), lw=1.0)
        ax.plot(cen.t, cen.y[:, j], "k--", lw=1.5, label="centralized")
        ax.axhline(runs.params.target[j], color="0.4", ls=":", lw=0.8)
        ax.set_ylabel(name)
    axes[0].legend(loc="lower right")
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title("Fig. 5: decentralized responses, 18° formations (Fig. 4)")
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=list(axes), label="N")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _arrows(ax: Axes, res: BatchResult, every: float, colour: object, length: float) -> None:
    idx = np.flatnonzero(np.isclose(np.mod(res.t + 1e-9, every), 0.0, atol=1e-6))
    x, y, th = res.y[idx, 0], res.y[idx, 1], res.y[idx, 2]
    ax.quiver(
        x,
        y,
        length * np.cos(th),
        length * np.sin(th),
        color=colour,
        angles="xy",
        scale_units="xy",
        scale=1.0,
        width=0.003,
    )


def _draw_fig6(plt: ModuleType, runs: PaperRuns, path: Path) -> None:
    norm, cmap = _n_colours(plt)
    fig, ax = plt.subplots(figsize=(8, 7))
    for N in FIG56_NS:
        res = runs.fig56[DEC][N]
        c = cmap(norm(N))
        ax.plot(res.y[:, 0], res.y[:, 1], color=c, lw=1.0)
        _arrows(ax, res, 1.0, c, 0.08)
    cen = runs.fig56[CEN][FIG56_NS[-1]]
    ax.plot(cen.y[:, 0], cen.y[:, 1], "k--", lw=1.5, label="centralized")
    _arrows(ax, cen, 1.0, "k", 0.08)
    ax.plot(*runs.params.target[:2], "k+", ms=12)
    ax.set_aspect("equal")
    ax.set(xlabel="x [m]", ylabel="y [m]")
    ax.set_title(f"Fig. 6: trajectories 0-{runs.grid[-1]:g} s, arrows: Ox axis every 1 s")
    ax.legend(loc="lower right")
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="N")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _draw_fig7(plt: ModuleType, m: Measurements, per_n: int, seed: int, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(9, 5))
    boxes = [b for b in m.boxes if b.settled]
    ax.bxp(
        [b.stats for b in boxes],
        positions=[b.N for b in boxes],
        widths=0.6,
        flierprops={"marker": "+", "markeredgecolor": "r", "linestyle": "none"},
        medianprops={"color": "r"},
        boxprops={"color": "b"},
        whiskerprops={"color": "k", "ls": "--"},
    )
    # Keep the boxes readable: outliers far above every whisker are marked at the top edge
    # with their value instead of stretching the axis.
    top = 1.5 * max(b.whisker_hi for b in boxes) if boxes else 1.0
    ax.set_ylim(0.0, top)
    for b in boxes:
        far = sorted(v for v in b.stats["fliers"] if v > top)
        if far:
            ax.plot([b.N], [0.97 * top], "r^")
            ax.annotate(
                ", ".join(f"{v:.1f}" for v in far) + " s",
                (b.N, 0.97 * top),
                xytext=(4, -10),
                textcoords="offset points",
                fontsize=7,
                color="r",
            )
    for b in m.boxes:
        if b.unconverged:
            ax.annotate(f"{b.unconverged} unsettled", (b.N, 0.5 * top), fontsize=7, rotation=90)
    ax.set(xlabel="N (number of agents)", ylabel="settling time [s]")
    ax.set_title(
        f"Fig. 7: settling time (||e|| ≤ {SETTLE_THRESHOLD:g} to the end), "
        f"{per_n} random formations per N (seed {seed})"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _draw_convergence(plt: ModuleType, runs: PaperRuns, m: Measurements, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(8, 5))
    Ns = np.array(FIG56_NS)
    floor = 1e-5  # values below are drawn on the floor (N = 20 closes the circle: exactly 0)

    def series(attr: str) -> list[float]:
        return [max(getattr(m.fig56[N], attr), floor) for N in Ns]

    ax.semilogy(Ns, series("rms_vs_centralized"), "o-", label="18°: RMS vs centralized")
    ax.semilogy(Ns, series("rms_vs_scaled"), "s-", label="18°: RMS vs gains × N/2")
    ax.semilogy(Ns, series("lateral"), "^-", label="18°: x-y path distance [m]")
    for attr, style, label in (
        ("rms_vs_centralized", "C0", "random: vs centralized (median, min-max)"),
        ("rms_vs_scaled", "C1", "random: vs gains × N/2 (median, min-max)"),
    ):
        med, lo, hi = _per_n(runs, m, attr)
        ns = np.array(sorted(med))
        ax.plot(ns, [med[n] for n in ns], "--", color=style, label=label)
        ax.fill_between(ns, [lo[n] for n in ns], [hi[n] for n in ns], color=style, alpha=0.15)
    ax.set_ylim(floor / 2, None)
    ax.set(xlabel="N", ylabel=f"distance over 0-{runs.grid[-1]:g} s [m, rad] (floor {floor:g})")
    ax.set_title("Does the decentralized response approach the centralized one?")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _per_n(
    runs: PaperRuns, m: Measurements, attr: str
) -> tuple[dict[int, float], dict[int, float], dict[int, float]]:
    by_n: dict[int, list[float]] = {}
    for (f, _, _), c in zip(runs.fig7, m.fig7, strict=True):
        by_n.setdefault(f.N, []).append(getattr(c, attr))
    med = {n: float(np.median(v)) for n, v in by_n.items()}
    lo = {n: float(np.min(v)) for n, v in by_n.items()}
    hi = {n: float(np.max(v)) for n, v in by_n.items()}
    return med, lo, hi


def write_figures(
    out: Path, runs: PaperRuns, m: Measurements, per_n: int, seed: int, tick: Callable[[], None]
) -> list[Path]:
    plt = _pyplot()
    paths = [out / n for n in ("fig3.png", "fig5.png", "fig6.png", "fig7.png", "convergence.png")]
    _draw_fig3(plt, runs, paths[0])
    tick()
    _draw_fig5(plt, runs, paths[1])
    tick()
    _draw_fig6(plt, runs, paths[2])
    tick()
    _draw_fig7(plt, m, per_n, seed, paths[3])
    tick()
    _draw_convergence(plt, runs, m, paths[4])
    tick()
    return paths


# ----------------------------------------------------------------------------------------------
# report.md


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _ts(x: float | None) -> str:
    return "never" if x is None else f"{x:.4f}"


def _change(first: float, last: float) -> str:
    """'falls by a factor 12' / 'stays within a factor 2' / 'grows by a factor 3'."""
    if first > 0 and last < 1e-6 * first:
        return "falls to rounding level"
    if first > 0 and last < 0.5 * first:
        return f"falls by a factor {first / last:.3g}"
    if first > 0 and last > 2.0 * first:
        return f"grows by a factor {last / first:.3g}"
    return "stays within a factor 2"


def findings(runs: PaperRuns, m: Measurements) -> list[str]:
    """The measurement of the paper's claim, in sentences built from the numbers."""
    Ns = list(FIG56_NS)
    dc = np.array([m.fig56[N].rms_vs_centralized for N in Ns])
    ds = np.array([m.fig56[N].rms_vs_scaled for N in Ns])
    lat = np.array([m.fig56[N].lateral for N in Ns])
    dn = np.array([e.delta / e.N for e in m.eigen])
    i_min = int(np.argmin(dc))
    mid = len(Ns) // 2
    peak = max(m.eigen, key=lambda e: e.delta)
    symmetric = [e.N for e in m.eigen if e.delta / e.N < 1e-9]
    out = [
        f"- 18° formations, RMS(decentralized − centralized): {dc[0]:.3g} at N = {Ns[0]}, "
        f"minimum {dc[i_min]:.3g} at N = {Ns[i_min]}, {dc[-1]:.3g} at N = {Ns[-1]}"
        + (f" — it grows again after N = {Ns[i_min]}." if i_min < len(Ns) - 1 else "."),
        f"- 18° formations, RMS(decentralized − centralized with gains × N/2): {ds[0]:.3g} at "
        f"N = {Ns[0]} → {ds[-1]:.3g} at N = {Ns[-1]} ({_change(ds[0], ds[-1])}); largest "
        f"distance of the x-y path from the centralized path: {lat[0]:.3g} → {lat[-1]:.3g} m "
        f"({_change(lat[0], lat[-1])}).",
        f"- 18° formations are not symmetric for most N: δ/N = {dn[0]:.3f} at N = {Ns[0]}, "
        f"{dn[mid]:.3f} at N = {Ns[mid]}, {dn[-1]:.3g} at N = {Ns[-1]}; δ itself peaks at "
        f"{peak.delta:.3f} (N = {peak.N}) and is 0 (T = (N/2) I exactly) only for N = "
        f"{', '.join(map(str, symmetric)) or 'none'}. So δ does not shrink with N here; δ/N "
        "does, because the arc of the formation grows towards the full circle.",
    ]
    med_c, _, hi_c = _per_n(runs, m, "rms_vs_centralized")
    med_s, _, hi_s = _per_n(runs, m, "rms_vs_scaled")
    med_l, _, hi_l = _per_n(runs, m, "lateral")
    if med_c:
        n0, n1 = min(med_c), max(med_c)
        out.append(
            f"- Random formations (median [max] over the formations of each N), N = {n0} → "
            f"{n1}: RMS vs centralized {med_c[n0]:.3g} [{hi_c[n0]:.3g}] → {med_c[n1]:.3g} "
            f"[{hi_c[n1]:.3g}] ({_change(med_c[n0], med_c[n1])}); RMS vs gains × N/2 "
            f"{med_s[n0]:.3g} [{hi_s[n0]:.3g}] → {med_s[n1]:.3g} [{hi_s[n1]:.3g}] "
            f"({_change(med_s[n0], med_s[n1])}); x-y path distance {med_l[n0]:.3g} "
            f"[{hi_l[n0]:.3g}] → {med_l[n1]:.3g} [{hi_l[n1]:.3g}] m "
            f"({_change(med_l[n0], med_l[n1])})."
        )
    closer = [N for N in Ns if m.fig56[N].rms_vs_scaled < m.fig56[N].rms_vs_centralized]
    out.append(
        f"- The decentralized run is closer to the gains × N/2 response than to the centralized "
        f"one for {len(closer)} of the {len(Ns)} 18° formations"
        + (f" (N = {', '.join(map(str, closer))})." if closer else ".")
    )
    out.append(
        "- Why: eq. (17) is T = (N/2) (I + C/N), with C made of the sums in eq. (17) and "
        "eigenvalues 0, ±δ (eq. 18), so T/(N/2) → I only as δ/N → 0, and then F → (N/2) φ(e), "
        "not φ(e). From rest, that response moves along the same straight start-target line as "
        "the centralized one, on a different time course (K_p, K_d scaled by N/2)."
    )
    out.append(
        "- Check of the centralized law's formation independence (eq. 12): the largest "
        f"difference between any two centralized runs is {m.central_spread:.2g}, and their "
        f"largest distance from the start-target line is {m.central_lateral:.2g} m."
    )
    small = [b for b in m.boxes if b.N <= 8 and b.settled]
    large = [b for b in m.boxes if b.N >= 16 and b.settled]
    if small and large:
        out.append(
            f"- Fig. 7's claim (fewer outliers, extremes closer to the box as N grows): "
            f"{sum(b.outliers for b in small)} outliers for N = {small[0].N}..{small[-1].N} "
            f"against {sum(b.outliers for b in large)} for N = {large[0].N}..{large[-1].N}; "
            f"max − q3 (median over those N) {np.median([b.max - b.q3 for b in small]):.3g} s "
            f"against {np.median([b.max - b.q3 for b in large]):.3g} s; IQR "
            f"{np.median([b.q3 - b.q1 for b in small]):.3g} s against "
            f"{np.median([b.q3 - b.q1 for b in large]):.3g} s; "
            f"{sum(b.unconverged for b in m.boxes)} runs unconverged."
        )
    return out


def write_report(
    out: Path, runs: PaperRuns, m: Measurements, seed: int, per_n: int, wall: float
) -> Path:
    dec, cen, sc = (runs.fig56[k] for k in (DEC, CEN, SCALED))
    n_loops = 1 + 3 * len(FIG56_NS) + 2 * len(runs.fig7)
    lines = [
        "# Faal, Kalat, Onal: Figs. 3-7 reproduced, and the convergence claim measured",
        "",
        f"`eciton paper --seed {seed} --per-n {per_n}`: {n_loops} closed loops in one "
        f"batched call ({runs.wall_s:.2f} s; whole command {wall:.1f} s). "
        f"Integrator: vectorized RK45 (plant.batched), rtol {RTOL:g}, atol {ATOL:g}; "
        f"horizon adaptive (20 s, doubling, until |(e, ė)| ≤ {SETTLE_THRESHOLD * 1e-3:g} or "
        "1200 s). Settling time: first time after which ||e|| ≤ 0.01 holds to the end of the "
        f"horizon, refined on the dense output. Trajectories compared on a {GRID_DT:g} s grid "
        f"over 0-{WINDOW:g} s. Table 1 parameters: m = {runs.params.m:g}, I = {runs.params.I:g},"
        f" R = {runs.params.R:g}, K_p = {runs.gains.K_p:g}, K_d = {runs.gains.K_d:g}; target "
        f"{runs.params.target}.",
        "",
        "## Fig. 3",
        "",
        f"4 agents at 0°, 90°, 100°, 220°, decentralized: settling time "
        f"{_ts(runs.fig3.settling_time)} s (converged: {runs.fig3.converged}).",
        "",
        "## Fig. 4: eigenvalues of T for the 18° formations (eqs. 17-19, corrected)",
        "",
        "λ = ½[N, N+δ, N−δ]; *check* is the largest difference from numpy's eigenvalues of T; "
        "*slowest pole* is the largest real part of the linearized closed loop's poles.",
        "",
    ]
    lines += _table(
        ["N", "δ", "δ/N", "λ₁", "λ₂", "λ₃", "check", "slowest pole", "eig(T) > 0", "stable"],
        (
            [
                str(e.N),
                f"{e.delta:.4f}",
                f"{e.delta / e.N:.4f}",
                *(f"{v:.4f}" for v in e.eigenvalues),
                f"{e.eig_check:.1e}",
                f"{e.slowest_pole:.4f}",
                str(e.paper_condition),
                str(e.stable),
            ]
            for e in m.eigen
        ),
    )
    lines += [
        "",
        "## Figs. 5-6: settling time per N, 18° formations",
        "",
        "*gains × N/2*: the centralized law with K_p, K_d multiplied by N/2 — the response the "
        "decentralized law would give if T were exactly (N/2) I. RMS: pose distance "
        "sqrt(Δx² + Δy² + Δθ²) over 0-10 s; x-y path distance: largest distance of the "
        "decentralized x-y path from the centralized path, the straight start-target line.",
        "",
    ]
    lines += _table(
        [
            "N",
            "δ",
            "settling dec. [s]",
            "settling cen. [s]",
            "settling gains×N/2 [s]",
            "RMS dec−cen",
            "RMS dec−(gains×N/2)",
            "x-y path distance [m]",
        ],
        (
            [
                str(N),
                f"{e.delta:.3f}",
                _ts(dec[N].settling_time),
                _ts(cen[N].settling_time),
                _ts(sc[N].settling_time),
                f"{m.fig56[N].rms_vs_centralized:.4f}",
                f"{m.fig56[N].rms_vs_scaled:.4f}",
                f"{m.fig56[N].lateral:.4f}",
            ]
            for e, N in zip(m.eigen, FIG56_NS, strict=True)
        ),
    )
    lines += [
        "",
        f"## Fig. 7: settling time of {per_n} random formations per N (seed {seed})",
        "",
        f"Whiskers: most extreme settled run within {BOX_WHIS:g} IQR of the box; outliers "
        "beyond. *unconverged*: runs that did not reach the target within the horizon "
        "(left out of the statistics).",
        "",
    ]
    lines += _table(
        [
            "N",
            "runs",
            "median",
            "q1",
            "q3",
            "whisker lo",
            "whisker hi",
            "max",
            "outliers",
            "unconverged",
        ],
        (
            [
                str(b.N),
                str(b.runs),
                *(_fmt(v) for v in (b.median, b.q1, b.q3, b.whisker_lo, b.whisker_hi, b.max)),
                str(b.outliers),
                str(b.unconverged),
            ]
            for b in m.boxes
        ),
    )
    med_c, lo_c, hi_c = _per_n(runs, m, "rms_vs_centralized")
    med_s, lo_s, hi_s = _per_n(runs, m, "rms_vs_scaled")
    med_p, _, hi_p = _per_n(runs, m, "lateral")
    lines += [
        "",
        "## Does the decentralized response approach the centralized one as N grows?",
        "",
        "Random formations: distances over 0-10 s per N (median [min, max] over the formations); "
        "each decentralized run against the centralized run of the same formation and against "
        "the centralized law with gains × N/2.",
        "",
    ]
    lines += _table(
        ["N", "RMS dec−cen", "RMS dec−(gains×N/2)", "x-y path distance [m] (median, max)"],
        (
            [
                str(n),
                f"{med_c[n]:.4f} [{lo_c[n]:.4f}, {hi_c[n]:.4f}]",
                f"{med_s[n]:.4f} [{lo_s[n]:.4f}, {hi_s[n]:.4f}]",
                f"{med_p[n]:.4f}, {hi_p[n]:.4f}",
            ]
            for n in sorted(med_c)
        ),
    )
    lines += ["", "### Findings", "", *findings(runs, m), ""]
    p = out / "report.md"
    p.write_text("\n".join(lines), encoding="utf-8")
    return p


# ----------------------------------------------------------------------------------------------
# The command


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
    n_files = 5 + 6 + 1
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
