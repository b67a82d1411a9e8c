"""`eciton view RUN`: a recorded run in the browser, or in the Foxglove app over its WebSocket.

By default the record is played into deploy/live_view.py's page (http://127.0.0.1:PORT/, canvas
2D, no external script, works offline; the same page as ``eciton run --view``) at sim-time pace
(``--speed``), and its last frame stays on the page until Ctrl-C (``--loop``: starts over).

With ``--foxglove`` the server is foxglove-sdk's WebSocket (``pip install 'eciton[view]'``),
bound to 127.0.0.1 only. Every channel of the record, its own and its drawing channels (/tf,
/scene, /log: plant/scene.py), is advertised with the schema stored in the file and its
messages are played at sim-time pace, then the replay stops or starts over. The SDK keeps a
bounded queue per client and drops the oldest messages when a client cannot keep up, so a slow
viewer loses frames and never slows the sender. Open Foxglove, "Open connection",
ws://127.0.0.1:PORT, and import deploy/foxglove_layout.json for the 3D scene, the ||e|| and
pose plots and the log.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from plant.record import resolve_record_path

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
DEFAULT_PORT = 8765
PAGE_PORT = 8766
BACKLOG = 256  # messages queued per client before the oldest are dropped
INSTALL_HINT = "the live view needs foxglove-sdk: pip install 'eciton[view]'"


@dataclass(frozen=True)
class Recorded:
    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    messages: list[tuple[int, bytes]]  # (log_ns, data), in file order


def read_channels(path: Path) -> list[Recorded]:
    """Every channel of a record with its schema and messages (a truncated file: what is there)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: dict[int, list[tuple[int, bytes]]] = {}
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels.setdefault(record.id, record)
                elif isinstance(record, Message):
                    messages.setdefault(record.channel_id, []).append(
                        (record.log_time, record.data)
                    )
        except Exception as exc:
            log.warning("%s: truncated (%s); serving what is there", path, type(exc).__name__)
    out = []
    for cid, channel in channels.items():
        schema = schemas.get(channel.schema_id)
        out.append(
            Recorded(
                channel.topic,
                schema.name if schema else "",
                schema.encoding if schema else "",
                schema.data if schema else b"",
                channel.message_encoding,
                messages.get(cid, []),
            )
        )
    return out


def _foxglove() -> Any:
    try:
        import foxglove
    except ModuleNotFoundError as exc:
        raise RuntimeError(INSTALL_HINT) from exc
    return foxglove


class RecordServer:
    """A Foxglove WebSocket server replaying one record. ``start()``, ``play()``, ``stop()``."""

    def __init__(self, path: Path, port: int = DEFAULT_PORT, speed: float = 1.0) -> None:
        if speed <= 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.path = path
        self.speed = speed
        self.channels = read_channels(path)
        self._fg = _foxglove()
        self._context = self._fg.Context()
        self._port = port
        self._server: Any = None
        self._sinks: dict[str, Any] = {}
        self.stopped = threading.Event()

    def start(self) -> int:
        """Start the server on 127.0.0.1; returns its port (0 asked: a free one)."""
        fg = self._fg
        self._server = fg.start_server(
            name=f"eciton {self.path.parent.name}",
            host=HOST,
            port=self._port,
            context=self._context,
            message_backlog_size=BACKLOG,
        )
        for ch in self.channels:
            schema = (
                fg.Schema(name=ch.schema_name, encoding=ch.schema_encoding, data=ch.schema_data)
                if ch.schema_name
                else None
            )
            self._sinks[ch.topic] = fg.Channel(
                ch.topic, schema=schema, message_encoding=ch.message_encoding,
                context=self._context,
            )  # fmt: skip
        return int(self._server.port)

    def play(self, loop: bool = False) -> int:
        """Send the messages at sim-time pace until done (or stop()); returns how many were sent."""
        merged = sorted(
            (log_ns, i, ch.topic, data)
            for ch in self.channels
            for i, (log_ns, data) in enumerate(ch.messages)
        )
        sent = 0
        while not self.stopped.is_set():
            start = time.monotonic()
            t0 = merged[0][0] if merged else 0
            for log_ns, _, topic, data in merged:
                due = start + (log_ns - t0) * 1e-9 / self.speed
                if self.stopped.wait(max(0.0, due - time.monotonic())):
                    return sent
                # the wall clock as log time: Foxglove's live view shows the latest messages
                self._sinks[topic].log(data, log_time=time.time_ns())
                sent += 1
            if not loop:
                break
        return sent

    def stop(self) -> None:
        self.stopped.set()
        if self._server is not None:
            self._server.stop()
            self._server = None


def record_messages(path: Path) -> list[tuple[int, str, bytes]]:
    """The record's own messages the browser page is drawn from, as (log_ns, topic, data)."""
    wanted = ("/scenario", "/state", "/forces", "/events")
    return [
        (log_ns, ch.topic, data)
        for ch in read_channels(path)
        if ch.topic in wanted
        for log_ns, data in ch.messages
    ]


def serve_page(path: Path, port: int, speed: float, loop: bool) -> int:
    """Play the record into the browser page until Ctrl-C; returns the frames published."""
    from deploy.live_view import FrameSlot, RecordFeed, ViewServer

    if speed <= 0:
        raise ValueError(f"speed must be positive, got {speed}")
    slot = FrameSlot()
    feed = RecordFeed(record_messages(path), slot)
    server = ViewServer(slot, port=port, title=f"eciton {path.parent.name}")
    server.start()
    print(f"serving {path} on {server.url} (open it in a browser); Ctrl-C to stop", flush=True)
    try:
        published = feed.play(speed=speed, loop=loop)
        print(f"played {published} frames; the last stays on the page", flush=True)
        threading.Event().wait()  # until Ctrl-C
    except KeyboardInterrupt:
        pass
    finally:
        feed.stop()
        server.stop()
    return 0


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "view",
        help="a recorded run in the browser (or the Foxglove app: --foxglove), on 127.0.0.1",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", metavar="RUN", help="a run record, run directory, or run name")
    p.add_argument(
        "--port", type=int, default=None, help=f"({PAGE_PORT}; --foxglove: {DEFAULT_PORT}; 0: free)"
    )
    p.add_argument(
        "--foxglove", action="store_true", help="serve Foxglove's WebSocket, not the page"
    )
    p.add_argument("--speed", type=float, default=1.0, help="playback speed (1: sim time)")
    p.add_argument("--loop", action="store_true", help="start over at the end, until Ctrl-C")
    p.set_defaults(func=_view_command)


def _view_command(args: argparse.Namespace) -> int:
    if not args.foxglove:
        try:
            path = resolve_record_path(args.run)
            port = PAGE_PORT if args.port is None else args.port
            return serve_page(path, port, args.speed, args.loop)
        except (FileNotFoundError, ValueError, OSError) as exc:
            print(f"eciton view: {exc}", file=sys.stderr)
            return 1
    try:
        port = DEFAULT_PORT if args.port is None else args.port
        server = RecordServer(resolve_record_path(args.run), port=port, speed=args.speed)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"eciton view: {exc}", file=sys.stderr)
        return 1
    try:
        port = server.start()
        print(f"serving {server.path} on ws://{HOST}:{port} (Foxglove: Open connection)")
        print("layout: deploy/foxglove_layout.json; Ctrl-C to stop", flush=True)
        sent = server.play(loop=args.loop)
        print(f"sent {sent} messages")
    finally:
        server.stop()
    return 0
