"""Tests of plant.core: which forces PlantCore holds and sums, and the live settling tracker."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from plant.core import PlantConfig, PlantCore, SettleTracker

STALE = 0.0625  # [s] a power of two: the boundary times below are exact in binary
MARGIN = 1.0 / 1024  # [s] far beyond any float rounding at these magnitudes


def closed_form(forces: list[tuple[tuple[float, float], tuple[float, float]]]) -> np.ndarray:
    """(F_x, F_y, M_z) = (sum f_i, sum r_i x f_i) for (f_i, r_i) pairs."""
    F = np.zeros(3)
    for (fx, fy), (rx, ry) in forces:
        F += (fx, fy, rx * fy - ry * fx)
    return F


def core(**kwargs: float) -> PlantCore:
    return PlantCore(PlantConfig(stale_timeout=STALE, **kwargs))


# --- the held forces ----------------------------------------------------------------------------


def test_a_force_acts_until_the_staleness_timeout_and_not_after():
    c = core()
    c.receive_force("a0", (1.0, 2.0), (0.2, 0.0), seq=3, now=1.0)
    assert c.expire(now=1.0 + STALE - MARGIN) == []  # just inside: still acts
    np.testing.assert_allclose(c.resultant(), closed_form([((1.0, 2.0), (0.2, 0.0))]))
    assert c.expire(now=1.0 + STALE + MARGIN) == ["a0"]  # just outside: gone
    assert "a0" not in c.forces
    np.testing.assert_array_equal(c.resultant(), np.zeros(3))


def test_a_force_computed_from_an_older_state_than_the_one_held_is_ignored():
    c = core()
    assert c.receive_force("a0", (1.0, 0.0), (0.0, 0.2), seq=5, now=1.0)
    assert not c.receive_force("a0", (9.0, 9.0), (0.0, 0.2), seq=4, now=1.001)  # overtaken
    assert c.forces["a0"].f == (1.0, 0.0)
    np.testing.assert_allclose(c.resultant(), closed_form([((1.0, 0.0), (0.0, 0.2))]))
    assert c.receive_force("a0", (3.0, 0.0), (0.0, 0.2), seq=6, now=1.002)  # newer: replaces
    np.testing.assert_allclose(c.resultant(), closed_form([((3.0, 0.0), (0.0, 0.2))]))


def test_the_resultant_does_not_depend_on_the_order_the_forces_arrived_in():
    rng = np.random.default_rng(5)
    ids = [f"a{i}" for i in range(5)]
    contacts = {a: (tuple(rng.normal(size=2)), tuple(rng.normal(size=2))) for a in ids}
    expected = closed_form(list(contacts.values()))
    results = set()
    for order in itertools.permutations(ids):
        c = core()
        for k, agent_id in enumerate(order):
            f, r = contacts[agent_id]
            c.receive_force(agent_id, f, r, seq=0, now=1.0 + k * 1e-3)
        F = c.resultant()
        np.testing.assert_allclose(F, expected, rtol=1e-12, atol=1e-12)
        results.add(tuple(F.tolist()))
    assert len(results) == 1  # the same resultant to the last bit, whatever the order


def test_drop_removes_a_force_from_the_resultant():
    c = core()
    c.receive_force("a0", (1.0, 0.0), (0.0, 0.2), seq=0, now=1.0)
    c.receive_force("a1", (0.0, 2.0), (0.2, 0.0), seq=0, now=1.0)
    c.resultant()  # cached: the drop must not leave a stale sum behind
    assert c.drop("a0")
    assert set(c.forces) == {"a1"}
    np.testing.assert_allclose(c.resultant(), closed_form([((0.0, 2.0), (0.2, 0.0))]))
    assert not c.drop("a0")  # not held any more


# --- settling -----------------------------------------------------------------------------------

HOLD = 1.0
INSIDE, OUTSIDE = 0.0, 0.02  # ||e||, either side of the 0.01 band; the crossing is mid-sample


def feed(tracker: SettleTracker, samples: list[tuple[float, float]]) -> None:
    for t, error_norm in samples:
        tracker.update(t, error_norm)


def test_settles_after_holding_inside_the_band():
    tracker = SettleTracker(threshold=0.01)
    feed(tracker, [(0.0, OUTSIDE)] + [(0.1 * k, INSIDE) for k in range(1, 12)])
    assert tracker.entered_at == pytest.approx(0.05)  # halfway between the two samples
    assert tracker.held_for(0.9) < HOLD
    assert tracker.held_for(1.1) >= HOLD


def test_leaving_the_band_resets_the_hold_and_settling_needs_a_fresh_full_hold():
    tracker = SettleTracker(threshold=0.01)
    feed(tracker, [(0.0, OUTSIDE), (0.1, INSIDE), (0.4, INSIDE)])
    assert tracker.entered_at == pytest.approx(0.05)
    feed(tracker, [(0.5, OUTSIDE)])  # out again
    assert tracker.entered_at is None and tracker.held_for(0.5) == 0.0
    feed(tracker, [(0.6, INSIDE)] + [(0.6 + 0.1 * k, INSIDE) for k in range(1, 11)])
    assert tracker.entered_at == pytest.approx(0.55)  # the re-entry, not the first entry
    assert tracker.held_for(1.1) < HOLD  # would be 1.05 s counted from the first entry
    assert tracker.held_for(1.6) >= HOLD


def test_the_core_reports_settled_only_after_the_hold():
    c = core(settle_hold=HOLD)
    for t, error_norm in [(0.0, OUTSIDE), (0.1, INSIDE), (0.5, OUTSIDE), (0.6, INSIDE)]:
        c.t = t
        c.settle.update(t, error_norm)
    c.t = 1.1
    assert c.finished() is None  # 0.55 s since the re-entry
    c.t = 1.6
    assert c.finished() == "settled"


def test_the_core_reports_a_diverged_object_in_either_clock():
    c = core()
    assert c.finished() is None
    c.y = c.y.copy()  # each step makes a new state (the error is computed once per state)
    c.y[0] = 2e6  # 2000 km off: past the bound of 1e6
    assert c.finished() == "diverged"
    c.y = c.y.copy()
    c.y[0] = float("nan")
    assert c.finished() == "diverged"


def test_the_resultant_of_one_state_sums_only_the_forces_computed_from_it():
    """Lockstep's tick k acts with the forces tagged k alone (``resultant(only_seq=k)``)."""
    c = core()
    c.receive_force("a1", (0.0, 2.0), (0.2, 0.0), seq=3, now=0.0)  # M = 0.2 * 2
    c.receive_force("a0", (1.0, 0.0), (0.0, 0.2), seq=2, now=0.0)  # M = -0.2 * 1
    np.testing.assert_allclose(c.resultant(), [1.0, 2.0, 0.4 - 0.2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(c.resultant(only_seq=3), [0.0, 2.0, 0.4], rtol=0, atol=1e-15)
    np.testing.assert_allclose(c.resultant(only_seq=2), [1.0, 0.0, -0.2], rtol=0, atol=1e-15)
