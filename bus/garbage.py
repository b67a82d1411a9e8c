"""Payloads that a receiver of the wire protocol must refuse, one for each of its checks.

A babbling process (deploy/hostile.py) cycles through ``BABBLE``: malformed bytes, valid
msgpack of the wrong schema, non-finite and out-of-range values, another agent's id on the
babbler's own key, and well-formed messages that the plant's admission refuses (a force from an
id without a token, a force for a live agent from a session other than its claimant's). Each
entry names the key it goes to, and the reason the protocol says the plant counts it under
(bus/PROTOCOL.md section 6 for decode drops, the summary's ``rejections``; section 7,
"Admission", for refused valid messages, the summary's ``rejected``).

This lives in bus/ because it writes msgpack; it knows no process and no session.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack

from bus.keys import RunKeys
from bus.messages import MAX_PAYLOAD_BYTES, SCHEMA_VERSION

HUGE = 1e300  # [N] a finite force no motor has

# Where a babbled message is counted (bus/PROTOCOL.md sections 6 and 7).
DECODE = "rejections"  # dropped by the bus before any handler: the summary's `rejections`
ADMISSION = "rejected"  # valid, refused by the plant: the summary's `rejected`


@dataclass(frozen=True)
class Babble:
    """One kind of bad message: where it goes, what the plant counts it as, and its bytes.

    ``key``: ``"own"`` (the babbler's own id's ``suffix`` key) or ``"victim"`` (a live
    agent's); ``counted_in`` / ``reason``: the summary's table and key; ``payload(own, victim,
    k)`` gives the bytes of the k-th message of this kind.
    """

    name: str
    suffix: str  # force, hardware or telemetry
    key: str  # "own" or "victim"
    counted_in: str
    reason: str
    payload: Callable[[str, str, int], bytes]

    def key_expr(self, keys: RunKeys, own: str, victim: str) -> str:
        agent_id = own if self.key == "own" else victim
        return f"{keys.root}/agent/{agent_id}/{self.suffix}"


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _force(agent_id: str, k: int, **override: Any) -> dict[str, Any]:
    d: dict[str, Any] = {
        "v": SCHEMA_VERSION,
        "type": "AgentForce",
        "agent_id": agent_id,
        "seq": k,
        "f": [0.0, 0.0],
        "t_agent": 0.0,
    }
    d.update(override)
    return d


def _telemetry(agent_id: str, **override: Any) -> dict[str, Any]:
    d: dict[str, Any] = {
        "v": SCHEMA_VERSION,
        "type": "AgentTelemetry",
        "agent_id": agent_id,
        "phase": "babbling",
        "ticks": 0,
        "overruns": 0,
        "failsafe_ticks": 0,
        "saturated_ticks": 0,
        "loop_time_p50_us": 0.0,
        "loop_time_max_us": 0.0,
        "jitter_p99_us": 0.0,
        "r_hat": [0.0, 0.0],
    }
    d.update(override)
    return d


def _garbage(_own: str, _victim: str, k: int) -> bytes:
    # 0xc1 is the one byte msgpack never uses: no prefix of this is a msgpack value
    return b"\xc1" + k.to_bytes(8, "little") + b"\xff\x00garbage"


BABBLE: tuple[Babble, ...] = (
    Babble("garbage_bytes", "force", "own", DECODE, "not_msgpack", _garbage),
    Babble(
        "oversized", "force", "own", DECODE, "oversized",
        lambda own, _v, k: _pack(_force(own, k, pad="x" * (MAX_PAYLOAD_BYTES + 1))),
    ),
    Babble("not_a_map", "force", "own", DECODE, "not_a_map", lambda _o, _v, k: _pack([k, k])),
    Babble("int_key", "hardware", "own", DECODE, "bad_field_type", lambda _o, _v, k: _pack({k: 1})),
    Babble(
        "schema_1", "force", "own", DECODE, "old_version",
        lambda own, _v, k: _pack(_force(own, k, v=1, r=[0.2, 0.0])),
    ),
    Babble(
        "unknown_version", "force", "own", DECODE, "unknown_version",
        lambda own, _v, k: _pack(_force(own, k, v=SCHEMA_VERSION + 97)),
    ),
    Babble(
        "wrong_type", "force", "own", DECODE, "wrong_type",
        lambda own, _v, k: _pack(_force(own, k, type="PlantState")),
    ),
    Babble(
        "missing_field", "force", "own", DECODE, "missing_field",
        lambda own, _v, _k: _pack({"v": SCHEMA_VERSION, "type": "AgentForce", "agent_id": own}),
    ),
    Babble(
        "removed_field", "force", "own", DECODE, "removed_field",
        lambda own, _v, k: _pack(_force(own, k, r=[0.2, 0.0])),
    ),
    Babble(
        "bad_field_type", "force", "own", DECODE, "bad_field_type",
        lambda own, _v, _k: _pack(_force(own, 0, seq="zero")),
    ),
    Babble(
        "nan_force", "force", "own", DECODE, "non_finite",
        lambda own, _v, k: _pack(_force(own, k, f=[math.nan, 0.0])),
    ),
    Babble(
        "inf_force", "force", "own", DECODE, "non_finite",
        lambda own, _v, k: _pack(_force(own, k, f=[0.0, -math.inf])),
    ),
    Babble(
        "three_vector", "force", "own", DECODE, "bad_shape",
        lambda own, _v, k: _pack(_force(own, k, f=[1.0, 0.0, 0.0])),
    ),
    Babble(
        "negative_seq", "force", "own", DECODE, "bad_value",
        lambda own, _v, _k: _pack(_force(own, -1)),
    ),
    Babble(
        "nan_mounting_point", "hardware", "own", DECODE, "non_finite",
        lambda own, _v, _k: _pack(
            {"v": SCHEMA_VERSION, "type": "AgentHardware", "agent_id": own, "r": [math.nan, 0.0]}
        ),
    ),
    Babble(
        "negative_ticks", "telemetry", "own", DECODE, "bad_value",
        lambda own, _v, _k: _pack(_telemetry(own, ticks=-5)),
    ),
    Babble(
        "another_agents_id", "force", "own", DECODE, "key_mismatch",
        lambda _own, victim, k: _pack(_force(victim, k, f=[HUGE, HUGE])),
    ),
    Babble(
        "huge_force", "force", "own", ADMISSION, "no_token",
        lambda own, _v, k: _pack(_force(own, k, f=[HUGE, -HUGE])),
    ),
    Babble(
        "telemetry_without_token", "telemetry", "own", ADMISSION, "no_token",
        lambda own, _v, _k: _pack(_telemetry(own)),
    ),
    # On a live agent's own key, with its id: what only access control keeps out (a secured
    # run's Zenoh drops it before the plant sees it); in a run without, the plant refuses it as
    # coming from a session other than the agent's.
    Babble(
        "victims_key", "force", "victim", ADMISSION, "duplicate_id",
        lambda _own, victim, k: _pack(_force(victim, 1 << 40, f=[HUGE, HUGE], t_agent=float(k))),
    ),
)  # fmt: skip
"""Every kind, in the order a babbler cycles through them."""

BABBLE_KINDS: tuple[str, ...] = tuple(b.name for b in BABBLE)
