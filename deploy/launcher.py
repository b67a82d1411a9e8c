"""Start a run: the plant and N agent processes, watched over the bus, always cleaned up.

Children are separate OS processes started with subprocess (a fresh interpreter each: nothing is
forked from a process that holds a Zenoh session). The plant leads a new process group and every
other child joins it, so each child is tracked by PID and the whole run by its group, and
OUT/RUN/pids.json maps each role and agent id to its PID. Whatever happens (success, an
exception, Ctrl-C), `Launcher.close()` asks a running plant to end (it finishes its record and
tells the agents), then each child left to stop (SIGTERM), waits a bounded time, SIGKILLs what
is left and reaps everything. The plant also ends by itself once the launcher is gone
(``--parent-pid``), and the agent host once its stdin closes, so a SIGKILLed launcher leaves
no run behind.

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

The run's specification is deploy/run_spec.py, the agent-host client deploy/agent_host_client.py,
the bus observer deploy/monitor.py (all re-exported here). This module stays over 400 lines
because ``Launcher`` is one object: starting, the fault schedule and the bounded stop all work
on the same handles of every child, and apart they would pass that state between them.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from agent_fw.faults import FaultWindow
from bus.keys import RunKeys
from bus.scheduling import (
    SchedulingError,
    not_permitted_message,
    realtime_permitted,
)
from bus.security import COORDINATOR_USER, OBSERVER_USER, RunSecrets, group_user
from bus.session import BusError, free_loopback_port, loopback_endpoint
from deploy.agent_host_client import (
    HOST_READY_TIMEOUT,
    HOST_REPLY_TIMEOUT,
    LOST_EXIT_CODE,
    AgentHost,
    HostedAgent,
    wait_for_exit,
)
from deploy.monitor import PLANT_READY_TIMEOUT, Monitor
from deploy.run_spec import AgentSpec, Join, RunSpec, SideProcess, rim_agents

__all__ = [
    "AGENT_HOST_ENV",
    "HOST_READY_TIMEOUT",
    "HOST_REPLY_TIMEOUT",
    "LOST_EXIT_CODE",
    "PLANT_READY_TIMEOUT",
    "STOP_GRACE",
    "AgentHost",
    "AgentSpec",
    "FaultWindow",
    "HostedAgent",
    "Join",
    "Launcher",
    "Monitor",
    "RunSpec",
    "SideProcess",
    "child_environment",
    "rim_agents",
    "write_atomically",
]

logger = logging.getLogger(__name__)

STOP_GRACE = 5.0  # [s] after SIGTERM before SIGKILL
AGENT_END_GRACE = 1.0  # [s] for agents to exit on the plant's end before they get SIGTERM
AGENT_HOST_ENV = "ECITON_AGENT_HOST"  # "0": one subprocess per agent, whatever the RunSpec says
# The plant's events that show a fault: its agent gone, silent, refused or late.
NOTICED = ("leave", "stale", "barrier_timeout", "duplicate_id", "refused")
MEMBERSHIP_KINDS = ("join", "leave", "stale", "barrier_timeout", "recovered", "barrier_rejoin")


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


class Launcher:
    """Owns every process of one run. Use as a context manager."""

    def __init__(
        self,
        spec: RunSpec,
        python: str = sys.executable,
        count_traffic: bool = False,
        side_processes: Sequence[SideProcess] = (),
        on_plant_up: Callable[[Launcher], None] | None = None,
    ) -> None:
        names = [p.name for p in side_processes]
        if len(set(names)) != len(names):
            raise ValueError(f"side process names must differ: {names}")
        self.count_traffic = count_traffic
        self.side_processes = tuple(side_processes)
        self.on_plant_up = on_plant_up  # called once the plant is up, before any agent starts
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
        self.faults_applied: dict[int, float] = {}  # fault index -> sim time the launcher sent it
        self._fault_lock = threading.Lock()
        self._stopped: dict[int, tuple[Any, threading.Timer]] = {}  # SIGSTOPped, to SIGCONT
        self._timers: list[threading.Timer] = []  # side processes' ends
        self._due_joins: queue.SimpleQueue[Join] = queue.SimpleQueue()
        self._logs: list[Any] = []
        self.child_env = child_environment()
        self.secrets: RunSecrets | None = None  # the run's credentials, with spec.secure

    def _credentials(self, user: str) -> str | None:
        """The credentials file of ``user`` in a secured run (None in an unsecured one)."""
        return None if self.secrets is None else str(self.secrets.credentials(user))

    def _credentials_args(self, user: str) -> list[str]:
        path = self._credentials(user)
        return [] if path is None else ["--credentials", path]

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
        if spec.secure:
            groups = spec.agent_processes()
            self.secrets = RunSecrets.create(
                spec.secrets_dir,
                [g[0].agent_id if len(g) == 1 else [a.agent_id for a in g] for g in groups]
                + [j.agent.agent_id for j in spec.joins],
                spare=spec.join_slots + sum(f.kind == "babbler" for f in spec.faults),
            )
        info = {"run": spec.run, "connect": [self.endpoint], "pid": os.getpid()}
        if spec.listen:
            info["listen"] = list(spec.listen)
        write_atomically(spec.run_dir / "run.json", json.dumps(info))
        write_atomically(self.config_path, json.dumps(self.run_configuration(), indent=1))
        self.launched_at = time.monotonic()
        self.start_plant()
        for side in self.side_processes:
            self.start_helper(side.name, list(side.argv))
        if self.uses_agent_host:
            self.start_agent_host()  # its imports overlap the plant's start
        try:
            self.monitor = Monitor(
                self.keys,
                self.endpoint,
                self.count_traffic,
                self._credentials(OBSERVER_USER),
                at=self._scheduled_actions(),
            )
            up = self._await(self.monitor.plant_up, PLANT_READY_TIMEOUT)
        except BusError:
            up = False
        if not up:
            raise RuntimeError(f"the plant did not come up: {self._plant_log_tail()}")
        if self.on_plant_up is not None:
            self.on_plant_up(self)
        if spec.controller == "centralized":
            self.start_coordinator()
            if not self._await(self.monitor.coordinator_up, PLANT_READY_TIMEOUT):
                raise RuntimeError(
                    f"the coordinator did not come up; see {spec.run_dir / 'coordinator.log'}"
                )
        self.start_agents(spec.agents, per_process=spec.agents_per_process)
        for j in spec.joins:  # a join too early for a tick before it: with the others
            if j.t <= self._join_lead:
                self.start_agent(j.agent)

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

    @property
    def config_path(self) -> Path:
        """RUN/config.json: the run's configuration, which the plant and every agent read."""
        return self.spec.run_dir / "config.json"

    def run_configuration(self) -> dict[str, Any]:
        """What config.json holds: the RunSpec whole (``scenario``) and how this launcher
        started it (``launch``: its endpoints, files, pid and security)."""
        s = self.spec
        return {
            "scenario": s.to_dict(),
            "launch": {
                "connect": self.endpoint,
                "listen": [self.endpoint, *s.listen],
                "record": str(s.record_path),
                "summary": str(s.run_dir / "summary.json"),
                "parent_pid": os.getpid(),  # the plant ends with this launcher
                "secrets": None if self.secrets is None else str(self.secrets.directory),
                # RunSpec checked that an exposed listener without credentials was asked for
                "insecure": self.secrets is None and bool(s.listen),
            },
        }

    def plant_command(self) -> list[str]:
        cmd = [self.python, "-m", "plant", "--config", str(self.config_path)]
        return cmd + list(self.spec.extra_plant_args)

    def agent_command(self, agents: AgentSpec | list[AgentSpec]) -> list[str]:
        """The command line of one agent process (of a group of agents with a list of them):
        the run's configuration file and the ids it runs."""
        group = [agents] if isinstance(agents, AgentSpec) else list(agents)
        ids = [a.agent_id for a in group]
        user = ids[0] if len(ids) == 1 else group_user(ids)
        return [
            self.python, "-m", self.spec.agent_program,
            "--config", str(self.config_path),
            "--id", ",".join(ids),
            *self._credentials_args(user),
        ]  # fmt: skip

    def start_plant(self) -> None:
        # a new group, led by the plant; every other child joins it
        self.plant = self._spawn(self.plant_command(), "plant", process_group=0)

    def start_coordinator(self) -> None:
        """Centralized mode: the process that computes J+ and commands every agent (eq. 8)."""
        s = self.spec
        self.coordinator = self._spawn(
            [self.python, "-m", "agent_fw.coordinator", "--run", s.run,
             "--connect", self.endpoint, "--kp", repr(s.kp), "--kd", repr(s.kd),
             "--rt-priority", str(s.rt_priority), *self._credentials_args(COORDINATOR_USER)],
            "coordinator",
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
        self.write_pids()
        return out

    def _spawn(
        self, command: list[str], name: str, process_group: int | None = None
    ) -> subprocess.Popen:
        """Start one child with its output in <name>.log, in the plant's process group unless
        ``process_group`` says otherwise."""
        if process_group is None:
            assert self.plant is not None
            process_group = self.plant.pid
        return subprocess.Popen(
            command,
            stdout=self._log_file(name),
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            process_group=process_group,
            env=self.child_env,
        )

    def agent_processes(self) -> list[subprocess.Popen | HostedAgent]:
        """Every agent process started, once each (agents of a group share one)."""
        return list({id(p): p for p in self.agents.values()}.values())

    def start_helper(self, name: str, argv: list[str]) -> subprocess.Popen:
        """Start a side process (not an agent) in the run's group; close() stops and reaps it."""
        proc = self._spawn(argv, name)
        self.helpers[name] = proc
        return proc

    def pids(self) -> dict[str, Any]:
        """The run's processes by role: the plant, the agent host, the coordinator, each agent
        id (agents of a group share a pid) and each side process."""
        return {
            "plant": None if self.plant is None else self.plant.pid,
            "agent_host": None if self.host is None else self.host.proc.pid,
            "coordinator": None if self.coordinator is None else self.coordinator.pid,
            "agents": {agent_id: p.pid for agent_id, p in self.agents.items()},
            "side": {name: p.pid for name, p in self.helpers.items()},
        }

    def write_pids(self) -> None:
        """OUT/RUN/pids.json: ``pids()``, rewritten (atomically) as agents start and join."""
        write_atomically(self.spec.run_dir / "pids.json", json.dumps(self.pids(), indent=1))

    # --- faults and joins on their ticks ----------------------------------------------------
    def _carried_out_here(self, fault: FaultWindow) -> bool:
        """Whether the launcher injects ``fault``: a freeze of an agent alone in its process
        (SIGSTOP), a plant freeze and the hostile processes. The firmware injects the others
        that hit an agent (kill, leave, a group member's freeze, sensing, link; on the tick),
        the plant's motor model the actuator kinds."""
        if fault.kind == "freeze":
            grouped = {a.agent_id for g in self.spec.agent_processes() if len(g) > 1 for a in g}
            return not any(a in grouped for a in fault.agents)
        return fault.where in ("plant", "hostile")

    def _scheduled_actions(self) -> list[tuple[float, Callable[[float], None]]]:
        """What the monitor does on the first tick at or past a sim time: the faults the
        launcher injects, and the joins, handed to ``wait``'s loop. In lockstep a joiner is
        started a tick and a half early: the plant holds the join's tick until it is in."""
        spec = self.spec
        out = [
            (f.t, self._fault_action(i, f))
            for i, f in enumerate(spec.faults)
            if self._carried_out_here(f)
        ]
        for j in spec.joins:
            if j.t > self._join_lead:
                out.append((j.t - self._join_lead, lambda _t, j=j: self._due_joins.put(j)))
        return out

    @property
    def _join_lead(self) -> float:
        return 1.5 / self.spec.rate if self.spec.clock == "lockstep" else 0.0

    def _fault_action(self, index: int, fault: FaultWindow) -> Callable[[float], None]:
        """The action injecting ``fault`` (the ``index``-th of the run) on tick t."""

        def apply(t: float) -> None:
            logger.info("fault %s on %s at t=%.4f", fault.kind, ",".join(fault.agents), t)
            try:
                self._inject(index, fault)
            except (OSError, ValueError, KeyError) as exc:
                logger.warning("fault %s at t=%.4f not injected: %s", fault.kind, t, exc)
                return
            with self._fault_lock:
                self.faults_applied[index] = t

        return apply

    def _inject(self, index: int, fault: FaultWindow) -> None:
        if fault.kind == "freeze":
            for agent_id in fault.agents:
                self._stop_for(self.agents[agent_id], fault.duration)
        elif fault.kind == "plant_freeze":
            assert self.plant is not None
            self._stop_for(self.plant, fault.duration)
        elif fault.kind == "babbler":
            from deploy import hostile

            argv = hostile.babbler_argv(
                self.python, self.spec.run, self.endpoint,
                str(self.secrets.claim_spare()) if self.secrets else None,
                fault.rate, fault.duration,
            )  # fmt: skip
            self._start_for(f"babbler-{index}", argv, fault.duration)
        elif fault.kind == "duplicate_id":
            agent = self.spec.agent(fault.agents[0])
            name = f"duplicate-{agent.agent_id}"
            self._start_for(name, self.agent_command(agent), fault.duration)

    def _stop_for(self, proc: Any, duration: float | None) -> None:
        """SIGSTOP ``proc``, and SIGCONT it ``duration`` s of wall time later (or at close)."""
        if proc.poll() is not None:
            raise ValueError(f"pid {proc.pid} has exited")
        proc.send_signal(signal.SIGSTOP)
        timer = threading.Timer(duration or 0.0, self._resume, (proc,))
        timer.daemon = True
        with self._fault_lock:
            self._stopped[id(proc)] = (proc, timer)
        timer.start()

    def _resume(self, proc: Any) -> None:
        with self._fault_lock:
            entry = self._stopped.pop(id(proc), None)
        if entry is not None and proc.poll() is None:
            with contextlib.suppress(OSError):
                proc.send_signal(signal.SIGCONT)

    def _start_for(self, name: str, argv: list[str], duration: float | None) -> None:
        """A side process for ``duration`` s of wall time (None: to the end of the run)."""
        proc = self.start_helper(name, argv)
        self.write_pids()
        if duration is not None:
            timer = threading.Timer(duration, lambda: proc.poll() is None and proc.terminate())
            timer.daemon = True
            timer.start()
            self._timers.append(timer)

    def fault_report(self) -> list[dict[str, Any]]:
        """Every fault of the run: its kind, agents, duration and parameters, the sim time it
        was asked for (``asked_t``), the one it was injected at (``applied_t``: the tick the
        launcher sent it on, else the plant's ``fault`` event, the tick the firmware and the
        motor model act from; None: never) and the one the plant noticed it at
        (``noticed_t``: its first leave, stale, refusal or barrier timeout of one of its agents
        from then on; None: nothing on the wire showed it)."""
        events = [] if self.monitor is None else list(self.monitor.events)
        with self._fault_lock:
            launched = dict(self.faults_applied)
        out = []
        for i, f in enumerate(self.spec.faults):
            applied = launched.get(i)
            if applied is None:
                applied = next(
                    (e.t for e in events if e.kind == "fault" and _is_event_of(e, f)), None
                )
            noticed = None
            if applied is not None and f.agents:
                noticed = next(
                    (
                        e.t
                        for e in events
                        if e.kind in NOTICED and e.agent_id in f.agents and e.t >= applied
                    ),
                    None,
                )
            item = f.to_dict()
            params = {k: v for k, v in item.items() if k not in ("kind", "t", "agents", "duration")}
            out.append({
                "kind": f.kind, "agents": list(f.agents), "duration": f.duration,
                "params": params, "asked_t": f.t, "applied_t": applied, "noticed_t": noticed,
            })  # fmt: skip
        return out + _live_fault_report(events)

    def membership_report(self) -> list[dict[str, Any]]:
        """The plant's membership events, in order: join, leave, and an agent going stale
        (``stale``, ``barrier_timeout``) and coming back (``recovered``, ``barrier_rejoin``),
        each with the plant's detail."""
        events = [] if self.monitor is None else list(self.monitor.events)
        return [
            {"kind": e.kind, "t": e.t, "agent_id": e.agent_id, "detail": e.detail}
            for e in events
            if e.kind in MEMBERSHIP_KINDS
        ]

    def signal_agent(self, agent_id: str, sig: int) -> None:
        """Signal the agent's process (with --agents-per-process: every agent in it)."""
        proc = self.agents[agent_id]
        if proc.poll() is None:
            proc.send_signal(sig)

    # --- waiting --------------------------------------------------------------------------
    def wait(
        self, progress: bool = False, timeout: float | None = None, stop_at_timeout: bool = False
    ) -> dict[str, Any]:
        """Run the join schedule and wait for the plant to end; returns its summary (with the
        faults, which the monitor sends on their ticks, the formation and the membership).

        ``timeout`` bounds the wall time (default: 20x the run's duration + 60 s). When it
        passes, TimeoutError; with ``stop_at_timeout`` the run is ended instead (SIGTERM to the
        plant, which ends it and writes its summary, as on Ctrl-C) and the summary returned
        says so (``stopped_at_timeout_s``): for benches, where a plant that fell far behind
        real time is a finding, not a failure.
        """
        assert self.plant is not None and self.monitor is not None
        spec = self.spec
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
                if progress:
                    for line in self.monitor.take_warnings():
                        (bar.write if bar is not None else print)(line, file=sys.stderr)
                while not self._due_joins.empty():
                    self.start_agent(self._due_joins.get().agent)
                self._check_agents(killed=self._killed)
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
        with contextlib.suppress(OSError):
            summary["record_bytes"] = spec.record_path.stat().st_size
        summary["agents_failed"] = dict(self.failed)
        summary["stopped_at_timeout_s"] = stopped_at
        summary["faults"] = self.fault_report()
        summary["membership"] = self.membership_report()
        summary["formation"] = [
            {"agent_id": a.agent_id, "angle_deg": _angle_deg(a), "r": list(a.r_i), "joins_at": None}
            for a in spec.agents
        ] + [
            {"agent_id": j.agent.agent_id, "angle_deg": _angle_deg(j.agent),
             "r": list(j.agent.r_i), "joins_at": j.t}
            for j in spec.joins
        ]  # fmt: skip
        if self.monitor.traffic is not None:
            messages, size = self.monitor.traffic.snapshot()
            ticks = max(1, summary.get("ticks") or 1)
            summary["bus_messages_per_tick"] = messages / ticks
            summary["bus_bytes_per_tick"] = size / ticks
        return summary

    @property
    def _killed(self) -> set[str]:
        """The agents a kill fault ends with SIGKILL, scheduled or injected live (`eciton
        fault`): their exit is no failure."""
        live = [] if self.monitor is None else _live_faults_of(list(self.monitor.events))
        return {a for f in [*self.spec.faults, *live] if f.kind == "kill" for a in f.agents}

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
        """Stop every child, bounded; returns exit codes.

        A plant still running (Ctrl-C, an error) is asked to end first: it finishes its
        record and publishes its end, on which the agents exit; whatever is left after
        AGENT_END_GRACE is asked (SIGTERM), then told (SIGKILL). If the stop itself is cut
        short (a second Ctrl-C), the run's whole process group is killed on the way out, so
        the plant is never left running alone.
        """
        try:
            self._stop_children()
        except BaseException:
            self._kill_group()
            raise
        finally:
            for f in self._logs:
                f.close()
            self._logs.clear()
        codes = {name: p.returncode for name, p in self.agents.items()}
        if self.plant is not None:
            codes["plant"] = self.plant.returncode
        return codes

    def _kill_group(self) -> None:
        if self.plant is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.plant.pid, signal.SIGKILL)
        for proc in self.children():
            with contextlib.suppress(OSError):
                proc.kill()

    def _stop_children(self) -> None:
        for timer in self._timers:
            timer.cancel()
        with self._fault_lock:
            stopped, self._stopped = list(self._stopped.values()), {}
        for proc, timer in stopped:  # a stopped process would not see its SIGTERM
            timer.cancel()
            if proc.poll() is None:
                with contextlib.suppress(OSError):
                    proc.send_signal(signal.SIGCONT)
        if self.plant is not None and self.plant.poll() is None:
            self.plant.terminate()  # ends the run: the record is finished, the agents told
        if self.monitor is not None:
            self.monitor.close()
            self.monitor = None
        # Agents exit on the plant's end event; give them a moment, then insist.
        deadline = time.monotonic() + AGENT_END_GRACE
        for proc in self.agent_processes():
            wait_for_exit(proc, max(0.0, deadline - time.monotonic()))
        # The agent host is stopped last: it is its agents' reaper (it also stops any it has).
        host = self.host.proc if self.host is not None else None
        procs = [p for p in self.children() if p is not host]
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + STOP_GRACE
        for proc in procs:
            if not wait_for_exit(proc, max(0.0, deadline - time.monotonic())):
                logger.warning("pid %d ignored SIGTERM; killing it", proc.pid)
                proc.kill()
                wait_for_exit(proc, 2.0)
        if self.host is not None:
            self.host.close(STOP_GRACE)
        if self.plant is not None and any(p.returncode is None for p in self.children()):
            # a child that survived SIGKILL's reaping: take the whole group down
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.plant.pid, signal.SIGKILL)


def _is_event_of(event: Any, fault: FaultWindow) -> bool:
    """Whether a plant ``fault`` event (plant.actuators.fault_event_data) is ``fault``'s."""
    data = event.data or {}
    return (
        data.get("fault_kind") == fault.kind
        and data.get("asked_t") == fault.t
        and data.get("agents") == ",".join(fault.agents)
    )


def _live_faults_of(events: list[Any]) -> list[FaultWindow]:
    """The faults injected live (`eciton fault`) that the plant's ``fault`` events show."""
    out = []
    for e in events:
        data = e.data or {}
        if e.kind == "fault" and data.get("live"):
            agents = tuple(a for a in str(data.get("agents", "")).split(",") if a)
            kind, duration = str(data.get("fault_kind")), data.get("duration")
            with contextlib.suppress(ValueError):  # a kind of a newer plant: not ours to read
                params = json.loads(str(data.get("params") or "{}"))
                out.append(FaultWindow(kind, e.t, agents, duration, **params))
    return out


def _live_fault_report(events: list[Any]) -> list[dict[str, Any]]:
    """``fault_report``'s entries of the faults injected live: applied when the plant took
    them (its ``fault`` event), noticed at the first NOTICED event of one of their agents."""
    out = []
    for f in _live_faults_of(events):
        noticed = next(
            (e.t for e in events if e.kind in NOTICED and e.agent_id in f.agents and e.t >= f.t),
            None,
        )
        item = f.to_dict()
        params = {k: v for k, v in item.items() if k not in ("kind", "t", "agents", "duration")}
        out.append({
            "kind": f.kind, "agents": list(f.agents), "duration": f.duration, "params": params,
            "asked_t": None, "applied_t": f.t, "noticed_t": noticed, "live": True,
        })  # fmt: skip
    return out


def _angle_deg(agent: AgentSpec) -> float:
    """The agent's angle on the rim [deg], in [0, 360)."""
    return math.degrees(math.atan2(agent.r_i[1], agent.r_i[0])) % 360.0


def _log_name(agents: list[AgentSpec]) -> str:
    """The log file stem of one agent process: agent-<id>, or agents-<first>..<last>."""
    if len(agents) == 1:
        return f"agent-{agents[0].agent_id}"
    return f"agents-{agents[0].agent_id}..{agents[-1].agent_id}"
