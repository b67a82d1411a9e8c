"""`eciton bench BENCH --markdown FILE`: a bench's printed results as a section of a Markdown file.

Each bench owns one section of FILE, between ``<!-- bench:NAME -->`` and
``<!-- /bench:NAME -->``. Writing replaces that section where FILE has it and appends it at
the end where it has not; every other line of FILE is kept as it was. The section is headed
with the date, the machine's CPU model (/proc/cpuinfo) and core count, and the exact command
line, and holds what the bench printed as a fenced text block.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Machine:
    cpu_model: str
    cores: int


def machine(cpuinfo: Path = Path("/proc/cpuinfo")) -> Machine:
    """The CPU model (first "model name" in /proc/cpuinfo, else "unknown") and the core count."""
    model = "unknown"
    with contextlib.suppress(OSError):
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, sep, value = line.partition(":")
            if sep and key.strip() in ("model name", "Model", "cpu model") and value.strip():
                model = value.strip()
                break
    return Machine(model, os.cpu_count() or 1)


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command as typed: ``eciton`` and its arguments (this process's, by default)."""
    return shlex.join(["eciton", *(sys.argv[1:] if argv is None else argv)])


def begin_marker(bench: str) -> str:
    return f"<!-- bench:{bench} -->"


def end_marker(bench: str) -> str:
    return f"<!-- /bench:{bench} -->"


def section(bench: str, output: str, command: str, host: Machine, date: str) -> str:
    """The section of one bench's results, markers included."""
    fence = "```"
    while fence in output:  # a fence the output cannot close
        fence += "`"
    return "\n".join([
        begin_marker(bench),
        f"### Results: `eciton bench {bench}`",
        "",
        f"- date: {date}",
        f"- machine: {host.cpu_model}, {host.cores} cores",
        f"- command: `{command}`",
        "",
        f"{fence}text",
        output.rstrip("\n"),
        fence,
        end_marker(bench),
    ])  # fmt: skip


def replace_section(document: str, bench: str, new_section: str) -> str:
    """document with bench's section replaced by new_section (appended if it had none)."""
    pattern = re.compile(
        re.escape(begin_marker(bench)) + r".*?" + re.escape(end_marker(bench)), re.DOTALL
    )
    if pattern.search(document):
        return pattern.sub(lambda _m: new_section, document, count=1)
    joined = document.rstrip("\n")
    return (joined + "\n\n" if joined else "") + new_section + "\n"


def write_section(
    path: Path,
    bench: str,
    output: str,
    command: str,
    host: Machine | None = None,
    date: str | None = None,
) -> None:
    """Write bench's results into the Markdown file at path (created if missing)."""
    document = path.read_text() if path.exists() else ""
    new = section(
        bench, output, command, host or machine(), date or time.strftime("%Y-%m-%d %H:%M %Z")
    )
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(replace_section(document, bench, new))
    tmp.replace(path)


class _Tee(io.TextIOBase):
    """Writes to a stream and keeps a copy."""

    def __init__(self, stream: io.TextIOBase) -> None:
        self.stream = stream
        self.copy = io.StringIO()

    def write(self, text: str) -> int:
        self.copy.write(text)
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()


@contextlib.contextmanager
def _teed_stdout() -> Iterator[_Tee]:
    tee = _Tee(sys.stdout)  # type: ignore[arg-type]
    with contextlib.redirect_stdout(tee):  # type: ignore[type-var]
        yield tee


def with_markdown(bench: str, func: Callable) -> Callable:
    """func (a bench's run(args)) that also writes what it printed to args.markdown, if set."""

    def run(args) -> int:
        path = getattr(args, "markdown", None)
        if path is None:
            return func(args)
        with _teed_stdout() as tee:
            code = func(args)
        if code in (0, None):  # only results: a failed or refused run writes nothing
            write_section(Path(path), bench, tee.copy.getvalue(), command_line())
        return code

    return run
