"""Start a run: the plant and N agent processes, watched over the bus, always cleaned up.

Children are separate OS processes started with subprocess (a fresh interpreter each: nothing is
forked from a process that holds a Zenoh session). The plant leads a new process group and every
other child joins it, so each child is tracked by PID and the whole run by its group. Whatever
happens (success, an exception, Ctrl-C), `Launcher.close()` asks each child to stop (SIGTERM),
waits a bounded time, SIGKILLs what is left and reaps everything.

Agents are started one of two ways (`RunSpec.agent_host`, or ECITON_AGENT_HOST=0 to force the
second): by default through the agent host (deploy/agent_host.py), one spawned interpreter that
has imported the firmware but opened no session and forks one agent per request (a fork
instead of a fresh interpreter's imports each); or one `python -m agent_fw`
subprocess per agent. Either way `Launcher.agents[id]` is a Popen-like handle (pid, poll(),
returncode, wait(timeout), send_signal, terminate, kill); with `RunSpec.agents_per_process` K > 1
the starting agents run K to a process (agent_fw/group.py) and share its handle. A hosted agent
is the host's child: the host reaps it and reports its exit code over its stdout, which a thread
here turns into the handle's returncode; signals go to the agent's PID directly.

Extension point. The launcher knows nothing of benchmarks; a caller that measures a run (the
`eciton bench` commands in deploy/bench/) may change two things about it, and only these:

- the agent program, ``RunSpec.agent_program``: the module every agent process runs with
  ``python -m``, given agent_fw.main's command line (default ``agent_fw``, the firmware; any
  other module is spawned, one agent per process, since the agent host forks only agent_fw);
- side processes, ``Launcher(spec, side_processes=[SideProcess(name, argv), ...])``: commands
  started right after the plant and before the agents, in the run's process group, with their
  output in ``<name>.log``; ``close()`` stops and reaps them with the run's other children, and
  ``Launcher.helpers[name]`` is each one's Popen. A side process that must not outlive a
  launcher killed with SIGKILL watches its own parent (deploy/bench/keep_awake.py does).

Everything else a bench wants to know it reads from outside: the run's summary, its record and
/proc.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from bus.keys import RunKeys
from bus.messages import PlantEvent, PlantState
from bus.scheduling import (
    SchedulingError,
    check_priority,
    not_permitted_message,
    realtime_permitted,
)
from bus.session import Bus, BusConfig, BusError, free_loopback_port, loopback_endpoint

logger = logging.getLogger(__name__)

PLANT_READY_TIMEOUT = 20.0  # [s] for the plant's session to come up
STOP_GRACE = 5.0  # [s] after SIGTERM before SIGKILL
HOST_READY_TIMEOUT = 20.0  # [s] for the agent host's imports
HOST_REPLY_TIMEOUT = 10.0  # [s] for the agent host to answer a start request
LOST_EXIT_CODE = 255  # returncode of a hosted agent whose host died before reporting its exit
AGENT_HOST_ENV = "ECITON_AGENT_HOST"  # "0": one subprocess per agent, whatever the RunSpec says


@dataclass(frozen=True)
class AgentSpec:
    agent_id: str
    r_i: tuple[float, float]
    index: int  # noise stream

    def __post_init__(self) -> None:
        object.__setattr__(self, "r_i", (float(self.r_i[0]), float(self.r_i[1])))


@dataclass(frozen=True)
class Fault:
    """Fault schedule entry: SIGKILL (or SIGSTOP) an agent when the plant's sim time passes t."""

    t: float
    agent_id: str
    signal: int = signal.SIGKILL


@dataclass(frozen=True)
class Join:
    """Start an extra agent when sim time passes t."""

    t: float
    agent: AgentSpec


@dataclass(frozen=True)
class SideProcess:
    """A command a run starts beside its plant and agents, and stops with them (see the top)."""

    name: str  # its log is <name>.log in the run directory; Launcher.helpers[name] its Popen
    argv: tuple[str, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "argv", tuple(self.argv))


@dataclass(frozen=True)
class RunSpec:
    run: str
    agents: tuple[AgentSpec, ...]
    out_dir: Path
    rate: float = 100.0  # agents' control rate and the plant's tick rate [Hz]
    clock: str = "realtime"
    controller: str = "decentralized"
    f_max: float | None = None
    rate_limit: float | None = None
    noise: float = 0.0
    seed: int = 0
    kp: float = 10.0
    kd: float = 5.0
    target: tuple[float, float, float] = (1.0, 1.0, 1.0)
    mass: float = 1.0
    inertia: float = 1.0
    radius: float = 0.2
    duration: float = 60.0
    settle_hold: float = 1.0
    end_on_settle: bool = True
    stale_timeout: float | None = None
    barrier_timeout: float = 1.0
    watchdog: float | None = None
    faults: tuple[Fault, ...] = ()
    joins: tuple[Join, ...] = ()
    extra_plant_args: tuple[str, ...] = field(default=())
    agent_host: bool = True  # fork agents from one agent host; False: a subprocess per agent
    agents_per_process: int = 1  # >1: the starting agents share processes (agent_fw/group.py)
    # The module an agent process runs (python -m) with agent_fw.main's command line; one other
    # than agent_fw is spawned one agent per process (the agent host forks agent_fw only).
    agent_program: str = "agent_fw"
    # > 0: every agent process (and the coordinator) runs SCHED_FIFO at this priority and the
    # plant at one above it (bus/scheduling.py); 0: Linux's time-sharing, the default.
    rt_priority: int = 0

    def __post_init__(self) -> None:
        check_priority(self.rt_priority)
        k = self.agents_per_process
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"agents_per_process must be an int >= 1, got {k!r}")
        if k > 1 and self.agent_program != "agent_fw":
            raise ValueError(f"{self.agent_program} runs one agent per process")

    @property
    def run_dir(self) -> Path:
        return self.out_dir / self.run

    @property
    def record_path(self) -> Path:
        return self.run_dir / "run.mcap"

    def scenario(self) -> dict[str, Any]:
        return {
            "run": self.run,
            "agents": [
                {"agent_id": a.agent_id, "r": list(a.r_i), "index": a.index} for a in self.agents
            ],
            "rate": self.rate,
            "clock": self.clock,
            "controller": self.controller,
            "f_max": self.f_max,
            "noise": self.noise,
            "seed": self.seed,
            "gains": {"K_p": self.kp, "K_d": self.kd},
            "target": list(self.target),
            "object": {"m": self.mass, "I": self.inertia, "R": self.radius},
            "duration": self.duration,
            "agents_per_process": self.agents_per_process,
            "faults": [{"t": f.t, "agent_id": f.agent_id, "signal": f.signal} for f in self.faults],
            "joins": [
                {"t": j.t, "agent_id": j.agent.agent_id, "r": list(j.agent.r_i)} for j in self.joins
            ],
        }


def rim_agents(angles_deg: list[float], radius: float) -> tuple[AgentSpec, ...]:
    out = []
    for i, a in enumerate(angles_deg):
        rad = np.deg2rad(a)
        out.append(
            AgentSpec(f"a{i}", (radius * float(np.cos(rad)), radius * float(np.sin(rad))), i)
        )
    return tuple(out)


def write_atomically(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename, so that a reader
    polling for the file (a hand-joined agent, a test) never sees it half written."""
    partial = path.with_name(f".{path.name}.partial")
    partial.write_text(text)
    os.replace(partial, path)


def child_environment() -> dict[str, str]:
    """The environment of every process a run starts: this one's, with OpenBLAS single-threaded.

    OpenBLAS would start a worker thread per CPU at numpy's (and scipy's) import, before a
    child can set its real-time priority: time-shared threads in a SCHED_FIFO process.
    Eciton's 2x2 and 3xN products never use them (the agent host sets the same).
    """
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1"}


def _pid_alive(pid: int) -> bool:
    """True if pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


class HostedAgent:
    """A Popen-like handle on one agent forked by the agent host (the host reaps it)."""

    def __init__(self, pid: int, args: list[str], host: AgentHost) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None
        self._host = host
        self._exited = threading.Event()

    def _set_exit(self, code: int) -> None:
        self.returncode = code
        self._exited.set()

    def poll(self) -> int | None:
        if self.returncode is None and self._host.lost and not _pid_alive(self.pid):
            self._set_exit(LOST_EXIT_CODE)  # orphaned when the host died; init reaped it
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            left = 0.05 if deadline is None else min(0.05, deadline - time.monotonic())
            if left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            self._exited.wait(left)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class AgentHost:
    """The launcher's side of deploy/agent_host.py: start it, ask it to fork agents, stop it.

    A reader thread turns the host's answers into HostedAgent handles and their exit codes.
    Requests are pipelined: start_many() writes them all, then collects the PIDs.
    """

    def __init__(
        self, python: str, log: IO[bytes], process_group: int, env: dict[str, str] | None = None
    ) -> None:
        self.proc = subprocess.Popen(
            [python, "-m", "deploy.agent_host"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=log,
            process_group=process_group,
            env=env,
        )
        self.lost = False  # the host's stdout ended: it exited (or closed it)
        self.ready = threading.Event()
        self.info: dict[str, Any] = {}
        self._cond = threading.Condition()
        self._replies: dict[int, dict[str, Any]] = {}
        self._handles: dict[int, HostedAgent] = {}
        self._args: dict[int, list[str]] = {}
        self._next_tag = 0
        self._write_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, name="agent-host-reader", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                logger.warning("agent host: bad line %r", line[:80])
                continue
            event = msg.get("event")
            with self._cond:
                if event == "ready":
                    self.info = msg
                    self.ready.set()
                elif event == "started":
                    tag = msg["tag"]
                    handle = HostedAgent(int(msg["pid"]), self._args.pop(tag, []), self)
                    self._handles[handle.pid] = handle
                    self._replies[tag] = {"handle": handle}
                elif event == "exited":
                    handle = self._handles.get(int(msg["pid"]))
                    if handle is not None:
                        handle._set_exit(int(msg["returncode"]))
                elif event == "error":
                    logger.warning("agent host: %s", msg.get("error"))
                    if msg.get("tag") is not None:
                        self._replies[msg["tag"]] = {"error": msg.get("error")}
                self._cond.notify_all()
        with self._cond:
            self.lost = True
            self.ready.set()
            self._cond.notify_all()
        for handle in list(self._handles.values()):
            handle._exited.set()  # wake waiters: poll() now checks the PID itself

    def await_ready(self, timeout: float = HOST_READY_TIMEOUT) -> bool:
        return self.ready.wait(timeout) and not self.lost

    def start_many(self, requests: list[tuple[list[str], Path]]) -> list[HostedAgent | str]:
        """Fork one agent per (argv for agent_fw.main, log path); a handle or an error each."""
        if not self.await_ready():
            return ["the agent host did not come up"] * len(requests)
        tags = []
        lines = []
        with self._cond:
            for argv, log in requests:
                tag, self._next_tag = self._next_tag, self._next_tag + 1
                self._args[tag] = argv
                tags.append(tag)
                lines.append(json.dumps({"op": "start", "tag": tag, "argv": argv, "log": str(log)}))
        try:
            with self._write_lock:
                assert self.proc.stdin is not None
                self.proc.stdin.write(("\n".join(lines) + "\n").encode())
                self.proc.stdin.flush()
        except (OSError, ValueError) as exc:
            return [f"cannot write to the agent host: {exc}"] * len(requests)
        out: list[HostedAgent | str] = []
        deadline = time.monotonic() + HOST_REPLY_TIMEOUT
        with self._cond:
            for tag in tags:
                while tag not in self._replies and not self.lost:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                reply = self._replies.pop(tag, None)
                if reply is None:
                    out.append("the agent host did not answer")
                else:
                    out.append(reply.get("handle") or str(reply.get("error")))
        return out

    def close(self, timeout: float) -> None:
        """Close the host's stdin (it stops and reaps any agent left) and wait for it, bounded."""
        with self._write_lock, contextlib.suppress(OSError):
            assert self.proc.stdin is not None
            self.proc.stdin.close()
        if not _wait(self.proc, timeout):
            logger.warning("agent host pid %d did not exit; killing it", self.proc.pid)
            self.proc.kill()
            _wait(self.proc, 2.0)
        self._reader.join(timeout=2.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


class Monitor:
    """The launcher's own bus client: live progress from the plant's progress and events.

    It follows ``plant/progress`` (the state, a few times per wall second), not every tick's
    ``plant/state``: a monitor woken at every tick would compete with the run for the CPUs.
    """

    def __init__(self, keys: RunKeys, endpoint: str, count_traffic: bool = False) -> None:
        self.keys = keys
        self.lock = threading.Lock()
        self.t = 0.0
        self.error_norm = float("nan")
        self.agents_alive: set[str] = set()
        self.events: list[PlantEvent] = []
        self.plant_up = threading.Event()
        self.coordinator_up = threading.Event()
        self.ended = threading.Event()
        self.bus = Bus(
            BusConfig(
                mode="client",
                connect=(endpoint,),
                connect_timeout_ms=int(PLANT_READY_TIMEOUT * 1000),
            )
        )
        self.bus.subscribe(keys.progress, PlantState, self._on_state)
        self.bus.subscribe(keys.events, PlantEvent, self._on_event)
        self.bus.watch_liveliness(keys.plant_alive, self._on_plant)
        self.bus.watch_liveliness(keys.coordinator_alive, self._on_coordinator)
        # Counting every message of the run costs the monitor a wake-up per message, which slows
        # a lockstep run, so it is only done when asked (eciton compare).
        self.traffic = self.bus.count_traffic(keys.all) if count_traffic else None
        self.bus.watch_liveliness(keys.all_alive, self._on_agent)

    def _on_state(self, _key: str, msg: PlantState) -> None:
        with self.lock:
            self.t = msg.t
            self.error_norm = float(np.linalg.norm(msg.e))

    def _on_event(self, _key: str, msg: PlantEvent) -> None:
        with self.lock:
            self.events.append(msg)
        if msg.kind == "end":
            self.ended.set()

    def _on_plant(self, _key: str, alive: bool) -> None:
        if alive:
            self.plant_up.set()

    def _on_coordinator(self, _key: str, alive: bool) -> None:
        if alive:
            self.coordinator_up.set()

    def _on_agent(self, key: str, alive: bool) -> None:
        try:
            agent_id = self.keys.agent_id_from_key(key)
        except ValueError:
            return
        with self.lock:
            (self.agents_alive.add if alive else self.agents_alive.discard)(agent_id)

    def snapshot(self) -> tuple[float, float, int]:
        with self.lock:
            return self.t, self.error_norm, len(self.agents_alive)

    def close(self) -> None:
        self.bus.close(timeout=2.0)


class Launcher:
    """Owns every process of one run. Use as a context manager."""

    def __init__(
        self,
        spec: RunSpec,
        python: str = sys.executable,
        count_traffic: bool = False,
        side_processes: Sequence[SideProcess] = (),
    ) -> None:
        names = [p.name for p in side_processes]
        if len(set(names)) != len(names):
            raise ValueError(f"side process names must differ: {names}")
        self.count_traffic = count_traffic
        self.side_processes = tuple(side_processes)
        self.spec = spec
        self.python = python
        self.keys = RunKeys(spec.run)
        self.port = free_loopback_port()
        self.endpoint = loopback_endpoint(self.port)
        self.plant: subprocess.Popen | None = None
        self.coordinator: subprocess.Popen | None = None
        self.agents: dict[str, subprocess.Popen | HostedAgent] = {}  # agent id -> its process
        self.agent_logs: dict[str, Path] = {}  # agent id -> its process's log
        self.host: AgentHost | None = None
        self.helpers: dict[str, subprocess.Popen] = {}  # side processes by name
        self.monitor: Monitor | None = None
        self.launched_at = 0.0
        self.failed: dict[str, int] = {}  # agents that exited with an error on their own
        self._logs: list[Any] = []
        self.child_env = child_environment()

    # --- starting -------------------------------------------------------------------------
    def __enter__(self) -> Launcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _log_file(self, name: str):
        f = open(self.spec.run_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed in close()
        self._logs.append(f)
        return f

    def start(self) -> None:
        spec = self.spec
        if spec.rt_priority and not realtime_permitted(spec.rt_priority + 1):
            raise SchedulingError(not_permitted_message(spec.rt_priority + 1))
        spec.run_dir.mkdir(parents=True, exist_ok=True)
        write_atomically(
            spec.run_dir / "run.json",
            json.dumps({"run": spec.run, "connect": [self.endpoint], "pid": os.getpid()}),
        )
        self.launched_at = time.monotonic()
        self.start_plant()
        for side in self.side_processes:
            self.start_helper(side.name, list(side.argv))
        if self.uses_agent_host:
            self.start_agent_host()  # its imports overlap the plant's start
        try:
            self.monitor = Monitor(self.keys, self.endpoint, self.count_traffic)
            up = self._await(self.monitor.plant_up, PLANT_READY_TIMEOUT)
        except BusError:
            up = False
        if not up:
            raise RuntimeError(f"the plant did not come up: {self._plant_log_tail()}")
        if spec.controller == "centralized":
            self.start_coordinator()
            if not self._await(self.monitor.coordinator_up, PLANT_READY_TIMEOUT):
                raise RuntimeError(
                    f"the coordinator did not come up; see {spec.run_dir / 'coordinator.log'}"
                )
        self.start_agents(spec.agents, per_process=spec.agents_per_process)

    @property
    def uses_agent_host(self) -> bool:
        return (
            self.spec.agent_host
            and self.spec.agent_program == "agent_fw"
            and os.environ.get(AGENT_HOST_ENV, "1") != "0"
        )

    def _plant_log_tail(self) -> str:
        assert self.plant is not None
        log = self.spec.run_dir / "plant.log"
        code = self.plant.poll()
        for f in self._logs:
            f.flush()
        lines = log.read_text(errors="replace").strip().splitlines() if log.exists() else []
        state = "still running" if code is None else f"exited with code {code}"
        return f"plant {state}; last log line: {lines[-1] if lines else '(empty)'} (log: {log})"

    def _await(self, event: threading.Event, timeout: float) -> bool:
        """Wait for event, failing early if the plant process has died."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if event.wait(0.05):
                return True
            if self.plant is not None and self.plant.poll() is not None:
                return event.is_set()
        return event.is_set()

    def plant_command(self) -> list[str]:
        s = self.spec
        cmd = [
            self.python, "-m", "plant",
            "--run", s.run,
            "--listen", self.endpoint,
            "--record", str(s.record_path),
            "--summary-out", str(s.run_dir / "summary.json"),
            "--clock", s.clock,
            "--agents", str(len(s.agents)),
            "--rate", repr(s.rate),
            "--duration", repr(s.duration),
            "--settle-hold", repr(s.settle_hold),
            "--barrier-timeout", repr(s.barrier_timeout),
            "--target=" + ",".join(repr(v) for v in s.target),  # '=': may start with '-'
            "--mass", repr(s.mass), "--inertia", repr(s.inertia), "--radius", repr(s.radius),
            "--scenario-json", json.dumps(s.scenario()),
        ]  # fmt: skip
        if s.stale_timeout is not None:
            cmd += ["--stale-timeout", repr(s.stale_timeout)]
        if not s.end_on_settle:
            cmd.append("--no-end-on-settle")
        if s.rt_priority:
            cmd += ["--rt-priority", str(s.rt_priority + 1)]  # above the agents
        return cmd + list(s.extra_plant_args)

    def agent_command(self, agents: AgentSpec | list[AgentSpec]) -> list[str]:
        """The command line of one agent process (of a group of agents with a list of them)."""
        s = self.spec
        cmd = [self.python, "-m", s.agent_program]
        if isinstance(agents, AgentSpec):
            cmd += [
                "--id", agents.agent_id,
                f"--r={agents.r_i[0]!r},{agents.r_i[1]!r}",  # '=': a leading minus is no option
                "--index", str(agents.index),
            ]  # fmt: skip
        else:
            members = [{"id": a.agent_id, "r": list(a.r_i), "index": a.index} for a in agents]
            cmd += ["--members", json.dumps(members)]
        cmd += [
            "--run", s.run,
            "--rate", repr(s.rate),
            "--noise", repr(s.noise), "--seed", str(s.seed),
            "--kp", repr(s.kp), "--kd", repr(s.kd),
            "--controller", s.controller,
            "--clock", s.clock,
            "--connect", self.endpoint,
            "--exit-with-parent",
        ]  # fmt: skip
        if s.f_max is not None:
            cmd += ["--fmax", repr(s.f_max)]
        if s.rate_limit is not None:
            cmd += ["--rate-limit", repr(s.rate_limit)]
        if s.watchdog is not None:
            cmd += ["--watchdog", repr(s.watchdog)]
        if s.rt_priority:
            cmd += ["--rt-priority", str(s.rt_priority)]
        if s.controller == "adaptive":  # the law needs the object's known m and I
            cmd += ["--mass", repr(s.mass), "--inertia", repr(s.inertia)]
        return cmd

    def start_plant(self) -> None:
        self.plant = subprocess.Popen(
            self.plant_command(),
            stdout=self._log_file("plant"),
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            process_group=0,  # a new group, led by the plant; agents join it
            env=self.child_env,
        )

    def start_coordinator(self) -> None:
        """Centralized mode: the process that computes J+ and commands every agent (eq. 8)."""
        assert self.plant is not None
        s = self.spec
        self.coordinator = subprocess.Popen(
            [self.python, "-m", "agent_fw.coordinator", "--run", s.run,
             "--connect", self.endpoint, "--kp", repr(s.kp), "--kd", repr(s.kd),
             "--rt-priority", str(s.rt_priority)],
            stdout=self._log_file("coordinator"),
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            process_group=self.plant.pid,
            env=self.child_env,
        )  # fmt: skip

    def start_agent_host(self) -> None:
        assert self.plant is not None
        self.host = AgentHost(
            self.python, self._log_file("agent-host"), self.plant.pid, env=self.child_env
        )

    def start_agent(self, agent: AgentSpec) -> subprocess.Popen | HostedAgent:
        return self.start_agents([agent])[0]

    def start_agents(
        self, agents: tuple[AgentSpec, ...] | list[AgentSpec], per_process: int = 1
    ) -> list[subprocess.Popen | HostedAgent]:
        """Start agents, ``per_process`` to a process (agent_fw/group.py), one handle each.

        Forked by the agent host if there is one, else (or if it fails) spawned. Agents that
        share a process share its handle in ``self.agents``.
        """
        for agent in agents:
            if agent.agent_id in self.agents and self.agents[agent.agent_id].poll() is None:
                raise ValueError(f"agent {agent.agent_id} is already running")
        groups = [list(agents[i : i + per_process]) for i in range(0, len(agents), per_process)]
        commands = [self.agent_command(g[0] if len(g) == 1 else g) for g in groups]
        names = [_log_name(g) for g in groups]
        hosted: list[HostedAgent | str] = []
        if self.host is not None and groups:
            logs = [self.spec.run_dir / f"{name}.log" for name in names]
            hosted = self.host.start_many(
                [(c[3:], log) for c, log in zip(commands, logs, strict=True)]
            )
        out: list[subprocess.Popen | HostedAgent] = []
        for i, group in enumerate(groups):
            handle = hosted[i] if i < len(hosted) else None
            if isinstance(handle, HostedAgent):
                handle.args = commands[i]
            else:
                if handle is not None:
                    logger.warning("agent host: %s; starting %s as a subprocess", handle, names[i])
                handle = self._spawn(commands[i], names[i])
            for agent in group:
                self.agents[agent.agent_id] = handle
                self.agent_logs[agent.agent_id] = self.spec.run_dir / f"{names[i]}.log"
            out += [handle] * len(group)
        return out

    def _spawn(self, command: list[str], name: str) -> subprocess.Popen:
        assert self.plant is not None
        return subprocess.Popen(
            command,
            stdout=self._log_file(name),
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            process_group=self.plant.pid,
            env=self.child_env,
        )

    def agent_processes(self) -> list[subprocess.Popen | HostedAgent]:
        """Every agent process started, once each (agents of a group share one)."""
        return list({id(p): p for p in self.agents.values()}.values())

    def start_helper(self, name: str, argv: list[str]) -> subprocess.Popen:
        """Start a side process (not an agent) in the run's group; close() stops and reaps it."""
        assert self.plant is not None
        proc = subprocess.Popen(
            argv,
            stdout=self._log_file(name),
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            process_group=self.plant.pid,
            env=self.child_env,
        )
        self.helpers[name] = proc
        return proc

    def signal_agent(self, agent_id: str, sig: int) -> None:
        """Signal the agent's process (with --agents-per-process: every agent in it)."""
        proc = self.agents[agent_id]
        if proc.poll() is None:
            proc.send_signal(sig)

    # --- waiting --------------------------------------------------------------------------
    def wait(
        self, progress: bool = False, timeout: float | None = None, stop_at_timeout: bool = False
    ) -> dict[str, Any]:
        """Run the fault/join schedule and wait for the plant to end; returns its summary.

        ``timeout`` bounds the wall time (default: 20x the run's duration + 60 s). When it
        passes, TimeoutError; with ``stop_at_timeout`` the run is ended instead (SIGTERM to the
        plant, which ends it and writes its summary, as on Ctrl-C) and the summary returned
        says so (``stopped_at_timeout_s``): for benches, where a plant that fell far behind
        real time is a finding, not a failure.
        """
        assert self.plant is not None and self.monitor is not None
        spec = self.spec
        faults = sorted(spec.faults, key=lambda f: f.t)
        joins = sorted(spec.joins, key=lambda j: j.t)
        limit = timeout if timeout is not None else spec.duration * 20 + 60
        deadline = time.monotonic() + limit
        stopped_at: float | None = None
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                disable=None,  # no bar when stderr is not a terminal
                mininterval=0.25,
                total=round(spec.duration, 2),
                unit="sim s",
                file=sys.stderr,
                bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} sim s [{elapsed}] {postfix}",
            )
        try:
            while self.plant.poll() is None:
                if time.monotonic() > deadline:
                    if not stop_at_timeout or stopped_at is not None:
                        raise TimeoutError(f"the run did not end within {limit:.0f} s")
                    logger.warning("the run did not end within %.0f s: stopping it", limit)
                    stopped_at = limit
                    self.plant.terminate()
                    deadline = time.monotonic() + STOP_GRACE + PLANT_READY_TIMEOUT
                t, err, alive = self.monitor.snapshot()
                while faults and t >= faults[0].t:
                    f = faults.pop(0)
                    logger.info("fault: signal %d to %s at t=%.2f", f.signal, f.agent_id, t)
                    self.signal_agent(f.agent_id, f.signal)
                while joins and t >= joins[0].t:
                    self.start_agent(joins.pop(0).agent)
                self._check_agents(killed={f.agent_id for f in spec.faults if f not in faults})
                if bar is not None:
                    bar.n = round(min(t, spec.duration), 2)
                    bar.set_postfix_str(f"||e||={err:.4f} agents={alive}", refresh=False)
                    bar.refresh()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.plant.wait(timeout=0.1)
        finally:
            if bar is not None:
                bar.close()
        summary_file = spec.run_dir / "summary.json"
        if self.plant.returncode != 0 or not summary_file.exists():
            raise RuntimeError(f"the run failed: {self._plant_log_tail()}")
        summary = json.loads(summary_file.read_text())
        mono = summary.get("all_forces_monotonic")
        summary["cold_start_s"] = None if mono is None else mono - self.launched_at
        summary["record"] = str(spec.record_path)
        summary["agents_failed"] = dict(self.failed)
        summary["stopped_at_timeout_s"] = stopped_at
        if self.monitor.traffic is not None:
            messages, size = self.monitor.traffic.snapshot()
            ticks = max(1, summary.get("ticks") or 1)
            summary["bus_messages_per_tick"] = messages / ticks
            summary["bus_bytes_per_tick"] = size / ticks
        return summary

    def _check_agents(self, killed: set[str]) -> None:
        """Report (once) every agent that exited on its own with an error."""
        killed_procs = {id(self.agents[a]) for a in killed if a in self.agents}  # and group-mates
        for agent_id, proc in self.agents.items():
            code = proc.poll()
            if code in (None, 0) or id(proc) in killed_procs or agent_id in self.failed:
                continue
            self.failed[agent_id] = code
            log = self.agent_logs[agent_id]
            tail = log.read_text(errors="replace").strip().splitlines()[-1:] or [""]
            logger.warning("agent %s exited with code %s: %s", agent_id, code, tail[0])
            print(
                f"warning: agent {agent_id} exited with code {code}: {tail[0]} (log: {log})",
                file=sys.stderr,
            )

    # --- stopping -------------------------------------------------------------------------
    def children(self) -> list[subprocess.Popen | HostedAgent]:
        procs = self.agent_processes()
        procs += list(self.helpers.values())
        if self.host is not None:
            procs.append(self.host.proc)
        if self.coordinator is not None:
            procs.append(self.coordinator)
        if self.plant is not None:
            procs.append(self.plant)
        return procs

    def close(self) -> dict[str, int | None]:
        """Stop every child (agents first, then the plant), bounded; returns exit codes."""
        if self.monitor is not None:
            self.monitor.close()
            self.monitor = None
        # Agents usually exit on the plant's end event; give them a moment, then insist.
        deadline = time.monotonic() + STOP_GRACE
        for proc in self.agent_processes():
            _wait(proc, max(0.0, deadline - time.monotonic()))
        # The agent host is stopped last: it is its agents' reaper (it also stops any it has).
        host = self.host.proc if self.host is not None else None
        procs = [p for p in self.children() if p is not host]
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + STOP_GRACE
        for proc in procs:
            if not _wait(proc, max(0.0, deadline - time.monotonic())):
                logger.warning("pid %d ignored SIGTERM; killing it", proc.pid)
                proc.kill()
                _wait(proc, 2.0)
        if self.host is not None:
            self.host.close(STOP_GRACE)
        if self.plant is not None and any(p.returncode is None for p in self.children()):
            # a child that survived SIGKILL's reaping: take the whole group down
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.plant.pid, signal.SIGKILL)
        for f in self._logs:
            f.close()
        self._logs.clear()
        codes = {name: p.returncode for name, p in self.agents.items()}
        if self.plant is not None:
            codes["plant"] = self.plant.returncode
        return codes


def _log_name(agents: list[AgentSpec]) -> str:
    """The log file stem of one agent process: agent-<id>, or agents-<first>..<last>."""
    if len(agents) == 1:
        return f"agent-{agents[0].agent_id}"
    return f"agents-{agents[0].agent_id}..{agents[-1].agent_id}"


def _wait(proc: subprocess.Popen | HostedAgent, timeout: float) -> bool:
    try:
        proc.wait(timeout=timeout)
        return True
    except subprocess.TimeoutExpired:
        return False
