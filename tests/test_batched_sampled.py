"""plant.batched_sampled against plant.reference.simulate (rk4), one scenario at a time: the
adaptive law (with noise, saturation and a control delay) and the fixed laws in one batch."""

from __future__ import annotations

import numpy as np
import pytest

from agent_fw.adaptive import AdaptiveParams
from plant.batched_sampled import simulate_sampled_batch
from plant.model import ObjectParams, rim_points
from plant.reference import Scenario, simulate

P = ObjectParams()
T_END = 4.0


def formation(angles: object, **kw: object) -> Scenario:
    return Scenario(r=rim_points(angles, P.R), rate=100.0, **kw)


def test_batch_equals_the_reference_one_at_a_time():
    scenarios = [
        formation(18.0 * np.arange(6), controller="adaptive"),  # lopsided arc
        formation(18.0 * np.arange(2), controller="adaptive"),  # near-singular T
        formation((0.0, 90.0, 100.0, 220.0), controller="adaptive", noise=0.01, seed=3, f_max=6.0),
        formation(36.0 * np.arange(10), controller="adaptive", noise=0.005, seed=1),
        formation((0.0, 90.0, 100.0, 220.0), controller="decentralized", f_max=3.0),
        formation(18.0 * np.arange(5), controller="centralized", noise=0.01),
    ]
    batch = simulate_sampled_batch(scenarios, t_end=T_END)
    for b, s in zip(batch, scenarios, strict=True):
        ref = simulate(s, t_end=T_END, method="rk4")
        label = f"N={s.N} {s.controller} f_max={s.f_max} noise={s.noise}"
        assert b.y.shape == ref.y.shape, label
        np.testing.assert_allclose(b.y, ref.y, rtol=0, atol=1e-9, err_msg=label)
        assert (b.settling_time is None) == (ref.settling_time is None), label
        if ref.settling_time is not None:
            assert b.settling_time == pytest.approx(ref.settling_time, abs=1e-9), label


def test_delayed_batch_equals_the_reference_and_a_diverged_member_stops():
    kw = dict(delay=1)
    scenarios = [
        formation(360.0 / 8 * np.arange(8), controller="adaptive", **kw),
        formation(360.0 / 48 * np.arange(48), controller="decentralized", **kw),  # diverges
        formation(18.0 * np.arange(8), controller="adaptive", adaptive=AdaptiveParams(), **kw),
    ]
    batch = simulate_sampled_batch(scenarios, t_end=T_END)
    for b, s in zip(batch, scenarios, strict=True):
        ref = simulate(s, t_end=T_END, method="rk4")
        assert b.diverged == ref.diverged
        if ref.diverged:
            assert not np.all(np.isfinite(b.y))
            continue
        np.testing.assert_allclose(b.y, ref.y, rtol=0, atol=1e-9)


def test_refuses_continuous_control_and_timelines():
    with pytest.raises(ValueError, match="rate"):
        simulate_sampled_batch([Scenario(r=rim_points((0.0, 120.0, 240.0), P.R))], t_end=1.0)
    with pytest.raises(ValueError, match="rate limits"):
        simulate_sampled_batch([formation((0.0, 120.0, 240.0), rate_limit=10.0)], t_end=1.0)
