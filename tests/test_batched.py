"""Tests of plant.batched: the batched engine against plant.reference.simulate (solve_ivp), one
scenario at a time: settling times to 1e-6 s, trajectories, horizons, saturation, noise, mixed N
and gains, fixed horizons, unsettled runs, the output grid and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from agent_fw.control_law import Gains
from plant.batched import STOP_TOL, simulate_batch
from plant.model import ObjectParams, object_error, rim_points
from plant.reference import SETTLE_THRESHOLD, Scenario, simulate

P = ObjectParams()
GRID = np.linspace(0.0, 10.0, 201)
BUNCHED = (0.0, 10.0, 20.0, 30.0)  # every agent on one side: settles after about a minute


def formation(angles: object, **kw: object) -> Scenario:
    return Scenario(r=rim_points(angles, P.R), **kw)


def assert_matches(batch, refs, *, ts_tol: float = 1e-6, y_tol: float = 1e-6) -> None:
    for b, r in zip(batch, refs, strict=True):
        label = f"N={b.scenario.N} {b.scenario.controller} f_max={b.scenario.f_max}"
        assert (b.settling_time is None) == (r.settling_time is None), label
        if r.settling_time is not None:
            assert abs(b.settling_time - r.settling_time) <= ts_tol, label
        assert b.converged == r.converged, label
        assert b.horizon == pytest.approx(r.horizon), label
        assert b.final_error == pytest.approx(r.final_error, rel=1e-3, abs=1e-9), label
        inside = b.t <= r.horizon
        np.testing.assert_allclose(b.y[inside], r.dense(b.t[inside]), atol=y_tol, err_msg=label)


def test_mixed_batch_matches_one_at_a_time():
    rng = np.random.default_rng(7)
    scenarios = [
        formation((0.0, 90.0, 100.0, 220.0)),  # Fig. 3
        formation(BUNCHED),
        formation((0.0, 180.0)),  # N = 2, mirrored: decentralized = centralized
        formation(rng.uniform(0, 360, 7)),
        formation(rng.uniform(0, 360, 12)),
        formation(rng.uniform(0, 360, 20), controller="centralized"),
        formation((0.0, 90.0, 100.0, 220.0, 300.0), noise=0.02, seed=3),
        formation((0.0, 18.0, 36.0), controller="centralized", noise=0.01, seed=1),
    ]
    batch = simulate_batch(scenarios, t_eval=GRID)
    refs = [simulate(s) for s in scenarios]
    assert_matches(batch, refs)
    assert [b.scenario for b in batch] == scenarios
    assert batch[1].horizon > 60.0  # the bunched one needed the adaptive horizon to grow


def test_settling_time_is_the_last_exit_from_the_band():
    (res,) = simulate_batch([formation((0.0, 90.0, 100.0, 220.0))], t_eval=np.linspace(0, 10, 2001))
    ts = res.settling_time
    assert ts is not None and 0 < ts < 10
    assert np.all(res.error_norm[res.t > ts + 1e-9] <= SETTLE_THRESHOLD)
    assert np.any(res.error_norm[res.t < ts] > SETTLE_THRESHOLD)
    # refined, not read off the grid: ||e(ts)|| is the threshold itself
    (at,) = simulate_batch([res.scenario], t_eval=[ts])
    assert at.error_norm[0] == pytest.approx(SETTLE_THRESHOLD, abs=1e-9)


def test_saturation_and_noise_match_one_at_a_time():
    # Saturation makes the right-hand side non-smooth (|f_i| = f_max is a kink), which costs the
    # step-size control accuracy: at rtol 1e-8 both engines are ~1e-6 s off the exact settling
    # time, so this comparison tightens both to rtol 1e-10, atol 1e-12.
    scenarios = [
        formation(BUNCHED, f_max=0.8),
        formation((0.0, 90.0, 100.0, 220.0), f_max=1.5, noise=0.01, seed=3),
        formation((0.0, 60.0, 130.0, 200.0, 250.0, 300.0), f_max=1.0),  # mixed N: padding
        formation((0.0, 120.0, 240.0), controller="centralized", f_max=1.0),
        formation((0.0, 90.0, 100.0, 220.0)),  # an unsaturated member in the same call
    ]
    tol = {"rtol": 1e-10, "atol": 1e-12}
    batch = simulate_batch(scenarios, t_eval=GRID, **tol)
    refs = [simulate(s, **tol) for s in scenarios]
    assert_matches(batch, refs)
    assert batch[0].settling_time != pytest.approx(
        simulate_batch([formation(BUNCHED)], **tol)[0].settling_time, abs=1e-3
    )  # the limit really acted


def test_per_member_gains_targets_and_initial_state():
    g = Gains(K_p=10.0, K_d=5.0)
    params = ObjectParams(target=(-0.5, 2.0, -1.0))
    y0 = np.array([0.1, -0.2, 0.3, 0.0, 0.1, 0.0])
    scenarios = [
        formation((0.0, 90.0, 100.0, 220.0), gains=Gains(K_p=30.0, K_d=15.0)),
        Scenario(r=rim_points((10.0, 130.0, 250.0), P.R), params=params, gains=g),
        formation((0.0, 45.0, 200.0), controller="centralized", gains=Gains(K_p=4.0, K_d=6.0)),
    ]
    batch = simulate_batch(scenarios, t_eval=GRID, y0=y0)
    refs = [simulate(s, y0=y0) for s in scenarios]
    assert_matches(batch, refs)


def test_fixed_horizon_and_unsettled_runs():
    scenarios = [formation((0.0, 90.0, 100.0, 220.0)), formation(BUNCHED)]
    fixed = simulate_batch(scenarios, t_end=5.0)
    assert_matches(fixed, [simulate(s, t_end=5.0) for s in scenarios])
    assert [b.horizon for b in fixed] == [5.0, 5.0]
    assert fixed[1].settling_time is None  # still outside the band at 5 s

    short = simulate_batch(scenarios, max_horizon=30.0)
    refs = [simulate(s, max_horizon=30.0) for s in scenarios]
    assert_matches(short, refs)
    assert short[1].settling_time is None and not short[1].converged
    assert short[1].horizon == pytest.approx(30.0)
    assert short[0].converged


def test_converged_runs_end_within_the_stop_tolerance():
    for res in simulate_batch([formation((0.0, 90.0, 100.0, 220.0)), formation(BUNCHED)]):
        e = object_error(res.final_state, res.scenario.params.target)
        assert np.sqrt(e @ e + res.final_state[3:] @ res.final_state[3:]) <= STOP_TOL
        assert res.converged and res.n_steps > 0


def test_grid_past_the_horizon_is_nan():
    (res,) = simulate_batch([formation((0.0, 90.0, 100.0, 220.0))], t_eval=[0.0, 1.0, 25.0, 1e4])
    assert res.horizon == 20.0
    assert np.all(np.isfinite(res.y[:2])) and np.all(np.isnan(res.y[2:]))
    np.testing.assert_array_equal(res.y[0], np.zeros(6))


def test_progress_reports_every_member():
    seen: list[int] = []
    scenarios = [formation((0.0, 120.0, 240.0)), formation(BUNCHED), formation((0.0, 180.0))]
    simulate_batch(scenarios, progress=seen.append)
    assert sum(seen) == len(scenarios)


def test_bad_input():
    assert simulate_batch([]) == []
    with pytest.raises(ValueError, match="continuous control only"):
        simulate_batch([formation((0.0, 180.0), rate=100.0)])
    with pytest.raises(ValueError, match="t_eval"):
        simulate_batch([formation((0.0, 180.0))], t_eval=[1.0, 0.5])
    with pytest.raises(ValueError, match="t_end"):
        simulate_batch([formation((0.0, 180.0))], t_end=-1.0)


def test_an_excursion_inside_one_step_is_found_and_refined():
    # One step of h = 2 s whose ends are inside the band (||e|| = 0.005) with a bump to 0.02 in
    # the middle: e_x(s) = 0.005 + 0.06 (s - s^2). The last exit is where s - s^2 = 1/12.
    from plant.batched import _band_exit, _Exits, _refine_exit

    target = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    y_old = np.array([[0.995, 1.0, 1.0, 0, 0, 0], [0.995, 1.0, 1.0, 0, 0, 0]])
    h = np.array([2.0, 2.0])
    Q = np.zeros((2, 6, 4))
    Q[0, 0, :2] = [-0.03, 0.03]  # h * Q @ [s, s^2, s^3, s^4] = -0.06 (s - s^2)
    hit, bracket = _band_exit(y_old, h, Q, target)
    assert hit.tolist() == [True, False]
    np.testing.assert_allclose(bracket[0], [0.875, 1.0])
    exits = _Exits(hit, np.array([3.0, 3.0]), h, bracket, y_old, Q)
    s_root = (1.0 + np.sqrt(1.0 - 4.0 / 12.0)) / 2.0
    assert _refine_exit(exits, target)[0] == pytest.approx(3.0 + 2.0 * s_root, abs=1e-12)
