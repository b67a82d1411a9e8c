"""`eciton router`: a Zenoh router in a Python process, for swarms that span several hosts.

No zenohd binary is needed: a session opened in router mode routes between everything that
connects to it (and between routers it is connected to). A typical layout: the plant's host
runs the plant listening on its address; each further host runs one router that connects to
the plant and listens on its own address; that host's agents connect to their local router.

In a secured run the router logs in to the plant as the run's router user (``--credentials``,
or RUNS_DIR/RUN/secrets/router.cred), and holds the run's users file and rules itself
(``--secrets``, or that same directory): every agent that connects to it logs in, and each
may publish only on its own keys. Off loopback it listens with TLS only (``--tls-cert``,
``--tls-key``) unless told ``--insecure``, and checks the plant's certificate with ``--tls-ca``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from bus import security_options
from bus.keys import RunKeys
from bus.security import ROUTER_USER, RunSecrets
from bus.session import Bus, BusConfig, BusError
from bus.signals import StopSignals

PLANT_WAIT = 10.0  # [s] before the router says it has not reached the plant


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
        help="where this router accepts connections, e.g. tls/10.0.0.2:7448",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="other routers or the plant to connect to, e.g. tls/10.0.0.1:7447",
    )
    p.add_argument(
        "--run",
        default=None,
        help="the run it serves (its rules are per run); its secrets are read from "
        "RUNS_DIR/RUN/secrets unless --secrets / --credentials say otherwise",
    )
    p.add_argument("--runs-dir", default="runs", help="where `eciton run` writes runs (./runs)")
    p.add_argument(
        "--lease-ms",
        type=int,
        default=None,
        help="Zenoh link lease of this router's links [ms] (Zenoh's default: 10000)",
    )
    p.add_argument(
        "--plant-wait",
        type=float,
        default=PLANT_WAIT,
        metavar="S",
        help="with --run and --connect: say so if the run's plant is not reached within S "
        f"seconds, naming what to check, and keep trying ({PLANT_WAIT:g})",
    )
    security_options.add_listener_arguments(p)
    security_options.add_client_arguments(p)
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> BusConfig:
    """The router's BusConfig; ValueError naming the option to fix."""
    if args.secrets is None and args.run is not None:
        found = security_options.run_secrets_dir(args.runs_dir, args.run)
        if RunSecrets(found).users_file.is_file():
            args.secrets = str(found)
    credentials = args.credentials
    if credentials is None and args.secrets is not None:
        own = RunSecrets(Path(args.secrets)).credentials(ROUTER_USER)
        credentials = str(own) if own.is_file() else None
    listen = tuple(args.listen)
    return BusConfig(
        mode="router",
        listen=listen,
        connect=tuple(args.connect),
        connect_timeout_ms=20000 if args.connect else None,
        lease_ms=args.lease_ms,
        **security_options.listener_fields(args, args.run, listen, "router", role="router"),
        **security_options.client_fields(args, "router", credentials),
    )


def run(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(args)
    except ValueError as exc:
        print(f"eciton router: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    try:
        bus = Bus(config)
    except BusError as exc:
        fields = {"credentials_file": config.credentials_file, "tls_root_ca": config.tls_root_ca}
        msg = security_options.open_error("router", fields, config.connect, exc)
        print(f"eciton router: error: {msg}", file=sys.stderr)
        return 4
    with StopSignals(lambda _name: stop.set()), bus:
        print(
            f"router up: listening on {', '.join(args.listen)}"
            + (f", connected to {', '.join(args.connect)}" if args.connect else "")
            + (" (secured)" if config.secured else ""),
            file=sys.stderr,
            flush=True,
        )
        if args.run is not None and args.connect:
            _report_the_plant(bus, config, args, stop)
        while not stop.wait(0.5):
            pass
        bus.close(timeout=2.0)
    return 0


def _report_the_plant(
    bus: Bus, config: BusConfig, args: argparse.Namespace, stop: threading.Event
) -> None:
    """Say whether the run's plant was reached. A router cannot tell a plant that is not up yet
    from one that refuses its login (Zenoh retries both), so past ``--plant-wait`` it says what
    to check and goes on: a plant started later is still joined. Stops waiting on a signal."""
    plant = RunKeys(args.run).plant_alive
    deadline = time.monotonic() + args.plant_wait
    warned = False
    while not stop.is_set():
        if bus.wait_for_liveliness(plant, 0.5):
            print("router: reached the run's plant", file=sys.stderr, flush=True)
            return
        if not warned and time.monotonic() >= deadline:
            warned = True
            hint = ""
            if config.credentials_file is not None or config.tls_root_ca is not None:
                hint = (
                    f"; if it is up, check that --credentials {config.credentials_file} is the "
                    f"run's router credential and that --tls-ca {config.tls_root_ca} signed its "
                    "certificate"
                )
            print(
                f"router: no plant of run {args.run} reached through {', '.join(args.connect)} "
                f"within {args.plant_wait:g} s{hint}; still trying",
                file=sys.stderr,
                flush=True,
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.router")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(["router", *(argv if argv is not None else sys.argv[1:])])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
