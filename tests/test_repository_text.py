"""The repository speaks of the project only: no text numbers past rounds of work or carries a
measurement history, and nothing points at files that are not in it.

Figures belong in docs/benchmarks.md, written by the bench commands themselves; this test reads
every tracked text file (README, docs, code, help texts) for the phrases such a history uses.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".toml", ".json5", ".service", ".txt", ".cfg", ".sh", ""}

# (pattern, why it is refused). Case-insensitive.
FORBIDDEN = [
    (r"\bsession[s]?[ -]\d+", "numbers a past round of work"),
    (r"\bsessions \d+-\d+", "numbers past rounds of work"),
    (r"measured here", "a measurement history belongs in docs/benchmarks.md"),
    (r"tried and dropped", "a measurement history belongs in docs/benchmarks.md"),
    (r"\d(\.\d+)?x? -> \d+(\.\d+)?x\b", "a before -> after speed-up is measurement history"),
    (r"zenoh-notes", "ZENOH-NOTES is not part of the repository"),
]


def tracked_text_files() -> list[Path]:
    out = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=30
    ).stdout.decode()
    files = [ROOT / name for name in out.split("\0") if name]
    return [p for p in files if p.suffix in TEXT_SUFFIXES and p.is_file()]


def offending_lines(text: str) -> list[tuple[int, str, str]]:
    hits = []
    for lineno, line in enumerate(text.splitlines(), 1):
        for pattern, why in FORBIDDEN:
            if re.search(pattern, line, flags=re.IGNORECASE):
                hits.append((lineno, line.strip(), why))
    return hits


@pytest.mark.parametrize(
    "line",
    [
        "Measured in {} 9 on a slower machine.".format("session"),
        "the lockstep bench ran 15.4 -> 17.6x real time",
        "see ../shared/ZENOH-NOTES.md",
        "Tried and dropped: Unix sockets.",
    ],
)
def test_the_check_catches_a_history_line(line: str) -> None:
    assert offending_lines(line), line


def test_the_check_lets_plain_text_through() -> None:
    assert not offending_lines("Close Zenoh sessions explicitly; a session opens in 3 ms.")


def test_no_tracked_file_carries_a_measurement_history() -> None:
    this_file = Path(__file__).resolve()
    found = []
    for path in tracked_text_files():
        if path.resolve() == this_file:
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for lineno, line, why in offending_lines(text):
            found.append(f"{path.relative_to(ROOT)}:{lineno}: {why}: {line[:100]}")
    assert not found, "\n".join(found)
