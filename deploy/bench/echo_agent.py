"""An echo agent for benchmarks: the least an agent process can do on the same bus.

`python -m deploy.bench.echo_agent` takes the agent's command line (agent_fw.main's options; it
uses --run, --id, --members, --r / --angle, --rate, --clock, --connect, --lease-ms,
--rt-priority, --exit-with-parent and ignores the rest) and answers plant states with a zero
force tagged with the state's seq, as the firmware's clocks do: in real time on its own
fixed-rate loop, with the newest state; in lockstep on each state's arrival. With several
agents (--members, `--agents-per-process K`) it runs them as a group does (agent_fw/group.py):
one session, one state subscription, one loop, each member answering in turn on its own key
with its own token. No calibration, firmware,
watchdog, arrival stamp or telemetry. What it measures is the floor that one process per agent,
the bus and this machine's scheduler leave to any agent: `eciton bench runtime --echo-agents`
(and --echo-floor) run it through the launcher in real time, and `eciton bench lockstep
--floor` runs it in lockstep beside a bare barrier (deploy/bench/floor.py). It is the only echo
agent of the benches.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

from agent_fw.clock import FixedRateLoop
from agent_fw.main import add_arguments, apply_config, bus_config_from_args, configs_from_args
from bus.keys import RunKeys
from bus.messages import AgentForce, AgentHardware, PlantEvent, PlantState
from bus.scheduling import check_priority, set_realtime_priority
from bus.session import Bus
from bus.signals import StopSignals

PARENT_POLL = 0.5  # [s] how often a lockstep echo agent looks for its parent


def run(args: argparse.Namespace) -> int:
    try:
        apply_config(args)  # --config: the run's configuration file, as the firmware reads it
    except ValueError as exc:
        print(f"python -m deploy.bench.echo_agent: error: {exc}", file=sys.stderr)
        return 2
    keys = RunKeys(args.run)
    agents = configs_from_args(args)  # the firmware's reading of --id / --members, --r, --rate
    set_realtime_priority(check_priority(args.rt_priority))  # as the firmware does
    stop = threading.Event()
    config = bus_config_from_args(args)  # as the firmware joins: endpoints and credentials
    parent = os.getppid()

    def parent_gone() -> bool:
        return bool(args.exit_with_parent) and os.getppid() != parent

    def on_event(_key: str, msg: PlantEvent) -> None:
        if msg.kind == "end":
            stop.set()

    with StopSignals(lambda _name: stop.set()), Bus(config) as bus:
        members = [(a.agent_id, bus.publisher(keys.force(a.agent_id))) for a in agents]
        for i, a in enumerate(agents):  # declared before the token
            hardware_pub = bus.publisher(keys.hardware(a.agent_id))
            if i == 0:  # one wait for the plant's subscription to every agent's key
                hardware_pub.wait_for_subscribers(5.0)
            hardware_pub.put(AgentHardware(a.agent_id, a.r_i, a.f_max))
        bus.subscribe(keys.events, PlantEvent, on_event)

        def answer(seq: int) -> None:
            for agent_id, force_pub in members:  # in the order given, as a group steps
                force_pub.put(AgentForce(agent_id, seq, (0.0, 0.0), time.monotonic()))

        if args.clock == "lockstep":
            bus.subscribe(keys.state, PlantState, lambda _key, msg: answer(msg.seq))
            for agent_id, _ in members:
                bus.declare_token(keys.alive(agent_id))
            while not stop.wait(PARENT_POLL):
                if parent_gone():
                    break
        else:
            state_in = bus.latest(keys.state, PlantState)
            for agent_id, _ in members:
                bus.declare_token(keys.alive(agent_id))
            newest: list[PlantState] = []

            def tick(_now: float) -> None:
                if parent_gone():
                    stop.set()
                msg = state_in.take()
                if msg is not None:
                    newest[:] = [msg]
                if newest:
                    answer(newest[0].seq)

            FixedRateLoop(agents[0].rate).run(tick, stop)
        bus.close(timeout=2.0)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.bench.echo_agent", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
