"""Tests of plant.reference with a fault timeline and a join schedule: each kind's outcome
against a construction of its own (the control law's functions, the firmware, the plant's core
and motor model driven by hand, or a run built without the fault), never against the code
under test; and the reference of a recorded run's scenario."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agent_fw.control_law import local_gain, measured_attachment, phi, saturate
from agent_fw.coordinator import CentralizedLaw
from agent_fw.faults import FaultSpecError, FaultWindow
from agent_fw.firmware import AgentConfig, Command, Firmware, Inputs, PlantSample
from deploy.run_spec import AgentSpec, Join, RunSpec, rim_agents
from plant.actuators import ActuatorModel
from plant.core import ForceSlot, PlantConfig, PlantCore
from plant.model import object_error, object_error_rate, rim_points
from plant.reference import (
    Joiner,
    Scenario,
    calibrated_attachment,
    scenario_from_record,
    simulate,
    simulate_record,
)

FIG3 = (0.0, 90.0, 100.0, 220.0)
R = 0.2
RATE = 100.0
DT = 1.0 / RATE  # one rk4 step per tick: row k of a result is tick k
F_MAX = 0.5
T_END = 2.0
JOINER = Joiner(0.735, "a4", (0.0, -0.2), 4)  # joins between ticks 73 and 74


def plant_tick_times(ticks: int) -> list[float]:
    """The sim times of ticks 0..ticks-1 as the plant's core keeps them."""
    core = PlantCore(PlantConfig(tick_rate=RATE, physics_dt=DT, duration=1e6))
    out = []
    for _ in range(ticks):
        out.append(core.t)
        core.advance_tick(np.zeros(3))
    return out


TICK_TIMES = plant_tick_times(1001)


def tick_time(k: int) -> float:
    return TICK_TIMES[k]


def fig3(**kw) -> Scenario:
    kw = {"r": rim_points(FIG3, R), "rate": RATE, "f_max": F_MAX, "noise": 0.004, "seed": 7} | kw
    return Scenario(**kw)


def run(sc: Scenario, t_end: float = T_END):
    res = simulate(sc, t_end=t_end, method="rk4", physics_dt=DT)
    assert res.t.size == round(t_end * RATE) + 1
    return res


def law(r_hat, y: np.ndarray, sc: Scenario) -> np.ndarray:
    """Agent i's saturated decentralized command at state y, from its own r_hat alone."""
    e, e_dot = object_error(y, sc.params.target), object_error_rate(y)
    return saturate(local_gain(r_hat) @ phi(e, e_dot, sc.gains), sc.f_max)


def window(kind: str, t: float, agent: str = "a2", **kw) -> FaultWindow:
    return FaultWindow(kind, t, (agent,), **kw)


# --- kill and leave ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["kill", "leave"])
@pytest.mark.parametrize("k_off", [50, 51])
def test_a_gone_agent_acts_until_its_time_and_never_from_the_first_tick_at_or_after_it(kind, k_off):
    t_off = tick_time(50)  # exactly on tick 50: gone from 50; a bit later: gone from 51
    if k_off == 51:
        t_off += 0.3 * DT
    res = run(fig3(faults=(window(kind, t_off, "a1"),)))
    f1 = np.linalg.norm(res.forces[:, 1], axis=-1)
    assert np.all(f1[:k_off] > 0)
    assert np.all(res.forces[k_off:, 1] == 0.0)
    assert res.present[k_off - 1, 1] and not res.present[k_off:, 1].any()
    assert res.present[:, [0, 2, 3]].all()


def test_survivors_of_a_kill_compute_what_they_computed_before_it():
    sc = fig3(faults=(window("kill", 0.5, "a1"),))
    res = run(sc)
    r_hat = sc.r_hat()
    for k in (10, 49, 50, 120, 199):
        for i in (0, 2, 3):
            np.testing.assert_allclose(res.forces[k, i], law(r_hat[i], res.y[k], sc), atol=1e-14)


@pytest.mark.parametrize("kind", ["kill", "leave"])
def test_gone_at_zero_equals_a_run_without_that_agent(kind):
    gone = run(fig3(faults=(window(kind, 0.0, "a1"),)))
    r = rim_points(FIG3, R)
    without = run(fig3(r=r[[0, 2, 3]], agent_ids=("a0", "a2", "a3"), indices=(0, 2, 3)))
    np.testing.assert_allclose(gone.y, without.y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(gone.forces[:, [0, 2, 3]], without.forces, rtol=0, atol=1e-12)
    assert np.all(gone.forces[:, 1] == 0.0)
    assert np.abs(gone.y[-1] - run(fig3()).y[-1]).max() > 1e-3  # the agent mattered


# --- join ---------------------------------------------------------------------------------------


def test_a_joiner_acts_from_the_first_tick_at_or_after_its_time():
    res = run(fig3(joins=(JOINER,)))
    assert res.agents == ("a0", "a1", "a2", "a3", "a4")
    first = next(k for k in range(res.t.size) if tick_time(k) >= JOINER.t)
    assert first == 74
    assert np.all(res.forces[:first, 4] == 0.0) and not res.present[:first, 4].any()
    assert np.all(np.linalg.norm(res.forces[first:, 4], axis=-1) > 0)
    r_hat = measured_attachment(JOINER.r_i, 0.004, 7, JOINER.index)
    for k in (first, first + 1, 150):
        np.testing.assert_allclose(res.forces[k, 4], law(r_hat, res.y[k], fig3()), atol=1e-14)


def test_a_join_at_zero_equals_a_run_with_the_agent_from_the_start():
    joined = run(fig3(joins=(Joiner(0.0, "a4", JOINER.r_i, 4),)))
    r = np.vstack([rim_points(FIG3, R), JOINER.r_i])
    whole = run(fig3(r=r, agent_ids=("a0", "a1", "a2", "a3", "a4")))
    np.testing.assert_allclose(joined.y, whole.y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(joined.forces, whole.forces, rtol=0, atol=1e-12)


def test_a_joiners_rate_limiter_starts_fresh_at_its_first_tick():
    rate_limit = 2.0  # [N/s]: 0.02 N per tick
    sc = fig3(joins=(JOINER,), rate_limit=rate_limit)
    res = run(sc)
    r_hat = measured_attachment(JOINER.r_i, 0.004, 7, JOINER.index)
    first = 74
    # The first command goes out whole (nothing to limit against), then each step is limited.
    command = law(r_hat, res.y[first], sc)
    assert np.linalg.norm(command) > 10 * rate_limit * DT
    np.testing.assert_allclose(res.forces[first, 4], command, atol=1e-14)
    steps = np.linalg.norm(np.diff(res.forces[first:, 4], axis=0), axis=-1)
    assert steps.max() <= rate_limit * DT * (1 + 1e-9)
    assert steps.max() >= rate_limit * DT * (1 - 1e-9)


# --- the motors -----------------------------------------------------------------------------


def in_window(res, w: FaultWindow) -> np.ndarray:
    ks = np.arange(res.t.size)
    return np.array([w.t <= tick_time(k) < w.end for k in ks])


def test_a_dead_motor_applies_nothing_while_its_agent_still_commands():
    w = window("motor_dead", 0.3, duration=0.5)
    res = run(fig3(faults=(w,)))
    inside = in_window(res, w)
    assert inside.sum() == 50
    assert np.all(res.forces[inside, 2] == 0.0)
    assert np.all(np.linalg.norm(res.commanded[inside, 2], axis=-1) > 0)
    np.testing.assert_array_equal(res.forces[~inside], res.commanded[~inside])
    assert res.present[:, 2].all()  # still a member


def test_a_stuck_motor_holds_the_force_it_last_applied():
    w = window("motor_stuck", 0.3, duration=0.5)
    res = run(fig3(faults=(w,)))
    inside = in_window(res, w)
    k0 = int(np.flatnonzero(inside)[0])
    held = res.forces[k0 - 1, 2]
    assert np.all(res.forces[inside, 2] == held)
    assert np.abs(res.commanded[inside, 2] - held).max() > 1e-3  # the command moved on
    np.testing.assert_array_equal(res.forces[~inside], res.commanded[~inside])


def test_a_motor_stuck_from_the_start_applies_nothing():
    res = run(fig3(faults=(window("motor_stuck", 0.0, duration=0.2),)))
    assert np.all(res.forces[:20, 2] == 0.0)
    assert np.all(np.linalg.norm(res.forces[20:40, 2], axis=-1) > 0)


def test_an_inverted_motor_pushes_against_the_clamped_command():
    w = window("motor_inverted", 0.0, duration=0.4)
    res = run(fig3(faults=(w,)))
    inside = in_window(res, w)
    r_hat = fig3().r_hat()[2]
    command = np.array([law(r_hat, y, fig3()) for y in res.y[:40]])
    np.testing.assert_allclose(res.commanded[:40, 2], command, atol=1e-14)
    assert np.linalg.norm(command[0]) == pytest.approx(F_MAX)  # the clamp is active
    np.testing.assert_array_equal(res.forces[inside, 2], -res.commanded[inside, 2])
    np.testing.assert_array_equal(res.forces[~inside], res.commanded[~inside])


def test_a_weak_motor_clamps_at_its_share_of_f_max():
    share = 0.4
    w = window("motor_weak", 4.0, duration=2.0, share=share)  # where the commands come down
    res = run(fig3(faults=(w,)), t_end=7.0)
    inside = in_window(res, w)
    applied, commanded = res.forces[inside, 2], res.commanded[inside, 2]
    cap = share * F_MAX
    over = np.linalg.norm(commanded, axis=-1) > cap
    assert over.sum() > 10 and (~over).sum() > 10  # both sides of the weakened rating
    np.testing.assert_allclose(np.linalg.norm(applied[over], axis=-1), cap, rtol=1e-12)
    unit = commanded[over] / np.linalg.norm(commanded[over], axis=-1, keepdims=True)
    np.testing.assert_allclose(applied[over], cap * unit, atol=1e-14)
    np.testing.assert_array_equal(applied[~over], commanded[~over])


def test_motor_weak_needs_a_rating():
    with pytest.raises(FaultSpecError, match="f_max"):
        fig3(f_max=None, faults=(window("motor_weak", 0.0, share=0.5),))


# --- calibration bias --------------------------------------------------------------------------


OFFSET = (0.03, -0.02)


def test_calibration_bias_is_the_noisy_measurement_plus_its_offset_as_the_firmware_measures():
    bias = window("calibration_bias", 0.0, offset=OFFSET)
    r_2 = tuple(rim_points(FIG3, R)[2])
    expected = measured_attachment(r_2, 0.004, 7, 2) + np.asarray(OFFSET)
    got = calibrated_attachment("a2", r_2, 0.004, 7, 2, (bias,))
    np.testing.assert_array_equal(got, expected)
    fw = Firmware(AgentConfig("a2", r_2, noise=0.004, seed=7, index=2, faults=(bias,)))
    np.testing.assert_array_equal(fw.calibrate(), got)


def test_a_biased_agent_commands_from_its_shifted_r_hat():
    sc = fig3(faults=(window("calibration_bias", 0.0, offset=OFFSET),))
    res = run(sc)
    r_hat = sc.r_hat()
    shifted = measured_attachment(sc.r[2], 0.004, 7, 2) + np.asarray(OFFSET)
    for k in (0, 30, 100, 199):
        np.testing.assert_allclose(res.forces[k, 2], law(shifted, res.y[k], sc), atol=1e-14)
        np.testing.assert_allclose(res.forces[k, 0], law(r_hat[0], res.y[k], sc), atol=1e-14)
    assert np.abs(res.y[-1] - run(fig3()).y[-1]).max() > 1e-4  # it changed the motion


# --- the whole timeline against the firmware and the plant's core driven by hand -----------


def lockstep_by_hand(sc: Scenario, ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """Firmware instances, the centralized coordinator's law, the plant's motor model and core,
    stepped as the lockstep barrier steps them: (states (ticks + 1, 6), applied (ticks, M, 2))."""
    ids = [*sc.agent_ids, *(j.agent_id for j in sc.joins)]
    r_true = {a: tuple(map(float, r)) for a, r in zip(sc.agent_ids, sc.r, strict=True)}
    r_true |= {j.agent_id: j.r_i for j in sc.joins}
    index = dict(zip(sc.agent_ids, sc.indices, strict=True)) | {
        j.agent_id: j.index for j in sc.joins
    }
    joins_at = {a: 0.0 for a in sc.agent_ids} | {j.agent_id: j.t for j in sc.joins}
    firmware = {}
    coordinator = CentralizedLaw(sc.gains)
    for a in ids:
        fw = Firmware(
            AgentConfig(
                a,
                r_true[a],
                rate=sc.rate,
                gains=sc.gains,
                f_max=sc.f_max,
                rate_limit=sc.rate_limit,
                noise=sc.noise,
                seed=sc.seed,
                index=index[a],
                controller=sc.controller,
                mass=sc.params.m,
                inertia=sc.params.I,
                faults=tuple(w for w in sc.faults if w.hits(a) and w.where == "sensing"),
            )
        )
        coordinator.set_attachment(a, fw.calibrate())
        firmware[a] = fw
    motors = ActuatorModel(sc.faults)
    core = PlantCore(PlantConfig(params=sc.params, tick_rate=sc.rate, physics_dt=DT, duration=1e6))
    states, applied = [core.y], np.zeros((ticks, len(ids), 2))
    gone: set[str] = set()
    members: set[str] = set()
    for k in range(ticks):
        t = core.t
        for w in sc.faults:
            if w.kind in ("kill", "leave") and w.t <= t:
                gone.update(w.agents)
        now = {a for a in ids if joins_at[a] <= t and a not in gone}
        if now != members:
            members = now
            for a in ids:
                coordinator.set_present(a, a in members)
            coordinator.rebuild()
        e, e_dot = core.error()
        e, e_dot = tuple(e.tolist()), tuple(e_dot.tolist())
        commands = coordinator.forces(e, e_dot)
        slots = {}
        for a in sorted(members):
            command = None
            if sc.controller == "centralized":
                if a not in commands:
                    continue
                command = Command(k, commands[a], t)
            out = firmware[a].step(t, Inputs(PlantSample(k, e, e_dot, t), command))
            f, _ = motors.apply(a, out.f, sc.f_max, t)
            applied[k, ids.index(a)] = f
            slots[a] = ForceSlot(f, r_true[a], k, 0.0)
        core.set_forces(slots)
        core.advance_tick(core.resultant(only_seq=k))
        states.append(core.y)
    return np.array(states), applied


TIMELINE = (
    FaultWindow("calibration_bias", 0.0, ("a3",), offset=OFFSET),
    FaultWindow("motor_inverted", 0.1, ("a0",), duration=0.15),
    FaultWindow("motor_weak", 0.2, ("a2",), duration=0.6, share=0.3),
    FaultWindow("motor_weak", 0.8, ("a4", "a2"), duration=0.3, share=0.5),
    FaultWindow("motor_stuck", 0.35, ("a3",), duration=0.2),
    FaultWindow("kill", 0.505, ("a1",)),
    FaultWindow("motor_dead", 0.9, ("a4",), duration=0.1),
    FaultWindow("leave", 1.2, ("a0",)),
)


@pytest.mark.parametrize("controller", ["decentralized", "centralized", "adaptive"])
def test_a_faulted_run_is_the_firmware_and_the_plant_stepped_in_lockstep(controller):
    sc = fig3(controller=controller, faults=TIMELINE, joins=(JOINER,), rate_limit=20.0)
    res = run(sc)
    ticks = res.t.size - 1
    states, applied = lockstep_by_hand(sc, ticks)
    np.testing.assert_allclose(res.y, states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.forces[:ticks], applied, rtol=0, atol=1e-12)
    assert np.abs(res.y[-1] - run(fig3(controller=controller)).y[-1]).max() > 1e-3


def test_a_faulted_run_repeats_to_the_bit():
    sc = fig3(faults=TIMELINE, joins=(JOINER,), rate_limit=20.0)
    a, b = run(sc), run(sc)
    for name in ("t", "y", "forces", "commanded", "present"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


# --- refusals -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"faults": (FaultWindow("sensor_noise", 0.0, ("a0",), sigma=0.1),)}, "models"),
        ({"faults": (window("kill", 1.0, "a9"),)}, "a9"),
        ({"rate": None, "faults": (window("kill", 1.0),)}, "rate"),
        ({"delay": 1, "joins": (JOINER,)}, "delay"),
        ({"joins": (Joiner(1.0, "a1", (0.1, 0.1), 9),)}, "differ"),
        ({"agent_ids": ("a0", "a1")}, "one entry per row"),
    ],
)
def test_a_timeline_the_reference_cannot_run_is_refused(kw, message):
    with pytest.raises(ValueError, match=message):
        fig3(**kw)


# --- the scenario a run records ---------------------------------------------------------------


def recorded(tmp_path: Path) -> dict:
    spec = RunSpec(
        run="faulted",
        agents=rim_agents(list(FIG3), R),
        out_dir=tmp_path,
        clock="lockstep",
        rate=RATE,
        f_max=F_MAX,
        noise=0.004,
        seed=7,
        rate_limit=20.0,
        kp=8.0,
        kd=4.0,
        mass=1.5,
        inertia=0.7,
        target=(0.5, -0.4, 0.8),
        faults=TIMELINE,
        joins=(Join(JOINER.t, AgentSpec(JOINER.agent_id, JOINER.r_i, JOINER.index)),),
        duration=3.0,
    )
    return spec.to_dict() | {"physics_dt": DT}


def test_scenario_from_record_reads_every_field_of_the_run(tmp_path):
    d = recorded(tmp_path)
    d["agents"] = d["agents"][::-1]  # the index orders them, not the list
    sc = scenario_from_record(d)
    assert sc.columns == ("a0", "a1", "a2", "a3", "a4")
    assert sc.indices == (0, 1, 2, 3)
    np.testing.assert_array_equal(sc.r, rim_points(FIG3, R))
    assert sc.faults == TIMELINE and sc.joins == (JOINER,)
    assert (sc.gains.K_p, sc.gains.K_d) == (8.0, 4.0)
    assert (sc.params.m, sc.params.I, sc.params.R) == (1.5, 0.7, R)
    assert sc.params.target == (0.5, -0.4, 0.8)
    assert (sc.rate, sc.f_max, sc.rate_limit, sc.noise, sc.seed) == (RATE, F_MAX, 20.0, 0.004, 7)
    assert sc.controller == "decentralized"


def test_simulate_record_is_the_rk4_reference_of_the_recorded_scenario(tmp_path):
    d = recorded(tmp_path)
    res = simulate_record(d, t_end=1.0)
    states, applied = lockstep_by_hand(scenario_from_record(d), 100)
    np.testing.assert_allclose(res.y, states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.forces[:100], applied, rtol=0, atol=1e-12)
