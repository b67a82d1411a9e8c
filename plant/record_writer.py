"""The record writer process: a run record's MCAP writing, beside the plant, off its tick.

Recording a tick costs the plant about 80 us of Python (mcap's writer is pure Python, and each
flush compresses a chunk), and in lockstep the plant's tick is the critical path of the whole
swarm: while it records, every agent waits. So the plant keeps the cheap half of recording
(RunRecorder: the JSON encoding, log times, the flush schedule) and sends each encoded message
down a pipe to this process, which runs the McapFile (and so also builds the record's
Foxglove drawing channels, plant/scene.py, from those messages: off the plant's tick). A tick's
/forces comes packed (plant.record.pack_forces) and its JSON is built here: for hundreds of
agents that message is the plant's largest recording cost.
`WriterProcess` is the plant's end (a RecordSink), `main` the process
(`python -m plant.record_writer FD`).

The file is opened by the plant (so a bad path fails there, at once) and inherited as file
descriptor FD. The pipe carries frames, each a header `<BBIqI` (op, topic index in
plant.record.TOPICS, sequence, log_ns, data length) and the data:

    op 0  a message: McapFile.add(TOPICS[topic], log_ns, sequence, data)
    op 1  flush:     McapFile.flush()
    op 2  a tick's forces as plant.record.pack_forces packed them:
                     McapFile.add_forces(log_ns, sequence, data), which builds the /forces
                     message and its JSON here (the costliest message of a large swarm)

End of the pipe closes the file (footer and summary section) and exits 0; a frame cut off by
the end (the plant died while writing) is dropped with a warning, and what came before it is
kept. So whenever and however the plant ends, the record ends well: a SIGKILLed plant loses
only the frames it had not sent yet (WriterProcess sends every SEND_BYTES and on every flush).
The writer runs in a session of its own, so a Ctrl-C in the terminal (SIGINT to the whole
foreground process group) or a signal to the run's process group does not cut the record
short: the plant handles those, writes what is left and closes the pipe. The plant is the
pipe's only writer, so the pipe ends when the plant does, however it ends, and the writer
never outlives it by more than the time to finish the file.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import logging
import os
import struct
import subprocess
import sys
from collections.abc import Callable
from typing import BinaryIO

from plant.record import TOPICS, McapFile, RecordSink

logger = logging.getLogger(__name__)

OP_MESSAGE = 0
OP_FLUSH = 1
OP_FORCES = 2
FRAME_HEADER = struct.Struct("<BBIqI")  # op, topic index, sequence, log_ns, data length
SEND_BYTES = 16 * 1024  # send the buffered frames when they reach this size (and on flush)
PIPE_BYTES = 1 << 20  # asked of the kernel, so that a writer busy compressing stalls nobody
READ_BYTES = 1 << 20
CLOSE_TIMEOUT = 30.0  # [s] for the writer to finish the file after the pipe ends
KILL_WAIT = 2.0  # [s] after SIGKILL


class RecordWriterError(RuntimeError):
    """The record writer process failed: it exited early, or did not finish the file."""


class WriterProcess:
    """The plant's end of the record writer: a RecordSink that frames messages down a pipe.

    Starts `python -m plant.record_writer` with ``file``'s descriptor and closes its own copy
    of the file. ``add`` only appends to a buffer; the buffer goes down the pipe at SEND_BYTES
    and on ``flush``. ``close`` sends the rest, ends the pipe and waits (CLOSE_TIMEOUT) for the
    writer to finish the file; a writer that exited early, failed or hung is a
    RecordWriterError (a hung one is killed first). Not thread-safe: one writing thread.
    """

    def __init__(self, file: BinaryIO, *, close_timeout: float = CLOSE_TIMEOUT) -> None:
        self._close_timeout = close_timeout
        self._topic_index = {topic: i for i, topic in enumerate(TOPICS)}
        self._buffer = bytearray()
        fd = file.fileno()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "plant.record_writer", str(fd)],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            pass_fds=(fd,),
            start_new_session=True,  # see the module docstring: it ends with the pipe
        )
        file.close()  # the writer has its own copy
        assert self._proc.stdin is not None
        self._pipe = self._proc.stdin
        with contextlib.suppress(OSError):  # beyond /proc/sys/fs/pipe-max-size: keep 64 kB
            fcntl.fcntl(self._pipe.fileno(), fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        self._closed = False

    @property
    def pid(self) -> int:
        return self._proc.pid

    def add(self, topic: str, log_ns: int, sequence: int, data: bytes) -> None:
        buffer = self._buffer
        buffer += FRAME_HEADER.pack(OP_MESSAGE, self._topic_index[topic], sequence, log_ns,
                                    len(data))  # fmt: skip
        buffer += data
        if len(buffer) >= SEND_BYTES:
            self._send()

    def add_forces(self, log_ns: int, sequence: int, packed: bytes) -> None:
        buffer = self._buffer
        buffer += FRAME_HEADER.pack(OP_FORCES, 0, sequence, log_ns, len(packed))
        buffer += packed
        if len(buffer) >= SEND_BYTES:
            self._send()

    def flush(self) -> None:
        self._buffer += FRAME_HEADER.pack(OP_FLUSH, 0, 0, 0, 0)
        self._send()

    def _send(self) -> None:
        try:
            self._pipe.write(self._buffer)
            self._pipe.flush()
        except OSError as exc:  # BrokenPipeError: the writer is gone
            raise RecordWriterError(
                f"the record writer (pid {self._proc.pid}) is gone "
                f"(exit code {self._proc.poll()}): {exc}"
            ) from exc
        self._buffer.clear()

    def close(self) -> None:
        """Send what is buffered, end the pipe, wait for the file to be finished."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._buffer:
                self._send()
        finally:
            with contextlib.suppress(OSError):
                self._pipe.close()
            try:
                code = self._proc.wait(self._close_timeout)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self._proc.wait(KILL_WAIT)
                raise RecordWriterError(
                    f"the record writer (pid {self._proc.pid}) did not finish the file within "
                    f"{self._close_timeout:g} s; killed (the record has no footer)"
                ) from None
        if code != 0:
            raise RecordWriterError(f"the record writer (pid {self._proc.pid}) exited {code}")


def write_frames(read: Callable[[int], bytes], sink: RecordSink) -> int:
    """Apply every frame from ``read(n) -> bytes`` (b"" at the end) to ``sink``; bytes dropped.

    Returns how many bytes of a last, incomplete frame were dropped (0 normally).
    """
    header_size = FRAME_HEADER.size
    pending = b""
    while True:
        chunk = read(READ_BYTES)
        if not chunk:
            return len(pending)
        data = pending + chunk if pending else chunk
        view = memoryview(data)
        pos, end = 0, len(data)
        while end - pos >= header_size:
            op, topic, sequence, log_ns, length = FRAME_HEADER.unpack_from(data, pos)
            stop = pos + header_size + length
            if stop > end:
                break
            if op == OP_MESSAGE:
                sink.add(TOPICS[topic], log_ns, sequence, bytes(view[pos + header_size : stop]))
            elif op == OP_FORCES:
                sink.add_forces(log_ns, sequence, bytes(view[pos + header_size : stop]))
            elif op == OP_FLUSH:
                sink.flush()
            else:
                raise ValueError(f"unknown record frame op {op}")
            pos = stop
        view.release()
        pending = data[pos:]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m plant.record_writer",
        description="Write a run record from frames on stdin (started by the plant; see the "
        "module docstring). Not a user command.",
    )
    parser.add_argument("fd", type=int, help="the record file, opened for writing by the plant")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s record-writer %(message)s")
    sink = McapFile(os.fdopen(args.fd, "wb"))
    stdin = sys.stdin.buffer.raw
    try:
        dropped = write_frames(stdin.read, sink)
    finally:
        sink.close()
    if dropped:
        logger.warning("the plant stopped in the middle of a frame: its last %d bytes dropped",
                       dropped)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
