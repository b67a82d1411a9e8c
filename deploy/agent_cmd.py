"""`eciton agent`: run one agent process, e.g. to join a live run by hand."""

from __future__ import annotations

import argparse

from agent_fw import main as agent_main


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "agent",
        help="run one agent process (join a live run by hand)",
        description=(
            "Run one agent's firmware as its own process. It calibrates (measures its "
            "attachment point, computes its K_i once), waits for the plant, and runs its "
            "control loop until the run ends or it gets Ctrl-C / SIGTERM, when it publishes a "
            "zero force and leaves cleanly. Example, joining a live run: "
            "eciton agent --run fig3 --angle 45. With --members, one process runs several "
            "agents on one Zenoh session (e.g. many agents on another host): "
            'eciton agent --run fig3 --members \'[{"id": "h1", "r": [0.2, 0]}, '
            '{"id": "h2", "r": [0, 0.2]}]\''
        ),
    )
    agent_main.add_arguments(p)
    p.set_defaults(func=agent_main.run_from_args)
