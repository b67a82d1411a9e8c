"""Tests of `eciton sim` through deploy.cli.main: the JSON and readable outputs, and errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent_fw.control_law import Gains, mirrored_T, resultant_map
from deploy.cli import main
from plant.model import ObjectParams, rim_points
from plant.stability import stability

FIG3_POINTS = rim_points([0.0, 90.0, 100.0, 220.0], 0.2)


def run_json(capsys, *argv: str) -> tuple[int, dict]:
    rc = main(["sim", "--json", *argv])
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one JSON object, got {out!r}"
    return rc, json.loads(lines[0])


def test_json_output_of_the_default_fig3_run(capsys):
    rc, out = run_json(capsys)
    assert rc == 0
    for key in ("settling_time", "converged", "final_error", "T", "eigenvalues", "stable"):
        assert key in out
    assert out["controller"] == "decentralized"
    assert out["N"] == 4
    assert out["converged"] is True
    assert out["settling_time"] > 0
    assert out["final_error"] <= 0.01
    T = np.array(out["T"])
    assert T.shape == (3, 3)
    np.testing.assert_allclose(T, resultant_map(FIG3_POINTS), atol=1e-12)
    np.testing.assert_allclose(out["T_closed_form"], mirrored_T(FIG3_POINTS), atol=1e-12)
    eig = np.sort(np.array(out["eigenvalues"], dtype=float))
    np.testing.assert_allclose(eig, np.sort(np.linalg.eigvals(T).real), atol=1e-9)
    expected = stability(T, Gains(), ObjectParams().m, ObjectParams().I)
    assert out["stable"] is expected.stable is True
    assert out["paper_condition"] is True


def test_json_centralized(capsys):
    rc, out = run_json(capsys, "--controller", "centralized")
    assert rc == 0
    assert out["controller"] == "centralized"
    assert out["converged"] is True and out["settling_time"] > 0
    np.testing.assert_allclose(out["T"], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(out["eigenvalues"], [1.0, 1.0, 1.0], atol=1e-12)
    assert out["stable"] is True
    # The centralized settling time does not depend on the formation.
    rc, other = run_json(capsys, "--controller", "centralized", "--angles", "10,130,250,300,45")
    assert rc == 0
    assert other["N"] == 5
    assert other["settling_time"] == pytest.approx(out["settling_time"], abs=1e-6)


def test_json_options_reach_the_simulation(capsys):
    rc, base = run_json(capsys, "--duration", "3")
    assert rc == 0
    assert base["horizon"] == pytest.approx(3.0)
    rc, sampled = run_json(capsys, "--duration", "3", "--rate", "100", "--method", "rk4")
    assert rc == 0 and sampled["rate_hz"] == 100.0
    assert sampled["final_error"] != base["final_error"]
    rc, noisy = run_json(capsys, "--duration", "3", "--noise", "0.01", "--seed", "3")
    assert rc == 0
    assert noisy["final_error"] != base["final_error"]
    assert noisy["T"] != base["T"]  # T is built from the measured points
    rc, limited = run_json(capsys, "--duration", "3", "--fmax", "0.5")
    assert rc == 0
    assert limited["final_error"] > base["final_error"]


def test_readable_output_contains_the_settling_time(capsys):
    rc, out = run_json(capsys)
    assert rc == 0
    assert main(["sim"]) == 0
    text = capsys.readouterr().out
    assert "settling time" in text
    assert f"{out['settling_time']:.4f} s" in text
    assert "eig(T)" in text and "stable" in text
    assert main(["sim", "--controller", "centralized"]) == 0
    assert "settling time" in capsys.readouterr().out


def test_readable_output_when_never_settled(capsys):
    assert main(["sim", "--duration", "0.5"]) == 0
    assert "never (within horizon)" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--angles", "0,x"], "'x' is not a number"),
        (["--angles", ""], "comma-separated list"),
        (["--angles", "0,nan"], "not a finite number"),
        (["--rate", "0"], "expected a positive number"),
        (["--noise", "-1"], "expected a number >= 0"),
        (["--target", "1,2"], "target needs three numbers"),
        (["--controller", "telepathic"], "invalid choice"),
    ],
)
def test_argparse_errors_exit_2_with_a_message(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        main(["sim", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--angles", "0,0"], "unstable"),
        (["--angles", "0"], "unstable"),
        (["--angles", "0", "--controller", "centralized"], "at least two agents"),
        (["--angles", "0,0", "--controller", "centralized"], "rank < 3"),
        (["--kp", "nan"], "K_p must be finite"),
    ],
)
def test_degenerate_input_exits_nonzero_with_a_message(capsys, argv, message):
    assert main(["sim", *argv]) != 0
    assert message in capsys.readouterr().err
    rc = main(["sim", "--json", *argv])
    assert rc != 0
    out = json.loads(capsys.readouterr().out)
    assert message in out["error"]


def test_an_unstable_formation_can_still_be_simulated_for_a_fixed_horizon(capsys):
    rc, out = run_json(capsys, "--angles", "0,0", "--duration", "1")
    assert rc == 0
    assert out["stable"] is False
    assert out["settling_time"] is None and out["converged"] is False


def test_sampled_verdict_says_what_the_sampled_simulation_does(capsys):
    # 16 agents on a circle with stiff gains: stable in continuous time, yet sampled at 100 Hz
    # the reference simulator diverges, as the sampled verdict says; at 1 kHz both settle.
    circle = ",".join(f"{22.5 * i:g}" for i in range(16))
    stiff = ("--angles", circle, "--kp", "100", "--kd", "30", "--duration", "5")
    rc, slow = run_json(capsys, *stiff, "--rate", "100")
    assert rc == 0 and slow["stable"] is True
    assert slow["sampled"]["stable"] is False and slow["sampled"]["spectral_radius"] > 1
    assert slow["sampled"]["delay_margin"] is None
    assert slow["diverged"] is True and not slow["converged"] and slow["horizon"] < 1.0
    rc, fast = run_json(capsys, *stiff, "--rate", "1000", "--method", "rk4")
    assert rc == 0 and fast["sampled"]["stable"] is True and fast["converged"] is True
    assert fast["diverged"] is False and fast["sampled"]["delay_margin"] > 0
    rc, continuous = run_json(capsys, *stiff)
    assert rc == 0 and "sampled" not in continuous and continuous["converged"] is True
    assert main(["sim", *stiff, "--rate", "100"]) == 0
    text = capsys.readouterr().out
    assert "diverged: stopped at t =" in text and "unstable even without control delay" in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sim", "--kp", "-10"], "--kp: the gain K_p must be > 0, got -10.0"),
        (["sim", "--kd", "0"], "--kd: the gain K_d must be > 0, got 0.0"),
        (["compare", "--kp", "-10"], "--kp: the gain K_p must be > 0, got -10.0"),
    ],
)
def test_a_bad_gain_is_named_not_blamed_on_the_formation(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "formation" not in err, err
