"""deploy/bench/adaptive.py: the distance to the centralized run, the return time, and the
membership runs as `eciton run` reads them."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from deploy import run_cmd
from deploy.bench.adaptive import (
    distance_to,
    membership_cases,
    membership_table,
    return_time,
    settling_cases,
    settling_verdicts,
)


def test_return_time_is_from_the_change_to_the_first_sample_after_the_last_one_outside():
    t = np.arange(0.0, 5.01, 0.5)  # 0, 0.5, ..., 5
    d = np.array([0.0, 0.0, 0.05, 0.02, 0.005, 0.02, 0.004, 0.003, 0.002, 0.001, 0.0])
    # outside (> 0.01) at t = 1.0, 1.5 and 2.5; within from t = 3.0 on
    assert return_time(t, d, 1.0, 0.01) == pytest.approx(2.0)
    assert return_time(t, np.zeros_like(t), 1.0, 0.01) == 0.0  # never left
    still_out = d.copy()
    still_out[-1] = 0.5
    assert return_time(t, still_out, 1.0, 0.01) is None
    before = np.where(t < 1.0, 1.0, 0.0)  # far only before the change: not counted
    assert return_time(t, before, 1.0, 0.01) == 0.0


def test_distance_interpolates_the_reference_on_its_own_grid():
    t_ref = np.array([0.0, 1.0, 2.0])
    xy_ref = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    t = np.array([0.5, 1.5, 3.0])
    xy = np.array([[0.5, 0.0], [1.0, 0.0], [1.0, 5.0]])
    np.testing.assert_allclose(distance_to(t, xy, t_ref, xy_ref), [0.0, 1.0, 3.0])


def _spec(argv: tuple[str, ...]):
    parser = argparse.ArgumentParser()
    run_cmd.register(parser.add_subparsers())
    args = parser.parse_args(["run", *argv, "--run-name", "x", "--out", "/nonexistent"])
    return run_cmd.spec_from_args(args, cpus=2)


def test_the_membership_runs_kill_every_other_agent_and_double_the_swarm_at_one_second():
    cases = membership_cases(8)
    laws = ["centralized", "decentralized", "adaptive", "centralized"]
    assert [c.law for c in cases] == laws * 2
    assert [c.again for c in cases] == [False, False, False, True] * 2
    killed, doubled = _spec(cases[2].argv), _spec(cases[6].argv)
    rounds = membership_cases(8, repeats=2)
    assert [(c.label[-6:], c.round) for c in rounds[:8]] == [("killed", 0)] * 4 + [
        ("killed", 1)
    ] * 4
    assert killed.controller == "adaptive" and not killed.end_on_settle
    assert len(killed.agents) == 8 and killed.duration == 10.0
    (kill,) = killed.faults
    assert (kill.kind, kill.t, tuple(kill.agents)) == ("kill", 1.0, ("a1", "a3", "a5", "a7"))
    assert len(doubled.joins) == 8 and {j.t for j in doubled.joins} == {1.0}
    angles = sorted(
        np.degrees(np.arctan2(j.agent.r_i[1], j.agent.r_i[0])) % 360 for j in doubled.joins
    )
    np.testing.assert_allclose(angles, [22.5 + 45.0 * i for i in range(8)])


def test_the_settling_runs_are_one_per_law_and_n():
    cases = settling_cases((32, 64), 15.0)
    assert [(c.label, c.law) for c in cases] == [
        (f"N = {n}", law) for n in (32, 64) for law in ("centralized", "decentralized", "adaptive")
    ]
    spec = _spec(cases[5].argv)
    assert (len(spec.agents), spec.controller, spec.duration) == (64, "adaptive", 15.0)


def test_the_settling_verdict_takes_medians_and_counts_a_diverged_run_as_never_settled():
    cases = settling_cases((8,), 10.0, repeats=3)
    assert [c.law for c in cases] == ["centralized", "decentralized", "adaptive"] * 3
    times = {
        "centralized": [{"settling_time": 2.0}, {"settling_time": 2.2}, {"settling_time": 2.1}],
        "decentralized": [{"settling_time": None, "end_reason": "diverged"}] * 2
        + [{"settling_time": 2.5}],
        "adaptive": [
            {"settling_time": 2.4},
            {"settling_time": 9.0},
            {"settling_time": 2.0, "end_reason": "diverged"},
        ],  # fmt: skip
    }
    runs = [times[c.law][i // 3] for i, c in enumerate(cases)]
    summary, verdict = settling_verdicts(cases, runs)
    assert "centralized settled in 3 of 3, median 2.10 s" in summary
    assert "fixed settled in 1 of 3, median inf s" in summary
    assert "adaptive settled in 2 of 3, median 9.00 s" in summary
    assert verdict.endswith("median settling 4.29 (goal within 10 %: missed)")
    runs[5] = {"settling_time": 2.25}  # adaptive 2.4, 2.25, inf: median 2.4, 2.4 / 2.1 = 1.14
    assert settling_verdicts(cases, runs)[1].endswith("1.14 (goal within 10 %: missed)")
    runs[0] = {"settling_time": 2.3}  # centralized 2.3, 2.2, 2.1: median 2.2, 2.4 / 2.2 = 1.09
    assert settling_verdicts(cases, runs)[1].endswith("1.09 (goal within 10 %: met)")


def test_the_membership_table_compares_each_run_with_the_centralized_run_of_its_round():
    cases = membership_cases(4, repeats=2)[:8]  # the kill, two rounds
    t = np.arange(0.0, 10.01, 0.5)
    here = np.zeros((t.size, 2))
    far = here + [0.0, 0.05]  # 5 cm off everywhere
    xy = {  # (round, law, again) -> trajectory
        (0, "centralized", False): here, (1, "centralized", False): far,
        (0, "decentralized", False): far, (1, "decentralized", False): far,
        (0, "adaptive", False): here, (1, "adaptive", False): far,
        (0, "centralized", True): here, (1, "centralized", True): here,
    }  # fmt: skip
    runs = [
        {"_t": t, "_xy": xy[(c.round, c.law, c.again)], "real_time_factor": 1.0,
         "control_delay_p50_ms": 5.0, "end_reason": "duration"}
        for c in cases
    ]  # fmt: skip
    lines = membership_table(cases, runs)
    rows = [line for line in lines if line.startswith("| N = 4")]
    assert len(rows) == 6  # three per round: the first centralized run is the base
    # round 0: the fixed run is 5 cm off its base; round 1's base is 5 cm off, like its runs
    assert rows[0].split(" | ")[1:5] == ["fixed", "0.0500", "0.0500", "never"]
    assert rows[3].split(" | ")[1:5] == ["fixed", "0.0000", "0.0000", "0.00"]
    assert rows[5].split(" | ")[1:5] == ["centralized, again", "0.0500", "0.0500", "never"]
    medians = [line for line in lines if "median over" in line]
    assert medians[0].endswith("fixed: median over 2 runs: max d after 0.0250 m, "
                               "back within 1 cm after inf s")  # fmt: skip
    assert medians[1].endswith("adaptive: median over 2 runs: max d after 0.0000 m, "
                               "back within 1 cm after 0.00 s")  # fmt: skip
