"""The plant process: integrates the carried object, publishes its state, aggregates the forces.

PlantProcess wires the pieces to the bus and runs one of two drivers over PlantCore (the
physics): the real-time stepper (plant.realtime: physics on the wall clock, each agent's latest
force held until it is replaced, it goes stale or the agent leaves) or the lockstep barrier
(plant.lockstep: tick k+1 follows once every live agent has answered tick k, or its deadline
passed). Presence (plant.presence) comes from the agents' liveliness tokens. Each closed tick is
handed to the run metrics (plant.metrics), to the recorder adapter (plant.tick_record) and to
the live view's publisher (a few ticks a second on plant/view, from a thread of its own); events
and the state go out through plant.outlets.

The run ends on settling (||e|| in the band for settle_hold) or at the duration; the plant then
publishes an `end` event, on which agents shut down, and writes the summary into the record.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from agent_fw.control_law import Gains
from agent_fw.faults import FaultWindow
from agent_fw.live_faults import LiveFaults, live_dir
from bus import security_options
from bus.keys import RunKeys
from bus.messages import AgentForce, AgentHardware, AgentTelemetry
from bus.scheduling import set_realtime_priority
from bus.session import Bus, BusConfig, ForceRow
from bus.signals import StopSignals
from plant.core import PlantConfig, PlantCore
from plant.lockstep import JOIN_WAIT, LockstepBarrier
from plant.metrics import RunMetrics
from plant.model import ObjectParams
from plant.outlets import EventLog, Outlet, QueuedOutlet, StatePublisher, ViewPublisher
from plant.presence import Presence
from plant.realtime import ForceInbox, RealtimeStepper
from plant.record import RunRecorder
from plant.record_writer import RecordWriterError, WriterProcess
from plant.tick_record import TickRecorder
from plant.verdict import VerdictObserver, VerdictSettings

logger = logging.getLogger(__name__)

CLOCKS = ("realtime", "lockstep")
RECORD_WRITERS = ("process", "inline")  # where the MCAP writing runs (plant.record_writer)
RECORD_BATCH = 25  # lockstep ticks recorded together
REALTIME_PHYSICS_DT = 1e-3  # [s] default physics step on the wall clock
# Real time: forces kept per agent between two drains. The plant drains once a tick, so a few
# ticks' worth covers a late wake-up; a plant further behind than that needs only each agent's
# newest force. Lockstep: the answers its drain's FIFO channel holds before Zenoh waits for
# room (each agent answers a tick once). The bound is also the memory bound: a sample waiting
# in Zenoh's ring or channel keeps the link receive buffer it arrived in (up to 64 kB: about
# 48 kB per waiting sample measured with zenoh 1.10), so a ring of 32 ticks at 256 agents held
# some 400 MB.
FORCE_INBOX_TICKS = 4
PLANT_COST_FILE = "plant-cost.json"  # beside the record: PlantProcess.cost of the run
FORCE_INBOX_MIN = 256


def plant_bus_config(cfg: PlantRunConfig) -> BusConfig:
    """The plant's session: the run's, with Zenoh's batched unicast transport, and in real
    time with Zenoh stamping each force as it arrives (see plant.realtime).

    Batched rather than low-latency (bus.config.BusConfig.low_latency): a link's transport is
    low-latency only if both its ends ask for it, so this makes every link to the plant
    batched, whatever the agents ask. An agent process of K agents puts K forces a tick on its
    one link; batched, they reach the plant in one read, and Zenoh's own receive cost per force
    falls to about a third at 32 agents to a process (less, but still less, with one agent per
    process), with the same plant -> agent -> plant round trip (docs/benchmarks.md, `eciton
    bench runtime`: the plant's CPU per force).
    """
    stamp = cfg.bus.stamp_arrivals or not cfg.lockstep
    return replace(cfg.bus, low_latency=False, stamp_arrivals=stamp)


def force_inbox_capacity(expected_agents: int) -> int:
    """Samples the real-time plant's force ring keeps between two drains (oldest dropped)."""
    return max(FORCE_INBOX_TICKS * expected_agents, FORCE_INBOX_MIN)


@dataclass(frozen=True)
class PlantRunConfig:
    run: str
    bus: BusConfig
    record_path: Path
    plant: PlantConfig = field(default_factory=PlantConfig)
    clock: str = "realtime"
    expected_agents: int = 0  # start the clock once this many agents are present
    start_timeout: float = 30.0  # [s] wall; start anyway after this, recording who is missing
    barrier_timeout: float = 1.0  # [s] wall per lockstep tick
    # [s] wall: a token without a hardware declaration this long is reported (never awaited)
    declare_timeout: float = 1.0
    scenario: dict = field(default_factory=dict)
    record_writer: str = "process"  # MCAP writing in a writer process, or inline in this one
    # The run's fault timeline (agent_fw.faults): the actuator kinds act in the plant's motor
    # model (plant.actuators); every window gets its `fault` / `fault_end` events.
    faults: tuple[FaultWindow, ...] = ()
    # Lockstep: (sim time, agent id) of each scheduled join; the first tick at or after that
    # time waits (join_wait s of wall time at most) until the agent is a member.
    joins: tuple[tuple[float, str], ...] = ()
    join_wait: float = JOIN_WAIT
    # The agents' gains and law, for the stability verdict as agents come and go (plant.verdict;
    # None: no verdict).
    gains: Gains | None = None
    controller: str = "decentralized"
    # Faults injected while the run goes, from this directory on SIGUSR1 (agent_fw.live_faults;
    # None: none are taken).
    live_faults: Path | None = None

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        object.__setattr__(self, "faults", tuple(self.faults))
        object.__setattr__(self, "joins", tuple((float(t), str(a)) for t, a in self.joins))
        if not self.join_wait > 0:
            raise ValueError(f"join_wait must be > 0 s, got {self.join_wait!r}")
        if self.record_writer not in RECORD_WRITERS:
            raise ValueError(
                f"record_writer must be one of {RECORD_WRITERS}, got {self.record_writer!r}"
            )

    @property
    def lockstep(self) -> bool:
        return self.clock == "lockstep"


class PlantProcess:
    """One run of the plant: the bus feeds the pieces, one driver advances PlantCore.

    The Zenoh callbacks, the Bus's force drain and the driver share the pieces under one
    lock, ``cond``: in lockstep the drain whose burst of answers completes a tick runs it.
    """

    def __init__(self, config: PlantRunConfig) -> None:
        self.config = config
        self.keys = RunKeys(config.run)
        self.core = PlantCore(config.plant)
        self.stop = threading.Event()
        self.stop_reason = ""
        self.cond = threading.Condition()
        self.metrics = RunMetrics(config.expected_agents)
        self.barrier: LockstepBarrier | None = None  # lockstep only: the answers drive it
        self.live = None if config.live_faults is None else LiveFaults(config.live_faults)

    def wire(
        self,
        recorder: RunRecorder,
        state: Outlet,
        progress: Outlet,
        events: Outlet,
        inbox: ForceInbox | None = None,
        view: ViewPublisher | None = None,
    ) -> None:
        """Build the pieces around the core: run() does it once the bus is open, a benchmark
        with stand-in outlets. Real time reads its forces from ``inbox``; each tick is shown
        to ``view`` (the live view's frames, plant/view)."""
        cfg, core = self.config, self.core
        observers = () if view is None else (view.on_tick,)
        self.events = EventLog(core, recorder, events)
        self.presence = Presence(self.cond, core, self.events, cfg.declare_timeout)
        self.verdict: VerdictObserver | None = None
        if cfg.gains is not None:
            settings = VerdictSettings.for_run(
                cfg.gains, cfg.plant.params, cfg.plant.tick_rate, cfg.lockstep, cfg.controller
            )
            self.verdict = VerdictObserver(settings, self.events.emit, lambda: core.y.copy())
            self.events.listeners.append(self.verdict.on_event)
            self.events.holders.append(self.verdict)
        publisher = StatePublisher(core, self.metrics, state, progress, cfg.lockstep)
        period = cfg.plant.tick_period
        self.driver: LockstepBarrier | RealtimeStepper
        if cfg.lockstep:
            self.record = TickRecorder(recorder, period, RECORD_BATCH)
            self.barrier = LockstepBarrier(
                core, self.cond, self.stop, self.presence, self.metrics, self.record,
                self.events, publisher, cfg.barrier_timeout, faults=cfg.faults, joins=cfg.joins,
                join_wait=cfg.join_wait, live=self.live, tick_observers=observers,
            )  # fmt: skip
            self.driver = self.barrier
        else:
            if inbox is None:
                raise ValueError("a real-time plant reads its forces from an inbox")
            self.record = TickRecorder(recorder, period, 1)
            self.driver = RealtimeStepper(
                core, self.stop, self.presence, inbox, self.metrics, self.record, self.events,
                publisher, faults=cfg.faults, live=self.live, tick_observers=observers,
            )  # fmt: skip

    # --- Zenoh callbacks: store and signal --------------------------------------------------
    def _on_forces(self, rows: list[ForceRow]) -> None:
        """Lockstep: the answers that arrived together, as plain values (on the Bus's drain
        thread, bus.session.Bus.subscribe_force_batches)."""
        assert self.barrier is not None
        self.barrier.on_answers(rows, time.monotonic())

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            agent_id = self.keys.agent_id_from_key(key)
        except ValueError:
            return
        with self.cond:
            self.presence.on_alive(agent_id, alive)
            if not alive and self.barrier is not None:
                self.barrier.on_leave(agent_id)
            self.cond.notify_all()

    def _on_hardware(self, _key: str, msg: AgentHardware, sender: str) -> None:
        with self.cond:
            self.presence.on_hardware(msg, sender)

    def _on_telemetry(self, _key: str, msg: AgentTelemetry, sender: str) -> None:
        with self.cond:
            if self.presence.admit_status(msg.agent_id, sender):
                self.metrics.on_telemetry(msg)

    def request_stop(self, reason: str) -> None:
        self.stop_reason = reason
        self.stop.set()
        with self.cond:
            self.cond.notify_all()

    # --- the run ----------------------------------------------------------------------------
    def _wait_for_agents(self) -> None:
        n = self.config.expected_agents
        if n <= 0:
            return
        with self.cond:  # members only: a token counts once its declaration is in
            ok = self.cond.wait_for(
                lambda: len(self.presence.live) >= n or self.stop.is_set(),
                self.config.start_timeout,
            )
            present = len(self.presence.live)
        if not ok:
            self.events.emit("start_timeout", detail=f"{present} of {n} agents present")

    def run(self) -> dict[str, Any]:
        cfg = self.config
        cfg.record_path.parent.mkdir(parents=True, exist_ok=True)
        wall_start = time.monotonic()
        # The writer process is started before the session opens: a child is never started
        # from a process that holds one, even with exec (a forked Zenoh runtime is broken).
        writer = WriterProcess if cfg.record_writer == "process" else None
        with (
            RunRecorder(cfg.record_path, cfg.scenario, writer=writer) as recorder,
            Bus(plant_bus_config(cfg)) as bus,
        ):
            keys = self.keys
            inbox = None
            if not cfg.lockstep:
                capacity = force_inbox_capacity(cfg.expected_agents)
                inbox = bus.inbox(keys.all_forces, AgentForce, capacity=capacity)
            # The live view's frames: built and published on a thread of their own, and only
            # while someone subscribes to plant/view.
            view = ViewPublisher(bus.publisher(keys.view), skip_unmatched=True)
            # The events go out on a thread of their own (a burst does not hold up the tick).
            events = QueuedOutlet(bus.publisher(keys.events))
            events.start()
            self.wire(
                recorder,
                bus.publisher(keys.state),
                bus.publisher(keys.progress),
                events,
                inbox,
                view,
            )
            if cfg.lockstep:
                # FIFO, not ring: an answer is never dropped; at most this many wait
                capacity = force_inbox_capacity(cfg.expected_agents)
                bus.subscribe_force_batches(keys.all_forces, self._on_forces, capacity=capacity)
            bus.subscribe(keys.all_hardware, AgentHardware, self._on_hardware, with_sender=True)
            bus.subscribe(keys.all_telemetry, AgentTelemetry, self._on_telemetry, with_sender=True)
            bus.watch_liveliness(keys.all_alive, self._on_alive)
            bus.declare_token(keys.plant_alive)
            self._wait_for_agents()
            self.presence.apply()
            self.events.emit("start", detail=cfg.clock, agents=len(self.presence.seen))
            sim_wall_start = time.monotonic()
            cpu_start = time.process_time()
            view.start()
            try:
                reason = self.driver.run() or self.stop_reason or "stopped"
            finally:
                view.close()
            sim_wall = time.monotonic() - sim_wall_start
            self.write_cost(time.process_time() - cpu_start, sim_wall)
            self.presence.apply(final=True)
            summary = self.summary(reason, sim_wall, wall_start, bus.rejections.snapshot())
            if self.verdict is not None:  # the margins and predictions: after the run
                summary["verdicts"] = self.verdict.finish(0.5 if self.stop_reason else 3.0)
                summary["membership_events"] = list(self.verdict.history)
            self.events.emit("end", detail=reason)
            if not events.close(timeout=2.0):
                logger.warning("the run's last events did not go out within 2 s")
            with self.cond:
                telemetry = list(self.metrics.telemetry.values())
            for t in telemetry:
                recorder.telemetry({"t": self.core.t, **asdict(t)})
            recorder.summary(summary)
            bus.close(timeout=2.0)
        return summary

    def cost(self, cpu_s: float, wall_s: float) -> dict[str, Any]:
        """What the driver's run cost this process: its CPU time (every thread, Zenoh's
        included) over the wall time, the valid forces it received and the physics steps and
        ticks it ran, and the CPU per force and per step that makes."""
        core, forces = self.core, self.driver.forces_received
        steps = core.seq * core.config.substeps
        return {
            "clock": self.config.clock,
            "cpu_s": cpu_s,
            "wall_s": wall_s,
            "forces_received": forces,
            "physics_steps": steps,
            "ticks": core.seq,
            "cpu_us_per_force": 1e6 * cpu_s / forces if forces else None,
            "cpu_us_per_step": 1e6 * cpu_s / steps if steps else None,
        }

    def write_cost(self, cpu_s: float, wall_s: float) -> None:
        """The run's cost (``cost``) into PLANT_COST_FILE beside the record, for benchmarks:
        a measurement of this process, not part of the run's record."""
        path = self.config.record_path.parent / PLANT_COST_FILE
        try:
            path.write_text(json.dumps(self.cost(cpu_s, wall_s)))
        except OSError:
            logger.warning("could not write %s", path, exc_info=True)

    def summary(
        self, reason: str, sim_wall: float, wall_start: float, rejections: dict[str, int]
    ) -> dict[str, Any]:
        with self.cond:  # a lockstep answer may still be counted on a Zenoh thread
            presence = self.presence
            return self.metrics.summary(
                run=self.config.run,
                clock=self.config.clock,
                end_reason=reason,
                core=self.core,
                sim_wall=sim_wall,
                wall_start=wall_start,
                agents_seen=sorted(self.presence.seen),
                agents_dropped=sorted(presence.dropped),
                rejections=rejections,
                agents_gone=dict(sorted(presence.dropped.items())),
                rejected=dict(sorted(presence.rejected.items())),
                intruders={a: presence.intruders[a] for a in sorted(presence.intruders)},
                duplicate_ids={a: presence.duplicates[a] for a in sorted(presence.duplicates)},
                silent_tokens=sorted(presence.silent),
            )


# --- command line (the launcher starts `python -m plant` with these options) ----------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="the run's configuration (RUN/config.json, written by `eciton run`): every option "
        "below from it; options given as well override it",
    )
    p.add_argument("--run", help="run name: the Zenoh namespace eciton/<run>/ (required)")
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="where agents connect, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument(
        "--mode",
        choices=("router", "peer"),
        default="router",
        help="Zenoh mode of the plant's session (router: routes for its clients)",
    )
    p.add_argument("--record", type=Path, help="MCAP file to write (required)")
    p.add_argument(
        "--clock",
        choices=CLOCKS,
        default="realtime",
        help="realtime (physics on the wall clock) or lockstep (tick barrier)",
    )
    p.add_argument(
        "--agents",
        type=int,
        default=0,
        help="start the clock once this many agents are present: a token with its hardware "
        "declaration (0: at once)",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=30.0,
        help="start anyway after this long without all agents [s] (30)",
    )
    p.add_argument(
        "--barrier-timeout",
        type=float,
        default=1.0,
        help="lockstep: per-tick wall-clock deadline for the answers [s] (1)",
    )
    p.add_argument(
        "--declare-timeout",
        type=float,
        default=1.0,
        help="a liveliness token without a hardware declaration this long is reported as "
        "silent (it is never waited for) [s] (1)",
    )
    p.add_argument("--rate", type=float, default=100.0, help="tick (state) rate [Hz]")
    p.add_argument(
        "--physics-dt",
        type=float,
        default=None,
        help="fixed integration step [s] (default: one tick period in lockstep, where forces "
        f"are held for the whole tick; {REALTIME_PHYSICS_DT:g} s in real time)",
    )
    p.add_argument(
        "--stale-timeout",
        type=float,
        default=None,
        help="a force older than this stops acting [s] (5 tick periods)",
    )
    p.add_argument("--duration", type=float, default=60.0, help="end at this sim time [s]")
    p.add_argument(
        "--settle-hold",
        type=float,
        default=1.0,
        help="end once ||e|| <= 0.01 held this long [s sim] (1)",
    )
    p.add_argument("--no-end-on-settle", action="store_true", help="run the whole duration")
    p.add_argument("--target", default="1,1,1", help="X,Y,THETA; write --target=-1,0,0")
    p.add_argument("--mass", type=float, default=1.0, help="m [kg]")
    p.add_argument("--inertia", type=float, default=1.0, help="I [kg m^2]")
    p.add_argument("--radius", type=float, default=0.2, help="R [m] (recorded only)")
    p.add_argument("--scenario-json", default="{}", help="scenario to record (JSON)")
    p.add_argument("--summary-out", type=Path, default=None, help="also write the summary here")
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="P",
        help="run the plant SCHED_FIFO at real-time priority P (1-99; `eciton run --rt-priority` "
        "gives it one above the agents); its record writer inherits it (0: time-sharing, default)",
    )
    p.add_argument(
        "--record-writer",
        choices=RECORD_WRITERS,
        default="process",
        help="process: the MCAP writing runs in a writer process beside the plant, off the "
        "tick (default); inline: in the plant's own tick",
    )
    p.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        metavar="PID",
        help="end the run (as on SIGTERM) once this process is no longer our parent: the "
        "launcher that started us died",
    )
    security_options.add_listener_arguments(p)


PARENT_POLL = 0.2  # [s] how often the plant looks whether its launcher is still its parent


def watch_parent(parent: int, on_gone: Callable[[str], None]) -> threading.Event:
    """Call ``on_gone`` once ``parent`` is no longer this process's parent (it died: the
    orphan was re-parented), from a daemon thread; set the returned event to stop watching.

    Polling ``os.getppid()`` rather than prctl(PR_SET_PDEATHSIG): the kernel's parent-death
    signal follows the thread that started the child, and a launcher's thread may end first.
    """
    done = threading.Event()

    def watch() -> None:
        while not done.wait(PARENT_POLL):
            if os.getppid() != parent:
                on_gone("parent process exited")
                return

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    return done


def options_from_config(path: Path) -> dict[str, Any]:
    """The plant's options from a run's configuration file (deploy.launcher writes it): the
    run's RunSpec as ``scenario`` (deploy.run_spec.RunSpec.to_dict) and how this run was
    launched as ``launch`` (endpoints, record, summary, parent, security). ValueError naming
    the file for anything unreadable."""
    try:
        config = json.loads(path.read_text())
        s, launch = config["scenario"], config["launch"]
        options = {
            "run": s["run"],
            "listen": list(launch["listen"]),
            "record": Path(launch["record"]),
            "summary_out": Path(launch["summary"]),
            "parent_pid": launch.get("parent_pid"),
            "secrets": launch.get("secrets"),
            "insecure": bool(launch.get("insecure", False)),
            "tls_cert": s["tls_certificate"],
            "tls_key": s["tls_private_key"],
            "clock": s["clock"],
            "agents": len(s["agents"]),
            "rate": s["rate"],
            "duration": s["duration"],
            "settle_hold": s["settle_hold"],
            "no_end_on_settle": not s["end_on_settle"],
            "barrier_timeout": s["barrier_timeout"],
            "stale_timeout": s["stale_timeout"],
            "physics_dt": s["physics_dt"],
            "target": ",".join(repr(float(v)) for v in s["target"]),
            "mass": s["mass"],
            "inertia": s["inertia"],
            "radius": s["radius"],
            "rt_priority": s["rt_priority"] + 1 if s["rt_priority"] else 0,  # above the agents
            "scenario_json": json.dumps(s),
        }
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--config {path}: not a run configuration: {exc!r}") from None
    return options


def apply_config(args: argparse.Namespace) -> None:
    """With --config, each option left at its default takes the file's value (an option given
    on the command line with another value overrides the file)."""
    if args.config is None:
        return
    defaults = argparse.ArgumentParser()
    add_arguments(defaults)
    default = vars(defaults.parse_args([]))
    for name, value in options_from_config(args.config).items():
        if getattr(args, name) == default[name]:
            setattr(args, name, value)


def check_required(args: argparse.Namespace) -> None:
    """--run, --listen and --record, from the command line or --config."""
    missing = [f"--{name}" for name in ("run", "listen", "record") if not getattr(args, name)]
    if missing:
        raise ValueError(f"{', '.join(missing)} required (or --config FILE)")


def config_from_args(args: argparse.Namespace) -> PlantRunConfig:
    check_required(args)
    target = tuple(float(v) for v in args.target.split(","))
    params = ObjectParams(m=args.mass, I=args.inertia, R=args.radius, target=target)
    stale = args.stale_timeout if args.stale_timeout is not None else 5.0 / args.rate
    physics_dt = args.physics_dt
    if physics_dt is None:
        physics_dt = 1.0 / args.rate if args.clock == "lockstep" else REALTIME_PHYSICS_DT
    scenario = json.loads(args.scenario_json)
    scenario["physics_dt"] = physics_dt  # what the reference simulator needs to reproduce it
    plant = PlantConfig(
        params=params,
        tick_rate=args.rate,
        physics_dt=physics_dt,
        stale_timeout=stale,
        settle_hold=args.settle_hold,
        duration=args.duration,
        end_on_settle=not args.no_end_on_settle,
    )
    return PlantRunConfig(
        run=args.run,
        bus=BusConfig(
            mode=args.mode,
            listen=tuple(args.listen),
            **security_options.listener_fields(
                args, args.run, tuple(args.listen), "plant", role="plant"
            ),
        ),
        record_path=args.record,
        plant=plant,
        clock=args.clock,
        expected_agents=args.agents,
        start_timeout=args.start_timeout,
        barrier_timeout=args.barrier_timeout,
        declare_timeout=args.declare_timeout,
        scenario=scenario,
        record_writer=args.record_writer,
        faults=tuple(FaultWindow.from_dict(f) for f in scenario.get("faults", ())),
        joins=tuple((j["t"], j["agent_id"]) for j in scenario.get("joins", ())),
        live_faults=None if args.config is None else live_dir(args.config.parent),
        **verdict_fields(scenario),
    )


def verdict_fields(scenario: dict) -> dict[str, Any]:
    """The gains and law the launcher's scenario names, for the stability verdict."""
    gains = scenario.get("gains")
    if not isinstance(gains, dict) or "K_p" not in gains or "K_d" not in gains:
        return {}
    controller = scenario.get("controller", "decentralized")
    return {"gains": Gains(float(gains["K_p"]), float(gains["K_d"])), "controller": controller}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m plant", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    return run_from_args(args)


def run_from_args(args: argparse.Namespace) -> int:
    """Run the plant from parsed options (`python -m plant` and `eciton plant`)."""
    try:
        apply_config(args)
        config = config_from_args(args)
        set_realtime_priority(args.rt_priority)  # before any thread starts
    except ValueError as exc:
        print(f"plant: error: {exc}", file=sys.stderr)
        return 2
    plant = PlantProcess(config)
    if plant.live is not None:
        plant.live.install()  # SIGUSR1: `eciton fault` wrote a live fault
    watching = (
        None if args.parent_pid is None else watch_parent(args.parent_pid, plant.request_stop)
    )
    try:
        with StopSignals(plant.request_stop):  # SIGTERM / SIGINT end the run early
            summary = plant.run()
    except RecordWriterError as exc:  # the record is not whole: the run failed
        print(f"plant: error: {exc}", file=sys.stderr)
        return 1
    finally:
        if watching is not None:
            watching.set()
    text = json.dumps(summary)
    if args.summary_out:
        # Written then renamed: a reader polling for the file never sees half of it.
        partial = args.summary_out.with_name(f".{args.summary_out.name}.partial")
        partial.write_text(text)
        os.replace(partial, args.summary_out)
    print(text, flush=True)
    return 0
