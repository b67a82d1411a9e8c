"""A plant SIGKILLed in the middle of a real-time run still leaves a finished, readable record.

The stated bound (README, plant/record_writer.py): the record writer outlives the plant only to
finish the file, footer and all, and the record loses at most the plant's last 16 KiB or half
second of messages (the plant sends its frames every 16 KiB and at every flush, at least every
0.5 s). Judged by the record against the last state the test itself saw on the bus before it
sent the kill: the record's states run without a gap up to at most 0.5 s of sim time before
that state (in real time sim time follows the wall clock, so 0.5 s of wall is at most 0.5 s of
sim).
"""

from __future__ import annotations

import os
import signal
import threading

import pytest

from bus.keys import RunKeys
from bus.messages import PlantState
from bus.session import Bus, BusConfig
from plant.record import read_record
from plant.record_writer import SEND_BYTES
from tests.integration.test_lockstep import FIG3
from tests.processes import await_exit, children

pytestmark = pytest.mark.timeout(120)

FLUSH_S = 0.5  # [s] the plant's flush interval, the loss bound in time
KILL_AT = 1.5  # [s] sim: kill the plant once the test has seen a state this late
TICK = 0.01  # [s] at the default 100 Hz


class LastState:
    """The newest PlantState the test has seen, and an Event for 'seen t >= KILL_AT'."""

    def __init__(self, endpoint: str, run: str) -> None:
        self.lock = threading.Lock()
        self.last: PlantState | None = None
        self.reached = threading.Event()
        self.bus = Bus(BusConfig(mode="client", connect=(endpoint,)))
        self.bus.subscribe(RunKeys(run).state, PlantState, self._on_state)

    def _on_state(self, _key: str, msg: PlantState) -> None:
        with self.lock:
            if self.last is None or msg.seq > self.last.seq:
                self.last = msg
            if msg.t >= KILL_AT:
                self.reached.set()

    def snapshot(self) -> PlantState | None:
        with self.lock:
            return self.last


def test_a_sigkilled_realtime_plant_leaves_a_finished_record_within_the_loss_bound(
    make_spec, launch
):
    assert SEND_BYTES == 16 * 1024  # the bound this test holds the record to
    spec = make_spec(FIG3, prefix="rt-plant-kill", end_on_settle=False, duration=600.0)
    launcher = launch(spec)
    plant = launcher.plant
    assert plant is not None and plant in launcher.children()
    (writer,) = children(plant.pid)
    watch = LastState(launcher.endpoint, spec.run)
    try:
        assert watch.reached.wait(60), "the run did not get to the kill time"
        seen = watch.snapshot()  # the last state seen before the kill
        os.kill(plant.pid, signal.SIGKILL)
    finally:
        watch.bus.close(timeout=2.0)
    assert seen is not None
    assert plant.wait(10) == -signal.SIGKILL
    assert await_exit(writer, 30), "the record writer outlived the plant"

    record = read_record(spec.record_path)
    assert record.complete, "the writer did not finish the file (no footer)"
    assert record.summary is None  # the plant died before it could write one
    seqs = [s["seq"] for s in record.states]
    assert seqs and seqs == list(range(seqs[0], seqs[0] + len(seqs))), "a gap in /state"
    last = record.states[-1]
    lost = seen.t - last["t"]
    assert lost <= FLUSH_S + TICK, (
        f"the record ends at t = {last['t']:.3f} s, {lost:.3f} s before the last state the "
        f"test saw (t = {seen.t:.3f} s)"
    )
    # Every tick recorded has the forces that acted on it, up to the last one.
    force_ticks = {f["seq"] for f in record.forces}
    assert force_ticks and max(force_ticks) >= last["seq"] - 1
