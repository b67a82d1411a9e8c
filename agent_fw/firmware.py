"""One agent's firmware: a lifecycle and one `step(now, inputs) -> outputs`.

The firmware knows its own configuration and what the plant tells it, nothing else: no bus, no
process, no wall clock. A clock object drives `step` (agent_fw.clock for real time, the plant's
tick in lockstep, a plain loop in a unit test), so the same code runs everywhere, and several
instances can share one process because nothing here is global.

Lifecycle (cf. ros2_control's on_configure / on_activate):
    BOOT --calibrate()--> WAITING --fresh plant state--> RUNNING
    RUNNING --no fresh state within watchdog_timeout--> FAILSAFE (commands zero force)
    FAILSAFE --fresh state again--> RUNNING;   any --shutdown()--> SHUTDOWN (zero force)

Controllers: "decentralized" (the paper's f_i = K_i phi(e), eq. 10), "centralized" (apply the
coordinator's command, eq. 8) and "adaptive": f_i = K_i G_hat^-1 phi(e), where G_hat is this
agent's own estimate of the map T (eq. 15) from the published states, its own commands and the
object's known m and I (agent_fw/adaptive.py has the estimator, its equations, assumptions and
failure modes). The adaptive law keeps the same saturation, watchdog and failsafe: a saturated
force is not learned from, and a failsafe breaks the chain of successive states.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from agent_fw.adaptive import AdaptiveBank, AdaptiveParams
from agent_fw.control_law import (
    Actuator,
    Gains,
    Rows2x3,
    Vec2,
    as_vector,
    decentralized_force_floats,
    local_gain,
    measured_attachment,
    phi,
)
from agent_fw.faults import FaultWindow

Vec3 = tuple[float, float, float]

CONTROLLERS = ("decentralized", "centralized", "adaptive")


class Phase(enum.Enum):
    BOOT = "boot"
    WAITING = "waiting"
    RUNNING = "running"
    FAILSAFE = "failsafe"
    SHUTDOWN = "shutdown"


@dataclass(frozen=True)
class AgentConfig:
    """Everything an agent knows about itself. Nothing about the others."""

    agent_id: str
    r_i: tuple[float, float]  # true mounting point in {O} [m]: where the plant applies f_i
    rate: float = 100.0  # control loop rate [Hz]
    gains: Gains = field(default_factory=Gains)
    f_max: float | None = None  # actuator saturation |f_i| <= f_max [N]
    rate_limit: float | None = None  # max |df_i/dt| [N/s]; None = unlimited
    noise: float = 0.0  # std dev of the boot-time attachment measurement, per axis [m]
    seed: int = 0
    index: int = 0  # this agent's noise stream: (seed, index)
    watchdog_timeout: float = 0.05  # [s] of the driving clock without fresh plant state
    controller: str = "decentralized"  # or "centralized": apply the coordinator's command
    # The adaptive law: the object's known mass [kg] and inertia [kg m^2], its estimator.
    mass: float = 1.0
    inertia: float = 1.0
    adaptive: AdaptiveParams = field(default_factory=AdaptiveParams)
    # The faults that hit this agent where it lives (agent_fw/faults.py): its sensor's, its
    # link's and its process's; the actuator's are the plant's.
    faults: tuple[FaultWindow, ...] = ()

    def __post_init__(self) -> None:
        r = as_vector(self.r_i, 2, "r_i")
        object.__setattr__(self, "r_i", (float(r[0]), float(r[1])))
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"rate must be a positive number of Hz, got {self.rate!r}")
        if self.f_max is not None and not (np.isfinite(self.f_max) and self.f_max > 0):
            raise ValueError(f"f_max must be a positive force, got {self.f_max!r}")
        if self.rate_limit is not None and not (self.rate_limit > 0):
            raise ValueError(f"rate_limit must be a positive N/s, got {self.rate_limit!r}")
        if not (np.isfinite(self.watchdog_timeout) and self.watchdog_timeout > 0):
            raise ValueError(f"watchdog_timeout must be > 0 s, got {self.watchdog_timeout!r}")
        for name in ("mass", "inertia"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")

    @property
    def period(self) -> float:
        return 1.0 / self.rate


class PlantSample(NamedTuple):
    """The latest plant state the agent has, stamped on the agent's own clock on arrival."""

    seq: int
    e: np.ndarray | Vec3  # (3,) object-frame error (an array or the message's tuple)
    e_dot: np.ndarray | Vec3  # (3,)
    received_at: float  # driving clock [s]


class Command(NamedTuple):
    """Centralized mode: the coordinator's force command for this agent."""

    seq: int
    f: np.ndarray | Vec2  # (2,)
    received_at: float


class Inputs(NamedTuple):
    state: PlantSample | None = None
    command: Command | None = None


class Outputs(NamedTuple):
    f: Vec2  # force to apply, object frame [N], after the actuator model
    seq: int  # plant state seq the force was computed from (-1: none, e.g. failsafe)
    phase: Phase
    saturated: bool


@dataclass
class Counters:
    ticks: int = 0
    running_ticks: int = 0
    failsafe_ticks: int = 0
    saturated_ticks: int = 0
    failsafe_entries: int = 0


class Firmware:
    """The agent's control firmware; see the module docstring for its lifecycle."""

    def __init__(self, config: AgentConfig) -> None:
        self.config = config
        self.phase = Phase.BOOT
        self.r_hat: np.ndarray | None = None
        self.K_i: np.ndarray | None = None
        self._K_rows: Rows2x3 | None = None  # K_i as floats, for the per-tick law
        self.actuator = Actuator(config.f_max, config.rate_limit)
        self.counters = Counters()
        self.estimator: AdaptiveBank | None = None
        if config.controller == "adaptive":
            g = config.gains
            self.estimator = AdaptiveBank(
                config.adaptive, config.period, config.mass, config.inertia, K_p=g.K_p, K_d=g.K_d
            )

    def calibrate(self) -> np.ndarray:
        """Boot-time calibration: measure r_hat_i (with sensor noise, and off by the offset
        of a calibration_bias fault) and compute K_i once.

        Raises DegenerateFormationError (a ValueError) if the measured point is unusable, e.g.
        at the centre of mass: the firmware refuses to start rather than command huge forces.
        """
        if self.phase is not Phase.BOOT:
            raise RuntimeError(f"calibrate() in phase {self.phase.value}; only at boot")
        c = self.config
        self.r_hat = measured_attachment(c.r_i, c.noise, c.seed, c.index)
        for fault in c.faults:  # a mounting point measured off by a fixed vector
            if fault.kind == "calibration_bias" and fault.hits(c.agent_id):
                self.r_hat = self.r_hat + np.asarray(fault.offset, dtype=float)
        if c.controller in ("decentralized", "adaptive"):
            self.K_i = local_gain(self.r_hat)  # rows 1-2 of J_i+ (eq. 14/16), computed once
            (k0, k1) = self.K_i.tolist()
            self._K_rows = ((k0[0], k0[1], k0[2]), (k1[0], k1[1], k1[2]))
        self.phase = Phase.WAITING
        return self.r_hat

    def step(self, now: float, inputs: Inputs) -> Outputs:
        """One control tick at time `now` of the driving clock."""
        if self.phase is Phase.BOOT:
            raise RuntimeError("step() before calibrate()")
        self.counters.ticks += 1
        if self.phase is Phase.SHUTDOWN:
            return Outputs((0.0, 0.0), -1, self.phase, False)
        f_cmd, seq = self._command(now, inputs)
        if f_cmd is None:
            if self.phase is Phase.RUNNING:
                self.phase = Phase.FAILSAFE
                self.counters.failsafe_entries += 1
                if self.estimator is not None:
                    self.estimator.reset_link()
            if self.phase is Phase.FAILSAFE:
                self.counters.failsafe_ticks += 1
            f_cmd, seq = (0.0, 0.0), -1
        else:
            self.phase = Phase.RUNNING
            self.counters.running_ticks += 1
        f, saturated = self.actuator.apply(now, f_cmd)
        if saturated:
            self.counters.saturated_ticks += 1
            if self.estimator is not None and seq >= 0:
                self.estimator.mark_saturated(seq)
        return Outputs(f, seq, self.phase, saturated)

    def _command(self, now: float, inputs: Inputs) -> tuple[Vec2 | None, int]:
        """The commanded force from fresh inputs, or (None, -1) if the watchdog has expired."""
        timeout = self.config.watchdog_timeout
        state = inputs.state
        if self.config.controller == "centralized":
            cmd = inputs.command
            if cmd is None or now - cmd.received_at > timeout:
                return None, -1
            return (float(cmd.f[0]), float(cmd.f[1])), cmd.seq
        if state is None or now - state.received_at > timeout:
            return None, -1
        assert self._K_rows is not None
        if self.estimator is not None:
            return self._adaptive_command(state), state.seq
        f = decentralized_force_floats(self._K_rows, state.e, state.e_dot, self.config.gains)
        return f, state.seq

    def _adaptive_command(self, state: PlantSample) -> Vec2:
        """f_i = K_i G_hat^-1 phi(e): learn from the last two states, then command."""
        assert self.estimator is not None and self._K_rows is not None
        self.estimator.observe(state.seq, state.e, state.e_dot)
        v = self.estimator.command(state.seq, phi(state.e, state.e_dot, self.config.gains))
        (a, b, c), (d, g, h) = self._K_rows
        v0, v1, v2 = float(v[0]), float(v[1]), float(v[2])
        return (a * v0 + b * v1 + c * v2, d * v0 + g * v1 + h * v2)

    def shutdown(self, now: float) -> Outputs:
        """Enter SHUTDOWN and return the zero force to publish last."""
        self.phase = Phase.SHUTDOWN
        self.actuator.f = (0.0, 0.0)
        self.actuator._last_time = now
        return Outputs((0.0, 0.0), -1, self.phase, False)
