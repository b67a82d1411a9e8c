"""`eciton paper`'s figures: Figs. 3, 5, 6, 7 and the convergence plot, as PNGs (matplotlib,
Agg backend, imported only when the figures are drawn)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from deploy import scenario_args
from deploy.paper_sweeps import (
    CEN,
    DEC,
    FIG56_NS,
    Measurements,
    PaperRuns,
    per_n_spread,
)
from plant.batched import BatchResult
from plant.reference import SETTLE_THRESHOLD

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.colors import Colormap, Normalize

log = logging.getLogger(__name__)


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
        med, lo, hi = per_n_spread(runs, m, attr)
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


def _draw_adaptive(plt: ModuleType, m: Measurements, path: Path) -> None:
    """RMS to the centralized response against N, fixed and adaptive laws, sampled."""
    a = m.adaptive
    assert a is not None
    fig, ax = plt.subplots(figsize=(8, 5))
    floor = 1e-4
    Ns = sorted(a.fig56)
    for attr, colour, label in (("rms_fixed", "C0", "fixed"), ("rms_adaptive", "C3", "adaptive")):
        vals = [min(max(getattr(a.fig56[N], attr), floor), 10.0) for N in Ns]
        ax.semilogy(Ns, vals, "o-", color=colour, label=f"18° arcs: {label}")
        by_n: dict[int, list[float]] = {}
        for r in a.fig7:
            by_n.setdefault(r.N, []).append(min(max(getattr(r, attr), floor), 10.0))
        ns = sorted(by_n)
        if ns:
            ax.plot(
                ns,
                [np.median(by_n[n]) for n in ns],
                "--",
                color=colour,
                label=f"random: {label} (median, min-max)",
            )
            ax.fill_between(
                ns, [min(by_n[n]) for n in ns], [max(by_n[n]) for n in ns], color=colour, alpha=0.15
            )
    ax.axhline(0.02, color="k", lw=0.8, ls=":", label="goal 0.02")
    ax.set(xlabel="N", ylabel="RMS pose distance to the centralized run [m, rad]")
    ax.set_title(f"Fixed and adaptive decentralized laws, sampled at {a.rate:g} Hz")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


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
    if m.adaptive is not None:
        paths.append(out / "adaptive.png")
        _draw_adaptive(plt, m, paths[-1])
        tick()
    return paths
