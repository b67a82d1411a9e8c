"""Tests of plant/outlets.py's ViewPublisher and view_message: the live view's frames, off the tick.

The publisher's clock is a stand-in, so the rate bound is judged by counts, never by timing:
at most one tick per period is taken, whatever the tick rate. Its slot holds the newest tick
only: a tick taken while the previous one is still waiting replaces it. A consumer that does
not keep up (an outlet whose put blocks) holds up only the publisher's own thread: every
``on_tick`` returns while that put is blocked, and once it is released the newest tick goes
out, not the ones in between.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from bus.messages import MAX_PAYLOAD_BYTES, PlantView, ViewForce, decode, encode
from plant.core import ForceSlot
from plant.outlets import ViewPublisher, view_message
from plant.tick_record import TickRecord

pytestmark = pytest.mark.timeout(60)
WAIT = 10.0  # [s] bound on every wait for the publisher's thread


def tick(seq: int, forces: dict[str, ForceSlot] | None = None) -> TickRecord:
    y = np.array([0.01 * seq, 0.02 * seq, 0.1, 0.0, 0.0, 0.0])
    e = np.array([1.0 - 0.01 * seq, 1.0, 0.9])
    forces = {} if forces is None else forces
    return TickRecord(seq, 0.01 * seq, y, e, -y[3:], 1.0, forces, set(forces), 0.0)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class Outlet:
    """Keeps what is put; a put waits for ``release`` once ``block`` is set."""

    def __init__(self, block: bool = False, matched: bool = True) -> None:
        self.put_msgs: list[PlantView] = []
        self.entered = threading.Event()
        self.release = threading.Event()
        self.done = threading.Semaphore(0)  # released once per put that returned
        self.block = block
        self.matched = matched

    def put(self, msg: PlantView) -> None:
        self.entered.set()
        if self.block:
            assert self.release.wait(WAIT)
        self.put_msgs.append(msg)
        self.done.release()


def test_at_most_one_tick_per_period_is_taken_whatever_the_tick_rate():
    clock, outlet = Clock(), Outlet()
    view = ViewPublisher(outlet, period=1 / 16, clock=clock)  # binary fractions: exact sums
    for k in range(1000):  # 1000 ticks 1/1024 s apart
        clock.now = k / 1024
        view.on_tick(tick(k))
        view.publish_pending()
    assert view.offered == 16  # at ticks 0, 64, ..., 960
    assert [m.seq for m in outlet.put_msgs] == list(range(0, 1000, 64))
    assert view.replaced == 0 and view.published == 16


def test_the_slot_keeps_the_newest_tick_only():
    clock, outlet = Clock(), Outlet()
    view = ViewPublisher(outlet, period=0.05, clock=clock)
    for k in range(5):  # every tick due, none published in between
        clock.now = k * 1.0
        view.on_tick(tick(k))
    assert view.offered == 5 and view.replaced == 4
    assert view.publish_pending()
    assert not view.publish_pending()  # the slot is empty
    assert [m.seq for m in outlet.put_msgs] == [4]


def test_a_consumer_that_blocks_holds_up_only_the_publishers_thread():
    clock, outlet = Clock(), Outlet(block=True)
    view = ViewPublisher(outlet, period=1 / 16, clock=clock)
    view.start()
    try:
        view.on_tick(tick(0))
        assert outlet.entered.wait(WAIT), "the publisher's thread never took the first tick"
        for k in range(1, 2001):  # 1/64 s apart; the put of tick 0 is blocked all along
            clock.now = k / 64
            view.on_tick(tick(k))
        assert outlet.put_msgs == []  # still blocked: every on_tick above returned regardless
        assert view.offered == 1 + 500 and view.replaced == 499  # ticks 4, 8, ..., 2000 taken
        outlet.release.set()
        for _ in range(2):  # tick 0's put returns, then the newest tick goes out
            assert outlet.done.acquire(timeout=WAIT)
    finally:
        outlet.release.set()
        view.close()
    assert [m.seq for m in outlet.put_msgs] == [0, 2000]
    assert view.published == 2


def test_closing_publishes_the_last_tick_once():
    clock, outlet = Clock(), Outlet()
    view = ViewPublisher(outlet, period=1 / 16, clock=clock)
    view.start()
    for k in range(10):  # only tick 0 is due
        clock.now = k / 1024
        view.on_tick(tick(k))
    assert outlet.done.acquire(timeout=WAIT)
    view.close()
    assert [m.seq for m in outlet.put_msgs] == [0, 9]
    view.close()  # nothing new since: nothing more
    assert [m.seq for m in outlet.put_msgs] == [0, 9]


def test_nothing_is_built_while_nobody_subscribes():
    clock, outlet = Clock(), Outlet(matched=False)
    view = ViewPublisher(outlet, period=0.05, clock=clock, skip_unmatched=True)
    view.on_tick(tick(0))
    assert not view.publish_pending()
    assert outlet.put_msgs == [] and view.unmatched == 1
    outlet.matched = True
    clock.now = 1.0
    view.on_tick(tick(1))
    assert view.publish_pending() and [m.seq for m in outlet.put_msgs] == [1]


def test_a_failing_outlet_is_counted_and_the_publisher_goes_on():
    class Failing:
        def put(self, msg: PlantView) -> None:
            raise RuntimeError("bus closed")

    view = ViewPublisher(Failing(), period=0.05, clock=Clock())
    view.on_tick(tick(0))
    assert not view.publish_pending()
    assert view.failed == 1


def test_the_view_message_carries_the_pose_error_and_each_applied_force():
    forces = {
        "a2": ForceSlot((0.5, -1.0), (0.0, 0.2), 7, 0.0),
        "a1": ForceSlot((1.5, 2.0), (0.2, 0.0), -1, 0.0),  # failsafe: from no state
    }
    msg = view_message(tick(7, forces))
    assert msg.seq == 7 and msg.t == pytest.approx(0.07)
    assert msg.pose == pytest.approx((0.07, 0.14, 0.1))
    assert msg.e == pytest.approx((0.93, 1.0, 0.9))
    assert list(msg.forces) == ["a1", "a2"]
    assert msg.forces["a1"] == ViewForce((1.5, 2.0), (0.2, 0.0), -1)
    assert msg.forces["a2"] == ViewForce((0.5, -1.0), (0.0, 0.2), 7)
    assert msg.omitted == 0
    assert decode(encode(msg), PlantView) == msg


def test_a_tick_of_many_agents_fits_one_payload_and_counts_the_rest():
    n = 300
    forces = {
        f"agent-with-a-long-id-{i:04d}": ForceSlot((1e300, -1e300), (1e300, 1e300), 2**62, 0.0)
        for i in range(n)
    }
    msg = view_message(tick(2**40, forces))
    assert len(encode(msg)) <= MAX_PAYLOAD_BYTES
    assert msg.omitted > 0 and len(msg.forces) + msg.omitted == n
    assert list(msg.forces) == sorted(forces)[: len(msg.forces)]
