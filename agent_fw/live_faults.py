"""Faults injected into a running run from outside (`eciton fault`, deploy/fault_cmd.py).

A live fault is one file, ``RUN/live_faults/<n>.json`` (n = 1, 2, ...: the order they were
injected in), holding a fault as ``FaultWindow.to_dict`` without its ``t``: the sim time it
starts at is the reader's "now". The injector writes the file (atomically), then sends SIGUSR1
to each process that must act on it: the plant always (it records the `fault` event and runs
the actuator kinds in its motor model), an agent's process for its firmware's kinds.

``LiveFaults`` is one process's reader. Its SIGUSR1 handler only sets ``signalled``: the
process's own loop calls ``take(t)`` when it sees the flag (a Python signal handler runs on
the main thread between two bytecodes, so it must not take locks or read files). A reader
takes each file once and never one written before it was made (those were for the processes
running then). Once a fault acts, the reader writes ``<n>.<who>.ack`` with the sim time it
took it at, for the injector to report.
"""

from __future__ import annotations

import json
import os
import re
import signal
from pathlib import Path
from types import FrameType
from typing import Any

from agent_fw.faults import KINDS, FaultWindow

LIVE_DIR = "live_faults"  # under the run's directory, beside config.json
LIVE_SIGNAL = signal.SIGUSR1
FAULT_FILE = re.compile(r"(\d+)\.json")


def firmware_takes(kind: str, alone: bool) -> bool:
    """Whether an agent's firmware carries out a live fault of ``kind``: its sensor's (but
    calibration_bias, which acts at boot) and its link's, and a process fault of a node that
    shares its process (``alone`` False); a lone agent's process faults are signals to it."""
    where = KINDS[kind].where if kind in KINDS else ""
    if where in ("sensing", "link"):
        return kind != "calibration_bias"
    return where == "process" and not alone


def live_dir(run_dir: Path) -> Path:
    return Path(run_dir) / LIVE_DIR


def ack_path(directory: Path, n: int, who: str) -> Path:
    """Where reader ``who`` ("plant" or an agent id) acknowledges live fault ``n``."""
    return Path(directory) / f"{n}.{who}.ack"


def write_live_fault(directory: Path, fault: dict[str, Any]) -> tuple[int, Path]:
    """Write ``fault`` (a FaultWindow dict without t) as the next ``<n>.json``; (n, path).

    Written to a temporary file, then linked under its final name: a reader never sees half a
    file, and two injectors at once never take the same n (the link fails on an existing one).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    partial = directory / f".{os.getpid()}.partial"
    partial.write_text(json.dumps(fault))
    try:
        n = max(fault_numbers(directory), default=0) + 1
        while True:
            path = directory / f"{n}.json"
            try:
                os.link(partial, path)
                return n, path
            except FileExistsError:
                n += 1
    finally:
        partial.unlink(missing_ok=True)


def fault_numbers(directory: Path) -> set[int]:
    """The numbers of the live faults written into ``directory`` so far."""
    if not Path(directory).is_dir():
        return set()
    return {
        int(m.group(1)) for p in Path(directory).iterdir() if (m := FAULT_FILE.fullmatch(p.name))
    }


def window_at(fault: dict[str, Any], t: float) -> FaultWindow:
    """The live fault ``fault`` as a window starting at sim time ``t``."""
    return FaultWindow.from_dict({**fault, "t": t})


class LiveFaults:
    """One process's reader of a run's live faults (see the module docstring)."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self.signalled = False
        self._taken = fault_numbers(self.directory)  # older ones were not for this process

    def install(self) -> None:
        """Take SIGUSR1 (main thread only, as every Python signal handler)."""
        signal.signal(LIVE_SIGNAL, self._on_signal)

    def _on_signal(self, _signum: int, _frame: FrameType | None) -> None:
        self.signalled = True  # one store: safe between any two bytecodes

    def take(self) -> list[tuple[int, dict[str, Any]]]:
        """The faults written since the last call, oldest first, as (n, fault dict)."""
        self.signalled = False  # before reading: a signal during the read is seen next time
        out = []
        for n in sorted(fault_numbers(self.directory) - self._taken):
            self._taken.add(n)
            try:
                fault = json.loads((self.directory / f"{n}.json").read_text())
            except (OSError, ValueError):
                continue  # the injector validated it; a file that is not one is nobody's
            if isinstance(fault, dict):
                out.append((n, fault))
        return out

    def acknowledge(self, n: int, who: str, t: float) -> None:
        """Say that ``who`` took live fault ``n`` at sim time ``t``."""
        path = ack_path(self.directory, n, who)
        partial = path.with_name(f".{path.name}.partial")
        partial.write_text(json.dumps({"t": t}))
        os.replace(partial, path)
