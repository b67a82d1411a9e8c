"""The plant's events on the wire: what the record keeps structured goes out as a PlantEvent
that every receiver's decoder takes."""

from __future__ import annotations

import json

from bus.messages import PlantEvent, decode, encode
from plant.outlets import EventLog


class Core:
    t = 1.25


class Sink:
    def __init__(self) -> None:
        self.events: list[dict] = []

    def event(self, msg: dict) -> None:
        self.events.append(msg)


class Wire:
    """An outlet that encodes as the bus does and keeps what a receiver decodes."""

    def __init__(self) -> None:
        self.received: list[PlantEvent] = []

    def put(self, msg: PlantEvent) -> None:
        self.received.append(decode(encode(msg), PlantEvent))


def test_an_event_with_lists_in_its_data_is_recorded_as_is_and_sent_as_json_text() -> None:
    sink, wire = Sink(), Wire()
    log = EventLog(Core(), sink, wire)
    eig = [[1.0, 0.0], [2.5, -0.5]]
    log.emit("verdict", "", "4 agents", acting=["a0", "a1"], eigenvalues=eig, stable=True, n=2)
    [recorded] = sink.events
    assert recorded["data"] == {"acting": ["a0", "a1"], "eigenvalues": eig, "stable": True, "n": 2}
    [sent] = wire.received
    assert (sent.kind, sent.t, sent.detail) == ("verdict", 1.25, "4 agents")
    assert json.loads(sent.data["acting"]) == ["a0", "a1"]
    assert json.loads(sent.data["eigenvalues"]) == eig
    assert sent.data["stable"] is True and sent.data["n"] == 2


class SlowWire:
    """An outlet that records what it is given, failing on request."""

    def __init__(self, fail_on: int = -1) -> None:
        self.msgs: list = []
        self.fail_on = fail_on

    def put(self, msg) -> None:
        if len(self.msgs) == self.fail_on:
            self.fail_on = -1
            raise RuntimeError("a put that fails")
        self.msgs.append(msg)


def test_a_queued_outlet_sends_in_order_off_the_caller_and_everything_by_its_close():
    from plant.outlets import QueuedOutlet

    wire = SlowWire(fail_on=3)
    out = QueuedOutlet(wire, capacity=1000)
    out.start()
    for i in range(200):
        out.put(i)
    assert out.close(timeout=10.0)
    assert wire.msgs == [i for i in range(200) if i != 3]  # in order; the failed one counted
    assert out.failed == 1 and out.dropped == 0
    out.put("late")  # after close: at once, on this thread
    assert wire.msgs[-1] == "late"


def test_a_queued_outlet_is_bounded_and_counts_what_it_dropped():
    from plant.outlets import QueuedOutlet

    wire = SlowWire()
    out = QueuedOutlet(wire, capacity=5)  # not started: nothing is taken off the queue
    for i in range(8):
        out.put(i)
    assert out.dropped == 3
    assert out.close(timeout=1.0)  # never started: sends what waits here
    assert wire.msgs == [0, 1, 2, 3, 4]


def test_a_verdict_of_hundreds_of_agents_fits_a_message_with_its_acting_list_as_a_count() -> None:
    sink, wire = Sink(), Wire()
    log = EventLog(Core(), sink, wire)
    acting = [f"a{k}" for k in range(512)]
    log.emit("verdict", "", "a7 killed -> 512 agents, stable", acting=acting, stable=True)
    assert sink.events[0]["data"]["acting"] == acting  # the record keeps the list
    [sent] = wire.received  # encoded and decoded within the message bound
    assert sent.data["acting"] == 512 and sent.data["stable"] is True
