"""One Zenoh session, wrapped: configuration, typed publish/subscribe, liveliness, bounded close.

``BusConfig`` is the only place in Eciton where Zenoh configuration keys are written. ``Bus``
owns one session and everything declared on it; subscribers decode strictly on the Zenoh
callback thread and turn every bad message (and every exception of a handler) into a counted,
rate-limited log line, never an exception. Zenoh errors surface as ``BusError`` so that no
other package needs to import zenoh.

Callbacks run on Zenoh-owned threads: keep ``on_message`` / ``on_change`` short (store the
message, set an Event) and do the work in your own loop.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Generic, TypeVar

import zenoh

from bus.keys import agent_id_in_key
from bus.messages import (
    MESSAGE_TYPES,
    AgentAttachment,
    AgentForce,
    AgentTelemetry,
    DecodeError,
    ForceCommand,
    Message,
    PlantEvent,
    PlantState,
    decode,
    encode,
)
from bus.security import Credentials

logger = logging.getLogger(__name__)

M = TypeVar("M", PlantState, AgentForce, AgentTelemetry, PlantEvent, AgentAttachment, ForceCommand)

MODES: tuple[str, ...] = ("peer", "client", "router")

RUNTIME_ENV = "ZENOH_RUNTIME"
RUNTIME_POOLS: tuple[str, ...] = ("rx", "tx", "app", "net", "acc")
RUNTIME_HOST_POOL = "app"  # with runtime_threads set, every other pool is handed over to it
RX_BUFFER_BYTES = 1 << 20  # 16 of Zenoh's 64 kB link receive buffers (see BusConfig)

HANDLER_ERROR = "handler_error"
"""Rejection reason: the user's callback raised."""

KEY_MISMATCH = "key_mismatch"
"""Rejection reason: a message's ``agent_id`` differs from the ``<id>`` chunk of its key."""


class BusError(RuntimeError):
    """A Zenoh operation failed (open, declare, put)."""


class BusClosedError(BusError):
    """The Bus was used after ``close()`` started."""


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


def _endpoints(value: Any, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        raise ValueError(f"{what} must be a sequence of endpoint strings, not one str")
    out = tuple(value)
    for ep in out:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"{what}: {ep!r} is not an endpoint like 'tcp/127.0.0.1:7447'")
    return out


@dataclass(frozen=True)
class BusConfig:
    """How one process joins the Zenoh network.

    ``listen`` and ``connect`` are written to Zenoh as given, so an empty ``listen`` means the
    session listens nowhere (Zenoh's own default would listen on every interface). With
    zenoh 1.10, a peer that listens nowhere is reachable only through the session it
    connects to, and that session (peer or router) does not forward between two such peers;
    it does forward whenever one end is a ``client`` (client-client, client-peer). So if
    agents must reach another connecting party (the centralized coordinator), make one side
    clients, or give each peer a listener such as ``tcp/127.0.0.1:0`` so gossip can mesh them.
    A peer whose ``connect`` endpoint is not up yet opens anyway (after about 0.5 s) and keeps
    retrying; a client fails to open.

    ``connect_timeout_ms`` lets a session keep retrying its ``connect`` endpoints on open for
    that long instead of failing at once (a client's Zenoh default).

    ``lease_ms`` sets ``transport/link/tx/lease``: how long the other side waits for silence on
    this link before it drops it (and withdraws this session's liveliness tokens).

    ``runtime_threads`` runs Zenoh on one runtime with that many worker threads: the rx, tx,
    net and acc pools are handed over to the app pool (Zenoh's ``handover``), through the
    ``ZENOH_RUNTIME`` environment variable, which Zenoh reads once per process, when its first
    session opens: it takes effect only for the first Bus of a process and never overrides a
    ``ZENOH_RUNTIME`` the user set. The default, one worker, suits every Eciton process (each
    handles one message at a time in Python anyway); None keeps Zenoh's defaults (separate
    pools, two rx and two app workers here). Why one runtime: a link's socket is registered
    with the reactor of the pool that opened it (app on the connecting side, acc on the
    listening side), while the task that reads it runs on rx, so with separate pools every
    message received wakes two Zenoh threads, the reactor's and the reader's, before the
    subscriber's. On one runtime the thread that the socket wakes reads it: one Zenoh wake-up
    per message instead of two.

    ``low_latency`` turns on Zenoh's low-latency unicast transport
    (``transport/unicast/lowlatency``, which needs ``transport/unicast/qos/enabled = false``):
    no batching and no priority queues, each message is written to the link as it is put. Our
    messages are small (under 2 kB) and one per key per tick, so batching buys nothing and the
    hop through the batching queue costs a thread wake-up. A session with it and one without
    still connect and exchange messages (zenoh 1.10), so a stock Zenoh tool can join a run.
    Zenoh's low-latency transport does not fragment: one message must fit in one batch (64 kB).

    ``stamp_arrivals`` turns on Zenoh's timestamping (``timestamping/enabled``): this session's
    hybrid logical clock stamps every sample that reaches it without a timestamp, as it arrives
    from the network, before any handler runs. ``Inbox.drain_stamped`` turns the stamps into
    arrival times on the monotonic clock, so a loop that drains once in a while still knows when
    each message came, without a Python thread woken per message (the stamp is taken as the
    sample leaves the transport, before any handler). A
    sample stamped before it got here (its sender or a router on the way stamped it) keeps that
    stamp, another node's clock: ``drain_stamped`` gives no arrival for it. Zenoh routers stamp
    by default; Eciton sessions do so only with ``stamp_arrivals`` (it is written as false for
    every mode otherwise), so a router started by Eciton between the agents and the plant
    leaves the stamping to the plant.

    ``rx_buffer_bytes`` sets ``transport/link/rx/buffer_size``: Zenoh reads each link into
    buffers of the link's batch size (64 kB) drawn from a pool of buffer_size / 64 kB of them,
    and a buffer stays out of the pool while any sample read into it is alive (in a handler, a
    ring channel, a Python object). Zenoh's default, 64 kB, is a pool of one: a second sample in
    flight on a link allocates and zeroes a fresh 64 kB buffer, which is then freed again. The
    plant holds a tick's forces in a ring until its loop reads them, so with many agents it
    would do that for most messages (page faults and memset among its top costs); 1 MiB (16
    buffers, allocated only as needed) avoids it. None keeps Zenoh's default.

    Security (bus/security.py builds the data; Zenoh enforces it):
    ``credentials_file`` is this session's own ``user:password`` (a 0600 file, so no secret
    ever sits in argv or in ``to_dict``), presented to every session it connects to;
    ``users_file`` is the dictionary of ``user:password`` lines a listening session accepts
    (with it, a session without valid credentials cannot connect); ``access_control`` is
    Zenoh's rule set applied on this session's links (``bus.security.access_control``);
    ``tls_root_ca`` is the CA a ``tls/...`` connect endpoint's certificate must chain to, and
    ``tls_certificate`` / ``tls_private_key`` are what a ``tls/...`` listener presents.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    lease_ms: int | None = None
    connect_timeout_ms: int | None = None  # keep retrying `connect` this long on open
    runtime_threads: int | None = 1  # Zenoh on one runtime of this many workers (first Bus only)
    low_latency: bool = True  # Zenoh's low-latency unicast transport (no batching, no QoS)
    stamp_arrivals: bool = False  # Zenoh timestamps every sample that arrives without one
    rx_buffer_bytes: int | None = RX_BUFFER_BYTES  # per link: up to 16 receive buffers reused
    credentials_file: str | None = None  # this session's own user:password (0600 file)
    users_file: str | None = None  # the user:password dictionary a listener accepts
    access_control: Mapping[str, Any] | None = field(default=None, repr=False)  # Zenoh's ACL
    tls_root_ca: str | None = None  # CA that a tls/ connect endpoint's certificate must match
    tls_certificate: str | None = None  # certificate a tls/ listener presents
    tls_private_key: str | None = None  # its private key

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        object.__setattr__(self, "listen", _endpoints(self.listen, "listen"))
        object.__setattr__(self, "connect", _endpoints(self.connect, "connect"))
        if not isinstance(self.low_latency, bool):
            raise ValueError(f"low_latency must be a bool, got {self.low_latency!r}")
        if not isinstance(self.stamp_arrivals, bool):
            raise ValueError(f"stamp_arrivals must be a bool, got {self.stamp_arrivals!r}")
        if not isinstance(self.multicast_scouting, bool):
            raise ValueError(f"multicast_scouting must be a bool, got {self.multicast_scouting!r}")
        lease = self.lease_ms
        if lease is not None and (
            isinstance(lease, bool) or not isinstance(lease, int) or lease <= 0
        ):
            raise ValueError(f"lease_ms must be a positive int or None, got {self.lease_ms!r}")
        rx = self.rx_buffer_bytes
        if rx is not None and (isinstance(rx, bool) or not isinstance(rx, int) or rx <= 0):
            raise ValueError(f"rx_buffer_bytes must be a positive int or None, got {rx!r}")
        threads = self.runtime_threads
        if threads is not None and (
            isinstance(threads, bool) or not isinstance(threads, int) or threads <= 0
        ):
            raise ValueError(f"runtime_threads must be a positive int or None, got {threads!r}")
        self._check_security()

    def _check_security(self) -> None:
        """Refuse a security setting that cannot work, naming the field and what it needs."""
        for name in (
            "credentials_file",
            "users_file",
            "tls_root_ca",
            "tls_certificate",
            "tls_private_key",
        ):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{name}: no such file: {path}")
        if self.credentials_file is not None:
            Credentials.read(self.credentials_file)  # raises with the file's name and why
        if self.access_control is not None:
            object.__setattr__(self, "access_control", json.loads(json.dumps(self.access_control)))
        tls_listen = any(ep.startswith("tls/") for ep in self.listen)
        if tls_listen and (self.tls_certificate is None or self.tls_private_key is None):
            raise ValueError(
                "a tls/ listen endpoint needs tls_certificate and tls_private_key "
                "(the listener's certificate and key)"
            )
        if any(ep.startswith("tls/") for ep in self.connect) and self.tls_root_ca is None:
            raise ValueError(
                "a tls/ connect endpoint needs tls_root_ca (the CA its certificate must match)"
            )

    @property
    def secured(self) -> bool:
        """True if a session connecting to this one must authenticate (a users file is set)."""
        return self.users_file is not None

    def apply_runtime(self) -> None:
        """Set ``ZENOH_RUNTIME`` for ``runtime_threads`` unless it is None or already set.

        Zenoh reads it once per process, when its runtime starts (the first session).
        """
        n = self.runtime_threads
        if n is None or RUNTIME_ENV in os.environ:
            return
        handed_over = [
            f"{pool}: (handover: {RUNTIME_HOST_POOL})"
            for pool in RUNTIME_POOLS
            if pool != RUNTIME_HOST_POOL
        ]
        host = f"{RUNTIME_HOST_POOL}: (worker_threads: {n})"
        os.environ[RUNTIME_ENV] = f"({', '.join([host, *handed_over])})"

    def to_zenoh(self) -> zenoh.Config:
        """The Zenoh configuration; the one place where Zenoh config keys are written."""
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.low_latency:
            conf.insert_json5("transport/unicast/lowlatency", "true")
            conf.insert_json5("transport/unicast/qos/enabled", "false")
        if self.rx_buffer_bytes is not None:
            conf.insert_json5("transport/link/rx/buffer_size", json.dumps(self.rx_buffer_bytes))
        # Written in every case: a Zenoh router stamps by default, and a router between the
        # agents and the plant would then stamp forces with its own clock, on its own arrival.
        stamping = dict.fromkeys(("router", "peer", "client"), self.stamp_arrivals)
        conf.insert_json5("timestamping/enabled", json.dumps(stamping))
        if self.lease_ms is not None:
            conf.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
        if self.connect_timeout_ms is not None:
            # open() retries the connect endpoints (every 50-200 ms) until this timeout, so a
            # client may start before the session it connects to is listening.
            conf.insert_json5("connect/timeout_ms", json.dumps(self.connect_timeout_ms))
            conf.insert_json5(
                "connect/retry",
                json.dumps(
                    {"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 2}
                ),
            )
        self._security_to_zenoh(conf)
        return conf

    def _security_to_zenoh(self, conf: zenoh.Config) -> None:
        usrpwd = "transport/auth/usrpwd"
        if self.credentials_file is not None:
            own = Credentials.read(self.credentials_file)
            conf.insert_json5(f"{usrpwd}/user", json.dumps(own.user))
            conf.insert_json5(f"{usrpwd}/password", json.dumps(own.password))
        if self.users_file is not None:
            conf.insert_json5(f"{usrpwd}/dictionary_file", json.dumps(str(self.users_file)))
        if self.access_control is not None:
            conf.insert_json5("access_control", json.dumps(self.access_control))
        tls = "transport/link/tls"
        for name, key in (
            ("tls_root_ca", "root_ca_certificate"),
            ("tls_certificate", "listen_certificate"),
            ("tls_private_key", "listen_private_key"),
        ):
            value = getattr(self, name)
            if value is not None:
                conf.insert_json5(f"{tls}/{key}", json.dumps(str(value)))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (lists, not tuples), e.g. to hand to a spawned child."""
        return {
            "mode": self.mode,
            "listen": list(self.listen),
            "connect": list(self.connect),
            "multicast_scouting": self.multicast_scouting,
            "lease_ms": self.lease_ms,
            "connect_timeout_ms": self.connect_timeout_ms,
            "runtime_threads": self.runtime_threads,
            "low_latency": self.low_latency,
            "stamp_arrivals": self.stamp_arrivals,
            "rx_buffer_bytes": self.rx_buffer_bytes,
            "credentials_file": self.credentials_file,
            "users_file": self.users_file,
            "access_control": self.access_control,
            "tls_root_ca": self.tls_root_ca,
            "tls_certificate": self.tls_certificate,
            "tls_private_key": self.tls_private_key,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BusConfig:
        """Inverse of ``to_dict``; missing keys take the defaults, unknown keys are an error."""
        known = {
            "mode",
            "listen",
            "connect",
            "multicast_scouting",
            "lease_ms",
            "connect_timeout_ms",
            "runtime_threads",
            "low_latency",
            "stamp_arrivals",
            "rx_buffer_bytes",
            "credentials_file",
            "users_file",
            "access_control",
            "tls_root_ca",
            "tls_certificate",
            "tls_private_key",
        }
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown BusConfig keys: {sorted(unknown)}")
        kwargs = dict(d)
        for k in ("listen", "connect"):
            if k in kwargs:
                kwargs[k] = _endpoints(kwargs[k], k)
        return cls(**kwargs)


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picked it).

    Another process may take it before you bind it; good enough for tests and one-host runs.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    """``tcp/127.0.0.1:<port>``."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port must be an int in 0..65535, got {port!r}")
    return f"tcp/127.0.0.1:{port}"


def enable_zenoh_logging(level: str = "error") -> None:
    """Let Zenoh's own (Rust) logs reach stdout at ``level``, unless RUST_LOG says otherwise."""
    zenoh.init_log_from_env_or(level)


# --------------------------------------------------------------------------------------------
# Rejection accounting
# --------------------------------------------------------------------------------------------


class RejectionCounter:
    """Thread-safe counts of rejected messages by reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def count(self, reason: str) -> int:
        """Add one rejection for ``reason``; returns the new count for that reason."""
        with self._lock:
            n = self._counts.get(reason, 0) + 1
            self._counts[reason] = n
            return n

    def get(self, reason: str) -> int:
        """Current count for ``reason`` (0 if never seen)."""
        with self._lock:
            return self._counts.get(reason, 0)

    def snapshot(self) -> dict[str, int]:
        """A copy of the counts, by reason."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        """Sum over all reasons."""
        with self._lock:
            return sum(self._counts.values())


class TrafficCounter:
    """Thread-safe count of messages and bytes seen by ``Bus.count_traffic``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.messages = 0
        self.bytes = 0

    def add(self, size: int) -> None:
        with self._lock:
            self.messages += 1
            self.bytes += size

    def snapshot(self) -> tuple[int, int]:
        with self._lock:
            return self.messages, self.bytes


@dataclass
class _RateLimitedLog:
    """Logs a warning per reason at most once per ``interval_s``, saying how many it skipped."""

    interval_s: float
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _last: dict[str, float] = field(default_factory=dict)
    _skipped: dict[str, int] = field(default_factory=dict)

    def warn(self, reason: str, msg: str, *args: object, exc_info: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(reason)
            if last is not None and now - last < self.interval_s:
                self._skipped[reason] = self._skipped.get(reason, 0) + 1
                return
            skipped = self._skipped.pop(reason, 0)
            self._last[reason] = now
        if skipped:
            msg += " (%d more %s since the last report)"
            args = (*args, skipped, reason)
        logger.warning(msg, *args, exc_info=exc_info)


# --------------------------------------------------------------------------------------------
# Bus
# --------------------------------------------------------------------------------------------


class Publisher:
    """A declared publisher on one key; ``put`` encodes and publishes a message."""

    def __init__(self, bus: Bus, key: str, zpub: zenoh.Publisher) -> None:
        self._bus = bus
        self._key = key
        self._zpub = zpub

    @property
    def key(self) -> str:
        """The key expression this publisher publishes to."""
        return self._key

    @property
    def matched(self) -> bool:
        """True if at least one subscriber matching this key is known (locally or remotely)."""
        try:
            return bool(self._zpub.matching_status.matching)
        except zenoh.ZError as exc:
            raise self._bus._error("matching_status", exc) from exc

    def put(self, msg: Message) -> None:
        """Encode ``msg`` and publish it (EncodeError if it cannot be encoded)."""
        self.put_raw(encode(msg))

    def put_raw(self, payload: bytes) -> None:
        """Publish ``payload`` as it is."""
        self._bus._check_open()
        try:
            self._zpub.put(payload)
        except zenoh.ZError as exc:
            raise self._bus._error(f"put on {self._key}", exc) from exc

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Block until a matching subscriber is known, at most ``timeout`` s; True if one is.

        Zenoh drops a put for which no subscriber is known yet, so a sender that must not lose
        its first message waits here first. A subscriber in this same session counts too (it is
        Zenoh's matching status): it says nothing of a remote one on a key both match.
        """
        self._bus._check_open()
        matched = threading.Event()

        def on_status(status: zenoh.MatchingStatus) -> None:
            if status.matching:
                matched.set()

        try:
            listener = self._zpub.declare_matching_listener(on_status)
        except zenoh.ZError as exc:
            raise self._bus._error("declare_matching_listener", exc) from exc
        try:
            return self.matched or matched.wait(timeout)
        finally:
            try:
                listener.undeclare()
            except zenoh.ZError:
                logger.debug("matching listener undeclare failed", exc_info=True)


class Latest(Generic[M]):
    """The newest ``msg_type`` message on a key expression, polled with ``take()``.

    Backed by a Zenoh ring channel of one sample (the Zenoh thread only stores the newest
    sample: no Python code runs for it), or with ``stamp_arrival`` by a one-slot callback on
    Zenoh's own thread that also notes the sample's arrival on the monotonic clock
    (``last_arrival``). Either way no Python thread is woken and the polling thread decodes on
    ``take()``. Rejections are counted in the Bus's ``rejections`` as for ``Bus.subscribe``.
    Made by ``Bus.latest``; poll it from one thread.
    """

    def __init__(self, bus: Bus, msg_type: type[M], stamp_arrival: bool) -> None:
        self._bus = bus
        self._msg_type = msg_type
        self._zsub: zenoh.Subscriber[Any] | None = None
        self.stamp_arrival = stamp_arrival
        self.last_arrival: float | None = None
        self._slot_lock = threading.Lock()
        self._slot: tuple[float, zenoh.Sample] | None = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """stamp_arrival: keep the newest sample and its arrival time (Zenoh's thread)."""
        arrived = time.monotonic()
        with self._slot_lock:
            self._slot = (arrived, sample)

    def _newest(self) -> zenoh.Sample | None:
        if not self.stamp_arrival:
            assert self._zsub is not None
            return self._zsub.try_recv()
        with self._slot_lock:
            slot, self._slot = self._slot, None
        if slot is None:
            return None
        self.last_arrival = slot[0]
        return slot[1]

    def take(self) -> M | None:
        """The newest valid message that arrived since the last ``take()``, or None.

        A bad newest sample is counted and logged like ``Bus.subscribe`` does, and gives None;
        so does a closed bus.
        """
        try:
            sample = self._newest()
        except zenoh.ZError:
            if self._bus._closing:
                return None
            raise
        if sample is None:
            return None
        accepted = self._bus._accept(sample, self._msg_type)
        return None if accepted is None else accepted[1]


class Inbox(Generic[M]):
    """Every valid ``msg_type`` message on a key expression since the last ``drain()``, in order.

    Backed by a Zenoh ring channel (no Python code runs on Zenoh's side, no thread is woken;
    beyond ``capacity`` undrained samples the oldest are dropped, never the network thread
    blocked). For state that must be up to date when another message is handled: Zenoh
    delivers one link's messages in order, so what arrived on the link before the message in
    hand is in the inbox, whichever thread runs that message's callback. Made by
    ``Bus.inbox``; drain it from one thread. Rejections are counted as ``Bus.subscribe`` does.
    """

    def __init__(self, bus: Bus, msg_type: type[M]) -> None:
        self._bus = bus
        self._msg_type = msg_type
        self._zsub: zenoh.Subscriber[Any] | None = None
        self.foreign_stamps = 0  # drain_stamped: samples stamped by another node (no arrival)

    def drain(self) -> list[tuple[str, M]]:
        """(key, message) for every valid sample that arrived since the last drain."""
        assert self._zsub is not None
        accept, msg_type = self._bus._accept, self._msg_type
        samples = _pending_samples(self._zsub, self._bus)
        return [m for m in (accept(sample, msg_type) for sample in samples) if m is not None]

    def drain_stamped(self) -> list[tuple[str, M, float | None]]:
        """(key, message, arrival) for every valid sample since the last drain, in order.

        ``arrival`` is when the sample reached this session, on this process's monotonic clock,
        from the Zenoh timestamp this session put on it (``BusConfig.stamp_arrivals``); None for
        a sample without one, or with a stamp from another node (its sender, a router on the
        way: another clock, another place), counted in ``foreign_stamps``. The
        wall-to-monotonic offset is read once per drain.
        """
        assert self._zsub is not None
        accept, msg_type = self._bus._accept, self._msg_type
        samples = _pending_samples(self._zsub, self._bus)
        if not samples:
            return []
        own_id = self._bus.zid
        wall_minus_monotonic = time.time() - time.monotonic()
        out = []
        for sample in samples:
            accepted = accept(sample, msg_type)
            if accepted is None:
                continue
            stamp = sample.timestamp  # a hybrid logical clock time: UNIX epoch, 32.32 bits
            arrival = None
            if stamp is not None:
                if str(stamp.get_id()) == own_id:
                    arrival = stamp.get_time_as_ntp64().as_secs_f64() - wall_minus_monotonic
                else:
                    self.foreign_stamps += 1
            out.append((accepted[0], accepted[1], arrival))
        return out


class LivelinessInbox:
    """Liveliness changes on a key expression since the last ``drain()``, in order, as
    (key, alive). Like ``Inbox`` (a ring channel polled by its owner); made by
    ``Bus.liveliness_inbox``."""

    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._zsub: zenoh.Subscriber[Any] | None = None

    def drain(self) -> list[tuple[str, bool]]:
        assert self._zsub is not None
        return [
            (str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            for sample in _pending_samples(self._zsub, self._bus)
        ]


def _pending_samples(zsub: zenoh.Subscriber[Any], bus: Bus) -> list[zenoh.Sample]:
    """Every sample waiting in a ring-channel subscriber, oldest first (none once closing)."""
    out: list[zenoh.Sample] = []
    while True:
        try:
            sample = zsub.try_recv()
        except zenoh.ZError:
            if bus._closing:
                return out
            raise
        if sample is None:
            return out
        out.append(sample)


def keep_python_thread_state() -> None:
    """Keep the calling thread's Python thread state alive until the process exits.

    A Zenoh network thread is not a Python thread: each time it calls Python, pyo3 takes the GIL
    with ``PyGILState_Ensure`` and gives it back with ``PyGILState_Release``, which creates the
    thread's Python thread state and deletes it again, every message. One extra
    ``PyGILState_Ensure`` on that thread, never released, keeps its thread state: the C API
    allows nested calls, and pyo3's Release then finds the state still in use and only drops
    the GIL, at the end of every callback as before. A Bus is closed before the interpreter
    exits, so no callback comes after finalization clears the kept state. Creating and deleting
    a thread state per message is a measurable share of a small callback's cost; `eciton bench
    callbacks` measures it. Call it with the GIL held, from the thread concerned (``Bus`` does,
    once per thread).
    """
    ctypes.pythonapi.PyGILState_Ensure()


class Bus:
    """One Zenoh session and everything declared on it. Use as a context manager.

    Thread-safe: publish from any thread; callbacks arrive on Zenoh threads.
    """

    def __init__(self, config: BusConfig, *, log_interval_s: float = 5.0) -> None:
        self.config = config
        self.rejections = RejectionCounter()
        self._log = _RateLimitedLog(log_interval_s)
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self._threads_kept: set[int] = set()  # Zenoh threads whose thread state is kept
        self._tokens: dict[str, Any] = {}
        self._closing = False
        self._close_thread: threading.Thread | None = None
        config.apply_runtime()
        try:
            self._session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as exc:
            hint = ""
            if config.credentials_file is not None or config.tls_root_ca is not None:
                hint = (
                    " (a secured listener refuses a session whose credentials or CA are not "
                    f"the run's: check {config.credentials_file or config.tls_root_ca})"
                )
            raise BusError(f"cannot open a Zenoh session with {config}: {exc}{hint}") from exc
        self.zid = str(self._session.zid())  # this session's Zenoh id (its timestamps carry it)

    # -- context manager ---------------------------------------------------------------------

    def __enter__(self) -> Bus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- helpers -----------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """True once ``close()`` has started."""
        return self._closing

    def _check_open(self) -> None:
        if self._closing:
            raise BusClosedError("the bus is closed")

    def _error(self, what: str, exc: Exception) -> BusError:
        if self._closing:
            return BusClosedError(f"{what}: the bus is closed ({exc})")
        return BusError(f"{what}: {exc}")

    def _track(self, obj: Any) -> None:
        with self._lock:
            if self._closing:
                late = True
            else:
                self._declared.append(obj)
                late = False
        if late:
            obj.undeclare()
            raise BusClosedError("the bus was closed during the declaration")

    def _accept(self, sample: zenoh.Sample, msg_type: type[M]) -> tuple[str, M] | None:
        """(key, message) of a sample that is a valid ``msg_type`` put, else None.

        A bad payload is counted under its DecodeError reason, a message whose ``agent_id`` is
        not the ``<id>`` of the per-agent key it came on as ``key_mismatch``; a deletion is
        ignored. The one check behind subscribe, latest and inbox.
        """
        if sample.kind != zenoh.SampleKind.PUT:
            return None
        key = str(sample.key_expr)
        try:
            msg = decode(sample.payload.to_bytes(), msg_type)
        except DecodeError as exc:
            self._reject(exc.reason, key, exc.detail)
            return None
        agent_id = getattr(msg, "agent_id", None)
        key_id = None if agent_id is None else agent_id_in_key(key)
        if key_id is not None and key_id != agent_id:
            self._reject(KEY_MISMATCH, key, f"agent_id {agent_id!r} on {key_id!r}'s key")
            return None
        return key, msg

    def _reject(self, reason: str, key: str, detail: str, *, exc_info: bool = False) -> None:
        n = self.rejections.count(reason)
        self._log.warn(
            reason,
            "rejected message on %s: %s: %s (#%d)",
            key,
            reason,
            detail,
            n,
            exc_info=exc_info,
        )

    # -- publish -----------------------------------------------------------------------------

    def publisher(self, key: str) -> Publisher:
        """Declare a publisher on ``key`` (undeclared by ``close``)."""
        self._check_open()
        try:
            zpub = self._session.declare_publisher(key)
        except zenoh.ZError as exc:
            raise self._error(f"declare_publisher({key!r})", exc) from exc
        self._track(zpub)
        return Publisher(self, key, zpub)

    def put(self, key: str, msg: Message) -> None:
        """Encode ``msg`` and publish it on ``key`` (EncodeError if it cannot be encoded)."""
        self.put_raw(key, encode(msg))

    def put_raw(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` as it is (tests use it to inject malformed data)."""
        self._check_open()
        try:
            self._session.put(key, payload)
        except zenoh.ZError as exc:
            raise self._error(f"put on {key}", exc) from exc

    # -- subscribe ---------------------------------------------------------------------------

    def _handler(
        self, call: Callable[[zenoh.Sample], None], on_zenoh_thread: bool
    ) -> Callable[[zenoh.Sample], None] | zenoh.handlers.Callback:
        """``call`` as a Zenoh handler: on a Python thread Zenoh hands each sample to, or on
        Zenoh's network thread itself (one thread wake-up less per message; that thread is
        blocked while ``call`` runs, so it must be short and never wait on the bus)."""
        if not on_zenoh_thread:
            return call
        kept, get_ident = self._threads_kept, threading.get_ident

        def on_sample(sample: zenoh.Sample) -> None:
            if get_ident() not in kept:
                keep_python_thread_state()
                kept.add(get_ident())
            call(sample)

        return zenoh.handlers.Callback(on_sample, indirect=False)

    def subscribe(
        self,
        key_expr: str,
        msg_type: type[M],
        on_message: Callable[[str, M], None],
        *,
        on_zenoh_thread: bool = False,
    ) -> None:
        """Call ``on_message(key, msg)`` for every valid ``msg_type`` published on ``key_expr``.

        Decoding is strict and happens on the Zenoh callback thread. A bad payload is counted
        in ``rejections`` under its DecodeError reason; a message whose ``agent_id`` is not the
        ``<id>`` of the per-agent key it came on is counted as ``key_mismatch``; an exception
        raised by ``on_message`` is counted as ``handler_error``. All are logged (rate-limited)
        and none is raised.

        ``on_zenoh_thread``: decode and call ``on_message`` on Zenoh's network thread itself
        rather than on the Python thread Zenoh hands each sample to (one thread wake-up less
        per message). That thread reads every link of the session, so ``on_message`` must be
        short and must not put on the bus: a put from Zenoh's worker makes Zenoh hand the
        worker to another thread (a lockstep agent answering from there would wake three
        threads per tick instead of two).
        """
        if msg_type not in MESSAGE_TYPES:
            raise TypeError(f"not an Eciton message type: {msg_type!r}")
        self._check_open()
        accept, reject = self._accept, self._reject

        def on_sample(sample: zenoh.Sample) -> None:
            accepted = accept(sample, msg_type)
            if accepted is None:
                return
            key, msg = accepted
            try:
                on_message(key, msg)
            except BusClosedError:
                if not self._closing:
                    reject(HANDLER_ERROR, key, "handler used a closed bus", exc_info=True)
            except Exception as exc:
                reject(HANDLER_ERROR, key, f"{type(exc).__name__}: {exc}", exc_info=True)

        try:
            sub = self._session.declare_subscriber(
                key_expr, self._handler(on_sample, on_zenoh_thread)
            )
        except zenoh.ZError as exc:
            raise self._error(f"declare_subscriber({key_expr!r})", exc) from exc
        self._track(sub)

    def latest(self, key_expr: str, msg_type: type[M], *, stamp_arrival: bool = False) -> Latest[M]:
        """The newest valid ``msg_type`` published on ``key_expr``, polled with ``.take()``.

        For a fixed-rate loop that only wants the latest value at each tick. Decoding is as
        strict as ``subscribe``'s, and rejections are counted the same way (at ``take()`` time,
        and only for the newest sample: older ones are overwritten unread).

        With ``stamp_arrival`` False, no Python code runs on Zenoh's side (a ring channel of one
        sample): a message costs no GIL hand-off until the loop takes it, but its arrival time
        is unknown. With ``stamp_arrival`` True a two-line callback keeps the newest sample and
        its arrival on the monotonic clock, which ``Latest.last_arrival`` gives after ``take()``.
        """
        if msg_type not in MESSAGE_TYPES:
            raise TypeError(f"not an Eciton message type: {msg_type!r}")
        self._check_open()
        latest = Latest(self, msg_type, stamp_arrival)
        handler = (
            self._handler(latest._on_sample, on_zenoh_thread=True)
            if stamp_arrival
            else zenoh.handlers.RingChannel(1)
        )
        try:
            sub = self._session.declare_subscriber(key_expr, handler)
        except zenoh.ZError as exc:
            raise self._error(f"declare_subscriber({key_expr!r})", exc) from exc
        self._track(sub)
        latest._zsub = sub
        return latest

    def inbox(self, key_expr: str, msg_type: type[M], *, capacity: int = 1024) -> Inbox[M]:
        """Every valid ``msg_type`` published on ``key_expr``, polled in order with ``.drain()``.

        See ``Inbox``: up to ``capacity`` undrained samples are kept (the oldest dropped first).
        """
        if msg_type not in MESSAGE_TYPES:
            raise TypeError(f"not an Eciton message type: {msg_type!r}")
        self._check_open()
        inbox = Inbox(self, msg_type)
        try:
            sub = self._session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(capacity))
        except zenoh.ZError as exc:
            raise self._error(f"declare_subscriber({key_expr!r})", exc) from exc
        self._track(sub)
        inbox._zsub = sub
        return inbox

    def liveliness_inbox(
        self, key_expr: str, *, history: bool = True, capacity: int = 1024
    ) -> LivelinessInbox:
        """Liveliness changes on ``key_expr`` polled in order with ``.drain()`` (see
        ``watch_liveliness`` for ``history``, ``Inbox`` for ``capacity``)."""
        self._check_open()
        inbox = LivelinessInbox(self)
        try:
            sub = self._session.liveliness().declare_subscriber(
                key_expr, zenoh.handlers.RingChannel(capacity), history=history
            )
        except zenoh.ZError as exc:
            raise self._error(f"liveliness subscriber({key_expr!r})", exc) from exc
        self._track(sub)
        inbox._zsub = sub
        return inbox

    def count_traffic(self, key_expr: str) -> TrafficCounter:
        """Count messages and payload bytes published on ``key_expr`` (no decoding).

        For measurements such as messages and bytes per tick on a run's keys.
        """
        self._check_open()
        counter = TrafficCounter()

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                counter.add(len(sample.payload))

        try:
            sub = self._session.declare_subscriber(key_expr, on_sample)
        except zenoh.ZError as exc:
            raise self._error(f"declare_subscriber({key_expr!r})", exc) from exc
        self._track(sub)
        return counter

    # -- liveliness --------------------------------------------------------------------------

    def declare_token(self, key: str) -> None:
        """Declare a liveliness token on ``key``; it lives until ``withdraw_token`` or ``close``."""
        self._check_open()
        with self._lock:
            if key in self._tokens:
                raise ValueError(f"a token is already declared on {key!r}")
        try:
            token = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise self._error(f"declare_token({key!r})", exc) from exc
        with self._lock:
            if not self._closing:
                self._tokens[key] = token
                return
        token.undeclare()
        raise BusClosedError("the bus was closed during the declaration")

    def withdraw_token(self, key: str) -> bool:
        """Undeclare the token on ``key``; False if there was none."""
        with self._lock:
            token = self._tokens.pop(key, None)
        if token is None:
            return False
        try:
            token.undeclare()
        except zenoh.ZError as exc:
            raise self._error(f"undeclare token {key!r}", exc) from exc
        return True

    def watch_liveliness(
        self,
        key_expr: str,
        on_change: Callable[[str, bool], None],
        history: bool = True,
    ) -> None:
        """Call ``on_change(key, True)`` when a token on ``key_expr`` appears and
        ``on_change(key, False)`` when it is withdrawn (undeclared, session closed, or its link
        lost). With ``history``, tokens already present are reported as appearing.
        An exception of ``on_change`` is counted as ``handler_error`` and logged.
        """
        self._check_open()
        reject = self._reject

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                on_change(key, sample.kind == zenoh.SampleKind.PUT)
            except Exception as exc:
                reject(HANDLER_ERROR, key, f"{type(exc).__name__}: {exc}", exc_info=True)

        try:
            sub = self._session.liveliness().declare_subscriber(
                key_expr, on_sample, history=history
            )
        except zenoh.ZError as exc:
            raise self._error(f"liveliness subscriber({key_expr!r})", exc) from exc
        self._track(sub)

    def wait_for_liveliness(self, key_expr: str, timeout: float) -> bool:
        """Block until a token on ``key_expr`` is alive, at most ``timeout`` s; True if one is."""
        self._check_open()
        seen = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                seen.set()

        try:
            sub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        except zenoh.ZError as exc:
            raise self._error(f"liveliness subscriber({key_expr!r})", exc) from exc
        try:
            return seen.wait(timeout)
        finally:
            try:
                sub.undeclare()
            except zenoh.ZError:
                logger.debug("liveliness subscriber undeclare failed", exc_info=True)

    # -- close -------------------------------------------------------------------------------

    def _teardown(self, declared: list[Any]) -> None:
        for obj in reversed(declared):
            try:
                obj.undeclare()
            except Exception:
                logger.debug("undeclare failed during close", exc_info=True)
        try:
            self._session.close()
        except Exception:
            logger.warning("zenoh session close failed", exc_info=True)

    def close(self, timeout: float = 2.0) -> bool:
        """Undeclare every token, subscriber and publisher, then close the session.

        The teardown runs in a daemon thread; this waits for it at most ``timeout`` s and
        returns True if it finished. Idempotent: a later call waits for the same teardown.
        """
        with self._lock:
            if self._close_thread is None:
                self._closing = True
                declared = self._declared + list(self._tokens.values())
                self._declared = []
                self._tokens = {}
                self._close_thread = threading.Thread(
                    target=self._teardown, args=(declared,), name="bus-close", daemon=True
                )
                self._close_thread.start()
            thread = self._close_thread
        thread.join(timeout)
        if thread.is_alive():
            logger.warning("zenoh session did not close within %.1f s", timeout)
            return False
        return True
