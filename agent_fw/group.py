"""Several agents in one process: what they share, and the rules a group obeys.

On a small machine the cost of an agent's tick is not its firmware (tens of microseconds) but
waking its process: a Zenoh network thread, a Python thread, the interpreter's cold caches
(about 150 us of CPU per agent tick with one process per agent, 12-18 us when 16-32 agents
share one process and one subscriber). `eciton run --agents-per-process K` puts K agents in
each process (`--members` on the agent's command line), so a swarm of hundreds fits on a
laptop. Such a process is one executor with K nodes (agent_fw/process.py); one agent per
process is the same with one node.

Each agent keeps everything that makes it an agent (its AgentNode): its own Firmware
(calibration with its own noise stream, watchdog, saturation, rate limit), its own force and
telemetry keys and its own liveliness token, so the plant, the record and the coordinator see K
agents exactly as they see K processes, and the wire protocol is unchanged. What they share:

- the session and the subscriptions to the plant's state and events (one message wakes the
  process once, and each node steps on it in turn, in the order given);
- in real time, the clock: one fixed-rate loop steps every node at each tick, so they tick in
  phase where separate processes would each keep their own phase (hence one rate);
- the process: a signal to it (Ctrl-C, a fault injection's SIGKILL or SIGSTOP) reaches every
  agent at once. Use one process per agent (the default) to kill agents one by one.
"""

from __future__ import annotations

from collections.abc import Sequence

from agent_fw.firmware import AgentConfig


def check_members(configs: Sequence[AgentConfig]) -> None:
    """ValueError unless ``configs`` are at least one agent with unique ids."""
    if not configs:
        raise ValueError("an agent process needs at least one agent")
    ids = [c.agent_id for c in configs]
    if len(set(ids)) != len(ids):
        raise ValueError(f"agent ids in a group must be unique, got {ids}")
