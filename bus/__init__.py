"""Eciton's bus: the only package that talks Zenoh and msgpack.

``bus.keys`` names the key expressions of a run, ``bus.messages`` defines the message types and
their strict encoding, ``bus.session`` wraps one Zenoh session (``Bus``), and
``bus.scheduling`` sets a process's real-time priority at boot (the one OS setting every Eciton
process shares besides its session). The wire protocol is documented in ``bus/PROTOCOL.md``.
Nothing here knows any physics.
"""

from bus.keys import RunKeys, validate_agent_id
from bus.messages import (
    MAX_PAYLOAD_BYTES,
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
    ViewForce,
    decode,
    encode,
)
from bus.session import (
    Bus,
    BusClosedError,
    BusConfig,
    BusError,
    Publisher,
    RejectionCounter,
    free_loopback_port,
    loopback_endpoint,
)

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "SCHEMA_VERSION",
    "AgentAttachment",
    "AgentForce",
    "AgentHardware",
    "AgentTelemetry",
    "Bus",
    "BusClosedError",
    "BusConfig",
    "BusError",
    "DecodeError",
    "EncodeError",
    "ForceCommand",
    "PlantEvent",
    "PlantState",
    "PlantView",
    "Publisher",
    "RejectionCounter",
    "RunKeys",
    "ViewForce",
    "decode",
    "encode",
    "free_loopback_port",
    "loopback_endpoint",
    "validate_agent_id",
]
