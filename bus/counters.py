"""Thread-safe counts a Bus keeps (rejected messages by reason, traffic on a key) and the
rate-limited warning it logs each rejection through."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field


class RejectionCounter:
    """Thread-safe counts of rejected messages by reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def count(self, reason: str) -> int:
        """Add one rejection for ``reason``; returns the new count for that reason."""
        with self._lock:
            n = self._counts.get(reason, 0) + 1
            self._counts[reason] = n
            return n

    def get(self, reason: str) -> int:
        """Current count for ``reason`` (0 if never seen)."""
        with self._lock:
            return self._counts.get(reason, 0)

    def snapshot(self) -> dict[str, int]:
        """A copy of the counts, by reason."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        """Sum over all reasons."""
        with self._lock:
            return sum(self._counts.values())


class TrafficCounter:
    """Thread-safe count of messages and bytes seen by ``Bus.count_traffic``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.messages = 0
        self.bytes = 0

    def add(self, size: int) -> None:
        with self._lock:
            self.messages += 1
            self.bytes += size

    def snapshot(self) -> tuple[int, int]:
        with self._lock:
            return self.messages, self.bytes


@dataclass
class RateLimitedLog:
    """Logs a warning per reason to ``logger`` at most once per ``interval_s``, saying how many
    it skipped."""

    interval_s: float
    logger: logging.Logger
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _last: dict[str, float] = field(default_factory=dict)
    _skipped: dict[str, int] = field(default_factory=dict)

    def warn(self, reason: str, msg: str, *args: object, exc_info: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(reason)
            if last is not None and now - last < self.interval_s:
                self._skipped[reason] = self._skipped.get(reason, 0) + 1
                return
            skipped = self._skipped.pop(reason, 0)
            self._last[reason] = now
        if skipped:
            msg += " (%d more %s since the last report)"
            args = (*args, skipped, reason)
        self.logger.warning(msg, *args, exc_info=exc_info)
