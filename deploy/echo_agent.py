"""An echo agent for benchmarks: the least an agent process can do on the same bus.

`python -m deploy.echo_agent` takes the agent's command line (agent_fw.main's options; it uses
--run, --id, --r / --angle, --rate, --connect, --lease-ms and ignores the rest) and, on its own
fixed-rate loop like the firmware's, answers the newest plant state with a zero force tagged
with that state's seq. No calibration, firmware, watchdog, arrival stamp or telemetry: what an
`eciton bench runtime --echo-agents` run measures is the floor that one process per agent, the
bus and this machine's scheduler leave to any agent, beside the bare loop's own floor.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

from agent_fw.clock import FixedRateLoop
from agent_fw.main import add_arguments, config_from_args, connect_endpoints
from bus.keys import RunKeys
from bus.messages import AgentForce, PlantEvent, PlantState
from bus.scheduling import check_priority, set_realtime_priority
from bus.session import Bus, BusConfig
from bus.signals import StopSignals


def run(args: argparse.Namespace) -> int:
    if args.members is not None:
        print("python -m deploy.echo_agent: error: one agent per process (no --members)",
              file=sys.stderr)  # fmt: skip
        return 2
    keys = RunKeys(args.run)
    agent = config_from_args(args)  # the firmware's reading of --id, --r / --angle, --rate
    set_realtime_priority(check_priority(args.rt_priority))  # as the firmware does
    agent_id, r_i = agent.agent_id, agent.r_i
    stop = threading.Event()
    config = BusConfig(
        mode="client",
        connect=connect_endpoints(args),
        lease_ms=args.lease_ms,
        connect_timeout_ms=int(args.connect_timeout * 1000),
    )

    def on_event(_key: str, msg: PlantEvent) -> None:
        if msg.kind == "end":
            stop.set()

    with StopSignals(lambda _name: stop.set()), Bus(config) as bus:
        force_pub = bus.publisher(keys.force(agent_id))
        state_in = bus.latest(keys.state, PlantState)
        bus.subscribe(keys.events, PlantEvent, on_event)
        bus.declare_token(keys.alive(agent_id))
        newest: list[PlantState] = []
        parent = os.getppid()

        def tick(_now: float) -> None:
            if args.exit_with_parent and os.getppid() != parent:
                stop.set()  # the launcher is gone
            msg = state_in.take()
            if msg is not None:
                newest[:] = [msg]
            if newest:
                force_pub.put(
                    AgentForce(agent_id, newest[0].seq, (0.0, 0.0), r_i, time.monotonic())
                )

        FixedRateLoop(agent.rate).run(tick, stop)
        bus.close(timeout=2.0)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.echo_agent", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
