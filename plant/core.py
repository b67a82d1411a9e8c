"""The plant's physics and bookkeeping, free of processes and the bus.

PlantCore owns the object's state and each agent's latest force. A force acts at the agent's true
contact point r_i (which the agent reports: it is its physical mounting) and is held until it is
replaced, until the agent leaves, or until it is older than the staleness timeout. The object is
integrated at a fixed physics step with the same model functions as the reference simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from plant.model import (
    ObjectParams,
    initial_state,
    object_error,
    object_error_rate,
    resultant,
    rk4_step,
)
from plant.reference import SETTLE_THRESHOLD


@dataclass(frozen=True)
class PlantConfig:
    params: ObjectParams = field(default_factory=ObjectParams)
    tick_rate: float = 100.0  # state publications (= control ticks) per second [Hz]
    physics_dt: float = 1e-3  # fixed integration step [s]
    stale_timeout: float = 0.05  # a force older than this stops acting [s]
    settle_hold: float = 1.0  # end the run after ||e|| stayed in the band this long [s sim]
    duration: float = 60.0  # end the run at this sim time at the latest [s]
    end_on_settle: bool = True

    def __post_init__(self) -> None:
        for name in ("tick_rate", "physics_dt", "stale_timeout", "duration"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        n = self.tick_period / self.physics_dt
        if abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise ValueError(
                f"the tick period {self.tick_period} s must be a whole number of physics steps "
                f"of {self.physics_dt} s"
            )

    @property
    def tick_period(self) -> float:
        return 1.0 / self.tick_rate

    @property
    def substeps(self) -> int:
        return round(self.tick_period / self.physics_dt)


@dataclass
class ForceSlot:
    f: np.ndarray  # (2,) object frame [N]
    r: np.ndarray  # (2,) true contact point [m]
    seq: int  # state seq it was computed from
    received_at: float  # plant clock when it arrived


class SettleTracker:
    """The paper's settling time, followed live: the last entry into ||e|| <= threshold."""

    def __init__(self, threshold: float = SETTLE_THRESHOLD) -> None:
        self.threshold = threshold
        self.entered_at: float | None = None
        self._last: tuple[float, float] | None = None

    def update(self, t: float, error_norm: float) -> None:
        inside = error_norm <= self.threshold
        if inside and self.entered_at is None:
            if self._last is None:
                self.entered_at = t
            else:  # interpolate the crossing between the two samples
                t0, e0 = self._last
                frac = (e0 - self.threshold) / (e0 - error_norm) if e0 != error_norm else 1.0
                self.entered_at = t0 + frac * (t - t0)
        elif not inside:
            self.entered_at = None
        self._last = (t, error_norm)

    def held_for(self, t: float) -> float:
        return 0.0 if self.entered_at is None else t - self.entered_at


class PlantCore:
    """The carried object and the forces acting on it."""

    def __init__(self, config: PlantConfig) -> None:
        self.config = config
        self.y = initial_state()
        self.t = 0.0
        self.seq = 0  # current tick
        self.forces: dict[str, ForceSlot] = {}
        self.settle = SettleTracker()

    # --- forces -------------------------------------------------------------------------
    def receive_force(self, agent_id: str, f, r, seq: int, now: float) -> bool:
        """Store an agent's force; an answer older than the one held is ignored."""
        slot = self.forces.get(agent_id)
        if slot is not None and seq < slot.seq:
            return False
        self.forces[agent_id] = ForceSlot(
            np.asarray(f, dtype=float), np.asarray(r, dtype=float), int(seq), now
        )
        return True

    def drop(self, agent_id: str) -> bool:
        return self.forces.pop(agent_id, None) is not None

    def expire(self, now: float) -> list[str]:
        """Remove forces older than the staleness timeout; returns who was dropped."""
        limit = self.config.stale_timeout
        stale = [a for a, s in self.forces.items() if now - s.received_at > limit]
        for a in stale:
            del self.forces[a]
        return stale

    def resultant(self, only_seq: int | None = None) -> np.ndarray:
        """(F_x, F_y, M_z) of the held forces (only those computed from only_seq, if given)."""
        slots = [s for s in self.forces.values() if only_seq is None or s.seq == only_seq]
        if not slots:
            return np.zeros(3)
        return resultant(np.stack([s.f for s in slots]), np.stack([s.r for s in slots]))

    # --- physics ------------------------------------------------------------------------
    def physics_step(self, F: np.ndarray) -> None:
        self.y = rk4_step(self.y, F, self.config.physics_dt, self.config.params)
        self.t += self.config.physics_dt

    def advance_tick(self, F: np.ndarray) -> None:
        """Integrate one tick period with F held (lockstep), then start the next tick."""
        for _ in range(self.config.substeps):
            self.physics_step(F)
        self.seq += 1
        self.t = self.seq * self.config.tick_period  # no accumulated rounding over long runs

    # --- observation --------------------------------------------------------------------
    def error(self) -> tuple[np.ndarray, np.ndarray]:
        return object_error(self.y, self.config.params.target), object_error_rate(self.y)

    def error_norm(self) -> float:
        e, _ = self.error()
        return float(np.sqrt(e @ e))

    def observe(self) -> None:
        """Feed the settle tracker at the current time."""
        self.settle.update(self.t, self.error_norm())

    def finished(self) -> str | None:
        """Why the run should end now ("settled", "duration"), or None."""
        c = self.config
        if c.end_on_settle and self.settle.held_for(self.t) >= c.settle_hold:
            return "settled"
        if self.t >= c.duration - 1e-12:
            return "duration"
        return None
