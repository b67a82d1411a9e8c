"""Who is taking part: the agents' liveliness as Zenoh reports it, and what the plant made of it.

Zenoh's liveliness callback thread calls on_alive (with the plant's lock held); the driving
loop applies the changes at a tick boundary (apply): a join is recorded, a leave drops the
agent's force. ``dropped`` says, for each agent gone, why (it left, or its forces went stale).
"""

from __future__ import annotations

import threading

from plant.core import PlantCore
from plant.outlets import EventLog


class Presence:
    """The live agents and their comings and goings."""

    def __init__(self, cond: threading.Condition, core: PlantCore, events: EventLog) -> None:
        self.cond = cond
        self.core = core
        self.events = events
        # Shared with the liveliness callback, guarded by cond:
        self.live: set[str] = set()
        self.left: set[str] = set()  # agents whose token went, until they come back
        self.changes: list[tuple[str, bool]] = []  # (agent_id, alive) not applied yet
        # The loop's only:
        self.seen: dict[str, float] = {}  # agent -> sim time first seen
        self.dropped: dict[str, str] = {}  # agent -> why, while it is gone

    def on_alive(self, agent_id: str, alive: bool) -> None:
        """A liveliness token appeared or went (the caller holds cond)."""
        if alive:
            self.live.add(agent_id)
            self.left.discard(agent_id)
        else:
            self.live.discard(agent_id)
            self.left.add(agent_id)
        self.changes.append((agent_id, alive))

    def live_now(self) -> set[str]:
        """A copy of the live set."""
        with self.cond:
            return set(self.live)

    def apply(self) -> list[str]:
        """Apply the changes since the last call; returns the agents that left, in order."""
        with self.cond:
            changes, self.changes = self.changes, []
        gone = []
        for agent_id, alive in changes:
            if alive:
                first = agent_id not in self.seen
                self.seen.setdefault(agent_id, self.core.t)
                self.dropped.pop(agent_id, None)
                self.events.emit("join", agent_id, "first join" if first else "rejoined")
            else:
                self.core.drop(agent_id)
                self.dropped[agent_id] = "left"
                gone.append(agent_id)
                self.events.emit("leave", agent_id, "liveliness token withdrawn")
        return gone

    def went_stale(self, agent_id: str, timeout: float) -> None:
        """Real time: the agent's force expired without a new one."""
        self.dropped[agent_id] = "stale"
        self.events.emit("stale", agent_id, f"no force for {timeout:g} s")

    def force_arrived(self, agent_id: str) -> None:
        """Real time: a force of the agent acts; if it had gone stale, it has recovered."""
        if self.dropped.get(agent_id) == "stale":
            del self.dropped[agent_id]
            self.events.emit("recovered", agent_id, "forces arrive again")
