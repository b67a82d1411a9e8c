"""The record's drawing channels: Foxglove's well-known messages, built from the recorded data.

A run record (plant/record.py) keeps its own channels (/state, /forces, /events, ...) and, beside
them, three channels that Foxglove draws as they are:

- ``/tf``    foxglove.FrameTransform, one per /state: the object's pose, frame ``world`` ->
  ``object`` (x, y, and theta as a rotation about z).
- ``/scene`` foxglove.SceneUpdate: the object's outline (a disc of radius R with a heading
  line), the target pose (an outline in ``world``), and per agent a sphere at its mounting
  point r_i and its applied force f_i as an arrow from r_i, both in the ``object`` frame
  (``frame_locked``, so they ride on /tf between updates), coloured by the agent's state. One
  update per SCENE_PERIOD of sim time at most, and one at every change of an agent's state,
  but never more entities than SCENE_ENTITY_RATE per sim second: a swarm of hundreds is drawn
  less often (512 agents: 10 times a sim second, a change at most 0.1 s late), so drawing it
  never costs more than a small swarm's, also while hundreds of agents go stale and recover.
- ``/log``   foxglove.Log, one per /events message, and one per fault of the scenario's
  schedule when the run reaches its time.

An agent's state on a tick, from the record alone: ``running`` (its force acted, computed from a
plant state), ``failsafe`` (its force acted, computed from no state: state_seq -1), ``stale``
(joined, not left, but no force acted), ``dead`` (it left after the scenario killed it),
``left`` (it left otherwise). An arrow's total length (shaft plus head) is FORCE_SCALE times
|f_i|; each agent entity's metadata carries its state, f_i and FORCE_SCALE as text.

SceneBuilder is fed the record's own messages as encoded (``feed``), so it runs wherever the
MCAP file is written: in the record writer process beside the plant, off the plant's tick
(plant/record_writer.py), or in-process with plant.record.McapFile. The JSON schemas come from
plant/foxglove_schemas.json, generated from Foxglove's SDK by plant/foxglove_gen.py.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any

import msgspec

TOPIC_TF = "/tf"
TOPIC_SCENE = "/scene"
TOPIC_LOG = "/log"
SCENE_TOPICS = (TOPIC_TF, TOPIC_SCENE, TOPIC_LOG)
SCHEMA_NAMES = {
    TOPIC_TF: "foxglove.FrameTransform",
    TOPIC_SCENE: "foxglove.SceneUpdate",
    TOPIC_LOG: "foxglove.Log",
}
SCHEMAS_PATH = Path(__file__).with_name("foxglove_schemas.json")

WORLD_FRAME = "world"
OBJECT_FRAME = "object"
SCENE_PERIOD = 0.04  # [s] sim: at most one /scene per this much sim time (25 Hz), bar changes
SCENE_ENTITY_RATE = 5000.0  # [1/s] sim: at most this many entities drawn per sim second
FORCE_SCALE = 0.01  # [m/N] arrow length per newton
AGENT_DIAMETER = 0.03  # [m]
DISC_HEIGHT = 0.002  # [m]
CIRCLE_POINTS = 32

STATES = ("running", "failsafe", "stale", "dead", "left")
STATE_COLOURS: dict[str, tuple[float, float, float, float]] = {
    "running": (0.17, 0.63, 0.17, 1.0),
    "failsafe": (1.0, 0.5, 0.05, 1.0),
    "stale": (0.84, 0.15, 0.16, 1.0),
    "dead": (0.1, 0.1, 0.1, 1.0),
    "left": (0.55, 0.55, 0.55, 1.0),
}
OBJECT_COLOUR = (0.12, 0.47, 0.71, 0.35)
OUTLINE_COLOUR = (0.12, 0.47, 0.71, 1.0)
TARGET_COLOUR = (0.0, 0.0, 0.0, 0.6)

# foxglove.Log.Level values (the SDK's enum, as in foxglove_schemas.json)
LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4
WARNING_KINDS = frozenset(
    {"leave", "stale", "barrier_timeout", "late_answer", "stall", "start_timeout"}
)

_ENCODER = msgspec.json.Encoder()
_DECODER = msgspec.json.Decoder()
_FORCE_SCALE_ENTRY = {"key": "force_scale", "value": repr(FORCE_SCALE)}


@cache
def scene_schemas() -> dict[str, dict[str, Any]]:
    """Schema name -> JSON schema, as shipped in plant/foxglove_schemas.json."""
    return json.loads(SCHEMAS_PATH.read_text())


def _decode(data: bytes) -> Any:
    """A record message: by msgspec, or by json where the recorder wrote NaN or Infinity
    (json's spelling of a non-finite float, which msgspec does not read)."""
    try:
        return _DECODER.decode(data)
    except msgspec.DecodeError:
        return json.loads(data)


def _pair_text(f: tuple[float, float]) -> str:
    """json.dumps(list(f)), without json's encoder for the common case of two finite floats."""
    if math.isfinite(f[0]) and math.isfinite(f[1]):
        return f"[{f[0]!r}, {f[1]!r}]"
    return json.dumps(list(f))


class _TickSeq(msgspec.Struct):
    seq: int


_SEQ_DECODER = msgspec.json.Decoder(_TickSeq)


def _tick_seq(data: bytes) -> int:
    """The seq of a recorded /forces message, read without decoding its forces."""
    try:
        return _SEQ_DECODER.decode(data).seq
    except (msgspec.DecodeError, msgspec.ValidationError):
        return int(json.loads(data)["seq"])


def _encode(msg: dict) -> bytes:
    data = _ENCODER.encode(msg)
    if b"null" in data:  # msgspec writes a non-finite float as null; json keeps NaN
        data = json.dumps(msg, separators=(",", ":"), default=_raw_value).encode()
    return data


def _encoded(value: Any) -> Any:
    """``value`` encoded once, to be written as it is into every message that holds it
    (msgspec.Raw); ``value`` itself where its JSON needs json's spelling (NaN, Infinity)."""
    data = _ENCODER.encode(value)
    return value if b"null" in data else msgspec.Raw(data)


def _raw_value(obj: Any) -> Any:
    """json.dumps fallback: an _encoded part, as the value it encodes."""
    if isinstance(obj, msgspec.Raw):
        return json.loads(bytes(obj))
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _time(ns: int) -> dict[str, int]:
    sec, nsec = divmod(max(0, ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _quat_z(angle: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(angle / 2), "w": math.cos(angle / 2)}


def _colour(rgba: tuple[float, float, float, float]) -> dict[str, float]:
    return {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]}


def _pose(x: float, y: float, angle: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": _quat_z(angle)}


def _circle(radius: float) -> list[dict[str, float]]:
    return [
        {
            "x": round(radius * math.cos(2 * math.pi * k / CIRCLE_POINTS), 6),
            "y": round(radius * math.sin(2 * math.pi * k / CIRCLE_POINTS), 6),
            "z": 0.0,
        }
        for k in range(CIRCLE_POINTS)
    ]


class SceneBuilder:
    """Turns a record's own messages into /tf, /scene and /log messages (see the module doc).

    ``feed(topic, log_ns, data)`` takes each message as the recorder encoded it and yields the
    drawing messages due, as (topic, log_ns, data); ``finish()`` yields the last scene.
    """

    def __init__(
        self, scene_period: float = SCENE_PERIOD, entity_rate: float = SCENE_ENTITY_RATE
    ) -> None:
        self.scene_period = scene_period
        self.entity_rate = entity_rate
        self.radius: float | None = None
        self.target: list[float] | None = None
        self.mounts: dict[str, tuple[float, float]] = {}  # agent_id -> r_i (object frame)
        self.faults: list[tuple[float, str, list[str], str]] = []  # (t, kind, agents, what)
        self.killed: set[str] = set()
        self.presence: dict[str, str] = {}  # agent_id -> last presence event kind
        self.presence_due: list[tuple[int, str, str]] = []  # (log_ns, agent_id, kind)
        self.states: dict[str, str] = {}  # agent_id -> state in the last scene
        self._parts: dict[tuple[str, str], tuple[list, dict, Any, Any]] = {}
        # (seq, log_ns, its /forces messages as recorded): decoded only if it is drawn
        self.tick: tuple[int, int, list[bytes]] | None = None
        self.last_scene_ns: int | None = None
        self.last_log_ns = 0

    # -- input ----------------------------------------------------------------------------------

    def feed(self, topic: str, log_ns: int, data: bytes) -> Iterator[tuple[str, int, bytes]]:
        if topic == "/state":
            msg = _decode(data)
            yield from self._close_tick()
            yield from self._faults_due(log_ns)
            x, y, theta = msg["pose"]
            yield TOPIC_TF, log_ns, self._transform(log_ns, x, y, theta)
            self.tick = (int(msg["seq"]), log_ns, [])
        elif topic == "/forces":
            if self.tick is not None and _tick_seq(data) == self.tick[0]:
                self.tick[2].append(data)
            else:  # forces of a tick whose state came before the recorder saw it: scene now
                yield from self._scene(log_ns, [data])
        elif topic == "/events":
            yield from self._event(log_ns, _decode(data))
        elif topic == "/scenario":
            self._scenario(_decode(data))

    def finish(self) -> Iterator[tuple[str, int, bytes]]:
        """The scene of the last tick, forced out."""
        if self.tick is not None:
            seq, log_ns, forces = self.tick
            self.tick = None
            yield from self._scene(log_ns, forces, force=True)

    def _scenario(self, scenario: dict) -> None:
        obj = scenario.get("object")
        if isinstance(obj, dict) and isinstance(obj.get("R"), int | float):
            self.radius = float(obj["R"])
        target = scenario.get("target")
        if isinstance(target, list) and len(target) == 3:
            self.target = [float(v) for v in target]
        specs = [
            spec
            for key in ("agents", "joins")
            if isinstance(scenario.get(key), list)
            for spec in scenario[key]
        ]
        for spec in specs:
            if isinstance(spec, dict) and "agent_id" in spec and "r" in spec:
                self.mounts[str(spec["agent_id"])] = (float(spec["r"][0]), float(spec["r"][1]))
        faults = scenario.get("faults")
        for fault in faults if isinstance(faults, list) else []:
            if isinstance(fault, dict) and "t" in fault:
                if "signal" in fault:  # a record of one signal to one agent: 9 was a kill
                    kind = "kill" if fault["signal"] in (9, "SIGKILL") else str(fault["signal"])
                    agents = [str(fault.get("agent_id", ""))]
                else:
                    kind, agents = str(fault.get("kind", "?")), list(fault.get("agents") or [])
                what = f"fault: {kind} {'+'.join(agents)}".rstrip()
                self.faults.append((float(fault["t"]), kind, agents, what))
        self.faults.sort()

    def _event(self, log_ns: int, ev: dict) -> Iterator[tuple[str, int, bytes]]:
        kind, agent_id = str(ev.get("kind", "")), str(ev.get("agent_id") or "")
        if agent_id and kind in ("join", "leave", "stale", "recovered"):
            # applied on the first tick at or after the event's time: in lockstep the plant
            # writes its events at once but its ticks in batches, so an event can come first
            self.presence_due.append((log_ns, agent_id, kind))
        level = LOG_WARNING if kind in WARNING_KINDS else LOG_INFO
        text = f"{kind} {agent_id}".strip() + (f": {ev['detail']}" if ev.get("detail") else "")
        yield self._log(log_ns, level, text)

    def _faults_due(self, log_ns: int) -> Iterator[tuple[str, int, bytes]]:
        while self.faults and round(self.faults[0][0] * 1e9) <= log_ns:
            t, kind, agents, what = self.faults.pop(0)
            if kind == "kill":
                self.killed.update(agents)
            yield self._log(round(t * 1e9), LOG_ERROR, what)

    def _close_tick(self) -> Iterator[tuple[str, int, bytes]]:
        if self.tick is not None:
            seq, log_ns, forces = self.tick
            self.tick = None
            yield from self._scene(log_ns, forces)

    # -- output ---------------------------------------------------------------------------------

    def _log(self, log_ns: int, level: int, text: str) -> tuple[str, int, bytes]:
        log_ns = max(log_ns, self.last_log_ns)
        self.last_log_ns = log_ns
        msg = {"timestamp": _time(log_ns), "level": level, "message": text, "name": "plant"}
        return TOPIC_LOG, log_ns, _encode(msg)

    def _transform(self, log_ns: int, x: float, y: float, theta: float) -> bytes:
        return _encode(
            {
                "timestamp": _time(log_ns),
                "parent_frame_id": WORLD_FRAME,
                "child_frame_id": OBJECT_FRAME,
                "translation": {"x": x, "y": y, "z": 0.0},
                "rotation": _quat_z(theta),
            }
        )

    def agent_state(self, agent_id: str, force: dict | None) -> str | None:
        """The agent's state on a tick with this force entry (None: not joined yet)."""
        if force is not None:
            return "failsafe" if int(force.get("state_seq", 0)) < 0 else "running"
        presence = self.presence.get(agent_id)
        if presence == "leave":
            return "dead" if agent_id in self.killed else "left"
        if presence is None:
            return None
        return "stale"

    def _scene(
        self, log_ns: int, recorded: list[bytes], force: bool = False
    ) -> Iterator[tuple[str, int, bytes]]:
        """The scene of a tick from its /forces messages, if one is due."""
        while self.presence_due and self.presence_due[0][0] <= log_ns:
            _, agent_id, kind = self.presence_due.pop(0)
            self.presence[agent_id] = kind
        last = self.last_scene_ns
        if not force and last is not None:
            entities = len(self.mounts) + 2  # at most: the agents, the object and the target
            if log_ns - last < round(entities / self.entity_rate * 1e9):
                return  # over the drawing budget: a change waits for the next scene
        forces: dict[str, dict] = {}
        for data in recorded:
            forces.update(_decode(data)["forces"])
        for agent_id, entry in forces.items():
            if agent_id not in self.mounts and "r" in entry:
                self.mounts[agent_id] = (float(entry["r"][0]), float(entry["r"][1]))
        states = {}
        for agent_id in sorted(self.mounts):
            state = self.agent_state(agent_id, forces.get(agent_id))
            if state is not None:
                states[agent_id] = state
        recent = last is not None and log_ns - last < round(self.scene_period * 1e9)
        if not force and recent and states == self.states:
            return
        self.states = states
        self.last_scene_ns = log_ns
        stamp = _time(log_ns)
        entities = [self._object_entity(stamp)]
        if self.target is not None:
            entities.append(self._target_entity(stamp))
        for agent_id, state in states.items():
            entities.append(self._agent_entity(stamp, agent_id, state, forces.get(agent_id)))
        yield TOPIC_SCENE, log_ns, _encode({"deletions": [], "entities": entities})

    def _disc_radius(self) -> float:
        if self.radius is not None:
            return self.radius
        return max((math.hypot(*r) for r in self.mounts.values()), default=0.2)

    def _object_entity(self, stamp: dict) -> dict:
        R = self._disc_radius()
        return {
            "timestamp": stamp,
            "frame_id": OBJECT_FRAME,
            "id": "object",
            "frame_locked": True,
            "metadata": [{"key": "R", "value": repr(R)}],
            "cylinders": [
                {
                    "pose": _pose(0.0, 0.0),
                    "size": {"x": 2 * R, "y": 2 * R, "z": DISC_HEIGHT},
                    "bottom_scale": 1.0,
                    "top_scale": 1.0,
                    "color": _colour(OBJECT_COLOUR),
                }
            ],
            "lines": [
                {
                    "type": 1,  # LINE_LOOP
                    "pose": _pose(0.0, 0.0),
                    "thickness": 0.005,
                    "points": _circle(R),
                    "color": _colour(OUTLINE_COLOUR),
                },
                {
                    "type": 0,  # LINE_STRIP: the heading, centre to rim along the body x axis
                    "pose": _pose(0.0, 0.0),
                    "thickness": 0.005,
                    "points": [{"x": 0.0, "y": 0.0, "z": 0.0}, {"x": R, "y": 0.0, "z": 0.0}],
                    "color": _colour(OUTLINE_COLOUR),
                },
            ],
        }

    def _target_entity(self, stamp: dict) -> dict:
        assert self.target is not None
        x, y, theta = self.target
        R = self._disc_radius()
        return {
            "timestamp": stamp,
            "frame_id": WORLD_FRAME,
            "id": "target",
            "frame_locked": False,
            "metadata": [{"key": "target", "value": json.dumps(self.target)}],
            "lines": [
                {
                    "type": 1,
                    "pose": _pose(x, y, theta),
                    "thickness": 0.003,
                    "points": _circle(R),
                    "color": _colour(TARGET_COLOUR),
                },
                {
                    "type": 0,
                    "pose": _pose(x, y, theta),
                    "thickness": 0.003,
                    "points": [{"x": 0.0, "y": 0.0, "z": 0.0}, {"x": R, "y": 0.0, "z": 0.0}],
                    "color": _colour(TARGET_COLOUR),
                },
            ],
        }

    def _agent_parts(self, agent_id: str, state: str) -> tuple[list, dict, Any, Any]:
        """The parts of an agent's entity that only its mounting point and state decide: its
        colour, metadata (all but f), sphere and label, built once per agent and state (the
        sphere and label encoded once, _encoded: every scene writes the same bytes)."""
        parts = self._parts.get((agent_id, state))
        if parts is None:
            rx, ry = self.mounts[agent_id]
            colour = _colour(STATE_COLOURS[state])
            metadata = [
                {"key": "agent_id", "value": agent_id},
                {"key": "state", "value": state},
            ]
            spheres = [
                {
                    "pose": _pose(rx, ry),
                    "size": {"x": AGENT_DIAMETER, "y": AGENT_DIAMETER, "z": AGENT_DIAMETER},
                    "color": colour,
                }
            ]
            texts = [
                {
                    "pose": _pose(rx * 1.25, ry * 1.25),
                    "billboard": True,
                    "font_size": 12.0,
                    "scale_invariant": True,
                    "color": colour,
                    "text": f"{agent_id} {state}",
                }
            ]
            parts = (metadata, colour, _encoded(spheres), _encoded(texts))
            self._parts[(agent_id, state)] = parts
        return parts

    def _agent_entity(self, stamp: dict, agent_id: str, state: str, force: dict | None) -> dict:
        metadata, colour, spheres, texts = self._agent_parts(agent_id, state)
        f = (0.0, 0.0) if force is None else (float(force["f"][0]), float(force["f"][1]))
        arrows: list[dict[str, Any]] = []
        length = FORCE_SCALE * math.hypot(*f)
        if force is not None and length > 0:
            rx, ry = self.mounts[agent_id]
            head = min(0.03, 0.3 * length)
            arrows.append(
                {
                    "pose": _pose(rx, ry, math.atan2(f[1], f[0])),
                    "shaft_length": length - head,
                    "shaft_diameter": 0.008,
                    "head_length": head,
                    "head_diameter": 0.02,
                    "color": colour,
                }
            )
        return {
            "timestamp": stamp,
            "frame_id": OBJECT_FRAME,
            "id": f"agent/{agent_id}",
            "frame_locked": True,
            "metadata": [
                *metadata,
                {"key": "f", "value": _pair_text(f)},
                _FORCE_SCALE_ENTRY,
            ],
            "spheres": spheres,
            "texts": texts,
            "arrows": arrows,
        }


def page_frame(transform: dict, scene: dict) -> dict[str, Any]:
    """One frame of the browser view (deploy/live_view.py) from a /tf and a /scene message.

    The page draws what Foxglove draws, read back from the same messages: ``pose`` (x, y,
    theta of the object in the world), ``R``, ``target`` (x, y, theta, or None) and per agent
    its ``id``, mounting point ``r`` (object frame), force ``f`` (object frame, N) and
    ``state``; ``force_scale`` is the arrow length per newton.
    """
    q = transform["rotation"]
    pose = [
        float(transform["translation"]["x"]),
        float(transform["translation"]["y"]),
        2.0 * math.atan2(float(q["z"]), float(q["w"])),
    ]
    frame: dict[str, Any] = {
        "pose": pose,
        "R": None,
        "target": None,
        "agents": [],
        "force_scale": FORCE_SCALE,
    }
    for entity in scene.get("entities", []):
        meta = {m["key"]: m["value"] for m in entity.get("metadata", [])}
        if entity["id"] == "object":
            frame["R"] = float(meta["R"])
        elif entity["id"] == "target":
            frame["target"] = json.loads(meta["target"])
        elif "agent_id" in meta:
            position = entity["spheres"][0]["pose"]["position"]
            frame["agents"].append(
                {
                    "id": meta["agent_id"],
                    "r": [float(position["x"]), float(position["y"])],
                    "f": json.loads(meta["f"]),
                    "state": meta["state"],
                }
            )
    return frame
