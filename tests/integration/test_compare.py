"""`eciton compare`: the three controllers in lockstep over the bus, on the same formation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deploy.cli import main
from deploy.compare_cmd import formation
from plant.model import ObjectParams, rim_points
from plant.reference import Scenario, simulate

pytestmark = pytest.mark.timeout(240)


def test_compare_runs_both_controllers_and_measures_the_cost_of_communication(tmp_path, capsys):
    rc = main(["compare", "--agents", "3,5", "--duration", "3", "--out", str(tmp_path), "--json"])
    assert rc == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["N"] for r in rows] == [3, 5]
    for row in rows:
        n = row["N"]
        # Per tick: the state and N forces; centralized adds N commands (+ boot-time reports).
        assert row["dec_msgs_per_tick"] == pytest.approx(n + 1, abs=0.5), row
        assert row["cen_msgs_per_tick"] == pytest.approx(2 * n + 1, abs=0.5), row
        assert row["cen_bytes_per_tick"] > row["dec_bytes_per_tick"], row
        # Over the bus in lockstep, each controller matches the reference simulator.
        r = rim_points(formation(n, "random", 0), 0.2)
        assert row["ada_msgs_per_tick"] == pytest.approx(n + 1, abs=0.5), row
        for key, controller in (
            ("dec", "decentralized"),
            ("cen", "centralized"),
            ("ada", "adaptive"),
        ):
            ref = simulate(
                Scenario(r=r, controller=controller, params=ObjectParams(), rate=100.0),
                t_end=3.0,
                method="rk4",
                physics_dt=0.01,
            )
            assert row[f"{key}_settling_time"] == pytest.approx(ref.settling_time, abs=0.011), row
        assert np.isfinite(row["rms_distance"]) and row["rms_distance"] > 0
        assert np.isfinite(row["ada_rms_distance"]) and row["ada_rms_distance"] > 0
        assert row["coordinator_compute_us"] > 0 and row["agent_compute_us"] > 0
        assert row["ada_agent_compute_us"] > 0


def test_compare_refuses_a_single_agent(capsys):
    assert main(["compare", "--agents", "1"]) == 2
    assert "at least 2" in capsys.readouterr().err
