"""The recorder adapter alone, with a fake sink: what each tick becomes in the record, and when."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from plant.core import PlantConfig, PlantCore
from plant.record import forces_message
from plant.tick_record import TickRecorder, snapshot

PERIOD = 0.01


@dataclass
class ListSink:
    calls: list[tuple[str, dict]] = field(default_factory=list)

    def state(self, msg: dict) -> None:
        self.calls.append(("state", msg))

    def tick_forces(self, t, seq, forces, period, judged_at=None) -> None:
        self.calls.append(("forces", forces_message(t, seq, forces, period, judged_at)))

    def flush(self) -> None:
        self.calls.append(("flush", {}))


def test_ticks_are_written_a_whole_batch_at_a_time_in_order():
    sink, core = ListSink(), PlantCore(PlantConfig())
    rec = TickRecorder(sink, PERIOD, batch=3)
    for seq in range(3):
        core.seq = seq
        rec.on_tick(snapshot(core, live=set(), wall=0.0))
        if seq < 2:
            rec.write_due()
            assert sink.calls == []  # not a whole batch yet
    rec.write_due()
    assert [(kind, msg["seq"]) for kind, msg in sink.calls] == [("state", 0), ("state", 1),
                                                                ("state", 2)]  # fmt: skip
    assert rec.pending == []


def test_flush_writes_what_is_pending_then_flushes_the_sink():
    sink, core = ListSink(), PlantCore(PlantConfig())
    rec = TickRecorder(sink, PERIOD, batch=25)
    rec.on_tick(snapshot(core, live={"a0"}, wall=0.0))
    rec.flush()
    assert [kind for kind, _ in sink.calls] == ["state", "flush"]
    assert sink.calls[0][1]["agents_alive"] == 1


def test_a_ticks_forces_carry_their_age_and_how_long_they_were_held():
    sink, core = ListSink(), PlantCore(PlantConfig())
    core.seq, core.t = 7, 0.07
    core.receive_force("a0", (1.0, -2.0), (0.2, 0.0), seq=4, now=10.25)
    rec = TickRecorder(sink, PERIOD, batch=1)
    rec.on_tick(snapshot(core, live={"a0"}, wall=0.0, judged_at=10.5))
    rec.write_due()
    (_, state), (kind, forces) = sink.calls
    assert state["seq"] == 7 and state["error_norm"] == pytest.approx(3**0.5)  # target (1, 1, 1)
    assert kind == "forces" and (forces["seq"], forces["t"]) == (7, 0.07)
    a0 = forces["forces"]["a0"]
    assert (a0["f"], a0["r"], a0["state_seq"]) == ((1.0, -2.0), (0.2, 0.0), 4)
    assert a0["age"] == pytest.approx(3 * PERIOD)  # three ticks old
    assert a0["held"] == pytest.approx(0.25)  # arrived 0.25 s before it was judged


def test_a_lockstep_tick_has_no_holding_time_and_a_tick_without_forces_has_no_forces_message():
    sink, core = ListSink(), PlantCore(PlantConfig())
    rec = TickRecorder(sink, PERIOD, batch=1)
    rec.on_tick(snapshot(core, live=set(), wall=0.0))  # nothing acted
    core.receive_force("a0", (1.0, 0.0), (0.2, 0.0), seq=0, now=3.0)
    rec.on_tick(snapshot(core, live={"a0"}, wall=0.0))  # judged_at None: lockstep
    rec.write_due()
    assert [kind for kind, _ in sink.calls] == ["state", "state", "forces"]
    assert sink.calls[2][1]["forces"]["a0"]["held"] == 0.0


def test_a_snapshot_keeps_the_forces_that_acted_even_when_the_core_moves_on():
    core = PlantCore(PlantConfig())
    core.receive_force("a0", (1.0, 0.0), (0.2, 0.0), seq=0, now=1.0)
    tick = snapshot(core, live={"a0"}, wall=0.0)
    core.receive_force("a0", (5.0, 0.0), (0.2, 0.0), seq=1, now=1.01)
    core.receive_force("a1", (5.0, 0.0), (0.2, 0.0), seq=1, now=1.01)
    assert {a: s.f for a, s in tick.forces.items()} == {"a0": (1.0, 0.0)}


def test_a_batch_below_one_is_refused():
    with pytest.raises(ValueError, match="batch must be at least 1"):
        TickRecorder(ListSink(), PERIOD, batch=0)
