"""The centralized coordinator: the paper's benchmark controller (eq. 8) as one process.

It is allowed the communication the decentralized law does without: every agent publishes its
measured attachment point r_hat_i at boot; the coordinator builds the full Jacobian J from the
agents present, computes J+ (again whenever an agent joins or leaves), and on each plant state
publishes each agent's force command f_i = (J+ phi(e))_i, tagged with the state's seq. Agent
firmware in centralized mode applies the command through its own saturation and watchdog.

The control computation (CentralizedLaw) is independent of the bus, so it can be timed and
tested on its own.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time

import numpy as np

from agent_fw.control_law import DegenerateFormationError, Gains, centralized_pinv, phi
from bus import security_options
from bus.keys import RunKeys
from bus.messages import AgentAttachment, ForceCommand, PlantEvent, PlantState
from bus.scheduling import check_priority, set_realtime_priority
from bus.session import Bus, BusConfig, BusError
from bus.signals import StopSignals

logger = logging.getLogger(__name__)


class CentralizedLaw:
    """f = J+ phi(e) for the agents currently present (eq. 8)."""

    def __init__(self, gains: Gains) -> None:
        self.gains = gains
        self.r_hat: dict[str, np.ndarray] = {}
        self.present: set[str] = set()
        self.ids: list[str] = []
        self.J_pinv: np.ndarray | None = None
        self.rebuilds = 0

    def set_attachment(self, agent_id: str, r_hat) -> bool:
        r = np.asarray(r_hat, dtype=float)
        old = self.r_hat.get(agent_id)
        self.r_hat[agent_id] = r
        return old is None or not np.array_equal(old, r)

    def set_present(self, agent_id: str, present: bool) -> None:
        (self.present.add if present else self.present.discard)(agent_id)

    def rebuild(self) -> None:
        """Recompute J+ for the present agents whose attachment is known."""
        ids = sorted(a for a in self.present if a in self.r_hat)
        self.ids = ids
        self.rebuilds += 1
        if len(ids) < 2:
            self.J_pinv = None  # eq. 6 is under-actuated for N < 2: command nothing
            return
        try:
            self.J_pinv = centralized_pinv(np.stack([self.r_hat[a] for a in ids]))
        except DegenerateFormationError as exc:
            logger.warning("cannot build J+ for %s: %s", ids, exc)
            self.J_pinv = None

    def forces(self, e, e_dot) -> dict[str, np.ndarray]:
        if self.J_pinv is None:
            return {}
        f = (self.J_pinv @ phi(np.asarray(e), np.asarray(e_dot), self.gains)).reshape(-1, 2)
        return dict(zip(self.ids, f, strict=True))


class CoordinatorProcess:
    """The coordinator's process: the agents' attachments and presence in, commands out.

    Attachments and liveliness changes are not handled by callbacks of their own but drained,
    in arrival order, when a state comes in: Zenoh keeps one link's messages in order but runs
    each subscriber's callback on its own thread, and an agent's attachment and token reach the
    plant (which then publishes tick 0 with that agent counted in) before that tick's state
    reaches us. Drained first, they are always in the J+ that answers the state; as callbacks
    they could lose the race to it, and the agent would get no command for the tick (a barrier
    timeout in lockstep).
    """

    def __init__(self, run: str, bus_config: BusConfig, gains: Gains) -> None:
        self.keys = RunKeys(run)
        self.bus_config = bus_config
        self.law = CentralizedLaw(gains)
        self.stop = threading.Event()
        self.compute_s: list[float] = []
        self.commands = 0

    def _update_agents(self) -> None:
        """Apply the attachments and liveliness changes that arrived since the last state."""
        changed = False
        # Attachments first: an agent publishes its attachment before it declares its token, so
        # any liveliness change drained with it is newer (a withdrawal then wins).
        for _key, msg in self.attachments_in.drain():
            # An attachment also makes its agent present: the token's news may come after the
            # state that counts the agent in.
            changed = self.law.set_attachment(msg.agent_id, msg.r_hat) or changed
            if msg.agent_id not in self.law.present:
                self.law.set_present(msg.agent_id, True)
                changed = True
        for key, alive in self.alive_in.drain():
            try:
                agent_id = self.keys.agent_id_from_key(key)
            except ValueError:
                continue
            self.law.set_present(agent_id, alive)
            changed = True
        if changed:
            self.law.rebuild()

    def _on_state(self, _key: str, msg: PlantState) -> None:
        self._update_agents()
        started = time.perf_counter()
        forces = self.law.forces(msg.e, msg.e_dot)
        self.compute_s.append(time.perf_counter() - started)
        for agent_id, f in forces.items():
            self.bus.put(
                self.keys.command(agent_id),
                ForceCommand(agent_id, msg.seq, (float(f[0]), float(f[1]))),
            )
            self.commands += 1

    def _on_event(self, _key: str, msg: PlantEvent) -> None:
        if msg.kind == "end":
            self.stop.set()

    def run(self) -> dict:
        with Bus(self.bus_config) as bus:
            self.bus = bus
            self.attachments_in = bus.inbox(self.keys.all_attachments, AgentAttachment)
            self.alive_in = bus.liveliness_inbox(self.keys.all_alive)
            bus.subscribe(self.keys.events, PlantEvent, self._on_event)
            bus.subscribe(self.keys.state, PlantState, self._on_state)
            bus.declare_token(self.keys.coordinator_alive)
            while not self.stop.wait(0.5):
                pass
            bus.close(timeout=2.0)
        c = np.asarray(self.compute_s or [0.0]) * 1e6
        return {
            "commands": self.commands,
            "rebuilds": self.law.rebuilds,
            "compute_p50_us": float(np.percentile(c, 50)),
            "compute_p99_us": float(np.percentile(c, 99)),
        }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agent_fw.coordinator", description=__doc__)
    p.add_argument("--run", required=True)
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    p.add_argument("--kp", type=float, default=Gains().K_p)
    p.add_argument("--kd", type=float, default=Gains().K_d)
    p.add_argument(
        "--rt-priority", type=int, default=0, metavar="P", help="SCHED_FIFO at P (0: time-sharing)"
    )
    security_options.add_client_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    try:
        security = security_options.client_fields(args, "coordinator")
        set_realtime_priority(check_priority(args.rt_priority))  # before any thread starts
    except ValueError as exc:
        print(f"coordinator: error: {exc}", file=sys.stderr)
        return 2
    coordinator = CoordinatorProcess(
        args.run,
        BusConfig(mode="client", connect=tuple(args.connect), connect_timeout_ms=20000, **security),
        Gains(K_p=args.kp, K_d=args.kd),
    )
    try:
        with StopSignals(lambda _name: coordinator.stop.set()):
            summary = coordinator.run()
    except BusError as exc:
        msg = security_options.open_error("coordinator", security, tuple(args.connect), exc)
        print(f"coordinator: error: {msg}", file=sys.stderr)
        return 4
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
