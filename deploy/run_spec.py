"""The specification of one run: its agents, fault and join schedule, side processes, and
every setting the plant and agent processes are started with (``RunSpec``).

Plain frozen dataclasses. A RunSpec is the run's one configuration: ``to_dict()`` is written to
the run directory (config.json), read whole by the plant and every agent process, recorded in
the MCAP file, and read back by ``RunSpec.from_dict`` for ``eciton run --replay``. Every field's
default is defined here once; `eciton run`'s flags and scenario files (deploy/scenario_file.py)
only override fields. The launcher (deploy/launcher.py) turns a RunSpec into processes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent_fw.faults import FaultSpecError, FaultWindow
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


# Agent programs that run several agents in one process (--members, agents_per_process > 1).
GROUPED_PROGRAMS = ("agent_fw", "deploy.bench.echo_agent")


@dataclass(frozen=True)
class AgentSpec:
    agent_id: str
    r_i: tuple[float, float]
    index: int  # noise stream

    def __post_init__(self) -> None:
        object.__setattr__(self, "r_i", (float(self.r_i[0]), float(self.r_i[1])))


# Kinds a lockstep run cannot hold: the barrier would wait its timeout for every lost message,
# and a frozen plant is no different from a slow one when every agent waits for it.
REALTIME_ONLY = ("link_loss", "link_delay", "link_cut", "plant_freeze")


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
    duration: float = 30.0
    settle_hold: float = 1.0
    end_on_settle: bool = True
    stale_timeout: float | None = None
    barrier_timeout: float = 1.0
    watchdog: float | None = None
    faults: tuple[FaultWindow, ...] = ()
    joins: tuple[Join, ...] = ()
    physics_dt: float | None = None  # [s] the plant's step (None: the plant's default)
    extra_plant_args: tuple[str, ...] = field(default=())
    agent_host: bool = True  # fork agents from one agent host; False: a subprocess per agent
    agents_per_process: int = 1  # >1: the starting agents share processes (agent_fw/group.py)
    # The module an agent process runs (python -m) with agent_fw.main's command line; one other
    # than agent_fw is spawned (the agent host forks agent_fw only), one agent per process
    # unless it runs groups (GROUPED_PROGRAMS).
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
        if k > 1 and self.agent_program not in GROUPED_PROGRAMS:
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
        """Faults and joins inside [0, duration], on agents the run has, that its clock and
        its actuators can hold."""
        ids = [a.agent_id for a in self.agents] + [j.agent.agent_id for j in self.joins]
        if len(set(ids)) != len(ids):
            raise RunSpecError(f"agent ids must differ, got {ids}")
        joins_at = {j.agent.agent_id: j.t for j in self.joins}
        for j in self.joins:
            self._check_time("--join", j.agent.agent_id, j.t)
        for f in self.faults:
            if not isinstance(f, FaultWindow):
                raise RunSpecError(f"faults hold FaultWindows, got {f!r}")
            who = "+".join(f.agents) or "-"
            self._check_time(f"fault {f.kind}", who, f.t)
            for agent_id in f.agents:
                if agent_id not in ids:
                    raise RunSpecError(
                        f"fault {f.kind} {agent_id}@{f.t:g}: the run has no agent {agent_id!r} "
                        f"(its agents: {', '.join(ids)})"
                    )
                starts = joins_at.get(agent_id, 0.0)
                if f.kind == "calibration_bias" and f.t != starts:
                    raise RunSpecError(
                        f"fault calibration_bias {agent_id}@{f.t:g}: a calibration happens at "
                        f"boot; give t = {starts:g} s, when {agent_id} starts"
                    )
                if f.t < starts:
                    raise RunSpecError(
                        f"fault {f.kind} {agent_id}@{f.t:g}: {agent_id} joins only at "
                        f"t = {starts:g} s"
                    )
            if f.kind in REALTIME_ONLY and self.clock == "lockstep":
                raise RunSpecError(
                    f"fault {f.kind}: needs --clock realtime (in lockstep every agent waits for "
                    "every message, so a lost or late one only holds the barrier for its "
                    "timeout)"
                )
            if f.kind == "motor_weak" and self.f_max is None:
                raise RunSpecError(
                    "fault motor_weak: the rating falls to a share of f_max, and this run has "
                    "none; give --fmax"
                )

    def _check_time(self, what: str, who: str, t: float) -> None:
        t = _finite(f"{what} {who}: its time", t)
        if not 0.0 <= t <= self.duration:
            raise RunSpecError(
                f"{what} {who}@{t:g}: the time must be within 0-{self.duration:g} s "
                f"(--duration {self.duration:g}), or it never fires"
            )

    def agent(self, agent_id: str) -> AgentSpec:
        """The starting or joining agent ``agent_id`` (KeyError if the run has none)."""
        for a in (*self.agents, *(j.agent for j in self.joins)):
            if a.agent_id == agent_id:
                return a
        raise KeyError(agent_id)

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
        """What the plant records of this run: ``to_dict()``."""
        return self.to_dict()

    def to_dict(self) -> dict[str, Any]:
        """Every field as plain JSON values; ``from_dict`` reads it back to an equal RunSpec."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "agents":
                value = [_agent_dict(a) for a in value]
            elif f.name == "faults":
                value = [w.to_dict() for w in value]
            elif f.name == "joins":
                value = [{"t": j.t, **_agent_dict(j.agent)} for j in value]
            elif isinstance(value, Path):
                value = str(value)
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        out["gains"] = {"K_p": self.kp, "K_d": self.kd}  # the paper's names, for readers
        out["object"] = {"m": self.mass, "I": self.inertia, "R": self.radius}
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], **overrides: Any) -> RunSpec:
        """The RunSpec of ``to_dict()`` output (``overrides`` replace fields); RunSpecError
        naming the field for anything else."""
        names = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k not in ("gains", "object")} | overrides
        unknown = sorted(set(d) - names)
        if unknown:
            raise RunSpecError(
                f"{unknown[0]}: not a field of a run; valid fields: {', '.join(sorted(names))}"
            )
        kw = dict(d)
        try:
            kw["agents"] = tuple(_agent_from(a, f"agents[{i}]") for i, a in enumerate(d["agents"]))
            kw["faults"] = tuple(
                _fault_from(w, f"faults[{i}]") for i, w in enumerate(d.get("faults", ()))
            )
            kw["joins"] = tuple(
                Join(float(j["t"]), _agent_from(j, f"joins[{i}]"))
                for i, j in enumerate(d.get("joins", ()))
            )
        except (KeyError, TypeError) as exc:
            raise RunSpecError(f"agents, faults or joins malformed: {exc!r}") from None
        kw["out_dir"] = Path(d["out_dir"])
        for name in ("target", "listen", "extra_plant_args"):
            if name in kw:
                kw[name] = tuple(kw[name])
        return cls(**kw)


def _agent_dict(a: AgentSpec) -> dict[str, Any]:
    return {"agent_id": a.agent_id, "r": list(a.r_i), "index": a.index}


def _agent_from(d: Mapping[str, Any], where: str) -> AgentSpec:
    if not isinstance(d, Mapping) or "agent_id" not in d or "r" not in d:
        raise RunSpecError(f"{where}: expected {{agent_id, r, index}}, got {d!r}")
    return AgentSpec(str(d["agent_id"]), tuple(d["r"]), int(d.get("index", 0)))


def _fault_from(d: Any, where: str) -> FaultWindow:
    if isinstance(d, FaultWindow):
        return d
    if not isinstance(d, Mapping):
        raise RunSpecError(f"{where}: expected a table of fault fields, got {d!r}")
    try:
        return FaultWindow.from_dict(d)
    except FaultSpecError as exc:
        raise RunSpecError(f"{where}.{exc}") from None


def rim_agents(angles_deg: list[float], radius: float) -> tuple[AgentSpec, ...]:
    out = []
    for i, a in enumerate(angles_deg):
        rad = np.deg2rad(a)
        out.append(
            AgentSpec(f"a{i}", (radius * float(np.cos(rad)), radius * float(np.sin(rad))), i)
        )
    return tuple(out)
