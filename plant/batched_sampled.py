"""Batched sampled control: many formations' firmware-rate closed loops advanced together.

plant.batched integrates continuous control; the adaptive law (agent_fw.adaptive) learns from
successive samples and exists only sampled. This engine runs B members of
plant.reference.Scenario with a control rate, each with its own controller (decentralized,
centralized or adaptive), gains, target, noise, f_max and control delay, as
plant.reference.simulate(..., method="rk4") does one at a time: forces computed from the state
at t_k = k / rate from the measured points r_hat, saturated per agent, held in the object frame
for the period (delayed ``delay`` periods, zero before), the resultant taken at the true points
and integrated with the plant's RK4 at physics_dt. Every array has a leading batch axis; agents
are padded to the batch's largest N with zero-gain dummies, which apply no force and are never
saturated. The adaptive law's estimators are one agent_fw.adaptive.AdaptiveBank of shape
(B, n_max), so an agent whose force saturates freezes its own estimate, as in the reference;
without a force limit every agent of a member sees the same data and holds the same estimate,
and the bank is (B, 1). It holds the adaptive members only.

Equal to the reference up to rounding (a batch's numpy paths against the reference's
plain-float physics step; tests/test_batched_sampled.py). The horizon is fixed (t_end); a member
whose |(e, e_dot)| passes plant.reference.DIVERGED_DEVIATION stops there (NaN after), as the
reference stops integrating it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent_fw.adaptive import AdaptiveBank
from agent_fw.control_law import centralized_pinv, decentralized_gains
from plant.model import SETTLE_THRESHOLD, ObjectParams, dynamics, object_error, resultant
from plant.reference import DIVERGED_DEVIATION, Scenario, settling_time


@dataclass
class SampledResult:
    """One member: its states on the physics grid and what the reference measures on them."""

    scenario: Scenario
    t: np.ndarray  # (K,) physics grid [s], 0 .. horizon
    y: np.ndarray  # (K, 6) states; NaN after a divergence
    F: np.ndarray  # (ticks, 3) the resultant held over each control period
    error_norm: np.ndarray  # (K,) ||e||
    settling_time: float | None  # first time after which ||e|| <= 0.01 to the end; None if not
    diverged: bool  # stopped past DIVERGED_DEVIATION
    final_error: float  # ||e|| at the horizon (inf if diverged)

    @property
    def horizon(self) -> float:
        return float(self.t[-1])


def _per_agent_gains(s: Scenario) -> np.ndarray:
    """(N, 2, 3): each agent's map from its signal to its force, from the measured r_hat."""
    r_hat = s.r_hat()
    if s.controller == "centralized":
        return centralized_pinv(r_hat).reshape(s.N, 2, 3)  # rows of J+ (eq. 8)
    return decentralized_gains(r_hat)  # K_i (eq. 16), also the adaptive law's


def _check(scenarios: Sequence[Scenario], t_end: float, physics_dt: float) -> None:
    if not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive duration, got {t_end!r}")
    if not (np.isfinite(physics_dt) and physics_dt > 0):
        raise ValueError(f"physics_dt must be a positive step, got {physics_dt!r}")
    for i, s in enumerate(scenarios):
        if s.rate is None:
            raise ValueError(f"scenario {i}: sampled control needs a rate (plant.batched: none)")
        if s.timed:
            raise ValueError(
                f"scenario {i}: faults, joins and rate limits are modelled agent by agent: "
                "use plant.reference.simulate"
            )


def simulate_sampled_batch(
    scenarios: Sequence[Scenario], *, t_end: float, physics_dt: float = 1e-3
) -> list[SampledResult]:
    """Integrate many sampled closed loops at once, to the fixed horizon t_end.

    Members are grouped by (m, I, rate, delay) and each group advances together; results come
    back in the order given.
    """
    scenarios = list(scenarios)
    _check(scenarios, t_end, physics_dt)
    groups: dict[tuple[float, float, float, int], list[int]] = {}
    for i, s in enumerate(scenarios):
        key = (s.params.m, s.params.I, float(s.rate), s.delay)  # type: ignore[arg-type]
        groups.setdefault(key, []).append(i)
    out: list[SampledResult | None] = [None] * len(scenarios)
    for members in groups.values():
        results = _run_group([scenarios[i] for i in members], t_end, physics_dt)
        for i, res in zip(members, results, strict=True):
            out[i] = res
    return [r for r in out if r is not None]


def _run_group(members: list[Scenario], t_end: float, physics_dt: float) -> list[SampledResult]:
    first = members[0]
    params = ObjectParams(m=first.params.m, I=first.params.I, R=first.params.R)
    assert first.rate is not None
    period = 1.0 / first.rate
    n_sub = max(1, round(period / physics_dt))
    h = period / n_sub
    ticks = int(np.ceil(t_end / period - 1e-12))
    B, n_max = len(members), max(s.N for s in members)
    G = np.zeros((B, n_max, 2, 3))
    r = np.zeros((B, n_max, 2))
    for b, s in enumerate(members):
        G[b, : s.N] = _per_agent_gains(s)
        r[b, : s.N] = s.r
    K_p = np.array([[s.gains.K_p] for s in members])
    K_d = np.array([[s.gains.K_d] for s in members])
    target = np.array([s.params.target for s in members], dtype=float)
    f_max = np.array([np.inf if s.f_max is None else s.f_max for s in members])[:, None, None]
    limited = np.isfinite(f_max[:, 0, 0])
    adaptive = np.array([s.controller == "adaptive" for s in members])
    bank = None
    if np.any(adaptive):
        a = first.adaptive
        if any(s.adaptive != a for s in members if s.controller == "adaptive"):
            raise ValueError("the adaptive members of a batch must share AdaptiveParams")
        width = n_max if np.any(limited & adaptive) else 1
        rows = np.flatnonzero(adaptive)  # the bank holds the adaptive members only
        bank = AdaptiveBank(
            a, period, params.m, params.I, (rows.size, width),
            K_p=K_p[rows][:, :, None], K_d=K_d[rows][:, :, None],
        )  # fmt: skip
    delay = first.delay

    Y = np.zeros((B, ticks * n_sub + 1, 6))
    F_held = np.zeros((B, ticks, 3))
    y = np.zeros((B, 6))
    alive = np.ones(B, dtype=bool)
    pending: list[np.ndarray] = []
    for k in range(ticks):
        e = object_error(y, target)
        e_dot = -y[:, 3:6]
        p = K_p * e + K_d * e_dot  # phi (eq. 7), each member's own gains
        signal = np.broadcast_to(p[:, None, :], (B, n_max, 3))
        if bank is not None:
            w = bank.batch[1]
            pa = np.broadcast_to(p[rows, None, :], (rows.size, w, 3))
            v = bank.step(e[rows, None, :], e_dot[rows, None, :], pa)
            signal = signal.copy()
            signal[rows] = np.broadcast_to(v, (rows.size, n_max, 3))
        f = np.einsum("bnij,bnj->bni", G, signal)
        norm = np.linalg.norm(f, axis=-1, keepdims=True)
        clipped = norm > f_max
        f = f * np.where(clipped, f_max / np.where(norm > 0, norm, 1.0), 1.0)
        if bank is not None and np.any(limited & adaptive):
            bank.mark_step_saturated(clipped[rows, :, 0])
        if delay:
            pending.append(f)
            f = pending.pop(0) if len(pending) > delay else np.zeros_like(f)
        F = resultant(f, r)
        F_held[:, k] = F
        for j in range(n_sub):
            Y[:, k * n_sub + j] = y
            k1 = dynamics(y, F, params)
            k2 = dynamics(y + 0.5 * h * k1, F, params)
            k3 = dynamics(y + 0.5 * h * k2, F, params)
            k4 = dynamics(y + h * k3, F, params)
            y = np.where(alive[:, None], y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), np.nan)
        dev = np.sqrt(np.sum(object_error(y, target) ** 2 + y[:, 3:6] ** 2, axis=-1))
        alive &= np.isfinite(dev) & (dev <= DIVERGED_DEVIATION)
        y = np.where(alive[:, None], y, np.nan)
    Y[:, -1] = y
    t = np.arange(ticks * n_sub + 1) * h
    results = []
    for b, s in enumerate(members):
        en = np.linalg.norm(object_error(Y[b], s.params.target), axis=-1)
        dead = not alive[b]
        ts = None
        if not dead:
            ts = settling_time(t, en, _dense(t, Y[b], F_held[b], n_sub, params), s.params.target)
        results.append(
            SampledResult(
                scenario=s,
                t=t,
                y=Y[b],
                F=F_held[b],
                error_norm=en,
                settling_time=ts,
                diverged=dead,
                final_error=float("inf") if dead else float(en[-1]),
            )
        )
    return results


def _dense(t: np.ndarray, Y: np.ndarray, F: np.ndarray, n_sub: int, params: ObjectParams):
    """t -> (len(t), 6): the cubic Hermite interpolant of each physics step, as the
    reference's dense output for its rk4 integrator (the slope at both ends from the step's
    held resultant)."""
    h = t[1] - t[0]
    last = len(t) - 2

    def evaluate(tau: np.ndarray) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(tau, dtype=float))
        i = np.clip(np.floor(tau / h + 1e-12).astype(int), 0, last)
        Fi = F[i // n_sub]
        y0, y1 = Y[i], Y[i + 1]
        d0, d1 = dynamics(y0, Fi, params), dynamics(y1, Fi, params)
        s = ((tau - t[i]) / h)[:, None]
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        return h00 * y0 + h10 * h * d0 + h01 * y1 + h11 * h * d1

    return evaluate


__all__ = ["SETTLE_THRESHOLD", "SampledResult", "simulate_sampled_batch"]
