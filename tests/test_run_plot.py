"""plant.run_plot: what the plot of a run marks and says, read from the figure's own lists."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from plant.record import RunRecorder, read_record
from plant.record_cli import plot
from plant.run_plot import Mark, event_marks, figure, label_rows, plot_title

R = 0.2
DT = 0.01
ANGLES = {"a0": 0.0, "a1": 90.0, "a2": 100.0, "a3": 220.0, "a4": 300.0}


def rim(deg: float) -> list[float]:
    return [R * math.cos(math.radians(deg)), R * math.sin(math.radians(deg))]


SCENARIO = {
    "run": "faulted",
    "agents": [{"agent_id": a, "r": rim(d), "index": i} for i, (a, d) in enumerate(ANGLES.items())],
    "joins": [{"t": 1.5, "agent_id": "j0", "r": rim(45.0), "index": 5}],
    "gains": {"K_p": 10.0, "K_d": 5.0},
    "kp": 10.0,
    "kd": 5.0,
    "controller": "decentralized",
    "clock": "lockstep",
    "rate": 100.0,
    "target": [1.0, 1.0, 1.0],
}


def ev(t: float, kind: str, agent: str = "", detail: str = "", **data) -> dict:
    return {"t": t, "kind": kind, "agent_id": agent, "detail": detail, "data": data}


def fault(
    t: float, kind: str, *agents: str, duration: float | None = None, asked: float | None = None
) -> dict:
    """A `fault` event at the tick t the plant opened it, asked for at ``asked`` (default t)."""
    asked_t = t if asked is None else asked
    return ev(t, "fault", "", kind, fault_kind=kind, agents=",".join(agents), asked_t=asked_t,
              duration=duration, params={})  # fmt: skip


def verdict(t: float, acting: list[str], stable: bool = True, degenerate: str = "") -> dict:
    return ev(t, "verdict", "", "...", acting=acting, stable=stable, sampled_stable=stable,
              degenerate=degenerate, eigenvalues=[[1.0, 0.0]] * 3)  # fmt: skip


FIVE = list(ANGLES)
EVENTS = [
    *[ev(0.0, "join", a, "first join", r_x=rim(d)[0], r_y=rim(d)[1]) for a, d in ANGLES.items()],
    ev(0.0, "start", "", "lockstep"),
    verdict(0.0, FIVE),
    fault(1.0, "kill", "a2"),
    fault(1.0, "kill", "a4"),  # asked at the same time: two labels, not one
    ev(1.01, "leave", "a2", "liveliness token withdrawn"),
    verdict(1.01, ["a0", "a1", "a3", "a4"]),
    ev(1.01, "leave", "a4", "liveliness token withdrawn"),
    verdict(1.01, ["a0", "a1", "a3"]),
    ev(1.5, "join", "j0", "first join"),
    verdict(1.5, ["a0", "a1", "a3", "j0"]),
    fault(2.01, "freeze", "a3", duration=1.0, asked=2.0),  # due on the tick after it
    ev(2.05, "barrier_timeout", "a3", "no answer to tick 205"),
    verdict(2.05, ["a0", "a1", "j0"], degenerate="all agents on one side of the centre: ..."),
    ev(3.02, "barrier_rejoin", "a3", "answered tick 302 in time"),
    verdict(3.02, ["a0", "a1", "a3", "j0"]),
    fault(3.5, "motor_dead", "a0"),
    verdict(3.5, ["a1", "a3", "j0"]),
    ev(4.0, "end", "", "duration"),
]


def write_record(path: Path, events: list[dict] = EVENTS, ticks: int = 400) -> None:
    with RunRecorder(path, SCENARIO) as rec:
        pending = sorted(events, key=lambda e: e["t"])
        for k in range(ticks):
            t = k * DT
            while pending and pending[0]["t"] <= t + 1e-9:
                rec.event(pending.pop(0))
            err = math.exp(-t)
            rec.state({
                "seq": k, "t": t, "pose": [1 - err, 1 - 0.8 * err, 1 - 0.5 * err],
                "velocity": [0.0, 0.0, 0.0], "e": [err, err, err], "e_dot": [0.0, 0.0, 0.0],
                "error_norm": math.sqrt(3) * err, "agents_alive": 4,
            })  # fmt: skip
            acting = [a for a in ANGLES if not (a in ("a2", "a4") and t >= 1.01)]
            rec.forces({
                "t": t, "seq": k,
                "forces": {a: {"f": [0.1 * (i + 1) * err, 0.0], "r": rim(ANGLES[a]),
                               "state_seq": k, "age": 0.0}
                           for i, a in enumerate(acting)},
            })  # fmt: skip
        for e in pending:
            rec.event(e)
        rec.summary({"settling_time": 3.2, "converged": True, "final_error": 0.01})


def test_each_fault_is_marked_when_asked_with_its_kind_and_agent_and_its_detection_beside():
    marks = event_marks(EVENTS)
    faults = [m for m in marks if m.kind == "fault"]
    assert [(m.t, m.label) for m in faults] == [
        (1.0, "kill a2"),
        (1.0, "kill a4"),
        (2.0, "freeze a3 for 1 s"),
        (3.5, "motor_dead a0"),
    ]
    detected = [(m.t, m.label) for m in marks if m.kind == "detected"]
    assert detected == [
        (1.01, "a2 left +10 ms (kill)"),
        (1.01, "a4 left +10 ms (kill)"),
        (2.05, "a3 no answer +50 ms (freeze)"),
    ]
    assert [(m.t, m.label) for m in marks if m.kind in ("join", "recovered")] == [
        (1.5, "j0 joined"),
        (3.02, "a3 back"),
    ]


def test_verdicts_are_marked_and_an_unstable_or_degenerate_one_is_said():
    marks = event_marks(EVENTS)
    verdicts = [m for m in marks if m.kind in ("verdict", "unstable")]
    assert verdicts[0].t == 1.01  # the starting formation's plain "stable" is the title's
    (odd,) = [m for m in verdicts if m.kind == "unstable"]
    assert odd.t == 2.05
    assert odd.label == "-> 3 acting: stable (all agents on one side of the centre)"
    unstable = event_marks([ev(0.0, "start"), verdict(0.0, ["a0"], stable=False)])
    assert [(m.kind, m.label) for m in unstable] == [("unstable", "-> 1 acting: UNSTABLE")]


def test_joins_of_the_starting_formation_are_not_marked():
    assert event_marks(EVENTS[:5]) == []


def test_simultaneous_labels_go_to_different_rows_and_distant_ones_share_a_row():
    marks = [Mark(1.0, "fault", "kill a2"), Mark(1.0, "fault", "kill a4"),
             Mark(1.01, "detected", "a2 left"), Mark(9.0, "fault", "kill a1")]  # fmt: skip
    rows = label_rows(marks, span=10.0, chars_across=100)
    assert len(set(rows[:3])) == 3
    assert rows[3] == 0
    # A label 9 characters long (with its margin) over 10 s at 100 characters takes 0.9 s:
    assert label_rows([Mark(0.0, "fault", "x" * 7), Mark(0.89, "fault", "y")], 10.0, 100) == [0, 1]
    assert label_rows([Mark(0.0, "fault", "x" * 7), Mark(0.91, "fault", "y")], 10.0, 100) == [0, 0]
    crowded = label_rows([Mark(0.0, "fault", "z")] * 5, 10.0, 100, max_rows=3)
    assert crowded[:3] == [0, 1, 2] and max(crowded) == 2


def test_the_title_gives_n_the_formation_and_the_gains():
    title = plot_title(SCENARIO, "faulted")
    first, second = title.splitlines()
    assert first == "faulted: N = 5, decentralized, K_p = 10, K_d = 5, lockstep at 100 Hz"
    assert second == (
        "formation: 0°, 90°, 100°, 220°, 300° at |r| = 0.2 m; j0 at 45° joins at t = 1.5 s"
    )
    many = {"agents": [{"agent_id": f"a{k}", "r": rim(5.0 * k)} for k in range(64)]}
    assert "N = 64" in plot_title(many, "big")
    assert "formation: 0°, 5°, 10°, 15°, ..., 310°, 315°" in plot_title(many, "big")
    assert plot_title({"agents": 4}, "old", complete=False) == "old (truncated record): N = 4"


def test_the_figure_draws_every_label_the_forces_of_each_agent_and_the_legend_off_the_curves(
    tmp_path: Path,
):
    write_record(tmp_path / "run.mcap")
    record = read_record(tmp_path / "run.mcap")
    fig, info = figure(record, "faulted")
    assert info.force_agents == ["a0", "a1", "a2", "a3", "a4"]
    texts = [t.get_text().strip() for t in fig.axes[0].texts]
    assert texts == [m.label for m in info.marks]
    assert texts.count("kill a2") == 1 and texts.count("kill a4") == 1
    force_lines = {ln.get_label(): ln for ln in info.time_axes[-1].get_lines()}
    assert set(info.force_agents) <= set(force_lines)
    a1 = [f for f in record.forces if f["agent_id"] == "a1"]
    np.testing.assert_allclose(force_lines["a1"].get_ydata(), [np.hypot(*f["f"]) for f in a1])
    a4 = force_lines["a4"].get_ydata()  # a4 acts until it is killed, then no force is drawn
    assert np.isfinite(a4[:101]).all() and np.isnan(a4[102:]).all()
    assert info.path_axes is not None and info.legend_axes is not None
    xy = info.path_axes.get_lines()[0]
    np.testing.assert_allclose(xy.get_xdata(), record.state_array("pose")[:, 0])
    # The legend sits in an axes of its own, clear of every axes with curves:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()
    legend = info.legend_axes.get_legend()
    assert legend is not None and "fault, when asked" in [t.get_text() for t in legend.texts]
    box = legend.get_window_extent()
    for ax in [*info.time_axes, info.path_axes]:
        assert ax.get_legend() is None
        assert not box.overlaps(ax.get_window_extent())
    assert fig.get_suptitle() == info.title


def test_plot_writes_the_png_by_run_name(tmp_path: Path):
    write_record(tmp_path / "runs" / "faulted" / "run.mcap")
    out = plot("faulted", runs_dir=tmp_path / "runs")
    assert out == tmp_path / "runs" / "faulted" / "run.png"
    assert out.stat().st_size > 20_000
    with pytest.raises(FileNotFoundError, match="did you mean: faulted"):
        plot("faulte", runs_dir=tmp_path / "runs")


# --- 512 agents: the force panel and the event strip summarise ------------------------------

N_BIG = 512


def write_big_record(path: Path, ticks: int = 60) -> None:
    """512 agents on the rim; a5 killed at 0.2 s, a300's motor dead at 0.3 s; every agent
    goes stale and back at 0.4 s (an overloaded plant's churn)."""
    agents = [f"a{k}" for k in range(N_BIG)]
    scenario = {**SCENARIO, "run": "big", "joins": [],
                "agents": [{"agent_id": a, "r": rim(360.0 * k / N_BIG), "index": k}
                           for k, a in enumerate(agents)]}  # fmt: skip
    events = [
        *[ev(0.0, "join", a, "first join") for a in agents],
        ev(0.0, "start", "", "realtime"),
        fault(0.2, "kill", "a5"),
        ev(0.21, "leave", "a5", "liveliness token withdrawn"),
        fault(0.3, "motor_dead", "a300"),
        *[ev(0.4, "stale", a, "no force") for a in agents if a != "a5"],
        *[ev(0.45, "recovered", a, "forces arrive again") for a in agents if a != "a5"],
    ]
    with RunRecorder(path, scenario) as rec:
        pending = sorted(events, key=lambda e: e["t"])
        for k in range(ticks):
            t = k * DT
            while pending and pending[0]["t"] <= t + 1e-9:
                rec.event(pending.pop(0))
            rec.state({
                "seq": k, "t": t, "pose": [0.0, 0.0, 0.0], "velocity": [0.0, 0.0, 0.0],
                "e": [1.0, 1.0, 1.0], "e_dot": [0.0, 0.0, 0.0], "error_norm": 1.7,
                "agents_alive": N_BIG,
            })  # fmt: skip
            acting = [(i, a) for i, a in enumerate(agents) if not (a == "a5" and t >= 0.21)]
            rec.forces({"t": t, "seq": k, "forces": {
                a: {"f": [0.0 if a == "a300" and t >= 0.3 else 1.0 + i / N_BIG, 0.0],
                    "r": rim(0.0), "state_seq": k, "age": 0.0} for i, a in acting}})  # fmt: skip
        rec.summary({"settling_time": None, "converged": False, "final_error": 1.7})


def test_at_512_agents_the_force_panel_draws_the_median_the_band_and_the_faulted_agents(
    tmp_path: Path,
):
    from matplotlib.collections import PolyCollection

    from plant.run_plot import AGENTS_DRAWN, force_matrix

    write_big_record(tmp_path / "run.mcap")
    record = read_record(tmp_path / "run.mcap")
    t, agents, f = force_matrix(record)
    assert f.shape == (60, N_BIG) and len(agents) > AGENTS_DRAWN
    fig, info = figure(record, "big")
    ax_f = info.time_axes[-1]
    lines = {ln.get_label(): ln for ln in ax_f.get_lines()}
    # one median, the two agents a fault hit; not 512 lines
    assert set(lines) == {"|f_i|, median over the agents", "a5 (hit by a fault)",
                          "a300 (hit by a fault)"}  # fmt: skip
    assert info.force_agents == ["a5", "a300"]
    np.testing.assert_allclose(lines["|f_i|, median over the agents"].get_ydata(),
                               np.nanmedian(f, axis=1))  # fmt: skip
    assert np.isnan(lines["a5 (hit by a fault)"].get_ydata()[22:]).all()
    (band,) = [c for c in ax_f.collections if isinstance(c, PolyCollection)]
    assert band.get_label() == f"|f_i|, 10-90 % of {N_BIG} agents"
    # the event strip labels the faults and their detection; the churn goes unlabelled
    labels = [t.get_text().strip() for t in fig.axes[0].texts]
    assert "kill a5" in labels and "motor_dead a300" in labels
    assert "a300 stale +100 ms (motor_dead)" in labels  # the fault's detection
    churn = 2 * (N_BIG - 1) - 1  # every stale and return but a300's stale
    assert len(info.churn) == churn and len(labels) < 10
    assert any(text.startswith(f"{churn} changes of who acts") for text in labels)


def test_show_of_a_512_agent_record_stays_readable(tmp_path: Path):
    from plant.record_cli import show

    write_big_record(tmp_path / "run.mcap")
    text = show(tmp_path / "run.mcap")
    assert max(len(line) for line in text.splitlines()) < 250
    assert f"agents seen    {N_BIG}: a0..a511 ({N_BIG} agents)" in text
    assert "agents dropped 1: a5 (leave at 0.210 s)" in text
