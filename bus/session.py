"""One Zenoh session, wrapped: typed publish/subscribe, liveliness, bounded close.

``BusConfig`` (bus/config.py) is the only place in Eciton where Zenoh configuration keys are
written; the counters are in bus/counters.py; both are re-exported here. ``Bus`` owns one
session and everything declared on it; subscribers decode strictly on the Zenoh callback thread
and turn every bad message (and every exception of a handler) into a counted, rate-limited log
line, never an exception. Zenoh errors surface as ``BusError`` so that no other package needs
to import zenoh.

Callbacks run on Zenoh-owned threads: keep ``on_message`` / ``on_change`` short (store the
message, set an Event) and do the work in your own loop.

Over 400 lines for a reason: ``Publisher``, ``Latest``, ``Inbox`` and ``LivelinessInbox`` are
made by ``Bus`` and use its private strict-accept, reject and closing state; they stay beside it
so that state has one home.
"""

from __future__ import annotations

import ctypes
import logging
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Generic, TypeVar

import zenoh

from bus.config import (
    MODES,
    RUNTIME_ENV,
    RUNTIME_HOST_POOL,
    RUNTIME_POOLS,
    RX_BUFFER_BYTES,
    BusConfig,
    free_loopback_port,
    loopback_endpoint,
)
from bus.counters import RateLimitedLog, RejectionCounter, TrafficCounter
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
    decode_force_fields,
    encode,
)

__all__ = [
    "HANDLER_ERROR",
    "INVALID_SENDER",
    "KEY_MISMATCH",
    "MODES",
    "RUNTIME_ENV",
    "RUNTIME_HOST_POOL",
    "RUNTIME_POOLS",
    "RX_BUFFER_BYTES",
    "UNNAMED_SENDER",
    "Bus",
    "BusClosedError",
    "BusConfig",
    "BusError",
    "ForceReader",
    "ForceRow",
    "Inbox",
    "Latest",
    "LivelinessInbox",
    "Publisher",
    "RejectionCounter",
    "TrafficCounter",
    "enable_zenoh_logging",
    "free_loopback_port",
    "keep_python_thread_state",
    "loopback_endpoint",
    "sender_of",
]

logger = logging.getLogger(__name__)

M = TypeVar("M", PlantState, AgentForce, AgentTelemetry, PlantEvent, AgentAttachment, ForceCommand)

HANDLER_ERROR = "handler_error"
"""Rejection reason: the user's callback raised."""

KEY_MISMATCH = "key_mismatch"
"""Rejection reason: a message's ``agent_id`` differs from the ``<id>`` chunk of its key."""

UNNAMED_SENDER = ""
"""The sender of a sample that carries no session id (bus/PROTOCOL.md section 7, "Identity")."""

INVALID_SENDER = "?"
"""The sender of a sample whose attachment is not a session id: never any session's own."""

MAX_SENDER_CHARS = 64  # a Zenoh id is at most 32 hex digits

MEMO_ENTRIES = 65536  # ForceReader: keys and senders whose reading is kept, at most
FORCE_BATCH_CAPACITY = 4096  # subscribe_force_batches: samples its FIFO channel holds
DRAIN_JOIN_TIMEOUT = 1.0  # [s] close(): wait for a drain thread's last call at most this long
_UNSEEN = object()
_PUT = zenoh.SampleKind.PUT

ForceRow = tuple[str, int, float, float, float, float | None, str]
"""One force as ``Inbox.drain_forces`` gives it: (agent_id, seq, f_x, f_y, dwell, arrival,
sender), each as ``drain_stamped``'s message, arrival and sender would give it."""


def sender_of(sample: zenoh.Sample) -> str:
    """The session id a sample's sender put in its attachment (``UNNAMED_SENDER`` if none).

    Every Bus attaches its own session id to what it puts on a per-agent key, so the plant can
    tell two sessions that claim one agent id apart. An attachment that is not a short ASCII
    string gives ``INVALID_SENDER``.
    """
    attachment = sample.attachment
    if attachment is None:
        return UNNAMED_SENDER
    return _sender_in(attachment.to_bytes())


def _sender_in(raw: bytes) -> str:
    """The session id an attachment's bytes name (``INVALID_SENDER`` if they name none)."""
    if not raw or len(raw) > MAX_SENDER_CHARS or not raw.isascii() or not raw.isalnum():
        return INVALID_SENDER
    return raw.decode("ascii")


class BusError(RuntimeError):
    """A Zenoh operation failed (open, declare, put)."""


class BusClosedError(BusError):
    """The Bus was used after ``close()`` started."""


def enable_zenoh_logging(level: str = "error") -> None:
    """Let Zenoh's own (Rust) logs reach stdout at ``level``, unless RUST_LOG says otherwise."""
    zenoh.init_log_from_env_or(level)


# --------------------------------------------------------------------------------------------
# Bus
# --------------------------------------------------------------------------------------------


class Publisher:
    """A declared publisher on one key; ``put`` encodes and publishes a message."""

    def __init__(self, bus: Bus, key: str, zpub: zenoh.Publisher) -> None:
        self._bus = bus
        self._key = key
        self._zpub = zpub
        self._attachment = bus._attachment_for(key)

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
            self._zpub.put(payload, attachment=self._attachment)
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
        self._reader = ForceReader(bus)  # drain_forces

    def drain(self) -> list[tuple[str, M]]:
        """(key, message) for every valid sample that arrived since the last drain."""
        assert self._zsub is not None
        accept, msg_type = self._bus._accept, self._msg_type
        samples = _pending_samples(self._zsub, self._bus)
        return [m for m in (accept(sample, msg_type) for sample in samples) if m is not None]

    def drain_stamped(self) -> list[tuple[str, M, float | None, str]]:
        """(key, message, arrival, sender) for every valid sample since the last drain, in order.

        ``arrival`` is when the sample reached this session, on this process's monotonic clock,
        from the Zenoh timestamp this session put on it (``BusConfig.stamp_arrivals``); None for
        a sample without one, or with a stamp from another node (its sender, a router on the
        way: another clock, another place), counted in ``foreign_stamps``. The
        wall-to-monotonic offset is read once per drain. ``sender`` is ``sender_of(sample)``.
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
            out.append((accepted[0], accepted[1], arrival, sender_of(sample)))
        return out

    def drain_forces(self) -> list[ForceRow]:
        """``drain_stamped`` for an AgentForce inbox, as plain values: one ForceRow
        (agent_id, seq, f_x, f_y, dwell, arrival, sender) per valid sample, the same samples in
        the same order, with the same arrivals and senders and the same rejections counted
        (read by a ForceReader: no message object per force).
        """
        assert self._zsub is not None
        if self._msg_type is not AgentForce:
            raise TypeError(f"drain_forces drains AgentForce, this inbox {self._msg_type!r}")
        samples = _pending_samples(self._zsub, self._bus)
        if not samples:
            return []
        reader = self._reader
        reader.stamps_from(time.time() - time.monotonic())  # read once per drain
        foreign = reader.foreign_stamps
        out = [row for row in map(reader.read, samples) if row is not None]
        self.foreign_stamps += reader.foreign_stamps - foreign
        return out


class ForceReader:
    """Reads AgentForce samples as plain values (ForceRow), for receivers of many forces.

    A sample the msgspec fast path accepts (bus.messages.decode_force_fields) whose agent id
    is its key's is taken as it is; any other goes through the Bus's one strict check, which
    rejects it by reason or accepts it: the same verdicts, values and counts as decoding each
    into an AgentForce. The key -> agent id and attachment -> sender readings are kept, at
    most MEMO_ENTRIES each (a sender that invents keys or ids finds the memo full, not the
    reader's memory). ``read`` gives the arrival from this session's stamp, on the monotonic
    clock with the offset of the last ``stamps_from`` (None without one, and for a stamp put
    on by another node, counted in ``foreign_stamps``).
    """

    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._key_ids: dict[str, str | None] = {}  # key -> agent_id_in_key(key)
        self._senders: dict[bytes, str] = {}  # attachment -> the sender it names
        self._wall_minus_monotonic: float | None = None
        self.foreign_stamps = 0

    def stamps_from(self, wall_minus_monotonic: float | None) -> None:
        """Turn stamps into arrivals with this offset (None: give no arrivals)."""
        self._wall_minus_monotonic = wall_minus_monotonic

    def read(self, sample: zenoh.Sample) -> ForceRow | None:
        """The sample's ForceRow, or None for a deletion or a rejected sample (counted)."""
        if sample.kind != _PUT:
            return None
        key = str(sample.key_expr)
        key_ids = self._key_ids
        key_id = key_ids.get(key, _UNSEEN)
        if key_id is _UNSEEN:
            key_id = agent_id_in_key(key)
            if len(key_ids) < MEMO_ENTRIES:
                key_ids[key] = key_id
        fields = decode_force_fields(sample.payload.to_bytes(), key_id)
        if fields is None or (key_id is not None and key_id != fields[0]):
            accepted = self._bus._accept(sample, AgentForce)  # decides, counts a rejection
            if accepted is None:
                return None
            m = accepted[1]
            agent_id, seq, (fx, fy), dwell = m.agent_id, m.seq, m.f, m.dwell
        else:
            agent_id, seq, fx, fy, _t_agent, dwell = fields
        arrival = None
        offset = self._wall_minus_monotonic
        if offset is not None:
            stamp = sample.timestamp  # a hybrid logical clock time: UNIX epoch, 32.32 bits
            if stamp is not None:
                if str(stamp.get_id()) == self._bus.zid:
                    arrival = stamp.get_time_as_ntp64().as_secs_f64() - offset
                else:
                    self.foreign_stamps += 1
        attachment = sample.attachment
        if attachment is None:
            sender = UNNAMED_SENDER
        else:
            raw = attachment.to_bytes()
            senders = self._senders
            sender = senders.get(raw)
            if sender is None:
                sender = _sender_in(raw)
                if len(senders) < MEMO_ENTRIES:
                    senders[raw] = sender
        return agent_id, seq, fx, fy, dwell, arrival, sender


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
        self._log = RateLimitedLog(log_interval_s, logger)
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self._drains: list[threading.Thread] = []  # subscribe_force_batches' threads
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
        self._identity = self.zid.encode("ascii")  # attached to puts on per-agent keys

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

    @property
    def subscribed_key_exprs(self) -> list[str]:
        """The key expressions this session subscribes to (message and liveliness
        subscriptions, in the order declared)."""
        with self._lock:
            declared = list(self._declared)
        return [str(obj.key_expr) for obj in declared if isinstance(obj, zenoh.Subscriber)]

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

    def _attachment_for(self, key: str) -> bytes | None:
        """This session's id for a put on a per-agent key (its sender, bus/PROTOCOL.md
        section 7, "Identity"); None for any other key."""
        return self._identity if agent_id_in_key(key) is not None else None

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

    def put_raw(self, key: str, payload: bytes, *, attachment: bytes | None | str = "own") -> None:
        """Publish ``payload`` on ``key`` as it is (tests and deploy/hostile.py use it to inject
        malformed data). ``attachment``: ``"own"`` attaches this session's id as ``put`` does;
        bytes or None put that attachment instead (a forged or a missing sender)."""
        self._check_open()
        if attachment == "own":
            attachment = self._attachment_for(key)
        try:
            self._session.put(key, payload, attachment=attachment)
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
        on_message: Callable[[str, M], None] | Callable[[str, M, str], None],
        *,
        on_zenoh_thread: bool = False,
        with_sender: bool = False,
    ) -> None:
        """Call ``on_message(key, msg)`` for every valid ``msg_type`` published on ``key_expr``
        (``on_message(key, msg, sender)`` with ``with_sender``: ``sender_of`` the sample).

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
                if with_sender:
                    on_message(key, msg, sender_of(sample))  # type: ignore[call-arg]
                else:
                    on_message(key, msg)  # type: ignore[call-arg]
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

    def subscribe_forces(self, key_expr: str, on_force: Callable[[ForceRow], None]) -> None:
        """``subscribe`` for AgentForce with ``with_sender``, as plain values: ``on_force(row)``
        with the ForceRow (agent_id, seq, f_x, f_y, dwell, None, sender) of every valid force
        on ``key_expr`` (read by a ForceReader: no message object per force; the arrival is
        None, the receiver knows when it is called). Rejections and handler errors are counted
        as ``subscribe`` counts them."""
        self._check_open()
        read, reject = ForceReader(self).read, self._reject

        def on_sample(sample: zenoh.Sample) -> None:
            row = read(sample)
            if row is None:
                return
            try:
                on_force(row)
            except BusClosedError:
                if not self._closing:
                    reject(HANDLER_ERROR, str(sample.key_expr), "handler used a closed bus",
                           exc_info=True)  # fmt: skip
            except Exception as exc:
                reject(HANDLER_ERROR, str(sample.key_expr), f"{type(exc).__name__}: {exc}",
                       exc_info=True)  # fmt: skip

        try:
            sub = self._session.declare_subscriber(key_expr, on_sample)
        except zenoh.ZError as exc:
            raise self._error(f"declare_subscriber({key_expr!r})", exc) from exc
        self._track(sub)

    def subscribe_force_batches(
        self,
        key_expr: str,
        on_forces: Callable[[list[ForceRow]], None],
        *,
        capacity: int = FORCE_BATCH_CAPACITY,
    ) -> None:
        """``subscribe_forces``, with the forces that arrived together handed over as one list:
        ``on_forces(rows)`` on a thread of this Bus's own, which waits on a Zenoh FIFO channel
        (no Python runs on Zenoh's side) and takes every sample waiting there at once, so a
        receiver of a burst of hundreds of forces makes one call, not hundreds. The same rows
        (arrival None), rejections and handler-error counts as ``subscribe_forces``. The
        channel holds ``capacity`` samples; beyond that Zenoh waits for room (its receive
        side slows down, nothing is dropped). The thread ends when the Bus closes."""
        self._check_open()
        read, reject = ForceReader(self).read, self._reject
        try:
            sub = self._session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity))
        except zenoh.ZError as exc:
            raise self._error(f"declare_subscriber({key_expr!r})", exc) from exc
        self._track(sub)
        channel = sub.handler  # recv() on the handler: the subscriber stays free to undeclare

        def drain() -> None:
            while True:
                try:
                    samples = [channel.recv()]  # blocks without the GIL
                    while (sample := channel.try_recv()) is not None:
                        samples.append(sample)
                except zenoh.ZError:
                    return  # undeclared: the channel is empty and closed
                rows = [row for row in map(read, samples) if row is not None]
                if not rows:
                    continue
                try:
                    on_forces(rows)
                except BusClosedError:
                    if not self._closing:
                        reject(HANDLER_ERROR, key_expr, "handler used a closed bus", exc_info=True)
                except Exception as exc:
                    reject(HANDLER_ERROR, key_expr, f"{type(exc).__name__}: {exc}", exc_info=True)

        thread = threading.Thread(target=drain, name=f"bus-forces {key_expr}", daemon=True)
        with self._lock:
            self._drains.append(thread)
        thread.start()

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
        with self._lock:
            drains, self._drains = self._drains, []
        for thread in drains:  # each ends once its channel is closed, after its last call
            if thread is not threading.current_thread():
                thread.join(DRAIN_JOIN_TIMEOUT)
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
