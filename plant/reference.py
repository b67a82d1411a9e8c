"""The in-process reference simulator: the paper's closed loop integrated with scipy.

Two control timings:
- continuous: forces are recomputed from the state at every right-hand-side evaluation, as in
  the paper (Dormand-Prince RK45 by default, DOP853 selectable);
- sampled: the controller runs at a firmware rate and its forces are held constant in the
  object frame until the next sample (zero-order hold), which is how the agent processes run.

Each agent builds its gains from its *measured* attachment point r_hat_i (seeded sensor noise);
the physics applies its force at the *true* r_i. Forces saturate per agent at |f_i| <= f_max.

Three controllers: the paper's decentralized law (10), its centralized benchmark (8), and the
adaptive decentralized law of agent_fw.adaptive (each agent estimates the map T from the
published states and its own signal; sampled control only, since it learns from successive
samples). Sampled control can hold the forces ``delay`` control periods late: the force computed
from sample k then acts on [(k + delay) T, (k + delay + 1) T), zero before.

The horizon is adaptive unless fixed: integration goes on in growing chunks until the state is so
close to the target (|(e, e_dot)| <= SETTLE_THRESHOLD * 1e-3) that ||e|| can no longer leave the
settling band, or until max_horizon. Only then is a settling time trusted: a formation with every
agent on one side of the object can take minutes to settle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from agent_fw.adaptive import AdaptiveBank, AdaptiveParams
from agent_fw.control_law import (
    DegenerateFormationError,
    Gains,
    as_points,
    centralized_pinv,
    decentralized_gains,
    measured_attachment,
    phi,
    saturate,
)
from plant.model import (
    SETTLE_THRESHOLD,
    ObjectParams,
    dynamics,
    initial_state,
    object_error,
    object_error_rate,
    resultant,
    rk4_step,
)

# |(e, e_dot)| past which sampled control stops integrating: the run has diverged, and with the
# object spinning ever faster an adaptive step would only crawl on (the plant process ends a
# run at ||e|| > 1e6; its fixed step does not crawl).
DIVERGED_DEVIATION = 1e3
CONTROLLERS = ("decentralized", "centralized", "adaptive")
INTEGRATORS = ("RK45", "DOP853", "rk4")


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run: where the agents are and how they are controlled."""

    r: np.ndarray  # (N, 2) true attachment points in {O} [m]
    controller: str = "decentralized"
    params: ObjectParams = field(default_factory=ObjectParams)
    gains: Gains = field(default_factory=Gains)
    f_max: float | None = None  # per-agent force limit [N]; None = unlimited
    noise: float = 0.0  # attachment-point measurement noise, std dev per axis [m]
    seed: int = 0
    rate: float | None = None  # control rate [Hz] for sampled control; None = continuous
    adaptive: AdaptiveParams = field(default_factory=AdaptiveParams)  # the adaptive law's
    delay: int = 0  # sampled control: control periods between a sample and its force acting

    def __post_init__(self) -> None:
        object.__setattr__(self, "r", as_points(self.r))
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.f_max is not None and not (np.isfinite(self.f_max) and self.f_max > 0):
            raise ValueError(f"f_max must be a positive finite force, got {self.f_max!r}")
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"noise must be >= 0, got {self.noise!r}")
        if self.rate is not None and not (np.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"rate must be a positive number of Hz, got {self.rate!r}")
        if self.controller == "adaptive" and self.rate is None:
            raise ValueError("the adaptive law learns from successive samples: give a rate")
        if isinstance(self.delay, bool) or not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"delay must be an int >= 0 control periods, got {self.delay!r}")
        if self.delay and self.rate is None:
            raise ValueError("a control delay needs sampled control (give a rate)")

    @property
    def N(self) -> int:
        return int(self.r.shape[0])

    def r_hat(self) -> np.ndarray:
        """Every agent's boot-time measurement of its own attachment point."""
        return np.stack(
            [measured_attachment(r_i, self.noise, self.seed, i) for i, r_i in enumerate(self.r)]
        )


def adaptive_law(scenario: Scenario) -> Callable[[np.ndarray], np.ndarray]:
    """The adaptive law as a sampler: each call is the next control tick's y -> (N, 2) forces.

    Every agent holds its own estimator (agent_fw.adaptive, stepped together as a bank of N), so
    an agent whose force saturates freezes its own estimate, as its firmware does.
    """
    assert scenario.rate is not None
    K = decentralized_gains(scenario.r_hat())  # (N, 2, 3)
    gains, f_max, target = scenario.gains, scenario.f_max, scenario.params.target
    params = scenario.params
    bank = AdaptiveBank(scenario.adaptive, 1.0 / scenario.rate, params.m, params.I, (scenario.N,))

    def forces(y: np.ndarray) -> np.ndarray:
        e, e_dot = object_error(y, target), object_error_rate(y)
        v = bank.step(e, e_dot, phi(e, e_dot, gains))  # (N, 3)
        f = np.einsum("nij,nj->ni", K, v)
        if f_max is not None:
            bank.mark_step_saturated(np.linalg.norm(f, axis=-1) > f_max)
        return saturate(f, f_max)

    return forces


def force_law(scenario: Scenario) -> Callable[[np.ndarray], np.ndarray]:
    """The controller as y -> (N, 2) forces, built once from the measured points r_hat.

    For the adaptive law the callable is stateful: one call per control sample, in order.
    """
    if scenario.controller == "adaptive":
        return adaptive_law(scenario)
    r_hat = scenario.r_hat()
    gains, f_max, target = scenario.gains, scenario.f_max, scenario.params.target
    if scenario.controller == "decentralized":
        K = decentralized_gains(r_hat)  # (N, 2, 3): each agent's K_i, computed once at boot

        def forces(y: np.ndarray) -> np.ndarray:
            return saturate(K @ phi(object_error(y, target), object_error_rate(y), gains), f_max)

    else:
        J_pinv = centralized_pinv(r_hat)
        n = scenario.N

        def forces(y: np.ndarray) -> np.ndarray:
            p = phi(object_error(y, target), object_error_rate(y), gains)
            return saturate((J_pinv @ p).reshape(n, 2), f_max)

    return forces


@dataclass
class SimResult:
    """A closed-loop trajectory and what the paper measures on it."""

    t: np.ndarray  # (K,) time grid [s] (integrator steps / samples)
    y: np.ndarray  # (K, 6) states on the grid
    forces: np.ndarray  # (K, N, 2) forces acting at t (held values for sampled control)
    error_norm: np.ndarray  # (K,) ||e||
    settling_time: float | None  # first time after which ||e|| <= 0.01 to the end; None if not
    converged: bool  # settled and the state reached the target to 1e-3 of the band
    final_error: float  # ||e|| at the end of the horizon
    horizon: float  # [s] how long was integrated
    diverged: bool  # ended past DIVERGED_DEVIATION (where sampled control stops early)
    dense: Callable[[np.ndarray], np.ndarray] = field(repr=False)  # t -> (len(t), 6)

    def summary(self) -> dict[str, object]:
        return {
            "settling_time": self.settling_time,
            "converged": self.converged,
            "final_error": self.final_error,
            "horizon": self.horizon,
            "diverged": self.diverged,
        }


@dataclass
class _Piece:
    t0: float
    t1: float
    evaluate: Callable[[np.ndarray], np.ndarray]  # t (k,) -> y (k, 6)


def _piecewise_dense(pieces: list[_Piece]) -> Callable[[np.ndarray], np.ndarray]:
    starts = np.array([p.t0 for p in pieces])

    def evaluate(t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(pieces) - 1)
        out = np.empty((t.size, 6))
        for k in np.unique(idx):
            mask = idx == k
            out[mask] = pieces[k].evaluate(t[mask])
        return out

    return evaluate


def _hermite(t0: float, t1: float, y0, y1, dy0, dy1) -> Callable[[np.ndarray], np.ndarray]:
    """Cubic Hermite interpolant of one fixed step (dense output for the rk4 integrator)."""
    h = t1 - t0

    def evaluate(t: np.ndarray) -> np.ndarray:
        s = ((t - t0) / h)[:, None]
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        return h00 * y0 + h10 * h * dy0 + h01 * y1 + h11 * h * dy1

    return evaluate


def settling_time(
    t: np.ndarray,
    error_norm: np.ndarray,
    dense: Callable[[np.ndarray], np.ndarray],
    target: tuple[float, float, float],
    threshold: float = SETTLE_THRESHOLD,
) -> float | None:
    """The first time after which ||e|| <= threshold holds to the end of the grid.

    The last grid interval that leaves the band is refined on the dense output (brentq on
    ||e(t)|| - threshold), so the value does not depend on the grid. None if the run ends outside
    the band. Intervals are sub-sampled (8 points) to catch excursions between grid points.
    """
    if not np.all(np.isfinite(error_norm)) or error_norm[-1] > threshold:
        return None
    outside = np.flatnonzero(error_norm > threshold)
    if outside.size == 0:
        return float(t[0])
    j = int(outside[-1])

    def g(tau: float) -> float:
        return float(np.linalg.norm(object_error(dense(np.array([tau]))[0], target))) - threshold

    # The band may also be left between grid points: inside the crossing interval itself (which
    # may hold a crossing, a re-exit and the last crossing) or between later grid points. Only
    # later intervals whose ends are near the band edge can hide such an excursion: sub-sample
    # those and the crossing interval, and take the last one found.
    lo, hi = float(t[j]), float(t[j + 1])
    near = np.flatnonzero(np.maximum(error_norm[j + 1 : -1], error_norm[j + 2 :]) > 0.5 * threshold)
    ks = np.concatenate([[j], j + 1 + near])
    sub = t[ks, None] + (t[ks + 1] - t[ks])[:, None] * np.linspace(0.0, 1.0, 9)[None, :]
    en = np.linalg.norm(object_error(dense(sub.ravel()), target), axis=-1).reshape(sub.shape)
    above = np.argwhere(en[:, :-1] > threshold)
    if above.size:
        row, col = above[-1]
        lo, hi = float(sub[row, col]), float(sub[row, col + 1])
    return float(brentq(g, lo, hi, xtol=1e-12, rtol=1e-14, maxiter=200))


def _deviation(y: np.ndarray, target: tuple[float, float, float]) -> float:
    """|(e, e_dot)|: how far the state is from resting at the target."""
    e, e_dot = object_error(y, target), object_error_rate(y)
    return float(np.sqrt(e @ e + e_dot @ e_dot))


def _diverged(deviation: float) -> bool:
    """The state is a thousand times the formation's own scale away (or not a number)."""
    return not np.isfinite(deviation) or deviation > DIVERGED_DEVIATION


def simulate(
    scenario: Scenario,
    *,
    t_end: float | None = None,
    max_horizon: float = 1200.0,
    method: str | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    physics_dt: float = 1e-3,
    y0: np.ndarray | None = None,
) -> SimResult:
    """Integrate the closed loop of `scenario`.

    t_end fixes the horizon; without it the horizon grows (20 s, then doubling) until the state
    is within SETTLE_THRESHOLD * 1e-3 of the target or max_horizon is reached. Sampled control
    also ends early when |(e, e_dot)| passes DIVERGED_DEVIATION: the horizon is then where it
    did.
    method: "RK45" (default, the paper's Dormand-Prince), "DOP853", or "rk4" (fixed step of
    physics_dt with forces held; sampled control only; what the plant process integrates with).
    """
    method = method or "RK45"
    if method not in INTEGRATORS:
        raise ValueError(f"method must be one of {INTEGRATORS}, got {method!r}")
    if method == "rk4" and scenario.rate is None:
        raise ValueError("the rk4 integrator needs sampled control (give a rate)")
    if t_end is not None and not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive duration, got {t_end!r}")
    forces_of = force_law(scenario)
    params, target = scenario.params, scenario.params.target
    r_true = scenario.r
    y = initial_state() if y0 is None else np.asarray(y0, dtype=float).copy()

    ts: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    fs: list[np.ndarray] = []
    pieces: list[_Piece] = []
    t_now = 0.0
    chunk = t_end if t_end is not None else 20.0
    stop_tol = SETTLE_THRESHOLD * 1e-3
    period = None if scenario.rate is None else 1.0 / scenario.rate
    sample_index = 0
    pending: list[np.ndarray] = []  # forces computed but not yet acting (delay)
    n_sub = None if period is None else max(1, round(period / physics_dt))

    while True:
        t_stop = t_now + chunk
        if t_end is None:
            t_stop = min(t_stop, max_horizon)
        if period is None:
            sol = solve_ivp(
                lambda _t, yy: dynamics(yy, resultant(forces_of(yy), r_true), params),
                (t_now, t_stop),
                y,
                method=method,
                rtol=rtol,
                atol=atol,
                dense_output=True,
            )
            if not sol.success:
                raise RuntimeError(f"integration failed: {sol.message}")
            seg_t, seg_y = sol.t, sol.y.T
            ts.append(seg_t[:-1])
            ys.append(seg_y[:-1])
            fs.append(np.stack([forces_of(yy) for yy in seg_y[:-1]]))
            pieces.append(_Piece(t_now, t_stop, lambda tt, s=sol: s.sol(tt).T))
            y = seg_y[-1]
        else:
            # Zero-order hold: sample k acts on [k T, (k+1) T) with forces fixed in {O}.
            while sample_index * period < t_stop - 1e-12:
                t0 = sample_index * period
                t1 = (sample_index + 1) * period
                f = forces_of(y)
                if scenario.delay:
                    pending.append(f)
                    f = pending.pop(0) if len(pending) > scenario.delay else np.zeros_like(f)
                F = resultant(f, r_true)
                if method == "rk4":
                    h = period / n_sub
                    for _ in range(n_sub):
                        y_next = rk4_step(y, F, h, params)
                        tt = t0 + (_ + 1) * h
                        ta = tt - h
                        ts.append(np.array([ta]))
                        ys.append(y[None])
                        fs.append(f[None])
                        pieces.append(
                            _Piece(
                                ta,
                                tt,
                                _hermite(
                                    ta,
                                    tt,
                                    y,
                                    y_next,
                                    dynamics(y, F, params),
                                    dynamics(y_next, F, params),
                                ),
                            )
                        )
                        y = y_next
                else:
                    sol = solve_ivp(
                        lambda _t, yy, F=F: dynamics(yy, F, params),
                        (t0, t1),
                        y,
                        method=method,
                        rtol=rtol,
                        atol=atol,
                        dense_output=True,
                    )
                    if not sol.success:
                        raise RuntimeError(f"integration failed: {sol.message}")
                    ts.append(sol.t[:-1])
                    ys.append(sol.y.T[:-1])
                    fs.append(np.repeat(f[None], sol.t.size - 1, axis=0))
                    pieces.append(_Piece(t0, t1, lambda tt, s=sol: s.sol(tt).T))
                    y = sol.y[:, -1]
                sample_index += 1
                if _diverged(_deviation(y, target)):
                    break
            t_stop = sample_index * period
        t_now = t_stop
        deviation = _deviation(y, target)
        done = t_end is not None or deviation <= stop_tol or t_now >= max_horizon - 1e-9
        if done or _diverged(deviation):
            break
        chunk *= 2.0

    t = np.concatenate([*ts, [t_now]])
    Y = np.concatenate([*ys, y[None]])
    # The forces acting after the last step (the adaptive law advances one more sample here).
    forces = np.concatenate([*fs, (pending[0] if pending else forces_of(y))[None]])
    error_norm = np.linalg.norm(object_error(Y, target), axis=-1)
    dense = _piecewise_dense(pieces)
    final_error = float(error_norm[-1])
    trusted = t_end is not None or deviation <= stop_tol
    ts_value = settling_time(t, error_norm, dense, target) if trusted else None
    return SimResult(
        t=t,
        y=Y,
        forces=forces,
        error_norm=error_norm,
        settling_time=ts_value,
        converged=bool(deviation <= stop_tol and ts_value is not None),
        final_error=final_error,
        horizon=t_now,
        diverged=_diverged(deviation),  # of the final state, as converged
        dense=dense,
    )


__all__ = [
    "CONTROLLERS",
    "DegenerateFormationError",
    "INTEGRATORS",
    "SETTLE_THRESHOLD",
    "Scenario",
    "SimResult",
    "adaptive_law",
    "force_law",
    "settling_time",
    "simulate",
]
