"""`eciton agent` options: one agent, or several in one process with --members."""

from __future__ import annotations

import argparse
from dataclasses import replace

import pytest

from agent_fw.main import add_arguments, configs_from_args
from agent_fw.process import AgentProcess
from bus.session import BusConfig


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(["--run", "r1", "--connect", "tcp/127.0.0.1:7447", *argv])


def test_one_agent_from_its_mounting_point() -> None:
    (config,) = configs_from_args(parse("--id", "a7", "--r=0.1,-0.2", "--index", "5"))
    assert (config.agent_id, config.r_i, config.index) == ("a7", (0.1, -0.2), 5)


def test_members_give_one_config_each_with_the_shared_options() -> None:
    members = '[{"id": "a0", "r": [0.2, 0.0]}, {"id": "a1", "r": [0.0, 0.2], "index": 9}]'
    configs = configs_from_args(parse("--members", members, "--rate", "50", "--fmax", "2"))
    assert [(c.agent_id, c.r_i, c.index) for c in configs] == [
        ("a0", (0.2, 0.0), 0),  # index defaults to the member's position
        ("a1", (0.0, 0.2), 9),
    ]
    assert {(c.rate, c.f_max) for c in configs} == {(50.0, 2.0)}


@pytest.mark.parametrize(
    ("members", "message"),
    [
        ("[not json", "not JSON"),
        ("[]", "non-empty JSON list"),
        ('{"id": "a0"}', "non-empty JSON list"),
        ('[{"id": "a0"}]', "agent 0"),
        ('[{"id": "a0", "r": [1]}]', "agent 0"),
        ('[{"id": "a b", "r": [1, 2]}]', "agent 0"),
        ('[{"id": "a0", "r": [1, 2], "index": "3"}]', "index must be an int"),
        ('[{"id": "a0", "r": [1, NaN]}]', "finite"),
        ('[{"id": "a0", "r": [1, 2]}, {"id": "a0", "r": [2, 1]}]', "unique"),
    ],
)
def test_bad_members_are_a_clear_usage_error(
    members: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        parse("--members", members)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_members_exclude_a_single_mounting_point(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parse("--members", '[{"id": "a0", "r": [1, 2]}]', "--angle", "30")
    assert "not allowed with" in capsys.readouterr().err


def test_a_group_needs_unique_ids_and_in_real_time_one_rate() -> None:
    (a0,) = configs_from_args(parse("--id", "a0", "--r=0.2,0"))
    a1 = replace(a0, agent_id="a1", rate=50.0)
    with pytest.raises(ValueError, match="unique"):
        AgentProcess([a0, a0], "r1", BusConfig(), "realtime")
    with pytest.raises(ValueError, match="one rate"):
        AgentProcess([a0, a1], "r1", BusConfig(), "realtime")
    with pytest.raises(ValueError, match="at least one"):
        AgentProcess([], "r1", BusConfig(), "lockstep")
    with pytest.raises(ValueError, match="clock"):
        AgentProcess(a0, "r1", BusConfig(), "sometimes")
    # In lockstep each firmware keeps its own rate in sim time: allowed.
    assert len(AgentProcess([a0, a1], "r1", BusConfig(), "lockstep").nodes) == 2
    # One agent is one node of the same executor.
    assert [n.config for n in AgentProcess(a0, "r1", BusConfig(), "realtime").nodes] == [a0]
