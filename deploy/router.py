"""`eciton router`: a Zenoh router in a Python process, for swarms that span several hosts.

No zenohd binary is needed: a session opened in router mode routes between everything that
connects to it (and between routers it is connected to). A typical layout: the plant's host
runs the plant listening on its address; each further host runs one router that connects to
the plant and listens on its own address; that host's agents connect to their local router.
"""

from __future__ import annotations

import argparse
import sys
import threading

from bus.session import Bus, BusConfig
from bus.signals import StopSignals


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "router",
        help="run a Zenoh router (joins agents on other hosts to a run)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--listen",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="where this router accepts connections, e.g. tcp/10.0.0.2:7448",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="other routers or the plant to connect to, e.g. tcp/10.0.0.1:7447",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    config = BusConfig(
        mode="router",
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        connect_timeout_ms=20000 if args.connect else None,
    )
    with StopSignals(lambda _name: stop.set()), Bus(config) as bus:
        print(
            f"router up: listening on {', '.join(args.listen)}"
            + (f", connected to {', '.join(args.connect)}" if args.connect else ""),
            file=sys.stderr,
            flush=True,
        )
        while not stop.wait(0.5):
            pass
        bus.close(timeout=2.0)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.router")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(["router", *(argv if argv is not None else sys.argv[1:])])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
