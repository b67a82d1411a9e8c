"""`eciton bench callbacks`: what a received message costs, by the thread its Python runs on.

A publisher process puts plant states at a fixed rate (`--rate`, 500/s by default); this process
subscribes to them on a `bus.Bus` and does nothing with each but decode it and count it. The
subscriber's handler runs either on the Python thread that zenoh-python hands each sample to
(zenoh's default, `Bus.subscribe`) or on Zenoh's network thread itself
(`Bus.subscribe(on_zenoh_thread=True)`, which keeps that thread's Python thread state, see
`bus.session.keep_python_thread_state`). The figures are this process's CPU time and voluntary
context switches (thread wake-ups) per message, from the first message to the last; the modes
alternate, `--repeat` rounds of both. On a VM that halts idle vCPUs a wake-up costs tens of
microseconds, which is why an agent at 100 Hz spends far more CPU than its Python work.

Measures and reports; it asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass

from bus.keys import RunKeys
from bus.messages import PlantEvent, PlantState
from bus.session import Bus, BusConfig, free_loopback_port, loopback_endpoint

MODES = ("python-thread", "zenoh-thread")
PUBLISHER_WAIT = 30.0  # [s] for the publisher to find this subscriber and send everything
CHILD_EXIT_WAIT = 10.0  # [s] for the publisher to exit once done (then it is killed)
STRAGGLER_WAIT = 5.0  # [s] after the end event, for states still being handed over


@dataclass(frozen=True)
class Result:
    mode: str
    messages: int
    cpu_us_per_message: float
    wakeups_per_message: float


def _state(seq: int) -> PlantState:
    return PlantState(seq, seq * 0.01, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), (1.0, 2.0, 0.5), (0, 0, 0))


def publish(endpoint: str, run: str, messages: int, rate: float) -> int:
    """The publisher process: `messages` states at `rate` per second, then an end event."""
    keys = RunKeys(run)
    with Bus(BusConfig(connect=(endpoint,))) as bus:
        states, events = bus.publisher(keys.state), bus.publisher(keys.events)
        if not (states.wait_for_subscribers(PUBLISHER_WAIT) and events.wait_for_subscribers(1.0)):
            print("bench callbacks: no subscriber", file=sys.stderr)
            return 1
        start, period = time.monotonic(), 1.0 / rate
        for seq in range(messages):
            delay = start + seq * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            states.put(_state(seq))
        events.put(PlantEvent("end", messages * period))
        bus.close(timeout=2.0)
    return 0


def measure(mode: str, messages: int, rate: float) -> Result:
    """One round: a publisher process, this process subscribed in `mode`."""
    port = free_loopback_port()
    run = f"bench-cb-{os.getpid()}-{port}"
    endpoint = loopback_endpoint(port)
    # The child starts before this process opens a session (never fork or spawn from one).
    child = subprocess.Popen(
        [sys.executable, "-m", "deploy.bench.callbacks", "--publish", endpoint, run,
         str(messages), str(rate)],
        start_new_session=True,
    )  # fmt: skip
    try:
        result = _subscribe(mode, endpoint, run, messages)
    except BaseException:  # Ctrl-C included: the publisher goes at once
        child.kill()
        child.wait(CHILD_EXIT_WAIT)
        raise
    try:
        child.wait(CHILD_EXIT_WAIT)
    except subprocess.TimeoutExpired:
        child.kill()
        child.wait(CHILD_EXIT_WAIT)
    return result


class _Window:
    """What the handlers saw: messages counted, and this process's usage at the first state and
    at the last."""

    def __init__(self) -> None:
        self.count = 0
        self.start: resource.struct_rusage | None = None
        self.end: resource.struct_rusage | None = None


def _subscribe(mode: str, endpoint: str, run: str, messages: int) -> Result:
    keys = RunKeys(run)
    seen, all_in, ended = _Window(), threading.Event(), threading.Event()

    # The window closes on the last state itself: zenoh-python hands each subscription's
    # samples to a thread of its own, so the end event may be handled before the states.
    def on_state(_key: str, _msg: PlantState) -> None:
        if seen.start is None:
            seen.start = resource.getrusage(resource.RUSAGE_SELF)
        seen.count += 1
        if seen.count == messages:
            seen.end = resource.getrusage(resource.RUSAGE_SELF)
            all_in.set()

    def on_event(_key: str, msg: PlantEvent) -> None:
        if msg.kind == "end":
            ended.set()

    with Bus(BusConfig(listen=(endpoint,))) as bus:
        on_zenoh_thread = mode == "zenoh-thread"
        bus.subscribe(keys.state, PlantState, on_state, on_zenoh_thread=on_zenoh_thread)
        bus.subscribe(keys.events, PlantEvent, on_event, on_zenoh_thread=on_zenoh_thread)
        if not ended.wait(PUBLISHER_WAIT + messages / 50.0):
            raise RuntimeError(f"bench callbacks: the publisher did not finish ({mode})")
        if not all_in.wait(STRAGGLER_WAIT):  # some were lost: close the window on what came
            seen.end = resource.getrusage(resource.RUSAGE_SELF)
        bus.close(timeout=2.0)
    start, end, counted = seen.start, seen.end, seen.count - 1  # from the first message on
    if start is None or end is None or counted < 1:
        raise RuntimeError(f"bench callbacks: only {seen.count} messages arrived ({mode})")
    cpu = (end.ru_utime - start.ru_utime) + (end.ru_stime - start.ru_stime)
    return Result(mode, seen.count, 1e6 * cpu / counted, (end.ru_nvcsw - start.ru_nvcsw) / counted)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "callbacks",
        help="CPU and thread wake-ups per received message, by the thread Python runs on",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--messages", type=int, default=3000, help="messages per round (3000)")
    p.add_argument("--rate", type=float, default=500.0, help="messages per second (500)")
    p.add_argument("--repeat", type=int, default=3, help="rounds of both modes, alternating (3)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.messages < 2 or not args.rate > 0 or args.repeat < 1:
        print("eciton bench callbacks: need --messages >= 2, --rate > 0, --repeat >= 1",
              file=sys.stderr)  # fmt: skip
        return 2
    results = []
    for round_ in range(args.repeat):
        for mode in MODES:
            if not args.json:
                print(f"round {round_ + 1}/{args.repeat}: {mode} ...", file=sys.stderr)
            results.append(measure(mode, args.messages, args.rate))
    if args.json:
        print(json.dumps({"rate": args.rate, "results": [asdict(r) for r in results]}))
        return 0
    print(f"{'mode':<15}{'messages':>10}{'CPU us/msg':>12}{'wake-ups/msg':>14}")
    for r in results:
        print(f"{r.mode:<15}{r.messages:>10}{r.cpu_us_per_message:>12.1f}"
              f"{r.wakeups_per_message:>14.2f}")  # fmt: skip
    medians = {
        mode: statistics.median(r.cpu_us_per_message for r in results if r.mode == mode)
        for mode in MODES
    }
    print(
        f"median CPU per message: {medians['python-thread']:.1f} us on zenoh-python's thread, "
        f"{medians['zenoh-thread']:.1f} us on Zenoh's own "
        f"({medians['zenoh-thread'] / medians['python-thread']:.2f}x)"
    )
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--publish":
        _, _, endpoint_arg, run_arg, messages_arg, rate_arg = sys.argv
        sys.exit(publish(endpoint_arg, run_arg, int(messages_arg), float(rate_arg)))
    print("usage: eciton bench callbacks (this module's --publish is for its own child)")
    sys.exit(2)
