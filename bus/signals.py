"""SIGTERM / SIGINT for an Eciton process, handled off the main thread and without locks.

Every Eciton process stops on SIGTERM or SIGINT by setting a `threading.Event` its loops wait
on. Setting it from a signal handler is unsafe: Python runs the handler in the main thread
between two bytecodes, and if that thread is inside `Event.wait()` at the moment it holds the
Event's (non-reentrant) lock, `Event.set()` in the handler waits forever for a lock its own
thread holds. A loop that waits on the Event every tick (the plant's, the floor probe's) meets
that window sooner or later, and then never stops.

`StopSignals` keeps the handler to one call that is documented as safe there,
`queue.SimpleQueue.put`, and calls `on_stop(name)` from its own watcher thread, where taking
locks is ordinary. The signal mask is left alone, so the processes this one starts (the
plant's record writer) get SIGTERM as any process does.

This lives in bus/ because bus/ is the layer every Eciton process shares (as scheduling.py);
it knows no physics and no Zenoh.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
from collections.abc import Callable, Iterable
from types import FrameType, TracebackType

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
WATCH_POLL = 1.0  # [s] the watcher's longest wait before it checks whether it is closed
CLOSE_TIMEOUT = 2.0  # [s] at most this long for the watcher thread to end

logger = logging.getLogger(__name__)


class StopSignals:
    """While installed, each of ``signals`` calls ``on_stop(name)`` on a watcher thread.

    Install from the main thread (Python sets handlers only there), as a context manager or
    with install() / close(); close() puts the previous handlers back. ``on_stop`` is called
    once per signal received (a second SIGINT calls it again), with e.g. "SIGTERM".
    """

    def __init__(
        self, on_stop: Callable[[str], None], signals: Iterable[int] = STOP_SIGNALS
    ) -> None:
        self.on_stop = on_stop
        self.signals = tuple(signal.Signals(s) for s in signals)
        self._received: queue.SimpleQueue[int | None] = queue.SimpleQueue()
        self._previous: dict[signal.Signals, object] = {}
        self._watcher: threading.Thread | None = None

    def _handler(self, signum: int, _frame: FrameType | None) -> None:
        self._received.put(signum)  # SimpleQueue.put is reentrant: safe in a signal handler

    def _watch(self) -> None:
        while True:
            try:
                signum = self._received.get(timeout=WATCH_POLL)
            except queue.Empty:
                continue
            if signum is None:
                return  # closed
            name = signal.Signals(signum).name
            try:
                self.on_stop(name)
            except Exception:  # the next signal must still be heard
                logger.exception("stopping on %s failed", name)

    def install(self) -> StopSignals:
        if self._watcher is not None:
            raise RuntimeError("StopSignals is already installed")
        self._watcher = threading.Thread(target=self._watch, name="stop-signals", daemon=True)
        self._watcher.start()
        for sig in self.signals:
            self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def close(self) -> None:
        """Put the previous handlers back and end the watcher (bounded wait)."""
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)  # type: ignore[arg-type]
        self._previous.clear()
        if self._watcher is not None:
            self._received.put(None)
            self._watcher.join(timeout=CLOSE_TIMEOUT)
            self._watcher = None

    def __enter__(self) -> StopSignals:
        return self.install()

    def __exit__(
        self,
        _type: type[BaseException] | None,
        _value: BaseException | None,
        _tb: TracebackType | None,
    ) -> None:
        self.close()
