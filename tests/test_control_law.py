"""Tests of agent_fw.control_law: the closed forms (eqs. 14-19) against numpy.linalg.pinv,
the two-agent special case, saturation, measurement noise, bad input."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agent_fw.control_law import (
    DegenerateFormationError,
    Gains,
    T_eigenvalues,
    as_points,
    centralized_forces,
    centralized_pinv,
    decentralized_force_floats,
    decentralized_gains,
    delta,
    full_jacobian,
    local_gain,
    local_jacobian,
    measured_attachment,
    mirrored_T,
    mirrored_virtual_agent,
    phi,
    resultant_map,
    saturate,
)
from plant.model import resultant, rim_points

FAST = settings(max_examples=60, deadline=None)

coord = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord).map(np.array).filter(lambda p: np.hypot(*p) > 0.05)


def formation(min_n: int = 1, max_n: int = 8):
    """Random attachment points anywhere in a box (not on a circle), away from the CoM."""
    return st.lists(point, min_size=min_n, max_size=max_n).map(np.stack)


def min_pair_distance(pts: np.ndarray) -> float:
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    return float(d[~np.eye(len(pts), dtype=bool)].min())


def best_match_error(expected: np.ndarray, computed: np.ndarray) -> float:
    """Largest distance between two multisets of complex numbers, under the best pairing."""
    return min(
        float(np.max(np.abs(expected - computed[list(perm)])))
        for perm in itertools.permutations(range(len(computed)))
    )


# --- eq. (6): the full Jacobian ---------------------------------------------------------------


@FAST
@given(formation(1, 8))
def test_full_jacobian_entries_are_eq_6(pts):
    J = full_jacobian(pts)
    assert J.shape == (3, 2 * len(pts))
    for i, (rx, ry) in enumerate(pts):
        np.testing.assert_array_equal(J[:, 2 * i : 2 * i + 2], [[1, 0], [0, 1], [-ry, rx]])


@FAST
@given(formation(1, 8), st.data())
def test_full_jacobian_maps_forces_to_their_resultant(pts, data):
    f = data.draw(arrays(float, pts.shape, elements=st.floats(-10, 10)))
    F = full_jacobian(pts) @ f.reshape(-1)
    # Independent: sum of forces and sum of the z components of r_i x f_i.
    moment = np.cross(np.c_[pts, np.zeros(len(pts))], np.c_[f, np.zeros(len(pts))])[:, 2].sum()
    np.testing.assert_allclose(F, [*f.sum(axis=0), moment], atol=1e-12)
    np.testing.assert_allclose(F, resultant(f, pts), atol=1e-12)


@FAST
@given(formation(2, 8))
def test_full_jacobian_times_pinv_is_identity_for_two_or_more_distinct_points(pts):
    assume(min_pair_distance(pts) > 0.05)
    J = full_jacobian(pts)
    J_pinv = centralized_pinv(pts)
    np.testing.assert_allclose(J @ J_pinv, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(J_pinv, np.linalg.pinv(J), atol=1e-9)


@FAST
@given(formation(2, 8), arrays(float, 3, elements=st.floats(-10, 10)))
def test_centralized_forces_produce_exactly_phi(pts, phi_value):
    assume(min_pair_distance(pts) > 0.05)
    f = centralized_forces(pts, phi_value)
    assert f.shape == pts.shape
    np.testing.assert_allclose(resultant(f, pts), phi_value, atol=1e-9)


# --- eqs. (9), (14), (16): the local gains ----------------------------------------------------


@FAST
@given(point, point)
def test_local_gain_eq_14_is_rows_1_2_of_pinv_of_J_i_for_arbitrary_a_i(r_i, a_i):
    assume(np.linalg.norm(a_i - r_i) > 0.05)
    J_i = local_jacobian(r_i, a_i)
    np.testing.assert_array_equal(J_i[2], [-r_i[1], r_i[0], -a_i[1], a_i[0]])
    np.testing.assert_allclose(local_gain(r_i, a_i), np.linalg.pinv(J_i)[:2, :], atol=1e-9)


@FAST
@given(point)
def test_local_gain_mirrored_is_eq_16_and_rows_1_2_of_pinv(r_i):
    rx, ry = r_i
    d2 = rx**2 + ry**2
    eq16 = 0.5 * np.array([[1.0, 0.0, -ry / d2], [0.0, 1.0, rx / d2]])
    K = local_gain(r_i)
    np.testing.assert_allclose(K, eq16, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(K, np.linalg.pinv(local_jacobian(r_i, -r_i))[:2, :], atol=1e-9)
    np.testing.assert_array_equal(mirrored_virtual_agent(r_i), -r_i)


def rows(K: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    return (tuple(K[0].tolist()), tuple(K[1].tolist()))


vec3 = st.tuples(*[st.floats(-10, 10)] * 3)


@FAST
@given(formation(1, 6), vec3, vec3, st.floats(0, 50), st.floats(0, 50))
def test_decentralized_force_is_the_agents_rows_of_J_i_pinv_phi(pts, e, e_dot, kp, kd):
    gains = Gains(K_p=kp, K_d=kd)
    K = decentralized_gains(pts)
    assert K.shape == (len(pts), 2, 3)
    phi_value = kp * np.array(e) + kd * np.array(e_dot)  # eq. (7), written out here
    for i, r_i in enumerate(pts):
        full = np.linalg.pinv(local_jacobian(r_i)) @ phi_value  # all 4 entries of J_i+ phi
        f = decentralized_force_floats(rows(K[i]), e, e_dot, gains)
        assert all(type(v) is float for v in f)  # as AgentForce carries them
        scale = max(1.0, float(np.abs(full).max()))
        np.testing.assert_allclose(f, full[:2], rtol=1e-9, atol=1e-9 * scale)


@pytest.mark.parametrize("virtual", [False, True], ids=["mirrored", "virtual agents"])
def test_the_stacked_gains_are_the_bits_each_agent_computes_for_itself(virtual):
    """The plant and the simulators stack K_i on arrays; each agent's firmware computes its
    own with local_gain: the two are the same numbers, not merely close ones. (A thousand
    random points: an expression that rounds differently in one of them differs in some.)"""
    rng = np.random.default_rng(7)
    pts = rng.uniform(-1.0, 1.0, (1000, 2))
    a = pts + rng.uniform(0.05, 0.5, pts.shape) if virtual else None
    K = decentralized_gains(pts, a)
    for i, r_i in enumerate(pts):
        own = local_gain(r_i, None if a is None else a[i])
        assert np.array_equal(K[i], own), (i, K[i] - own)


# --- eqs. (15), (17), (18), (19): the resultant map T -----------------------------------------


@FAST
@given(formation(1, 8))
def test_mirrored_T_eq_17_equals_J_times_stacked_K(pts):
    T = resultant_map(pts)
    np.testing.assert_allclose(mirrored_T(pts), T, rtol=1e-10, atol=1e-10)
    # And J [K_1; ...; K_N] built from numpy's pseudoinverses directly.
    K_pinv = np.concatenate([np.linalg.pinv(local_jacobian(r_i))[:2, :] for r_i in pts])
    np.testing.assert_allclose(T, full_jacobian(pts) @ K_pinv, atol=1e-8)


@FAST
@given(formation(1, 8), st.data())
def test_resultant_map_with_arbitrary_virtual_agents(pts, data):
    offsets = data.draw(st.lists(point, min_size=len(pts), max_size=len(pts)).map(np.stack))
    a = pts + offsets  # |a_i - r_i| > 0.05
    K_pinv = np.concatenate(
        [np.linalg.pinv(local_jacobian(r_i, a_i))[:2, :] for r_i, a_i in zip(pts, a, strict=True)]
    )
    np.testing.assert_allclose(resultant_map(pts, a), full_jacobian(pts) @ K_pinv, atol=1e-8)


@FAST
@given(formation(1, 10))
def test_T_eigenvalues_eq_18_match_numpy_eigvals(pts):
    expected = T_eigenvalues(pts)
    computed = np.linalg.eigvals(resultant_map(pts)).astype(complex)
    # eig(T) - N/2 = +-delta/2 is the root of a 2x2 block that is nearly defective when delta is
    # near 0, where eigvals is only accurate to ~sqrt(eps * |T|).
    scale = float(np.abs(resultant_map(pts)).max())
    assert best_match_error(expected, computed) < 1e-6 * max(1.0, scale)
    n = len(pts)
    assert expected[0] == pytest.approx(n / 2)
    np.testing.assert_allclose(expected[1] + expected[2], n, atol=1e-12)  # 1/2 (N + d + N - d)


@FAST
@given(formation(1, 8))
def test_delta_squared_is_the_whole_sum_of_eq_19(pts):
    d2 = np.einsum("ij,ij->i", pts, pts)
    sq = np.sum(pts[:, 1] / d2) * np.sum(pts[:, 1]) + np.sum(pts[:, 0] / d2) * np.sum(pts[:, 0])
    assert complex(delta(pts)) ** 2 == pytest.approx(sq, rel=1e-9, abs=1e-12)


@FAST
@given(st.lists(st.floats(0, 360), min_size=1, max_size=10), st.floats(0.05, 2.0))
def test_delta_on_a_circle_is_norm_of_sum_over_R(angles, R):
    pts = rim_points(angles, R)
    d = delta(pts)
    assert abs(d.imag) < 1e-9
    assert d.real == pytest.approx(np.linalg.norm(pts.sum(axis=0)) / R, abs=1e-9)


def test_delta_is_imaginary_for_a_non_circular_formation():
    # r_1 = (1, 0), r_2 = (-0.1, 0): delta^2 = (1 - 10)(1 - 0.1) < 0.
    d = delta([[1.0, 0.0], [-0.1, 0.0]])
    assert d.real == pytest.approx(0.0, abs=1e-12)
    assert d.imag == pytest.approx(np.sqrt(9 * 0.9))


# --- the two-agent special case ---------------------------------------------------------------


@FAST
@given(point)
def test_two_mirrored_agents_stacked_K_equals_pinv_of_J(r):
    pts = np.stack([r, -r])
    K = decentralized_gains(pts).reshape(-1, 3)
    np.testing.assert_allclose(K, np.linalg.pinv(full_jacobian(pts)), atol=1e-9)
    np.testing.assert_allclose(resultant_map(pts), np.eye(3), atol=1e-9)


# --- phi and gains ------------------------------------------------------------------------------


def test_phi_is_pd():
    e, e_dot = np.array([1.0, -2.0, 0.5]), np.array([0.1, 0.2, -0.3])
    np.testing.assert_allclose(phi(e, e_dot, Gains(K_p=3.0, K_d=7.0)), 3.0 * e + 7.0 * e_dot)


@pytest.mark.parametrize("name", ["K_p", "K_d"])
def test_gains_must_be_finite(name):
    with pytest.raises(ValueError, match=f"{name} must be finite"):
        Gains(**{name: float("nan")})


# --- saturation -------------------------------------------------------------------------------


@FAST
@given(
    arrays(float, st.tuples(st.integers(1, 6), st.just(2)), elements=st.floats(-1e3, 1e3)),
    st.floats(1e-3, 100.0),
)
def test_saturate_clips_the_norm_keeps_the_direction_and_leaves_small_forces_alone(f, f_max):
    out = saturate(f, f_max)
    norm_in = np.linalg.norm(f, axis=-1)
    norm_out = np.linalg.norm(out, axis=-1)
    assert np.all(norm_out <= f_max * (1 + 1e-12))
    small = norm_in <= f_max
    np.testing.assert_array_equal(out[small], f[small])
    big = ~small
    np.testing.assert_allclose(norm_out[big], f_max, rtol=1e-12)
    # Same direction: parallel (zero cross product) and not reversed (positive dot product).
    cross = f[big, 0] * out[big, 1] - f[big, 1] * out[big, 0]
    assert np.all(np.abs(cross) <= 1e-12 * (1.0 + norm_in[big] * f_max))
    assert np.all(np.einsum("ij,ij->i", f[big], out[big]) > 0)


def test_saturate_batched_and_edge_cases():
    f = np.array([[[3.0, 4.0], [0.3, 0.4]], [[0.0, 0.0], [-6.0, 8.0]]])
    out = saturate(f, 1.0)
    np.testing.assert_allclose(out, [[[0.6, 0.8], [0.3, 0.4]], [[0.0, 0.0], [-0.6, 0.8]]])
    assert saturate(f, None) is f
    np.testing.assert_array_equal(saturate(f, float("inf")), f)
    np.testing.assert_array_equal(saturate(f, 0.0), np.zeros_like(f))
    with pytest.raises(ValueError, match="f_max must be >= 0"):
        saturate(f, -1.0)


# --- measurement noise ------------------------------------------------------------------------


def test_measured_attachment_is_seeded_reproducible_and_per_agent():
    r = np.array([0.2, 0.0])
    a = measured_attachment(r, 0.01, seed=7, agent_index=3)
    np.testing.assert_array_equal(a, measured_attachment(r, 0.01, seed=7, agent_index=3))
    assert not np.allclose(a, r)
    others = [measured_attachment(r, 0.01, seed=7, agent_index=i) - r for i in range(6)]
    offsets = {tuple(o) for o in others}
    assert len(offsets) == 6, "every agent index must draw its own noise"
    assert not np.allclose(measured_attachment(r, 0.01, seed=8, agent_index=3), a)
    # The noise scales with sigma (same draw): offset(2 sigma) = 2 offset(sigma).
    np.testing.assert_allclose(
        measured_attachment(r, 0.02, seed=7, agent_index=3) - r, 2 * (a - r), rtol=1e-12
    )
    exact = measured_attachment(r, 0.0, seed=7, agent_index=3)
    np.testing.assert_array_equal(exact, r)
    assert exact is not r


@pytest.mark.parametrize("noise", [-0.1, float("nan"), float("inf")])
def test_measured_attachment_rejects_bad_noise(noise):
    with pytest.raises(ValueError, match="noise"):
        measured_attachment([0.2, 0.0], noise, seed=0, agent_index=0)


# --- degenerate and malformed input -----------------------------------------------------------


def test_agent_at_the_centre_of_mass_is_refused():
    with pytest.raises(DegenerateFormationError, match="centre of mass"):
        local_gain([0.0, 0.0])
    with pytest.raises(DegenerateFormationError, match="centre of mass"):
        decentralized_gains([[0.2, 0.0], [0.0, 0.0]])
    with pytest.raises(DegenerateFormationError, match="centre of mass"):
        mirrored_T([[0.2, 0.0], [0.0, 0.0]])
    with pytest.raises(DegenerateFormationError, match="centre of mass"):
        delta([[0.2, 0.0], [0.0, 0.0]])
    with pytest.raises(DegenerateFormationError, match="centre of mass"):
        T_eigenvalues([[0.2, 0.0], [0.0, 0.0]])


def test_virtual_agent_on_the_agent_is_refused():
    with pytest.raises(DegenerateFormationError, match="coincides with r_i"):
        local_gain([0.2, 0.1], [0.2, 0.1])


def test_centralized_law_needs_two_agents_at_distinct_points():
    with pytest.raises(DegenerateFormationError, match="at least two agents"):
        centralized_pinv([[0.2, 0.0]])
    with pytest.raises(DegenerateFormationError, match="at least two agents"):
        centralized_forces([[0.2, 0.0]], np.zeros(3))
    with pytest.raises(DegenerateFormationError, match="rank < 3"):
        centralized_pinv([[0.2, 0.0], [0.2, 0.0], [0.2, 0.0]])


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_numbers_are_refused(bad):
    with pytest.raises(ValueError, match="non-finite"):
        as_points([[0.2, 0.0], [bad, 0.1]])
    with pytest.raises(ValueError, match="non-finite"):
        local_gain([bad, 0.1])
    with pytest.raises(ValueError, match="non-finite"):
        local_gain([0.2, 0.1], [0.0, bad])
    with pytest.raises(ValueError, match="non-finite"):
        full_jacobian([[bad, 0.0]])


@pytest.mark.parametrize("shape", [(3,), (2, 3), (2, 2, 2), (0,)])
def test_mismatched_shapes_are_refused(shape):
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        as_points(np.ones(shape))


def test_mismatched_vector_and_virtual_agent_shapes_are_refused():
    with pytest.raises(ValueError, match=r"r_i must have shape \(2,\)"):
        local_gain([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match=r"a_i must have shape \(2,\)"):
        local_jacobian([0.1, 0.2], [0.1])
    with pytest.raises(ValueError, match="a has 1 rows but r has 2"):
        decentralized_gains([[0.2, 0.0], [0.0, 0.2]], [[-0.2, 0.0]])
