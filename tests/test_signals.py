"""bus/signals.py: SIGTERM / SIGINT handled off the main thread, without taking a lock."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from bus.signals import StopSignals

REPO = Path(__file__).resolve().parents[1]
WAIT = 10.0  # [s] bound on every wait here


def test_a_signal_calls_on_stop_with_its_name_on_the_watcher_thread() -> None:
    calls: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
    with StopSignals(lambda name: calls.put((name, threading.current_thread().name)),
                     (signal.SIGUSR1,)):  # fmt: skip
        os.kill(os.getpid(), signal.SIGUSR1)
        name, thread = calls.get(timeout=WAIT)
    assert name == "SIGUSR1"
    assert thread == "stop-signals"  # not the main thread the handler ran on


def test_close_puts_the_previous_handler_back_and_ends_the_watcher() -> None:
    def previous(_signum: int, _frame: object) -> None:
        pass

    old = signal.signal(signal.SIGUSR1, previous)
    try:
        signals = StopSignals(lambda _name: None, (signal.SIGUSR1,)).install()
        assert signal.getsignal(signal.SIGUSR1) is not previous
        watchers = [t for t in threading.enumerate() if t.name == "stop-signals"]
        signals.close()
        assert signal.getsignal(signal.SIGUSR1) is previous
        assert watchers and not any(t.is_alive() for t in watchers)
    finally:
        signal.signal(signal.SIGUSR1, old)


def test_a_failing_on_stop_does_not_deafen_the_next_signal() -> None:
    calls: queue.SimpleQueue[str] = queue.SimpleQueue()

    def on_stop(name: str) -> None:
        calls.put(name)
        if calls.qsize() == 1:
            raise RuntimeError("the first stop fails")

    with StopSignals(on_stop, (signal.SIGUSR1,)):
        os.kill(os.getpid(), signal.SIGUSR1)
        assert calls.get(timeout=WAIT) == "SIGUSR1"
        os.kill(os.getpid(), signal.SIGUSR1)
        assert calls.get(timeout=WAIT) == "SIGUSR1"


def test_installing_twice_is_an_error() -> None:
    signals = StopSignals(lambda _name: None, (signal.SIGUSR1,)).install()
    try:
        with pytest.raises(RuntimeError, match="already installed"):
            signals.install()
    finally:
        signals.close()


# A main thread that waits on an Event in a tight loop, as the plant's real-time loop does
# every tick, while signals arrive as fast as they can be sent. With the handler setting the
# Event itself (HANDLER=1) a signal sooner or later lands while wait() holds the Event's lock
# and the process hangs or dies; with StopSignals it must always finish.
LOOPER = textwrap.dedent(
    """
    import os, signal, sys, threading, time
    from bus.signals import StopSignals

    ev = threading.Event()
    heard = [0]

    def on_stop(_name):
        heard[0] += 1
        ev.set()

    if os.environ.get("HANDLER") == "1":
        signal.signal(signal.SIGUSR1, lambda *_: on_stop("SIGUSR1"))
    else:
        StopSignals(on_stop, (signal.SIGUSR1,)).install()
    print("ready", flush=True)
    end = time.monotonic() + float(sys.argv[1])
    while time.monotonic() < end:
        ev.wait(1e-5)
        ev.clear()
    print("heard", heard[0], flush=True)
    """
)


def hammer(seconds: float, env: dict[str, str]) -> tuple[int | None, int, str]:
    """Run LOOPER for `seconds` under a stream of SIGUSR1: (exit code, None if it hung;
    signals sent; its output)."""
    child = subprocess.Popen(
        [sys.executable, "-c", LOOPER, str(seconds)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO), **env},
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        sent = 0
        end = time.monotonic() + seconds * 0.8
        while time.monotonic() < end:
            child.send_signal(signal.SIGUSR1)
            sent += 1
            time.sleep(0.0002)  # a pace for the signals, not a synchronisation
        try:
            out, _ = child.communicate(timeout=seconds + 5.0)
        except subprocess.TimeoutExpired:
            return None, sent, ""
        return child.returncode, sent, out
    finally:
        if child.poll() is None:
            child.kill()
        child.wait(timeout=WAIT)
        if child.stdout is not None:
            child.stdout.close()


def test_a_main_thread_waiting_in_a_tight_loop_survives_a_stream_of_signals() -> None:
    code, sent, out = hammer(2.0, {})
    assert code == 0, f"the process hung or failed (exit {code}) after {sent} signals"
    assert out.startswith("heard ")
    assert 0 < int(out.split()[1]) <= sent  # pending signals of one kind merge: fewer heard


def test_the_stream_breaks_a_handler_that_sets_the_event_itself() -> None:
    """The test above can fail: the pattern StopSignals replaced does, in the same harness
    (killed by a signal after a RecursionError of handlers nested in the blocked one, or hung).
    Whether a signal lands inside wait()'s lock is a matter of timing, and a loaded machine
    sends fewer signals in the same time: up to four tries, one break is enough."""
    tries = []
    for _ in range(4):
        code, sent, out = hammer(2.0, {"HANDLER": "1"})
        if code != 0 or not out.startswith("heard "):
            return
        tries.append(f"survived {sent} signals: {out!r}")
    raise AssertionError("; ".join(tries))
