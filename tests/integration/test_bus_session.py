"""Integration tests of bus.session: real Zenoh sessions in this process, over 127.0.0.1 only.

One Bus listens on a free loopback port (the plant's side), another connects to it (an agent's
side); multicast scouting is off. Every wait is on an Event or Condition with a timeout.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

import msgpack
import pytest

from bus.keys import RunKeys
from bus.messages import (
    MAX_PAYLOAD_BYTES,
    REASONS,
    AgentForce,
    PlantEvent,
    PlantState,
    encode,
)
from bus.session import (
    HANDLER_ERROR,
    KEY_MISMATCH,
    RUNTIME_POOLS,
    Bus,
    BusClosedError,
    BusConfig,
    BusError,
    Latest,
    free_loopback_port,
    loopback_endpoint,
)

pytestmark = pytest.mark.timeout(60)

log = logging.getLogger(__name__)

T = TypeVar("T")
M = TypeVar("M", PlantState, AgentForce)
WAIT = 10.0  # generous: a VM stall is not a failure; a lost message is
K = RunKeys("itest")


class Inbox(Generic[T]):
    """Items appended from callback threads; ``wait_for`` blocks on a Condition with a timeout."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._items: list[T] = []

    def put(self, item: T) -> None:
        with self._cond:
            self._items.append(item)
            self._cond.notify_all()

    def wait_for(self, pred: Callable[[list[T]], bool], timeout: float = WAIT) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: pred(self._items), timeout)

    @property
    def items(self) -> list[T]:
        with self._cond:
            return list(self._items)


def state(seq: int) -> PlantState:
    return PlantState(seq, seq * 0.01, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), (1.0, 2.0, 0.5), (0, 0, 0))


def force(seq: int, agent_id: str = "a1") -> AgentForce:
    return AgentForce(agent_id, seq, (1.0, -2.0), 0.5)


def close_threads_alive() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name == "bus-close" and t.is_alive()]


@pytest.fixture
def endpoint() -> str:
    return loopback_endpoint(free_loopback_port())


@pytest.fixture
def open_buses() -> Iterator[Callable[[BusConfig], Bus]]:
    """Factory of Bus instances that are always closed (in reverse order) and checked."""
    buses: list[Bus] = []

    def make(config: BusConfig) -> Bus:
        bus = Bus(config)
        buses.append(bus)
        return bus

    yield make
    results = [bus.close(5.0) for bus in reversed(buses)]
    assert all(results), "a Bus did not close within 5 s"
    assert close_threads_alive() == []


@pytest.fixture
def pair(endpoint: str, open_buses: Callable[[BusConfig], Bus]) -> tuple[Bus, Bus]:
    """(plant-side Bus listening on loopback, agent-side Bus connected to it)."""
    plant = open_buses(BusConfig(listen=(endpoint,)))
    agent = open_buses(BusConfig(connect=(endpoint,), lease_ms=1000))
    return plant, agent


# --------------------------------------------------------------------------------------------
# Publish / subscribe
# --------------------------------------------------------------------------------------------


def test_round_trip_plant_agent_plant(pair: tuple[Bus, Bus]) -> None:
    plant, agent = pair
    forces: Inbox[tuple[str, AgentForce]] = Inbox()
    got = threading.Event()

    def on_force(key: str, msg: AgentForce) -> None:
        forces.put((key, msg))
        got.set()

    plant.subscribe(K.all_forces, AgentForce, on_force)
    force_pub = agent.publisher(K.force("a1"))

    def on_state(_key: str, s: PlantState) -> None:
        force_pub.put(force(s.seq))

    agent.subscribe(K.state, PlantState, on_state)
    state_pub = plant.publisher(K.state)
    assert state_pub.wait_for_subscribers(WAIT)
    assert force_pub.wait_for_subscribers(WAIT)
    assert state_pub.matched and force_pub.matched

    rtts_us: list[float] = []
    for seq in range(300):
        got.clear()
        t0 = time.perf_counter()
        state_pub.put(state(seq))
        assert got.wait(WAIT), f"no force for seq {seq}"
        rtts_us.append((time.perf_counter() - t0) * 1e6)
    received = forces.items
    assert [m.seq for _, m in received] == list(range(300))
    assert all(key == K.force("a1") for key, _ in received)
    assert received[-1][1] == force(299)
    assert plant.rejections.total == 0 and agent.rejections.total == 0
    log.info("round trip plant->agent->plant: median %.0f us", statistics.median(rtts_us))


def test_bus_put_and_publisher_put_both_deliver(pair: tuple[Bus, Bus]) -> None:
    plant, agent = pair
    events: Inbox[PlantEvent] = Inbox()
    agent.subscribe(K.events, PlantEvent, lambda _k, m: events.put(m))
    pub = plant.publisher(K.events)
    assert pub.wait_for_subscribers(WAIT)
    pub.put(PlantEvent("start", 0.0))
    plant.put(K.events, PlantEvent("join", 0.1, "a1", data={"n": 1}))
    pub.put_raw(encode(PlantEvent("end", 0.2)))
    assert events.wait_for(lambda xs: len(xs) == 3)
    assert [e.kind for e in events.items] == ["start", "join", "end"]
    assert events.items[1].data == {"n": 1}


def test_a_put_on_an_agent_key_names_its_session_and_a_forged_name_is_told_apart(
    pair: tuple[Bus, Bus],
) -> None:
    """Every put on a per-agent key carries its session's Zenoh id (the sender the plant tells
    two claimants of one id apart by); a put without one is unnamed, a malformed one invalid."""
    plant, agent = pair
    got: Inbox[tuple[int, str]] = Inbox()
    plant.subscribe(
        K.all_forces, AgentForce, lambda _k, m, s: got.put((m.seq, s)), with_sender=True
    )
    events: Inbox[str] = Inbox()
    agent.subscribe(K.events, PlantEvent, lambda _k, _m, s: events.put(s), with_sender=True)
    pub = agent.publisher(K.force("a1"))
    assert pub.wait_for_subscribers(WAIT)
    pub.put(force(0))
    agent.put(K.force("a1"), force(1))
    agent.put_raw(K.force("a1"), encode(force(2)), attachment=None)
    agent.put_raw(K.force("a1"), encode(force(3)), attachment=b"0123abcd")
    agent.put_raw(K.force("a1"), encode(force(4)), attachment=b"not/an id")
    agent.put_raw(K.force("a1"), encode(force(5)), attachment=b"9" * 65)
    assert got.wait_for(lambda xs: len(xs) == 6)
    assert got.items == [
        (0, agent.zid), (1, agent.zid), (2, ""), (3, "0123abcd"), (4, "?"), (5, "?"),
    ]  # fmt: skip
    assert len(agent.zid) >= 16 and agent.zid != plant.zid
    ev_pub = plant.publisher(K.events)
    assert ev_pub.wait_for_subscribers(WAIT)
    ev_pub.put(PlantEvent("start", 0.0))  # not a per-agent key: nothing attached
    assert events.wait_for(lambda xs: len(xs) == 1)
    assert events.items == [""]


def _take_within(latest: Latest[M], timeout: float = WAIT) -> M | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = latest.take()
        if msg is not None:
            return msg
        time.sleep(0.005)
    return None


@pytest.mark.parametrize("stamp_arrival", [False, True])
def test_latest_keeps_only_the_newest_and_counts_a_bad_one(
    pair: tuple[Bus, Bus], stamp_arrival: bool
) -> None:
    plant, agent = pair
    latest = agent.latest(K.state, PlantState, stamp_arrival=stamp_arrival)
    assert latest.take() is None
    pub = plant.publisher(K.state)
    assert pub.wait_for_subscribers(WAIT)
    sent = time.monotonic()
    pub.put(state(0))
    assert _take_within(latest) == state(0)
    if stamp_arrival:
        assert latest.last_arrival is not None
        assert sent <= latest.last_arrival <= time.monotonic()
    else:
        assert latest.last_arrival is None
    # A second subscriber on the same key says when state 5 is in (no sleep): by then the
    # Latest has had 1..5 too, and kept only the newest.
    seen: Inbox[int] = Inbox()
    agent.subscribe(K.state, PlantState, lambda _key, m: seen.put(m.seq))
    assert pub.wait_for_subscribers(WAIT)
    for seq in range(1, 6):
        pub.put(state(seq))
    assert seen.wait_for(lambda seqs: 5 in seqs)
    taken = []
    deadline = time.monotonic() + WAIT  # the slot may be filled a hair after the callback ran
    while state(5) not in taken and time.monotonic() < deadline:
        msg = latest.take()
        if msg is not None:
            taken.append(msg)
        threading.Event().wait(0.001)
    assert taken[-1] == state(5) and len(taken) <= 2, taken  # the older ones overwritten unread
    assert latest.take() is None  # nothing new since
    pub.put_raw(b"not msgpack \xc1")
    deadline = time.monotonic() + WAIT  # the bad sample is judged when taken: poll, bounded
    while agent.rejections.total < 2 and time.monotonic() < deadline:
        assert latest.take() is None
        threading.Event().wait(0.001)
    assert agent.rejections.total == 2  # once by the Latest, once by the second subscriber
    with pytest.raises(TypeError):
        agent.latest(K.state, dict)  # type: ignore[type-var]


def test_a_callback_on_zenohs_thread_keeps_its_python_thread_state(pair: tuple[Bus, Bus]) -> None:
    """on_zenoh_thread: the handler runs on Zenoh's own network thread (not a Python thread,
    not this one), and that thread keeps one Python thread state for all its calls; a
    threading.local survives from one message to the next only then (pyo3 would otherwise
    create and delete a thread state per call)."""
    plant, agent = pair
    local = threading.local()
    calls: Inbox[tuple[int, int]] = Inbox()

    def on_state(_key: str, _msg: PlantState) -> None:
        local.calls = getattr(local, "calls", 0) + 1
        calls.put((threading.get_ident(), local.calls))

    python_threads = {t.ident for t in threading.enumerate()}
    agent.subscribe(K.state, PlantState, on_state, on_zenoh_thread=True)
    pub = plant.publisher(K.state)
    assert pub.wait_for_subscribers(WAIT)
    for seq in range(20):
        pub.put(state(seq))
    assert calls.wait_for(lambda xs: len(xs) == 20)
    idents = {ident for ident, _ in calls.items}
    assert len(idents) == 1 and not idents & python_threads, (idents, python_threads)
    assert [n for _, n in calls.items] == list(range(1, 21))
    assert agent.rejections.total == 0


def test_subscribe_to_a_non_message_type_is_a_type_error(pair: tuple[Bus, Bus]) -> None:
    with pytest.raises(TypeError):
        pair[0].subscribe(K.state, dict, lambda _k, _m: None)  # type: ignore[type-var]


def test_publisher_without_subscriber_does_not_match(pair: tuple[Bus, Bus]) -> None:
    plant, agent = pair
    pub = agent.publisher(K.telemetry("a1"))
    t0 = time.monotonic()
    assert not pub.wait_for_subscribers(0.3)
    assert time.monotonic() - t0 >= 0.25
    assert not pub.matched


def bad_payloads() -> dict[str, bytes]:
    """One malformed AgentForce payload per DecodeError reason."""
    good = msgpack.unpackb(encode(force(1)))

    def tweak(**changes: object) -> bytes:
        d = dict(good)
        for k, v in changes.items():
            if v is None:
                del d[k]
            else:
                d[k] = v
        return msgpack.packb(d)

    payloads = {
        "oversized": b"\x00" * (MAX_PAYLOAD_BYTES + 1),
        "not_msgpack": b"\xc1garbage",
        "not_a_map": msgpack.packb([1, 2, 3]),
        "unknown_version": tweak(v=99),
        "old_version": tweak(v=1),
        "removed_field": tweak(r=[0.1, 0.2]),
        "wrong_type": tweak(type="PlantState"),
        "missing_field": tweak(seq=None),
        "bad_field_type": tweak(seq=True),
        "non_finite": tweak(f=[float("nan"), 0.0]),
        "bad_shape": tweak(f=[0.1, 0.2, 0.3]),
        "bad_value": tweak(seq=-3),
    }
    assert set(payloads) == set(REASONS)
    return payloads


def test_malformed_payloads_are_counted_and_the_good_one_arrives(pair: tuple[Bus, Bus]) -> None:
    plant, agent = pair
    forces: Inbox[AgentForce] = Inbox()
    plant.subscribe(K.all_forces, AgentForce, lambda _k, m: forces.put(m))
    assert agent.publisher(K.force("a1")).wait_for_subscribers(WAIT)

    for payload in bad_payloads().values():
        agent.put_raw(K.force("a1"), payload)
    agent.put(K.force("a1"), force(5, agent_id="a2"))  # a valid message on another agent's key
    agent.put(K.force("a1"), force(7))

    assert forces.wait_for(lambda xs: len(xs) >= 1)
    assert forces.items == [force(7)]
    expected = {reason: 1 for reason in REASONS} | {KEY_MISMATCH: 1}
    assert plant.rejections.snapshot() == expected
    assert plant.rejections.total == len(REASONS) + 1
    assert agent.rejections.total == 0


def test_handler_exceptions_are_counted_and_delivery_goes_on(
    pair: tuple[Bus, Bus], caplog: pytest.LogCaptureFixture
) -> None:
    plant, agent = pair
    seen: Inbox[int] = Inbox()

    def on_state(_key: str, s: PlantState) -> None:
        if s.seq % 2 == 0:
            raise RuntimeError(f"handler bug at {s.seq}")
        seen.put(s.seq)

    agent.subscribe(K.state, PlantState, on_state)
    pub = plant.publisher(K.state)
    assert pub.wait_for_subscribers(WAIT)
    with caplog.at_level(logging.WARNING, logger="bus.session"):
        for seq in range(6):
            pub.put(state(seq))
        assert seen.wait_for(lambda xs: xs == [1, 3, 5])
    assert agent.rejections.snapshot() == {HANDLER_ERROR: 3}
    # rate-limited: the first one is logged with its traceback, the next two are not
    logged = [r for r in caplog.records if "handler_error" in r.getMessage()]
    assert len(logged) == 1 and logged[0].exc_info is not None


# --------------------------------------------------------------------------------------------
# Liveliness
# --------------------------------------------------------------------------------------------


def test_token_appears_and_is_withdrawn(pair: tuple[Bus, Bus]) -> None:
    plant, agent = pair
    changes: Inbox[tuple[str, bool]] = Inbox()
    plant.watch_liveliness(K.all_alive, lambda k, alive: changes.put((k, alive)))

    plant.declare_token(K.plant_alive)  # not an agent: all_alive must not report it
    assert agent.wait_for_liveliness(K.plant_alive, WAIT)
    agent.declare_token(K.alive("a1"))
    assert changes.wait_for(lambda xs: (K.alive("a1"), True) in xs)
    assert plant.wait_for_liveliness(K.alive("a1"), WAIT)
    with pytest.raises(ValueError, match="already"):
        agent.declare_token(K.alive("a1"))

    assert agent.withdraw_token(K.alive("a1"))
    assert changes.wait_for(lambda xs: (K.alive("a1"), False) in xs)
    assert changes.items == [(K.alive("a1"), True), (K.alive("a1"), False)]
    assert not agent.withdraw_token(K.alive("a1"))


def test_history_reports_tokens_already_present(pair: tuple[Bus, Bus]) -> None:
    plant, agent = pair
    agent.declare_token(K.alive("early"))
    assert plant.wait_for_liveliness(K.alive("early"), WAIT)

    with_history: Inbox[tuple[str, bool]] = Inbox()
    without: Inbox[tuple[str, bool]] = Inbox()
    plant.watch_liveliness(K.all_alive, lambda k, a: with_history.put((k, a)), history=True)
    plant.watch_liveliness(K.all_alive, lambda k, a: without.put((k, a)), history=False)
    assert with_history.wait_for(lambda xs: (K.alive("early"), True) in xs)

    agent.declare_token(K.alive("late"))
    assert without.wait_for(lambda xs: (K.alive("late"), True) in xs)
    assert with_history.wait_for(lambda xs: (K.alive("late"), True) in xs)
    assert (K.alive("early"), True) not in without.items


def test_closing_a_bus_withdraws_its_token(
    pair: tuple[Bus, Bus], endpoint: str, open_buses: Callable[[BusConfig], Bus]
) -> None:
    plant, _agent = pair
    changes: Inbox[tuple[str, bool]] = Inbox()
    plant.watch_liveliness(K.all_alive, lambda k, a: changes.put((k, a)))
    third = open_buses(BusConfig(connect=(endpoint,), lease_ms=1000))
    third.declare_token(K.alive("a3"))
    assert changes.wait_for(lambda xs: (K.alive("a3"), True) in xs)
    t0 = time.perf_counter()
    assert third.close(5.0)
    assert changes.wait_for(lambda xs: (K.alive("a3"), False) in xs)
    log.info("token withdrawn %.1f ms after close() began", (time.perf_counter() - t0) * 1e3)


def test_wait_for_liveliness_times_out_when_nobody_is_there(pair: tuple[Bus, Bus]) -> None:
    plant, _agent = pair
    t0 = time.monotonic()
    assert not plant.wait_for_liveliness(K.alive("nobody"), 0.3)
    assert 0.25 <= time.monotonic() - t0 < 5.0


def test_liveliness_handler_errors_are_counted(pair: tuple[Bus, Bus]) -> None:
    plant, agent = pair
    calls: Inbox[str] = Inbox()

    def on_change(key: str, _alive: bool) -> None:
        calls.put(key)
        if key == K.alive("a1"):
            raise ValueError("bug")

    plant.watch_liveliness(K.all_alive, on_change)
    agent.declare_token(K.alive("a1"))
    assert calls.wait_for(lambda xs: len(xs) == 1)
    agent.declare_token(K.alive("a2"))  # handled after a1's change has been counted
    assert calls.wait_for(lambda xs: len(xs) == 2)
    assert plant.rejections.snapshot() == {HANDLER_ERROR: 1}


# --------------------------------------------------------------------------------------------
# Isolation of runs
# --------------------------------------------------------------------------------------------


def test_two_runs_on_the_same_sessions_never_see_each_other(pair: tuple[Bus, Bus]) -> None:
    plant, agent = pair
    ka, kb = RunKeys("runA"), RunKeys("runB")
    states = {"A": Inbox[int](), "B": Inbox[int]()}
    forces = {"A": Inbox[int](), "B": Inbox[int]()}
    alive = {"A": Inbox[str](), "B": Inbox[str]()}
    for name, k in (("A", ka), ("B", kb)):
        agent.subscribe(k.state, PlantState, lambda _k, m, n=name: states[n].put(m.seq))
        plant.subscribe(k.all_forces, AgentForce, lambda _k, m, n=name: forces[n].put(m.seq))
        plant.watch_liveliness(k.all_alive, lambda key, _a, n=name: alive[n].put(key))
    pubs = {
        "A": (plant.publisher(ka.state), agent.publisher(ka.force("a1"))),
        "B": (plant.publisher(kb.state), agent.publisher(kb.force("a1"))),
    }
    for state_pub, force_pub in pubs.values():
        assert state_pub.wait_for_subscribers(WAIT) and force_pub.wait_for_subscribers(WAIT)

    agent.declare_token(kb.alive("a1"))
    for i in range(20):
        pubs["A"][0].put(state(i))
        pubs["B"][0].put(state(1000 + i))
        pubs["A"][1].put(force(i))
        pubs["B"][1].put(force(1000 + i))
    agent.declare_token(ka.alive("a1"))

    expect_a, expect_b = list(range(20)), list(range(1000, 1020))
    for name, expect in (("A", expect_a), ("B", expect_b)):
        assert states[name].wait_for(lambda xs, e=expect: len(xs) >= len(e))
        assert forces[name].wait_for(lambda xs, e=expect: len(xs) >= len(e))
    assert alive["A"].wait_for(lambda xs: len(xs) >= 1)
    assert alive["B"].wait_for(lambda xs: len(xs) >= 1)
    assert states["A"].items == expect_a and forces["A"].items == expect_a
    assert states["B"].items == expect_b and forces["B"].items == expect_b
    assert alive["A"].items == [ka.alive("a1")]
    assert alive["B"].items == [kb.alive("a1")]


# --------------------------------------------------------------------------------------------
# Close
# --------------------------------------------------------------------------------------------


def test_close_is_bounded_and_idempotent(endpoint: str) -> None:
    plant = Bus(BusConfig(listen=(endpoint,)))
    agent = Bus(BusConfig(connect=(endpoint,)))
    try:
        pub = agent.publisher(K.force("a1"))
        agent.subscribe(K.state, PlantState, lambda _k, _m: None)
        agent.watch_liveliness(K.all_alive, lambda _k, _a: None)
        agent.declare_token(K.alive("a1"))

        t0 = time.monotonic()
        assert agent.close(2.0)
        assert time.monotonic() - t0 < 2.5
        assert agent.closed
        t0 = time.monotonic()
        assert agent.close(0.5)
        assert agent.close()
        assert time.monotonic() - t0 < 0.5

        with pytest.raises(BusClosedError):
            agent.put(K.force("a1"), force(1))
        with pytest.raises(BusClosedError):
            agent.put_raw(K.force("a1"), b"x")
        with pytest.raises(BusClosedError):
            pub.put(force(1))
        with pytest.raises(BusClosedError):
            agent.subscribe(K.state, PlantState, lambda _k, _m: None)
        with pytest.raises(BusClosedError):
            agent.declare_token(K.alive("a2"))
        with pytest.raises(BusClosedError):
            agent.publisher(K.force("a2"))
    finally:
        assert agent.close(5.0)
        assert plant.close(5.0)
    with Bus(BusConfig(listen=(loopback_endpoint(free_loopback_port()),))) as scoped:
        assert not scoped.closed
    assert scoped.closed
    assert close_threads_alive() == []


def test_close_while_callbacks_publish(pair: tuple[Bus, Bus]) -> None:
    """An agent that answers from its callback is closed mid-stream: no late-callback errors."""
    plant, agent = pair
    answers: Inbox[int] = Inbox()
    plant.subscribe(K.all_forces, AgentForce, lambda _k, m: answers.put(m.seq))
    force_pub = agent.publisher(K.force("a1"))
    agent.subscribe(K.state, PlantState, lambda _k, s: force_pub.put(force(s.seq)))
    state_pub = plant.publisher(K.state)
    assert state_pub.wait_for_subscribers(WAIT) and force_pub.wait_for_subscribers(WAIT)

    stop = threading.Event()
    errors: list[BaseException] = []

    def flood() -> None:  # a state every 0.5 ms: 20x a tick rate, not an unbounded backlog
        seq = 0
        try:
            while not stop.wait(0.0005):
                state_pub.put(state(seq))
                seq += 1
        except BaseException as exc:  # surfaced by the assertion below
            errors.append(exc)

    flooder = threading.Thread(target=flood, name="flood")
    flooder.start()
    try:
        assert answers.wait_for(lambda xs: len(xs) >= 200)
        assert agent.close(5.0)
    finally:
        stop.set()
        flooder.join(WAIT)
    assert not flooder.is_alive()
    assert errors == []
    assert HANDLER_ERROR not in agent.rejections.snapshot()
    assert plant.rejections.total == 0


# --------------------------------------------------------------------------------------------
# Session modes and failures
# --------------------------------------------------------------------------------------------


def test_clients_reach_each_other_through_the_plant_session(
    endpoint: str, open_buses: Callable[[BusConfig], Bus]
) -> None:
    open_buses(BusConfig(listen=(endpoint,)))
    c1 = open_buses(BusConfig(mode="client", connect=(endpoint,)))
    c2 = open_buses(BusConfig(mode="client", connect=(endpoint,)))
    got: Inbox[AgentForce] = Inbox()
    c2.subscribe(K.force("a1"), AgentForce, lambda _k, m: got.put(m))
    pub = c1.publisher(K.force("a1"))
    assert pub.wait_for_subscribers(WAIT)
    pub.put(force(3))
    assert got.wait_for(lambda xs: xs == [force(3)])


def test_a_client_and_a_peer_reach_each_other_through_the_plant_session(
    endpoint: str, open_buses: Callable[[BusConfig], Bus]
) -> None:
    """The launcher (client) sees a peer agent's token and telemetry, and vice versa."""
    open_buses(BusConfig(listen=(endpoint,)))
    agent = open_buses(BusConfig(connect=(endpoint,), lease_ms=1000))
    launcher = open_buses(BusConfig(mode="client", connect=(endpoint,)))
    agent.declare_token(K.alive("a1"))
    assert launcher.wait_for_liveliness(K.alive("a1"), WAIT)
    got: Inbox[AgentForce] = Inbox()
    launcher.subscribe(K.all_forces, AgentForce, lambda _k, m: got.put(m))
    pub = agent.publisher(K.force("a1"))
    assert pub.wait_for_subscribers(WAIT)
    pub.put(force(4))
    assert got.wait_for(lambda xs: xs == [force(4)])
    # Back on a key the launcher's own subscription does not match: a publisher's matching
    # status counts subscribers in its own session too, so on a force key it would be true
    # before the agent's subscription had reached the plant.
    back: Inbox[PlantState] = Inbox()
    agent.subscribe(K.state, PlantState, lambda _k, m: back.put(m))
    pub2 = launcher.publisher(K.state)
    assert pub2.wait_for_subscribers(WAIT)
    pub2.put(state(5))
    assert back.wait_for(lambda xs: xs == [state(5)])


def test_peers_listening_nowhere_do_not_reach_each_other(
    endpoint: str, open_buses: Callable[[BusConfig], Bus]
) -> None:
    """Pins the measured Zenoh behaviour documented in BusConfig and PROTOCOL.md section 8."""
    open_buses(BusConfig(listen=(endpoint,)))
    p1 = open_buses(BusConfig(connect=(endpoint,)))
    p2 = open_buses(BusConfig(connect=(endpoint,)))
    p2.subscribe(K.force("a1"), AgentForce, lambda _k, _m: None)
    assert not p1.publisher(K.force("a1")).wait_for_subscribers(1.0)


def test_listening_on_a_taken_port_is_a_bus_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(BusError, match="cannot open"):
            Bus(BusConfig(listen=(loopback_endpoint(port),)))


def test_client_with_nothing_to_connect_to_is_a_bus_error() -> None:
    with pytest.raises(BusError, match="cannot open"):
        Bus(BusConfig(mode="client", connect=(loopback_endpoint(free_loopback_port()),)))


# --------------------------------------------------------------------------------------------
# Inboxes: polled, in arrival order
# --------------------------------------------------------------------------------------------


def test_an_inbox_holds_what_arrived_on_the_link_before_the_message_in_hand(
    pair: tuple[Bus, Bus],
) -> None:
    """What the coordinator relies on: messages put before a state on one session are in the
    inbox when that state's callback runs (another subscriber, another thread)."""
    plant, agent = pair
    inbox = plant.inbox(K.all_forces, AgentForce)
    seen: Inbox[tuple[int, list[int]]] = Inbox()
    drained: list[int] = []

    def on_state(_key: str, s: PlantState) -> None:
        drained.extend(m.seq for _, m in inbox.drain())
        seen.put((s.seq, list(drained)))

    plant.subscribe(K.state, PlantState, on_state)
    force_pub, state_pub = agent.publisher(K.force("a1")), agent.publisher(K.state)
    assert force_pub.wait_for_subscribers(WAIT) and state_pub.wait_for_subscribers(WAIT)
    for seq in range(40):
        force_pub.put(force(seq))
        if seq == 20:
            agent.put_raw(K.force("a1"), b"\xc1 not msgpack")
        state_pub.put(state(seq))
    assert seen.wait_for(lambda items: len(items) == 40)
    for seq, so_far in seen.items:
        assert so_far[: seq + 1] == list(range(seq + 1)), (seq, so_far)  # in order, none late
    assert drained == list(range(40))
    assert plant.rejections.snapshot() == {"not_msgpack": 1}
    with pytest.raises(TypeError):
        plant.inbox(K.state, dict)  # type: ignore[type-var]


@pytest.mark.parametrize("stamp_arrivals", [True, False])
def test_a_stamped_inbox_gives_each_message_its_arrival_time(
    endpoint: str, open_buses: Callable[[BusConfig], Bus], stamp_arrivals: bool
) -> None:
    """With stamp_arrivals, Zenoh stamps each sample as it arrives: drained later, every message
    still has a time between its put and the drain, on this process's monotonic clock."""
    plant = open_buses(BusConfig(listen=(endpoint,), stamp_arrivals=stamp_arrivals))
    agent = open_buses(BusConfig(mode="client", connect=(endpoint,)))
    inbox = plant.inbox(K.all_forces, AgentForce)
    done: Inbox[float] = Inbox()
    plant.subscribe(K.state, PlantState, lambda _k, _s: done.put(time.monotonic()))
    force_pub, state_pub = agent.publisher(K.force("a1")), agent.publisher(K.state)
    assert force_pub.wait_for_subscribers(WAIT) and state_pub.wait_for_subscribers(WAIT)
    put_at = []
    for seq in range(20):
        put_at.append(time.monotonic())
        force_pub.put(force(seq))
    state_pub.put(state(0))  # after the forces on the same link: they are in when it is
    assert done.wait_for(lambda items: len(items) == 1)
    drained = inbox.drain_stamped()
    drained_at = time.monotonic()
    assert [m.seq for _, m, _, _ in drained] == list(range(20))
    assert {sender for *_, sender in drained} == {agent.zid}  # each names its session
    arrivals = [arrival for _, _, arrival, _ in drained]
    if not stamp_arrivals:
        assert arrivals == [None] * 20
        return
    assert all(a is not None for a in arrivals)
    for put, arrival in zip(put_at, arrivals, strict=True):
        assert put - 1e-3 <= arrival <= drained_at, (put, arrival, drained_at)
    assert arrivals == sorted(arrivals)
    assert arrivals[-1] <= done.items[0]  # stamped before the state that came after it


def put_odd_forces(agent: Bus) -> None:
    """Forces good, lenient and bad (one of most decode reasons, a key mismatch, odd senders,
    a deletion) on a1's and b-2's keys; the valid ones are tagged 1, 2, 8, 9, 10, 11, 12."""
    good = msgpack.packb(
        {"v": 2, "type": "AgentForce", "agent_id": "a1", "seq": 1, "f": [1.0, 2.0], "t_agent": 0.5}
    )
    lenient = msgpack.packb(  # an int for a float, an unknown entry: the checked path takes it
        {"v": 2, "type": "AgentForce", "agent_id": "a1", "seq": 2, "f": [1, 2.0], "t_agent": 0,
         "dwell": 0.25, "later": "x"}
    )  # fmt: skip
    bad = [
        b"\xc1 not msgpack",
        encode(state(3)),  # wrong_type
        msgpack.packb({"v": 2, "type": "AgentForce", "agent_id": "a1", "seq": 4}),  # missing
        msgpack.packb(
            {"v": 2, "type": "AgentForce", "agent_id": "a1", "seq": 5, "f": [math.nan, 0.0],
             "t_agent": 0.0}
        ),  # non_finite
        msgpack.packb(
            {"v": 2, "type": "AgentForce", "agent_id": "a1", "seq": 6, "f": [1.0, 0.0],
             "t_agent": 0.0, "r": [0.1, 0.2]}
        ),  # removed_field
        msgpack.packb({"v": 1, "type": "AgentForce"}),  # old_version
    ]  # fmt: skip
    agent.put_raw(K.force("a1"), good)
    agent.put_raw(K.force("a1"), lenient)
    for payload in bad:
        agent.put_raw(K.force("a1"), payload)
    agent.put(K.force("a1"), force(7, "a2"))  # key_mismatch
    agent.put(K.force("b-2"), force(8, "b-2"))  # another agent, its own key
    agent.put_raw(K.force("a1"), encode(force(9)), attachment=None)  # no sender
    agent.put_raw(K.force("a1"), encode(force(10)), attachment=b"not/an id")  # invalid sender
    agent.put_raw(K.force("a1"), encode(force(11)), attachment=b"0123abcd")  # another sender
    agent._session.delete(K.force("a1"))  # a deletion is no force
    agent.put(K.force("a1"), AgentForce("a1", 12, (3.0, 4.0), 1.0, 0.5))


def test_drain_forces_gives_what_drain_stamped_gives_and_rejects_by_the_same_reasons(
    endpoint: str, open_buses: Callable[[BusConfig], Bus]
) -> None:
    """Two inboxes on one session's forces, one drained with drain_stamped and one with
    drain_forces: the same forces as plain values, the same arrivals and senders, and each bad
    sample rejected once by each, under the same reason."""
    plant = open_buses(BusConfig(listen=(endpoint,), stamp_arrivals=True))
    agent = open_buses(BusConfig(mode="client", connect=(endpoint,)))
    stamped, plain = plant.inbox(K.all_forces, AgentForce), plant.inbox(K.all_forces, AgentForce)
    done: Inbox[int] = Inbox()
    plant.subscribe(K.state, PlantState, lambda _k, s: done.put(s.seq))
    state_pub = agent.publisher(K.state)
    assert agent.publisher(K.force("a1")).wait_for_subscribers(WAIT)
    assert state_pub.wait_for_subscribers(WAIT)
    put_odd_forces(agent)
    state_pub.put(state(0))  # after the forces on the same link: they are in when it is
    assert done.wait_for(lambda items: len(items) == 1)
    old = stamped.drain_stamped()
    after_old = plant.rejections.snapshot()
    new = plain.drain_forces()
    after_new = plant.rejections.snapshot()
    # (each drain reads the wall-to-monotonic offset once: the arrivals agree to its drift)
    assert [row[:5] + row[6:] for row in new] == [
        (m.agent_id, m.seq, m.f[0], m.f[1], m.dwell, sender) for _, m, _, sender in old
    ]
    for row, (*_, arrival, _) in zip(new, old, strict=True):
        assert row[5] == pytest.approx(arrival, abs=1e-3)
    assert [row[1] for row in new] == [1, 2, 8, 9, 10, 11, 12]
    assert [row[6] for row in new][3:6] == ["", "?", "0123abcd"]
    assert all(row[5] is not None for row in new)
    assert after_old == {
        "not_msgpack": 1, "wrong_type": 1, "missing_field": 1, "non_finite": 1,
        "removed_field": 1, "old_version": 1, "key_mismatch": 1,
    }  # fmt: skip
    assert after_new == {reason: 2 * n for reason, n in after_old.items()}
    assert plain.foreign_stamps == stamped.foreign_stamps == 0
    with pytest.raises(TypeError):
        plant.inbox(K.state, PlantState).drain_forces()


@pytest.mark.parametrize("router_stamps", [False, True])
def test_a_stamp_put_on_by_a_router_on_the_way_gives_no_arrival_time(
    open_buses: Callable[[BusConfig], Bus], router_stamps: bool
) -> None:
    """agent -> router -> plant: a router that stamps (Zenoh's default for routers) stamps with
    its clock, on its arrival; the plant then knows no arrival for those samples. An Eciton
    router does not stamp, so the plant does."""
    plant_ep, router_ep = (loopback_endpoint(free_loopback_port()) for _ in range(2))
    plant = open_buses(BusConfig(mode="router", listen=(plant_ep,), stamp_arrivals=True))
    open_buses(
        BusConfig(
            mode="router", listen=(router_ep,), connect=(plant_ep,), stamp_arrivals=router_stamps
        )
    )
    agent = open_buses(BusConfig(mode="client", connect=(router_ep,), connect_timeout_ms=5000))
    inbox = plant.inbox(K.all_forces, AgentForce)
    done: Inbox[int] = Inbox()
    plant.subscribe(K.state, PlantState, lambda _k, s: done.put(s.seq))
    force_pub, state_pub = agent.publisher(K.force("a1")), agent.publisher(K.state)
    assert force_pub.wait_for_subscribers(WAIT) and state_pub.wait_for_subscribers(WAIT)
    for seq in range(5):
        force_pub.put(force(seq))
    state_pub.put(state(0))
    assert done.wait_for(lambda items: len(items) == 1)
    drained = inbox.drain_stamped()
    assert [m.seq for _, m, _, _ in drained] == list(range(5))
    assert {sender for *_, sender in drained} == {agent.zid}  # the agent's, not the router's
    arrivals = [arrival for _, _, arrival, _ in drained]
    if router_stamps:
        assert arrivals == [None] * 5 and inbox.foreign_stamps == 5
    else:
        assert None not in arrivals and inbox.foreign_stamps == 0


def test_a_liveliness_inbox_reports_appearance_and_withdrawal_in_order(
    pair: tuple[Bus, Bus],
) -> None:
    plant, agent = pair
    inbox = plant.liveliness_inbox(K.all_alive)
    changes: Inbox[bool] = Inbox()
    plant.watch_liveliness(K.all_alive, lambda _key, alive: changes.put(alive))
    agent.declare_token(K.alive("a1"))
    assert changes.wait_for(lambda items: items == [True])
    agent.withdraw_token(K.alive("a1"))
    assert changes.wait_for(lambda items: items == [True, False])
    got: list[tuple[str, bool]] = []
    deadline = time.monotonic() + WAIT  # the ring channel has no event to await: poll, bounded
    while len(got) < 2 and time.monotonic() < deadline:
        got += inbox.drain()
        threading.Event().wait(0.01)
    assert got == [(K.alive("a1"), True), (K.alive("a1"), False)]


# A fresh interpreter: Zenoh reads ZENOH_RUNTIME once per process, and this one has started it.
ZENOH_THREADS_OF_A_BUS = """
import json, os, sys, threading
from bus.messages import PlantEvent
from bus.session import Bus, BusConfig, free_loopback_port, loopback_endpoint
threads = None if sys.argv[1] == "none" else int(sys.argv[1])
endpoint = loopback_endpoint(free_loopback_port())
listening = BusConfig(mode="router", listen=(endpoint,), runtime_threads=threads)
connecting = BusConfig(mode="client", connect=(endpoint,), runtime_threads=threads)
arrived = threading.Event()
with Bus(listening) as plant, Bus(connecting) as agent:
    plant.subscribe("eciton/threads/probe", PlantEvent, lambda _key, _msg: arrived.set())
    pub = agent.publisher("eciton/threads/probe")
    pub.wait_for_subscribers(10.0)
    pub.put(PlantEvent("probe", 0.0))  # a message over a link: Zenoh's reader has run
    assert arrived.wait(10.0), "the probe message did not arrive"
    names = []
    for task in os.listdir("/proc/self/task"):
        try:
            names.append(open(f"/proc/self/task/{task}/comm").read().strip())
        except (FileNotFoundError, ProcessLookupError):
            pass  # a thread that ended between the listing and the read
print(json.dumps(names))
"""


def zenoh_pools_of_a_bus(runtime_threads: str) -> set[str]:
    """Zenoh's runtime pools (rx, tx, app, net, acc) with a thread in a process whose two Buses
    have exchanged a message over a link."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    out = subprocess.run(
        [sys.executable, "-c", ZENOH_THREADS_OF_A_BUS, runtime_threads],
        capture_output=True, text=True, timeout=60, env=env,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    names = json.loads(out.stdout.splitlines()[-1])
    return {name.split("-")[0] for name in names if name.split("-")[0] in RUNTIME_POOLS}


def test_by_default_zenoh_runs_on_one_runtime_and_none_keeps_its_pools() -> None:
    """The handover in ZENOH_RUNTIME really takes (a Zenoh that ignored it would start rx, tx,
    acc and net threads beside app), and runtime_threads=None leaves Zenoh's pools alone."""
    assert zenoh_pools_of_a_bus("1") == {"app"}
    assert "rx" in zenoh_pools_of_a_bus("none")  # Zenoh's own reader pool


def test_subscribe_forces_gives_what_subscribe_gives_and_rejects_by_the_same_reasons(
    endpoint: str, open_buses: Callable[[BusConfig], Bus]
) -> None:
    """The lockstep plant's callback: the same forces as plain values, senders and rejections
    as subscribe(..., with_sender=True) on the same samples; a handler error is counted."""
    plant = open_buses(BusConfig(listen=(endpoint,)))
    agent = open_buses(BusConfig(mode="client", connect=(endpoint,)))
    msgs: Inbox[tuple] = Inbox()
    rows: Inbox[tuple] = Inbox()
    plant.subscribe(K.all_forces, AgentForce, lambda _k, m, sender: msgs.put((m, sender)),
                    with_sender=True)  # fmt: skip

    def on_row(row: tuple) -> None:
        if row[1] == 12:
            raise ValueError("a handler that fails")
        rows.put(row)

    plant.subscribe_forces(K.all_forces, on_row)
    assert agent.publisher(K.force("a1")).wait_for_subscribers(WAIT)
    put_odd_forces(agent)
    agent.put(K.force("a1"), force(13))  # delivered after 12: its handler error is counted by then
    assert msgs.wait_for(lambda items: len(items) == 8)
    assert rows.wait_for(lambda items: len(items) == 7)
    by_seq = {m.seq: (m, sender) for m, sender in msgs.items}
    for agent_id, seq, fx, fy, dwell, arrival, sender in rows.items:
        m, m_sender = by_seq[seq]
        expected = (m.agent_id, m.f[0], m.f[1], m.dwell, None, m_sender)
        assert (agent_id, fx, fy, dwell, arrival, sender) == expected
    assert sorted(r[1] for r in rows.items) == [1, 2, 8, 9, 10, 11, 13]
    snapshot = plant.rejections.snapshot()
    assert snapshot.pop(HANDLER_ERROR) == 1
    assert snapshot == {
        "not_msgpack": 2, "wrong_type": 2, "missing_field": 2, "non_finite": 2,
        "removed_field": 2, "old_version": 2, "key_mismatch": 2,
    }  # fmt: skip


def test_force_batches_give_what_subscribe_forces_gives_in_bursts_and_end_with_the_bus(
    endpoint: str, open_buses: Callable[[BusConfig], Bus]
) -> None:
    """The lockstep plant's drain: the same rows as subscribe_forces on the same samples, in
    order, several to a call when they come together; the same rejections, a handler error
    counted; its thread gone once the Bus is closed."""
    plant = open_buses(BusConfig(listen=(endpoint,)))
    agent = open_buses(BusConfig(mode="client", connect=(endpoint,)))
    rows: Inbox[tuple] = Inbox()
    batches: Inbox[list] = Inbox()
    plant.subscribe_forces(K.all_forces, rows.put)
    release = threading.Event()  # the drain waits at the burst's first row until it is set

    def on_forces(batch: list) -> None:
        batches.put(batch)
        if any(row[1] == 12 for row in batch):
            raise ValueError("a handler that fails")
        if any(row[:2] == ("a0", 20) for row in batch):
            release.wait(WAIT)

    plant.subscribe_force_batches(K.all_forces, on_forces)
    drains = [t for t in threading.enumerate() if t.name.startswith("bus-forces ")]
    assert len(drains) == 1
    assert agent.publisher(K.force("a1")).wait_for_subscribers(WAIT)
    put_odd_forces(agent)
    agent.put(K.force("a1"), force(13))  # delivered after 12: its handler error is counted by then
    burst = [f"a{i}" for i in range(40)]
    for a in burst:
        agent.put(K.force(a), AgentForce(a, 20, (1.0, 0.0), 0.0))
    assert rows.wait_for(lambda items: len(items) == 8 + len(burst))
    release.set()  # the rest of the burst waits in the channel by now: taken together

    def flat(items: list) -> list:
        return [row for batch in items for row in batch]

    assert batches.wait_for(lambda items: len(flat(items)) == len(rows.items))
    assert flat(batches.items) == rows.items  # the same rows, in the same order
    assert max(len(batch) for batch in batches.items) >= 2  # several to a call
    snapshot = plant.rejections.snapshot()
    assert snapshot.pop(HANDLER_ERROR) == 1
    assert snapshot == {  # each bad sample counted once per subscription
        "not_msgpack": 2, "wrong_type": 2, "missing_field": 2, "non_finite": 2,
        "removed_field": 2, "old_version": 2, "key_mismatch": 2,
    }  # fmt: skip
    assert plant.close(timeout=5.0)
    assert not drains[0].is_alive()
