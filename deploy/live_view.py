"""The browser view of a run: a self-contained page on 127.0.0.1, fed live or from a record.

Three parts, each testable alone:

- ``FrameComposer`` turns record-shaped messages (/scenario, /state, /forces, /events, as the
  recorder encodes them) into page frames with plant/scene.py's SceneBuilder, so the page draws
  the same /tf and /scene that Foxglove draws (``page_frame``), plus ``t``, ``seq``, ``||e||``,
  the ||e|| history, the latest events and a fixed view box.
- ``FrameSlot`` holds the newest frame only. Its producer never waits for a consumer; a
  consumer asks for a frame newer than the one it has and gets the newest, so a viewer that
  cannot keep up skips frames (``FrameSlot.published`` against what a consumer got).
- ``ViewServer`` serves deploy/view_page.html (canvas 2D, no external script: it works
  offline), ``/frame.json`` (the newest frame, polled) and ``/frames`` (server-sent events: the
  newest frame whenever there is one newer than the last sent).

``LiveFeed`` is the live source: a bus client with the run's observer credentials that follows
``plant/view`` (PlantView: a tick's pose, error and the forces that acted on it, published by
the plant at most 30 times per wall second from a thread of its own) and ``plant/events``,
and composes a frame on its own thread at each view message. It subscribes to no agent's
key: the plant, as the agents' router, would deliver each force a second time to it. Its
Zenoh callbacks only store; nothing it does is on the plant's tick. ``RecordFeed`` plays a
finished record into a slot at sim-time pace and then holds its last frame.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import Iterable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from bus.keys import RunKeys
from bus.messages import PlantEvent, PlantView
from bus.session import Bus, BusConfig
from plant.scene import TOPIC_LOG, TOPIC_SCENE, TOPIC_TF, SceneBuilder, page_frame

logger = logging.getLogger(__name__)

HOST = "127.0.0.1"
HISTORY_POINTS = 600  # ||e|| samples kept for the page's plot (older ones thinned out)
EVENTS_KEPT = 12  # latest log lines the page lists
CONNECT_TIMEOUT = 20.0  # [s]
SSE_WAIT = 1.0  # [s] an SSE stream sends a comment after this long without a frame
VIEW_MARGIN = 1.6  # the view box reaches this many R beyond the start pose and the target


def _dumps(msg: dict) -> bytes:
    return json.dumps(msg, separators=(",", ":")).encode()


class FrameComposer:
    """Record-shaped messages in, page frames out (see the module doc)."""

    def __init__(self, scenario: dict | None = None) -> None:
        self.builder = SceneBuilder()
        self.transform: dict | None = None
        self._pending_tf: dict | None = None
        self.state: dict | None = None
        self.history: list[list[float]] = []
        self.events: collections.deque[str] = collections.deque(maxlen=EVENTS_KEPT)
        self.view: list[float] | None = None
        if scenario is not None:
            self.feed("/scenario", 0, _dumps(scenario))

    def feed(self, topic: str, log_ns: int, data: bytes) -> dict | None:
        """Feed one record message; returns a frame when the scene builder drew one."""
        out = list(self.builder.feed(topic, log_ns, data))  # the last tick's scene first
        frame = self._take(out)
        if topic == "/state":
            self.state = json.loads(data)
            frame = self._take_later(frame)
        return frame

    def flush(self) -> dict | None:
        """The frame of the last tick fed, forced out."""
        return self._take(self.builder.finish())

    def _take_later(self, frame: dict | None) -> dict | None:
        """Apply the /tf of a new tick, held back until its own state is known."""
        if self._pending_tf is not None:
            self.transform, self._pending_tf = self._pending_tf, None
        return frame

    def _take(self, out: Iterable[tuple[str, int, bytes]]) -> dict | None:
        frame = None
        for topic, _, data in out:
            if topic == TOPIC_TF:
                self._pending_tf = json.loads(data)
            elif topic == TOPIC_LOG:
                self.events.append(json.loads(data)["message"])
            elif topic == TOPIC_SCENE and self.transform is not None:
                frame = self._frame(json.loads(data))
        return frame

    def _frame(self, scene: dict) -> dict:
        assert self.transform is not None
        frame = page_frame(self.transform, scene)
        state = self.state or {}
        e = state.get("e") or [math.nan] * 3
        e_norm = math.sqrt(sum(float(v) ** 2 for v in e))
        t = float(state.get("t", 0.0))
        if math.isfinite(e_norm):
            self.history.append([round(t, 4), round(e_norm, 6)])
            if len(self.history) > HISTORY_POINTS:
                self.history = self.history[::2]
        if self.view is None:
            self.view = self._view_box(frame)
        frame.update(
            t=t,
            seq=int(state.get("seq", -1)),
            e_norm=e_norm if math.isfinite(e_norm) else None,
            history=list(self.history),
            events=list(self.events),
            view=self.view,
        )
        return frame

    @staticmethod
    def _view_box(frame: dict) -> list[float]:
        """A square [xmin, ymin, xmax, ymax] around the first pose and the target."""
        R = frame["R"] or 0.2
        points = [frame["pose"][:2]] + ([frame["target"][:2]] if frame["target"] else [])
        xs, ys = [p[0] for p in points], [p[1] for p in points]
        cx, cy = (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2
        half = max(max(xs) - min(xs), max(ys) - min(ys)) / 2 + VIEW_MARGIN * R
        return [cx - half, cy - half, cx + half, cy + half]


class FrameSlot:
    """The newest frame, encoded once; a consumer never holds the producer up."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._seq = 0
        self._data = b"null"
        self.closed = False

    @property
    def published(self) -> int:
        """How many frames have been published."""
        with self._cond:
            return self._seq

    def publish(self, frame: dict) -> int:
        data = json.dumps(frame, separators=(",", ":")).encode()  # NaN-free: see FrameComposer
        with self._cond:
            self._seq += 1
            self._data = data
            self._cond.notify_all()
            return self._seq

    def latest(self) -> tuple[int, bytes]:
        with self._cond:
            return self._seq, self._data

    def wait_newer(self, seq: int, timeout: float) -> tuple[int, bytes] | None:
        """The newest frame if it is newer than ``seq`` (waiting up to ``timeout``), else None."""
        with self._cond:
            self._cond.wait_for(lambda: self._seq > seq or self.closed, timeout)
            return (self._seq, self._data) if self._seq > seq else None

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


def page_html() -> bytes:
    return resources.files("deploy").joinpath("view_page.html").read_bytes()


class ViewServer:
    """http.server on 127.0.0.1 serving the page and ``slot``'s frames. ``start()``, ``stop()``."""

    def __init__(self, slot: FrameSlot, port: int = 0, title: str = "eciton") -> None:
        self.slot = slot
        self.sent: dict[int, int] = {}  # SSE stream number -> frames sent on it
        page = page_html().replace(b"__TITLE__", title.encode())
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, fmt: str, *args: Any) -> None:
                logger.debug("view: " + fmt, *args)

            def _send(self, body: bytes, kind: str) -> None:
                self.send_response(200)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                path = self.path.split("?")[0]
                if path in ("/", "/index.html"):
                    self._send(page, "text/html; charset=utf-8")
                elif path == "/frame.json":
                    self._send(server.slot.latest()[1], "application/json")
                elif path == "/frames":
                    self._stream()
                else:
                    self.send_error(404)

            def _stream(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                number = len(server.sent)
                server.sent[number] = 0
                seq = 0
                try:
                    while not server.slot.closed:
                        newer = server.slot.wait_newer(seq, SSE_WAIT)
                        if newer is None:
                            self.wfile.write(b": idle\n\n")
                        else:
                            seq, data = newer
                            self.wfile.write(b"data: " + data + b"\n\n")
                            server.sent[number] += 1
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    pass

        self._httpd = ThreadingHTTPServer((HOST, port), Handler)
        self._httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}/"

    def start(self) -> int:
        self._thread = threading.Thread(target=self._httpd.serve_forever, daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        self.slot.close()
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def compose_view(
    composer: FrameComposer, view: PlantView, events: Iterable[PlantEvent] = ()
) -> dict | None:
    """The page frame of one PlantView (after ``events``), drawn as the record's tick would be.

    Each frame's agents carry ``force_seq``: the state seq their force was computed from.
    """
    log_ns = round(view.t * 1e9)
    for ev in events:
        record = {"t": ev.t, "kind": ev.kind, "agent_id": ev.agent_id, "detail": ev.detail}
        composer.feed("/events", min(log_ns, round(ev.t * 1e9)), _dumps(record))
    acting = {}
    for agent_id, force in view.forces.items():
        # an agent that joined before the view saw its join event: joined now
        composer.builder.presence.setdefault(agent_id, "join")
        acting[agent_id] = {"f": list(force.f), "r": list(force.r), "state_seq": force.state_seq}
    record_state = {"seq": view.seq, "t": view.t, "pose": list(view.pose), "e": list(view.e)}
    composer.feed("/state", log_ns, _dumps(record_state))
    composer.feed("/forces", log_ns, _dumps({"t": view.t, "seq": view.seq, "forces": acting}))
    frame = composer.flush()
    if frame is not None:
        seqs = {a: f["state_seq"] for a, f in acting.items()}
        for agent in frame["agents"]:
            agent["force_seq"] = seqs.get(agent["id"])
        frame["omitted"] = view.omitted  # acting agents beyond one message, not drawn
    return frame


class LiveFeed:
    """A running swarm's frames into a FrameSlot, off the bus (see the module doc)."""

    def __init__(
        self,
        keys: RunKeys,
        endpoint: str,
        scenario: dict,
        slot: FrameSlot,
        credentials_file: str | None = None,
    ) -> None:
        self.slot = slot
        self.composer = FrameComposer(scenario)
        self._lock = threading.Lock()
        self._view: PlantView | None = None
        self._events: list[PlantEvent] = []
        self._new = threading.Event()
        self._stop = threading.Event()
        self.bus = Bus(
            BusConfig(
                mode="client",
                connect=(endpoint,),
                connect_timeout_ms=int(CONNECT_TIMEOUT * 1000),
                credentials_file=credentials_file,
            )
        )
        self.bus.subscribe(keys.view, PlantView, self._on_view)
        self.bus.subscribe(keys.events, PlantEvent, self._on_event)
        self._thread = threading.Thread(target=self._loop, name="live-view", daemon=True)
        self._thread.start()

    def _on_view(self, _key: str, msg: PlantView) -> None:
        with self._lock:
            self._view = msg
        self._new.set()

    def _on_event(self, _key: str, msg: PlantEvent) -> None:
        with self._lock:
            self._events.append(msg)

    def _loop(self) -> None:
        while not self._stop.is_set():
            if not self._new.wait(0.2):
                continue
            self._new.clear()
            try:
                frame = self.compose()
            except Exception:  # a bad frame must not end the view
                logger.exception("live view: composing a frame failed")
                continue
            if frame is not None:
                self.slot.publish(frame)

    def compose(self) -> dict | None:
        """One frame from the newest view message and the events since the last."""
        with self._lock:
            view, events, self._events = self._view, self._events, []
            self._view = None
        if view is None:
            return None
        return compose_view(self.composer, view, events)

    def close(self) -> None:
        self._stop.set()
        self._new.set()
        self._thread.join(timeout=5.0)
        self.bus.close(timeout=2.0)


class RecordFeed:
    """A finished record's frames into a FrameSlot at sim-time pace; the last one stays."""

    def __init__(self, messages: list[tuple[int, str, bytes]], slot: FrameSlot) -> None:
        self.messages = sorted(messages, key=lambda m: m[0])  # (log_ns, topic, data)
        self.slot = slot
        self.stopped = threading.Event()

    def play(self, speed: float = 1.0, loop: bool = False) -> int:
        """Publish the record's frames until done (or stop()); returns how many."""
        published = 0
        while not self.stopped.is_set():
            composer = FrameComposer()
            start = time.monotonic()
            t0 = self.messages[0][0] if self.messages else 0
            for log_ns, topic, data in self.messages:
                frame = composer.feed(topic, log_ns, data)
                if frame is None:
                    continue
                due = start + (log_ns - t0) * 1e-9 / speed
                if self.stopped.wait(max(0.0, due - time.monotonic())):
                    return published
                self.slot.publish(frame)
                published += 1
            last = composer.flush()
            if last is not None:
                self.slot.publish(last)
                published += 1
            if not loop:
                break
        return published

    def stop(self) -> None:
        self.stopped.set()


class LiveView:
    """``eciton run --view``: the page server, started at once, and the run's LiveFeed, attached
    once the plant is up (``attach``, the Launcher's ``on_plant_up``) and before the agents
    start, so the view sees them join. ``close()`` ends both."""

    def __init__(self, port: int = 0) -> None:
        self.slot = FrameSlot()
        self.server = ViewServer(self.slot, port=port)
        self.server.start()
        self.feed: LiveFeed | None = None

    @property
    def url(self) -> str:
        return self.server.url

    def attach(self, launcher: Any) -> None:
        """Follow the launcher's run (deploy.launcher.Launcher) with its observer credentials."""
        from bus.security import OBSERVER_USER

        secrets = launcher.secrets
        self.feed = LiveFeed(
            launcher.keys,
            launcher.endpoint,
            launcher.spec.scenario(),
            self.slot,
            None if secrets is None else str(secrets.credentials(OBSERVER_USER)),
        )

    def close(self) -> None:
        if self.feed is not None:
            self.feed.close()
            self.feed = None
        self.server.stop()
