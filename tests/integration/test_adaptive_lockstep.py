"""The adaptive law over the bus, in lockstep: the record equals the reference simulator.

Every agent process runs agent_fw.adaptive's estimator on the states the plant publishes; the
in-process reference (plant.reference, sampled at the control rate with the plant's RK4 step)
runs the same law for all agents at once. Noise and saturation are on, so the agents' estimates
differ (each freezes on its own saturation) and the comparison covers that bookkeeping too.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.integration.test_lockstep import (
    FIG3,
    NOISE,
    SEED,
    at_ticks,
    reference_of,
    run_once,
    state_matrix,
)

pytestmark = pytest.mark.timeout(240)

# Saturates every agent for a few dozen ticks, and never ends a tick within rounding of the
# limit: a force on the boundary freezes one estimate and not the other, so 1e-9 could not hold.
F_MAX = 6.0


def test_adaptive_lockstep_run_equals_the_reference_simulator(make_spec, launch):
    spec = make_spec(
        FIG3,
        prefix="adaptive-ref",
        clock="lockstep",
        controller="adaptive",
        noise=NOISE,
        seed=SEED,
        f_max=F_MAX,
        duration=4.0,
        end_on_settle=False,
    )
    summary, record = run_once(launch, spec)
    assert record.scenario["controller"] == "adaptive"
    ref = reference_of(record, summary["sim_time"])
    n = len(record.states)
    assert n == summary["ticks"] and ref.y.shape[0] == n + 1
    _, y_ref, f_ref = at_ticks(record, ref)
    deviation = np.abs(state_matrix(record) - y_ref).max()
    assert deviation <= 1e-9, f"max |state - reference| = {deviation:.3g}"
    by_tick = {(f["seq"], f["agent_id"]): f["f"] for f in record.forces}
    applied = np.array([[by_tick[(k, f"a{i}")] for i in range(4)] for k in range(n)])
    assert np.abs(applied - f_ref).max() <= 1e-9
    assert max(np.hypot(*f["f"]) for f in record.forces) == pytest.approx(F_MAX)  # saturated
    # The run moved the object most of the way: the law did act (not a zero-force run).
    assert np.linalg.norm(record.states[-1]["e"]) < 0.1 * np.linalg.norm(record.states[0]["e"])
