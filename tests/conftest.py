"""Every test ends with no process of its own left running.

The pytest process makes itself a child subreaper (Linux prctl), so a process orphaned by a
test (a record writer whose plant was killed, an agent whose host died) is re-parented to it and
stays visible as a descendant. Around each test the fixture reads the descendants from /proc
(children of our PID, recursively: a few small reads); a process there after the test that was
not there before fails that test, named with its PID and command line, and is ended (SIGTERM,
a bounded wait, SIGKILL) so that one leak does not spill into the next test. Processes are
chosen by ancestry only, never by name.

The one process the pytest process keeps on purpose, multiprocessing's resource tracker (it
starts with the first spawned ``multiprocessing`` child and lives until pytest exits), is
started before the first test and never counted: should a test's signal end it, multiprocessing
starts a new one, known by the pid multiprocessing holds for it.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
from collections.abc import Iterator
from multiprocessing import resource_tracker

import pytest

from tests.processes import await_exit, children

PR_SET_CHILD_SUBREAPER = 36
TERM_WAIT = 3.0  # [s] for a leaked process to exit on SIGTERM before SIGKILL
KILL_WAIT = 2.0  # [s] for it to exit on SIGKILL


def _become_subreaper() -> None:
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)


_become_subreaper()
resource_tracker.ensure_running()


def _state(pid: int) -> str | None:
    """The process's state letter (R, S, Z, ...), None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None


def descendants(pid: int) -> set[int]:
    """Every live (not zombie) descendant of ``pid``."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        parent = todo.pop()
        try:
            kids = children(parent)
        except (FileNotFoundError, ProcessLookupError):
            continue
        for kid in kids:
            if kid not in out:
                out.add(kid)
                todo.append(kid)
    return {p for p in out if _state(p) not in (None, "Z")}


def command_line(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip() or "?"
    except (FileNotFoundError, ProcessLookupError):
        return "(gone)"


def _reap_new_zombies(me: int, before: set[int]) -> None:
    """Reap our zombie children that were not there before the test: orphans re-parented to
    us, and children whose Popen was never waited on (both past any use by then: the test and
    its fixtures are done)."""
    try:
        kids = children(me)
    except (FileNotFoundError, ProcessLookupError):
        return
    for kid in kids:
        if kid not in before and _state(kid) == "Z":
            with contextlib.suppress(ChildProcessError):
                os.waitpid(kid, os.WNOHANG)


def end_processes(pids: set[int]) -> None:
    """SIGTERM, wait up to TERM_WAIT, SIGKILL what is left, wait up to KILL_WAIT."""
    for sig, wait in ((signal.SIGTERM, TERM_WAIT), (signal.SIGKILL, KILL_WAIT)):
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, sig)
        pids = {pid for pid in pids if not await_exit(pid, wait)}
        if not pids:
            return


@pytest.fixture(autouse=True)
def no_leaked_processes(request: pytest.FixtureRequest) -> Iterator[None]:
    """Fail the test that leaves a process of its own running, then end that process."""
    me = os.getpid()
    before = descendants(me)
    yield
    _reap_new_zombies(me, before)
    leaked = descendants(me) - before - {resource_tracker._resource_tracker._pid}
    if not leaked:
        return
    described = {pid: command_line(pid) for pid in sorted(leaked)}
    for pid in leaked:  # a stopped process would ignore SIGTERM until continued
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGCONT)
    end_processes(leaked)
    _reap_new_zombies(me, before)
    lines = "\n".join(f"  pid {pid}: {cmd}" for pid, cmd in described.items())
    pytest.fail(f"{request.node.nodeid} left processes running:\n{lines}", pytrace=False)
