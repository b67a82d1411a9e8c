"""Tests of bus.session that need no network: BusConfig, endpoints, RejectionCounter."""

from __future__ import annotations

import json
import os
import socket
import threading

import pytest

from bus.session import BusConfig, RejectionCounter, free_loopback_port, loopback_endpoint


def test_defaults_are_hermetic_peer() -> None:
    c = BusConfig()
    assert (c.mode, c.listen, c.connect, c.multicast_scouting, c.lease_ms) == (
        "peer",
        (),
        (),
        False,
        None,
    )


def test_to_zenoh_writes_every_setting() -> None:
    c = BusConfig(
        mode="client",
        connect=("tcp/127.0.0.1:7447",),
        listen=("tcp/127.0.0.1:7448",),
        lease_ms=1000,
    )
    z = c.to_zenoh()
    assert json.loads(z.get_json("mode")) == "client"
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("transport/link/tx/lease")) == 1000


def test_low_latency_transport_is_on_by_default_and_can_be_turned_off() -> None:
    z = BusConfig().to_zenoh()
    assert json.loads(z.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(z.get_json("transport/unicast/qos/enabled")) is False
    z = BusConfig(low_latency=False).to_zenoh()
    assert json.loads(z.get_json("transport/unicast/lowlatency")) is False
    assert json.loads(z.get_json("transport/unicast/qos/enabled")) is True


def test_link_receive_buffers_default_to_a_pool_of_16_and_can_be_left_to_zenoh() -> None:
    z = BusConfig().to_zenoh()
    assert json.loads(z.get_json("transport/link/rx/buffer_size")) == 16 * 65536
    zenoh_default = json.loads(BusConfig(rx_buffer_bytes=None).to_zenoh().get_json(
        "transport/link/rx/buffer_size"))  # fmt: skip
    assert zenoh_default == 65535


def test_stamp_arrivals_turns_zenoh_timestamping_on_or_off_in_every_mode() -> None:
    key = "timestamping/enabled"
    assert json.loads(BusConfig(stamp_arrivals=True).to_zenoh().get_json(key)) == {
        "router": True,
        "peer": True,
        "client": True,
    }
    off = {"router": False, "peer": False, "client": False}  # even a router: Zenoh's default
    assert json.loads(BusConfig().to_zenoh().get_json(key)) == off
    assert json.loads(BusConfig(mode="router").to_zenoh().get_json(key)) == off


def test_empty_listen_is_written_as_listen_nowhere() -> None:
    z = BusConfig().to_zenoh()
    assert json.loads(z.get_json("listen/endpoints")) == []
    assert json.loads(z.get_json("connect/endpoints")) == []


def test_scouting_can_be_turned_on() -> None:
    z = BusConfig(multicast_scouting=True).to_zenoh()
    assert json.loads(z.get_json("scouting/multicast/enabled")) is True


@pytest.mark.parametrize(
    "config",
    [
        BusConfig(),
        BusConfig(mode="router", listen=("tcp/127.0.0.1:7447",)),
        BusConfig(connect=("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"), lease_ms=500),
        BusConfig(low_latency=False),
        BusConfig(stamp_arrivals=True, rx_buffer_bytes=None),
    ],
)
def test_dict_round_trip_through_json(config: BusConfig) -> None:
    d = json.loads(json.dumps(config.to_dict()))
    assert BusConfig.from_dict(d) == config


def test_lists_are_stored_as_tuples() -> None:
    c = BusConfig(listen=["tcp/127.0.0.1:7447"])  # type: ignore[arg-type]
    assert c.listen == ("tcp/127.0.0.1:7447",)
    hash(c)


def test_from_dict_rejects_unknown_keys_and_uses_defaults() -> None:
    with pytest.raises(ValueError, match="unknown"):
        BusConfig.from_dict({"mode": "peer", "lease": 5})
    assert BusConfig.from_dict({}) == BusConfig()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "broker"}, "mode"),
        ({"listen": "tcp/127.0.0.1:7447"}, "not one str"),
        ({"connect": ("127.0.0.1:7447",)}, "endpoint"),
        ({"connect": (7447,)}, "endpoint"),
        ({"lease_ms": 0}, "lease_ms"),
        ({"lease_ms": -5}, "lease_ms"),
        ({"lease_ms": 1.5}, "lease_ms"),
        ({"lease_ms": True}, "lease_ms"),
        ({"multicast_scouting": 1}, "multicast_scouting"),
        ({"stamp_arrivals": 1}, "stamp_arrivals"),
        ({"rx_buffer_bytes": 0}, "rx_buffer_bytes"),
        ({"rx_buffer_bytes": 2.5}, "rx_buffer_bytes"),
    ],
)
def test_invalid_configs_are_rejected(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BusConfig(**kwargs)  # type: ignore[arg-type]


def test_free_loopback_port_can_be_bound() -> None:
    port = free_loopback_port()
    assert 0 < port < 65536
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_loopback_endpoint() -> None:
    assert loopback_endpoint(7447) == "tcp/127.0.0.1:7447"
    for bad in (-1, 70000, "7447", True):
        with pytest.raises(ValueError):
            loopback_endpoint(bad)  # type: ignore[arg-type]


def test_rejection_counter_is_thread_safe() -> None:
    counter = RejectionCounter()
    start = threading.Event()

    def work() -> None:
        start.wait(5.0)
        for _ in range(5000):
            counter.count("non_finite")
            counter.count("bad_shape")

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    start.set()
    for t in threads:
        t.join(10.0)
    assert counter.snapshot() == {"non_finite": 20000, "bad_shape": 20000}
    assert counter.total == 40000
    assert counter.get("bad_shape") == 20000
    assert counter.get("never") == 0
    snap = counter.snapshot()
    snap["x"] = 1
    assert "x" not in counter.snapshot()


def test_runtime_threads_sets_zenoh_runtime_once_and_never_overrides(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    BusConfig(runtime_threads=None).apply_runtime()  # Zenoh's own defaults
    assert "ZENOH_RUNTIME" not in os.environ
    BusConfig().apply_runtime()  # the default: one runtime of one worker
    assert os.environ["ZENOH_RUNTIME"] == (
        "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), "
        "net: (handover: app), acc: (handover: app))"
    )
    monkeypatch.setenv("ZENOH_RUNTIME", "(rx: (worker_threads: 3))")
    BusConfig(runtime_threads=1).apply_runtime()
    assert os.environ["ZENOH_RUNTIME"] == "(rx: (worker_threads: 3))"
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError):
            BusConfig(runtime_threads=bad)  # type: ignore[arg-type]
