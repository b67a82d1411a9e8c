"""The launcher's bus observer: the plant's progress and events, and who is alive."""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from bus.keys import RunKeys
from bus.messages import PlantEvent, PlantState
from bus.session import Bus, BusConfig

PLANT_READY_TIMEOUT = 20.0  # [s] for the plant's session to come up


def verdict_warning(msg: PlantEvent) -> str | None:
    """The line to say at once for a `verdict` event that leaves an unstable or degenerate
    formation (its detail says it in words); None for any other event."""
    if msg.kind != "verdict":
        return None
    d = msg.data
    if d.get("degenerate") or d.get("stable") is False or d.get("sampled_stable") is False:
        return f"warning: t = {msg.t:.2f} s: {msg.detail}"
    return None


class Monitor:
    """The launcher's own bus client: live progress from the plant's progress and events.

    It follows ``plant/progress`` (the state, a few times per wall second), not every tick's
    ``plant/state``: a monitor woken at every tick would compete with the run for the CPUs.
    With ``at`` (sim time, action) pairs it also follows every tick's state, and calls each
    action on Zenoh's callback thread with the sim time of the first state at or past its
    time: a fault is sent on the tick it was asked for, not at the launcher's next poll.
    """

    def __init__(
        self,
        keys: RunKeys,
        endpoint: str,
        count_traffic: bool = False,
        credentials_file: str | None = None,
        at: list[tuple[float, Callable[[float], None]]] | None = None,
    ) -> None:
        self.keys = keys
        self._at = sorted(at or [], key=lambda a: a[0])
        self.lock = threading.Lock()
        self.t = 0.0
        self.error_norm = float("nan")
        self.agents_alive: set[str] = set()
        self.events: list[PlantEvent] = []
        self._warnings: list[str] = []  # said at once by the launcher's progress
        self.plant_up = threading.Event()
        self.coordinator_up = threading.Event()
        self.ended = threading.Event()
        self.bus = Bus(
            BusConfig(
                mode="client",
                connect=(endpoint,),
                connect_timeout_ms=int(PLANT_READY_TIMEOUT * 1000),
                credentials_file=credentials_file,  # a secured run's observer: reads only
            )
        )
        self.bus.subscribe(keys.progress, PlantState, self._on_state)
        if self._at:
            self.bus.subscribe(keys.state, PlantState, self._on_tick)
        self.bus.subscribe(keys.events, PlantEvent, self._on_event)
        self.bus.watch_liveliness(keys.plant_alive, self._on_plant)
        self.bus.watch_liveliness(keys.coordinator_alive, self._on_coordinator)
        # Counting every message of the run costs the monitor a wake-up per message, which slows
        # a lockstep run, so it is only done when asked (eciton compare).
        self.traffic = self.bus.count_traffic(keys.all) if count_traffic else None
        self.bus.watch_liveliness(keys.all_alive, self._on_agent)

    def _on_state(self, _key: str, msg: PlantState) -> None:
        with self.lock:
            self.t = msg.t
            self.error_norm = float(np.linalg.norm(msg.e))

    def _on_tick(self, _key: str, msg: PlantState) -> None:
        with self.lock:
            due = []
            while self._at and msg.t >= self._at[0][0]:
                due.append(self._at.pop(0)[1])
        for action in due:
            action(msg.t)

    def _on_event(self, _key: str, msg: PlantEvent) -> None:
        with self.lock:
            self.events.append(msg)
            line = verdict_warning(msg)
            if line is not None:
                self._warnings.append(line)
        if msg.kind == "end":
            self.ended.set()

    def _on_plant(self, _key: str, alive: bool) -> None:
        if alive:
            self.plant_up.set()

    def _on_coordinator(self, _key: str, alive: bool) -> None:
        if alive:
            self.coordinator_up.set()

    def _on_agent(self, key: str, alive: bool) -> None:
        try:
            agent_id = self.keys.agent_id_from_key(key)
        except ValueError:
            return
        with self.lock:
            (self.agents_alive.add if alive else self.agents_alive.discard)(agent_id)

    def take_warnings(self) -> list[str]:
        """The warnings heard since the last call (``verdict_warning``), in order."""
        with self.lock:
            out, self._warnings = self._warnings, []
        return out

    def snapshot(self) -> tuple[float, float, int]:
        with self.lock:
            return self.t, self.error_norm, len(self.agents_alive)

    def close(self) -> None:
        self.bus.close(timeout=2.0)
