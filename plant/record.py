"""The run recorder: one MCAP file per run, written by the plant, read back by the CLI and tests.

The writer and the reader share one module (over 400 lines) because they share the channels,
their schemas and the log-time rules below; apart, the two could drift.

MCAP is the robotics recording convention: Foxglove and PlotJuggler open the file as it is, and
the format survives a crash (a linear scan reads every finished chunk even with no footer). Every
channel uses JSON message encoding with a jsonschema, so those tools show named fields.

Channels (one schema each, see ``_channel_schemas``):

- ``/scenario``  one object at the start: the run's configuration.
- ``/state``     one per plant tick: seq, t, pose, velocity (body frame), e, e_dot, error_norm,
  agents_alive.
- ``/forces``    one per plant tick: t, seq (plant tick) and ``forces``, keyed by agent_id, for
  each agent whose force acted on that tick: f (object frame, N), r (true contact point, m),
  state_seq (the state it was computed from), age (s), held (s: since the force arrived, as the
  staleness timeout judges it; 0 in lockstep). One message per tick, not one per agent: the
  MCAP writer's work per message is pure Python, so 64 agents' forces cost several times less
  as one message than as 64. Foxglove and PlotJuggler
  show them as ``/forces`` ``forces.<id>.f[0]``.
- ``/events``    t, kind (join / leave / stale / end / ...), agent_id, detail, data.
- ``/telemetry`` agent_id plus an arbitrary flat dict of numbers and strings.
- ``/summary``   one object at the end (settling_time, converged, final_error, ...).

Beside them, three channels in Foxglove's well-known schemas, which Foxglove draws as they are
(``/tf`` foxglove.FrameTransform, ``/scene`` foxglove.SceneUpdate, ``/log`` foxglove.Log; see
plant/scene.py). McapFile builds them from the messages above as it writes them, so they cost
the plant nothing where the MCAP file is written in the record writer process; the reader here
skips them. deploy/foxglove_layout.json lays them out in Foxglove.

Log times. ``log_time`` and ``publish_time`` are the message's *simulation* time in integer
nanoseconds (``round(t * 1e9)``), not the wall clock, so a lockstep run and a real-time run of the
same scenario line up in Foxglove. ``/scenario`` is logged at 0; ``/telemetry`` at its own ``t`` if
it has one, else at the latest sim time the recorder has seen; ``/summary`` at the latest sim time
seen. Per channel the log time never decreases: a message whose ``t`` is earlier than the previous
one on its channel keeps its ``t`` in the payload but is logged at the previous log time (counted
in ``RunRecorder.clamped_count`` and logged once).

Durability. The mcap writer keeps the open chunk in memory until it is finished. The recorder
calls ``mcap.writer.Writer.flush()`` (public in mcap 1.6.0: it finishes the chunk in progress,
writes it and its message indexes, and flushes the file object) whenever ``flush_interval_s`` of
wall time (``time.monotonic`` unless a clock is injected) has passed since the last flush; the
check runs on every write, and the scenario and the summary are flushed at once. So a SIGKILL
loses only what was written in the last ``flush_interval_s``. There is no background thread: if
the caller stops writing (a blocked plant), call ``flush()`` before blocking. There is no fsync:
the data is in the OS page cache, which survives the process, not a power cut.

Where the writing runs. ``RunRecorder`` does the cheap half (JSON, log times, the flush
schedule) and hands each message to a RecordSink (a tick's /forces, the largest message of a
large swarm, as plain values packed in msgpack: ``tick_forces``, ``pack_forces``; the sink
builds the message and its JSON, ``forces_json``, the same bytes): ``McapFile`` in this process
by default, or, as the plant does, ``plant.record_writer.WriterProcess``, which frames the
messages down a pipe to a writer process that runs the McapFile, so that the MCAP work stays off
the plant's tick.
There a SIGKILLed plant loses only the frames not yet sent (at most 16 KiB), and the writer
still finishes the file, footer included.

The recorder knows nothing of the bus: it takes plain Python values (numpy arrays and scalars are
converted with ``tolist()``). Non-finite floats are written as ``NaN`` / ``Infinity``, which
Python's json reads back but strict JSON parsers reject.
"""

from __future__ import annotations

import difflib
import json
import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Protocol

import msgspec
import numpy as np
from mcap.records import Channel, Footer, Message
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from plant.scene import SCENE_TOPICS, SceneBuilder, scene_schemas
from plant.scene import SCHEMA_NAMES as SCENE_SCHEMA_NAMES

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"

TOPIC_SCENARIO = "/scenario"
TOPIC_STATE = "/state"
TOPIC_FORCES = "/forces"
TOPIC_FORCE_V1 = "/force"  # read only: records written before /forces had one message per agent
TOPIC_EVENTS = "/events"
TOPIC_TELEMETRY = "/telemetry"
TOPIC_SUMMARY = "/summary"
TOPICS = (
    TOPIC_SCENARIO,
    TOPIC_STATE,
    TOPIC_FORCES,
    TOPIC_EVENTS,
    TOPIC_TELEMETRY,
    TOPIC_SUMMARY,
)


def _vec(n: int, description: str) -> dict[str, Any]:
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": n,
        "maxItems": n,
        "description": description,
    }


def _num(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _channel_schemas() -> dict[str, tuple[str, dict[str, Any]]]:
    """Topic -> (schema name, jsonschema). Built on demand: no module-level mutable state."""
    return {
        TOPIC_SCENARIO: (
            "eciton.Scenario",
            {
                "type": "object",
                "description": "The run's configuration, written once at the start.",
                "additionalProperties": True,
            },
        ),
        TOPIC_STATE: (
            "eciton.State",
            {
                "type": "object",
                "description": "The carried object at one plant tick.",
                "properties": {
                    "seq": {"type": "integer", "description": "plant tick"},
                    "t": _num("sim time [s]"),
                    "pose": _vec(3, "world pose of the centre of mass [x m, y m, theta rad]"),
                    "velocity": _vec(3, "body-frame velocity [vx m/s, vy m/s, omega rad/s]"),
                    "e": _vec(3, "error e (object frame)"),
                    "e_dot": _vec(3, "error rate e_dot (object frame)"),
                    "error_norm": _num("||e||"),
                    "agents_alive": {"type": "integer", "description": "agents present"},
                },
                "required": ["seq", "t", "pose", "velocity", "e", "e_dot", "error_norm"],
            },
        ),
        TOPIC_FORCES: (
            "eciton.Forces",
            {
                "type": "object",
                "description": "The agents' forces as applied at one plant tick.",
                "properties": {
                    "t": _num("sim time [s]"),
                    "seq": {"type": "integer", "description": "plant tick applied at"},
                    "forces": {
                        "type": "object",
                        "description": "agent_id -> that agent's force on this tick",
                        "additionalProperties": {
                            "type": "object",
                            "properties": {
                                "f": _vec(2, "force f_i in the object frame [N]"),
                                "r": _vec(2, "true contact point r_i in the object frame [m]"),
                                "state_seq": {
                                    "type": "integer",
                                    "description": "state it was computed from",
                                },
                                "age": _num("sim-time age of that state [s]"),
                                "held": _num(
                                    "time since the force arrived, at this tick's staleness "
                                    "check (real time; 0 in lockstep) [s]"
                                ),
                            },
                            "required": ["f", "r"],
                        },
                    },
                },
                "required": ["t", "seq", "forces"],
            },
        ),
        TOPIC_EVENTS: (
            "eciton.Event",
            {
                "type": "object",
                "description": "Something that happened: join, leave, stale, end, ...",
                "properties": {
                    "t": _num("sim time [s]"),
                    "kind": {"type": "string"},
                    "agent_id": {"type": "string"},
                    "detail": {"type": "string"},
                    "data": {"type": "object", "additionalProperties": True},
                },
                "required": ["t", "kind"],
            },
        ),
        TOPIC_TELEMETRY: (
            "eciton.Telemetry",
            {
                "type": "object",
                "description": "An agent's own counters (loop time, jitter, overruns, ...).",
                "properties": {"agent_id": {"type": "string"}},
                "required": ["agent_id"],
                "additionalProperties": {"type": ["number", "string", "boolean", "null"]},
            },
        ),
        TOPIC_SUMMARY: (
            "eciton.Summary",
            {
                "type": "object",
                "description": "The run's outcome, written once at the end.",
                "properties": {
                    "settling_time": {"type": ["number", "null"], "description": "[s]"},
                    "converged": {"type": "boolean"},
                    "final_error": _num("||e|| at the end"),
                },
                "additionalProperties": True,
            },
        ),
    }


def _to_json_value(obj: Any) -> Any:
    """json.dumps fallback: numpy arrays and scalars (anything with tolist())."""
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _json_bytes(msg: dict) -> bytes:
    """msg as compact JSON, exactly as json.dumps writes it (NaN and Infinity included).

    msgspec writes it 5-8x faster but turns a non-finite float into null; so whenever its
    output has a null (a None, a non-finite float, or the word in a string) json.dumps writes
    the message instead, and a record never says null for NaN.
    """
    data = _JSON_ENCODER.encode(msg)
    if b"null" in data:
        data = json.dumps(msg, separators=(",", ":"), default=_to_json_value).encode()
    return data


_JSON_ENCODER = msgspec.json.Encoder(enc_hook=_to_json_value)
_PACK_ENCODER = msgspec.msgpack.Encoder(enc_hook=_to_json_value)
_PACK_DECODER = msgspec.msgpack.Decoder()


def _sim_ns(t: float) -> int:
    return round(float(t) * 1e9)


def forces_message(
    t: float,
    seq: int,
    forces: Mapping[str, Sequence[Any]],
    period: float,
    judged_at: float | None,
) -> dict:
    """The /forces message of tick ``seq`` at sim time ``t``: for each agent, its force held
    as (f, r, state_seq, received_at) (a plant.core.ForceSlot, or the same four as a list),
    with its age in ticks of ``period`` and how long it was held before ``judged_at`` (the
    plant-clock time its staleness was judged at; None in lockstep: held 0)."""
    return {
        "t": t,
        "seq": seq,
        "forces": {
            agent_id: {
                "f": f,
                "r": r,
                "state_seq": state_seq,
                "age": (seq - state_seq) * period,
                "held": 0.0 if judged_at is None else judged_at - received_at,
            }
            for agent_id, (f, r, state_seq, received_at) in forces.items()
        },
    }


def pack_forces(
    t: float,
    seq: int,
    forces: Mapping[str, Sequence[Any]],
    period: float,
    judged_at: float | None,
) -> bytes:
    """forces_message's arguments in msgpack: about ten times cheaper than building the
    message and its JSON, so a plant hands this to its record writer, which builds them
    (forces_json). Floats travel as IEEE doubles: the JSON is the same to the byte."""
    return _PACK_ENCODER.encode((t, seq, period, judged_at, forces))


def forces_json(packed: bytes) -> bytes:
    """The /forces message's JSON from pack_forces's bytes."""
    t, seq, period, judged_at, forces = _PACK_DECODER.decode(packed)
    return _json_bytes(forces_message(t, seq, forces, period, judged_at))


class RecordSink(Protocol):
    """Where RunRecorder's encoded messages go: the MCAP file, in this process or another."""

    def add(self, topic: str, log_ns: int, sequence: int, data: bytes) -> None: ...
    def add_forces(self, log_ns: int, sequence: int, packed: bytes) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...


class McapFile:
    """The MCAP file itself: schemas and channels, messages added to zstd chunks, the footer.

    The costly half of recording (the mcap writer's per-message work is pure Python, and a flush
    compresses the chunk); RunRecorder does the cheap half (JSON, log times, the flush schedule)
    and hands each message here, or to plant.record_writer's process that runs one of these.
    With ``scene`` (the default) it also writes the drawing channels of plant/scene.py.
    """

    def __init__(self, file: BinaryIO, *, scene: bool = True) -> None:
        self._file = file
        # zstd chunks: Foxglove and PlotJuggler read them, and they shrink the JSON ~3.5x.
        # Message indexes stay on (the default): ~16 B a message outside the chunks, but they
        # are what lets a viewer seek a long run without decompressing it all.
        self._writer = Writer(file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"eciton; {LIBRARY_IDENTIFIER}")
        # Schemas and channels go into the first chunk (with the scenario) and, on close(), are
        # repeated in the summary section.
        self._channel_ids: dict[str, int] = {}
        for topic, (name, schema) in _channel_schemas().items():
            schema_id = self._writer.register_schema(
                name=name,
                encoding=SchemaEncoding.JSONSchema,
                data=json.dumps(schema).encode(),
            )
            self._channel_ids[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
            )
        # The drawing channels (plant/scene.py), built here from the messages as they come.
        self._scene = SceneBuilder() if scene else None
        self._scene_sequence = dict.fromkeys(SCENE_TOPICS, 0)
        if self._scene is not None:
            schemas = scene_schemas()
            for topic in SCENE_TOPICS:
                name = SCENE_SCHEMA_NAMES[topic]
                schema_id = self._writer.register_schema(
                    name=name,
                    encoding=SchemaEncoding.JSONSchema,
                    data=json.dumps(schemas[name]).encode(),
                )
                self._channel_ids[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
                )

    def add(self, topic: str, log_ns: int, sequence: int, data: bytes) -> None:
        self._writer.add_message(
            channel_id=self._channel_ids[topic],
            log_time=log_ns,
            data=data,
            publish_time=log_ns,
            sequence=sequence,
        )
        if self._scene is not None:
            self._add_drawing(self._scene.feed(topic, log_ns, data))

    def add_forces(self, log_ns: int, sequence: int, packed: bytes) -> None:
        """A /forces message given as pack_forces's bytes."""
        self.add(TOPIC_FORCES, log_ns, sequence, forces_json(packed))

    def _add_drawing(self, messages: Iterable[tuple[str, int, bytes]]) -> None:
        """Write the drawing messages; a failure to draw stops the drawing, never the record."""
        try:
            drawn = list(messages)
        except Exception:
            log.exception("cannot draw the run's scene; the record goes on without /scene")
            self._scene = None
            return
        for topic, log_ns, data in drawn:
            self._scene_sequence[topic] += 1
            self._writer.add_message(
                channel_id=self._channel_ids[topic],
                log_time=log_ns,
                data=data,
                publish_time=log_ns,
                sequence=self._scene_sequence[topic],
            )

    def flush(self) -> None:
        """Finish the open chunk, write it and its indexes, flush the file object."""
        self._writer.flush()

    def close(self) -> None:
        """Write the last scene, the footer and summary section, and close the file."""
        try:
            if self._scene is not None:
                self._add_drawing(self._scene.finish())
            self._writer.finish()
        finally:
            self._file.close()


class RunRecorder:
    """Writes one run to an MCAP file. A context manager; ``close()`` finishes the file.

    Every write method takes a plain dict and returns at once; the file is flushed at least every
    ``flush_interval_s`` of wall time while writes keep coming (see the module docstring).
    ``clock`` is the wall clock used for that schedule, injectable for tests. ``writer`` makes
    the RecordSink from the opened file: McapFile (the default) writes MCAP in this process,
    ``plant.record_writer.WriterProcess`` hands the file to a writer process.
    """

    def __init__(
        self,
        path: str | Path,
        scenario: dict,
        flush_interval_s: float = 0.5,
        *,
        clock: Callable[[], float] = time.monotonic,
        writer: Callable[[BinaryIO], RecordSink] | None = None,
    ) -> None:
        self.path = Path(path)
        self._flush_interval_s = float(flush_interval_s)
        self._clock = clock
        self.path.parent.mkdir(parents=True, exist_ok=True)
        file = self.path.open("wb")
        try:
            self._sink: RecordSink = (writer or McapFile)(file)
        except BaseException:
            file.close()
            raise
        self._last_flush = self._clock()
        self._last_log_ns: dict[str, int] = dict.fromkeys(TOPICS, 0)
        self._sequence: dict[str, int] = dict.fromkeys(TOPICS, 0)
        self._latest_ns = 0
        self._closed = False
        self._summary_written = False
        self.message_count = 0
        self.flush_count = 0
        self.clamped_count = 0
        self._write(TOPIC_SCENARIO, scenario, 0)
        self.flush()
        log.info("recording run to %s", self.path)

    # -- the channels ---------------------------------------------------------------------------

    def state(self, msg: dict) -> None:
        """One plant tick (see the module docstring for the fields)."""
        self._write(TOPIC_STATE, msg, _sim_ns(msg["t"]))

    def forces(self, msg: dict) -> None:
        """The forces applied at one plant tick: {"t", "seq", "forces": {agent_id: {...}}}."""
        self._write(TOPIC_FORCES, msg, _sim_ns(msg["t"]))

    def tick_forces(
        self,
        t: float,
        seq: int,
        forces: Mapping[str, Sequence[Any]],
        period: float,
        judged_at: float | None = None,
    ) -> None:
        """forces(forces_message(t, seq, forces, period, judged_at)), with the message and its
        JSON built by the sink (pack_forces): where the sink is the record writer process,
        off the plant's tick."""
        log_ns, sequence = self._stamp(TOPIC_FORCES, _sim_ns(t))
        self._sink.add_forces(log_ns, sequence, pack_forces(t, seq, forces, period, judged_at))
        self._written()

    def event(self, msg: dict) -> None:
        """An event: {"t", "kind", "agent_id", "detail", "data"}."""
        self._write(TOPIC_EVENTS, msg, _sim_ns(msg["t"]))

    def telemetry(self, msg: dict) -> None:
        """An agent's flat telemetry dict; logged at its "t" if it has one, else the latest."""
        t = msg.get("t")
        self._write(TOPIC_TELEMETRY, msg, self._latest_ns if t is None else _sim_ns(t))

    def summary(self, summary: dict) -> None:
        """The run's outcome; written once, logged at the latest sim time, flushed at once."""
        if self._summary_written:
            raise RuntimeError(f"{self.path}: summary already written")
        self._summary_written = True
        self._write(TOPIC_SUMMARY, summary, self._latest_ns)
        self.flush()

    # -- file lifecycle -------------------------------------------------------------------------

    def flush(self) -> None:
        """Finish the open chunk and hand everything written so far to the OS."""
        self._check_open()
        self._sink.flush()
        self.flush_count += 1
        self._last_flush = self._clock()

    def close(self) -> None:
        """Write the footer and summary section and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._sink.close()
        log.info(
            "closed %s: %d messages, %d flushes, %d bytes",
            self.path,
            self.message_count,
            self.flush_count,
            self.path.stat().st_size,
        )

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals ------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self.path}: recorder is closed")

    def _write(self, topic: str, msg: dict, log_ns: int) -> None:
        data = _json_bytes(msg)
        log_ns, sequence = self._stamp(topic, log_ns)
        self._sink.add(topic, log_ns, sequence, data)
        self._written()

    def _stamp(self, topic: str, log_ns: int) -> tuple[int, int]:
        """The log time (never earlier than the channel's last) and sequence of the next
        message on ``topic``."""
        self._check_open()
        last = self._last_log_ns[topic]
        if log_ns < last:
            if self.clamped_count == 0:
                log.warning(
                    "%s: %s went back in time (%d ns < %d ns); logging at %d ns",
                    self.path,
                    topic,
                    log_ns,
                    last,
                    last,
                )
            self.clamped_count += 1
            log_ns = last
        self._last_log_ns[topic] = log_ns
        self._latest_ns = max(self._latest_ns, log_ns)
        self._sequence[topic] += 1
        return log_ns, self._sequence[topic]

    def _written(self) -> None:
        """A message went to the sink: flush if it is time."""
        self.message_count += 1
        if self._clock() - self._last_flush >= self._flush_interval_s:
            self.flush()


@dataclass(frozen=True)
class RunRecord:
    """One run as read back. Messages are the dicts that were written, in file order.

    ``forces`` has one dict per agent per tick it acted, {"t", "seq", "agent_id", "f", "r",
    "state_seq", "age", "held"}: each ``/forces`` message unrolled in its agents' order
    (records from before ``/forces``, with one ``/force`` message per agent, read back the
    same; records from before ``held`` have none).
    """

    scenario: dict
    states: list[dict]
    forces: list[dict]
    events: list[dict]
    telemetry: list[dict]
    summary: dict | None  # None if the run crashed before writing it
    complete: bool  # True if the file had its footer (close() ran)

    def state_array(self, key: str) -> np.ndarray:
        """One /state field over the run as a float array: "t" -> (N,), "pose" -> (N, 3)."""
        return np.asarray([s[key] for s in self.states], dtype=float)

    @property
    def duration(self) -> float:
        """Sim time from the first to the last state [s]; 0 with fewer than two states."""
        if len(self.states) < 2:
            return 0.0
        return float(self.states[-1]["t"]) - float(self.states[0]["t"])


def read_record(path: str | Path) -> RunRecord:
    """Read a run record, complete or truncated by a crash.

    A truncated file (no footer, possibly a half-written last chunk) gives every message in the
    finished chunks before the damage, with ``complete=False``. Raises ValueError naming the file
    if it does not exist, is not a file, or does not start with the MCAP magic.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such run record (not an existing file)")
    raw: list[tuple[str, bytes]] = []
    complete = False
    with p.open("rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ValueError(f"{p}: not an MCAP file (bad magic)")
        f.seek(0)
        topics: dict[int, str] = {}
        reader = StreamReader(f, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Message):
                    raw.append((topics.get(record.channel_id, ""), record.data))
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Footer):
                    complete = True
        # A damaged tail raises whatever the parser trips on first (EndOfFile, struct.error, a
        # zstd or CRC error, ...). Everything before it was a whole, checked record: keep it.
        except Exception as exc:
            complete = False
            log.warning(
                "%s: truncated or damaged after %d messages (%s); reading what is there",
                p,
                len(raw),
                f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__,
            )
    return _assemble(p, raw, complete)


def _unroll_forces(p: Path, msg: dict) -> list[dict]:
    """One /forces message as one dict per agent (the shape RunRecord.forces holds)."""
    try:
        t, seq, per_agent = msg["t"], msg["seq"], msg["forces"]
        return [{"t": t, "seq": seq, "agent_id": a, **entry} for a, entry in per_agent.items()]
    except (KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{p}: malformed {TOPIC_FORCES} message: {exc!r}") from exc


def _assemble(p: Path, raw: list[tuple[str, bytes]], complete: bool) -> RunRecord:
    by_topic: dict[str, list[dict]] = {topic: [] for topic in TOPICS}
    forces: list[dict] = []
    for topic, data in raw:
        bucket = forces if topic == TOPIC_FORCE_V1 else by_topic.get(topic)
        if bucket is None:
            log.debug("%s: skipping message on unknown topic %r", p, topic)
            continue
        try:
            msg = json.loads(data)
        except ValueError as exc:
            raise ValueError(f"{p}: bad JSON on {topic}: {exc}") from exc
        if topic == TOPIC_FORCES:
            forces.extend(_unroll_forces(p, msg))
        else:
            bucket.append(msg)
    scenarios = by_topic[TOPIC_SCENARIO]
    summaries = by_topic[TOPIC_SUMMARY]
    return RunRecord(
        scenario=scenarios[-1] if scenarios else {},
        states=by_topic[TOPIC_STATE],
        forces=forces,
        events=by_topic[TOPIC_EVENTS],
        telemetry=by_topic[TOPIC_TELEMETRY],
        summary=summaries[-1] if summaries else None,
        complete=complete,
    )


RUNS_DIR = Path("runs")  # where `eciton run` writes runs unless --out says otherwise
RUNS_LISTED = 5  # names a "no such run" error offers


def resolve_record_path(run: str | Path, runs_dir: str | Path = RUNS_DIR) -> Path:
    """A run given as a file, as a directory holding run.mcap or other *.mcap (newest wins), or
    by the name `eciton run` printed (its directory under ``runs_dir``, `eciton run`'s --out).

    Raises FileNotFoundError if the path does not exist (naming the runs under ``runs_dir``
    whose names are nearest to it) or the directory holds no .mcap file.
    """
    p = Path(run)
    if p.is_file():
        return p
    runs = Path(runs_dir)
    if not p.exists() and len(p.parts) == 1 and (runs / p).is_dir():
        p = runs / p
    if not p.exists():
        raise FileNotFoundError(no_such_run(str(run), runs))
    if not p.is_dir():
        raise FileNotFoundError(f"{p}: not a regular file or a directory")
    preferred = p / "run.mcap"
    if preferred.is_file():
        return preferred
    candidates = [c for c in p.glob("*.mcap") if c.is_file()]
    if not candidates:
        raise FileNotFoundError(f"{p}: directory holds no run.mcap or *.mcap file")
    newest = max(candidates, key=lambda c: (c.stat().st_mtime_ns, c.name))
    if len(candidates) > 1:
        log.info("%s: %d .mcap files, using the newest, %s", p, len(candidates), newest.name)
    return newest


def run_names(runs_dir: str | Path = RUNS_DIR) -> list[str]:
    """The runs under ``runs_dir`` (directories holding a .mcap record), newest first."""
    runs = Path(runs_dir)
    if not runs.is_dir():
        return []
    found = []
    for d in runs.iterdir():
        records = [c for c in d.glob("*.mcap") if c.is_file()] if d.is_dir() else []
        if records:
            found.append((max(c.stat().st_mtime_ns for c in records), d.name))
    return [name for _, name in sorted(found, key=lambda x: (-x[0], x[1]))]


def nearest_runs(name: str, names: list[str], n: int = RUNS_LISTED) -> list[str]:
    """Of ``names``, those nearest to ``name``: sharing its start, then alike by difflib."""
    near = [x for x in names if x.startswith(name) or name.startswith(x)]
    near += [x for x in difflib.get_close_matches(name, names, n, 0.6) if x not in near]
    return near[:n]


def no_such_run(run: str, runs_dir: Path) -> str:
    """The error for a run that is neither a file, a directory nor a run under ``runs_dir``."""
    head = f"{run}: no such run (not a .mcap file, a directory, or a run under {runs_dir}/)"
    if not runs_dir.is_dir():
        return f"{head}; {runs_dir}/ does not exist (--runs-dir: where `eciton run --out` wrote)"
    names = run_names(runs_dir)
    if not names:
        return f"{head}; {runs_dir}/ holds no recorded run"
    near = nearest_runs(Path(run).name, names)
    if near:
        return f"{head}; did you mean: {', '.join(near)}?"
    more = f" (and {len(names) - RUNS_LISTED} more)" if len(names) > RUNS_LISTED else ""
    return f"{head}; the newest runs there: {', '.join(names[:RUNS_LISTED])}{more}"
