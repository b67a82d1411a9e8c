"""Several agents in one process: one Zenoh session, one subscription to the plant's state.

On a small machine the cost of an agent's tick is not its firmware (tens of microseconds) but
waking its process: a Zenoh network thread, a Python thread, the interpreter's cold caches
(ZENOH-NOTES: about 150 us of CPU per agent tick with one process per agent, 12-18 us when
16-32 agents share one process and one subscriber). `eciton run --agents-per-process K` puts
K agents in each process, so a swarm of hundreds fits on a laptop.

Each agent keeps everything that makes it an agent: its own Firmware (calibration with its own
noise stream, watchdog, saturation, rate limit), its own force and telemetry keys and its own
liveliness token, so the plant, the record and the coordinator see K agents exactly as they see
K processes, and the wire protocol is unchanged. What they share:

- the session and the subscriptions to the plant's state and events (one message wakes the
  process once, and each member steps on it in turn, in the order given);
- in real time, the clock: one fixed-rate loop steps every member at each tick, so members tick
  in phase where separate processes would each keep their own phase;
- the process: a signal to it (Ctrl-C, a fault injection's SIGKILL or SIGSTOP) reaches every
  member at once. Use one process per agent (the default) to kill agents one by one.
"""

from __future__ import annotations

import os
import sys
import threading

from agent_fw.clock import FixedRateLoop
from agent_fw.control_law import DegenerateFormationError
from agent_fw.firmware import AgentConfig
from agent_fw.main import CLOCKS, EXIT_DEGENERATE, TELEMETRY_PERIOD, AgentProcess
from bus.keys import RunKeys
from bus.messages import PlantEvent, PlantState
from bus.session import Bus, BusConfig, Latest


class AgentGroup:
    """K agents' firmware wired to one Bus; the same lifecycle as one AgentProcess."""

    def __init__(
        self, configs: list[AgentConfig], run: str, bus_config: BusConfig, clock: str
    ) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        if not configs:
            raise ValueError("an agent group needs at least one agent")
        ids = [c.agent_id for c in configs]
        if len(set(ids)) != len(ids):
            raise ValueError(f"agent ids in a group must be unique, got {ids}")
        rates = {c.rate for c in configs}
        if clock == "realtime" and len(rates) > 1:
            raise ValueError(f"agents in a group share one loop: one rate, got {sorted(rates)}")
        self.keys = RunKeys(run)
        self.bus_config = bus_config
        self.clock = clock
        self.members = [AgentProcess(c, run, bus_config, clock) for c in configs]
        self.stop = threading.Event()
        self.stop_reason = ""
        self.exit_with_parent = False
        self._parent = os.getppid()

    def request_stop(self, reason: str) -> None:
        if not self.stop.is_set():
            self.stop_reason = reason
            self.stop.set()
        for member in self.members:
            member.request_stop(reason)

    # --- callbacks (Zenoh threads) ------------------------------------------------------
    def _on_event(self, _key: str, msg: PlantEvent) -> None:
        if msg.kind == "end":
            self.request_stop(f"plant ended the run ({msg.detail or 'end'})")

    def _on_state_lockstep(self, key: str, msg: PlantState) -> None:
        for member in self.members:
            member._on_state_lockstep(key, msg)

    # --- drivers ------------------------------------------------------------------------
    def _check_parent(self) -> None:
        if self.exit_with_parent and os.getppid() != self._parent:
            self.request_stop("parent process exited")

    def _run_realtime(self, state_in: Latest[PlantState]) -> None:
        loop = FixedRateLoop(self.members[0].config.rate)
        for member in self.members:
            member.loop_stats = loop.stats  # one loop: its timing is every member's
        next_check = 0.0

        def tick(now: float) -> None:
            nonlocal next_check
            msg = state_in.take()
            if msg is not None:
                arrived = state_in.last_arrival
                for member in self.members:
                    member.feed_state(msg, now if arrived is None else arrived)
            for member in self.members:
                member.tick(now)
            if now >= next_check:
                next_check = now + TELEMETRY_PERIOD
                self._check_parent()

        loop.run(tick, self.stop)

    def _run_lockstep(self) -> None:
        while not self.stop.wait(TELEMETRY_PERIOD / 2):
            for member in self.members:
                member._housekeeping()
            self._check_parent()

    def run(self) -> int:
        """Boot every member, run until stopped, shut every member down. The exit code."""
        r_hats = []
        for member in self.members:
            try:
                r_hats.append(member.boot())
            except DegenerateFormationError as exc:
                print(
                    f"agent {member.config.agent_id}: refusing to start (and with it its "
                    f"group of {len(self.members)}): {exc}",
                    file=sys.stderr,
                )
                return EXIT_DEGENERATE
        with Bus(self.bus_config) as bus:
            # Subscribed before any token is declared: the plant's first tick reaches everyone.
            bus.subscribe(self.keys.events, PlantEvent, self._on_event)
            if self.clock == "realtime":
                state_in = bus.latest(self.keys.state, PlantState, stamp_arrival=True)
            else:
                bus.subscribe(self.keys.state, PlantState, self._on_state_lockstep)
            for member, r_hat in zip(self.members, r_hats, strict=True):
                member.attach(bus, r_hat, own_state=False)
            for member in self.members:
                member.go_live(bus)
            try:
                if self.clock == "realtime":
                    self._run_realtime(state_in)
                else:
                    self._run_lockstep()
            finally:
                self.request_stop(self.stop_reason or "stopped")
                for member in self.members:
                    member.finish()
            closed = bus.close(timeout=2.0)
        for member in self.members:
            member.stop_reason = self.stop_reason
            member.print_status(closed)
        return 0
