"""Executors: what drives agent nodes, and when (after rclcpp's executors).

An executor owns the one subscription to the plant's state of its process and steps every node
it was given on it, in the order given; which executor drives them changes when the nodes step,
not what they are. One agent per process is an executor with one node; `--agents-per-process K`
is an executor with K nodes (agent_fw/group.py says what they then share).

- ``RealtimeExecutor``: one fixed-rate loop (agent_fw.clock.FixedRateLoop) on the monotonic
  clock; each tick takes the newest state (``Bus.latest`` with arrival stamps: a two-line
  callback on Zenoh's thread keeps the newest sample and when it arrived, nothing else runs
  there and no thread is woken), puts it on every node's state port and ticks every node.
- ``LockstepExecutor``: the plant's tick is the clock. The state callback itself has every node
  answer that tick's state, on Zenoh's thread (a hand-off to another thread would cost a thread
  wake-up per tick, the largest cost of a lockstep tick; a node's step takes tens of
  microseconds). The calling thread only runs the housekeeping.

``spin(housekeeping)`` runs until the process's stop event is set and calls ``housekeeping()``
from the spinning thread: every tick in real time, every TELEMETRY_PERIOD / 2 in lockstep.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

from agent_fw.clock import FixedRateLoop
from agent_fw.node import AgentNode
from bus.keys import RunKeys
from bus.messages import PlantState
from bus.session import Bus, Latest

TELEMETRY_PERIOD = 1.0  # [s] of wall time between two telemetry messages of a node


class RealtimeExecutor:
    """Ticks every node from one fixed-rate loop: one rate, one phase for all of them."""

    def __init__(self, nodes: Sequence[AgentNode], keys: RunKeys, stop: threading.Event) -> None:
        if not nodes:
            raise ValueError("an executor needs at least one node")
        rates = {n.config.rate for n in nodes}
        if len(rates) > 1:
            raise ValueError(f"nodes of one loop share its rate: one rate, got {sorted(rates)}")
        self.nodes = tuple(nodes)
        self.keys = keys
        self.stop = stop
        self.loop = FixedRateLoop(self.nodes[0].config.rate)
        for node in self.nodes:
            node.loop_stats = self.loop.stats  # one loop: its timing is every node's
        self._state_in: Latest[PlantState] | None = None
        self._housekeeping: Callable[[], None] = lambda: None

    def attach(self, bus: Bus) -> None:
        """Subscribe to the plant's state: taken at each tick, stamped on arrival."""
        self._state_in = bus.latest(self.keys.state, PlantState, stamp_arrival=True)

    def tick(self, now: float) -> None:
        """One tick of the loop at monotonic time ``now``: the newest state to every node."""
        state_in = self._state_in
        if state_in is not None:  # else the state is fed to the nodes directly
            msg = state_in.take()
            if msg is not None:
                arrived = state_in.last_arrival
                for node in self.nodes:
                    node.feed_state(msg, now if arrived is None else arrived)
        for node in self.nodes:
            node.tick(now)
        self._housekeeping()

    def spin(self, housekeeping: Callable[[], None]) -> None:
        self._housekeeping = housekeeping
        self.loop.run(self.tick, self.stop)


class LockstepExecutor:
    """Every node answers each plant tick on the state callback; each keeps its own rate."""

    def __init__(self, nodes: Sequence[AgentNode], keys: RunKeys, stop: threading.Event) -> None:
        if not nodes:
            raise ValueError("an executor needs at least one node")
        self.nodes = tuple(nodes)
        self.keys = keys
        self.stop = stop
        self.before_answer: Callable[[], None] = lambda: None  # on each tick, before the nodes

    def attach(self, bus: Bus) -> None:
        """Subscribe to the plant's state: every tick is answered on arrival."""
        bus.subscribe(self.keys.state, PlantState, self.on_state)

    def on_state(self, _key: str, msg: PlantState) -> None:
        """Plant tick ``msg.seq`` (on Zenoh's thread): every node answers it."""
        if self.stop.is_set():
            return  # shutting down: no answer after the stop
        self.before_answer()
        for node in self.nodes:
            node.answer(msg)

    def spin(self, housekeeping: Callable[[], None]) -> None:
        while not self.stop.wait(TELEMETRY_PERIOD / 2):
            housekeeping()


Executor = RealtimeExecutor | LockstepExecutor
