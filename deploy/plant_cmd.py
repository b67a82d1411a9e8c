"""`eciton plant`: run the plant process on its own, e.g. on one host of a multi-host swarm."""

from __future__ import annotations

import argparse

from plant import process


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plant",
        help="run the plant process alone (multi-host runs; `eciton run` starts it for you)",
        description=(
            "Run the plant: it integrates the carried object, publishes its state, aggregates "
            "the agents' forces and records the run. Agents join with `eciton agent --run RUN "
            "--connect ENDPOINT`. Example: eciton plant --run demo --listen tcp/10.0.0.1:7447 "
            "--record runs/demo/run.mcap --agents 4"
        ),
    )
    process.add_arguments(p)
    p.set_defaults(func=process.run_from_args)
