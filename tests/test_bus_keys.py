"""Tests of bus.keys: the key expressions of a run and the agent id rule."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bus.keys import RunKeys, agent_id_in_key, is_valid_agent_id, validate_agent_id

NAMES = st.from_regex(r"[A-Za-z0-9_-]{1,24}", fullmatch=True)


def test_exact_key_layout() -> None:
    k = RunKeys("r1")
    assert k.root == "eciton/r1"
    assert k.all == "eciton/r1/**"
    assert k.state == "eciton/r1/plant/state"
    assert k.events == "eciton/r1/plant/events"
    assert k.plant_alive == "eciton/r1/plant/alive"
    assert k.force("a7") == "eciton/r1/agent/a7/force"
    assert k.alive("a7") == "eciton/r1/agent/a7/alive"
    assert k.telemetry("a7") == "eciton/r1/agent/a7/telemetry"
    assert k.attachment("a7") == "eciton/r1/agent/a7/attachment"
    assert k.command("a7") == "eciton/r1/coord/a7/command"
    assert k.all_forces == "eciton/r1/agent/*/force"
    assert k.all_alive == "eciton/r1/agent/*/alive"
    assert k.all_telemetry == "eciton/r1/agent/*/telemetry"
    assert k.all_attachments == "eciton/r1/agent/*/attachment"
    assert k.all_commands == "eciton/r1/coord/*/command"


def test_run_keys_is_frozen_and_hashable() -> None:
    k = RunKeys("r1")
    with pytest.raises(AttributeError):
        k.run = "other"  # type: ignore[misc]
    assert {k, RunKeys("r1")} == {k}


@pytest.mark.parametrize(
    ("run", "match"),
    [
        ("", "empty"),
        ("a/b", "'/'"),
        ("a*", r"'\*'"),
        ("a b", "' '"),
        ("**", r"'\*'"),
        ("run$", r"'\$'"),
        ("é", "'é'"),
        ("a.b", r"'\.'"),
    ],
)
def test_bad_run_names_are_rejected_with_the_reason(run: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        RunKeys(run)


def test_non_str_run_is_rejected() -> None:
    with pytest.raises(ValueError, match="must be a str"):
        RunKeys(7)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["", "a/b", "*", "a?", "a b", "ü", "x\n"])
def test_bad_agent_ids_are_rejected(bad: str) -> None:
    with pytest.raises(ValueError, match="agent id"):
        validate_agent_id(bad)
    assert not is_valid_agent_id(bad)
    k = RunKeys("r")
    for make in (k.force, k.alive, k.telemetry, k.attachment, k.command):
        with pytest.raises(ValueError):
            make(bad)


def test_valid_agent_id_is_returned_unchanged() -> None:
    assert validate_agent_id("agent_07-B") == "agent_07-B"
    assert not is_valid_agent_id(None)


@given(run=NAMES, agent_id=NAMES)
def test_agent_id_round_trips_through_every_per_agent_key(run: str, agent_id: str) -> None:
    k = RunKeys(run)
    for key in (
        k.force(agent_id),
        k.alive(agent_id),
        k.telemetry(agent_id),
        k.attachment(agent_id),
        k.command(agent_id),
    ):
        assert k.agent_id_from_key(key) == agent_id
        assert agent_id_in_key(key) == agent_id


@pytest.mark.parametrize(
    "key",
    [
        "eciton/other/agent/a1/force",  # another run
        "eciton/r/plant/state",
        "eciton/r/plant/events",
        "eciton/r/plant/alive",
        "eciton/r/agent/*/force",  # wildcard id
        "eciton/r/agent/a1/force/extra",
        "eciton/r/agent/a1/unknown",
        "eciton/r/coord/a1/force",  # suffix of the wrong section
        "eciton/r/agent/a1/command",
        "other/r/agent/a1/force",
        "eciton/r/agent//force",
        "",
    ],
)
def test_agent_id_from_key_rejects_non_agent_keys(key: str) -> None:
    with pytest.raises(ValueError):
        RunKeys("r").agent_id_from_key(key)


def test_agent_id_in_key_is_none_for_non_agent_keys() -> None:
    assert agent_id_in_key("eciton/r/plant/events") is None
    assert agent_id_in_key("eciton/r/agent/*/force") is None
    assert agent_id_in_key("eciton/r/agent/a1/unknown") is None
    assert agent_id_in_key("eciton/any/agent/a1/force") == "a1"


def test_runs_never_share_a_key() -> None:
    a, b = RunKeys("run"), RunKeys("run2")
    keys_a = {a.state, a.events, a.force("x"), a.alive("x"), a.command("x")}
    keys_b = {b.state, b.events, b.force("x"), b.alive("x"), b.command("x")}
    assert not keys_a & keys_b
    assert all(key.split("/")[1] == "run" for key in keys_a)
