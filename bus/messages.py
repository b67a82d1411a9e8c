"""Message types of the Eciton wire protocol, and their strict msgpack encoding.

Each message is a frozen dataclass whose vectors are tuples of floats. On the wire a message is
one msgpack map with ``"v"`` (the schema version), ``"type"`` (the class name) and one entry per
field, as documented in ``bus/PROTOCOL.md``.

``decode`` is strict: anything that is not exactly a valid message of the expected type raises
``DecodeError`` with a machine-readable ``reason`` (see ``REASONS``). Two leniencies, both for
compatibility: an int is accepted where a float is expected, and map entries this version does
not know are ignored, so a newer sender may add fields without breaking older receivers. A field
with a default (``PlantState.lockstep``, ``PlantEvent.agent_id/detail/data``) may be omitted on
the wire; every other field is required.

``encode`` does not judge values (a NaN force is encoded, and every receiver rejects it as
``non_finite``); it only coerces numbers to plain ``float``/``int`` (so numpy scalars are fine),
checks vector lengths, and refuses a payload larger than ``MAX_PAYLOAD_BYTES``.

Both directions use per-class field specs computed once at import; a call is a loop over a
short tuple, with no dataclass reflection.

Two decoders: msgspec's is fast on the hot path, the Python checks say why a payload is bad.

The fast path (every type but
PlantEvent, whose free-form ``data`` has no typed equivalent, and PlantView, a viewer's
message a few times a second) is one msgspec call built from
the same field kinds; it only ever accepts: whatever it rejects goes through the Python checks,
which decide and name the reason, so the reasons and the leniencies above are those of the
Python path. One rule for numbers: every float a message carries (a float or duration field,
each element of a vector, each float in an event's ``data``) must be finite, in both paths.
tests/test_bus_messages.py checks each path on its own (``_decode_fast``, ``_decode_checked``)
against that rule for every float field of the field table, and that the two agree.

One module over 400 lines for a reason: the message classes, their field table and the two
decoders built from it must agree field by field, and apart they could drift.
"""

from __future__ import annotations

import math
import operator
import sys
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, field, fields
from types import MappingProxyType
from typing import Annotated, Any, Literal, NamedTuple, TypeVar, get_args

import msgpack
import msgspec

from bus.keys import is_valid_agent_id

SCHEMA_VERSION = 2
"""Value of the ``"v"`` entry of every message. Bumped only for incompatible changes."""

OLD_VERSIONS: Mapping[int, str] = MappingProxyType(
    {
        1: "schema 1 is not accepted: since schema 2 an agent declares its mounting point r "
        "once, in AgentHardware, and AgentForce carries no r",
    }
)
"""Schema versions this decoder refuses by name (``old_version``), each with why."""

MAX_PAYLOAD_BYTES = 4096
"""Largest payload ``decode`` accepts and ``encode`` produces."""

REASONS: tuple[str, ...] = (
    "oversized",
    "not_msgpack",
    "not_a_map",
    "unknown_version",
    "old_version",
    "wrong_type",
    "missing_field",
    "bad_field_type",
    "non_finite",
    "bad_shape",
    "bad_value",
    "removed_field",
)
"""Every possible ``DecodeError.reason``. When several apply, the first check to fail names it:
the order is bus/PROTOCOL.md section 6's."""

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
EventValue = float | int | str | bool | None


class DecodeError(Exception):
    """A payload that is not a valid message of the expected type.

    ``reason`` is one of ``REASONS``; ``detail`` says what was wrong, for the log.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class EncodeError(ValueError):
    """A message that cannot be encoded (un-coercible value, wrong vector length, too big)."""


# --------------------------------------------------------------------------------------------
# Message types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PlantState:
    """The carried object's state at plant tick ``seq``, published by the plant every tick.

    ``t`` is sim time [s]; ``e`` and ``e_dot`` are the error and its rate in the object frame;
    ``pose`` is (x [m], y [m], theta [rad]) in the world frame; ``velocity`` is
    (vx [m/s], vy [m/s], omega [rad/s]) in the body frame. ``lockstep`` is true when the plant
    waits for every live agent's force tagged ``seq`` before integrating the next tick.
    """

    seq: int
    t: float
    e: Vec3
    e_dot: Vec3
    pose: Vec3
    velocity: Vec3
    lockstep: bool = False


@dataclass(frozen=True, slots=True)
class AgentForce:
    """An agent's force answering PlantState ``seq``.

    ``f`` is the force in the object frame [N], applied at the mounting point the agent
    declared in its AgentHardware (never more than its rated force); ``t_agent`` is the agent's
    own clock [s]; ``dwell`` is how long the agent held state ``seq`` before publishing this
    force [s] (0 when not measured), so the plant can split its round trip into transport and
    the agent's wait.
    """

    agent_id: str
    seq: int
    f: Vec2
    t_agent: float
    dwell: float = 0.0


@dataclass(frozen=True, slots=True)
class AgentHardware:
    """An agent's hardware, declared once when it joins: where its motor is mounted and what it
    is rated for.

    ``r`` is the agent's true mounting point in the object frame [m]: the plant applies every
    force of this agent there. ``f_max`` is the rated force [N] (> 0): the plant never applies
    more (it clips |f| to it); None means unlimited.
    """

    agent_id: str
    r: Vec2
    f_max: float | None = None


@dataclass(frozen=True, slots=True)
class AgentTelemetry:
    """An agent's firmware counters, published at a low rate (status, not control)."""

    agent_id: str
    phase: str
    ticks: int
    overruns: int
    failsafe_ticks: int
    saturated_ticks: int
    loop_time_p50_us: float
    loop_time_max_us: float
    jitter_p99_us: float
    r_hat: Vec2


@dataclass(frozen=True, slots=True)
class PlantEvent:
    """Something the plant wants everyone to know (``kind``: start, join, leave, stale, end,
    barrier_timeout, ...; any non-empty string). ``t`` is sim time [s]; ``agent_id`` is empty
    when the event concerns no single agent; ``data`` holds flat scalar extras."""

    kind: str
    t: float
    agent_id: str = ""
    detail: str = ""
    data: dict[str, EventValue] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class AgentAttachment:
    """Centralized mode: an agent's measured attachment point ``r_hat`` (object frame) [m]."""

    agent_id: str
    r_hat: Vec2


@dataclass(frozen=True, slots=True)
class ForceCommand:
    """Centralized mode: the coordinator's force ``f`` (object frame) [N] for ``agent_id``,
    computed from PlantState ``seq``."""

    agent_id: str
    seq: int
    f: Vec2


class ViewForce(NamedTuple):
    """One agent's force as it acted on a PlantView's tick: ``f`` [N] at ``r`` [m], both in
    the object frame, computed from PlantState ``state_seq`` (-1: from no state, failsafe)."""

    f: Vec2
    r: Vec2
    state_seq: int


@dataclass(frozen=True, slots=True)
class PlantView:
    """What a viewer draws of one plant tick, published by the plant at a bounded wall rate
    (plant/view): the pose, the error and each acting agent's applied force.

    ``forces`` maps agent id to its ViewForce, as many as fit in MAX_PAYLOAD_BYTES in id
    order (``view_force_bytes``); ``omitted`` counts the acting agents left out.
    """

    seq: int
    t: float
    pose: Vec3
    e: Vec3
    forces: Mapping[str, ViewForce] = field(default_factory=dict)
    omitted: int = 0


VIEW_BASE_BYTES = 160
"""At least the size of a PlantView's payload without its forces (133 bytes at most)."""


def view_force_bytes(agent_id: str) -> int:
    """At least the size of one PlantView force entry of ``agent_id`` on the wire."""
    return len(agent_id.encode()) + 51  # str header <= 3, array 1, 4 floats 36, int <= 9


Message = (
    PlantState
    | AgentForce
    | AgentHardware
    | AgentTelemetry
    | PlantEvent
    | AgentAttachment
    | ForceCommand
    | PlantView
)
M = TypeVar(
    "M",
    PlantState,
    AgentForce,
    AgentHardware,
    AgentTelemetry,
    PlantEvent,
    AgentAttachment,
    ForceCommand,
    PlantView,
)

MESSAGE_TYPES: tuple[type, ...] = get_args(Message)  # in the order of the union above


# --------------------------------------------------------------------------------------------
# Field checkers (decode) and coercers (encode), one per field kind
# --------------------------------------------------------------------------------------------

_isfinite = math.isfinite
_index = operator.index


def _check_float(name: str, v: Any) -> float:
    t = type(v)
    if t is float:
        if _isfinite(v):
            return v
        raise DecodeError("non_finite", f"{name} = {v!r}")
    if t is int:
        return float(v)
    raise DecodeError("bad_field_type", f"{name}: expected float, got {t.__name__}")


def _check_duration(name: str, v: Any) -> float:
    v = _check_float(name, v)
    if v < 0:
        raise DecodeError("bad_value", f"{name} = {v!r} is negative")
    return v


def _check_rating(name: str, v: Any) -> float | None:
    if v is None:
        return None
    v = _check_float(name, v)
    if not v > 0:
        raise DecodeError("bad_value", f"{name} = {v!r} is not positive")
    return v


def _check_int(name: str, v: Any) -> int:
    if type(v) is not int:
        raise DecodeError("bad_field_type", f"{name}: expected int, got {type(v).__name__}")
    return v


def _check_count(name: str, v: Any) -> int:
    v = _check_int(name, v)
    if v < 0:
        raise DecodeError("bad_value", f"{name} = {v} is negative")
    return v


def _check_bool(name: str, v: Any) -> bool:
    if type(v) is not bool:
        raise DecodeError("bad_field_type", f"{name}: expected bool, got {type(v).__name__}")
    return v


def _check_str(name: str, v: Any) -> str:
    if type(v) is not str:
        raise DecodeError("bad_field_type", f"{name}: expected str, got {type(v).__name__}")
    return v


def _check_nonempty_str(name: str, v: Any) -> str:
    if type(v) is not str:
        raise DecodeError("bad_field_type", f"{name}: expected str, got {type(v).__name__}")
    if not v:
        raise DecodeError("bad_value", f"{name} is empty")
    return v


def _check_agent_id(name: str, v: Any) -> str:
    if type(v) is not str:
        raise DecodeError("bad_field_type", f"{name}: expected str, got {type(v).__name__}")
    if not is_valid_agent_id(v):
        raise DecodeError("bad_value", f"{name} = {v[:40]!r} is not a valid agent id")
    return v


def _check_optional_agent_id(name: str, v: Any) -> str:
    if type(v) is not str:
        raise DecodeError("bad_field_type", f"{name}: expected str, got {type(v).__name__}")
    if v and not is_valid_agent_id(v):
        raise DecodeError("bad_value", f"{name} = {v[:40]!r} is not a valid agent id")
    return v


def _vec_checker(n: int) -> Callable[[str, Any], tuple[float, ...]]:
    def check(name: str, v: Any) -> tuple[float, ...]:
        # msgpack arrays arrive as tuples (use_list=False). Fast path: n finite floats.
        if type(v) is tuple and len(v) == n:
            for x in v:
                if type(x) is not float or not _isfinite(x):
                    break
            else:
                return v
        return _slow_vec(name, v, n)

    return check


def _slow_vec(name: str, v: Any, n: int) -> tuple[float, ...]:
    if type(v) is not tuple:
        raise DecodeError(
            "bad_field_type", f"{name}: expected array of {n}, got {type(v).__name__}"
        )
    if len(v) != n:
        raise DecodeError("bad_shape", f"{name}: expected {n} elements, got {len(v)}")
    for x in v:
        t = type(x)
        if t is float:
            if not _isfinite(x):
                raise DecodeError("non_finite", f"{name} = {v!r}")
        elif t is not int:
            raise DecodeError("bad_field_type", f"{name}: element is {t.__name__}, expected float")
    return tuple(float(x) for x in v)


def _check_data(name: str, v: Any) -> dict[str, EventValue]:
    if type(v) is not dict:
        raise DecodeError("bad_field_type", f"{name}: expected map, got {type(v).__name__}")
    out: dict[str, EventValue] = {}
    for k, x in v.items():
        if type(k) is not str:
            raise DecodeError("bad_field_type", f"{name}: key {k!r} is not a str")
        t = type(x)
        if t is float:
            if not _isfinite(x):
                raise DecodeError("non_finite", f"{name}[{k!r}] = {x!r}")
        elif not (t is int or t is str or t is bool or x is None):
            raise DecodeError("bad_field_type", f"{name}[{k!r}] is {t.__name__}")
        out[k] = x
    return out


def _check_forces(name: str, v: Any) -> dict[str, ViewForce]:
    if type(v) is not dict:
        raise DecodeError("bad_field_type", f"{name}: expected map, got {type(v).__name__}")
    out: dict[str, ViewForce] = {}
    for k, x in v.items():
        if type(k) is not str:
            raise DecodeError("bad_field_type", f"{name}: key {repr(k)[:40]} is not a str")
        if not is_valid_agent_id(k):
            raise DecodeError("bad_value", f"{name}: key {k[:40]!r} is not a valid agent id")
        where = f"{name}[{k!r}]"
        if type(x) is not tuple:
            raise DecodeError("bad_field_type", f"{where}: expected array of 5")
        if len(x) != 5:
            raise DecodeError("bad_shape", f"{where}: expected 5 elements, got {len(x)}")
        fx, fy, rx, ry = (_check_float(where, c) for c in x[:4])
        out[k] = ViewForce((fx, fy), (rx, ry), _check_int(where, x[4]))
    return out


def _to_float(v: Any) -> float:
    return float(v)


def _to_rating(v: Any) -> float | None:
    return None if v is None else float(v)


def _to_int(v: Any) -> int:
    return _index(v)


def _to_bool(v: Any) -> bool:
    return bool(v)


def _to_str(v: Any) -> str:
    if not isinstance(v, str):
        raise TypeError(f"expected str, got {type(v).__name__}")
    return v


def _to_vec2(v: Any) -> tuple[float, float]:
    a, b = v
    return (float(a), float(b))


def _to_vec3(v: Any) -> tuple[float, float, float]:
    a, b, c = v
    return (float(a), float(b), float(c))


def _to_data(v: Any) -> dict[str, EventValue]:
    out: dict[str, EventValue] = {}
    for k, x in v.items():
        if not isinstance(k, str):
            raise TypeError(f"data key {k!r} is not a str")
        if x is None or isinstance(x, bool | str):
            out[k] = x
        elif isinstance(x, int):
            out[k] = int(x)
        elif isinstance(x, float):
            out[k] = float(x)
        elif hasattr(x, "__index__"):
            out[k] = _index(x)
        else:
            out[k] = float(x)
    return out


def _to_forces(v: Any) -> dict[str, list[float | int]]:
    out: dict[str, list[float | int]] = {}
    for k, (f, r, state_seq) in v.items():
        out[_to_str(k)] = [*_to_vec2(f), *_to_vec2(r), _to_int(state_seq)]
    return out


_Checker = Callable[[str, Any], Any]
_Coercer = Callable[[Any], Any]
_KINDS: Mapping[str, tuple[_Checker, _Coercer]] = MappingProxyType(
    {
        "float": (_check_float, _to_float),
        "duration": (_check_duration, _to_float),
        "rating": (_check_rating, _to_rating),
        "int": (_check_int, _to_int),
        "count": (_check_count, _to_int),
        "bool": (_check_bool, _to_bool),
        "str": (_check_str, _to_str),
        "nonempty_str": (_check_nonempty_str, _to_str),
        "agent_id": (_check_agent_id, _to_str),
        "optional_agent_id": (_check_optional_agent_id, _to_str),
        "vec2": (_vec_checker(2), _to_vec2),
        "vec3": (_vec_checker(3), _to_vec3),
        "data": (_check_data, _to_data),
        "forces": (_check_forces, _to_forces),
    }
)

# Field kind of every field of every message; the order must be the dataclass field order.
_FIELD_KINDS: Mapping[type, tuple[tuple[str, str], ...]] = MappingProxyType(
    {
        PlantState: (
            ("seq", "count"),
            ("t", "float"),
            ("e", "vec3"),
            ("e_dot", "vec3"),
            ("pose", "vec3"),
            ("velocity", "vec3"),
            ("lockstep", "bool"),
        ),
        AgentForce: (
            ("agent_id", "agent_id"),
            ("seq", "count"),
            ("f", "vec2"),
            ("t_agent", "float"),
            ("dwell", "duration"),
        ),
        AgentHardware: (
            ("agent_id", "agent_id"),
            ("r", "vec2"),
            ("f_max", "rating"),
        ),
        AgentTelemetry: (
            ("agent_id", "agent_id"),
            ("phase", "str"),
            ("ticks", "count"),
            ("overruns", "count"),
            ("failsafe_ticks", "count"),
            ("saturated_ticks", "count"),
            ("loop_time_p50_us", "float"),
            ("loop_time_max_us", "float"),
            ("jitter_p99_us", "float"),
            ("r_hat", "vec2"),
        ),
        PlantEvent: (
            ("kind", "nonempty_str"),
            ("t", "float"),
            ("agent_id", "optional_agent_id"),
            ("detail", "str"),
            ("data", "data"),
        ),
        AgentAttachment: (
            ("agent_id", "agent_id"),
            ("r_hat", "vec2"),
        ),
        ForceCommand: (
            ("agent_id", "agent_id"),
            ("seq", "count"),
            ("f", "vec2"),
        ),
        PlantView: (
            ("seq", "count"),
            ("t", "float"),
            ("pose", "vec3"),
            ("e", "vec3"),
            ("forces", "forces"),
            ("omitted", "count"),
        ),
    }
)

# Fields an incompatible version removed: a message that still carries one is refused
# (``removed_field``) rather than its entry ignored as unknown, so a sender that believes it
# sets the field learns that it does not.
_REMOVED_FIELDS: Mapping[type, tuple[str, ...]] = MappingProxyType({AgentForce: ("r",)})

_NO_DEFAULT = object()


# The typed equivalent of each field kind, for the msgspec fast path (module docstring). A
# finite float is one within +-max float: NaN fails both bounds, +-inf one of them.
_FINITE = Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
_WIRE_TYPES: Mapping[str, Any] = MappingProxyType(
    {
        "float": _FINITE,
        "duration": Annotated[float, msgspec.Meta(ge=0.0, le=sys.float_info.max)],
        "rating": Annotated[float, msgspec.Meta(gt=0.0, le=sys.float_info.max)] | None,
        "int": int,
        "count": Annotated[int, msgspec.Meta(ge=0)],
        "bool": bool,
        "str": str,
        "nonempty_str": Annotated[str, msgspec.Meta(min_length=1)],
        "agent_id": Annotated[str, msgspec.Meta(pattern=r"\A[A-Za-z0-9_-]+\Z")],
        "vec2": tuple[_FINITE, _FINITE],
        "vec3": tuple[_FINITE, _FINITE, _FINITE],
    }
)


@dataclass(frozen=True)
class _Spec:
    """Precomputed per-class codec data."""

    cls: type
    name: str
    # (field name, checker, default factory or None if required)
    decode_fields: tuple[tuple[str, _Checker, Callable[[], Any] | None], ...]
    encode_fields: tuple[tuple[str, _Coercer], ...]
    # The msgspec fast path's decoder (None if a field kind has no typed equivalent); it
    # decodes to a struct whose fields are the dataclass's, in order, then "v" and "type".
    wire_decoder: msgspec.msgpack.Decoder | None = None
    # Removed fields (_REMOVED_FIELDS) and the msgpack bytes of their names: a payload holding
    # those bytes anywhere goes to the Python checks, which look for the entry itself.
    removed: tuple[str, ...] = ()
    removed_marks: tuple[bytes, ...] = ()


def _wire_decoder(cls: type, kinds: tuple[tuple[str, str], ...]) -> msgspec.msgpack.Decoder | None:
    if any(kind not in _WIRE_TYPES for _, kind in kinds):
        return None
    wire_fields: list[tuple[str, Any] | tuple[str, Any, Any]] = []
    for f, (name, kind) in zip(fields(cls), kinds, strict=True):
        if f.default is not MISSING:
            wire_fields.append((name, _WIRE_TYPES[kind], f.default))
        else:  # (no fast-path type has a default factory)
            wire_fields.append((name, _WIRE_TYPES[kind]))
    # "v" and "type" as plain required fields: a struct tag would let a missing "type" pass.
    wire_fields.append(("v", Literal[SCHEMA_VERSION]))  # type: ignore[valid-type]
    wire_fields.append(("type", Literal[cls.__name__]))  # type: ignore[valid-type]
    return msgspec.msgpack.Decoder(
        msgspec.defstruct(f"Wire{cls.__name__}", wire_fields, kw_only=True)
    )


def _build_spec(cls: type) -> _Spec:
    kinds = _FIELD_KINDS[cls]
    dc_fields = fields(cls)
    if tuple(f.name for f in dc_fields) != tuple(name for name, _ in kinds):
        raise AssertionError(f"field kinds of {cls.__name__} do not match its dataclass")
    dec: list[tuple[str, _Checker, Callable[[], Any] | None]] = []
    enc: list[tuple[str, _Coercer]] = []
    for f, (name, kind) in zip(dc_fields, kinds, strict=True):
        checker, coercer = _KINDS[kind]
        default: Callable[[], Any] | None
        if f.default is not MISSING:
            default = (lambda d: lambda: d)(f.default)
        elif f.default_factory is not MISSING:
            default = f.default_factory
        else:
            default = None
        dec.append((name, checker, default))
        enc.append((name, coercer))
    removed = _REMOVED_FIELDS.get(cls, ())
    return _Spec(
        cls,
        cls.__name__,
        tuple(dec),
        tuple(enc),
        _wire_decoder(cls, kinds),
        removed,
        tuple(msgpack.packb(name) for name in removed),
    )


_SPECS: Mapping[type, _Spec] = MappingProxyType({cls: _build_spec(cls) for cls in MESSAGE_TYPES})
_ENCODER = msgspec.msgpack.Encoder()  # writes the same msgpack as msgpack.packb, 4x faster
_SPECS_BY_NAME: Mapping[str, _Spec] = MappingProxyType({s.name: s for s in _SPECS.values()})


# --------------------------------------------------------------------------------------------
# encode / decode
# --------------------------------------------------------------------------------------------


def encode(msg: Message) -> bytes:
    """The msgpack bytes of ``msg``: a map of ``v``, ``type`` and every field.

    Raises EncodeError if ``msg`` is not a message, a value cannot be coerced, a vector has the
    wrong length, or the payload would exceed MAX_PAYLOAD_BYTES.
    """
    if type(msg) is AgentForce:
        return encode_force(msg.agent_id, msg.seq, msg.f, msg.t_agent, msg.dwell)
    return _encode_fields(msg)


def encode_force(agent_id: str, seq: int, f: Vec2, t_agent: float, dwell: float = 0.0) -> bytes:
    """``encode(AgentForce(agent_id, seq, f, t_agent, dwell))`` without the message object: the
    same bytes and the same errors, field by field as ``encode`` coerces them (a process of
    many agents encodes one force per agent per tick)."""
    try:
        fx, fy = f
        payload = _ENCODER.encode(
            {
                "v": SCHEMA_VERSION,
                "type": "AgentForce",
                "agent_id": _to_str(agent_id),
                "seq": _index(seq),
                "f": (float(fx), float(fy)),
                "t_agent": float(t_agent),
                "dwell": float(dwell),
            }
        )
    except (TypeError, ValueError, OverflowError, msgspec.EncodeError) as exc:
        raise EncodeError(f"AgentForce: {exc}") from exc
    return _within_size("AgentForce", payload)


def _encode_fields(msg: Message) -> bytes:
    """encode() field by field, by the message type's coercers (the reference for every
    type)."""
    spec = _SPECS.get(type(msg))
    if spec is None:
        raise EncodeError(f"not an Eciton message: {type(msg).__name__}")
    d: dict[str, Any] = {"v": SCHEMA_VERSION, "type": spec.name}
    try:
        for name, coerce in spec.encode_fields:
            d[name] = coerce(getattr(msg, name))
        payload = _ENCODER.encode(d)
    except (TypeError, ValueError, OverflowError, msgspec.EncodeError) as exc:
        raise EncodeError(f"{spec.name}: {exc}") from exc
    return _within_size(spec.name, payload)


def _within_size(name: str, payload: bytes) -> bytes:
    """``payload`` of a ``name`` message, or EncodeError if it exceeds MAX_PAYLOAD_BYTES."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise EncodeError(
            f"{name} encodes to {len(payload)} bytes > MAX_PAYLOAD_BYTES={MAX_PAYLOAD_BYTES}"
        )
    return payload


def _unpack_map(payload: bytes | bytearray | memoryview) -> dict[Any, Any]:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError("oversized", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        obj = msgpack.unpackb(payload, raw=False, use_list=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises many types (ExtraData, ValueError, Unicode...)
        raise DecodeError("not_msgpack", f"{type(exc).__name__}: {exc}"[:200]) from None
    if type(obj) is not dict:
        raise DecodeError("not_a_map", f"top-level {type(obj).__name__}")
    for k in obj:
        if type(k) is not str:
            raise DecodeError("bad_field_type", f"map key {repr(k)[:40]} is not a str")
    v = obj.get("v", _NO_DEFAULT)
    if type(v) is int and v in OLD_VERSIONS:
        raise DecodeError("old_version", f"v = {v}: {OLD_VERSIONS[v]}")
    if type(v) is not int or v != SCHEMA_VERSION:
        shown = "missing" if v is _NO_DEFAULT else repr(v)[:40]
        raise DecodeError("unknown_version", f"v = {shown}, this decoder knows {SCHEMA_VERSION}")
    return obj


def _build(spec: _Spec, obj: dict[Any, Any]) -> Any:
    for name in spec.removed:
        if name in obj:
            raise DecodeError(
                "removed_field",
                f"{spec.name}.{name} was removed in schema {SCHEMA_VERSION} "
                "(the mounting point is declared once, in AgentHardware)",
            )
    values = []
    get = obj.get
    for name, check, default in spec.decode_fields:
        v = get(name, _NO_DEFAULT)
        if v is _NO_DEFAULT:
            if default is None:
                raise DecodeError("missing_field", f"{spec.name}.{name}")
            values.append(default())
        else:
            values.append(check(name, v))
    return spec.cls(*values)


def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """The message of type ``expected`` in ``payload``; DecodeError if it is anything else.

    Unknown map entries are ignored (forward compatibility). Raises TypeError (a programming
    error, not a bad payload) if ``expected`` is not one of MESSAGE_TYPES.
    """
    spec = _SPECS.get(expected)
    if spec is None:
        raise TypeError(f"not an Eciton message type: {expected!r}")
    msg = _decode_fast(spec, payload)
    if msg is not None:
        return msg
    # not valid for the fast path: the Python checks decide, and say why
    return _decode_checked(spec, payload)


def _decode_fast(spec: _Spec, payload: bytes | bytearray | memoryview) -> Any | None:
    """decode() by the msgspec fast path alone: the message, or None where it rejects (or the
    type has no fast path)."""
    fast = spec.wire_decoder
    if fast is None or len(payload) > MAX_PAYLOAD_BYTES:
        return None
    if spec.removed_marks and type(payload) is memoryview:
        payload = payload.tobytes()
    for mark in spec.removed_marks:
        if mark in payload:
            return None  # perhaps a removed field's entry: the Python checks decide
    try:
        wire = fast.decode(payload)
    except (msgspec.ValidationError, msgspec.DecodeError):
        return None
    return spec.cls(*msgspec.structs.astuple(wire)[:-2])  # all but "v" and "type"


def _force_fields_decoder() -> msgspec.msgpack.Decoder:
    """AgentForce's typed decoder for decode_force_fields: the wire decoder's fields with the
    agent id as a plain str (decode_force_fields checks it, or knows it from the key) and no
    field beyond the message's, so a removed field's entry fails it (the Python checks then
    decide and say why) without a search of the payload for its name."""
    wire_fields: list[tuple[str, Any] | tuple[str, Any, Any]] = []
    for f, (name, kind) in zip(fields(AgentForce), _FIELD_KINDS[AgentForce], strict=True):
        typ = str if kind == "agent_id" else _WIRE_TYPES[kind]
        wire_fields.append((name, typ) if f.default is MISSING else (name, typ, f.default))
    wire_fields.append(("v", Literal[SCHEMA_VERSION]))  # type: ignore[valid-type]
    wire_fields.append(("type", Literal["AgentForce"]))
    return msgspec.msgpack.Decoder(
        msgspec.defstruct(
            "WireAgentForceFields", wire_fields, kw_only=True, forbid_unknown_fields=True
        )
    )


_FORCE_FIELDS_DECODER = _force_fields_decoder()

ForceFields = tuple[str, int, float, float, float, float]
"""An AgentForce's fields as plain values: (agent_id, seq, f_x, f_y, t_agent, dwell)."""


def decode_force_fields(payload: bytes, key_id: str | None = None) -> ForceFields | None:
    """An AgentForce payload's fields by the msgspec fast path, with no message object built
    (a receiver of hundreds of forces a tick keeps them as plain values); None where the fast
    path does not accept it (a field beyond the message's included): ``decode(payload,
    AgentForce)`` then decides, and names the reason. Whatever this accepts, ``decode``
    accepts with the same values.

    ``key_id``: a valid agent id (the one the sample's key names, bus.keys.agent_id_in_key);
    an agent_id equal to it is not matched against the agent-id pattern again.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        wire = _FORCE_FIELDS_DECODER.decode(payload)
    except (msgspec.ValidationError, msgspec.DecodeError):
        return None
    agent_id = wire.agent_id
    if agent_id != key_id and not is_valid_agent_id(agent_id):
        return None
    fx, fy = wire.f
    return agent_id, wire.seq, fx, fy, wire.t_agent, wire.dwell


def _decode_checked(spec: _Spec, payload: bytes | bytearray | memoryview) -> Any:
    """decode() by the Python checks alone: the reference for what is valid, and why not."""
    obj = _unpack_map(payload)
    tname = obj.get("type")
    if tname != spec.name or type(tname) is not str:
        raise DecodeError("wrong_type", f"type = {repr(tname)[:40]}, expected {spec.name!r}")
    return _build(spec, obj)


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """The message in ``payload``, whatever its type (for recorders and tools)."""
    obj = _unpack_map(payload)
    tname = obj.get("type")
    spec = _SPECS_BY_NAME.get(tname) if type(tname) is str else None
    if spec is None:
        raise DecodeError("wrong_type", f"type = {repr(tname)[:40]} is not a known message")
    return _build(spec, obj)
