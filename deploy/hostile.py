"""Hostile processes for fault runs: a babbler flooding a run's keys with refused messages.

    python -m deploy.hostile babble --run RUN --connect ENDPOINT [--credentials FILE]
        [--rate HZ] [--duration S] [--as ID] [--victim ID ...]

The babbler opens one client session and cycles through bus.garbage.BABBLE at ``--rate``
messages per second (agent_fw.faults.BABBLE_RATE by default): garbage bytes, valid msgpack of
the wrong schema, NaN, infinite and huge forces, another agent's id on its own key, forces on a
live agent's key. It puts them under its own id (``--as``; by default its credentials' user,
else ``babbler``) and, for the kinds aimed at another agent, at each victim in turn: the
``--victim`` ids, or else every agent the plant's ``join`` events name. It never declares a
token, so it is never a member and nothing it sends can act on the object.

In a secured run it is an insider: it logs in with a spare agent credential
(bus.security.RunSecrets, ``spare/<id>.cred``), so Zenoh lets it in and its access control
keeps it to its own id's keys; what it aims at a victim's key is dropped by Zenoh before the
plant sees it. An outsider without credentials cannot open a session at all: the babbler then
exits with code 2 before sending anything.

It exits by itself after ``--duration`` s of wall time, on SIGTERM or SIGINT, or when its
parent process dies, and prints one JSON line with what it sent of each kind.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from agent_fw.faults import BABBLE_RATE
from bus.garbage import BABBLE
from bus.keys import RunKeys, validate_agent_id
from bus.messages import PlantEvent
from bus.security import Credentials
from bus.session import Bus, BusConfig, BusError
from bus.signals import StopSignals

logger = logging.getLogger(__name__)

DEFAULT_ID = "babbler"
DEFAULT_DURATION = 60.0  # [s] wall
CONNECT_TIMEOUT = 10.0  # [s] it may start before the plant listens (a launcher's side process)
DEFAULT_VICTIM = "a0"  # until a join event names one
SLICE = 0.005  # [s] it sends what is due, then sleeps at most this long


def babbler_argv(
    python: str,
    run: str,
    endpoint: str,
    credentials: str | os.PathLike[str] | None = None,
    rate: float = BABBLE_RATE,
    duration: float = DEFAULT_DURATION,
) -> list[str]:
    """The command line of a babbler on run ``run`` at ``endpoint`` (``credentials``: a
    credentials file, a spare agent's in a secured run; None in a run without)."""
    argv = [
        python, "-m", "deploy.hostile", "babble",
        "--run", run,
        "--connect", endpoint,
        "--rate", repr(float(rate)),
        "--duration", repr(float(duration)),
    ]  # fmt: skip
    if credentials is not None:
        argv += ["--credentials", str(credentials)]
    return argv


class Babbler:
    """Sends the k-th message of the cycle at ``k / rate`` s; tracks the victims it aims at."""

    def __init__(self, bus: Bus, run: str, own: str, victims: tuple[str, ...], rate: float):
        self.bus = bus
        self.keys = RunKeys(run)
        self.own = own
        self.rate = rate
        self.fixed_victims = victims
        self.joined: list[str] = []  # agents the plant's join events named, in order
        self.lock = threading.Lock()
        self.sent: Counter[str] = Counter()
        self.failed = 0
        if not victims:
            bus.subscribe(self.keys.events, PlantEvent, self._on_event)

    def _on_event(self, _key: str, msg: PlantEvent) -> None:
        if msg.kind == "join" and msg.agent_id and msg.agent_id != self.own:
            with self.lock:
                if msg.agent_id not in self.joined:
                    self.joined.append(msg.agent_id)

    def victim(self, k: int) -> str:
        with self.lock:
            victims = self.fixed_victims or tuple(self.joined) or (DEFAULT_VICTIM,)
        return victims[k % len(victims)]

    def send(self, k: int) -> None:
        """The k-th message: kind k mod len(BABBLE)."""
        kind = BABBLE[k % len(BABBLE)]
        victim = self.victim(k // len(BABBLE))
        key = kind.key_expr(self.keys, self.own, victim)
        try:
            self.bus.put_raw(key, kind.payload(self.own, victim, k))
        except BusError:
            self.failed += 1
            return
        self.sent[kind.name] += 1

    def run(self, duration: float, stop: threading.Event, parent: int) -> int:
        """Babble until ``duration`` s pass, ``stop`` is set or the parent goes; messages sent."""
        start = time.monotonic()
        k = 0
        while not stop.is_set() and os.getppid() == parent:
            now = time.monotonic()
            if now - start >= duration:
                break
            due = min(int((now - start) * self.rate) + 1, int(duration * self.rate))
            while k < due and not stop.is_set():
                self.send(k)
                k += 1
            stop.wait(min(SLICE, max(0.0, start + k / self.rate - time.monotonic())))
        return k


def babble(args: argparse.Namespace) -> int:
    parent = os.getppid()
    own = args.own
    if own is None and args.credentials is not None:
        try:
            own = Credentials.read(args.credentials).user
        except ValueError as exc:
            print(f"babbler: error: {exc}", file=sys.stderr)
            return 2
    own = validate_agent_id(own or DEFAULT_ID)
    config = BusConfig(
        mode="client",
        connect=(args.connect,),
        connect_timeout_ms=int(args.connect_timeout * 1000),
        credentials_file=args.credentials,
    )
    stop = threading.Event()
    try:
        with StopSignals(lambda _name: stop.set()), Bus(config) as bus:
            babbler = Babbler(bus, args.run, own, tuple(args.victim), args.rate)
            started = time.monotonic()
            total = babbler.run(args.duration, stop, parent)
            wall = time.monotonic() - started
            sent, failed = dict(babbler.sent), babbler.failed
    except BusError as exc:
        print(f"babbler: error: {exc}", file=sys.stderr)
        return 2
    report = {"babbler": own, "messages": total, "wall_s": wall, "failed": failed, "sent": sent}
    print(json.dumps(report), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.hostile", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("babble", help="flood a run's keys with messages the protocol refuses")
    p.add_argument("--run", required=True, help="the run name (keys under eciton/<run>/)")
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="the plant's endpoint")
    p.add_argument(
        "--credentials",
        default=None,
        metavar="FILE",
        help="a user:password file (0600): a spare agent credential in a secured run",
    )
    p.add_argument(
        "--rate", type=float, default=BABBLE_RATE, help=f"messages per s ({BABBLE_RATE:g})"
    )
    p.add_argument(
        "--duration",
        type=float,
        default=DEFAULT_DURATION,
        help=f"stop after this long [s wall] ({DEFAULT_DURATION:g})",
    )
    p.add_argument(
        "--as",
        dest="own",
        default=None,
        metavar="ID",
        help=f"the id it babbles as (default: its credentials' user, else {DEFAULT_ID})",
    )
    p.add_argument(
        "--victim",
        action="append",
        default=[],
        metavar="ID",
        help="an agent whose key and id it aims at (repeatable; default: every joined agent)",
    )
    p.add_argument(
        "--connect-timeout",
        type=float,
        default=CONNECT_TIMEOUT,
        help=f"keep trying to reach the plant this long on start [s] ({CONNECT_TIMEOUT:g})",
    )
    args = parser.parse_args(argv)
    for name in ("rate", "duration", "connect_timeout"):
        value = getattr(args, name)
        if not (value > 0 and value < float("inf")):
            parser.error(f"--{name.replace('_', '-')} must be a finite number > 0, got {value}")
    try:
        for victim in args.victim:
            validate_agent_id(victim)
        if args.own is not None:
            validate_agent_id(args.own)
    except ValueError as exc:
        parser.error(str(exc))
    if args.credentials is not None and not Path(args.credentials).is_file():
        parser.error(f"--credentials: no such file: {args.credentials}")
    logging.basicConfig(level=logging.WARNING)
    return babble(args)


if __name__ == "__main__":
    sys.exit(main())
