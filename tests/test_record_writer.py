"""Tests for plant/record_writer.py: the run record written by a writer process beside the plant."""

from __future__ import annotations

import io
import multiprocessing
import os
import signal
from multiprocessing.connection import Connection
from multiprocessing.synchronize import Event as EventType
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from plant.core import ForceSlot
from plant.process import PlantRunConfig
from plant.record import TOPIC_FORCES, TOPICS, RunRecorder, read_record
from plant.record_writer import (
    FRAME_HEADER,
    OP_FLUSH,
    OP_FORCES,
    OP_MESSAGE,
    RecordWriterError,
    WriterProcess,
    write_frames,
)
from tests.processes import await_exit
from tests.test_record import SCENARIO, _state, _write_run

EXIT_TIMEOUT = 30.0


class ListSink:
    """A RecordSink that lists what it was given."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def add(self, topic: str, log_ns: int, sequence: int, data: bytes) -> None:
        self.calls.append(("add", topic, log_ns, sequence, data))

    def add_forces(self, log_ns: int, sequence: int, packed: bytes) -> None:
        self.calls.append(("add_forces", log_ns, sequence, packed))

    def flush(self) -> None:
        self.calls.append(("flush",))

    def close(self) -> None:
        self.calls.append(("close",))


def _frame(op: int, topic: int = 0, sequence: int = 0, log_ns: int = 0, data: bytes = b"") -> bytes:
    return FRAME_HEADER.pack(op, topic, sequence, log_ns, len(data)) + data


def test_frames_are_applied_in_order_across_reads() -> None:
    stream = (
        _frame(OP_MESSAGE, 1, 7, 10_000_000, b'{"seq":1}')
        + _frame(OP_FLUSH)
        + _frame(OP_MESSAGE, 2, 8, -5, b"x" * 3000)
    )
    chunks = [stream[i : i + 5] for i in range(0, len(stream), 5)]  # frames split anywhere
    reads = iter([*chunks, b""])
    sink = ListSink()
    assert write_frames(lambda _n: next(reads), sink) == 0
    assert sink.calls == [
        ("add", "/state", 10_000_000, 7, b'{"seq":1}'),
        ("flush",),
        ("add", "/forces", -5, 8, b"x" * 3000),
    ]


@settings(max_examples=200, deadline=None)
@given(
    messages=st.lists(
        st.tuples(
            st.integers(0, len(TOPICS) - 1),
            st.integers(0, 2**32 - 1),
            st.integers(-(2**63), 2**63 - 1),
            st.binary(max_size=300),
            st.booleans(),  # a flush after it
        ),
        max_size=30,
    ),
    cuts=st.lists(st.integers(1, 64), min_size=1, max_size=50),
)
def test_any_frames_read_in_any_pieces_come_out_as_sent(messages: list, cuts: list[int]) -> None:
    stream, expected = b"", []
    for topic, sequence, log_ns, data, flush in messages:
        stream += _frame(OP_MESSAGE, topic, sequence, log_ns, data)
        expected.append(("add", TOPICS[topic], log_ns, sequence, data))
        if flush:
            stream += _frame(OP_FLUSH)
            expected.append(("flush",))
    pieces, pos, i = [], 0, 0
    while pos < len(stream):
        pieces.append(stream[pos : pos + cuts[i % len(cuts)]])
        pos, i = pos + cuts[i % len(cuts)], i + 1
    reads = iter([*pieces, b""])
    sink = ListSink()
    assert write_frames(lambda _n: next(reads), sink) == 0
    assert sink.calls == expected


def test_a_frame_cut_off_by_the_end_is_dropped_and_counted() -> None:
    whole = _frame(OP_MESSAGE, 1, 1, 0, b"abc")
    cut = _frame(OP_MESSAGE, 1, 2, 0, b"defgh")[:-2]
    sink = ListSink()
    assert write_frames(io.BytesIO(whole + cut).read, sink) == len(cut)
    assert sink.calls == [("add", "/state", 0, 1, b"abc")]


def test_a_forces_frame_goes_to_add_forces() -> None:
    stream = _frame(OP_FORCES, 0, 3, 20_000_000, b"packed") + _frame(OP_MESSAGE, 1, 4, 0, b"s")
    sink = ListSink()
    assert write_frames(io.BytesIO(stream).read, sink) == 0
    assert sink.calls == [("add_forces", 20_000_000, 3, b"packed"), ("add", "/state", 0, 4, b"s")]


def _raw_forces(path: Path) -> list[tuple[int, int, bytes]]:
    """(log time, sequence, data) of every /forces message in the file, in file order."""
    with path.open("rb") as f:
        return [(m.log_time, m.sequence, m.data)
                for _, _, m in make_reader(f).iter_messages(topics=[TOPIC_FORCES])]  # fmt: skip


def test_forces_packed_for_the_writer_are_recorded_as_the_message_itself(tmp_path: Path) -> None:
    """RunRecorder.tick_forces through the writer process writes the very bytes that the
    /forces message, built by hand here, writes: lockstep ticks (held 0), real-time ticks
    (held since arrival), a NaN force, numpy floats, and a tick that goes back in time."""
    period = 0.01
    ticks = []
    for k in range(40):
        judged_at = None if k % 2 else 100.0 + k * period  # odd: lockstep, even: real time
        slots = {
            f"a{i}": ForceSlot(
                (0.1 * i - 0.05 * k, float("nan") if (i, k) == (2, 7) else -0.3 * i),
                (np.float64(0.2 * np.cos(i)), float(0.2 * np.sin(i))),
                k - i % 3,
                99.9 + k * period - 1e-4 * i,
            )
            for i in range(5)
        }
        ticks.append((k, (5 if k == 13 else k) * period, slots, judged_at))  # 13: back in time
    with RunRecorder(tmp_path / "message.mcap", SCENARIO) as rec:
        for k, t, slots, judged_at in ticks:
            rec.forces({
                "t": t,
                "seq": k,
                "forces": {
                    a: {
                        "f": s.f,
                        "r": s.r,
                        "state_seq": s.seq,
                        "age": (k - s.seq) * period,
                        "held": 0.0 if judged_at is None else judged_at - s.received_at,
                    }
                    for a, s in slots.items()
                },
            })  # fmt: skip
    with RunRecorder(tmp_path / "packed.mcap", SCENARIO, writer=WriterProcess) as rec:
        for k, t, slots, judged_at in ticks:
            rec.tick_forces(t, k, slots, period, judged_at)
    expected = _raw_forces(tmp_path / "message.mcap")
    assert len(expected) == 40 and b"NaN" in expected[7][2]
    assert expected[13][0] == expected[12][0]  # logged at the time before it
    assert _raw_forces(tmp_path / "packed.mcap") == expected


def test_an_unknown_frame_op_is_an_error() -> None:
    with pytest.raises(ValueError, match="unknown record frame op 9"):
        write_frames(io.BytesIO(_frame(9)).read, ListSink())


def test_the_writer_process_writes_the_same_record_as_inline(tmp_path: Path) -> None:
    inline_written = _write_run(tmp_path / "inline.mcap", ticks=600)
    _write_run(tmp_path / "process.mcap", ticks=600, writer=WriterProcess)
    inline, process = read_record(tmp_path / "inline.mcap"), read_record(tmp_path / "process.mcap")
    assert process.complete
    assert len(process.states) == 600  # beyond several SEND_BYTES of frames
    assert process.states == inline.states == inline_written["states"]
    assert process.forces == inline.forces
    assert process.events == inline.events
    assert process.telemetry == inline.telemetry
    assert process.summary == inline.summary is not None
    assert process.scenario == SCENARIO


def _record_then_hang(path: str, conn: Connection, stop: EventType) -> None:
    """Child process, a stand-in for the plant: record, flush, record more, wait for SIGKILL."""
    rec = RunRecorder(path, SCENARIO, writer=WriterProcess)
    for k in range(300):
        rec.state(_state(k))
    rec.flush()  # everything so far is down the pipe
    for k in range(300, 310):
        rec.state(_state(k))  # still in this process's buffer: lost with it
    conn.send(rec._sink.pid)
    stop.wait(60.0)  # the parent SIGKILLs us long before this


def test_a_sigkilled_plant_still_leaves_a_complete_record(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    stop = ctx.Event()
    child = ctx.Process(target=_record_then_hang, args=(str(path), child_conn, stop), daemon=True)
    child.start()
    writer_pid = None
    try:
        assert parent_conn.poll(60.0), "the recording child never reported"
        writer_pid = parent_conn.recv()
        os.kill(child.pid, signal.SIGKILL)
        child.join(10.0)
        assert child.exitcode == -signal.SIGKILL
        # The pipe ended with the plant: the writer finishes the file and exits on its own.
        assert await_exit(writer_pid, EXIT_TIMEOUT), "the writer outlived the plant"
    finally:
        if child.is_alive():
            child.kill()
        child.join(10.0)
        if writer_pid is not None and not await_exit(writer_pid, 0):
            os.kill(writer_pid, signal.SIGKILL)
    record = read_record(path)
    assert record.complete  # footer written: the writer closed the file
    assert [s["seq"] for s in record.states] == list(range(300))


def _record_through_ctrl_c(path: str, conn: Connection, go_on: Connection) -> None:
    """Child process, a stand-in for the plant in a terminal: its own process group; records,
    gets a Ctrl-C (SIGINT to the group), records its last tick and closes, as the plant does."""
    os.setpgid(0, 0)
    interrupted: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, _frame: interrupted.append(signum))
    rec = RunRecorder(path, SCENARIO, writer=WriterProcess)
    try:
        for k in range(100):
            rec.state(_state(k))
        rec.flush()
        conn.send(rec._sink.pid)
        go_on.recv()  # the parent has sent the Ctrl-C
        rec.state(_state(100))  # the plant's last tick, after the Ctrl-C
    finally:
        rec.close()
        conn.send(("closed", interrupted))


def test_a_ctrl_c_to_the_plant_group_leaves_the_writer_to_finish(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    go_on_recv, go_on_send = ctx.Pipe(duplex=False)
    child = ctx.Process(
        target=_record_through_ctrl_c, args=(str(path), child_conn, go_on_recv), daemon=True
    )
    child.start()
    try:
        assert parent_conn.poll(60.0), "the recording child never reported"
        writer_pid = parent_conn.recv()
        assert os.getpgid(writer_pid) != os.getpgid(child.pid)  # not in the terminal's group
        assert os.getsid(writer_pid) == writer_pid  # a session of its own
        os.killpg(child.pid, signal.SIGINT)  # what a terminal does on Ctrl-C
        go_on_send.send("go on")
        assert parent_conn.poll(60.0), "the recording child never closed its record"
        assert parent_conn.recv() == ("closed", [signal.SIGINT])  # the group did get it
        child.join(10.0)
        assert child.exitcode == 0
    finally:
        if child.is_alive():
            child.kill()
        child.join(10.0)
    record = read_record(path)
    assert record.complete
    assert [s["seq"] for s in record.states] == list(range(101))


def test_a_writer_that_died_is_an_error_at_the_next_send(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run.mcap", SCENARIO, writer=WriterProcess)
    sink = rec._sink
    os.kill(sink.pid, signal.SIGKILL)
    assert sink._proc.wait(EXIT_TIMEOUT) == -signal.SIGKILL
    with pytest.raises(RecordWriterError, match=rf"record writer \(pid {sink.pid}\) is gone"):
        rec.flush()
    with pytest.raises(RecordWriterError, match="is gone"):
        rec.close()  # what was left to send cannot go either


def test_a_writer_that_cannot_finish_in_time_is_killed(tmp_path: Path) -> None:
    file = (tmp_path / "run.mcap").open("wb")
    sink = WriterProcess(file, close_timeout=0.0)
    os.kill(sink.pid, signal.SIGSTOP)  # a hung writer
    try:
        with pytest.raises(RecordWriterError, match="did not finish the file"):
            sink.close()
        assert sink._proc.returncode == -signal.SIGKILL
    finally:
        if sink._proc.poll() is None:
            sink._proc.kill()
            sink._proc.wait(EXIT_TIMEOUT)


def test_the_plant_rejects_an_unknown_record_writer(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="record_writer must be one of"):
        PlantRunConfig(run="r", bus=None, record_path=tmp_path / "r.mcap", record_writer="disk")  # type: ignore[arg-type]
