"""The plant's physics and bookkeeping, free of processes and the bus.

PlantCore owns the object's state and each agent's latest force. A force acts at the agent's true
contact point r_i (the mounting point it declared when it joined, plant.presence), never larger
than its rated force (clamp_to_rating), and is held until it is replaced, until the agent
leaves, or until it is older than the staleness timeout. The object is
integrated at a fixed physics step with the same model functions as the reference simulator.

The forces are summed in agent-id order, whatever order they arrived in, so the same forces give
the same resultant to the last bit (a lockstep run is reproducible bit for bit). The resultant
and the error of the current state are cached until the forces or the state change: the plant's
loop asks for them several times per tick.

Besides the ForceSlot of each agent (what the record writes), each held force is a row of one
numpy array indexed by agent slot (f_x, f_y, r_x, r_y, received_at; a slot per agent id for the
run), so that a real-time plant, whose forces change between physics steps, sums them and judges
their staleness as vector operations: a new force is one row write, with no Python loop over
the swarm. The vector sum is the plain-float one (model.resultant_floats) to the bit: the rows
are taken in agent-id order, each moment r_x f_y - r_y f_x is the same two products and one
difference, and the running sums are cumulative sums from 0.0 (np.cumsum adds in order, unlike
np.sum's pairwise summation).

Physics step. In real time the plant integrates at physics_dt (1 ms by default) on the wall
clock, and a force acts from the step after it arrives. In lockstep every force is held for the
whole tick (zero-order hold, as in the reference simulator's sampled control), so the step only
sets the integration accuracy; one classical RK4 step per 10 ms tick is accurate to about 1e-8
for these dynamics, and the plant process defaults physics_dt to the tick period there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from plant.model import (
    SETTLE_THRESHOLD,
    ObjectParams,
    initial_state,
    object_error,
    object_error_rate,
    resultant_floats,
    rk4_step,
)

DIVERGED = 1e6  # ||e|| beyond which a run is ended as diverged

RATING_TOLERANCE = 1e-9
"""A force within this relative margin of the rating is left as it is: an agent that clips its
own force to f_max gets a norm a rounding away from f_max, either way, and a second clip would
only change its last bits."""


def clamp_to_rating(f, f_max: float | None) -> tuple[tuple[float, float], bool]:
    """(f with |f| clipped to f_max, direction kept; whether it was clipped). None: no limit."""
    fx, fy = float(f[0]), float(f[1])
    if f_max is None:
        return (fx, fy), False
    norm = math.hypot(fx, fy)
    if norm <= f_max * (1.0 + RATING_TOLERANCE):
        return (fx, fy), False
    scale = f_max / norm
    return (fx * scale, fy * scale), True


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
    def stale_ticks(self) -> int:
        """The staleness timeout in ticks: a real-time force tagged with a state older than
        this many ticks behind the newest is refused (``seq_stale``)."""
        return max(1, math.ceil(self.stale_timeout * self.tick_rate - 1e-9))

    @property
    def substeps(self) -> int:
        return round(self.tick_period / self.physics_dt)


class ForceSlot(NamedTuple):
    """One agent's force as held by the plant (a NamedTuple: built N times per tick)."""

    f: tuple[float, float]  # object frame [N]
    r: tuple[float, float]  # true contact point [m]
    seq: int  # state seq it was computed from
    received_at: float  # plant clock when it arrived


ROW_FX, ROW_FY, ROW_RX, ROW_RY, ROW_RECEIVED = range(5)  # columns of PlantCore's force rows
ROW_WIDTH = 5


def _cells(rows: np.ndarray) -> memoryview:
    """A C-contiguous float array's memory as a flat, writable sequence of floats."""
    return memoryview(rows).cast("B").cast("d")


def resultant_rows(rows: np.ndarray) -> np.ndarray:
    """(F_x, F_y, M_z) of force rows (f_x, f_y, r_x, r_y, ...), summed in the rows' order.

    Bit for bit model.resultant_floats of the same forces in the same order (see the module
    docstring): a cumulative sum from a leading 0.0, as the plain-float loop starts from.
    """
    fx, fy = rows[:, ROW_FX], rows[:, ROW_FY]
    terms = np.zeros((len(rows) + 1, 3))
    terms[1:, 0] = fx
    terms[1:, 1] = fy
    terms[1:, 2] = rows[:, ROW_RX] * fy - rows[:, ROW_RY] * fx
    return np.cumsum(terms, axis=0)[-1]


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
        # The held forces as rows indexed by agent slot (see the module docstring):
        self._slot_of: dict[str, int] = {}  # agent -> its row, for the run
        self._rows = np.zeros((16, ROW_WIDTH))  # grown by doubling
        self._cells = _cells(self._rows)  # the same memory as a flat sequence of floats
        self._rows_valid = True  # False after set_forces: rebuilt from forces when asked
        self._order: np.ndarray | None = None  # rows of the held forces in agent-id order
        self.settle = SettleTracker()
        self._resultant: tuple[int | None, np.ndarray] | None = None  # (only_seq, F) cache
        self._observed: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None

    # --- forces -------------------------------------------------------------------------
    def receive_force(self, agent_id: str, f, r, seq: int, now: float) -> bool:
        """Store an agent's force; an answer older than the one held is ignored."""
        slot = self.forces.get(agent_id)
        if slot is not None and seq < slot.seq:
            return False
        fx, fy, rx, ry = float(f[0]), float(f[1]), float(r[0]), float(r[1])
        self.forces[agent_id] = ForceSlot((fx, fy), (rx, ry), int(seq), now)
        if slot is None:
            self._order = None  # one more force held
        if self._rows_valid:
            at = self._slot(agent_id) * ROW_WIDTH  # first: it may grow the array
            cells = self._cells  # one float's write each: a third of a numpy row write
            cells[at] = fx
            cells[at + 1] = fy
            cells[at + 2] = rx
            cells[at + 3] = ry
            cells[at + 4] = now
        self._resultant = None
        return True

    def _slot(self, agent_id: str) -> int:
        """The agent's row, given on first sight and kept for the run (rows grow by doubling)."""
        row = self._slot_of.get(agent_id)
        if row is None:
            row = self._slot_of[agent_id] = len(self._slot_of)
            if row >= len(self._rows):
                self._rows = np.concatenate([self._rows, np.zeros_like(self._rows)])
                self._cells = _cells(self._rows)
        return row

    def _held_rows(self) -> np.ndarray:
        """The rows of the held forces, in agent-id order (sorted again only when the set of
        agents with a force changed)."""
        if not self._rows_valid:
            for agent_id, s in self.forces.items():
                row = self._slot(agent_id)  # first: it may grow the array
                self._rows[row] = (*s.f, *s.r, s.received_at)
            self._rows_valid = True
        if self._order is None:
            slot_of = self._slot_of
            self._order = np.fromiter(
                (slot_of[a] for a in sorted(self.forces)), dtype=np.intp, count=len(self.forces)
            )
        return self._order

    def set_forces(self, slots: dict[str, ForceSlot]) -> None:
        """Replace every force at once (lockstep: exactly the answers of one tick)."""
        self.forces = slots
        self._rows_valid = False
        self._order = None
        self._resultant = None

    def drop(self, agent_id: str) -> bool:
        self._resultant = None
        dropped = self.forces.pop(agent_id, None) is not None
        if dropped:
            self._order = None
        return dropped

    def clear_forces(self) -> None:
        """Drop every force; the old dict is left as it was (a record may still hold it)."""
        self.forces = {}
        self._order = None
        self._resultant = None

    def expire(self, now: float) -> list[str]:
        """Remove forces older than the staleness timeout; returns who was dropped, in agent-id
        order."""
        if not self.forces:
            return []
        received = self._rows[self._held_rows(), ROW_RECEIVED]
        too_old = now - received > self.config.stale_timeout
        if not too_old.any():
            return []
        ids = sorted(self.forces)  # the order of the held rows
        stale = [ids[i] for i in np.flatnonzero(too_old)]
        for a in stale:
            del self.forces[a]
        self._order = None
        self._resultant = None
        return stale

    def resultant(self, only_seq: int | None = None) -> np.ndarray:
        """(F_x, F_y, M_z) of the held forces (only those computed from only_seq, if given).

        Summed in agent-id order, so the value does not depend on the order of arrival.
        """
        cached = self._resultant
        if cached is not None and cached[0] == only_seq:
            return cached[1]
        if only_seq is None:
            F = resultant_rows(self._rows[self._held_rows()])
            self._resultant = (None, F)
            return F
        slots = [s for _, s in sorted(self.forces.items()) if s.seq == only_seq]
        F = np.array(resultant_floats([s.f for s in slots], [s.r for s in slots]))
        self._resultant = (only_seq, F)
        return F

    # --- physics ------------------------------------------------------------------------
    def physics_step(self, F: np.ndarray) -> None:
        self.y = rk4_step(self.y, F, self.config.physics_dt, self.config.params)
        self.t += self.config.physics_dt

    def advance_tick(self, F: np.ndarray) -> None:
        """Integrate one tick period with F held (lockstep), then start the next tick."""
        y, dt, params = self.y, self.config.physics_dt, self.config.params
        for _ in range(self.config.substeps):
            y = rk4_step(y, F, dt, params)
        self.y = y
        self.seq += 1
        self.t = self.seq * self.config.tick_period  # no accumulated rounding over long runs

    # --- observation --------------------------------------------------------------------
    def _observe_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(y, e, e_dot, ||e||) of the current state, computed once per state."""
        obs = self._observed
        y = self.y
        if obs is None or obs[0] is not y:
            e = object_error(y, self.config.params.target)
            e0, e1, e2 = e.tolist()
            obs = (y, e, object_error_rate(y), math.sqrt(e0 * e0 + e1 * e1 + e2 * e2))
            self._observed = obs
        return obs

    def error(self) -> tuple[np.ndarray, np.ndarray]:
        _, e, e_dot, _ = self._observe_state()
        return e, e_dot

    def error_norm(self) -> float:
        return self._observe_state()[3]

    def observe(self) -> None:
        """Feed the settle tracker at the current time."""
        self.settle.update(self.t, self.error_norm())

    def finished(self) -> str | None:
        """Why the run should end now ("diverged", "settled", "duration"), or None."""
        c = self.config
        if not np.all(np.isfinite(self.y)) or self.error_norm() > DIVERGED:
            return "diverged"
        if c.end_on_settle and self.settle.held_for(self.t) >= c.settle_hold:
            return "settled"
        if self.t >= c.duration - 1e-12:
            return "duration"
        return None
