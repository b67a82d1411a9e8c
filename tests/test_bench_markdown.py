"""deploy/bench/markdown.py: `eciton bench BENCH --markdown FILE` writes one section per bench."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from deploy import bench_cmd
from deploy.bench import markdown
from deploy.bench.markdown import Machine, machine, replace_section, write_section

HOST = Machine("Test CPU 3000 @ 1.00GHz", 2)

DOC = """# Benchmarks

Prose about tick.

<!-- bench:tick -->
### Results: `eciton bench tick`

old tick table
<!-- /bench:tick -->

Prose about paper.

<!-- bench:paper -->
paper table, kept
<!-- /bench:paper -->

Closing prose.
"""


def test_a_bench_section_is_replaced_and_everything_else_is_kept(tmp_path: Path) -> None:
    path = tmp_path / "benchmarks.md"
    path.write_text(DOC)
    write_section(path, "tick", "N  us\n1  42.0\n", "eciton bench tick --markdown x.md", HOST,
                  "2030-01-02 03:04 UTC")  # fmt: skip
    text = path.read_text()
    assert "old tick table" not in text
    assert text.count("<!-- bench:tick -->") == 1 and text.count("<!-- /bench:tick -->") == 1
    start = text.index("<!-- bench:tick -->")
    tick = text[start : text.index("<!-- /bench:tick -->")]
    assert "- date: 2030-01-02 03:04 UTC" in tick
    assert "- machine: Test CPU 3000 @ 1.00GHz, 2 cores" in tick
    assert "- command: `eciton bench tick --markdown x.md`" in tick
    assert "```text\nN  us\n1  42.0\n```" in tick
    before, after = DOC.split("<!-- bench:tick -->")[0], DOC.split("<!-- /bench:tick -->")[1]
    assert text.startswith(before) and text.endswith(after)  # the rest, byte for byte


def test_a_bench_without_a_section_is_appended_and_a_new_file_is_created(tmp_path: Path) -> None:
    path = tmp_path / "new.md"
    write_section(path, "lockstep", "rtf 3.1\n", "eciton bench lockstep", HOST, "today")
    first = path.read_text()
    assert first.startswith("<!-- bench:lockstep -->") and "rtf 3.1" in first
    updated = replace_section(
        DOC, "lockstep", "<!-- bench:lockstep -->\nX\n<!-- /bench:lockstep -->"
    )
    assert updated.startswith(DOC.rstrip("\n"))  # appended after what was there
    assert updated.endswith("<!-- bench:lockstep -->\nX\n<!-- /bench:lockstep -->\n")


def test_output_with_a_fence_in_it_gets_a_longer_fence(tmp_path: Path) -> None:
    path = tmp_path / "b.md"
    write_section(path, "tick", "a ``` b\n", "eciton bench tick", HOST, "today")
    assert "````text\na ``` b\n````" in path.read_text()


def test_machine_reads_the_cpu_model_from_cpuinfo(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: X\nmodel name\t: Some CPU v2\n\nprocessor\t: 1\n")
    assert machine(info).cpu_model == "Some CPU v2"
    assert machine(tmp_path / "absent").cpu_model == "unknown"
    assert machine(info).cores >= 1


def test_every_bench_has_the_option_and_it_writes_what_the_bench_printed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = argparse.ArgumentParser()
    bench_cmd.register(parser.add_subparsers())
    for bench in ("paper", "runtime", "lockstep", "tick", "callbacks", "view"):
        args = parser.parse_args(["bench", bench, "--markdown", "f.md"])
        assert args.markdown == "f.md", bench

    def fake_bench(_args: argparse.Namespace) -> int:
        print("the results table")
        return 0

    monkeypatch.setattr(markdown, "command_line", lambda: "eciton bench tick --markdown f.md")
    path = tmp_path / "f.md"
    run = markdown.with_markdown("tick", fake_bench)
    assert run(argparse.Namespace(markdown=str(path))) == 0
    assert "the results table" in capsys.readouterr().out  # still printed
    assert "```text\nthe results table\n```" in path.read_text()
    assert "- command: `eciton bench tick --markdown f.md`" in path.read_text()

    def failed_bench(_args: argparse.Namespace) -> int:
        print("half a table")
        return 1

    other = tmp_path / "g.md"
    assert (
        markdown.with_markdown("tick", failed_bench)(argparse.Namespace(markdown=str(other))) == 1
    )
    assert not other.exists()  # a failed bench writes no results
