"""Tests of `eciton paper` and `eciton bench` (deploy.paper_cmd, deploy.bench_cmd,
deploy.bench.paper): the files written, that the CSVs parse and agree with the reference
simulator and with each other, that report.md has its tables, the formation generator, the
distance measures, and the bench dispatcher. Reduced sweeps (--per-n 1 or 2) keep them fast."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from agent_fw.control_law import delta, resultant_map
from deploy import bench_cmd
from deploy.cli import build_parser, main
from deploy.paper_sweeps import (
    FIG7_NS,
    FIG56_NS,
    fig7_formations,
    lateral_deviation,
    rms_pose_distance,
    time_grid,
)
from plant.batched import simulate_batch
from plant.model import ObjectParams, rim_points
from plant.reference import Scenario, simulate

PER_N = 2
FILES = (
    "fig3.csv",
    "fig3.png",
    "fig4_eigenvalues.csv",
    "fig5.png",
    "fig5_6_summary.csv",
    "fig5_6_trajectories.csv",
    "fig6.png",
    "fig7.png",
    "fig7_runs.csv",
    "fig7_stats.csv",
    "convergence.png",
    "adaptive_runs.csv",
    "adaptive.png",
    "report.md",
)


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def opt_float(text: str) -> float | None:
    return None if text == "" else float(text)


@pytest.fixture(scope="module")
def paper_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("paper")
    assert main(["paper", "--out", str(out), "--per-n", str(PER_N), "--no-progress"]) == 0
    return out


def test_paper_writes_every_file(paper_out: Path):
    for name in FILES:
        path = paper_out / name
        assert path.is_file() and path.stat().st_size > 0, name
        if name.endswith(".png"):
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_fig7_runs_match_the_reference_simulator(paper_out: Path):
    rows = read_csv(paper_out / "fig7_runs.csv")
    assert len(rows) == PER_N * len(FIG7_NS)
    assert sorted({int(r["N"]) for r in rows}) == list(FIG7_NS)
    params = ObjectParams()
    for row in rows:
        angles = [float(a) for a in row["angles_deg"].split()]
        assert len(angles) == int(row["N"])
        assert all(0.0 <= a < 360.0 for a in angles)
        assert row["converged"] in ("True", "False")
        r = rim_points(angles, params.R)
        assert float(row["delta"]) == pytest.approx(delta(r).real, rel=1e-6)
    for row in rows[:: max(1, len(rows) // 4)]:  # a few, one at a time with solve_ivp
        angles = np.array([float(a) for a in row["angles_deg"].split()])
        ref = simulate(Scenario(r=rim_points(angles, params.R)))
        ts = opt_float(row["settling_time"])
        assert (ts is None) == (ref.settling_time is None)
        if ts is not None:
            assert ts == pytest.approx(ref.settling_time, abs=1e-6)  # CSV keeps 9 digits


def test_fig7_stats_agree_with_the_runs(paper_out: Path):
    runs = read_csv(paper_out / "fig7_runs.csv")
    stats = read_csv(paper_out / "fig7_stats.csv")
    assert [int(s["N"]) for s in stats] == list(FIG7_NS)
    for s in stats:
        ts = [
            float(r["settling_time"]) for r in runs if r["N"] == s["N"] and r["settling_time"] != ""
        ]
        assert int(s["runs"]) == PER_N and int(s["settled"]) == len(ts)
        assert float(s["median"]) == pytest.approx(np.median(ts), rel=1e-6)
        assert float(s["max"]) == pytest.approx(max(ts), rel=1e-6)
        lo, q1, q3, hi = (float(s[k]) for k in ("whisker_lo", "q1", "q3", "whisker_hi"))
        assert min(ts) - 1e-9 <= lo <= q1 <= float(s["median"]) <= q3 <= hi <= max(ts) + 1e-9


def test_fig56_and_fig4_tables(paper_out: Path):
    summary = read_csv(paper_out / "fig5_6_summary.csv")
    eig = read_csv(paper_out / "fig4_eigenvalues.csv")
    assert [int(r["N"]) for r in summary] == list(FIG56_NS) == [int(r["N"]) for r in eig]
    cen = {float(r["settling_time_centralized"]) for r in summary}
    assert max(cen) - min(cen) < 1e-6  # the centralized response does not depend on N
    for row in eig:
        N = int(row["N"])
        r = rim_points(18.0 * np.arange(N), ObjectParams().R)
        lam = sorted(float(row[f"lambda_{i}"]) for i in (1, 2, 3))
        numeric = sorted(np.linalg.eigvals(resultant_map(r)).real)
        np.testing.assert_allclose(lam, numeric, rtol=1e-8, atol=1e-12)  # CSV: 9 digits
        assert float(row["delta"]) == pytest.approx(abs(delta(r)), rel=1e-8, abs=1e-12)
    # spot-check one decentralized settling time against solve_ivp
    row = summary[5]
    N = int(row["N"])
    ref = simulate(Scenario(r=rim_points(18.0 * np.arange(N), ObjectParams().R)))
    assert float(row["settling_time_decentralized"]) == pytest.approx(ref.settling_time, abs=1e-6)

    traj = read_csv(paper_out / "fig5_6_trajectories.csv")
    assert len(traj) == 3 * len(FIG56_NS) * time_grid().size
    assert {r["controller"] for r in traj} == {
        "decentralized",
        "centralized",
        "centralized_gains_N/2",
    }


def test_report_has_the_tables(paper_out: Path):
    text = (paper_out / "report.md").read_text(encoding="utf-8")
    for heading in ("## Fig. 3", "## Fig. 4", "## Figs. 5-6", "## Fig. 7", "### Findings"):
        assert heading in text
    assert "| N | runs | median | q1 | q3 |" in text
    assert "| N | δ | δ/N | λ₁ | λ₂ | λ₃ |" in text
    assert "RMS dec−cen" in text
    table_rows = [ln for ln in text.splitlines() if ln.startswith("| 20 |")]
    # N = 20 in the eigenvalue, Figs. 5-6, Fig. 7, distance tables and the adaptive column's two
    assert len(table_rows) == 6
    # the Fig. 7 median for N = 4 in the report is the CSV's
    stats = {s["N"]: s for s in read_csv(paper_out / "fig7_stats.csv")}
    fig7_rows = [ln for ln in text.split("## Fig. 7")[1].splitlines() if ln.startswith("| 4 |")]
    assert fig7_rows[0].split("|")[3].strip() == f"{float(stats['4']['median']):.4f}"


def test_formations_are_seeded_and_nested():
    small, large = fig7_formations(0, 2), fig7_formations(0, 3)
    by_key = {(f.N, f.k): f.angles_deg for f in large}
    for f in small:
        np.testing.assert_array_equal(f.angles_deg, by_key[(f.N, f.k)])
    other = fig7_formations(1, 2)
    assert not np.allclose(small[0].angles_deg, other[0].angles_deg)
    with pytest.raises(ValueError):
        fig7_formations(0, 0)


def test_distance_measures():
    params = ObjectParams()
    grid = time_grid(2.0, 0.01)
    a, b, c = simulate_batch(
        [
            Scenario(r=rim_points([0, 120, 240], params.R), controller="centralized"),
            Scenario(r=rim_points([0, 90], params.R), controller="centralized"),
            Scenario(r=rim_points([0, 90, 100, 220], params.R)),
        ],
        t_eval=grid,
    )
    assert rms_pose_distance(a, b) < 1e-9  # centralized: formation-independent
    assert rms_pose_distance(a, c) > 1e-3
    assert lateral_deviation(a, a.y[0], params.target) < 1e-8  # moves on the start-target line
    d = c.y[:, :2] - a.y[:, :2]
    assert lateral_deviation(c, c.y[0], params.target) <= np.max(np.hypot(d[:, 0], d[:, 1]))
    assert lateral_deviation(c, c.y[0], params.target) > 1e-3


def test_bench_paper_prints_times_ratio_and_delta(capsys: pytest.CaptureFixture[str]):
    assert main(["bench", "paper", "--per-n", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    for label in ("batched", "one at a time", "ratio", "max |delta settling time|"):
        assert label in out
    assert main(["bench", "paper", "--per-n", "1", "--no-progress", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["runs"] == len(FIG7_NS)
    assert data["ratio"] == pytest.approx(data["one_at_a_time_s"] / data["batched_s"])
    assert data["max_abs_delta_settling_time_s"] <= 1e-6
    assert data["settled_on_one_side_only"] == 0


def test_bench_dispatcher(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]):
    assert main(["bench"]) == 2  # no sub-bench: help
    assert "paper" in capsys.readouterr().out
    monkeypatch.setattr(
        bench_cmd,
        "_SUB_BENCHES",
        (("deploy.bench.paper", True), ("deploy.bench_not_written_yet", False)),
    )
    build_parser()  # a missing optional sub-bench is skipped
    monkeypatch.setattr(bench_cmd, "_SUB_BENCHES", (("deploy.bench_not_written_yet", True),))
    with pytest.raises(ModuleNotFoundError):
        build_parser()


def test_adaptive_column_matches_the_reference_simulator(paper_out: Path):
    """The third column: an arc's and a random formation's RMS to the centralized run, fixed
    and adaptive, recomputed one at a time with plant.reference (sampled, rk4) on the 0.01 s
    grid; the report's section carries the arc's figures."""
    rows = {
        (r["family"], int(r["N"]), int(r["k"])): r
        for r in read_csv(paper_out / "adaptive_runs.csv")
    }
    assert len(rows) == len(FIG56_NS) + PER_N * len(FIG7_NS)
    f = [f for f in fig7_formations(0, PER_N) if f.N == 5][1]
    for key, angles in ((("arc18", 6, 0), 18.0 * np.arange(6)), (("random", 5, 1), f.angles_deg)):
        r = rim_points(angles, ObjectParams().R)
        ref = {
            c: simulate(Scenario(r=r, controller=c, rate=100.0), t_end=10.0, method="rk4")
            for c in ("decentralized", "centralized", "adaptive")
        }
        for c, col in (("decentralized", "rms_fixed"), ("adaptive", "rms_adaptive")):
            d = ref[c].y[::10, :3] - ref["centralized"].y[::10, :3]
            expected = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
            assert float(rows[key][col]) == pytest.approx(expected, rel=1e-7), (key, c)
        ts = float(rows[key]["settling_time_adaptive"])
        assert ts == pytest.approx(ref["adaptive"].settling_time, abs=1e-6)
    text = (paper_out / "report.md").read_text(encoding="utf-8")
    section = text.split("## The adaptive law, a third column")[1]
    assert f"| 6 | {float(rows[('arc18', 6, 0)]['rms_fixed']):.4f} |" in section
    assert "worst over N ≥ 4" in section
