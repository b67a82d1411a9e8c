"""Tests of plant.core.PlantCore's force bookkeeping: older answers, staleness, the resultant."""

from __future__ import annotations

import numpy as np

from plant.core import PlantConfig, PlantCore


def core(stale: float = 0.05) -> PlantCore:
    return PlantCore(PlantConfig(stale_timeout=stale))


def test_an_answer_older_than_the_held_one_is_ignored() -> None:
    c = core()
    assert c.receive_force("a0", (1.0, 0.0), (0.2, 0.0), seq=5, now=0.0)
    assert not c.receive_force("a0", (9.0, 9.0), (0.2, 0.0), seq=4, now=0.001)
    assert c.forces["a0"].f == (1.0, 0.0) and c.forces["a0"].seq == 5
    assert c.receive_force("a0", (2.0, 0.0), (0.2, 0.0), seq=6, now=0.002)
    assert c.forces["a0"].f == (2.0, 0.0)


def test_a_force_stops_acting_once_older_than_the_staleness_timeout() -> None:
    c = core(stale=0.05)
    c.receive_force("a0", (1.0, 0.0), (0.2, 0.0), seq=1, now=1.0)
    c.receive_force("a1", (0.0, 1.0), (0.0, 0.2), seq=1, now=1.03)
    assert c.expire(1.049) == []  # within the timeout: still acting
    assert c.expire(1.0501) == ["a0"]
    np.testing.assert_allclose(c.resultant(), [0.0, 1.0, 0.0], atol=0)
    assert c.expire(1.0801) == ["a1"]
    np.testing.assert_array_equal(c.resultant(), [0.0, 0.0, 0.0])


def test_the_resultant_is_the_sum_of_forces_and_moments_r_cross_f() -> None:
    c = core()
    c.receive_force("a1", (0.0, 2.0), (0.2, 0.0), seq=3, now=0.0)  # M = 0.2 * 2
    c.receive_force("a0", (1.0, 0.0), (0.0, 0.2), seq=2, now=0.0)  # M = -0.2 * 1
    np.testing.assert_allclose(c.resultant(), [1.0, 2.0, 0.4 - 0.2], rtol=0, atol=1e-15)
    # only the forces computed from one state (lockstep's tick k)
    np.testing.assert_allclose(c.resultant(only_seq=3), [0.0, 2.0, 0.4], rtol=0, atol=1e-15)
    np.testing.assert_allclose(c.resultant(only_seq=2), [1.0, 0.0, -0.2], rtol=0, atol=1e-15)
