"""Helpers for tests that watch processes they did not start themselves (grandchildren)."""

from __future__ import annotations

import os
import select


def await_exit(pid: int, timeout: float) -> bool:
    """True once process ``pid`` (not necessarily our child) has exited, at most ``timeout`` s.

    Waits on a pidfd (Linux >= 5.3): no polling, no sleep.
    """
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        readable, _, _ = select.select([fd], [], [], timeout)
        return bool(readable)
    finally:
        os.close(fd)


def children(pid: int) -> list[int]:
    """The PIDs of a process's children (Linux: /proc/<pid>/task/*/children)."""
    out: list[int] = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            out += [int(c) for c in f.read().split()]
    return out
