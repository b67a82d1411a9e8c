"""Scenario files: a run written down in TOML (`eciton run SCENARIO.toml`), read into the
fields of one RunSpec (deploy/run_spec.py).

A file is a few lines; every key is a RunSpec field (the same names as `eciton run`'s flags,
with ``_`` for ``-``), plus the formation and the schedule::

    # Fig. 3's formation loses a1's motor at 1 s; the rest still converge.
    angles = [0, 90, 100, 220]    # or agents = 8 (evenly spaced), random = 8, points = [[x, y]]
    clock = "lockstep"
    f_max = 3.0
    [[faults]]
    kind = "motor_dead"           # agent_fw/faults.py lists every kind and its parameters
    t = 1.0
    agents = ["a1"]               # or fraction = 0.25: that share of the agents, by the seed
    [[joins]]
    t = 2.0
    angle = 45                    # or point = [x, y]

Anything else is refused before a process starts, naming the file, the line (for TOML syntax)
or the field, what was expected and, for an unknown key or fault kind, the valid ones.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from agent_fw.faults import FIELDS as FAULT_FIELDS
from agent_fw.faults import FaultSpecError, FaultWindow
from deploy.run_spec import AgentSpec, Join, RunSpec, RunSpecError, rim_agents

FORMATION_KEYS = ("agents", "angles", "random", "points")
# Fields a file may set, by the type they take (RunSpec's own defaults apply to the rest).
FLOATS = (
    "rate", "f_max", "rate_limit", "noise", "kp", "kd", "mass", "inertia", "radius", "duration",
    "settle_hold", "stale_timeout", "barrier_timeout", "watchdog", "physics_dt",
)  # fmt: skip
INTS = ("seed", "agents_per_process", "rt_priority", "join_slots")
BOOLS = ("end_on_settle", "secure")
CHOICES = {
    "clock": ("realtime", "lockstep"),
    "controller": ("decentralized", "centralized", "adaptive"),
}
KEYS = (
    "description", *FORMATION_KEYS, *FLOATS, *INTS, *BOOLS, *CHOICES, "target", "faults", "joins",
)  # fmt: skip


class ScenarioFileError(ValueError):
    """A scenario file that cannot be run; the message starts with the file's path."""


def _default(name: str) -> Any:
    return next(f.default for f in dataclasses.fields(RunSpec) if f.name == name)


def load(path: str | Path) -> dict[str, Any]:
    """The RunSpec fields a scenario file sets (``agents`` as AgentSpecs, ``faults`` as
    FaultWindows, ``joins`` as Joins); ScenarioFileError naming the file and the field."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioFileError(f"{path}: cannot read the scenario: {exc.strerror}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioFileError(f"{path}: not valid TOML: {exc}") from None
    if "campaign" in doc:
        raise ScenarioFileError(
            f"{path}: a campaign file (it has a [campaign] table); run it with "
            f"`eciton faults {path}`"
        )
    try:
        return fields_from_doc(doc)
    except (RunSpecError, FaultSpecError) as exc:
        raise ScenarioFileError(f"{path}: {exc}") from None


def fields_from_doc(doc: dict[str, Any]) -> dict[str, Any]:
    """RunSpec fields from a parsed scenario document (see the module docstring)."""
    unknown = sorted(set(doc) - set(KEYS))
    if unknown:
        raise RunSpecError(f"{unknown[0]}: not a scenario key; valid keys: {', '.join(KEYS)}")
    out: dict[str, Any] = {}
    for name in FLOATS:
        if name in doc:
            out[name] = _float(name, doc[name])
    for name in INTS:
        if name in doc:
            v = doc[name]
            if isinstance(v, bool) or not isinstance(v, int):
                raise RunSpecError(f"{name}: expected an integer, got {v!r}")
            out[name] = v
    for name in BOOLS:
        if name in doc:
            if not isinstance(doc[name], bool):
                raise RunSpecError(f"{name}: expected true or false, got {doc[name]!r}")
            out[name] = doc[name]
    for name, valid in CHOICES.items():
        if name in doc:
            if doc[name] not in valid:
                raise RunSpecError(f"{name}: expected one of {', '.join(valid)}, got {doc[name]!r}")
            out[name] = doc[name]
    if "target" in doc:
        t = doc["target"]
        if not isinstance(t, list) or len(t) != 3:
            raise RunSpecError(f"target: expected [x, y, theta], got {t!r}")
        out["target"] = tuple(_float("target", v) for v in t)
    radius = out.get("radius", _default("radius"))
    seed = out.get("seed", _default("seed"))
    agents = formation(doc, radius, seed)
    if agents is not None:
        out["agents"] = agents
    starting = agents if agents is not None else ()
    joins = doc.get("joins", [])
    if not isinstance(joins, list):
        raise RunSpecError("joins: expected [[joins]] tables of t and angle or point")
    out["joins"] = tuple(
        _join(j, i, radius, len(starting) + i) for i, j in enumerate(joins)
    )  # joined agents are j0, j1, ... as with --join
    faults = doc.get("faults", [])
    if not isinstance(faults, list):
        raise RunSpecError("faults: expected [[faults]] tables")
    ids = [a.agent_id for a in starting]
    out["faults"] = tuple(_fault(f, i, ids, seed) for i, f in enumerate(faults))
    return out


def formation(doc: dict[str, Any], radius: float, seed: int) -> tuple[AgentSpec, ...] | None:
    """The starting agents of one formation key (None: the file names none)."""
    given = [k for k in FORMATION_KEYS if k in doc]
    if len(given) > 1:
        raise RunSpecError(f"{given[0]}, {given[1]}: give one formation key, not several")
    if not given:
        return None
    key, value = given[0], doc[given[0]]
    if key in ("agents", "random"):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise RunSpecError(f"{key}: expected a number of agents >= 1, got {value!r}")
        if key == "agents":
            return rim_agents(list(np.arange(value) * 360.0 / value), radius)
        return rim_agents(list(np.random.default_rng(seed).uniform(0.0, 360.0, value)), radius)
    if not isinstance(value, list) or not value:
        raise RunSpecError(f"{key}: expected a non-empty list, got {value!r}")
    if key == "angles":
        return rim_agents([_angle("angles", a) for a in value], radius)
    points = []
    for i, p in enumerate(value):
        if not isinstance(p, list) or len(p) != 2:
            raise RunSpecError(f"points[{i}]: expected [x, y] in m, got {p!r}")
        points.append(AgentSpec(f"a{i}", (_float("points", p[0]), _float("points", p[1])), i))
    return tuple(points)


def _float(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise RunSpecError(f"{name}: expected a finite number, got {v!r}")
    return float(v)


def _angle(name: str, v: Any) -> float:
    a = _float(name, v)
    if not 0.0 <= a < 360.0:
        raise RunSpecError(f"{name}: the angle {a:g} deg is outside [0, 360) deg")
    return a


def _join(d: Any, i: int, radius: float, index: int) -> Join:
    where = f"joins[{i}]"
    if not isinstance(d, dict):
        raise RunSpecError(f"{where}: expected a table of t and angle or point, got {d!r}")
    unknown = sorted(set(d) - {"t", "angle", "point"})
    if unknown:
        raise RunSpecError(f"{where}.{unknown[0]}: not a join field; valid fields: t, angle, point")
    if "t" not in d:
        raise RunSpecError(f"{where}.t: a join needs its sim time t [s]")
    if ("angle" in d) == ("point" in d):
        raise RunSpecError(f"{where}: give the joining agent's angle [deg] or its point [x, y]")
    if "angle" in d:
        a = np.deg2rad(_angle(f"{where}.angle", d["angle"]))
        r = (radius * float(np.cos(a)), radius * float(np.sin(a)))
    else:
        p = d["point"]
        if not isinstance(p, list) or len(p) != 2:
            raise RunSpecError(f"{where}.point: expected [x, y] in m, got {p!r}")
        r = (_float(f"{where}.point", p[0]), _float(f"{where}.point", p[1]))
    return Join(_float(f"{where}.t", d["t"]), AgentSpec(f"j{i}", r, index))


def _fault(d: Any, i: int, ids: list[str], seed: int) -> FaultWindow:
    where = f"faults[{i}]"
    if not isinstance(d, dict):
        raise RunSpecError(f"{where}: expected a table of fault fields, got {d!r}")
    d = dict(d)
    if "fraction" in d:
        share = d.pop("fraction")
        if "agents" in d:
            raise RunSpecError(f"{where}: give agents or fraction, not both")
        if isinstance(share, bool) or not isinstance(share, int | float) or not 0 < share <= 1:
            raise RunSpecError(f"{where}.fraction: expected a share in (0, 1], got {share!r}")
        d["agents"] = pick_share(ids, share, seed, i)
    unknown = sorted(set(d) - set(FAULT_FIELDS))
    if unknown:
        raise RunSpecError(
            f"{where}.{unknown[0]}: not a fault field; valid fields: "
            f"{', '.join((*FAULT_FIELDS, 'fraction'))}"
        )
    try:
        return FaultWindow.from_dict(d)
    except FaultSpecError as exc:
        raise RunSpecError(f"{where}.{exc}") from None


def pick_share(ids: list[str], share: float, seed: int, salt: int) -> list[str]:
    """round(share * N) of the agents ``ids`` (at least one), drawn with the run's seed."""
    if not ids:
        raise RunSpecError("fraction: the scenario names no starting agents to draw from")
    k = max(1, round(share * len(ids)))
    rng = np.random.default_rng([seed, 0xFA17, salt])
    return sorted(rng.choice(ids, size=k, replace=False).tolist(), key=ids.index)
