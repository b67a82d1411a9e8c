"""`eciton paper`'s sweeps and measurements: every closed loop of Figs. 3, 5-7 integrated in one
batched call (``run_sweeps``), and what is measured on them (``measure``): distances between the
decentralized and centralized responses, Fig. 4's eigenvalues of T, Fig. 7's box statistics.

The adaptive law's column (``run_sampled_sweeps``, ``adaptive_measure``): the adaptive law
(agent_fw.adaptive) learns from successive samples, so it exists only as firmware runs it, at
a control rate. The same formations (18-degree arcs, Fig. 7's random ones) are run sampled at
SAMPLED_RATE with the batched sampled engine (plant.batched_sampled), the fixed law, the
centralized law and the adaptive law side by side, and each decentralized law is compared with
the centralized one sampled the same way.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from agent_fw.control_law import Gains, T_eigenvalues, delta, resultant_map
from deploy import scenario_args
from plant.batched import BatchResult, simulate_batch
from plant.batched_sampled import SampledResult, simulate_sampled_batch
from plant.model import ObjectParams, rim_points
from plant.reference import Scenario
from plant.stability import stability

if TYPE_CHECKING:
    pass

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
ADA = "adaptive"
SAMPLED_RATE = 100.0  # [Hz] the adaptive column's control rate (the firmware's default)
PHYSICS_DT = 1e-3  # [s] the plant's RK4 step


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
    sampled: SampledRuns | None = None  # the adaptive column's runs


@dataclass
class SampledRuns:
    """The formations of Figs. 5-7 sampled at ``rate``: fixed, centralized and adaptive laws,
    each run's states thinned to the common grid."""

    rate: float
    fig56: dict[str, dict[int, SampledResult]]  # DEC, CEN, ADA -> N -> run (18-degree arcs)
    fig7: list[tuple[Formation, dict[str, SampledResult]]]  # formation, controller -> run
    wall_s: float = 0.0


def _thin(res: SampledResult, step: int) -> SampledResult:
    """The run on every step-th point of its physics grid (the paper's common grid)."""
    return replace(res, t=res.t[::step], y=res.y[::step], error_norm=res.error_norm[::step])


def run_sampled_sweeps(
    seed: int,
    per_n: int,
    params: ObjectParams | None = None,
    gains: Gains | None = None,
    rate: float = SAMPLED_RATE,
    progress: Callable[[int], None] | None = None,
) -> SampledRuns:
    """Figs. 5-6's arcs and Fig. 7's formations under the three laws, sampled at ``rate``
    (plant.batched_sampled, one call per N for Fig. 7 to bound memory), over 0-WINDOW s."""
    params = params or ObjectParams()
    gains = gains or Gains()
    step = max(1, round(GRID_DT / PHYSICS_DT))
    laws = (DEC, CEN, ADA)
    t0 = time.perf_counter()

    def run(rs: list[np.ndarray]) -> list[dict[str, SampledResult]]:
        scenarios = [
            Scenario(r=r, controller=c, params=params, gains=gains, rate=rate)
            for r in rs
            for c in laws
        ]
        res = simulate_sampled_batch(scenarios, t_end=WINDOW, physics_dt=PHYSICS_DT)
        if progress is not None:
            progress(len(scenarios))
        return [
            {c: _thin(res[3 * i + j], step) for j, c in enumerate(laws)} for i in range(len(rs))
        ]

    arcs = run([rim_points(fig56_angles(N), params.R) for N in FIG56_NS])
    fig56 = {c: {N: a[c] for N, a in zip(FIG56_NS, arcs, strict=True)} for c in laws}
    fig7: list[tuple[Formation, dict[str, SampledResult]]] = []
    formations = fig7_formations(seed, per_n)
    for N in sorted({f.N for f in formations}):
        these = [f for f in formations if f.N == N]
        fig7 += list(
            zip(these, run([rim_points(f.angles_deg, params.R) for f in these]), strict=True)
        )
    return SampledRuns(rate, fig56, fig7, time.perf_counter() - t0)


def run_sweeps(
    seed: int,
    per_n: int,
    params: ObjectParams | None = None,
    gains: Gains | None = None,
    progress: Callable[[int], None] | None = None,
    sampled: bool = True,
) -> PaperRuns:
    """Build every scenario of Figs. 3, 5-7 and integrate them in one batched call; with
    ``sampled`` also the adaptive column's runs (run_sampled_sweeps)."""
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
    extra = run_sampled_sweeps(seed, per_n, params, gains, progress=progress) if sampled else None
    return PaperRuns(grid, params, gains, results[0], fig56, fig7, wall, extra)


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
class AdaptiveRow:
    """One formation, sampled: the fixed and adaptive laws against the centralized one."""

    N: int
    k: int  # index among the random formations of this N (0 for an arc)
    rms_fixed: float  # RMS pose distance to the centralized run, 0-WINDOW s (inf: diverged)
    rms_adaptive: float
    ts_centralized: float | None
    ts_fixed: float | None
    ts_adaptive: float | None


@dataclass
class AdaptiveMeasurements:
    rate: float
    fig56: dict[int, AdaptiveRow]  # 18-degree arcs
    fig7: list[AdaptiveRow]  # random formations


def _sampled_rms(a: SampledResult, b: SampledResult) -> float:
    if a.diverged or b.diverged:
        return float("inf")
    d = a.y[:, :3] - b.y[:, :3]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _adaptive_row(N: int, k: int, runs: dict[str, SampledResult]) -> AdaptiveRow:
    cen = runs[CEN]
    return AdaptiveRow(
        N,
        k,
        _sampled_rms(runs[DEC], cen),
        _sampled_rms(runs[ADA], cen),
        cen.settling_time,
        runs[DEC].settling_time,
        runs[ADA].settling_time,
    )


def adaptive_measure(sampled: SampledRuns) -> AdaptiveMeasurements:
    arcs = {
        N: _adaptive_row(N, 0, {c: sampled.fig56[c][N] for c in (DEC, CEN, ADA)}) for N in FIG56_NS
    }
    return AdaptiveMeasurements(
        sampled.rate, arcs, [_adaptive_row(f.N, f.k, r) for f, r in sampled.fig7]
    )


@dataclass
class Measurements:
    eigen: list[EigenRow]
    fig56: dict[int, Comparison]
    fig7: list[Comparison]
    boxes: list[BoxRow]
    central_spread: float  # max pose difference between any two centralized runs
    central_lateral: float  # max distance of a centralized path from the start-target line
    adaptive: AdaptiveMeasurements | None = None  # the adaptive column (sampled runs)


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
        adaptive=None if runs.sampled is None else adaptive_measure(runs.sampled),
    )


def per_n_spread(
    runs: PaperRuns, m: Measurements, attr: str
) -> tuple[dict[int, float], dict[int, float], dict[int, float]]:
    """Median, min and max of a Comparison field over the Fig. 7 formations of each N."""
    by_n: dict[int, list[float]] = {}
    for (f, _, _), c in zip(runs.fig7, m.fig7, strict=True):
        by_n.setdefault(f.N, []).append(getattr(c, attr))
    med = {n: float(np.median(v)) for n, v in by_n.items()}
    lo = {n: float(np.min(v)) for n, v in by_n.items()}
    hi = {n: float(np.max(v)) for n, v in by_n.items()}
    return med, lo, hi
