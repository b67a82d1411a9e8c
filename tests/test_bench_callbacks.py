"""`eciton bench callbacks`: a tiny run through the CLI (a publisher process, both modes)."""

from __future__ import annotations

import json

from deploy.cli import main


def test_tiny_bench_counts_every_message_and_one_wake_up_less_on_zenohs_thread(capsys):
    rc = main(["bench", "callbacks", "--messages", "200", "--rate", "1000", "--repeat", "1",
               "--json"])  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    by_mode = {r["mode"]: r for r in out["results"]}
    assert set(by_mode) == {"python-thread", "zenoh-thread"}
    for r in by_mode.values():
        assert r["messages"] == 200 and r["cpu_us_per_message"] > 0, r
    # The hand-off wakes zenoh-python's thread after Zenoh's for every message; a structural
    # count (context switches), not a timing.
    python_thread, zenoh_thread = by_mode["python-thread"], by_mode["zenoh-thread"]
    assert zenoh_thread["wakeups_per_message"] < python_thread["wakeups_per_message"], out


def test_bad_arguments_are_refused_with_a_message(capsys):
    assert main(["bench", "callbacks", "--messages", "1"]) == 2
    assert "--messages >= 2" in capsys.readouterr().err
