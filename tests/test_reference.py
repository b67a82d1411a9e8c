"""Tests of plant.reference: the closed loop against the paper's claims and against independent
solutions, the settling time, saturation, measurement noise, sampled control with ZOH."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import brentq

from agent_fw.control_law import (
    DegenerateFormationError,
    Gains,
    decentralized_gains,
    measured_attachment,
    phi,
    saturate,
)
from plant.model import (
    ObjectParams,
    initial_state,
    object_error,
    object_error_rate,
    resultant,
    rim_points,
    rk4_step,
    rotation,
)
from plant.reference import SETTLE_THRESHOLD, Scenario, force_law, settling_time, simulate

FIG3 = (0.0, 90.0, 100.0, 220.0)
R = 0.2


def fig3(**kwargs) -> Scenario:
    return Scenario(r=rim_points(FIG3, R), **kwargs)


def world_pose_and_velocity(Y: np.ndarray) -> np.ndarray:
    """(x, y, theta, x', y', theta') from states with body-frame velocities."""
    out = Y.copy()
    for k, y in enumerate(Y):
        out[k, 3:5] = rotation(y[2]) @ y[3:5]
    return out


def pd_response(t: np.ndarray, params: ObjectParams, gains: Gains) -> np.ndarray:
    """m q'' = K_p (q_d - q) - K_d q' per coordinate, from rest at 0, solved with expm."""
    out = np.empty((t.size, 6))
    for axis, mass in enumerate((params.m, params.m, params.I)):
        A = np.array([[0.0, 1.0], [-gains.K_p / mass, -gains.K_d / mass]])
        q_d = params.target[axis]
        d0 = np.array([0.0 - q_d, 0.0])
        sol = expm(A[None, :, :] * t[:, None, None]) @ d0  # batched over t
        out[:, axis] = q_d + sol[:, 0]
        out[:, axis + 3] = sol[:, 1]
    return out


# --- the centralized law: independent of N and formation, equal to phi alone ------------------

CENTRAL_FORMATIONS = {
    "two mirrored": rim_points([30.0, 210.0], R),
    "fig3": rim_points(FIG3, R),
    "seven random on the rim": rim_points(np.random.default_rng(3).uniform(0, 360, 7), R),
    "five anywhere": np.random.default_rng(4).uniform(-0.5, 0.5, (5, 2)),
    "three on one side": rim_points([0.0, 10.0, 20.0], R),
}


def test_centralized_response_is_independent_of_N_and_formation_and_is_the_pd_response():
    t = np.linspace(0.0, 6.0, 121)
    expected = pd_response(t, ObjectParams(), Gains())
    runs = {}
    for name, pts in CENTRAL_FORMATIONS.items():
        res = simulate(Scenario(r=pts, controller="centralized"), t_end=6.0)
        runs[name] = world_pose_and_velocity(res.dense(t))
        np.testing.assert_allclose(runs[name], expected, atol=1e-6, err_msg=name)
    first = runs["two mirrored"]
    for name, traj in runs.items():
        np.testing.assert_allclose(traj, first, atol=1e-6, err_msg=name)


def test_centralized_pd_response_with_other_mass_inertia_gains_and_target():
    params = ObjectParams(m=2.5, I=0.4, target=(-0.5, 2.0, -1.0))
    gains = Gains(K_p=6.0, K_d=3.0)
    t = np.linspace(0.0, 5.0, 101)
    res = simulate(
        Scenario(
            r=rim_points([10, 100, 250], R), controller="centralized", params=params, gains=gains
        ),
        t_end=5.0,
    )
    np.testing.assert_allclose(
        world_pose_and_velocity(res.dense(t)), pd_response(t, params, gains), atol=1e-6
    )


def test_centralized_settling_time_is_that_of_the_analytic_pd_response():
    params, gains = ObjectParams(), Gains()
    horizon = 15.0

    def norm_minus_band(tau: float) -> float:
        q = pd_response(np.array([tau]), params, gains)[0]
        return float(np.linalg.norm(np.array(params.target) - q[:3])) - SETTLE_THRESHOLD

    grid = np.linspace(0.0, horizon, 3001)
    q = pd_response(grid, params, gains)
    values = np.linalg.norm(np.array(params.target) - q[:, :3], axis=-1) - SETTLE_THRESHOLD
    last = int(np.flatnonzero(values > 0)[-1])
    expected = brentq(norm_minus_band, grid[last], grid[last + 1], xtol=1e-13)
    res = simulate(fig3(controller="centralized"), t_end=horizon)
    assert res.settling_time == pytest.approx(expected, abs=1e-6)


# --- two mirrored agents: the decentralized law is the centralized one ------------------------


@pytest.mark.parametrize("rate", [None, 50.0])
def test_two_mirrored_agents_decentralized_trajectory_equals_centralized(rate):
    r = np.array([0.15, 0.07])
    pts = np.stack([r, -r])
    dec = simulate(Scenario(r=pts, rate=rate), t_end=4.0)
    cen = simulate(Scenario(r=pts, controller="centralized", rate=rate), t_end=4.0)
    t = np.linspace(0.0, 4.0, 201)
    np.testing.assert_allclose(dec.dense(t), cen.dense(t), atol=1e-9)
    np.testing.assert_allclose(dec.forces[0], cen.forces[0], atol=1e-12)
    # And they differ from a non-mirrored two-agent decentralized run (the test can fail).
    other = simulate(Scenario(r=rim_points([0.0, 90.0], R), rate=rate), t_end=4.0)
    assert np.abs(other.dense(t) - cen.dense(t)).max() > 1e-3


# --- the Fig. 3 case --------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [None, 100.0])
def test_fig3_decentralized_converges_and_settling_time_is_exact(rate):
    res = simulate(fig3(rate=rate))
    assert res.converged
    ts = res.settling_time
    assert ts is not None and 0.0 < ts < res.horizon
    assert res.final_error < SETTLE_THRESHOLD
    target = ObjectParams().target
    after = np.linspace(ts, res.horizon, 20001)
    norms = np.linalg.norm(object_error(res.dense(after), target), axis=-1)
    assert norms.max() <= SETTLE_THRESHOLD + 1e-9
    before = np.linalg.norm(object_error(res.dense(np.array([ts - 1e-6])), target))
    assert before > SETTLE_THRESHOLD
    # The object really went somewhere: it started 1.7 away from the target.
    assert res.error_norm[0] == pytest.approx(np.sqrt(3.0))


def test_fixed_short_horizon_ending_outside_the_band_has_no_settling_time():
    res = simulate(fig3(), t_end=1.0)
    assert res.settling_time is None
    assert not res.converged
    assert res.final_error > SETTLE_THRESHOLD
    assert res.horizon == pytest.approx(1.0)


# --- settling_time on synthetic dense functions with known crossings --------------------------

ORIGIN = (0.0, 0.0, 0.0)


def dense_of(g):
    """A dense output whose ||e|| against ORIGIN is |g(t)| (the object slides along x)."""

    def dense(t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.zeros((t.size, 6))
        out[:, 0] = g(t)
        return out

    return dense


def parabola_bump(t, c, w, peak=1.2):
    """0.01 (peak - ((t - c)/w)^2): above the band for |t - c| < w sqrt(peak - 1)."""
    return SETTLE_THRESHOLD * (peak - ((t - c) / w) ** 2)


def run_settling(g, t):
    return settling_time(t, np.abs(g(t)), dense_of(g), ORIGIN)


def test_settling_time_of_a_decay_on_a_coarse_grid():
    g = lambda t: 0.02 * np.exp(-t)  # noqa: E731  crosses 0.01 at ln 2
    assert run_settling(g, np.arange(0.0, 11.0)) == pytest.approx(np.log(2.0), abs=1e-9)


def test_settling_time_finds_an_excursion_hidden_between_later_grid_points():
    # Baseline inside the band at every grid point; a bump above it inside (5, 6) only.
    c, w = 5.5, 0.4
    g = lambda t: np.maximum(0.008 + 0.012 * np.exp(-t), parabola_bump(t, c, w))  # noqa: E731
    t = np.arange(0.0, 11.0)
    assert np.all(np.abs(g(t[t >= 2.0])) <= SETTLE_THRESHOLD)  # the grid never sees the bump
    assert run_settling(g, t) == pytest.approx(c + w * np.sqrt(0.2), abs=1e-9)


@pytest.mark.parametrize("c", [0.45, 0.6, 0.8])
def test_settling_time_finds_an_excursion_inside_the_crossing_interval(c):
    # One grid interval [0, 1] holds a first crossing (ln 2 / 5), a re-exit and the last crossing.
    w = 0.2
    g = lambda t: np.maximum(0.02 * np.exp(-5.0 * t), parabola_bump(t, c, w))  # noqa: E731
    t = np.array([0.0, 1.0, 2.0, 3.0])
    assert run_settling(g, t) == pytest.approx(c + w * np.sqrt(0.2), abs=1e-9)


def test_settling_time_none_when_ending_outside_and_start_when_always_inside():
    t = np.linspace(0.0, 5.0, 6)
    assert run_settling(lambda t: 0.02 + 0.0 * t, t) is None
    assert run_settling(lambda t: 0.001 * np.exp(-t), t) == 0.0
    # The threshold is a parameter.
    g = lambda t: np.exp(-t)  # noqa: E731
    assert settling_time(t, g(t), dense_of(g), ORIGIN, threshold=0.5) == pytest.approx(np.log(2))
    # A run that overflowed to NaN never settled (NaN compares False with the band).
    nan_end = lambda t: np.where(t < 4.5, 0.001, np.nan)  # noqa: E731
    assert run_settling(nan_end, t) is None


# --- saturation in the closed loop ------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "method", "t_end"),
    [({}, None, 4.0), ({"rate": 100.0}, "rk4", 1.0), ({"controller": "centralized"}, None, 4.0)],
)
def test_recorded_forces_never_exceed_f_max(kwargs, method, t_end):
    f_max = 1.0
    res = simulate(fig3(f_max=f_max, **kwargs), t_end=t_end, method=method)
    norms = np.linalg.norm(res.forces, axis=-1)
    assert norms.max() <= f_max + 1e-12
    assert norms.max() >= f_max * (1 - 1e-9), "the limit should be active in this run"
    # Saturation changes the motion (the limit is real, not just in the record).
    free = simulate(fig3(**kwargs), t_end=t_end, method=method)
    assert np.abs(free.y[-1] - res.y[-1]).max() > 1e-3


# --- measurement noise: r_hat for the gains, true r for the physics ---------------------------


def test_noise_is_seeded_and_per_agent():
    sc = fig3(noise=0.003, seed=11)
    r_hat = sc.r_hat()
    for i, r_i in enumerate(sc.r):
        np.testing.assert_array_equal(r_hat[i], measured_attachment(r_i, 0.003, 11, i))
    offsets = r_hat - sc.r
    assert len({tuple(o) for o in offsets}) == sc.N
    np.testing.assert_array_equal(fig3(noise=0.003, seed=11).r_hat(), r_hat)
    assert not np.allclose(fig3(noise=0.003, seed=12).r_hat(), r_hat)
    np.testing.assert_array_equal(fig3().r_hat(), sc.r)


def test_noisy_run_converges_is_reproducible_and_differs_from_noiseless():
    noisy = simulate(fig3(noise=0.002, seed=5))
    again = simulate(fig3(noise=0.002, seed=5))
    clean = simulate(fig3())
    other_seed = simulate(fig3(noise=0.002, seed=6))
    assert noisy.converged and noisy.settling_time is not None
    np.testing.assert_array_equal(noisy.y, again.y)
    t = np.linspace(0.0, 5.0, 51)
    assert np.abs(noisy.dense(t) - clean.dense(t)).max() > 1e-5
    assert np.abs(noisy.dense(t) - other_seed.dense(t)).max() > 1e-5


def test_gains_use_r_hat_and_physics_uses_the_true_r():
    # Replay a sampled rk4 run by hand: forces from K(r_hat), applied at the true r.
    sc = fig3(noise=0.02, seed=2, rate=100.0, f_max=3.0)
    res = simulate(sc, t_end=0.05, method="rk4", physics_dt=1e-3)
    K_hat = decentralized_gains(sc.r_hat())
    K_true = decentralized_gains(sc.r)
    target = sc.params.target
    y_true = y_wrong = initial_state()
    for k in range(5):
        f = saturate(
            K_hat @ phi(object_error(y_true, target), object_error_rate(y_true), sc.gains), 3.0
        )
        f_wrong = saturate(
            K_hat @ phi(object_error(y_wrong, target), object_error_rate(y_wrong), sc.gains), 3.0
        )
        i = int(np.flatnonzero(np.isclose(res.t, k * 0.01, atol=1e-12))[0])
        np.testing.assert_allclose(res.forces[i], f, atol=1e-13)
        if k == 0:
            f_naive = K_true @ phi(
                object_error(y_true, target), object_error_rate(y_true), sc.gains
            )
            assert np.abs(saturate(f_naive, 3.0) - f).max() > 1e-6
        for _ in range(10):
            y_true = rk4_step(y_true, resultant(f, sc.r), 1e-3, sc.params)
            y_wrong = rk4_step(y_wrong, resultant(f_wrong, sc.r_hat()), 1e-3, sc.params)
    np.testing.assert_allclose(res.y[-1], y_true, atol=1e-13)
    assert np.abs(res.y[-1] - y_wrong).max() > 1e-9


# --- sampled control with zero-order hold -----------------------------------------------------


def test_sampled_rk4_and_rk45_per_segment_agree():
    sc = fig3(rate=100.0)
    a = simulate(sc, t_end=3.0, method="rk4", physics_dt=1e-3)
    b = simulate(sc, t_end=3.0, method="RK45")
    t = np.linspace(0.0, 3.0, 301)
    np.testing.assert_allclose(a.dense(t), b.dense(t), atol=1e-7)
    np.testing.assert_allclose(a.y[-1], b.y[-1], atol=1e-7)
    # ZOH is not continuous control: a 5 Hz controller moves the object differently.
    slow = simulate(fig3(rate=5.0), t_end=3.0)
    assert np.abs(slow.dense(t) - b.dense(t)).max() > 1e-3


@pytest.mark.parametrize("method", ["rk4", "RK45"])
def test_forces_are_constant_between_samples_and_sampled_at_the_sample_instant(method):
    rate = 50.0
    period = 1.0 / rate
    sc = fig3(rate=rate)
    res = simulate(sc, t_end=1.0, method=method, physics_dt=1e-3)
    forces_of = force_law(sc)
    sample = np.floor(res.t / period + 1e-9).astype(int)
    n_samples = int(round(1.0 * rate))
    assert set(sample[:-1]) == set(range(n_samples))
    for k in range(n_samples):
        held = res.forces[sample == k]
        assert len(held) >= 2 if method == "rk4" else len(held) >= 1
        np.testing.assert_array_equal(held, np.broadcast_to(held[0], held.shape))
        y_k = res.dense(np.array([k * period]))[0]
        np.testing.assert_allclose(held[0], forces_of(y_k), atol=1e-10)
    firsts = np.stack([res.forces[sample == k][0] for k in range(n_samples)])
    assert np.all(np.abs(np.diff(firsts, axis=0)).max(axis=(1, 2)) > 0), "a new value each sample"


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"r": [[0.2, float("nan")]]}, "non-finite"),
        ({"r": np.ones((3, 3))}, r"shape \(N, 2\)"),
        ({"controller": "telepathic"}, "controller must be one of"),
        ({"f_max": 0.0}, "f_max must be a positive"),
        ({"f_max": float("inf")}, "f_max must be a positive"),
        ({"noise": -0.1}, "noise must be >= 0"),
        ({"rate": 0.0}, "rate must be a positive"),
    ],
)
def test_scenario_refuses_bad_input(kwargs, message):
    kwargs = {"r": rim_points(FIG3, R), **kwargs}
    with pytest.raises(ValueError, match=message):
        Scenario(**kwargs)


def test_simulate_refuses_degenerate_formations_and_bad_options():
    with pytest.raises(DegenerateFormationError, match="at least two agents"):
        simulate(Scenario(r=[[0.2, 0.0]], controller="centralized"), t_end=1.0)
    with pytest.raises(DegenerateFormationError, match="centre of mass"):
        simulate(Scenario(r=[[0.2, 0.0], [0.0, 0.0]]), t_end=1.0)
    with pytest.raises(DegenerateFormationError, match="rank < 3"):
        simulate(Scenario(r=[[0.2, 0.0], [0.2, 0.0]], controller="centralized"), t_end=1.0)
    with pytest.raises(ValueError, match="needs sampled control"):
        simulate(fig3(), t_end=1.0, method="rk4")
    with pytest.raises(ValueError, match="method must be one of"):
        simulate(fig3(), t_end=1.0, method="euler")
    with pytest.raises(ValueError, match="t_end must be a positive"):
        simulate(fig3(), t_end=-1.0)
