"""The specification of one run: its agents, fault and join schedule, side processes, and
every setting the plant and agent processes are started with (``RunSpec``).

Plain frozen dataclasses; ``RunSpec.scenario()`` is the JSON the plant writes into its record.
The launcher (deploy/launcher.py) turns a RunSpec into processes.
"""

from __future__ import annotations

import math
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus.scheduling import check_priority
from bus.security import check_exposure

# What a run may ask for; RunSpec refuses anything outside, naming the value and the limit.
RATE_MIN, RATE_MAX = 1.0, 1000.0  # [Hz] what a fixed-rate loop on a time-shared OS can keep
PHYSICS_DT_MIN = 1e-5  # [s] below this a tick is more than 100000 integration steps at 1 Hz


class RunSpecError(ValueError):
    """A run specification outside its limits (the message names the value and the limit)."""


def _finite(name: str, v: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise RunSpecError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def _positive(name: str, v: float) -> None:
    if _finite(name, v) <= 0:
        raise RunSpecError(f"{name} must be > 0, got {v!r}")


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
    physics_dt: float | None = None  # [s] the plant's step (None: the plant's default)
    extra_plant_args: tuple[str, ...] = field(default=())
    agent_host: bool = True  # fork agents from one agent host; False: a subprocess per agent
    agents_per_process: int = 1  # >1: the starting agents share processes (agent_fw/group.py)
    # The module an agent process runs (python -m) with agent_fw.main's command line; one other
    # than agent_fw is spawned one agent per process (the agent host forks agent_fw only).
    agent_program: str = "agent_fw"
    # > 0: every agent process (and the coordinator) runs SCHED_FIFO at this priority and the
    # plant at one above it (bus/scheduling.py); 0: Linux's time-sharing, the default.
    rt_priority: int = 0
    # Security (docs/security.md). secure: the run has credentials, one user per party, and
    # the plant holds the rules by role; join_slots spare agent credentials are left for
    # agents joined by hand. listen: endpoints the plant listens on besides the launcher's
    # loopback one (off loopback: tls/ with tls_certificate and tls_private_key, unless
    # insecure, which also turns the credentials off).
    secure: bool = True
    join_slots: int = 3
    listen: tuple[str, ...] = ()
    tls_certificate: str | None = None
    tls_private_key: str | None = None

    def __post_init__(self) -> None:
        check_priority(self.rt_priority)
        self._check_limits()
        self._check_schedule()
        object.__setattr__(self, "listen", tuple(self.listen))
        j = self.join_slots
        if isinstance(j, bool) or not isinstance(j, int) or j < 0:
            raise ValueError(f"join_slots must be an int >= 0, got {j!r}")
        for name in ("tls_certificate", "tls_private_key"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                flag = "--tls-cert" if name == "tls_certificate" else "--tls-key"
                raise ValueError(f"eciton run: {flag}: no such file: {path}")
        if any(ep.startswith("tls/") for ep in self.listen) and self.tls_certificate is None:
            raise ValueError("eciton run: a tls/ --listen endpoint needs --tls-cert and --tls-key")
        check_exposure(
            self.listen,
            tls=self.tls_certificate is not None and self.tls_private_key is not None,
            credentials=self.secure,
            insecure=not self.secure,
            who="eciton run",
        )
        k = self.agents_per_process
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"agents_per_process must be an int >= 1, got {k!r}")
        if k > 1 and self.agent_program != "agent_fw":
            raise ValueError(f"{self.agent_program} runs one agent per process")

    def _check_limits(self) -> None:
        """Every number a run is started with, against what the processes can do with it."""
        rate = _finite("--rate", self.rate)
        if not RATE_MIN <= rate <= RATE_MAX:
            raise RunSpecError(
                f"--rate {rate:g} Hz is outside {RATE_MIN:g}-{RATE_MAX:g} Hz, what a fixed-rate "
                f"control loop can keep"
            )
        if self.physics_dt is not None:
            dt, tick = _finite("--physics-dt", self.physics_dt), 1.0 / rate
            if not PHYSICS_DT_MIN <= dt <= tick:
                raise RunSpecError(
                    f"--physics-dt {dt:g} s is outside {PHYSICS_DT_MIN:g} s to one tick "
                    f"({tick:g} s at --rate {rate:g})"
                )
        _positive("--duration", self.duration)
        _positive("--kp (the gain K_p)", self.kp)
        _positive("--kd (the gain K_d)", self.kd)
        for name, v in (("--mass", self.mass), ("--inertia", self.inertia)):
            _positive(name, v)
        _positive("--radius", self.radius)
        if self.f_max is not None:
            _positive("--fmax", self.f_max)
        if self.rate_limit is not None:
            _positive("--rate-limit", self.rate_limit)
        if _finite("--noise", self.noise) < 0:
            raise RunSpecError(f"--noise must be >= 0, got {self.noise!r}")
        for v in self.target:
            _finite("--target", v)

    def _check_schedule(self) -> None:
        """Faults and joins inside [0, duration], faults on agents the run has."""
        ids = [a.agent_id for a in self.agents] + [j.agent.agent_id for j in self.joins]
        if len(set(ids)) != len(ids):
            raise RunSpecError(f"agent ids must differ, got {ids}")
        for what, t, who in [("--kill", f.t, f.agent_id) for f in self.faults] + [
            ("--join", j.t, j.agent.agent_id) for j in self.joins
        ]:
            t = _finite(f"{what} {who}: its time", t)
            if not 0.0 <= t <= self.duration:
                raise RunSpecError(
                    f"{what} {who}@{t:g}: the time must be within 0-{self.duration:g} s "
                    f"(--duration {self.duration:g}), or it never fires"
                )
        joins_at = {j.agent.agent_id: j.t for j in self.joins}
        for f in self.faults:
            if f.agent_id not in ids:
                raise RunSpecError(
                    f"--kill {f.agent_id}@{f.t:g}: the run has no agent {f.agent_id!r} "
                    f"(its agents: {', '.join(ids)})"
                )
            if f.t < joins_at.get(f.agent_id, 0.0):
                raise RunSpecError(
                    f"--kill {f.agent_id}@{f.t:g}: {f.agent_id} joins only at "
                    f"t = {joins_at[f.agent_id]:g} s"
                )

    @property
    def run_dir(self) -> Path:
        return self.out_dir / self.run

    @property
    def secrets_dir(self) -> Path:
        return self.run_dir / "secrets"

    def agent_processes(self) -> list[list[AgentSpec]]:
        """The starting agents as the launcher starts them, ``agents_per_process`` each."""
        k, a = self.agents_per_process, self.agents
        return [list(a[i : i + k]) for i in range(0, len(a), k)]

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
