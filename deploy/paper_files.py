"""`eciton paper`'s text output: the per-figure CSVs and report.md (tables and findings built
from the measurements)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agent_fw.control_law import delta
from deploy.paper_sweeps import (
    ATOL,
    BOX_WHIS,
    CEN,
    DEC,
    FIG56_NS,
    GRID_DT,
    RTOL,
    SCALED,
    WINDOW,
    AdaptiveMeasurements,
    AdaptiveRow,
    Measurements,
    PaperRuns,
    fig56_angles,
    per_n_spread,
)
from plant.batched import BatchResult
from plant.reference import SETTLE_THRESHOLD

if TYPE_CHECKING:
    pass

log = logging.getLogger(__name__)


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
    if m.adaptive is not None:
        p = out / "adaptive_runs.csv"
        _write_lines(
            p,
            "family,N,k,rms_fixed,rms_adaptive,settling_time_centralized,settling_time_fixed,"
            "settling_time_adaptive",
            (
                f"{fam},{a.N},{a.k},{a.rms_fixed:.9g},{a.rms_adaptive:.9g},"
                f"{_fmt(a.ts_centralized, '.9g')},{_fmt(a.ts_fixed, '.9g')},"
                f"{_fmt(a.ts_adaptive, '.9g')}"
                for fam, rows in (("arc18", m.adaptive.fig56.values()), ("random", m.adaptive.fig7))
                for a in rows
            ),
        )
        paths.append(p)
    return paths


ADAPTIVE_GOAL = 0.02  # RMS pose distance to the centralized response for every N >= 4


def _worst(rows: Iterable[AdaptiveRow]) -> tuple[float, float]:
    rows = [a for a in rows if a.N >= 4]
    return max(a.rms_fixed for a in rows), max(a.rms_adaptive for a in rows)


def adaptive_section(a: AdaptiveMeasurements) -> list[str]:
    """report.md's third column: the fixed and adaptive laws, sampled, against the centralized."""
    lines = [
        "",
        f"## The adaptive law, a third column (sampled at {a.rate:g} Hz)",
        "",
        "The adaptive law (docs/adaptive.md) learns from successive samples, so it runs only as "
        f"firmware does: here the fixed decentralized law, the centralized law and the adaptive "
        f"law all at {a.rate:g} Hz, forces held over each period, RK4 at 1 ms (plant.batched_"
        "sampled), Table 1 gains. RMS: pose distance to the centralized run sampled the same way, "
        f"on the {GRID_DT:g} s grid over 0-{WINDOW:g} s (inf: diverged). Goal: ≤ "
        f"{ADAPTIVE_GOAL:g} for every N ≥ 4.",
        "",
        "18° arcs:",
        "",
    ]
    lines += _table(
        ["N", "RMS fixed", "RMS adaptive", "settling cen. [s]", "fixed [s]", "adaptive [s]"],
        (
            [
                str(r.N),
                f"{r.rms_fixed:.4f}",
                f"{r.rms_adaptive:.4f}",
                _ts(r.ts_centralized),
                _ts(r.ts_fixed),
                _ts(r.ts_adaptive),
            ]
            for r in a.fig56.values()
        ),
    )
    by_n: dict[int, list[AdaptiveRow]] = {}
    for r in a.fig7:
        by_n.setdefault(r.N, []).append(r)
    lines += ["", "Random formations (median [max] over the formations of each N):", ""]
    lines += _table(
        [
            "N",
            "runs",
            "RMS fixed",
            "RMS adaptive",
            f"adaptive ≤ {ADAPTIVE_GOAL:g}",
            "adaptive < fixed",
        ],
        (
            [
                str(n),
                str(len(rs)),
                f"{np.median([r.rms_fixed for r in rs]):.4f} [{max(r.rms_fixed for r in rs):.4f}]",
                f"{np.median([r.rms_adaptive for r in rs]):.4f} "
                f"[{max(r.rms_adaptive for r in rs):.4f}]",
                str(sum(r.rms_adaptive <= ADAPTIVE_GOAL for r in rs)),
                str(sum(r.rms_adaptive < r.rms_fixed for r in rs)),
            ]
            for n, rs in sorted(by_n.items())
        ),
    )
    lines += [""]
    for name, rows in (("18° arcs", list(a.fig56.values())), ("random formations", a.fig7)):
        if not any(r.N >= 4 for r in rows):
            continue
        fixed, adaptive = _worst(rows)
        missed = sorted({r.N for r in rows if r.N >= 4 and r.rms_adaptive > ADAPTIVE_GOAL})
        lines.append(
            f"- {name}, worst over N ≥ 4: fixed {fixed:.4f}, adaptive {adaptive:.4f}; adaptive "
            f"above {ADAPTIVE_GOAL:g} at N = {', '.join(map(str, missed)) or 'none'}."
        )
    two = a.fig56.get(2)
    if two is not None:
        lines.append(f"- N = 2 arc: fixed {two.rms_fixed:.4f}, adaptive {two.rms_adaptive:.4f}.")
    return lines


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
    med_c, _, hi_c = per_n_spread(runs, m, "rms_vs_centralized")
    med_s, _, hi_s = per_n_spread(runs, m, "rms_vs_scaled")
    med_l, _, hi_l = per_n_spread(runs, m, "lateral")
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
    med_c, lo_c, hi_c = per_n_spread(runs, m, "rms_vs_centralized")
    med_s, lo_s, hi_s = per_n_spread(runs, m, "rms_vs_scaled")
    med_p, _, hi_p = per_n_spread(runs, m, "lateral")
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
    lines += ["", "### Findings", "", *findings(runs, m)]
    if m.adaptive is not None:
        lines += adaptive_section(m.adaptive)
    lines += [""]
    p = out / "report.md"
    p.write_text("\n".join(lines), encoding="utf-8")
    return p
