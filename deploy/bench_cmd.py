"""`eciton bench`: the benchmarks, one sub-command each (`eciton bench paper`, ...).

The benches live in deploy/bench/, which nothing but this command imports. A sub-bench is a
module with `register(subparsers)` that adds its parser and sets
`func=<callable taking the parsed args and returning an exit code>`; adding one is one entry in
_SUB_BENCHES. Every sub-bench also gets `--markdown FILE` (deploy/bench/markdown.py), which
writes what it printed into FILE as its own section. Benchmarks measure and report; they are
not tests and assert no timings.
"""

from __future__ import annotations

import argparse
from types import ModuleType

# (module, required): optional sub-benches are skipped while their module does not exist yet.
_SUB_BENCHES = (
    ("deploy.bench.paper", True),
    ("deploy.bench.runtime", False),
    ("deploy.bench.lockstep", False),
    ("deploy.bench.tick", False),
    ("deploy.bench.callbacks", False),
    ("deploy.bench.view_cost", False),
    ("deploy.bench.faults", False),
    ("deploy.bench.adaptive", False),
)


def _sub_bench_modules() -> list[ModuleType]:
    modules = []
    for name, required in _SUB_BENCHES:
        try:
            modules.append(__import__(name, fromlist=["register"]))
        except ModuleNotFoundError as exc:  # a sub-bench not built yet must not break the others
            if required or exc.name != name:
                raise
    return modules


def register(sub: argparse._SubParsersAction) -> None:
    from deploy.bench.markdown import with_markdown

    p = sub.add_parser(
        "bench",
        help="benchmarks (eciton bench paper, ...)",
        description="Benchmarks: each sub-command measures one thing and reports it.",
    )
    benches = p.add_subparsers(dest="bench", metavar="BENCH")
    for module in _sub_bench_modules():
        module.register(benches)
    for name, parser in benches.choices.items():
        parser.add_argument(
            "--markdown",
            default=None,
            metavar="FILE",
            help="also write the printed results into the Markdown file FILE as this bench's "
            "section (replacing it if FILE has one, keeping the rest), headed with the date, "
            "the CPU model, the core count and this command line",
        )
        parser.set_defaults(func=with_markdown(name, parser.get_default("func")))

    def no_bench(_args: argparse.Namespace) -> int:
        p.print_help()
        return 2

    p.set_defaults(func=no_bench)
