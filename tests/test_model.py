"""Tests of plant.model: the error (eqs. 1-2) and our reading of e_dot, the rigid-body dynamics
(eqs. 3-4) against hand derivations, the RK4 step's order, batching, bad parameters."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from plant.model import (
    STATE_SIZE,
    ObjectParams,
    _dynamics_floats,
    _rk4_step_floats,
    dynamics,
    initial_state,
    object_error,
    object_error_rate,
    resultant,
    resultant_floats,
    rim_points,
    rk4_step,
    rotation,
    world_error,
)
from plant.reference import Scenario, simulate

FAST = settings(max_examples=40, deadline=None)
state = arrays(float, STATE_SIZE, elements=st.floats(-3, 3))
force = arrays(float, 3, elements=st.floats(-5, 5))


def rk4_integrate(y, F, dt, steps, params):
    for _ in range(steps):
        y = rk4_step(y, F, dt, params)
    return y


# --- error and the reading of e_dot -----------------------------------------------------------


@FAST
@given(state, arrays(float, 3, elements=st.floats(-3, 3)))
def test_object_error_is_world_error_rotated_into_the_object_frame(y, target):
    target = tuple(target)
    we = world_error(y, target)
    np.testing.assert_allclose(we, np.array(target) - y[:3])
    oe = object_error(y, target)
    np.testing.assert_allclose(oe[:2], rotation(y[2]).T @ we[:2], atol=1e-12)
    assert oe[2] == we[2]
    assert np.linalg.norm(oe) == pytest.approx(np.linalg.norm(we))


def test_rotation_maps_object_x_to_world_direction_theta():
    np.testing.assert_allclose(rotation(np.pi / 2) @ [1.0, 0.0], [0.0, 1.0], atol=1e-15)
    R = rotation(0.7)
    np.testing.assert_allclose(R.T @ R, np.eye(2), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_object_error_rate_is_the_time_derivative_of_world_error_in_the_object_frame():
    # A genuinely moving, spinning object: the Fig. 3 closed loop, whose state comes from the
    # dynamics, not from the definition we test. Differentiate We numerically on its dense output.
    params = ObjectParams()
    res = simulate(
        Scenario(r=rim_points([0, 90, 100, 220], params.R)), t_end=3.0, rtol=1e-11, atol=1e-12
    )
    h = 1e-4
    for t in np.linspace(0.2, 2.8, 9):
        ym, y0, yp = res.dense(np.array([t - h, t, t + h]))
        dwe = (world_error(yp, params.target) - world_error(ym, params.target)) / (2 * h)
        expected = np.array([*(rotation(y0[2]).T @ dwe[:2]), dwe[2]])
        np.testing.assert_allclose(object_error_rate(y0), expected, atol=1e-6)
        # The other reading, d(Oe)/dt, differs here by omega x e: the test can tell them apart.
        doe = (object_error(yp, params.target) - object_error(ym, params.target)) / (2 * h)
        if abs(y0[5]) > 0.05:
            assert np.linalg.norm(doe - expected) > 1e-3


def test_object_error_rate_batched():
    ys = np.arange(12.0).reshape(2, 6)
    np.testing.assert_array_equal(object_error_rate(ys), -ys[:, 3:6])


# --- dynamics against hand derivations --------------------------------------------------------


def test_pure_torque_spins_without_translating():
    params = ObjectParams(m=2.0, I=0.5)
    y0 = np.array([0.3, -0.4, 0.2, 0.0, 0.0, 0.0])
    F = np.array([0.0, 0.0, 1.5])
    np.testing.assert_array_equal(dynamics(y0, F, params), [0, 0, 0, 0, 0, 3.0])
    t_end, steps = 2.0, 200
    y = rk4_integrate(y0, F, t_end / steps, steps, params)
    np.testing.assert_allclose(y[:2], y0[:2], atol=1e-14)
    np.testing.assert_allclose(y[3:5], 0.0, atol=1e-14)
    alpha = F[2] / params.I
    assert y[2] == pytest.approx(y0[2] + 0.5 * alpha * t_end**2, abs=1e-12)
    assert y[5] == pytest.approx(alpha * t_end, abs=1e-12)


def spinning_body_force_solution(y0, F_body, m, t):
    """Closed form for a constant body-frame force on an object spinning at constant omega.

    In complex notation z = x + iy: z'' = (F/m) e^{i(theta0 + omega t)}.
    """
    theta0, omega = y0[2], y0[5]
    f = complex(F_body[0], F_body[1]) / m * np.exp(1j * theta0)
    zd0 = complex(*(rotation(theta0) @ y0[3:5]))
    z0 = complex(y0[0], y0[1])
    w = 1j * omega
    zd = zd0 + f / w * (np.exp(w * t) - 1)
    z = z0 + zd0 * t + f / w * ((np.exp(w * t) - 1) / w - t)
    theta = theta0 + omega * t
    v_body = rotation(theta).T @ [zd.real, zd.imag]
    return np.array([z.real, z.imag, theta, *v_body, omega])


def test_constant_body_force_on_a_spinning_object_matches_the_closed_form():
    params = ObjectParams(m=1.5, I=1.0)
    y0 = np.array([0.1, 0.2, 0.3, 0.4, -0.2, 2.5])
    F = np.array([1.0, -0.5, 0.0])
    t_end, steps = 2.0, 2000
    y = rk4_integrate(y0, F, t_end / steps, steps, params)
    np.testing.assert_allclose(y, spinning_body_force_solution(y0, F, params.m, t_end), atol=1e-10)


@FAST
@given(state, force, st.floats(0.2, 5.0), st.floats(0.2, 5.0))
def test_dynamics_against_newton_in_the_world_frame(y, F, m, inertia):
    # Hand derivation: Newton in the inertial frame (p'' = R F/m, I theta'' = M), then the body
    # velocity v = R(theta)^T p' differentiated numerically along that motion.
    params = ObjectParams(m=m, I=inertia)
    theta, omega = y[2], y[5]
    p_dot = rotation(theta) @ y[3:5]
    p_ddot = rotation(theta) @ F[:2] / m
    omega_dot = F[2] / inertia

    def v_body(tau):
        th = theta + omega * tau + 0.5 * omega_dot * tau**2
        return rotation(th).T @ (p_dot + p_ddot * tau)

    h = 1e-5
    v_dot = (v_body(h) - v_body(-h)) / (2 * h)
    expected = np.array([*p_dot, omega, *v_dot, omega_dot])
    np.testing.assert_allclose(dynamics(y, F, params), expected, atol=1e-7)


def test_rk4_step_converges_at_fourth_order():
    params = ObjectParams(m=1.0, I=1.0)
    y0 = np.array([0.0, 0.0, 0.5, 1.0, 0.5, 3.0])
    F = np.array([2.0, 1.0, 0.0])
    t_end = 2.0
    exact = spinning_body_force_solution(y0, F, params.m, t_end)
    errors = []
    for steps in (20, 40, 80):
        y = rk4_integrate(y0, F, t_end / steps, steps, params)
        errors.append(np.linalg.norm(y - exact))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios > 13.0) and np.all(ratios < 19.0), (errors, ratios)
    assert np.log2(ratios).mean() == pytest.approx(4.0, abs=0.25)


@FAST
@given(
    arrays(float, (5, STATE_SIZE), elements=st.floats(-3, 3)),
    arrays(float, (5, 3), elements=st.floats(-5, 5)),
)
def test_batched_calls_agree_with_single_state_calls(ys, Fs):
    params = ObjectParams(m=1.3, I=0.7)
    target = (1.0, -0.5, 0.3)
    d = dynamics(ys, Fs, params)
    step = rk4_step(ys, Fs, 0.01, params)
    e = object_error(ys, target)
    for k in range(len(ys)):
        np.testing.assert_allclose(d[k], dynamics(ys[k], Fs[k], params), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(step[k], rk4_step(ys[k], Fs[k], 0.01, params), atol=1e-14)
        np.testing.assert_allclose(e[k], object_error(ys[k], target), atol=1e-14)
    # A two-level batch too.
    np.testing.assert_allclose(dynamics(ys.reshape(5, 1, 6), Fs.reshape(5, 1, 3), params)[:, 0], d)


def test_resultant_batched_and_against_cross_products():
    rng = np.random.default_rng(1)
    r = rng.normal(size=(4, 2))
    f = rng.normal(size=(3, 4, 2))
    out = resultant(f, r)
    assert out.shape == (3, 3)
    for k in range(3):
        moment = sum(np.cross([*ri, 0.0], [*fi, 0.0])[2] for ri, fi in zip(r, f[k], strict=True))
        np.testing.assert_allclose(out[k], [*f[k].sum(axis=0), moment], atol=1e-12)


# --- parameters, rim points, initial state ----------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"m": 0.0}, "m must be a positive finite number"),
        ({"m": -1.0}, "m must be a positive finite number"),
        ({"I": float("nan")}, "I must be a positive finite number"),
        ({"R": float("inf")}, "R must be a positive finite number"),
        ({"target": (1.0, 2.0)}, "target must be three finite numbers"),
        ({"target": (1.0, float("nan"), 0.0)}, "target must be three finite numbers"),
    ],
)
def test_object_params_refuse_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ObjectParams(**kwargs)


def test_object_params_defaults_are_table_1_and_fig_3():
    p = ObjectParams()
    assert (p.m, p.I, p.R, p.target) == (1.0, 1.0, 0.2, (1.0, 1.0, 1.0))
    assert isinstance(ObjectParams(target=[1, 2, 3]).target, tuple)


def test_rim_points_and_initial_state():
    pts = rim_points([0, 90, 180, 270], 0.5)
    np.testing.assert_allclose(pts, [[0.5, 0], [0, 0.5], [-0.5, 0], [0, -0.5]], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(rim_points([13, 77, 200], 0.3), axis=1), 0.3)
    with pytest.raises(ValueError, match="angles must be finite"):
        rim_points([0.0, float("nan")], 0.2)
    np.testing.assert_array_equal(initial_state(), np.zeros(STATE_SIZE))


def test_rk4_single_state_float_path_equals_the_batched_numpy_path():
    """rk4_step takes a plain-float path for one state; it must agree with the numpy path."""
    params = ObjectParams(m=1.3, I=0.7)
    rng = np.random.default_rng(7)
    y = rng.normal(size=(200, 6))
    F = rng.normal(size=(200, 3))
    batched = rk4_step(y, F, 0.01, params)
    single = np.stack([rk4_step(y[k], F[k], 0.01, params) for k in range(200)])
    np.testing.assert_allclose(single, batched, rtol=0, atol=1e-14)


def test_object_error_single_state_float_path_equals_the_batched_numpy_path():
    """object_error takes a plain-float path for one state; it must agree with the numpy path."""
    rng = np.random.default_rng(11)
    y = rng.normal(scale=3.0, size=(200, 6))
    target = (1.0, -0.5, 2.0)
    batched = object_error(y, target)
    single = np.stack([object_error(y[k], target) for k in range(200)])
    np.testing.assert_allclose(single, batched, rtol=0, atol=1e-14)


def test_resultant_floats_equals_the_numpy_resultant():
    rng = np.random.default_rng(12)
    for n in (1, 2, 4, 9, 64):
        f, r = rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
        pairs = resultant_floats([tuple(v) for v in f], [tuple(v) for v in r])
        np.testing.assert_allclose(pairs, resultant(f, r), rtol=0, atol=1e-12)
    assert resultant_floats([], []) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        resultant_floats([(1.0, 0.0)], [])


# --- the plain-float twins (the plant's per-tick path) against the numpy functions -------------

finite = st.floats(-5, 5, allow_nan=False)
pair = st.tuples(finite, finite)


@FAST
@given(st.lists(st.tuples(pair, pair), max_size=12))
def test_resultant_floats_agrees_with_resultant_on_any_formation(contacts):
    f = [c[0] for c in contacts]
    r = [c[1] for c in contacts]
    twin = resultant_floats(f, r)
    numpy = resultant(
        np.array(f, dtype=float).reshape(-1, 2), np.array(r, dtype=float).reshape(-1, 2)
    )
    np.testing.assert_allclose(twin, numpy, rtol=1e-12, atol=1e-12)


@FAST
@given(state, force, st.floats(0.1, 10), st.floats(0.1, 10))
def test_dynamics_floats_agrees_with_dynamics(y, F, m, inertia):
    params = ObjectParams(m=m, I=inertia)
    twin = _dynamics_floats(tuple(y.tolist()), *F.tolist(), m, inertia)
    np.testing.assert_allclose(twin, dynamics(y, F, params), rtol=1e-13, atol=1e-13)


@FAST
@given(state, force, st.floats(1e-4, 0.05), st.floats(0.1, 10), st.floats(0.1, 10))
def test_rk4_step_floats_agrees_with_the_numpy_rk4_step(y, F, dt, m, inertia):
    params = ObjectParams(m=m, I=inertia)
    numpy = rk4_step(y[None, :], F[None, :], dt, params)[0]  # a batch of one: the numpy path
    np.testing.assert_allclose(_rk4_step_floats(y, F, dt, params), numpy, rtol=1e-13, atol=1e-13)
