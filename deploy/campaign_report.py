"""A fault campaign's results, aggregated and written: the table per scenario, the campaign's
answers (surviving share and recovery time against the share lost, the kind and N), CSV, JSON,
the markdown report and the plots.

Each result is one run's dict as deploy/faults_cmd.py collects it: the run's identity (run,
scenario, seed, baseline, baseline_run, n_agents, status, error, wall_s, record) and, for a run
that finished, deploy/campaign.py ``check_run``'s fields. Pure functions of those dicts, except
``write_plots``, which reads the records.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

CSV_FIELDS = (
    "run", "scenario", "seed", "baseline", "baseline_run", "status", "error", "n_agents",
    "kinds", "share_lost", "converged", "settling_time", "final_error", "fault_t",
    "max_error_after_fault", "recovery_time", "detection_latency", "forces_after_death",
    "stale_answers_applied", "rejections", "prediction", "prediction_detail", "prediction_agrees",
    "leftovers", "record_complete", "flags", "wall_s", "record",
)  # fmt: skip


def _median(xs: Iterable[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.median(v)) if v else None


def _p90(xs: Iterable[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.percentile(v, 90)) if v else None


def finished(results: Iterable[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return [r for r in results if r.get("status") == "ok"]


def aggregate(results: list[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per scenario (in the order first seen) over its faulted runs, with its
    baselines' settling times beside."""
    by_run = {r["run"]: r for r in results}
    names = list(dict.fromkeys(r["scenario"] for r in results if not r.get("baseline")))
    rows = []
    for name in names:
        runs = [r for r in results if r["scenario"] == name and not r.get("baseline")]
        done = finished(runs)
        bases = {r.get("baseline_run") for r in runs if r.get("baseline_run")}
        base_done = finished(by_run[b] for b in sorted(bases) if b in by_run)
        rejections: dict[str, int] = {}
        for r in done:
            for reason, n in (r.get("rejections") or {}).items():
                rejections[reason] = rejections.get(reason, 0) + int(n)
        predicted = [r for r in done if r.get("prediction_agrees") is not None]
        settle = [r.get("settling_time") for r in done]
        recovered = [r.get("recovery_time") for r in done]
        rows.append({
            "scenario": name,
            "kinds": ",".join(sorted({r.get("kinds", "none") for r in done})) or "-",
            "n_agents": _median(r.get("n_agents") for r in runs),
            "share_lost": _median(r.get("share_lost") for r in done),
            "runs": len(runs),
            "finished": len(done),
            "failed": sum(r.get("status") not in ("ok", "interrupted") for r in runs),
            "converged_share": sum(bool(r.get("converged")) for r in done) / len(done)
            if done else None,
            "settling_median": _median(settle),
            "settling_p90": _p90(settle),
            "baseline_settling_median": _median(b.get("settling_time") for b in base_done),
            "baseline_settling_p90": _p90(b.get("settling_time") for b in base_done),
            "worst_error_after_fault": max(
                (r["max_error_after_fault"] for r in done if r.get("max_error_after_fault")
                 is not None), default=None),
            "recovery_median": _median(recovered),
            "recovered": sum(x is not None for x in recovered),
            "detection_median": _median(r.get("detection_latency") for r in done),
            "forces_after_death": sum(int(r.get("forces_after_death") or 0) for r in done),
            "stale_answers_applied": sum(int(r.get("stale_answers_applied") or 0) for r in done),
            "rejections": rejections,
            "predicted": len(predicted),
            "agree": sum(bool(r["prediction_agrees"]) for r in predicted),
            "prediction": ",".join(sorted({r["prediction"] for r in predicted})) or "none",
            "leftovers": sum(len(r.get("leftovers") or []) for r in [*done, *base_done]),
            "record_complete": sum(bool(r.get("record_complete")) for r in done),
            "flagged": sum(bool(r.get("flags")) for r in done),
        })  # fmt: skip
    return rows


def _f(x: Any, fmt: str = ".3g", none: str = "-") -> str:
    if x is None:
        return none
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return format(x, fmt)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _rejections_text(d: Mapping[str, int]) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(d.items())) or "0"


TABLE_HEAD = (
    "scenario", "runs", "converged", "settling med/p90 [s]", "baseline med/p90 [s]",
    "worst |e| after fault", "recovery med [s]", "detect med [s]", "forces after death",
    "stale answers applied", "rejections", "prediction", "leftovers", "record complete",
)  # fmt: skip


def table_rows(rows: list[Mapping[str, Any]]) -> list[list[str]]:
    out = []
    for r in rows:
        n = r["finished"]
        out.append([
            r["scenario"],
            f"{n}/{r['runs']}" + (f" ({r['failed']} failed)" if r["failed"] else ""),
            _pct(r["converged_share"]),
            f"{_f(r['settling_median'])}/{_f(r['settling_p90'])}",
            f"{_f(r['baseline_settling_median'])}/{_f(r['baseline_settling_p90'])}",
            _f(r["worst_error_after_fault"]),
            f"{_f(r['recovery_median'])} ({r['recovered']}/{n})",
            _f(r["detection_median"]),
            str(r["forces_after_death"]),
            str(r["stale_answers_applied"]),
            _rejections_text(r["rejections"]),
            f"{r['agree']}/{r['predicted']} {r['prediction']}" if r["predicted"] else "-",
            str(r["leftovers"]),
            f"{r['record_complete']}/{n}",
        ])  # fmt: skip
    return out


def text_table(head: Iterable[str], rows: list[list[str]]) -> str:
    """Columns aligned with spaces, a rule under the head."""
    head = list(head)
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join(lines)


def markdown_table(head: Iterable[str], rows: list[list[str]]) -> str:
    head = list(head)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in row) + " |" for row in rows]
    return "\n".join(lines)


# --- the campaign's answers -------------------------------------------------------------------


def _kind_of(r: Mapping[str, Any]) -> str:
    return r.get("kinds") or "none"


def answers(results: list[Mapping[str, Any]]) -> dict[str, Any]:
    """Surviving share (runs that still converged) and median recovery time by (kind, share
    lost) and by (kind, N), with the no-fault runs as share 0 of every kind; and, at each share,
    the kind that hurts most: the lowest surviving share, then the longest median recovery,
    then the largest error after the fault."""
    done = [r for r in finished(results) if not r.get("baseline")]
    zero = [r for r in done if _kind_of(r) == "none"]
    if not zero:  # no no-fault scenario: the baselines are the runs with nothing lost
        zero = [r for r in finished(results) if r.get("baseline")]
        done += zero
    kinds = sorted({_kind_of(r) for r in done} - {"none"})

    def cell(runs: list[Mapping[str, Any]]) -> dict[str, Any]:
        return {
            "runs": len(runs),
            "surviving": sum(bool(r.get("converged")) for r in runs) / len(runs),
            "recovery_median": _median(r.get("recovery_time") for r in runs),
            "recovered": sum(r.get("recovery_time") is not None for r in runs),
            "worst_error": max(
                (r["max_error_after_fault"] for r in runs
                 if r.get("max_error_after_fault") is not None), default=None),
            "settling_median": _median(r.get("settling_time") for r in runs),
        }  # fmt: skip

    by_share: dict[str, dict[float, dict[str, Any]]] = {}
    by_n: dict[str, dict[int, dict[str, Any]]] = {}
    shares = sorted({round(float(r.get("share_lost") or 0.0), 3) for r in done if r in zero or
                     _kind_of(r) in kinds})  # fmt: skip
    for kind in kinds:
        mine = [r for r in done if _kind_of(r) == kind]
        by_share[kind] = {}
        for s in shares:
            runs = zero if s == 0 else [r for r in mine if round(r["share_lost"], 3) == s]
            if runs:
                by_share[kind][s] = cell(runs)
        by_n[kind] = {}
        for n in sorted({int(r["n_agents"]) for r in mine}):
            runs = [r for r in mine if int(r["n_agents"]) == n]
            by_n[kind][n] = cell(runs)
    worst: dict[float, str] = {}
    for s in shares:
        if s == 0:
            continue
        cells = {k: by_share[k][s] for k in kinds if s in by_share[k]}
        if len(cells) < 2:
            continue

        def hurt(k: str, cells: dict[str, dict[str, Any]] = cells) -> tuple[float, float, float]:
            c = cells[k]
            rec = c["recovery_median"]
            return (
                c["surviving"],
                -(math.inf if rec is None else rec),
                -(c["worst_error"] or 0.0),
            )

        worst[s] = min(cells, key=hurt)
    return {"kinds": kinds, "shares": shares, "by_share": by_share, "by_n": by_n, "worst": worst}


def _cell_text(c: Mapping[str, Any] | None) -> str:
    return "-" if c is None else f"{_pct(c['surviving'])}, {_f(c['recovery_median'])} s"


def answers_markdown(a: Mapping[str, Any]) -> str:
    if not a["kinds"]:
        return "No faulted run finished: nothing to compare.\n"
    out = ["Surviving share (runs that still converged) and median recovery time to 1 cm, "
           "by the share of agents lost (0: the no-fault runs):", ""]  # fmt: skip
    head = ["kind", *(f"{100 * s:.0f}% lost" for s in a["shares"])]
    rows = []
    for k in a["kinds"]:
        row = [k]
        for s in a["shares"]:
            c = a["by_share"][k].get(s)
            row.append(_cell_text(c))
        rows.append(row)
    out += [markdown_table(head, rows), ""]
    ns = sorted({n for k in a["kinds"] for n in a["by_n"][k]})
    out += ["The same by the number of agents N (every share > 0 together):", ""]
    rows = []
    for k in a["kinds"]:
        row = [k]
        for n in ns:
            c = a["by_n"][k].get(n)
            row.append(_cell_text(c))
        rows.append(row)
    out += [markdown_table(["kind", *(f"N = {n}" for n in ns)], rows), ""]
    if a["worst"]:
        out.append("The kind that hurts most at equal share (lowest surviving share, then the "
                   "longest recovery, then the largest error after the fault):")  # fmt: skip
        out.append("")
        for s, k in sorted(a["worst"].items()):
            c = a["by_share"][k][s]
            out.append(f"- {100 * s:.0f}% lost: **{k}** (surviving {_pct(c['surviving'])}, "
                       f"recovery {_f(c['recovery_median'])} s, worst |e| after the fault "
                       f"{_f(c['worst_error'])})")  # fmt: skip
        out.append("")
    return "\n".join(out)


# --- files -----------------------------------------------------------------------------------


def csv_text(results: list[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
    w.writeheader()
    for r in results:
        row = dict(r)
        row["rejections"] = json.dumps(r.get("rejections") or {}, sort_keys=True)
        row["leftovers"] = " ".join(str(p) for p in r.get("leftovers") or [])
        row["flags"] = "; ".join(r.get("flags") or [])
        w.writerow(row)
    return buf.getvalue()


def report_markdown(
    results: list[Mapping[str, Any]],
    meta: Mapping[str, Any],
    plots: Iterable[str] = (),
) -> str:
    """OUT/report.md: what ran, the table per scenario, the flagged and failed runs, the
    campaign's answers and the plots."""
    rows = aggregate(results)
    done = finished(results)
    n_base = len({r["baseline_run"] for r in results if r.get("baseline_run")})
    lines = [
        "# Fault campaign",
        "",
        f"`{meta.get('command', 'eciton faults')}`",
        "",
        f"{len(done)} of {len(results)} runs finished ({n_base} of them baselines), seeds "
        f"{meta.get('seeds')}, {meta.get('jobs')} side by side, wall time "
        f"{_f(meta.get('wall_s'), '.1f')} s." + (" **Interrupted**: the runs that had finished are "
        "kept below." if meta.get("interrupted") else ""),
        "",
    ]  # fmt: skip
    for err in meta.get("bad_input") or []:
        lines.append(f"- bad input: {err}")
    if meta.get("bad_input"):
        lines.append("")
    lines += ["## Per scenario", "", markdown_table(TABLE_HEAD, table_rows(rows)), ""]
    lines += [
        "Converged: share of the scenario's runs that settled. Settling: the plant's settling "
        "time, beside the baselines' (the same specs with no faults and no joins). Recovery: "
        "from the first fault until ||e|| stays within 1 cm. Detect: noticed_t - applied_t. "
        "Forces after death: a killed or left agent's forces that acted later than the "
        "staleness timeout after its fault. Stale answers applied: forces that acted though "
        "computed from a state older than the staleness timeout (plus two ticks) when they "
        "arrived. Prediction: agreeing runs / runs with a "
        "prediction (reference: the lockstep reference simulator to 1e-6; verdict: the "
        "plant's last stability verdict against converged).",
        "",
    ]
    bad = [r for r in results if r.get("status") not in ("ok", None)]
    flagged = [r for r in done if r.get("flags")]
    if flagged or bad:
        lines += ["## Flagged and failed runs", ""]
        for r in flagged:
            lines.append(f"- `{r['run']}`: " + "; ".join(r["flags"]))
        for r in bad:
            lines.append(f"- `{r['run']}` {r['status']}: {r.get('error') or ''}".rstrip(": "))
        lines.append("")
    lines += ["## Campaign answers", "", answers_markdown(answers(results))]
    plots = list(plots)
    if plots:
        lines += ["## Plots", ""] + [f"![{Path(p).stem}]({p})" for p in plots] + [""]
    return "\n".join(lines)


def write_plots(results: list[Mapping[str, Any]], out_dir: Path) -> list[str]:
    """plots/<scenario>.png (||e|| over time of every run over its baseline, the fault window
    shaded) and plots/settling_vs_share.png; returns the paths relative to ``out_dir``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from plant.record import read_record

    plots_dir = out_dir / "plots"
    plots_dir.mkdir(parents=True, exist_ok=True)
    by_run = {r["run"]: r for r in results}
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def curve(r: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
        if r["run"] not in curves:
            try:
                rec = read_record(r["record"])
            except (ValueError, OSError, KeyError, TypeError):
                return None
            curves[r["run"]] = (rec.state_array("t"), rec.state_array("error_norm"))
        return curves[r["run"]]

    written: list[str] = []
    for row in aggregate(results):
        runs = [r for r in finished(results) if r["scenario"] == row["scenario"]
                and not r.get("baseline")]  # fmt: skip
        if not runs:
            continue
        fig = Figure(figsize=(8, 4.5))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        for i, r in enumerate(runs):
            color = f"C{i % 10}"
            base = by_run.get(r.get("baseline_run") or "")
            if base is not None and base is not r and base.get("status") == "ok":
                c = curve(base)
                if c is not None:
                    ax.plot(*c, color=color, lw=0.8, ls="--", alpha=0.6)
            c = curve(r)
            if c is not None:
                ax.plot(*c, color=color, lw=1.2, label=f"seed {r['seed']}")
        windows = {(s, e) for r in runs for s, e in r.get("fault_windows") or []}
        mine = [curves[r["run"]] for r in runs if r["run"] in curves]
        t_max = max((c[0][-1] for c in mine if c[0].size), default=1.0)
        for start, end in sorted(windows, key=lambda w: (w[0], w[1] or math.inf)):
            stop = t_max if end is None else end  # to the end: the fault lasts
            ax.axvspan(start, max(stop, start + 1e-3), color="tab:red", alpha=0.08)
        ax.axhline(0.01, color="k", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_xlabel("t [s sim]")
        ax.set_ylabel("||e||")
        ax.set_title(f"{row['scenario']}: runs (solid) over their baselines (dashed); "
                     "fault window shaded", fontsize=9)  # fmt: skip
        ax.legend(fontsize=7, loc="upper right")
        path = plots_dir / f"{row['scenario']}.png"
        fig.savefig(path, dpi=90)
        written.append(str(path.relative_to(out_dir)))
    done = [r for r in finished(results) if not r.get("baseline")]
    if done:
        fig = Figure(figsize=(7, 4.5))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        settled = [r["settling_time"] for r in done if r.get("settling_time") is not None]
        top = 1.1 * max(settled) if settled else 1.0
        markers = {
            n: m
            for n, m in zip(sorted({r["n_agents"] for r in done}), "os^Dv<>p*h" * 9, strict=False)
        }
        kinds = sorted({_kind_of(r) for r in done})
        for j, kind in enumerate(kinds):
            for n, marker in markers.items():
                mine = [r for r in done if _kind_of(r) == kind and r["n_agents"] == n]
                if not mine:
                    continue
                x = [r["share_lost"] + 0.008 * (j - len(kinds) / 2) for r in mine]
                y = [top if r.get("settling_time") is None else r["settling_time"] for r in mine]
                face = [f"C{j}" if r.get("settling_time") is not None else "none" for r in mine]
                ax.scatter(x, y, marker=marker, edgecolors=f"C{j}", facecolors=face,
                           label=f"{kind}, N = {n}")  # fmt: skip
        ax.axhline(top, color="k", lw=0.5, ls=":")
        ax.set_xlabel("share of agents lost")
        ax.set_ylabel("settling time [s]  (hollow on the dotted line: did not settle)")
        ax.legend(fontsize=7, ncol=2)
        path = plots_dir / "settling_vs_share.png"
        fig.savefig(path, dpi=90)
        written.append(str(path.relative_to(out_dir)))
    return written
