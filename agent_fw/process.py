"""The agent process: one Bus, one executor, its nodes, and how the process starts and stops.

`eciton agent ...` (or `python -m agent_fw ...`) runs this (agent_fw/main.py reads the command
line). Boot calibrates every node (refusing to start on a degenerate attachment point), then
the process opens its session, declares each node's ports, subscribes once to the plant's state
(the executor) and events (here), declares the tokens and spins the executor until stopped.
It subscribes to the plant's state, events and (centralized) its own commands only, never to
another agent. SIGTERM / SIGINT, the plant's end-of-run event or the parent's exit shut it down:
a last zero force (real time), the liveliness tokens withdrawn, the session closed within a
bounded time, and each agent's counters printed as one JSON line.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Sequence

import setproctitle

from agent_fw.control_law import DegenerateFormationError
from agent_fw.executor import TELEMETRY_PERIOD, Executor, LockstepExecutor, RealtimeExecutor
from agent_fw.firmware import AgentConfig
from agent_fw.group import check_members
from agent_fw.live_faults import LiveFaults, firmware_takes
from agent_fw.node import CLOCKS, AgentNode
from bus.keys import RunKeys
from bus.messages import PlantEvent
from bus.session import Bus, BusConfig

logger = logging.getLogger(__name__)

EXIT_DEGENERATE = 3


PR_SET_NAME = 15  # linux/prctl.h: the calling thread's name, /proc/PID/comm (15 bytes)


def set_process_title(agent_ids: Sequence[str], run: str | None = None) -> str:
    """Name this process after the robots it runs and their run: its title (what ``ps -o
    args`` and ``/proc/PID/cmdline`` show) becomes ``eciton-agent <ids> run <run>``, and the
    kernel's 15-byte ``comm`` (``ps -o comm``, ``top``) ``eciton-<id>`` (``eciton-<first>+<n>``
    for a group). Call it on the main thread before any other starts (threads inherit it).
    Returns the comm set ("" if prctl is unavailable)."""
    ids = ",".join(agent_ids) if len(agent_ids) <= 4 else f"{agent_ids[0]}..{agent_ids[-1]}"
    setproctitle.setproctitle(f"eciton-agent {ids or '-'}" + (f" run {run}" if run else ""))
    first = agent_ids[0] if agent_ids else "agent"
    name = f"eciton-{first}" + (f"+{len(agent_ids) - 1}" if len(agent_ids) > 1 else "")
    name = name[:15]
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(PR_SET_NAME, ctypes.c_char_p(name.encode()), 0, 0, 0) != 0:
            return ""
    except (OSError, AttributeError):
        return ""
    return name


class AgentProcess:
    """One process: ``configs`` as nodes of one executor on one Bus (one agent, or a group)."""

    def __init__(
        self,
        configs: AgentConfig | Sequence[AgentConfig],
        run: str,
        bus_config: BusConfig,
        clock: str,
    ) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        configs = [configs] if isinstance(configs, AgentConfig) else list(configs)
        check_members(configs)
        self.keys = RunKeys(run)
        self.bus_config = bus_config
        self.clock = clock
        self.stop = threading.Event()
        self.stop_reason = ""
        self.exit_with_parent = False
        self.live: LiveFaults | None = None  # faults injected while the run goes, on SIGUSR1
        self._parent = os.getppid()
        self._next_housekeeping = 0.0
        alone = len(configs) == 1
        self.nodes = [
            AgentNode(c, self.keys, clock, alone=alone, on_leave=self.request_stop) for c in configs
        ]
        self._by_id = {node.config.agent_id: node for node in self.nodes}
        executor = RealtimeExecutor if clock == "realtime" else LockstepExecutor
        self.executor: Executor = executor(self.nodes, self.keys, self.stop)
        self._live_lock = threading.Lock()  # lockstep: taken on Zenoh's thread and this one
        if isinstance(self.executor, LockstepExecutor):  # on the tick, not every half second
            self.executor.before_answer = self.take_live_faults

    def request_stop(self, reason: str) -> None:
        if not self.stop.is_set():
            self.stop_reason = reason
            self.stop.set()

    def _on_event(self, _key: str, msg: PlantEvent) -> None:
        if msg.kind == "end":
            self.request_stop(f"plant ended the run ({msg.detail or 'end'})")
        elif msg.kind == "join":
            node = self._by_id.get(msg.agent_id)
            if node is not None:
                node.joined = True  # the plant holds its declaration: no more repeats

    def housekeeping(self) -> None:
        """Once a TELEMETRY_PERIOD of wall time: the telemetry of every node the plant has
        counted in (its `join` event came), and the hardware declaration again of each node it
        has not (telemetry before that can reach the plant ahead of the token and the
        declaration, on a subscriber that Zenoh announced first, and be refused as from no
        one); is the parent alive? And at each call, the live faults signalled since the
        last."""
        self.take_live_faults()
        wall = time.monotonic()
        if wall < self._next_housekeeping:
            return
        self._next_housekeeping = wall + TELEMETRY_PERIOD
        for node in self.nodes:
            if node.joined:
                node.publish_telemetry()
            else:
                node.declare_hardware()
        if self.exit_with_parent and os.getppid() != self._parent:
            self.request_stop("parent process exited")

    def take_live_faults(self) -> None:
        """Once signalled, hand each new live fault to the nodes it hits whose firmware
        carries it out (agent_fw/live_faults.py)."""
        live = self.live
        if live is None or not live.signalled:
            return
        alone = len(self.nodes) == 1
        with self._live_lock:
            for n, fault in live.take():
                if not firmware_takes(str(fault.get("kind")), alone):
                    continue
                for agent_id in fault.get("agents") or ():
                    node = self._by_id.get(agent_id)
                    if node is not None:
                        live.acknowledge(n, agent_id, node.add_live_fault(fault))

    def run(self) -> int:
        """Boot every node, run until stopped, shut every node down. The exit code."""
        r_hats = []
        for node in self.nodes:
            try:
                r_hats.append(node.boot())
            except DegenerateFormationError as exc:
                group = f" (and with it its group of {len(self.nodes)})" if self.nodes[1:] else ""
                print(
                    f"agent {node.config.agent_id}: refusing to start{group}: {exc}",
                    file=sys.stderr,
                )
                return EXIT_DEGENERATE
        with Bus(self.bus_config) as bus:
            for node, r_hat in zip(self.nodes, r_hats, strict=True):
                node.declare(bus, r_hat)
            # Subscribed before any token is declared: the plant's first tick reaches everyone.
            self.executor.attach(bus)
            bus.subscribe(self.keys.events, PlantEvent, self._on_event)
            for node in self.nodes:
                node.go_live(bus)
            try:
                self.executor.spin(self.housekeeping)
            finally:
                self.request_stop(self.stop_reason or "stopped")
                for node in self.nodes:
                    node.finish()
            closed = bus.close(timeout=2.0)
        for node in self.nodes:
            print(json.dumps(node.status(self.stop_reason, closed)), flush=True)
        return 0
