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
