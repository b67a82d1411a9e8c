"""The faults one agent node carries out on itself: its sensor's and its link's, and the
process faults that hit it alone (agent_fw/faults.py has the vocabulary).

``NodeFaults`` sits between the node's bus ports and its firmware:

- ``sense(msg)``: the state the firmware sees of plant state ``msg``: with sensor_noise, e and
  e_dot plus Gaussian noise of std sigma; with sensor_delay, e and e_dot of the newest state
  at least ``delay`` s of sim time older (the oldest while there is none), under this
  state's seq and t, so the answer is still this tick's;
- ``link_in(msg, wall)`` / ``link_out(msg, wall)``: with link_loss a message is dropped with
  its probability, with link_cut always, with link_delay it is held ``delay`` + U(0, jitter) s
  of wall time; ``due_in(wall)`` / ``due_out(wall)`` release what is held. The link's sim time
  is that of the newest plant state the node has heard;
- ``due_process(t)``: the kill, leave or freeze that is due at sim time t (each fires once).

Each random draw comes from the stream of (seed, agent index, kind), so a run repeats.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import replace
from typing import Any

import numpy as np

from agent_fw.faults import FaultWindow, fault_stream_seed

PROCESS_KINDS = ("kill", "leave", "freeze")


class NodeFaults:
    """One node's sensing, link and process faults (see the module docstring)."""

    def __init__(
        self, faults: tuple[FaultWindow, ...], seed: int, index: int, own_freeze: bool
    ) -> None:
        """``own_freeze``: the node freezes itself (it shares its process); else a freeze
        is a SIGSTOP of its process, sent from outside."""
        self.faults = list(faults)
        self.seed, self.index = seed, index
        self.own_freeze = own_freeze
        self._rng: dict[str, np.random.Generator] = {}
        self._fired: set[int] = set()  # id() of process faults done
        self._history: deque[Any] = deque(maxlen=4096)  # sensor_delay: (t, e, e_dot)
        self._held_in: list[tuple[float, int, Any]] = []  # (release wall time, n, message)
        self._held_out: list[tuple[float, int, Any]] = []
        self._n = 0
        self.sim_t = 0.0  # sim time of the newest plant state heard
        self.dropped_in = 0
        self.dropped_out = 0

    def add(self, fault: FaultWindow) -> None:
        """A fault injected while the node runs (live injection)."""
        self.faults.append(fault)

    @property
    def _delays(self) -> bool:
        """Whether a sensor_delay fault is scheduled: readings are kept from the start."""
        return any(f.kind == "sensor_delay" for f in self.faults)

    @property
    def empty(self) -> bool:
        return not self.faults

    def _stream(self, kind: str) -> np.random.Generator:
        if kind not in self._rng:
            self._rng[kind] = np.random.default_rng(fault_stream_seed(self.seed, self.index, kind))
        return self._rng[kind]

    def _active(self, kind: str, t: float) -> FaultWindow | None:
        return next((f for f in self.faults if f.kind == kind and f.active(t)), None)

    # --- sensing --------------------------------------------------------------------------
    def sense(self, msg: Any) -> Any:
        """The state the firmware sees of ``msg`` (a PlantState)."""
        self.sim_t = max(self.sim_t, msg.t)
        if self._delays:
            self._history.append((msg.t, msg.e, msg.e_dot))
        delay = self._active("sensor_delay", msg.t)
        if delay is not None:
            # The newest reading at least `delay` old (the oldest while none is yet), on this
            # tick: the answer is still this tick's, computed from old data.
            times = [h[0] for h in self._history]
            i = max(0, bisect.bisect_right(times, msg.t - delay.delay + 1e-12) - 1)
            _, e, e_dot = self._history[i]
            msg = replace(msg, e=e, e_dot=e_dot)
        noise = self._active("sensor_noise", self.sim_t)
        if noise is not None:
            rng = self._stream("sensor_noise")
            e = np.asarray(msg.e) + noise.sigma * rng.standard_normal(3)
            e_dot = np.asarray(msg.e_dot) + noise.sigma * rng.standard_normal(3)
            msg = replace(msg, e=tuple(e.tolist()), e_dot=tuple(e_dot.tolist()))
        return msg

    # --- link -----------------------------------------------------------------------------
    def _link(self, msg: Any, wall: float, held: list) -> tuple[str, Any | None]:
        """("pass", msg), ("lost", None) or ("held", None)."""
        t = self.sim_t
        if self._active("link_cut", t) is not None:
            return "lost", None
        loss = self._active("link_loss", t)
        if loss is not None and self._stream("link_loss").random() < loss.probability:
            return "lost", None
        delay = self._active("link_delay", t)
        if delay is None:
            return "pass", msg
        extra = (delay.jitter or 0.0) * self._stream("link_delay").random()
        self._n += 1
        bisect.insort(held, (wall + delay.delay + extra, self._n, msg))
        return "held", None

    def link_in(self, msg: Any, wall: float) -> Any | None:
        """A message from the plant as the node receives it (None: lost or held)."""
        self.sim_t = max(self.sim_t, getattr(msg, "t", self.sim_t))
        what, out = self._link(msg, wall, self._held_in)
        self.dropped_in += what == "lost"
        return out

    def link_out(self, msg: Any, wall: float) -> Any | None:
        """A message to the plant as it leaves the node (None: lost or held)."""
        what, out = self._link(msg, wall, self._held_out)
        self.dropped_out += what == "lost"
        return out

    @staticmethod
    def _due(held: list, wall: float) -> list[Any]:
        n = bisect.bisect_right(held, (wall, float("inf")))
        out = [m for _, _, m in held[:n]]
        del held[:n]
        return out

    def due_in(self, wall: float) -> list[Any]:
        return self._due(self._held_in, wall)

    def due_out(self, wall: float) -> list[Any]:
        return self._due(self._held_out, wall)

    # --- process --------------------------------------------------------------------------
    def due_process(self, t: float) -> FaultWindow | None:
        """The kill, leave or (own) freeze due at sim time ``t``, once each."""
        for f in self.faults:
            if f.kind not in PROCESS_KINDS or id(f) in self._fired or t < f.t:
                continue
            if f.kind == "freeze" and not self.own_freeze:
                continue
            self._fired.add(id(f))
            return f
        return None
