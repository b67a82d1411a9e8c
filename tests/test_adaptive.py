"""agent_fw.adaptive: the measured wrench, the estimator's convergence and its bounds, and the
adaptive law in the reference simulator under a control delay at N = 64."""

from __future__ import annotations

import numpy as np

from agent_fw.adaptive import (
    REFERENCE_GAP,
    AdaptiveBank,
    AdaptiveParams,
    gain_matrix,
    initial_estimate,
    measured_wrench,
    reference_step,
    reference_step_floats,
    rls_update,
    tracking_term,
)
from agent_fw.control_law import Gains, local_gain
from plant.model import (
    ObjectParams,
    object_error,
    object_error_rate,
    resultant,
    rim_points,
    rk4_step,
)
from plant.reference import Scenario, simulate

PARAMS = AdaptiveParams()
LAM = PARAMS.forgetting(0.01)
# A T of a lopsided formation (eq. 17 shape, not symmetric), invertible.
T_KNOWN = np.array([[3.0, 0.0, -4.0], [0.0, 3.0, 6.0], [-0.3, 0.4, 3.0]])


def test_measured_wrench_recovers_a_held_resultant_from_two_states():
    p = ObjectParams(m=2.0, I=0.5)
    y0 = np.array([0.1, -0.2, 0.3, 0.4, -0.1, 0.8])
    F = np.array([1.5, -2.0, 0.7])
    h, n_sub = 0.01, 10
    y1 = y0
    for _ in range(n_sub):
        y1 = rk4_step(y1, F, h / n_sub, p)
    target = (1.0, 1.0, 1.0)
    W = measured_wrench(
        object_error(y0, target),
        object_error_rate(y0),
        object_error(y1, target),
        object_error_rate(y1),
        h,
        p.m,
        p.I,
    )
    np.testing.assert_allclose(W, F, rtol=1e-4)


def _excite(est, T, rng, n, noise=0.0, use=True):
    for _ in range(n):
        v = rng.standard_normal(3)
        W = T @ v + noise * rng.standard_normal(3)
        est = rls_update(est, v, W, use, LAM, PARAMS)
    return est


def test_estimator_converges_to_a_known_T_and_then_inverts_it():
    rng = np.random.default_rng(1)
    est = _excite(initial_estimate(PARAMS), T_KNOWN, rng, 200)
    # what is left is the prior g0 I, weighted 1 / p0 and forgotten by lambda^200
    np.testing.assert_allclose(est.theta, T_KNOWN, atol=1e-5)
    G = gain_matrix(est, PARAMS)
    np.testing.assert_allclose(T_KNOWN @ np.linalg.solve(G, np.ones(3)), np.ones(3), atol=1e-4)


def test_scalar_gain_before_trust_is_the_gain_norm():
    """One sample leaves two directions unknown: G_hat is g_s I with g_s = |W| / |v|."""
    est = initial_estimate(PARAMS)
    v = np.array([0.2, 0.1, -0.1])
    est = rls_update(est, v, T_KNOWN @ v, True, LAM, PARAMS)
    G = gain_matrix(est, PARAMS)
    # the prior's weight s0 is forgotten once, as the data will be
    expected = np.sqrt(
        (LAM * PARAMS.g0**2 * PARAMS.s0 + np.sum((T_KNOWN @ v) ** 2)) / (LAM * PARAMS.s0 + v @ v)
    )
    np.testing.assert_allclose(G, expected * np.eye(3), rtol=1e-12)


def test_no_update_without_excitation_or_when_told_not_to():
    rng = np.random.default_rng(2)
    est0 = _excite(initial_estimate(PARAMS), T_KNOWN, rng, 30)
    frozen = _excite(est0, 100.0 * T_KNOWN, rng, 50, use=False)
    np.testing.assert_array_equal(frozen.theta, est0.theta)
    np.testing.assert_array_equal(frozen.P, est0.P)
    # zero signal: the estimator object never updates below phi_min
    est = AdaptiveBank(PARAMS, 0.01, 1.0, 1.0, K_p=10.0, K_d=5.0)
    for k in range(200):
        est.observe(k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        est.command(k, np.zeros(3))
    assert np.all(est.updates == 0)
    np.testing.assert_array_equal(est.estimate.theta[0], PARAMS.g0 * np.eye(3))


def test_estimate_stays_bounded_under_noise_and_wrong_data():
    rng = np.random.default_rng(3)
    est = initial_estimate(PARAMS)
    for _ in range(2000):
        v = 1e-3 * rng.standard_normal(3)  # weak excitation: the covariance would wind up
        W = rng.standard_normal(3) * 10.0  # pure noise, unrelated to v
        est = rls_update(est, v, W, True, LAM, PARAMS)
        s = np.linalg.svd(est.theta, compute_uv=False)
        assert np.all(np.isfinite(est.theta)) and np.all(np.isfinite(est.P))
        assert s.min() >= PARAMS.g_min * (1 - 1e-9) and s.max() <= PARAMS.g_max * (1 + 1e-9)
        assert np.trace(est.P) <= PARAMS.p_max * (1 + 1e-9)
    G = gain_matrix(est, PARAMS)
    assert np.linalg.svd(G, compute_uv=False).min() >= PARAMS.g_min * (1 - 1e-9)


def test_saturated_command_is_not_learned_from():
    est = AdaptiveBank(AdaptiveParams(max_lag=0), 0.01, 1.0, 1.0, K_p=10.0, K_d=5.0)
    est.observe(0, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    est.command(0, np.array([10.0, 10.0, 10.0]))
    est.mark_saturated(0)
    est.observe(1, (1.0, 1.0, 1.0), (-0.5, -0.5, -0.5))
    assert est.updates[0] == 0
    est.command(1, np.array([10.0, 10.0, 10.0]))
    est.observe(2, (1.0, 1.0, 1.0), (-1.0, -1.0, -1.0))
    assert est.updates[0] == 1


def _rms_pose(a: np.ndarray, b: np.ndarray) -> float:
    assert a.shape == b.shape, "a run stopped early (diverged)"
    d = a[:, :3] - b[:, :3]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def test_64_agents_one_period_late_fixed_diverges_adaptive_tracks_the_centralized_response():
    """Reference simulator: 100 Hz, Table 1 gains, forces acting one control period after the
    state they were computed from. No lag is configured: the agents find it (lag candidates)."""
    r = rim_points(360.0 / 64 * np.arange(64), 0.2)
    kw = dict(r=r, gains=Gains(10.0, 5.0), rate=100.0, delay=1)
    fixed = simulate(Scenario(controller="decentralized", **kw), t_end=10.0, method="rk4")
    adaptive = simulate(Scenario(controller="adaptive", **kw), t_end=10.0, method="rk4")
    central = simulate(Scenario(controller="centralized", **kw), t_end=10.0, method="rk4")
    assert fixed.diverged or fixed.final_error > 1.0
    assert adaptive.converged or adaptive.final_error < 1e-3
    assert adaptive.settling_time is not None and adaptive.settling_time < 3.0
    # paired with the wrong v (lag 0) this was 0.25
    assert _rms_pose(adaptive.y, central.y) < 0.02


def test_two_periods_late_at_24_agents_the_lag_is_found():
    """Lag 0 pairing diverged here; the candidate that predicts W best (lag 2) is used."""
    r = rim_points(360.0 / 24 * np.arange(24), 0.2)
    kw = dict(r=r, gains=Gains(10.0, 5.0), rate=100.0, delay=2)
    adaptive = simulate(Scenario(controller="adaptive", **kw), t_end=10.0, method="rk4")
    central = simulate(Scenario(controller="centralized", **kw), t_end=10.0, method="rk4")
    assert _rms_pose(adaptive.y, central.y) < 0.03


def test_five_periods_late_at_16_agents_the_default_lags_hold_where_three_lags_fail():
    """A real-time control delay of 50 ms (an overloaded machine). With lag candidates 0..2
    every v is paired with the wrong W: the run diverges, or, with the fit guard (fit_keep)
    falling back to the scalar gain, wanders far from the centralized response before it
    settles. The default 0..5 finds the delay."""
    r = rim_points(360.0 / 16 * np.arange(16), 0.2)
    kw = dict(r=r, gains=Gains(10.0, 5.0), rate=100.0, delay=5)

    def run(**params: float):
        sc = Scenario(controller="adaptive", adaptive=AdaptiveParams(**params), **kw)
        return simulate(sc, t_end=10.0, method="rk4")

    central = simulate(Scenario(controller="centralized", **kw), t_end=10.0, method="rk4")
    adaptive = run()
    assert adaptive.settling_time is not None and adaptive.settling_time < 2.5
    assert _rms_pose(adaptive.y, central.y) < 0.02
    assert _rms_pose(run(max_lag=2).y, central.y) > 1.0
    assert run(max_lag=2, fit_keep=1e9).diverged


def test_saturation_lock_up_fig3_six_newton():
    """Fig. 3 formation, f_max 6 N, noise 0.01, seed 3: every agent saturates, and a Theta
    learned while others were saturated (invisible to it) once kept the object running away
    with every estimate frozen (||e|| = 20 at 10 s)."""
    r = rim_points(np.array([0.0, 90.0, 100.0, 220.0]), 0.2)
    sc = Scenario(r=r, controller="adaptive", f_max=6.0, noise=0.01, seed=3, rate=100.0)
    res = simulate(sc, t_end=10.0, method="rk4")
    assert res.settling_time is not None and res.final_error < 1e-3


def test_after_its_own_saturation_an_agent_uses_the_scalar_gain_for_sat_hold():
    """A trusted Theta is set aside for sat_hold (0.05 s = 5 ticks here) after a clipped force:
    v = phi / g_s, then Theta^-1 phi again."""
    params = AdaptiveParams(max_lag=0, sat_hold=0.05)
    bank = AdaptiveBank(params, 0.01, 1.0, 1.0, K_p=10.0, K_d=5.0)
    rng = np.random.default_rng(4)
    bank.estimate = _excite(bank.estimate, T_KNOWN[None], rng, 200)
    bank.updates[:] = 200
    phi_value = np.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(T_KNOWN @ bank.command(0, phi_value), phi_value, atol=1e-4)
    bank.mark_saturated(0)
    g_s = float(bank.estimate.g_scalar[0])
    for seq in range(1, 6):
        np.testing.assert_allclose(bank.command(seq, phi_value), phi_value / g_s, rtol=1e-12)
    np.testing.assert_allclose(T_KNOWN @ bank.command(6, phi_value), phi_value, atol=1e-4)


def test_probing_learns_a_lopsided_arc_within_ticks():
    """On the 18-degree arc at N = 6 (T far from symmetric, sigma = 13.6, 3.0, 0.17) phi points
    one way for tenths of a second: without probing Theta waits for the motion to turn v;
    with it three samples span R^3 and the response is within 0.02 of the centralized one."""
    kw = dict(r=rim_points(18.0 * np.arange(6), 0.2), rate=100.0)
    central = simulate(Scenario(controller="centralized", **kw), t_end=10.0, method="rk4")

    def adaptive(**params: float) -> np.ndarray:
        sc = Scenario(controller="adaptive", adaptive=AdaptiveParams(**params), **kw)
        return simulate(sc, t_end=10.0, method="rk4").y

    # without tracking (A4), which would also make up for the slow start, and with the lag
    # candidates 0..2 (lockstep needs 0 only; more candidates wait longer for their samples)
    assert _rms_pose(adaptive(track=0.0, max_lag=2), central.y) < 0.02
    assert _rms_pose(adaptive(track=0.0, max_lag=2, probe=0.0), central.y) > 0.1


def test_tracking_makes_up_for_the_start_on_a_lopsided_arc():
    """The same arc: the ticks before Theta is learned leave the object behind the centralized
    response; tracking the reference (A4) catches up, without it the lag stays."""
    kw = dict(r=rim_points(18.0 * np.arange(6), 0.2), rate=100.0)
    central = simulate(Scenario(controller="centralized", **kw), t_end=10.0, method="rk4")
    tracked = simulate(Scenario(controller="adaptive", **kw), t_end=10.0, method="rk4")
    untracked = Scenario(controller="adaptive", adaptive=AdaptiveParams(track=0.0), **kw)
    assert _rms_pose(tracked.y, central.y) < 0.015
    assert _rms_pose(simulate(untracked, t_end=10.0, method="rk4").y, central.y) > 0.025


def test_the_reference_is_the_plants_centralized_sampled_loop():
    """reference_step, in the error coordinates, against the plant's model in world
    coordinates (plant.model.rk4_step at 1 ms) under F = phi held over each 10 ms period."""
    p, gains, target = ObjectParams(m=2.0, I=0.5), Gains(10.0, 5.0), (1.0, 1.0, 1.0)
    y = np.array([0.1, -0.2, 0.3, 0.4, -0.1, 0.8])
    e_ref, e_dot_ref = object_error(y, target), object_error_rate(y)
    floats = (e_ref.tolist(), e_dot_ref.tolist())
    for _ in range(150):
        e, e_dot = object_error(y, target), object_error_rate(y)
        F = gains.K_p * e + gains.K_d * e_dot
        for _ in range(10):
            y = rk4_step(y, F, 1e-3, p)
        e_ref, e_dot_ref = reference_step(e_ref, e_dot_ref, 0.01, p.m, p.I, gains.K_p, gains.K_d)
        floats = reference_step_floats(*floats, 0.01, p.m, p.I, gains.K_p, gains.K_d)
    np.testing.assert_allclose(e_ref, object_error(y, target), atol=1e-6)
    np.testing.assert_allclose(e_dot_ref, object_error_rate(y), atol=1e-6)
    np.testing.assert_allclose(floats[0], e_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(floats[1], e_dot_ref, rtol=1e-12, atol=1e-14)


def test_the_tracking_term_is_clipped_to_track_max_of_phi():
    params = AdaptiveParams(track=2.0, track_max=0.5)
    phi_value = np.array([2.0, 0.0, 0.0])
    small = tracking_term(phi_value, np.array([0.01, 0.0, 0.0]), np.zeros(3), 10.0, 5.0, params)
    np.testing.assert_allclose(small, [0.2, 0.0, 0.0])  # 2 * 10 * 0.01, under 0.5 * 2
    big = tracking_term(phi_value, np.array([0.0, 1.0, 0.0]), np.zeros(3), 10.0, 5.0, params)
    np.testing.assert_allclose(big, [0.0, 1.0, 0.0])  # 20 clipped to 0.5 * |phi| = 1


def test_the_reference_starts_again_at_the_state_after_saturation_and_after_a_gap():
    params = AdaptiveParams(max_lag=0, sat_hold=0.05)
    bank = AdaptiveBank(params, 0.01, 1.0, 1.0, K_p=10.0, K_d=5.0)
    states = [(np.array([1.0, 0.5, 0.3]) * (1 - 0.01 * k), np.full(3, -0.01 * k)) for k in range(6)]
    bank.observe(0, *states[0])
    bank.command(0, np.ones(3))
    bank.observe(1, *states[1])
    assert bank.reference is not None
    assert not np.allclose(bank.reference[0], states[1][0])  # the reference's own motion
    bank.mark_saturated(1)
    bank.observe(2, *states[2])
    bank.command(2, np.ones(3))  # held: re-anchored
    np.testing.assert_array_equal(bank.reference[0], states[2][0])
    np.testing.assert_array_equal(bank.reference[1], states[2][1])
    bank.reset_link()
    assert bank.reference is None
    bank.observe(5, *states[5])  # after the gap: anchored at the first state again
    np.testing.assert_array_equal(bank.reference[0], states[5][0])


def test_a_missed_state_moves_the_reference_on_by_its_periods_a_long_gap_anchors_it():
    bank = AdaptiveBank(AdaptiveParams(), 0.01, 1.0, 1.0, K_p=10.0, K_d=5.0)
    e0, e_dot0 = np.array([1.0, 0.5, 0.3]), np.array([-0.1, 0.0, 0.2])
    bank.observe(0, e0, e_dot0)
    bank.observe(2, e0 * 0.9, e_dot0)  # state 1 missed: two periods on
    e_ref, e_dot_ref = e0, e_dot0
    for _ in range(2):
        e_ref, e_dot_ref = reference_step(e_ref, e_dot_ref, 0.01, 1.0, 1.0, 10.0, 5.0)
    np.testing.assert_allclose(bank.reference[0], e_ref, rtol=1e-12)
    np.testing.assert_allclose(bank.reference[1], e_dot_ref, rtol=1e-12)
    later = e0 * 0.5
    bank.observe(2 + REFERENCE_GAP + 1, later, e_dot0)  # too long without a state: anchored
    np.testing.assert_array_equal(bank.reference[0], later)


def test_theta_is_set_aside_while_it_does_not_fit_the_wrenches():
    """Real time: agents see different states and commands, W is not T v for one agent's v,
    and a Theta fitted to that is no estimate of T. Beyond fit_keep of the wrench's energy
    left unexplained the agent commands with the scalar gain."""
    bank = AdaptiveBank(AdaptiveParams(max_lag=0), 0.01, 1.0, 1.0, K_p=10.0, K_d=5.0)
    rng = np.random.default_rng(5)
    phi_value = np.array([0.3, -0.2, 0.5])
    bank.estimate = _excite(bank.estimate, T_KNOWN[None], rng, 200)
    bank.updates[:] = 200
    np.testing.assert_allclose(T_KNOWN @ bank.command(0, phi_value), phi_value, atol=1e-4)
    # the same T, the wrenches off by a random 5 N per axis: a poor fit
    bank.estimate = _excite(bank.estimate, T_KNOWN[None], rng, 200, noise=5.0)
    est = bank.estimate
    assert float(est.s_rr[0]) > PARAMS.fit_keep * float(est.s_ww[0])
    g_s = float(est.g_scalar[0])
    np.testing.assert_allclose(bank.command(1, phi_value), phi_value / g_s, rtol=1e-12)


def test_two_agents_18_degrees_apart_follow_the_centralized_response_only_with_a_lower_g_min():
    """sigma_min(T) = 0.005 there, below 2 g_min: the default keeps the scalar gain, better than
    the fixed law but not centralized; g_min = 0.001 (unsafe in real time, see below) follows
    the centralized response in the sampled simulation."""
    kw = dict(r=rim_points(np.array([0.0, 18.0]), 0.2), rate=100.0)
    central = simulate(Scenario(controller="centralized", **kw), t_end=10.0, method="rk4")
    fixed = simulate(Scenario(controller="decentralized", **kw), t_end=10.0, method="rk4")
    adaptive = simulate(Scenario(controller="adaptive", **kw), t_end=10.0, method="rk4")
    fine = Scenario(controller="adaptive", adaptive=AdaptiveParams(g_min=0.001), **kw)
    assert _rms_pose(fixed.y, central.y) > 1.0
    assert _rms_pose(adaptive.y, central.y) < 0.5 * _rms_pose(fixed.y, central.y)
    assert _rms_pose(simulate(fine, t_end=10.0, method="rk4").y, central.y) < 0.02


def _jittered_run(params: AdaptiveParams, N: int = 16, seed: int = 3, ticks: int = 400) -> float:
    """Real time's data in a deterministic loop: every agent's force acts 1 to 5 periods after
    its state (drawn per agent and tick), and an agent misses a state now and then (5 %: it
    repeats its last force). Returns the final error norm (inf once it exceeds 50)."""
    rng = np.random.default_rng(seed)
    r = rim_points(360.0 / N * np.arange(N), 0.2)
    K = np.stack([local_gain(ri) for ri in r])
    p = ObjectParams()
    banks = [AdaptiveBank(params, 0.01, p.m, p.I, K_p=10.0, K_d=5.0) for _ in range(N)]
    y, sent, last = np.zeros(6), [], np.zeros((N, 2))
    for k in range(ticks):
        e, e_dot = object_error(y, p.target), object_error_rate(y)
        for i, bank in enumerate(banks):
            if rng.random() >= 0.05:
                bank.observe(k, e, e_dot)
                last[i] = K[i] @ bank.command(k, 10.0 * e + 5.0 * e_dot)
        sent.append(last.copy())
        age = rng.integers(1, 6, size=N)
        acting = np.array([sent[k - a][i] if k >= a else np.zeros(2) for i, a in enumerate(age)])
        F = resultant(acting, r)
        for _ in range(10):
            y = rk4_step(y, F, 1e-3, p)
        if not np.linalg.norm(object_error(y, p.target)) < 50.0:
            return float("inf")
    return float(np.linalg.norm(object_error(y, p.target)))


def test_jittered_delays_of_one_to_five_periods_converge_with_the_default_bounds():
    """The failure seen in real time at 32 agents: with g_min = 0.001 one agent's Theta, fitted
    to mixed delays, asks for ~100 phi; every other agent sees the wrench it causes against its
    own small v, its scalar gain grows to ~500 (T = 8 I here) and the swarm stops pushing."""
    assert _jittered_run(AdaptiveParams()) < 0.01
    assert _jittered_run(AdaptiveParams(g_min=0.001)) > 0.1
