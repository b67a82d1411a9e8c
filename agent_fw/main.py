"""The agent process: one robot's firmware on its own clock, talking only to the plant.

`eciton agent ...` (or `python -m agent_fw ...`) runs this. Boot calibrates (refusing to start
on a degenerate attachment point), then the firmware steps at its own fixed rate on the
monotonic clock (real time) or once per plant tick (lockstep), and publishes its force.

Real time: the main thread's fixed-rate loop takes the newest state at each tick (Bus.latest
with arrival stamps: a two-line callback on Zenoh's thread keeps the newest sample and the
monotonic time it arrived, nothing else runs there and no thread is woken) and steps the
firmware. The watchdog ages the state from its arrival, and the dwell the agent reports (from
arrival to its force going out, so including the wait for this loop's next tick) lets the plant
separate the transport latency from the agent's own hold. Lockstep: the firmware's clock is
the plant's sim time, and the state callback itself steps it on that tick's data and answers
with a force tagged with the tick (no hand-off to another thread: it would cost a thread
wake-up per tick, the largest cost of a lockstep tick); the main thread only does
housekeeping. The step takes tens of microseconds, short enough for a Zenoh callback. It
subscribes to the plant's state and events only, never to another agent. SIGTERM / SIGINT, or
the plant's end-of-run event, shut it down: a last zero force, its liveliness token withdrawn,
the session closed within a bounded time, and its counters printed.

With --members the process runs several agents on one session (agent_fw/group.py); each is
still an AgentProcess, driven through boot / attach / go_live / finish as run() drives one.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent_fw.clock import FixedRateLoop, LoopStats
from agent_fw.control_law import DegenerateFormationError, Gains
from agent_fw.firmware import (
    CONTROLLERS,
    AgentConfig,
    Command,
    Firmware,
    Inputs,
    Outputs,
    Phase,
    PlantSample,
)
from bus.keys import RunKeys, validate_agent_id
from bus.messages import (
    AgentAttachment,
    AgentForce,
    AgentTelemetry,
    ForceCommand,
    PlantEvent,
    PlantState,
)
from bus.scheduling import check_priority, set_realtime_priority
from bus.session import Bus, BusConfig, Latest
from bus.signals import StopSignals

logger = logging.getLogger(__name__)

CLOCKS = ("realtime", "lockstep")
TELEMETRY_PERIOD = 1.0  # [s] of wall time
ATTACHMENT_WAIT = 5.0  # [s] wall: at most this long for the coordinator to be known
EXIT_DEGENERATE = 3


@dataclass
class _Mailbox:
    """The latest state and command the firmware steps on, and when each was received."""

    lock: threading.Lock
    state: PlantState | None = None
    state_received: float = 0.0
    command: ForceCommand | None = None
    command_received: float = 0.0


class AgentProcess:
    """Wires one Firmware to the bus and a clock. Holds no process-global state itself."""

    def __init__(self, config: AgentConfig, run: str, bus_config: BusConfig, clock: str) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        self.config = config
        self.keys = RunKeys(run)
        self.bus_config = bus_config
        self.clock = clock
        self.firmware = Firmware(config)
        self.stop = threading.Event()
        self.stop_reason = ""
        self.mail = _Mailbox(threading.Lock())
        self.loop_stats = LoopStats(config.period)
        self.last_seq = -1
        self.published = 0
        self._next_telemetry = 0.0
        self._parent = os.getppid()
        self.exit_with_parent = False
        # Lockstep: the firmware is stepped on the state callback's thread, under this lock
        # (shutdown comes from the main thread).
        self._step_lock = threading.Lock()
        self._held: Outputs | None = None  # the output of the last firmware step
        self._next_step = 0.0  # sim time of the next firmware step (its own rate)
        self._tick_state: PlantState | None = None  # the latest tick's state
        self._tick_started = 0.0  # monotonic time it arrived
        # Real time: the newest state / command, polled by the loop (Bus.latest).
        self._state_in: Latest[PlantState] | None = None
        self._command_in: Latest[ForceCommand] | None = None

    # --- callbacks (Zenoh threads) ------------------------------------------------------
    def _on_event(self, _key: str, msg: PlantEvent) -> None:
        if msg.kind == "end":
            self.request_stop(f"plant ended the run ({msg.detail or 'end'})")

    def request_stop(self, reason: str) -> None:
        if not self.stop.is_set():
            self.stop_reason = reason
            self.stop.set()

    # --- one control tick ---------------------------------------------------------------
    def _inputs(self, now: float, lockstep: bool) -> tuple[Inputs, float]:
        with self.mail.lock:
            state, t_state = self.mail.state, self.mail.state_received
            cmd, t_cmd = self.mail.command, self.mail.command_received
        sample = None
        if state is not None:
            # In lockstep the firmware's clock is sim time: the sample is as fresh as its tick.
            received = state.t if lockstep else t_state
            # The message's tuples as they are: phi() makes the arrays it needs.
            sample = PlantSample(state.seq, state.e, state.e_dot, received)
        command = None
        if cmd is not None:
            received = state.t if (lockstep and state is not None) else t_cmd
            command = Command(cmd.seq, cmd.f, received)
        return Inputs(sample, command), t_state

    def _publish(self, out: Outputs, t_state: float) -> None:
        seq = out.seq if out.seq >= 0 else self.last_seq
        if seq < 0:
            return  # nothing heard from the plant yet: nothing to answer
        self.last_seq = max(self.last_seq, seq)
        now = time.monotonic()
        self.force_pub.put(
            AgentForce(
                agent_id=self.config.agent_id,
                seq=int(seq),
                f=out.f,
                r=self.config.r_i,
                t_agent=now,
                dwell=max(0.0, now - t_state) if out.seq >= 0 else 0.0,
            )
        )
        self.published += 1

    def _poll(self, now: float) -> None:
        """Real time: take the newest state (and command) that arrived since the last tick."""
        if self._state_in is not None:  # else the state is fed in (AgentGroup.feed_state)
            msg = self._state_in.take()
            if msg is not None:
                arrived = self._state_in.last_arrival
                self.feed_state(msg, now if arrived is None else arrived)
        if self._command_in is not None:
            cmd = self._command_in.take()
            if cmd is not None:
                with self.mail.lock:
                    self.mail.command, self.mail.command_received = cmd, now

    def feed_state(self, msg: PlantState, arrived: float) -> None:
        """Real time: the newest plant state, which arrived at monotonic time ``arrived``."""
        with self.mail.lock:
            self.mail.state = msg
            self.mail.state_received = arrived

    def tick(self, now: float) -> None:
        self._poll(now)
        inputs, t_state = self._inputs(now, lockstep=False)
        out = self.firmware.step(now, inputs)
        if out.phase is not Phase.WAITING:
            self._publish(out, t_state)
        self._housekeeping()

    def _housekeeping(self) -> None:
        wall = time.monotonic()
        if wall >= self._next_telemetry:
            self._next_telemetry = wall + TELEMETRY_PERIOD
            self.publish_telemetry()
            if self.exit_with_parent and os.getppid() != self._parent:
                self.request_stop("parent process exited")

    def publish_telemetry(self) -> None:
        c, rep = self.firmware.counters, self.loop_stats.report()
        r_hat = self.firmware.r_hat if self.firmware.r_hat is not None else np.zeros(2)
        self.telemetry_pub.put(
            AgentTelemetry(
                agent_id=self.config.agent_id,
                phase=self.firmware.phase.value,
                ticks=c.ticks,
                overruns=rep.overruns,
                failsafe_ticks=c.failsafe_ticks,
                saturated_ticks=c.saturated_ticks,
                loop_time_p50_us=rep.loop_time_p50_us,
                loop_time_max_us=rep.loop_time_max_us,
                jitter_p99_us=rep.jitter_p99_us,
                r_hat=(float(r_hat[0]), float(r_hat[1])),
            )
        )

    # --- drivers ------------------------------------------------------------------------
    def _run_realtime(self) -> None:
        loop = FixedRateLoop(self.config.rate)
        self.loop_stats = loop.stats
        loop.run(self.tick, self.stop)

    def _on_state_lockstep(self, _key: str, msg: PlantState) -> None:
        """One lockstep tick, on the Zenoh thread: step on tick msg.seq's data, answer it.

        The firmware's clock is sim time: it steps when its own period has elapsed in sim time
        (every tick when its rate is the plant's) and otherwise answers with its held output;
        its watchdog sees state as fresh as the tick it came with. In centralized mode tick
        k's data includes the coordinator's command tagged k: the tick runs when both are in,
        on whichever callback brings the second.
        """
        started = time.monotonic()
        with self._step_lock:
            if self.stop.is_set() or msg.seq <= self.last_seq:
                return  # shutting down, or a tick already answered
            self._tick_state, self._tick_started = msg, started
            self._lockstep_tick()

    def _on_command_lockstep(self, _key: str, msg: ForceCommand) -> None:
        with self._step_lock:
            with self.mail.lock:
                self.mail.command, self.mail.command_received = msg, time.monotonic()
            if not self.stop.is_set():
                self._lockstep_tick()

    def _lockstep_tick(self) -> None:
        """Answer the pending tick if its data is complete (called with _step_lock held)."""
        msg = self._tick_state
        if msg is None or msg.seq <= self.last_seq:
            return
        now = msg.t
        held = self._held
        if held is None or now >= self._next_step - 1e-9:
            command = None
            if self.config.controller == "centralized":
                cmd = self.mail.command
                if cmd is None or cmd.seq != msg.seq:
                    return  # the coordinator's command for this tick is not in yet
                command = Command(cmd.seq, cmd.f, now)
            sample = PlantSample(msg.seq, msg.e, msg.e_dot, now)
            held = self._held = self.firmware.step(now, Inputs(sample, command))
            self._next_step = now + self.config.period
        self.last_seq = msg.seq
        started, sent = self._tick_started, time.monotonic()
        self.force_pub.put(
            AgentForce(
                agent_id=self.config.agent_id,
                seq=msg.seq,
                f=held.f,
                r=self.config.r_i,
                t_agent=sent,
                dwell=sent - started,
            )
        )
        self.published += 1
        self.loop_stats.record(started, started, time.monotonic())

    def _run_lockstep(self) -> None:
        """The state callback does the ticks; this thread only does housekeeping."""
        while not self.stop.wait(TELEMETRY_PERIOD / 2):
            self._housekeeping()

    def boot(self) -> np.ndarray:
        """Calibrate (DegenerateFormationError if the attachment is degenerate); r_hat."""
        r_hat = self.firmware.calibrate()
        logger.info("agent %s calibrated: r_hat = %s", self.config.agent_id, r_hat.tolist())
        return r_hat

    def attach(self, bus: Bus, r_hat: np.ndarray, *, own_state: bool = True) -> None:
        """Declare this agent's publishers and subscriptions on ``bus`` (then ``go_live``).

        ``own_state=False``: the caller feeds the plant's state and end-of-run event in
        (``AgentGroup``, which subscribes once for all its agents); the agent's own command
        subscription (centralized) is declared here either way.
        """
        self.force_pub = bus.publisher(self.keys.force(self.config.agent_id))
        self.telemetry_pub = bus.publisher(self.keys.telemetry(self.config.agent_id))
        lockstep = self.clock == "lockstep"
        centralized = self.config.controller == "centralized"
        command_key = self.keys.command(self.config.agent_id)
        if lockstep:
            if own_state:
                bus.subscribe(self.keys.state, PlantState, self._on_state_lockstep)
            if centralized:
                bus.subscribe(command_key, ForceCommand, self._on_command_lockstep)
        else:
            if own_state:
                # Taken at each tick, no thread woken per message. Stamped on arrival: the
                # watchdog ages the state from when it came, and the dwell reported to the
                # plant includes its wait for this loop's tick.
                self._state_in = bus.latest(self.keys.state, PlantState, stamp_arrival=True)
            if centralized:
                self._command_in = bus.latest(command_key, ForceCommand)
        if own_state:
            bus.subscribe(self.keys.events, PlantEvent, self._on_event)
        if centralized:
            # The attachment goes out before the token, on the same link: the coordinator
            # knows r_hat by the time the plant counts this agent in (and sends tick 0).
            attachment = bus.publisher(self.keys.attachment(self.config.agent_id))
            attachment.wait_for_subscribers(ATTACHMENT_WAIT)
            attachment.put(
                AgentAttachment(self.config.agent_id, (float(r_hat[0]), float(r_hat[1])))
            )

    def go_live(self, bus: Bus) -> None:
        """Declare this agent's liveliness token: from now on the plant counts it in."""
        bus.declare_token(self.keys.alive(self.config.agent_id))

    def finish(self) -> None:
        """Shut the firmware down (no tick after this) and, in real time, publish a zero force.

        In lockstep a force acts only on the tick it answers, and this agent has answered its
        last one: a zero force tagged with it would be a second answer to that tick (dropped by
        the plant, or counted late). Leaving is withdrawing the token.
        """
        with self._step_lock:  # no lockstep tick in progress, none after this
            self.stop.set()
            out = self.firmware.shutdown(time.monotonic())
        try:
            if self.clock == "realtime":
                self._publish(out, time.monotonic())
            self.publish_telemetry()
        except Exception:  # the bus may already be gone; shutting down regardless
            logger.debug("final publish failed", exc_info=True)

    def run(self) -> int:
        """Boot, run until stopped, shut down. Returns the process exit code."""
        try:
            r_hat = self.boot()
        except DegenerateFormationError as exc:
            print(f"agent {self.config.agent_id}: refusing to start: {exc}", file=sys.stderr)
            return EXIT_DEGENERATE
        with Bus(self.bus_config) as bus:
            self.attach(bus, r_hat)
            self.go_live(bus)
            try:
                if self.clock == "realtime":
                    self._run_realtime()
                else:
                    self._run_lockstep()
            finally:
                self.finish()
            closed = bus.close(timeout=2.0)
        self.print_status(closed)
        return 0

    def print_status(self, closed: bool) -> None:
        c, rep = self.firmware.counters, self.loop_stats.report()
        status = {
            "agent_id": self.config.agent_id,
            "stop_reason": self.stop_reason,
            "ticks": c.ticks,
            "running_ticks": c.running_ticks,
            "failsafe_ticks": c.failsafe_ticks,
            "failsafe_entries": c.failsafe_entries,
            "saturated_ticks": c.saturated_ticks,
            "forces_published": self.published,
            "session_closed": closed,
            **rep.as_dict(),
        }
        print(json.dumps(status), flush=True)


# --- command line ---------------------------------------------------------------------------


def _pair(text: str) -> tuple[float, float]:
    try:
        x, y = (float(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    return (x, y)


def _members(text: str) -> list[tuple[str, tuple[float, float], int]]:
    """--members JSON -> [(agent_id, r_i, noise index)], with a clear error for bad input."""
    try:
        items = json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from None
    if not isinstance(items, list) or not items:
        raise argparse.ArgumentTypeError("expected a non-empty JSON list of agents")
    out = []
    for i, item in enumerate(items):
        try:
            agent_id = validate_agent_id(item["id"])
            x, y = (float(v) for v in item["r"])
            index = item.get("index", i)
            if isinstance(index, bool) or not isinstance(index, int):
                raise ValueError(f"index must be an int, got {index!r}")
        except (KeyError, TypeError, ValueError) as exc:
            raise argparse.ArgumentTypeError(
                f'agent {i}: expected {{"id": ID, "r": [X, Y], "index": I}}: {exc}'
            ) from None
        if not (np.isfinite(x) and np.isfinite(y)):
            raise argparse.ArgumentTypeError(f"agent {i}: r must be finite, got {item['r']!r}")
        out.append((agent_id, (x, y), index))
    ids = [m[0] for m in out]
    if len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"agent ids must be unique, got {ids}")
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The agent's options (shared by `eciton agent` and `python -m agent_fw`)."""
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--angle",
        type=float,
        metavar="DEG",
        help="mounting point on the rim at DEG from the object's x axis",
    )
    where.add_argument(
        "--r", type=_pair, metavar="X,Y", help="mounting point in the object frame [m]"
    )
    where.add_argument(
        "--members",
        type=_members,
        metavar="JSON",
        help="several agents in this one process, sharing its session and clock: a JSON list "
        'of {"id": ID, "r": [X, Y], "index": I} (index: noise stream, default its position); '
        "--id and --index are then ignored. See agent_fw/group.py for what they share",
    )
    p.add_argument("--run", required=True, help="name of the run to join")
    p.add_argument(
        "--id", dest="agent_id", default=None, help="agent id, [A-Za-z0-9_-] (default: agent-<pid>)"
    )
    p.add_argument("--radius", type=float, default=0.2, help="object radius for --angle [m]")
    p.add_argument("--rate", type=float, default=100.0, help="control loop rate [Hz] (100)")
    p.add_argument("--fmax", type=float, default=None, help="actuator saturation [N]")
    p.add_argument("--rate-limit", type=float, default=None, help="force slew limit [N/s]")
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="std dev of the boot-time attachment measurement [m] (0)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    p.add_argument("--index", type=int, default=0, help="noise stream index (0)")
    p.add_argument(
        "--watchdog",
        type=float,
        default=None,
        help="failsafe after this long without fresh plant state [s] (default: 5 control periods)",
    )
    p.add_argument("--kp", type=float, default=Gains().K_p, help="K_p (10)")
    p.add_argument("--kd", type=float, default=Gains().K_d, help="K_d (5)")
    p.add_argument("--controller", choices=CONTROLLERS, default="decentralized")
    p.add_argument(
        "--clock",
        choices=CLOCKS,
        default="realtime",
        help="realtime: own fixed-rate loop; lockstep: one step per plant tick",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint of the plant, e.g. tcp/127.0.0.1:7447 (default: read "
        "from RUNS_DIR/RUN/run.json)",
    )
    p.add_argument(
        "--mode", choices=("client", "peer"), default="client", help="Zenoh session mode (client)"
    )
    p.add_argument("--runs-dir", default="runs", help="where `eciton run` writes runs (./runs)")
    p.add_argument(
        "--lease-ms",
        type=int,
        default=1000,
        help="Zenoh link lease: how fast a frozen agent is noticed [ms] (1000)",
    )
    p.add_argument(
        "--connect-timeout",
        type=float,
        default=20.0,
        metavar="S",
        help="keep trying to reach the plant this long at boot [s] (20)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="P",
        help="run this firmware SCHED_FIFO at real-time priority P (1-98), as firmware runs "
        "its loop; needs root, CAP_SYS_NICE or `ulimit -r` >= P (0: time-sharing, default)",
    )
    p.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="shut down if the launching process dies (used by `eciton run`)",
    )


def connect_endpoints(args: argparse.Namespace) -> tuple[str, ...]:
    if args.connect:
        return tuple(args.connect)
    run_file = Path(args.runs_dir) / args.run / "run.json"
    if not run_file.exists():
        raise ValueError(
            f"no --connect endpoint given and {run_file} does not exist: is run {args.run!r} "
            f"live? (start one with `eciton run`, or pass --connect tcp/HOST:PORT)"
        )
    info = json.loads(run_file.read_text())
    return tuple(info["connect"])


def configs_from_args(args: argparse.Namespace) -> list[AgentConfig]:
    """One AgentConfig per agent this process runs (several with --members)."""
    if args.members is None:
        return [config_from_args(args)]
    return [config_from_args(args, agent_id, r_i, index) for agent_id, r_i, index in args.members]


def config_from_args(
    args: argparse.Namespace,
    agent_id: str | None = None,
    r_i: tuple[float, float] | None = None,
    index: int | None = None,
) -> AgentConfig:
    """The AgentConfig of --id/--r/--angle/--index, or of the one member given."""
    agent_id = validate_agent_id(agent_id or args.agent_id or f"agent-{os.getpid()}")
    if r_i is None and args.r is not None:
        r_i = args.r
    elif r_i is None:
        a = np.deg2rad(args.angle)
        r_i = (args.radius * float(np.cos(a)), args.radius * float(np.sin(a)))
    watchdog = args.watchdog if args.watchdog is not None else 5.0 / args.rate
    return AgentConfig(
        agent_id=agent_id,
        r_i=r_i,
        rate=args.rate,
        gains=Gains(K_p=args.kp, K_d=args.kd),
        f_max=args.fmax,
        rate_limit=args.rate_limit,
        noise=args.noise,
        seed=args.seed,
        index=args.index if index is None else index,
        watchdog_timeout=watchdog,
        controller=args.controller,
    )


def run_from_args(args: argparse.Namespace) -> int:
    try:
        configs = configs_from_args(args)
        bus_config = BusConfig(
            mode=args.mode,
            connect=connect_endpoints(args),
            lease_ms=args.lease_ms,
            connect_timeout_ms=int(args.connect_timeout * 1000),
        )
        set_realtime_priority(check_priority(args.rt_priority))  # before any thread starts
    except ValueError as exc:
        print(f"eciton agent: error: {exc}", file=sys.stderr)
        return 2
    from agent_fw.group import AgentGroup  # here: agent_fw.group builds on this module

    agent: AgentProcess | AgentGroup
    if args.members is None:
        agent = AgentProcess(configs[0], args.run, bus_config, args.clock)
    else:
        agent = AgentGroup(configs, args.run, bus_config, args.clock)
    agent.exit_with_parent = args.exit_with_parent
    with StopSignals(agent.request_stop):  # SIGTERM / SIGINT stop it, off the main thread
        return agent.run()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agent_fw", description=__doc__)
    add_arguments(parser)
    logging.basicConfig(level=logging.WARNING)
    return run_from_args(parser.parse_args(argv))
