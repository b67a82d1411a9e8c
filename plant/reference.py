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

A run's fault timeline and join schedule (``faults``, ``joins``; sampled control only) make the
reference a lockstep run over the bus without the bus: each agent is then modelled one by one as
its firmware computes (agent_fw/firmware.py: boot-time r_hat_i with its calibration_bias,
the law in plain floats, its saturation and rate limit) and every command acts through the
plant's motor model (plant.actuators.ActuatorModel), at the sim time t_k = k / rate of its
tick. An agent killed or leaving at t answers no tick with t_k >= t; one joining at t answers
from the first such tick, its firmware fresh; both as FaultWindow.active compares times
(``t <= t_k``). The forces of such a run are summed in agent-id order, as the plant does.

The horizon is adaptive unless fixed: integration goes on in growing chunks until the state is so
close to the target (|(e, e_dot)| <= SETTLE_THRESHOLD * 1e-3) that ||e|| can no longer leave the
settling band, or until max_horizon. Only then is a settling time trusted: a formation with every
agent on one side of the object can take minutes to settle.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from agent_fw.adaptive import AdaptiveBank, AdaptiveParams
from agent_fw.control_law import (
    Actuator,
    DegenerateFormationError,
    Gains,
    as_points,
    centralized_pinv,
    decentralized_force_floats,
    decentralized_gains,
    local_gain,
    measured_attachment,
    phi,
    saturate,
)
from agent_fw.faults import FaultWindow
from plant.actuators import ActuatorModel, check_ratings
from plant.model import (
    SETTLE_THRESHOLD,
    ObjectParams,
    dynamics,
    initial_state,
    object_error,
    object_error_rate,
    resultant,
    resultant_floats,
    rk4_step,
)

# |(e, e_dot)| past which sampled control stops integrating: the run has diverged, and with the
# object spinning ever faster an adaptive step would only crawl on (the plant process ends a
# run at ||e|| > 1e6; its fixed step does not crawl).
DIVERGED_DEVIATION = 1e3
CONTROLLERS = ("decentralized", "centralized", "adaptive")
INTEGRATORS = ("RK45", "DOP853", "rk4")


# The fault kinds the reference models (agent_fw/faults.py); any other is refused.
REFERENCE_FAULTS = (
    "kill",
    "leave",
    "motor_dead",
    "motor_stuck",
    "motor_weak",
    "motor_inverted",
    "calibration_bias",
)
GONE = ("kill", "leave")  # an agent hit by one answers no tick from its time on


@dataclass(frozen=True)
class Joiner:
    """An agent that joins at sim time t (deploy.run_spec.Join): r_i true, index its noise."""

    t: float
    agent_id: str
    r_i: tuple[float, float]
    index: int

    def __post_init__(self) -> None:
        if not (isinstance(self.t, int | float) and math.isfinite(self.t) and self.t >= 0):
            raise ValueError(f"a join's time must be a finite t >= 0 s, got {self.t!r}")
        object.__setattr__(self, "t", float(self.t))
        r = as_points(self.r_i, "r_i")
        if r.shape[0] != 1:
            raise ValueError(f"r_i must be one (x, y) point, got {self.r_i!r}")
        object.__setattr__(self, "r_i", (float(r[0, 0]), float(r[0, 1])))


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
    # The run's agents by name, and their noise streams (default a0.., 0..N-1, as r's rows).
    agent_ids: tuple[str, ...] = ()
    indices: tuple[int, ...] = ()
    rate_limit: float | None = None  # each agent's max |df_i/dt| [N/s]; None = unlimited
    faults: tuple[FaultWindow, ...] = ()  # the run's fault timeline (REFERENCE_FAULTS)
    joins: tuple[Joiner, ...] = ()  # agents that join later, in the order given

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
        self._check_agents()
        self._check_timeline()

    def _check_agents(self) -> None:
        n = self.N
        ids = tuple(self.agent_ids) or tuple(f"a{i}" for i in range(n))
        indices = tuple(self.indices) or tuple(range(n))
        object.__setattr__(self, "agent_ids", ids)
        object.__setattr__(self, "indices", indices)
        object.__setattr__(self, "joins", tuple(self.joins))
        if len(ids) != n or len(indices) != n:
            raise ValueError(
                f"agent_ids and indices need one entry per row of r ({n}), got "
                f"{len(ids)} and {len(indices)}"
            )
        for i in indices:
            if isinstance(i, bool) or not isinstance(i, int | np.integer):
                raise ValueError(f"indices are noise streams, ints, got {i!r}")
        for j in self.joins:
            if not isinstance(j, Joiner):
                raise ValueError(f"joins hold Joiners, got {j!r}")
        columns = self.columns
        for a in columns:
            if not isinstance(a, str) or not a:
                raise ValueError(f"agent ids must be non-empty strings, got {a!r}")
        if len(set(columns)) != len(columns):
            raise ValueError(f"agent ids must differ, got {list(columns)}")

    def _check_timeline(self) -> None:
        object.__setattr__(self, "faults", tuple(self.faults))
        if self.rate_limit is not None and not (
            np.isfinite(self.rate_limit) and self.rate_limit > 0
        ):
            raise ValueError(f"rate_limit must be a positive N/s, got {self.rate_limit!r}")
        columns = set(self.columns)
        for w in self.faults:
            if not isinstance(w, FaultWindow):
                raise ValueError(f"faults hold agent_fw.faults.FaultWindows, got {w!r}")
            if w.kind not in REFERENCE_FAULTS:
                raise ValueError(
                    f"the reference models the fault kinds {', '.join(REFERENCE_FAULTS)}; "
                    f"got {w.kind!r}"
                )
            unknown = [a for a in w.agents if a not in columns]
            if unknown:
                raise ValueError(
                    f"fault {w.kind} hits {', '.join(unknown)}, not an agent of the run "
                    f"(its agents: {', '.join(self.columns)})"
                )
        check_ratings(self.faults, self.f_max)
        if self.timed:
            if self.rate is None:
                raise ValueError(
                    "faults, joins and a rate limit act tick by tick: give a rate (sampled control)"
                )
            if self.delay:
                raise ValueError("faults, joins and a rate limit take no control delay")

    @property
    def N(self) -> int:
        return int(self.r.shape[0])

    @property
    def columns(self) -> tuple[str, ...]:
        """Every agent of the run: the starting ones as r's rows, then the joiners."""
        return (*self.agent_ids, *(j.agent_id for j in self.joins))

    @property
    def timed(self) -> bool:
        """Whether the agents are modelled one by one, tick by tick (see the module docstring):
        a fault timeline, a join schedule or a rate limit."""
        return bool(self.faults or self.joins) or self.rate_limit is not None

    def r_hat(self) -> np.ndarray:
        """Every starting agent's boot-time measurement of its own attachment point (without
        calibration_bias: see calibrated_attachment)."""
        return np.stack(
            [
                measured_attachment(r_i, self.noise, self.seed, i)
                for i, r_i in zip(self.indices, self.r, strict=True)
            ]
        )


def calibrated_attachment(
    agent_id: str,
    r_i: object,
    noise: float,
    seed: int,
    index: int,
    faults: Sequence[FaultWindow] = (),
) -> np.ndarray:
    """An agent's r_hat_i as its firmware's boot calibration measures it: the noisy measurement
    plus the offset of each calibration_bias fault on the agent, in the timeline's order
    (agent_fw.firmware.Firmware.calibrate)."""
    r_hat = measured_attachment(r_i, noise, seed, index)
    for fault in faults:
        if fault.kind == "calibration_bias" and fault.hits(agent_id):
            r_hat = r_hat + np.asarray(fault.offset, dtype=float)
    return r_hat


def adaptive_law(scenario: Scenario) -> Callable[[np.ndarray], np.ndarray]:
    """The adaptive law as a sampler: each call is the next control tick's y -> (N, 2) forces.

    Every agent holds its own estimator (agent_fw.adaptive, stepped together as a bank of N), so
    an agent whose force saturates freezes its own estimate, as its firmware does.
    """
    assert scenario.rate is not None
    K = decentralized_gains(scenario.r_hat())  # (N, 2, 3)
    gains, f_max, target = scenario.gains, scenario.f_max, scenario.params.target
    params = scenario.params
    bank = AdaptiveBank(
        scenario.adaptive, 1.0 / scenario.rate, params.m, params.I, (scenario.N,),
        K_p=gains.K_p, K_d=gains.K_d,
    )  # fmt: skip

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
    A scenario with a timeline (Scenario.timed) has no such law: its agents come and go, each
    with its own firmware (simulate models them one by one).
    """
    if scenario.timed:
        raise ValueError(
            "a scenario with faults, joins or a rate limit has no one force law: simulate it"
        )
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


Vec2 = tuple[float, float]


@dataclass
class _Agent:
    """One agent of a timed run as its firmware and the plant see it."""

    agent_id: str
    r_i: Vec2  # true mounting point: where the plant applies its force
    r_hat: np.ndarray  # boot-time calibration (calibrated_attachment)
    K_rows: tuple[tuple[float, float, float], tuple[float, float, float]] | None
    joins_at: float  # [s] sim time from which it answers (0: from the start)
    gone_at: float  # [s] sim time of its first kill or leave (inf: none)
    actuator: Actuator  # the firmware's saturation and rate limit, fresh at its first tick
    estimator: AdaptiveBank | None = None
    started: bool = False

    def member(self, t_k: float) -> bool:
        """Whether the agent answers the tick at sim time t_k (FaultWindow.active's compare)."""
        return self.joins_at <= t_k and not self.gone_at <= t_k


class _Swarm:
    """The agents of a timed run (Scenario.timed), tick by tick, with the plant's motors.

    ``tick(k, t_k, y)`` is one lockstep tick: every member's firmware computes its command from
    the state y at t_k, the plant's ActuatorModel applies it at t_k. Returns (applied,
    commanded, present) per column of Scenario.columns (zero forces where absent) and the
    resultant of the applied forces, summed in agent-id order at the true points.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        faults = scenario.faults
        starting = [
            (a, r_i, i, 0.0)
            for a, r_i, i in zip(scenario.agent_ids, scenario.r, scenario.indices, strict=True)
        ]
        joining = [(j.agent_id, j.r_i, j.index, j.t) for j in scenario.joins]
        self.agents: list[_Agent] = []
        for agent_id, r_i, index, joins_at in starting + joining:
            r_hat = calibrated_attachment(
                agent_id, r_i, scenario.noise, scenario.seed, index, faults
            )
            K_rows = None
            if scenario.controller != "centralized":
                (k0, k1) = local_gain(r_hat).tolist()  # rows 1-2 of J_i+, computed at boot
                K_rows = ((k0[0], k0[1], k0[2]), (k1[0], k1[1], k1[2]))
            gone = [w.t for w in faults if w.kind in GONE and w.hits(agent_id)]
            self.agents.append(
                _Agent(
                    agent_id,
                    (float(r_i[0]), float(r_i[1])),
                    r_hat,
                    K_rows,
                    joins_at,
                    min(gone, default=math.inf),
                    Actuator(scenario.f_max, scenario.rate_limit),
                )
            )
        self.by_id = sorted(range(len(self.agents)), key=lambda c: self.agents[c].agent_id)
        self.motors = ActuatorModel(faults)
        self._pinv: tuple[tuple[str, ...], np.ndarray | None] | None = None

    def _coordinator(self, members: list[int]) -> np.ndarray | None:
        """J+ over the present agents in agent-id order, rebuilt when they change
        (agent_fw.coordinator.CentralizedLaw); None with fewer than two or a degenerate J."""
        ids = tuple(self.agents[c].agent_id for c in members)
        if self._pinv is None or self._pinv[0] != ids:
            try:
                J_pinv = (
                    centralized_pinv(np.stack([self.agents[c].r_hat for c in members]))
                    if len(members) >= 2
                    else None
                )
            except DegenerateFormationError:
                J_pinv = None
            self._pinv = (ids, J_pinv)
        return self._pinv[1]

    def _commands(self, members: list[int], k: int, t_k: float, y: np.ndarray) -> dict[int, Vec2]:
        """Each member's firmware output for tick k (members in agent-id order)."""
        sc = self.scenario
        gains = sc.gains
        # The state as the plant's message carries it: plain floats.
        e = tuple(object_error(y, sc.params.target).tolist())
        e_dot = tuple(object_error_rate(y).tolist())
        out: dict[int, Vec2] = {}
        if sc.controller == "centralized":
            J_pinv = self._coordinator(members)
            if J_pinv is None:
                return out  # no command: the firmware has nothing to answer with
            f_all = (J_pinv @ phi(np.asarray(e), np.asarray(e_dot), gains)).reshape(-1, 2)
            for c, f in zip(members, f_all, strict=True):
                f_cmd = (float(f[0]), float(f[1]))
                out[c] = self.agents[c].actuator.apply(t_k, f_cmd)[0]
            return out
        for c in members:
            agent = self.agents[c]
            assert agent.K_rows is not None
            if sc.controller == "adaptive":
                if not agent.started:
                    p = sc.params
                    agent.estimator = AdaptiveBank(
                        sc.adaptive, 1.0 / sc.rate, p.m, p.I, K_p=gains.K_p, K_d=gains.K_d
                    )
                bank = agent.estimator
                assert bank is not None
                bank.observe(k, e, e_dot)
                v = bank.command(k, phi(e, e_dot, gains))
                (a, b, cc), (d, g, h) = agent.K_rows
                v0, v1, v2 = float(v[0]), float(v[1]), float(v[2])
                f_cmd = (a * v0 + b * v1 + cc * v2, d * v0 + g * v1 + h * v2)
            else:
                f_cmd = decentralized_force_floats(agent.K_rows, e, e_dot, gains)
            agent.started = True
            f, saturated = agent.actuator.apply(t_k, f_cmd)
            if saturated and agent.estimator is not None:
                agent.estimator.mark_saturated(k)
            out[c] = f
        return out

    def tick(
        self, k: int, t_k: float, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(applied (M, 2), commanded (M, 2), present (M,), resultant (3,)) of tick k."""
        m = len(self.agents)
        applied, commanded = np.zeros((m, 2)), np.zeros((m, 2))
        present = np.zeros(m, dtype=bool)
        members = [c for c in self.by_id if self.agents[c].member(t_k)]
        present[members] = True
        commands = self._commands(members, k, t_k, y)
        f_max, fs, rs = self.scenario.f_max, [], []
        for c in members:  # agent-id order, as the plant applies and sums them
            if c not in commands:
                continue  # no answer: nothing acts
            commanded[c] = commands[c]
            f, _ = self.motors.apply(self.agents[c].agent_id, commands[c], f_max, t_k)
            applied[c] = f
            fs.append(f)
            rs.append(self.agents[c].r_i)
        return applied, commanded, present, np.array(resultant_floats(fs, rs))


@dataclass
class SimResult:
    """A closed-loop trajectory and what the paper measures on it."""

    t: np.ndarray  # (K,) time grid [s] (integrator steps / samples)
    y: np.ndarray  # (K, 6) states on the grid
    forces: np.ndarray  # (K, M, 2) forces acting at t (held values for sampled control)
    error_norm: np.ndarray  # (K,) ||e||
    settling_time: float | None  # first time after which ||e|| <= 0.01 to the end; None if not
    converged: bool  # settled and the state reached the target to 1e-3 of the band
    final_error: float  # ||e|| at the end of the horizon
    horizon: float  # [s] how long was integrated
    diverged: bool  # ended past DIVERGED_DEVIATION (where sampled control stops early)
    dense: Callable[[np.ndarray], np.ndarray] = field(repr=False)  # t -> (len(t), 6)
    # The columns of forces: every agent of the run (Scenario.columns), zero where absent.
    agents: tuple[str, ...] = ()
    commanded: np.ndarray | None = None  # (K, M, 2) what each firmware commanded (pre-motor)
    present: np.ndarray | None = None  # (K, M) whether each agent was a member at t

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
    A timed scenario (faults, joins, rate limit) models its agents one by one (_Swarm): forces
    are then the motors' applied forces and commanded the firmwares' commands.
    """
    method = method or "RK45"
    if method not in INTEGRATORS:
        raise ValueError(f"method must be one of {INTEGRATORS}, got {method!r}")
    if method == "rk4" and scenario.rate is None:
        raise ValueError("the rk4 integrator needs sampled control (give a rate)")
    if t_end is not None and not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive duration, got {t_end!r}")
    swarm = _Swarm(scenario) if scenario.timed else None
    forces_of = None if swarm is not None else force_law(scenario)
    params, target = scenario.params, scenario.params.target
    r_true = scenario.r
    y = initial_state() if y0 is None else np.asarray(y0, dtype=float).copy()

    ts: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    fs: list[np.ndarray] = []
    cs: list[np.ndarray] = []  # commanded forces (timed scenarios)
    ps: list[np.ndarray] = []  # presence (timed scenarios)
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
            assert forces_of is not None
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
                if swarm is None:
                    assert forces_of is not None
                    f = forces_of(y)
                    if scenario.delay:
                        pending.append(f)
                        f = pending.pop(0) if len(pending) > scenario.delay else np.zeros_like(f)
                    F = resultant(f, r_true)
                else:
                    f, commanded, present, F = swarm.tick(sample_index, t0, y)
                if method == "rk4":
                    h = period / n_sub
                    for _ in range(n_sub):
                        y_next = rk4_step(y, F, h, params)
                        tt = t0 + (_ + 1) * h
                        ta = tt - h
                        ts.append(np.array([ta]))
                        ys.append(y[None])
                        fs.append(f[None])
                        if swarm is not None:
                            cs.append(commanded[None])
                            ps.append(present[None])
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
                    if swarm is not None:
                        cs.append(np.repeat(commanded[None], sol.t.size - 1, axis=0))
                        ps.append(np.repeat(present[None], sol.t.size - 1, axis=0))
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
    if swarm is None:
        assert forces_of is not None
        forces = np.concatenate([*fs, (pending[0] if pending else forces_of(y))[None]])
        commanded_all, present_all = forces, np.ones(forces.shape[:2], dtype=bool)
    else:
        f, commanded, present, _ = swarm.tick(sample_index, t_now, y)
        forces = np.concatenate([*fs, f[None]])
        commanded_all = np.concatenate([*cs, commanded[None]])
        present_all = np.concatenate([*ps, present[None]])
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
        agents=scenario.columns,
        commanded=commanded_all,
        present=present_all,
    )


def scenario_from_record(scenario: Mapping[str, Any]) -> Scenario:
    """The Scenario, with its fault timeline and join schedule, of the scenario a run records
    (deploy.run_spec.RunSpec.to_dict(): agents, joins, faults, rate, controller, f_max,
    rate_limit, noise, seed, gains, object, target).

    The starting agents are r's rows in the order of their noise index, the joiners follow in
    the order given: the columns of SimResult.forces. A fault kind the reference does not
    model (REFERENCE_FAULTS) is refused.
    """
    agents = sorted(scenario["agents"], key=lambda a: int(a["index"]))
    gains = scenario.get("gains") or {"K_p": scenario["kp"], "K_d": scenario["kd"]}
    obj = scenario.get("object") or {
        "m": scenario["mass"],
        "I": scenario["inertia"],
        "R": scenario["radius"],
    }
    return Scenario(
        r=np.array([[float(a["r"][0]), float(a["r"][1])] for a in agents]),
        controller=scenario["controller"],
        params=ObjectParams(
            m=float(obj["m"]),
            I=float(obj["I"]),
            R=float(obj["R"]),
            target=tuple(float(v) for v in scenario["target"]),
        ),
        gains=Gains(K_p=float(gains["K_p"]), K_d=float(gains["K_d"])),
        f_max=scenario.get("f_max"),
        noise=float(scenario.get("noise", 0.0)),
        seed=int(scenario.get("seed", 0)),
        rate=float(scenario["rate"]),
        agent_ids=tuple(str(a["agent_id"]) for a in agents),
        indices=tuple(int(a["index"]) for a in agents),
        rate_limit=scenario.get("rate_limit"),
        faults=tuple(FaultWindow.from_dict(w) for w in scenario.get("faults", ())),
        joins=tuple(
            Joiner(float(j["t"]), str(j["agent_id"]), tuple(j["r"]), int(j["index"]))
            for j in scenario.get("joins", ())
        ),
    )


def simulate_record(scenario: Mapping[str, Any], t_end: float) -> SimResult:
    """The reference run of a recorded scenario: scenario_from_record, integrated with rk4 at
    the plant's physics_dt (the scenario's "physics_dt") to t_end."""
    return simulate(
        scenario_from_record(scenario),
        t_end=t_end,
        method="rk4",
        physics_dt=float(scenario["physics_dt"]),
    )


__all__ = [
    "CONTROLLERS",
    "DegenerateFormationError",
    "INTEGRATORS",
    "REFERENCE_FAULTS",
    "SETTLE_THRESHOLD",
    "Joiner",
    "Scenario",
    "SimResult",
    "adaptive_law",
    "calibrated_attachment",
    "force_law",
    "scenario_from_record",
    "settling_time",
    "simulate",
    "simulate_record",
]
