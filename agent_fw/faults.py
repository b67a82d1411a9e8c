"""The faults a robot of the swarm can suffer: one vocabulary for the scenario file, the
firmware, the plant's actuator model, the reference simulator and the launcher.

A ``FaultWindow`` is one fault: its kind, the sim time ``t`` it starts at, the agents it hits,
how long it lasts (``duration``; None: to the end of the run) and the parameters its kind takes.
Each kind is injected where the real fault lives (``KINDS[kind].where``):

- ``process``  kill (SIGKILL), leave (a clean SIGTERM shutdown), freeze (SIGSTOP for
  ``duration`` s, then SIGCONT): done to the agent's process, or to its node alone when it
  shares a process with other agents;
- ``actuator`` motor_dead (the firmware publishes its command, the motor applies nothing),
  motor_stuck (the applied force freezes at its value at t), motor_weak (the rating falls to
  ``share`` of f_max), motor_inverted (the motor pushes the other way): the plant's actuator
  model, which is where the agent's force meets the object;
- ``sensing``  calibration_bias (the boot-time measured mounting point off by ``offset``; at
  boot, so t is the agent's start), sensor_noise (Gaussian noise of std ``sigma`` on e and
  e_dot), sensor_delay (the firmware sees the state ``delay`` s late): the firmware's sensor;
- ``link``     link_loss (each message dropped with ``probability``), link_delay (each
  message held ``delay`` s plus up to ``jitter``), link_cut (nothing passes for ``duration``
  s): the agent's own bus layer, both directions;
- ``hostile``  babbler (a process sending malformed and out-of-range messages on the run's
  keys at ``rate`` per s), duplicate_id (a second process claiming a live agent's id);
- ``plant``    plant_freeze (the plant process stopped for ``duration`` s).

Random draws (noise, loss, jitter) come from one stream per (seed, agent index, kind), so a
faulted run repeats with its seed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


class FaultSpecError(ValueError):
    """A fault that cannot be run; the message names the field, the value and what is valid."""


@dataclass(frozen=True)
class KindSpec:
    where: str  # process, actuator, sensing, link, hostile, plant
    required: tuple[str, ...] = ()
    optional: tuple[str, ...] = ()
    targets: str = "agents"  # "agents": one or more agents; "one": exactly one; "none"
    doc: str = ""


KINDS: dict[str, KindSpec] = {
    "kill": KindSpec("process", doc="SIGKILL: the robot dies at once"),
    "leave": KindSpec("process", doc="SIGTERM: the robot shuts down cleanly"),
    "freeze": KindSpec("process", ("duration",), doc="SIGSTOP for duration s, then SIGCONT"),
    "motor_dead": KindSpec("actuator", optional=("duration",), doc="the motor applies nothing"),
    "motor_stuck": KindSpec(
        "actuator", optional=("duration",), doc="the applied force freezes at its value at t"
    ),
    "motor_weak": KindSpec(
        "actuator", ("share",), ("duration",), doc="the rating falls to share * f_max"
    ),
    "motor_inverted": KindSpec("actuator", optional=("duration",), doc="the motor's sign flips"),
    "calibration_bias": KindSpec(
        "sensing", ("offset",), doc="the measured mounting point is off by offset [m]"
    ),
    "sensor_noise": KindSpec(
        "sensing", ("sigma",), ("duration",), doc="noise of std sigma on e and e_dot"
    ),
    "sensor_delay": KindSpec(
        "sensing", ("delay",), ("duration",), doc="the firmware sees the state delay s late"
    ),
    "link_loss": KindSpec(
        "link", ("probability",), ("duration",), doc="each message lost with probability"
    ),
    "link_delay": KindSpec(
        "link", ("delay",), ("jitter", "duration"), doc="each message held delay + U(0, jitter) s"
    ),
    "link_cut": KindSpec("link", ("duration",), doc="nothing passes for duration s"),
    "babbler": KindSpec(
        "hostile",
        optional=("rate", "duration"),
        targets="none",
        doc="a process sending malformed and out-of-range messages on the run's keys",
    ),  # fmt: skip
    "duplicate_id": KindSpec(
        "hostile",
        optional=("duration",),
        targets="one",
        doc="a second process claiming a live agent's id",
    ),  # fmt: skip
    "plant_freeze": KindSpec(
        "plant", ("duration",), targets="none", doc="the plant process stopped for duration s"
    ),
}
PARAMS = ("duration", "share", "offset", "sigma", "delay", "jitter", "probability", "rate")
FIELDS = ("kind", "t", "agents", *PARAMS)
BABBLE_RATE = 1000.0  # [messages/s] a babbler's default


def _number(field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise FaultSpecError(f"{field}: expected a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class FaultWindow:
    """One fault (see the module docstring); ``check`` refuses anything its kind cannot run."""

    kind: str
    t: float
    agents: tuple[str, ...] = ()
    duration: float | None = None
    share: float | None = None
    offset: tuple[float, float] | None = None
    sigma: float | None = None
    delay: float | None = None
    jitter: float | None = None
    probability: float | None = None
    rate: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "agents", tuple(self.agents))
        object.__setattr__(self, "t", _number("t", self.t))
        if self.offset is not None:
            object.__setattr__(self, "offset", tuple(self.offset))
        self.check()

    @property
    def spec(self) -> KindSpec:
        return KINDS[self.kind]

    @property
    def where(self) -> str:
        return KINDS[self.kind].where

    @property
    def end(self) -> float:
        """Sim time the fault ends at (inf: never)."""
        return math.inf if self.duration is None else self.t + self.duration

    def active(self, t: float) -> bool:
        """Whether the fault acts at sim time t."""
        return self.t <= t < self.end

    def hits(self, agent_id: str) -> bool:
        return agent_id in self.agents

    def check(self) -> None:
        if self.kind not in KINDS:
            raise FaultSpecError(
                f"kind: unknown fault kind {self.kind!r}; valid kinds: {', '.join(KINDS)}"
            )
        spec = KINDS[self.kind]
        _number("t", self.t)  # its range is the run's (deploy.run_spec: 0 to the duration)
        allowed = set(spec.required) | set(spec.optional)
        for name in PARAMS:
            value = getattr(self, name)
            if value is None:
                if name in spec.required:
                    raise FaultSpecError(f"{name}: a {self.kind} fault needs {name}")
                continue
            if name not in allowed:
                valid = ", ".join(sorted(allowed)) or "none"
                raise FaultSpecError(
                    f"{name}: a {self.kind} fault takes no {name} (its parameters: {valid})"
                )
            if name == "offset":
                if len(value) != 2:
                    raise FaultSpecError(f"offset: expected [dx, dy] in m, got {list(value)!r}")
                for v in value:
                    _number("offset", v)
            elif _number(name, value) < 0 or (name in ("duration", "rate") and value == 0):
                raise FaultSpecError(f"{name}: must be > 0, got {value!r}")
        if self.share is not None and not 0.0 <= self.share <= 1.0:
            raise FaultSpecError(f"share: the rating's share must be in [0, 1], got {self.share}")
        if self.probability is not None and not 0.0 <= self.probability <= 1.0:
            raise FaultSpecError(f"probability: must be in [0, 1], got {self.probability}")
        if spec.targets == "none" and self.agents:
            raise FaultSpecError(f"agents: a {self.kind} fault hits no agent; leave agents out")
        if spec.targets == "one" and len(self.agents) != 1:
            raise FaultSpecError(f"agents: a {self.kind} fault names exactly one agent")
        if spec.targets == "agents" and not self.agents:
            raise FaultSpecError(f"agents: a {self.kind} fault names the agents it hits")
        for a in self.agents:
            if not isinstance(a, str) or not a:
                raise FaultSpecError(f"agents: expected agent ids, got {a!r}")

    def to_dict(self) -> dict[str, Any]:
        """Its fields that are set, as plain JSON/TOML values (``from_dict`` reads it back)."""
        out: dict[str, Any] = {"kind": self.kind, "t": self.t}
        if self.agents:
            out["agents"] = list(self.agents)
        for name in PARAMS:
            value = getattr(self, name)
            if value is not None:
                out[name] = list(value) if name == "offset" else value
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FaultWindow:
        """A window from a mapping of FIELDS (FaultSpecError names an unknown field)."""
        unknown = sorted(set(d) - set(FIELDS))
        if unknown:
            raise FaultSpecError(
                f"{unknown[0]}: not a field of a fault; valid fields: {', '.join(FIELDS)}"
            )
        if "kind" not in d:
            raise FaultSpecError(f"kind: a fault needs a kind; valid kinds: {', '.join(KINDS)}")
        if "t" not in d:
            raise FaultSpecError("t: a fault needs its sim time t [s]")
        agents = d.get("agents", ())
        if isinstance(agents, str):
            agents = (agents,)
        if not isinstance(agents, list | tuple):
            raise FaultSpecError(f"agents: expected a list of agent ids, got {agents!r}")
        kwargs = {name: d[name] for name in PARAMS if name in d}
        if "offset" in kwargs and not isinstance(kwargs["offset"], list | tuple):
            raise FaultSpecError(f"offset: expected [dx, dy] in m, got {kwargs['offset']!r}")
        return cls(kind=str(d["kind"]), t=d["t"], agents=tuple(agents), **kwargs)


def windows_for(
    faults: tuple[FaultWindow, ...] | list[FaultWindow], agent_id: str, *where: str
) -> tuple[FaultWindow, ...]:
    """The faults that hit ``agent_id`` and live in one of ``where`` (all places if none)."""
    return tuple(f for f in faults if f.hits(agent_id) and (not where or f.where in where))


def fault_stream_seed(seed: int, index: int, kind: str) -> list[int]:
    """The seed sequence of the random stream of one agent's fault of one kind."""
    return [seed, index, 1 + list(KINDS).index(kind)]
