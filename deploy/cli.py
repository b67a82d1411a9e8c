"""The `eciton` command line: one entry point, one module per subcommand.

Each command module exposes `register(subparsers)`, which adds its parser and sets
`func=<callable taking the parsed args and returning an exit code>`.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Iterator, Sequence

from deploy import sim_cmd


def _command_modules() -> list:
    """Subcommand modules, imported lazily so `eciton sim` does not pay for zenoh's import."""
    modules = [sim_cmd]
    for name in (
        "deploy.paper_cmd",
        "deploy.run_cmd",
        "deploy.fault_cmd",
        "deploy.faults_cmd",
        "deploy.agent_cmd",
        "deploy.plant_cmd",
        "deploy.router",
        "deploy.compare_cmd",
        "plant.record_cli",
        "deploy.bench_cmd",
        "deploy.view",
    ):
        try:
            modules.append(__import__(name, fromlist=["register"]))
        except ModuleNotFoundError as exc:  # a command not built yet must not break the others
            if exc.name != name:
                raise
    return modules


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="eciton",
        description=(
            "Eciton: robot-swarm firmware simulator for collective manipulation without "
            "inter-agent communication (Faal, Kalat, Onal). Every agent is its own process, "
            "with its own clock and saturating motors; they meet only through the object."
        ),
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _command_modules():
        module.register(sub)
    return parser


class Terminated(BaseException):
    """SIGTERM or SIGHUP, raised in the main thread so that it unwinds like Ctrl-C.

    A BaseException, like KeyboardInterrupt, so no ``except Exception`` swallows it and every
    ``with Launcher(...)`` on the way out stops and reaps its processes.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


def _raise_terminated(signum: int, _frame: object) -> None:
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)  # a second one must not cut the clean-up short
    raise Terminated(signum)


@contextlib.contextmanager
def _stop_signals_unwind() -> Iterator[None]:
    """While a command runs, SIGTERM and SIGHUP raise Terminated (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _raise_terminated) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        with _stop_signals_unwind():
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Terminated as exc:
        print(f"terminated by {exc}", file=sys.stderr)
        return 128 + exc.signum


if __name__ == "__main__":
    sys.exit(main())
