"""How one process joins the Zenoh network: ``BusConfig``, and loopback endpoints for one host.

``BusConfig.to_zenoh`` is the only place in Eciton where Zenoh configuration keys are written;
``BusConfig.apply_runtime`` sets the ``ZENOH_RUNTIME`` environment variable Zenoh reads once per
process. ``bus.session.Bus`` opens a session with it.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from bus.security import Credentials

MODES: tuple[str, ...] = ("peer", "client", "router")

RUNTIME_ENV = "ZENOH_RUNTIME"
RUNTIME_POOLS: tuple[str, ...] = ("rx", "tx", "app", "net", "acc")
RUNTIME_HOST_POOL = "app"  # with runtime_threads set, every other pool is handed over to it
RX_BUFFER_BYTES = 1 << 20  # 16 of Zenoh's 64 kB link receive buffers (see BusConfig)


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
