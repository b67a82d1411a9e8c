"""`eciton bench tick`: the Python work of one plant or agent tick, timed in this process.

The plant's side of a tick of N agents: decode N answers, close the barrier, integrate, record
(the plant's half: JSON and frames down a pipe to a record writer process, plant/record_writer.py,
which writes the MCAP file in a temporary directory, as it does beside the plant), encode and
"publish" the next state. One agent's side: decode the state, step the firmware, encode its
force, with the paper's law and with the adaptive one. Both run the code the processes run
(PlantProcess's and AgentNode's message handlers), with publishers that encode each message and
drop it instead of handing it to Zenoh. No bus,
thread or socket is on the timed path (the writer works beside it), so these are the hot-cache
costs; `eciton bench lockstep` measures the same work in place, where the transport, process
switches and cold caches come on top.

The real-time plant's tick is timed the same way: N forces a tick handed to its stepper as the
Bus's drain gives them (plain values, with arrival times inside the tick; plant.realtime), each
admitted, applied at its physics step, the ten physics steps integrated, the tick recorded and
the next state "published". Per force, it is the figure of the plant's cost that has to stay
small as N grows; the drain's own cost (reading each Zenoh sample) and Zenoh's come on top in
a run, where `eciton bench runtime` measures the whole.

A firmware in a run sleeps between its ticks, so it is also timed that way: one agent's
real-time tick (AgentNode.tick: take the state, step, encode the force) after a sleep of one
control period, as its fixed-rate loop does. It takes longer than the hot tick: while a process
sleeps its caches go cold, and on a VM an idle vCPU is descheduled by the host. That cold tick,
not the hot one, is what an agent process pays.

Measures and reports; it asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from agent_fw.firmware import AgentConfig
from agent_fw.node import AgentNode
from bus.keys import RunKeys
from bus.messages import AgentForce, AgentHardware, Message, PlantState, decode, encode
from bus.session import BusConfig
from deploy import scenario_args
from plant.core import PlantConfig
from plant.model import rim_points
from plant.process import PlantProcess, PlantRunConfig
from plant.realtime import RealtimeStepper
from plant.record import RunRecorder
from plant.record_writer import WriterProcess

DEFAULT_AGENTS = (1, 4, 16, 64)
DEFAULT_TICKS = 2000
REPEATS = 5  # the figure is the median of this many timed passes
COLD_TICKS = 200  # real-time ticks timed after a sleep each (at most --ticks)
COLD_SLEEP = 0.01  # [s] the sleep before each: one period at 100 Hz


class _DroppingPublisher:
    """Stands in for a bus publisher: encodes like the real one, sends nothing."""

    def put(self, msg: Message) -> None:
        encode(msg)

    def put_raw(self, payload: bytes) -> None:
        pass  # encoded already


def _members_on_the_rim(plant: PlantProcess, n: int) -> list[str]:
    """Make n agents, evenly spaced on the rim, members of the plant (token and declaration,
    as if they had joined); their ids."""
    ids = [f"a{i}" for i in range(n)]
    r = [tuple(map(float, p)) for p in rim_points([360.0 * i / n for i in range(n)], 0.2)]
    plant.presence.live.update(ids)
    plant.presence.hardware.update({a: AgentHardware(a, p) for a, p in zip(ids, r, strict=True)})
    return ids


def plant_tick_us(n: int, ticks: int, out_dir: Path) -> float:
    """Median microseconds per lockstep tick of the plant with n agents answering at once."""
    config = PlantRunConfig(
        run="bench-tick",
        bus=BusConfig(),
        record_path=out_dir / f"plant-{n}.mcap",
        clock="lockstep",
        plant=PlantConfig(physics_dt=0.01, duration=1e9, end_on_settle=False),
    )
    plant = PlantProcess(config)
    passes = []
    with RunRecorder(config.record_path, {}, writer=WriterProcess) as recorder:
        dropping = _DroppingPublisher()
        plant.wire(recorder, dropping, dropping, dropping)
        barrier = plant.barrier
        assert barrier is not None
        ids = _members_on_the_rim(plant, n)
        with plant.cond:
            barrier.open()
        for _ in range(REPEATS):
            # The answers are encoded before the clock starts: only the plant's work is timed.
            first = barrier.open_tick
            payloads = [
                [encode(AgentForce(a, first + k, (0.1, 0.0), 0.0, 1e-4)) for a in ids]
                for k in range(ticks)
            ]  # fmt: skip
            started = time.perf_counter()
            for answers in payloads:
                for payload in answers:
                    barrier.on_force(decode(payload, AgentForce), time.monotonic())
            passes.append((time.perf_counter() - started) / ticks)
            if barrier.open_tick != first + ticks:  # every tick must have closed on its answers
                raise RuntimeError(f"the plant is at tick {barrier.open_tick}, not {first + ticks}")
    return 1e6 * statistics.median(passes)


class _HandedInbox:
    """Stands in for the real-time plant's force inbox: the rows of one tick, handed over."""

    foreign_stamps = 0

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def drain_forces(self) -> list[tuple]:
        rows, self.rows = self.rows, []
        return rows


def realtime_plant_tick_us(n: int, ticks: int, out_dir: Path) -> float:
    """Median microseconds per real-time plant tick with n forces arriving in it."""
    config = PlantRunConfig(
        run="bench-tick-rt",
        bus=BusConfig(),
        record_path=out_dir / f"plant-rt-{n}.mcap",
        clock="realtime",
        expected_agents=n,
        plant=PlantConfig(duration=1e9, end_on_settle=False),
    )
    plant = PlantProcess(config)
    inbox = _HandedInbox()
    passes = []
    with RunRecorder(config.record_path, {}, writer=WriterProcess) as recorder:
        dropping = _DroppingPublisher()
        plant.wire(recorder, dropping, dropping, dropping, inbox)
        stepper = plant.driver
        assert isinstance(stepper, RealtimeStepper)
        ids = _members_on_the_rim(plant, n)
        stepper.members = plant.presence.live_now()
        period = config.plant.tick_period
        for _ in range(REPEATS):
            elapsed = 0.0
            for _ in range(ticks):
                k = plant.core.seq
                # The tick just past ended 0.5 ms ago; its forces came 1-6 ms into it,
                # answering the state before: admitted, and fresh when they act.
                stepper.t0 = time.monotonic() - (k + 1) * period - 5e-4
                start = stepper.t0 + k * period
                inbox.rows = [
                    (a, max(0, k - 1), 0.1, 0.0, 1e-4, start + 1e-3 + 1e-5 * j, "")
                    for j, a in enumerate(ids)
                ]
                started = time.perf_counter()
                stepper.close_tick(0.0)
                elapsed += time.perf_counter() - started
            passes.append(elapsed / ticks)
        if stepper.forces_received != REPEATS * ticks * n:
            raise RuntimeError(f"the plant took {stepper.forces_received} forces")
        if len(plant.core.forces) != n:  # every agent's force held: none went stale
            raise RuntimeError(f"{len(plant.core.forces)} of {n} forces held")
    return 1e6 * statistics.median(passes)


def _booted_agent(clock: str, controller: str = "decentralized") -> AgentNode:
    """One agent's node, calibrated, publishing to _DroppingPublishers: no bus."""
    config = AgentConfig(agent_id="a0", r_i=(0.2, 0.0), controller=controller)
    agent = AgentNode(config, RunKeys("bench-tick"), clock)
    agent.boot()
    agent.force_pub = agent.telemetry_pub = _DroppingPublisher()
    return agent


def agent_tick_us(ticks: int, controller: str = "decentralized") -> float:
    """Median microseconds per lockstep tick of one agent (decode, firmware step, encode)."""
    agent = _booted_agent("lockstep", controller)
    z = (0.1, -0.2, 0.3)
    passes = []
    seq = 0
    for _ in range(REPEATS):
        payloads = [encode(PlantState(seq + k, (seq + k) / 100.0, z, z, z, z, True))
                    for k in range(ticks)]  # fmt: skip
        seq += ticks
        started = time.perf_counter()
        for payload in payloads:
            agent.answer(decode(payload, PlantState))
        passes.append((time.perf_counter() - started) / ticks)
        if agent.published != seq:  # one force per state
            raise RuntimeError(f"the agent answered {agent.published} of {seq} states")
    return 1e6 * statistics.median(passes)


def agent_tick_after_sleep_us(
    ticks: int, sleep: float = COLD_SLEEP, controller: str = "decentralized"
) -> float:
    """Median microseconds of one agent's real-time tick, each after ``sleep`` seconds idle."""
    agent = _booted_agent("realtime", controller)
    z = (0.1, -0.2, 0.3)
    payloads = [encode(PlantState(k, k / 100.0, z, z, z, z)) for k in range(ticks)]
    times = []
    for payload in payloads:
        time.sleep(sleep)  # idle, as between two ticks of a fixed-rate loop
        started = time.perf_counter()
        agent.feed_state(decode(payload, PlantState), time.monotonic())
        agent.tick(time.monotonic())
        times.append(time.perf_counter() - started)
    if agent.published != ticks:  # one force per tick
        raise RuntimeError(f"the agent answered {agent.published} of {ticks} ticks")
    return 1e6 * statistics.median(times)


SPEED_PROBE_TICKS = 1000


def machine_speed_us() -> float:
    """This machine's Python speed as the benches read it: one agent's hot tick, in us.

    A shared VM's speed moves from hour to hour, and every real-time and lockstep figure moves
    with it. `eciton bench runtime` and `eciton bench lockstep` print it before and after their
    runs, so that a slower machine can be told from slower code.
    """
    return agent_tick_us(SPEED_PROBE_TICKS)


def speed_line(before: float, after: float) -> str:
    return (
        f"machine speed: one agent's hot tick in this process (eciton bench tick) {before:.1f} us "
        f"before the runs, {after:.1f} us after"
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tick",
        help="the Python work of one tick (the plant in lockstep and in real time, an agent), "
        "without the bus",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--agents",
        type=scenario_args.count_list,
        default=list(DEFAULT_AGENTS),
        metavar="N,N,...",
        help="swarm sizes for the plant's side (1,4,16,64)",
    )
    p.add_argument(
        "--ticks",
        type=scenario_args.positive_int,
        default=DEFAULT_TICKS,
        metavar="K",
        help=f"ticks per timed pass, {REPEATS} passes each ({DEFAULT_TICKS})",
    )
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="eciton-bench-tick-") as tmp:
        plant = {n: plant_tick_us(n, args.ticks, Path(tmp)) for n in args.agents}
        realtime = {n: realtime_plant_tick_us(n, args.ticks, Path(tmp)) for n in args.agents}
    agent = agent_tick_us(args.ticks)
    cold_ticks = min(args.ticks, COLD_TICKS)
    agent_cold = agent_tick_after_sleep_us(cold_ticks)
    adaptive = agent_tick_us(args.ticks, "adaptive")
    adaptive_cold = agent_tick_after_sleep_us(cold_ticks, controller="adaptive")
    if args.json:
        print(json.dumps({
            "ticks": args.ticks,
            "plant_tick_us": plant,
            "realtime_plant_tick_us": realtime,
            "agent_tick_us": agent,
            "agent_tick_after_sleep_us": agent_cold,
            "adaptive_agent_tick_us": adaptive,
            "adaptive_agent_tick_after_sleep_us": adaptive_cold,
        }))  # fmt: skip
        return 0
    print(f"one plant tick in this process, no bus (median of {REPEATS} x {args.ticks} ticks)")
    print(f"{'':>4} {'lockstep':>29}   {'real time':>29}")
    print(f"{'N':>4} {'plant us/tick':>14} {'per answer us':>14}   "
          f"{'plant us/tick':>14} {'per force us':>14}")  # fmt: skip
    for n, us in plant.items():
        rt = realtime[n]
        print(f"{n:>4} {us:14.1f} {us / n:14.1f}   {rt:14.1f} {rt / n:14.2f}")
    print(f"one agent: {agent:.1f} us/tick (decode state, firmware step, encode force)")
    print(
        f"one agent, real-time tick after {COLD_SLEEP * 1e3:.0f} ms asleep as in a run: "
        f"{agent_cold:.1f} us (median of {cold_ticks}; {agent_cold / agent:.1f}x the hot tick)"
    )
    print(
        f"one agent with the adaptive law (--controller adaptive): {adaptive:.1f} us/tick hot, "
        f"{adaptive_cold:.1f} us after {COLD_SLEEP * 1e3:.0f} ms asleep"
    )
    return 0
