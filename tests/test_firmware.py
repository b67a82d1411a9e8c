"""Agent firmware without any process, bus or wall clock: step(now, inputs) driven directly.

Expected forces are computed here from the paper, not by agent_fw.control_law: the local
Jacobian J_i of eq. (9) with the mirrored virtual agent a_i = -r_hat_i, its pseudoinverse from
numpy.linalg.pinv (rows 1-2 are agent i's, eqs. 10 and 14), phi = K_p e + K_d e_dot (eq. 7).
"""

from __future__ import annotations

import numpy as np
import pytest

from agent_fw.control_law import DegenerateFormationError, Gains
from agent_fw.firmware import (
    AgentConfig,
    Command,
    Firmware,
    Inputs,
    Phase,
    PlantSample,
)

E = np.array([0.5, -0.3, 0.2])
E_DOT = np.array([0.1, 0.0, -0.05])


def paper_force(r_hat: np.ndarray, gains: Gains, f_max: float | None = None) -> np.ndarray:
    """f_i = rows 1-2 of pinv(J_i) phi(e) (eqs. 7, 9, 10), then |f_i| <= f_max, direction kept."""
    rx, ry = r_hat
    ax, ay = -rx, -ry  # the mirrored virtual agent
    J_i = np.array([[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 1.0], [-ry, rx, -ay, ax]])
    f = (np.linalg.pinv(J_i) @ (gains.K_p * E + gains.K_d * E_DOT))[:2]
    norm = float(np.hypot(*f))
    return f * (f_max / norm) if f_max is not None and norm > f_max else f


def booted(**kw) -> Firmware:
    fw = Firmware(AgentConfig("a0", kw.pop("r_i", (0.2, 0.0)), **kw))
    fw.calibrate()
    return fw


def sample(seq: int, at: float) -> Inputs:
    return Inputs(PlantSample(seq, E, E_DOT, at))


def test_lifecycle_boot_wait_run_failsafe_recover_shutdown():
    fw = Firmware(AgentConfig("a0", (0.2, 0.0), watchdog_timeout=0.05))
    assert fw.phase is Phase.BOOT
    with pytest.raises(RuntimeError):
        fw.step(0.0, Inputs())
    fw.calibrate()
    assert fw.phase is Phase.WAITING
    out = fw.step(0.0, Inputs())
    assert out.phase is Phase.WAITING and out.f == (0.0, 0.0) and out.seq == -1
    out = fw.step(0.01, sample(1, 0.01))
    assert out.phase is Phase.RUNNING and out.seq == 1 and out.f != (0.0, 0.0)
    assert all(isinstance(v, float) for v in out.f)  # floats, as AgentForce carries them
    # No fresh state for longer than the watchdog: zero force.
    out = fw.step(0.07, sample(1, 0.01))
    assert out.phase is Phase.FAILSAFE and out.f == (0.0, 0.0)
    assert fw.counters.failsafe_entries == 1
    # Fresh data again: recover.
    out = fw.step(0.08, sample(8, 0.08))
    assert out.phase is Phase.RUNNING and out.seq == 8
    out = fw.shutdown(0.09)
    assert out.phase is Phase.SHUTDOWN and out.f == (0.0, 0.0)
    assert fw.step(0.10, sample(9, 0.10)).f == (0.0, 0.0)


def test_running_force_is_the_decentralized_law_on_the_measured_point():
    gains = Gains(K_p=7.0, K_d=3.0)
    fw = booted(r_i=(0.1, 0.15), gains=gains, noise=0.01, seed=4, index=2)
    assert not np.allclose(fw.r_hat, (0.1, 0.15))  # it measured with noise
    # The measurement: r_i plus noise from the generator seeded (seed, index).
    r_hat = np.array([0.1, 0.15]) + 0.01 * np.random.default_rng([4, 2]).standard_normal(2)
    np.testing.assert_allclose(fw.r_hat, r_hat, rtol=0, atol=1e-15)
    out = fw.step(0.0, sample(3, 0.0))
    np.testing.assert_allclose(out.f, paper_force(r_hat, gains), rtol=1e-9, atol=1e-12)
    assert not out.saturated


def test_saturation_clips_the_norm_and_keeps_the_direction():
    fw = booted(f_max=0.05)
    out = fw.step(0.0, sample(0, 0.0))
    raw = paper_force(np.array([0.2, 0.0]), Gains())
    assert np.linalg.norm(raw) > 0.05
    np.testing.assert_allclose(out.f, paper_force(np.array([0.2, 0.0]), Gains(), 0.05), rtol=1e-9)
    assert np.linalg.norm(out.f) == pytest.approx(0.05)
    assert out.saturated and fw.counters.saturated_ticks == 1
    # Below f_max nothing is clipped.
    fw = booted(f_max=1.1 * float(np.linalg.norm(raw)))
    out = fw.step(0.0, sample(0, 0.0))
    np.testing.assert_allclose(out.f, raw, rtol=1e-9)
    assert not out.saturated


TIMEOUT = 0.05  # [s] the watchdog in the boundary tests
INSIDE, OUTSIDE = TIMEOUT * (1 - 0.02), TIMEOUT * (1 + 0.02)


@pytest.mark.parametrize("received", [0.0, 7.3])
def test_watchdog_fires_just_after_its_timeout_and_not_before(received):
    fw = booted(watchdog_timeout=TIMEOUT)
    assert fw.step(received, sample(1, received)).phase is Phase.RUNNING
    out = fw.step(received + INSIDE, sample(1, received))
    assert out.phase is Phase.RUNNING and out.f != (0.0, 0.0) and out.seq == 1
    out = fw.step(received + OUTSIDE, sample(1, received))
    assert out.phase is Phase.FAILSAFE and out.f == (0.0, 0.0) and out.seq == -1
    assert fw.counters.failsafe_entries == 1 and fw.counters.failsafe_ticks == 1


def test_centralized_watchdog_fires_just_after_its_timeout_and_not_before():
    fw = booted(controller="centralized", watchdog_timeout=TIMEOUT)
    cmd = Inputs(command=Command(5, np.array([0.3, 0.4]), 2.0))
    out = fw.step(2.0 + INSIDE, cmd)
    assert out.phase is Phase.RUNNING and out.f == (0.3, 0.4)
    out = fw.step(2.0 + OUTSIDE, cmd)
    assert out.phase is Phase.FAILSAFE and out.f == (0.0, 0.0)


def test_rate_limit_bounds_the_change_per_tick():
    fw = booted(rate_limit=10.0)  # N/s
    fw.step(0.0, Inputs(PlantSample(0, np.zeros(3), np.zeros(3), 0.0)))
    out = fw.step(0.01, sample(1, 0.01))
    assert np.linalg.norm(out.f) == pytest.approx(0.1)  # 10 N/s * 10 ms
    assert out.saturated


def test_calibration_refuses_an_attachment_at_the_centre_of_mass():
    fw = Firmware(AgentConfig("a0", (0.0, 0.0)))
    with pytest.raises(DegenerateFormationError, match="centre of mass"):
        fw.calibrate()
    assert fw.phase is Phase.BOOT


def test_centralized_mode_applies_the_command_with_saturation_and_watchdog():
    fw = booted(controller="centralized", f_max=1.0, watchdog_timeout=0.05)
    cmd = Inputs(command=Command(5, np.array([3.0, 4.0]), 0.0))
    out = fw.step(0.01, cmd)
    np.testing.assert_allclose(out.f, [0.6, 0.8])
    assert out.seq == 5
    assert fw.step(0.1, cmd).phase is Phase.FAILSAFE


@pytest.mark.parametrize(
    "kw", [{"rate": 0.0}, {"f_max": -1.0}, {"watchdog_timeout": 0.0}, {"controller": "x"}]
)
def test_bad_configuration_is_refused(kw):
    with pytest.raises(ValueError):
        AgentConfig("a0", (0.2, 0.0), **kw)


def test_instances_share_nothing():
    a, b = booted(r_i=(0.2, 0.0)), booted(r_i=(0.0, 0.2))
    a.step(0.0, sample(0, 0.0))
    assert b.counters.ticks == 0 and not np.allclose(a.K_i, b.K_i)
