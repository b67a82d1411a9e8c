"""Tests of bus.messages: round trips, every rejection reason, and the cost of a message."""

from __future__ import annotations

import math
from dataclasses import MISSING, fields, replace
from typing import Any, get_type_hints

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.messages import (
    _FIELD_KINDS,
    _SPECS,
    MAX_PAYLOAD_BYTES,
    MESSAGE_TYPES,
    REASONS,
    SCHEMA_VERSION,
    AgentAttachment,
    AgentForce,
    AgentHardware,
    AgentTelemetry,
    DecodeError,
    EncodeError,
    ForceCommand,
    PlantEvent,
    PlantState,
    PlantView,
    Vec2,
    Vec3,
    ViewForce,
    _decode_checked,
    _decode_fast,
    _encode_fields,
    decode,
    decode_any,
    decode_force_fields,
    encode,
    encode_force,
)

# --------------------------------------------------------------------------------------------
# Strategies and samples
# --------------------------------------------------------------------------------------------

FLOATS = st.floats(allow_nan=False, allow_infinity=False)
COUNTS = st.integers(min_value=0, max_value=2**63 - 1)
IDS = st.from_regex(r"[A-Za-z0-9_-]{1,16}", fullmatch=True)
VEC2 = st.tuples(FLOATS, FLOATS)
VEC3 = st.tuples(FLOATS, FLOATS, FLOATS)
SCALARS = st.one_of(FLOATS, st.integers(-(2**63), 2**63 - 1), st.text(max_size=8), st.booleans())

MESSAGES = st.one_of(
    st.builds(
        PlantState,
        seq=COUNTS,
        t=FLOATS,
        e=VEC3,
        e_dot=VEC3,
        pose=VEC3,
        velocity=VEC3,
        lockstep=st.booleans(),
    ),
    st.builds(AgentForce, agent_id=IDS, seq=COUNTS, f=VEC2, t_agent=FLOATS),
    st.builds(
        AgentHardware,
        agent_id=IDS,
        r=VEC2,
        f_max=st.none() | st.floats(min_value=5e-324, allow_nan=False, allow_infinity=False),
    ),
    st.builds(
        AgentTelemetry,
        agent_id=IDS,
        phase=st.text(max_size=16),
        ticks=COUNTS,
        overruns=COUNTS,
        failsafe_ticks=COUNTS,
        saturated_ticks=COUNTS,
        loop_time_p50_us=FLOATS,
        loop_time_max_us=FLOATS,
        jitter_p99_us=FLOATS,
        r_hat=VEC2,
    ),
    st.builds(
        PlantEvent,
        kind=st.text(min_size=1, max_size=16),
        t=FLOATS,
        agent_id=st.one_of(st.just(""), IDS),
        detail=st.text(max_size=64),
        data=st.dictionaries(st.text(max_size=8), st.one_of(SCALARS, st.none()), max_size=6),
    ),
    st.builds(AgentAttachment, agent_id=IDS, r_hat=VEC2),
    st.builds(ForceCommand, agent_id=IDS, seq=COUNTS, f=VEC2),
    st.builds(
        PlantView,
        seq=COUNTS,
        t=FLOATS,
        pose=VEC3,
        e=VEC3,
        forces=st.dictionaries(
            IDS,
            st.builds(ViewForce, VEC2, VEC2, st.integers(-1, 2**63 - 1)),
            max_size=4,
        ),
        omitted=COUNTS,
    ),
)

STATE = PlantState(7, 0.07, (0.1, 0.2, 0.3), (0.0, -1.0, 2.0), (1.0, 2.0, 0.5), (0.1, 0.2, 0.3))
FORCE = AgentForce("a1", 7, (1.5, -2.0), 12.5)
HARDWARE = AgentHardware("a1", (0.3, 0.1), 2.5)
SAMPLES: dict[type, Any] = {
    PlantState: STATE,
    AgentForce: FORCE,
    AgentHardware: HARDWARE,
    AgentTelemetry: AgentTelemetry("a1", "run", 10, 1, 2, 3, 50.0, 900.0, 120.0, (0.3, 0.1)),
    PlantEvent: PlantEvent("join", 1.0, "a1", "joined", {"n": 3, "x": 1.5, "ok": True}),
    AgentAttachment: AgentAttachment("a1", (0.3, 0.1)),
    ForceCommand: ForceCommand("a1", 7, (1.0, 2.0)),
    PlantView: PlantView(
        7, 0.07, (1.0, 2.0, 0.5), (0.1, 0.2, 0.3), {"a1": ViewForce((1.5, -2.0), (0.2, 0.0), 7)}
    ),
}


def as_map(msg: Any) -> dict[str, Any]:
    """The decoded msgpack map of a message, to be tampered with."""
    return msgpack.unpackb(encode(msg))


def pack(d: Any) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def reason_of(payload: bytes, expected: type) -> str:
    with pytest.raises(DecodeError) as info:
        decode(payload, expected)
    assert info.value.reason in REASONS
    return info.value.reason


# --------------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------------


def test_every_message_type_has_a_sample() -> None:
    assert set(SAMPLES) == set(MESSAGE_TYPES)


@given(MESSAGES)
@settings(max_examples=300)
def test_round_trip_of_every_type(msg: Any) -> None:
    payload = encode(msg)
    assert len(payload) <= MAX_PAYLOAD_BYTES
    out = decode(payload, type(msg))
    assert out == msg
    assert type(out) is type(msg)
    assert decode_any(payload) == msg
    for f in fields(out):
        v = getattr(out, f.name)
        if isinstance(v, tuple):
            assert all(type(x) is float for x in v)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_wire_map_has_version_type_and_every_field(cls: type) -> None:
    d = as_map(SAMPLES[cls])
    assert d["v"] == SCHEMA_VERSION
    assert d["type"] == cls.__name__
    assert set(d) == {"v", "type"} | {f.name for f in fields(cls)}


def test_encode_writes_floats_as_floats_and_coerces_numpy() -> None:
    msg = AgentForce("a1", np.int64(3), np.array([1, 2]), np.float32(0.5))  # type: ignore[arg-type]
    d = as_map(msg)
    assert type(d["seq"]) is int and d["seq"] == 3
    assert type(d["t_agent"]) is float
    assert all(type(x) is float for x in d["f"])
    assert decode(encode(msg), AgentForce) == AgentForce("a1", 3, (1.0, 2.0), 0.5)
    hw = AgentHardware("a1", (np.float32(0.5), 0), np.int64(3))  # type: ignore[arg-type]
    d = as_map(hw)
    assert all(type(x) is float for x in d["r"]) and type(d["f_max"]) is float


def test_event_data_scalars_survive() -> None:
    ev = PlantEvent("end", 2.0, data={"i": 1, "f": 1.5, "s": "x", "b": False, "n": None})
    out = decode(encode(ev), PlantEvent)
    assert out.data == ev.data
    assert type(out.data["i"]) is int and type(out.data["b"]) is bool


def test_int_is_accepted_where_a_float_is_expected() -> None:
    d = as_map(FORCE)
    d["t_agent"] = 12
    d["f"] = [1, -2]
    out = decode(pack(d), AgentForce)
    assert out.t_agent == 12.0 and type(out.t_agent) is float
    assert out.f == (1.0, -2.0) and all(type(x) is float for x in out.f)


def test_float32_on_the_wire_is_accepted() -> None:
    d = as_map(FORCE)
    payload = msgpack.packb(d, use_single_float=True)
    assert decode(payload, AgentForce).f == (1.5, -2.0)


def test_unknown_extra_fields_are_ignored() -> None:
    d = as_map(STATE)
    d["from_the_future"] = {"anything": [1, 2, 3]}
    assert decode(pack(d), PlantState) == STATE


def test_fields_with_defaults_may_be_omitted() -> None:
    d = as_map(STATE)
    del d["lockstep"]
    assert decode(pack(d), PlantState).lockstep is False
    d = as_map(PlantEvent("start", 0.0))
    for k in ("agent_id", "detail", "data"):
        del d[k]
    assert decode(pack(d), PlantEvent) == PlantEvent("start", 0.0)


def test_decode_accepts_bytearray_and_memoryview() -> None:
    payload = encode(FORCE)
    assert decode(bytearray(payload), AgentForce) == FORCE
    assert decode(memoryview(payload), AgentForce) == FORCE


# --------------------------------------------------------------------------------------------
# Rejections, one reason at a time
# --------------------------------------------------------------------------------------------


def test_oversized() -> None:
    big = as_map(PlantEvent("end", 0.0))
    big["detail"] = "x" * MAX_PAYLOAD_BYTES
    assert reason_of(pack(big), PlantEvent) == "oversized"
    assert reason_of(b"\x00" * (MAX_PAYLOAD_BYTES + 1), PlantEvent) == "oversized"
    exact = encode(PlantEvent("end", 0.0))
    pad = MAX_PAYLOAD_BYTES - len(exact) - 4  # str8/str16 header growth
    ok = PlantEvent("end", 0.0, detail="y" * pad)
    assert len(encode(ok)) <= MAX_PAYLOAD_BYTES
    assert decode(encode(ok), PlantEvent) == ok


def test_encode_refuses_an_oversized_message() -> None:
    with pytest.raises(EncodeError, match="MAX_PAYLOAD_BYTES"):
        encode(PlantEvent("end", 0.0, detail="x" * MAX_PAYLOAD_BYTES))


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",  # the one byte msgpack never uses
        encode(FORCE)[:-3],  # truncated
        encode(FORCE) + b"\x00",  # trailing data
        b"\xa2\xff\xfe",  # str with invalid UTF-8
    ],
    ids=["empty", "reserved_byte", "truncated", "trailing", "bad_utf8"],
)
def test_not_msgpack(payload: bytes) -> None:
    assert reason_of(payload, AgentForce) == "not_msgpack"


@pytest.mark.parametrize("obj", [[1, 2], 3, "AgentForce", None, 1.5, b"bytes"])
def test_not_a_map(obj: Any) -> None:
    assert reason_of(pack(obj), AgentForce) == "not_a_map"


@pytest.mark.parametrize("v", ["missing", 0, 3, True, "2", 2.0, None])
def test_unknown_version(v: Any) -> None:
    d = as_map(FORCE)
    if v == "missing":
        del d["v"]
    else:
        d["v"] = v
    assert reason_of(pack(d), AgentForce) == "unknown_version"


@pytest.mark.parametrize("t", ["missing", "PlantState", "agentforce", 1, None, b"AgentForce"])
def test_wrong_type(t: Any) -> None:
    d = as_map(FORCE)
    if t == "missing":
        del d["type"]
    else:
        d["type"] = t
    assert reason_of(pack(d), AgentForce) == "wrong_type"


def test_decode_any_rejects_an_unknown_type() -> None:
    d = as_map(FORCE)
    d["type"] = "Bogus"
    with pytest.raises(DecodeError) as info:
        decode_any(pack(d))
    assert info.value.reason == "wrong_type"


REQUIRED = [
    (cls, f.name)
    for cls in MESSAGE_TYPES
    for f in fields(cls)
    if f.default is MISSING and f.default_factory is MISSING
]


@pytest.mark.parametrize(("cls", "name"), REQUIRED, ids=lambda x: getattr(x, "__name__", x))
def test_missing_field(cls: type, name: str) -> None:
    d = as_map(SAMPLES[cls])
    del d[name]
    with pytest.raises(DecodeError) as info:
        decode(pack(d), cls)
    assert info.value.reason == "missing_field"
    assert name in str(info.value)


@pytest.mark.parametrize(
    ("cls", "name", "value"),
    [
        (PlantState, "seq", True),  # bool is not an int
        (PlantState, "seq", 1.0),
        (PlantState, "seq", "1"),
        (PlantState, "t", "0.1"),
        (PlantState, "t", None),
        (PlantState, "t", True),
        (PlantState, "lockstep", 1),
        (PlantState, "e", 1.0),
        (PlantState, "e", {"x": 1.0}),
        (PlantState, "pose", [1.0, "2", 3.0]),
        (PlantState, "velocity", [1.0, None, 3.0]),
        (PlantState, "e_dot", [True, 0.0, 0.0]),
        (AgentForce, "agent_id", 5),
        (AgentForce, "agent_id", b"a1"),
        (AgentForce, "f", "ab"),
        (AgentTelemetry, "phase", None),
        (AgentTelemetry, "ticks", 1.5),
        (PlantEvent, "kind", 3),
        (PlantEvent, "detail", 3),
        (PlantEvent, "data", [1, 2]),
        (PlantEvent, "data", {"nested": [1]}),
        (PlantEvent, "data", {"nested": {"a": 1}}),
        (PlantEvent, "data", {1: 1}),
        (PlantEvent, "data", {"b": b"bytes"}),
        (ForceCommand, "seq", None),
    ],
)
def test_bad_field_type(cls: type, name: str, value: Any) -> None:
    d = as_map(SAMPLES[cls])
    d[name] = value
    assert reason_of(pack(d), cls) == "bad_field_type"


def test_msgpack_extension_types_are_a_bad_field_type() -> None:
    d = as_map(FORCE)
    d["t_agent"] = msgpack.ExtType(5, b"xx")
    assert reason_of(pack(d), AgentForce) == "bad_field_type"


# Every place a float sits in a message, from the codec's own field table: (type, field, index
# of the element in a vector or None, or the key of a float in an event's data).
SCALAR_FLOAT_KINDS = {"float", "duration", "rating"}
VECTOR_KINDS = {"vec2": 2, "vec3": 3}
FLOAT_SLOTS = [
    (cls, name, slot)
    for cls, kinds in _FIELD_KINDS.items()
    for name, kind in kinds
    for slot in (
        [None]
        if kind in SCALAR_FLOAT_KINDS
        else list(range(VECTOR_KINDS[kind]))
        if kind in VECTOR_KINDS
        else ["x"]
        if kind == "data"
        else [("a1", i) for i in range(4)]  # a view force's f and r
        if kind == "forces"
        else []
    )
]
NON_FINITE = [math.nan, math.inf, -math.inf]


def test_the_field_table_gives_every_float_typed_field_a_float_kind() -> None:
    """A float field the table called something else would escape the finiteness rule."""
    expected = {float: SCALAR_FLOAT_KINDS, float | None: {"rating"}, Vec2: {"vec2"}, Vec3: {"vec3"}}
    checked = 0
    for cls in MESSAGE_TYPES:
        hints = get_type_hints(cls)
        for name, kind in _FIELD_KINDS[cls]:
            if hints[name] in expected:
                assert kind in expected[hints[name]], (cls.__name__, name, kind)
                checked += 1
    assert checked == sum(1 for _, _, slot in FLOAT_SLOTS if slot in (None, 0))


def with_float(cls: type, name: str, slot: Any, value: float) -> bytes:
    """The sample of ``cls`` with one float (a field, a vector element, a data entry) replaced."""
    d = as_map(SAMPLES[cls])
    if slot is None:
        d[name] = value
    elif isinstance(slot, int):
        d[name] = [value if i == slot else x for i, x in enumerate(d[name])]
    elif isinstance(slot, tuple):  # (key, index) of a float in a map of arrays
        key, index = slot
        entry = [value if i == index else x for i, x in enumerate(d[name][key])]
        d[name] = {**d[name], key: entry}
    else:
        d[name] = {**d[name], slot: value}
    return pack(d)


@pytest.mark.parametrize("bad", NON_FINITE, ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(
    ("cls", "name", "slot"), FLOAT_SLOTS, ids=lambda x: getattr(x, "__name__", str(x))
)
def test_non_finite_is_rejected_by_each_decoder_on_its_own(
    cls: type, name: str, slot: Any, bad: float
) -> None:
    spec = _SPECS[cls]
    payload = with_float(cls, name, slot, bad)
    with pytest.raises(DecodeError) as info:
        _decode_checked(spec, payload)
    assert info.value.reason == "non_finite", info.value
    assert _decode_fast(spec, payload) is None  # (None too for a type without a fast path)
    assert reason_of(payload, cls) == "non_finite"
    # The same slot with a finite value is accepted by both: the rejection is the value's.
    ok = with_float(cls, name, slot, 0.25)
    assert _decode_checked(spec, ok) is not None
    if spec.wire_decoder is not None:
        assert _decode_fast(spec, ok) == _decode_checked(spec, ok)


def test_every_float_slot_of_a_fast_path_type_is_seen_by_the_fast_path() -> None:
    """The cases above reach the fast path for every type that has one."""
    fast_types = {c for c in MESSAGE_TYPES if _SPECS[c].wire_decoder is not None}
    assert fast_types <= {cls for cls, _, _ in FLOAT_SLOTS}
    assert {(PlantState, "e_dot", 2), (AgentTelemetry, "loop_time_p50_us", None)} <= {
        (c, n, s) for c, n, s in FLOAT_SLOTS
    }


@pytest.mark.parametrize(
    ("forces", "reason"),
    [
        ({"a/1": [1.0, 2.0, 0.2, 0.0, 7]}, "bad_value"),  # not an agent id
        ({1: [1.0, 2.0, 0.2, 0.0, 7]}, "bad_field_type"),  # not a str key
        ({"a1": [1.0, 2.0, 0.2, 0.0]}, "bad_shape"),
        ({"a1": {"f": 1.0}}, "bad_field_type"),
        ({"a1": [1.0, 2.0, 0.2, 0.0, 7.0]}, "bad_field_type"),  # state_seq is an int
        ({"a1": [1.0, "x", 0.2, 0.0, 7]}, "bad_field_type"),
        ([[1.0, 2.0, 0.2, 0.0, 7]], "bad_field_type"),
    ],
)
def test_a_view_force_entry_is_checked_as_the_protocol_says(forces: Any, reason: str) -> None:
    d = as_map(SAMPLES[PlantView])
    d["forces"] = forces
    assert reason_of(pack(d), PlantView) == reason


def test_a_view_force_is_an_array_of_f_r_and_state_seq_and_failsafe_is_minus_one() -> None:
    msg = PlantView(
        3, 0.03, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), {"a1": ViewForce((1, 2), (0, 0), -1)}
    )
    assert as_map(msg)["forces"] == {"a1": [1.0, 2.0, 0.0, 0.0, -1]}
    out = decode(encode(msg), PlantView)
    assert out.forces["a1"] == ViewForce((1.0, 2.0), (0.0, 0.0), -1)
    d = as_map(msg)
    del d["forces"], d["omitted"]  # both optional
    assert decode(pack(d), PlantView) == replace(msg, forces={}, omitted=0)


def test_encode_does_not_judge_but_receivers_reject_nan() -> None:
    payload = encode(replace(FORCE, f=(math.nan, 0.0)))
    assert reason_of(payload, AgentForce) == "non_finite"


@pytest.mark.parametrize(
    ("cls", "name", "value"),
    [
        (AgentForce, "f", [1.0]),
        (AgentHardware, "r", [1.0, 2.0, 3.0]),
        (AgentForce, "f", []),
        (PlantState, "e", [0.0, 0.0]),
        (PlantState, "pose", [0.0, 0.0, 0.0, 0.0]),
        (AgentAttachment, "r_hat", [0.1]),
    ],
)
def test_bad_shape(cls: type, name: str, value: Any) -> None:
    d = as_map(SAMPLES[cls])
    d[name] = value
    assert reason_of(pack(d), cls) == "bad_shape"


@pytest.mark.parametrize(
    ("cls", "name", "value"),
    [
        (AgentForce, "agent_id", ""),
        (AgentForce, "agent_id", "a/b"),
        (AgentForce, "agent_id", "*"),
        (AgentForce, "seq", -1),
        (PlantState, "seq", -5),
        (AgentForce, "dwell", -1e-9),
        (AgentForce, "dwell", -1),
        (AgentTelemetry, "overruns", -1),
        (PlantEvent, "kind", ""),
        (PlantEvent, "agent_id", "x y"),
        (ForceCommand, "agent_id", "a1/../a2"),
        (AgentAttachment, "agent_id", "é"),
    ],
)
def test_bad_value(cls: type, name: str, value: Any) -> None:
    d = as_map(SAMPLES[cls])
    d[name] = value
    assert reason_of(pack(d), cls) == "bad_value"


def test_event_agent_id_may_be_empty() -> None:
    assert decode(encode(PlantEvent("start", 0.0, agent_id="")), PlantEvent).agent_id == ""


def test_decode_of_a_non_message_type_is_a_programming_error() -> None:
    with pytest.raises(TypeError):
        decode(encode(FORCE), dict)  # type: ignore[type-var]


def test_encode_of_a_non_message_or_bad_vector_raises_encode_error() -> None:
    with pytest.raises(EncodeError):
        encode({"v": 1})  # type: ignore[arg-type]
    with pytest.raises(EncodeError):
        encode(replace(FORCE, f=(1.0, 2.0, 3.0)))  # type: ignore[arg-type]
    with pytest.raises(EncodeError):
        encode(replace(FORCE, seq=1.5))  # type: ignore[arg-type]
    with pytest.raises(EncodeError):
        encode(replace(FORCE, agent_id=None))  # type: ignore[arg-type]
    with pytest.raises(EncodeError):
        encode(replace(FORCE, seq=2**64))  # msgpack carries 64-bit integers at most


def test_decode_error_carries_reason_and_detail() -> None:
    err = DecodeError("bad_shape", "f: expected 2 elements, got 3")
    assert err.reason == "bad_shape"
    assert "bad_shape" in str(err) and "got 3" in str(err)


@given(st.binary(max_size=300))
@settings(max_examples=500)
def test_random_bytes_never_raise_anything_but_decode_error(payload: bytes) -> None:
    for cls in MESSAGE_TYPES:
        try:
            decode(payload, cls)
        except DecodeError as exc:
            assert exc.reason in REASONS


JUNK = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**63), 2**64 - 1),  # what msgpack can carry
        st.floats(),
        st.text(),
        st.binary(),
    ),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(), inner)),
    max_leaves=8,
)


@given(MESSAGES, st.data())
@settings(max_examples=300)
def test_tampered_fields_never_raise_anything_but_decode_error(msg: Any, data: Any) -> None:
    d = as_map(msg)
    name = data.draw(st.sampled_from([f.name for f in fields(msg)]))
    d[name] = data.draw(JUNK)
    try:
        out = decode(pack(d), type(msg))
    except DecodeError as exc:
        assert exc.reason in REASONS
    else:
        assert type(out) is type(msg)


# --------------------------------------------------------------------------------------------
# The msgspec fast path accepts exactly what the Python checks accept
# --------------------------------------------------------------------------------------------

# Values a field may be tampered to: every wire type, the edge floats, vectors of every length.
ODD_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(),  # NaN and +-inf included
    st.text(max_size=6),
    st.sampled_from(["", "a1", "a 1", "a1\n", "AgentForce", "PlantState"]),
    st.binary(max_size=4),
    st.lists(st.one_of(st.floats(), st.integers(-5, 5), st.booleans()), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(-5, 5), max_size=2),
)


@settings(max_examples=600, deadline=None)
@given(data=st.data(), msg=MESSAGES)
def test_the_fast_path_and_the_python_checks_agree(data: st.DataObject, msg: Any) -> None:
    spec = _SPECS[type(msg)]
    d = as_map(msg)
    for _ in range(data.draw(st.integers(0, 3), label="edits")):
        key = data.draw(st.sampled_from([*d, "extra"]), label="key")
        if data.draw(st.booleans(), label="delete") and key in d:
            del d[key]
        else:
            d[key] = data.draw(ODD_VALUES, label="value")
    payload = pack(d)
    try:
        expected = _decode_checked(spec, payload)
    except DecodeError:
        expected = None
    fast = _decode_fast(spec, payload)
    if fast is not None:  # whatever the fast path accepts, the Python checks accept the same
        assert fast == expected, d
        assert type(fast) is type(expected)
    out = decode(payload, type(msg)) if expected is not None else None
    assert out == expected
    if expected is None:
        with pytest.raises(DecodeError):
            decode(payload, type(msg))


ODD_CONSTANTS = [
    None, True, False, 0, -1, 2**63, 2**64 - 1, -(2**63), 0.0, -0.0, 1.5, 1e308, -1e308,
    math.nan, math.inf, -math.inf, 5e-324, "", "a1", "a1\n", "\na1", "a 1", "é", "PlantState",
    "AgentForce", b"a1", [], [1.0], [1.0, 2.0], [1.0, 2.0, 3.0], [1, 2, 3], [1.0, math.nan],
    [1.0, 2.0, math.inf], [True, 1.0], ["a", 1.0], [1.0, 2.0, 3.0, 4.0], {"a": 1}, {},
]  # fmt: skip


def _both(payload: bytes, cls: type) -> tuple[Any, Any]:
    """(the fast path alone, the Python checks alone), each a message or None if rejected."""
    spec = _SPECS[cls]
    try:
        checked = _decode_checked(spec, payload)
    except DecodeError:
        checked = None
    return _decode_fast(spec, payload), checked


@pytest.mark.parametrize("cls", [c for c in MESSAGE_TYPES if _SPECS[c].wire_decoder is not None])
def test_the_fast_path_agrees_on_every_field_set_to_every_odd_value(cls: type) -> None:
    """Each decoder called on its own: the fast path accepts only what the Python checks
    accept, as the same message; it accepts every valid sample; where it rejects a payload the
    checks accept (a leniency it lacks), decode still returns the checks' message."""
    base = as_map(SAMPLES[cls])
    assert _both(pack(base), cls) == (SAMPLES[cls], SAMPLES[cls])
    rejected_by_both = 0
    for key in [*base, "extra"]:
        cases = [{**base, key: value} for value in ODD_CONSTANTS]
        cases.append({k: v for k, v in base.items() if k != key})
        for d in cases:
            payload = pack(d)
            fast, checked = _both(payload, cls)
            if fast is not None:
                assert fast == checked, d
            if checked is None:
                rejected_by_both += 1
                assert fast is None, d
            else:
                assert decode(payload, cls) == checked, d
    assert rejected_by_both > len(base)  # the odd values really include invalid ones


def test_every_hot_message_type_has_a_fast_path() -> None:
    for cls in (
        PlantState,
        AgentForce,
        AgentHardware,
        ForceCommand,
        AgentAttachment,
        AgentTelemetry,
    ):
        assert _SPECS[cls].wire_decoder is not None, cls
    assert _SPECS[PlantEvent].wire_decoder is None  # its free-form data has no typed equivalent


# --------------------------------------------------------------------------------------------
# Schema 2: the hardware declaration, the removed mounting point, and the one-rule cases
# --------------------------------------------------------------------------------------------


def v1_force() -> dict[str, Any]:
    """An AgentForce as schema 1 wrote it: v = 1 and the mounting point r in every force."""
    return {"v": 1, "type": "AgentForce", "agent_id": "a1", "seq": 7, "f": [1.5, -2.0],
            "r": [0.3, 0.1], "t_agent": 12.5}  # fmt: skip


def test_a_schema_1_force_is_refused_with_the_reason_named() -> None:
    spec = _SPECS[AgentForce]
    payload = pack(v1_force())
    assert _decode_fast(spec, payload) is None
    with pytest.raises(DecodeError) as info:
        decode(payload, AgentForce)
    assert info.value.reason == "old_version"
    assert "AgentHardware" in info.value.detail and "schema 2" in info.value.detail


def test_r_in_a_schema_2_force_is_refused_not_ignored() -> None:
    d = {**v1_force(), "v": SCHEMA_VERSION}
    payload = pack(d)
    spec = _SPECS[AgentForce]
    assert _decode_fast(spec, payload) is None  # the fast path must not let it through
    with pytest.raises(DecodeError) as info:
        _decode_checked(spec, payload)
    assert info.value.reason == "removed_field"
    del d["r"]
    assert decode(pack(d), AgentForce) == FORCE


def test_the_bytes_of_r_elsewhere_in_a_force_do_not_refuse_it() -> None:
    """0xa1 'r' inside a float goes to the Python checks, which accept the force."""
    f = msgpack.unpackb(b"\xcb\x3f\xa1\x72\x00\x00\x00\x00\x00")  # a float holding a1 72
    msg = replace(FORCE, t_agent=f)
    assert b"\xa1r" in encode(msg)
    assert decode(encode(msg), AgentForce) == msg


def test_hardware_rating_is_positive_or_none_and_may_be_left_out() -> None:
    d = as_map(HARDWARE)
    del d["f_max"]
    assert decode(pack(d), AgentHardware).f_max is None
    d["f_max"] = None
    assert decode(pack(d), AgentHardware).f_max is None
    for bad in (0.0, -1.0, 0):
        d["f_max"] = bad
        assert reason_of(pack(d), AgentHardware) == "bad_value"
        assert _decode_fast(_SPECS[AgentHardware], pack(d)) is None
    d["f_max"] = "3"
    assert reason_of(pack(d), AgentHardware) == "bad_field_type"


@pytest.mark.parametrize("cls", [PlantState, AgentForce, AgentHardware, PlantEvent])
def test_nan_in_an_unknown_field_is_ignored_by_both_decoders(cls: type) -> None:
    """One rule: an unknown entry is ignored whatever it holds, NaN included."""
    d = {**as_map(SAMPLES[cls]), "from_the_future": math.nan, "later": [math.inf, 1.0]}
    payload = pack(d)
    spec = _SPECS[cls]
    assert _decode_checked(spec, payload) == SAMPLES[cls]
    if spec.wire_decoder is not None:
        assert _decode_fast(spec, payload) == SAMPLES[cls]
    assert decode(payload, cls) == SAMPLES[cls]


@pytest.mark.parametrize("key", [7, -1, 1.5, True, None, b"v"])
def test_a_non_string_map_key_makes_the_message_invalid(key: Any) -> None:
    d: dict[Any, Any] = {**as_map(FORCE), key: 1}
    payload = msgpack.packb(d, use_bin_type=True, strict_types=False)
    assert _decode_fast(_SPECS[AgentForce], payload) is None
    assert reason_of(payload, AgentForce) == "bad_field_type"
    d = as_map(SAMPLES[PlantEvent])
    d["data"] = {key: 1}
    assert reason_of(msgpack.packb(d, use_bin_type=True), PlantEvent) == "bad_field_type"


def test_when_several_reasons_apply_the_first_in_the_documented_order_wins() -> None:
    """bus/PROTOCOL.md section 6's order; the fields are checked in the table's order."""
    d = {**v1_force(), "type": "PlantState", "seq": -1}
    assert reason_of(pack(d), AgentForce) == "old_version"  # before wrong_type, bad_value
    d["v"] = SCHEMA_VERSION
    assert reason_of(pack(d), AgentForce) == "wrong_type"  # before removed_field
    d["type"] = "AgentForce"
    assert reason_of(pack(d), AgentForce) == "removed_field"  # before bad_value
    del d["r"]
    d["f"] = [math.nan]  # bad_shape of f, non_finite of it too, after seq's bad_value
    assert reason_of(pack(d), AgentForce) == "bad_value"  # seq comes before f
    d["seq"] = 1
    assert reason_of(pack(d), AgentForce) == "bad_shape"  # the length before the elements


# --------------------------------------------------------------------------------------------
# decode_force_fields: AgentForce as plain values, for a receiver of many forces
# --------------------------------------------------------------------------------------------


def _fields_of(msg: AgentForce) -> tuple[str, int, float, float, float, float]:
    return (msg.agent_id, msg.seq, msg.f[0], msg.f[1], msg.t_agent, msg.dwell)


def test_force_fields_are_decode_s_message_on_every_field_set_to_every_odd_value() -> None:
    """What decode_force_fields accepts, decode accepts with the same values (and types);
    whatever decode rejects, it rejects too, so the caller's fall-back to decode names the
    reason; every valid sample is taken by it."""
    base = as_map(FORCE)
    assert decode_force_fields(pack(base)) == _fields_of(FORCE)
    rejected = 0
    for key in [*base, "extra", "r"]:
        cases = [{**base, key: value} for value in ODD_CONSTANTS]
        cases.append({k: v for k, v in base.items() if k != key})
        for d in cases:
            payload = pack(d)
            fields = decode_force_fields(payload)
            try:
                expected = _fields_of(decode(payload, AgentForce))
            except DecodeError:
                rejected += 1
                assert fields is None, d
                continue
            if fields is not None:
                assert fields == expected, d
                assert [type(v) for v in fields] == [type(v) for v in expected], d
    assert rejected > len(base)


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_force_fields_agree_with_decode_on_tampered_forces(data: st.DataObject) -> None:
    d = as_map(FORCE)
    for _ in range(data.draw(st.integers(0, 3), label="edits")):
        key = data.draw(st.sampled_from([*d, "extra", "r"]), label="key")
        if data.draw(st.booleans(), label="delete") and key in d:
            del d[key]
        else:
            d[key] = data.draw(ODD_VALUES, label="value")
    payload = pack(d)
    # without the key's id, and with it (a valid id, which the tampered one may or may not be)
    for key_id in (None, FORCE.agent_id):
        fields = decode_force_fields(payload, key_id)
        try:
            expected = _fields_of(decode(payload, AgentForce))
        except DecodeError:
            assert fields is None, (d, key_id)
            continue
        assert fields is None or fields == expected, (d, key_id)


def test_force_fields_check_an_agent_id_that_is_not_the_key_s() -> None:
    """The key's id spares the pattern check only for an agent_id equal to it."""
    bad = pack({**as_map(FORCE), "agent_id": "a0/../a1"})
    assert decode_force_fields(bad) is None
    assert decode_force_fields(bad, FORCE.agent_id) is None
    good = pack(as_map(FORCE))
    assert decode_force_fields(good, FORCE.agent_id) == _fields_of(FORCE)
    assert decode_force_fields(good, "another") == _fields_of(FORCE)  # valid all the same


def test_force_fields_refuse_oversized_and_non_msgpack_payloads() -> None:
    assert decode_force_fields(b"\xc1") is None
    assert decode_force_fields(pack({**as_map(FORCE), "pad": "x" * MAX_PAYLOAD_BYTES})) is None
    assert decode_force_fields(encode(STATE)) is None  # another type


# --------------------------------------------------------------------------------------------
# encode_force: AgentForce's bytes without the message object
# --------------------------------------------------------------------------------------------


def _encoded_or_error(make: Any) -> bytes | str:
    try:
        return make()
    except EncodeError:
        return "EncodeError"


class _Index:
    """An int-like that is not an int (operator.index takes it)."""

    def __index__(self) -> int:
        return 7


@pytest.mark.parametrize("field", ["agent_id", "seq", "f", "t_agent", "dwell"])
def test_encode_force_writes_the_bytes_and_raises_the_errors_of_encoding_the_message(field):
    """Every field set to every odd value (and a few numpy and int-like ones): encode_force
    and the field-by-field encoding of the message agree on the bytes or both refuse."""
    base = {"agent_id": "a1", "seq": 3, "f": (0.5, -1.25), "t_agent": 12.5, "dwell": 1e-4}
    odd = [*ODD_CONSTANTS, np.float64(2.5), np.int64(4), _Index(), (np.float32(1.5), 2),
           "x" * MAX_PAYLOAD_BYTES]  # fmt: skip
    refused = 0
    for value in odd:
        kw = {**base, field: value}
        fast = _encoded_or_error(lambda kw=kw: encode_force(**kw))
        slow = _encoded_or_error(lambda kw=kw: _encode_fields(AgentForce(**kw)))
        assert fast == slow, (field, value)
        assert _encoded_or_error(lambda kw=kw: encode(AgentForce(**kw))) == slow
        refused += slow == "EncodeError"
    assert refused > 0  # each field has values that cannot be encoded
