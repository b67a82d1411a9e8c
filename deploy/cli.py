"""The `eciton` command line: one entry point, one module per subcommand.

Each command module exposes `register(subparsers)`, which adds its parser and sets
`func=<callable taking the parsed args and returning an exit code>`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from deploy import sim_cmd


def _command_modules() -> list:
    """Subcommand modules, imported lazily so `eciton sim` does not pay for zenoh's import."""
    modules = [sim_cmd]
    for name in (
        "deploy.paper_cmd",
        "deploy.run_cmd",
        "deploy.agent_cmd",
        "deploy.plant_cmd",
        "deploy.router",
        "deploy.compare_cmd",
        "plant.record_cli",
        "deploy.bench_cmd",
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
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
