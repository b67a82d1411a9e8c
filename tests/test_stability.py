"""Tests of plant.stability: the continuous verdict against a numerical linearization of the
closed loop and the linear ODE itself, and the sampled, held and delayed loop against the
sampled reference simulator and a step-by-step integration."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.linalg import expm

from agent_fw.control_law import Gains, resultant_map
from plant.model import ObjectParams, dynamics, resultant, rim_points
from plant.reference import Scenario, force_law, simulate
from plant.stability import delay_margin, sampled_loop_map, sampled_stability, stability


def best_match_error(expected: np.ndarray, computed: np.ndarray) -> float:
    """Largest distance between two multisets of complex numbers, under the best pairing."""
    return min(
        float(np.max(np.abs(expected - computed[list(perm)])))
        for perm in itertools.permutations(range(len(computed)))
    )


# --- the stability verdict --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("angles", "expect_stable"),
    [((0.0, 90.0, 100.0, 220.0), True), ((0.0, 120.0, 240.0), True), ((0.0, 0.0), False)],
)
def test_stability_poles_match_a_numerical_linearization_of_the_closed_loop(angles, expect_stable):
    params = ObjectParams()
    gains = Gains()
    pts = rim_points(angles, params.R)
    verdict = stability(resultant_map(pts), gains, params.m, params.I)
    # Linearize y' = dynamics(y, resultant(f(y), r)) at the target by central differences.
    forces_of = force_law(Scenario(r=pts, params=params, gains=gains))
    y_star = np.array([*params.target, 0.0, 0.0, 0.0])
    h = 1e-6
    A = np.empty((6, 6))
    for k in range(6):
        dy = np.zeros(6)
        dy[k] = h
        plus = dynamics(y_star + dy, resultant(forces_of(y_star + dy), pts), params)
        minus = dynamics(y_star - dy, resultant(forces_of(y_star - dy), pts), params)
        A[:, k] = (plus - minus) / (2 * h)
    numeric = np.linalg.eigvals(A).astype(complex)
    # A zero pole pair (the degenerate case) splits like sqrt of the linearization error.
    assert best_match_error(verdict.closed_loop_poles, numeric) < 1e-3
    assert verdict.stable is expect_stable
    assert verdict.stable is bool(np.all(numeric.real < -1e-6))
    assert verdict.paper_condition is expect_stable
    d = verdict.as_dict()
    assert set(d) == {"eigenvalues", "paper_condition", "closed_loop_poles", "stable"}


def test_stability_positive_eig_T_is_necessary_not_sufficient():
    # A T whose eigenvalues are all real and positive, yet with I != m the closed loop
    # M q'' = -T (K_p q + K_d q') grows: check the verdict against the linear ODE itself.
    T = np.array([[-0.28, -5.25, -0.52], [-0.41, 1.66, -0.83], [2.25, -1.33, 4.41]])
    gains, m, inertia = Gains(), 1.0, 5.0
    eig_T = np.linalg.eigvals(T)
    assert np.all(np.abs(eig_T.imag) < 1e-12) and np.all(eig_T.real > 0)
    verdict = stability(T, gains, m, inertia)
    assert verdict.paper_condition
    assert not verdict.stable
    Minv_T = np.diag([1 / m, 1 / m, 1 / inertia]) @ T
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-gains.K_p * Minv_T, -gains.K_d * Minv_T]])
    x0 = np.full(6, 1e-3)
    assert np.linalg.norm(expm(A * 10.0) @ x0) > 1e3 * np.linalg.norm(x0)
    # The identity map (the centralized case) and its negative.
    assert stability(np.eye(3), gains, m, inertia).stable
    assert not stability(-np.eye(3), gains, m, inertia).stable
    assert not stability(-np.eye(3), gains, m, inertia).paper_condition


# --- the sampled loop: rate, hold and control delay -------------------------------------------


def circle(n: int) -> np.ndarray:
    return rim_points(list(np.arange(n) * 360.0 / n), ObjectParams().R)


def test_sampled_loop_without_delay_is_one_period_of_the_reference_simulator():
    # Linearize y(0) -> y(h) of the sampled reference (zero-order hold, nonlinear dynamics) at
    # the target by central differences; its eigenvalues are those of the sampled loop map.
    params, gains, rate = ObjectParams(), Gains(), 100.0
    pts = rim_points((0.0, 90.0, 100.0, 220.0), params.R)
    scenario = Scenario(r=pts, params=params, gains=gains, rate=rate)
    y_star = np.array([*params.target, 0.0, 0.0, 0.0])
    h, eps = 1.0 / rate, 1e-6

    def one_period(y0: np.ndarray) -> np.ndarray:
        res = simulate(scenario, t_end=h, y0=y0, rtol=1e-12, atol=1e-14)
        return res.dense(np.array([h]))[0]

    numeric = np.empty((6, 6))
    for k in range(6):
        dy = np.zeros(6)
        dy[k] = eps
        numeric[:, k] = (one_period(y_star + dy) - one_period(y_star - dy)) / (2 * eps)
    A = sampled_loop_map(resultant_map(pts), gains, params.m, params.I, h)
    assert A.shape == (9, 9) and np.all(A[:, 6:] == 0)  # no delay: no past force feeds back
    assert best_match_error(np.linalg.eigvals(A[:6, :6]), np.linalg.eigvals(numeric)) < 1e-6


@pytest.mark.parametrize("delay_periods", [0.0, 0.37, 1.0, 1.5, 2.25])
def test_sampled_loop_map_is_the_delayed_held_loop_integrated_step_by_step(delay_periods):
    # The linear loop M q'' = -T (K_p q(t_j) + K_d q'(t_j)) with sample j's force acting on
    # [t_j + delay, t_j + delay + h), integrated exactly on a fine grid, against A^K z0.
    params, gains, h, fine = ObjectParams(), Gains(), 0.01, 400
    T = resultant_map(circle(32))
    Minv_T = np.diag([1 / params.m, 1 / params.m, 1 / params.I]) @ T
    delay = delay_periods * h
    dt = h / fine
    q, v = np.array([0.01, -0.02, 0.03]), np.array([0.0, 0.05, -0.01])
    x0 = np.concatenate([q, v])
    samples: list[np.ndarray] = []
    periods = 40
    for i in range(periods * fine):
        t = i * dt
        if i % fine == 0:
            samples.append(-Minv_T @ (gains.K_p * q + gains.K_d * v))
        acting = [a for j, a in enumerate(samples) if j * h + delay <= t + 1e-12]
        a = acting[-1] if acting else np.zeros(3)
        q, v = q + v * dt + a * dt * dt / 2, v + a * dt
    A = sampled_loop_map(T, gains, params.m, params.I, h, delay)
    z = np.concatenate([x0, np.zeros(A.shape[0] - 6)])  # no force acted before t = 0
    expected = np.linalg.matrix_power(A, periods) @ z
    np.testing.assert_allclose(np.concatenate([q, v]), expected[:6], rtol=1e-9, atol=1e-12)


def test_more_agents_tolerate_less_delay_with_the_same_gains():
    params, gains, h = ObjectParams(), Gains(), 0.01
    margins = [delay_margin(resultant_map(circle(n)), gains, params.m, params.I, h)
               for n in (8, 16, 32, 64)]  # fmt: skip
    assert all(m is not None for m in margins)
    assert margins == sorted(margins, reverse=True) and margins[-1] < h < margins[0]
    T = resultant_map(circle(32))
    m = margins[2]
    assert sampled_stability(T, gains, params.m, params.I, h, 0.99 * m).stable
    assert not sampled_stability(T, gains, params.m, params.I, h, 1.01 * m).stable
    # Gains times 4/N keep the 4-agent loop, and its margin (capped at 10 periods here).
    four = delay_margin(resultant_map(circle(4)), gains, params.m, params.I, h)
    scaled = Gains(gains.K_p / 8, gains.K_d / 8)
    assert delay_margin(T, scaled, params.m, params.I, h) == pytest.approx(four) == 10 * h


def test_sampled_verdict_meets_the_continuous_one_as_the_period_shrinks():
    params, gains = ObjectParams(), Gains()
    fig3 = resultant_map(rim_points((0.0, 90.0, 100.0, 220.0), params.R))
    assert sampled_stability(fig3, gains, params.m, params.I, 1e-4).stable
    assert not sampled_stability(-np.eye(3), gains, params.m, params.I, 1e-4).stable
    # Stiff enough gains diverge when sampled slowly although the continuous loop is stable.
    stiff = Gains(10.0, 40.0)
    T = resultant_map(circle(16))
    assert stability(T, stiff, params.m, params.I).stable
    assert not sampled_stability(T, stiff, params.m, params.I, 0.01).stable
    assert sampled_stability(T, stiff, params.m, params.I, 1e-3).stable
    assert delay_margin(T, stiff, params.m, params.I, 0.01) is None


@pytest.mark.parametrize(("period", "delay"), [(0.0, 0.0), (-0.01, 0.0), (np.nan, 0.0),
                                               (0.01, -1e-3), (0.01, np.inf)])  # fmt: skip
def test_sampled_loop_refuses_a_bad_period_or_delay(period, delay):
    with pytest.raises(ValueError, match="period|delay"):
        sampled_loop_map(np.eye(3), Gains(), 1.0, 1.0, period, delay)
