"""Scenario files and fault windows: what they say reaches the RunSpec, and anything that
cannot run is refused before a process starts, naming the file, the field and what is valid."""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import pytest

from agent_fw.faults import KINDS, FaultSpecError, FaultWindow
from deploy import run_cmd, scenario_file
from deploy.run_spec import RunSpec
from deploy.scenario_file import ScenarioFileError

SCENARIOS = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    run_cmd.register(p.add_subparsers())
    return p.parse_args(["run", *argv])


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# --- fault windows ---------------------------------------------------------------------------


def test_an_unknown_kind_is_refused_naming_every_valid_kind() -> None:
    with pytest.raises(FaultSpecError) as exc:
        FaultWindow("motor_melted", 1.0, ("a0",))
    message = str(exc.value)
    assert "'motor_melted'" in message
    assert all(kind in message for kind in ("kill", "motor_dead", "link_cut", "plant_freeze"))


@pytest.mark.parametrize(
    ("window", "says"),
    [
        (dict(kind="freeze", t=1.0, agents=("a0",)), "a freeze fault needs duration"),
        (dict(kind="kill", t=1.0, agents=("a0",), share=0.5), "a kill fault takes no share"),
        (dict(kind="motor_weak", t=1.0, agents=("a0",), share=1.5), "share: the rating's share"),
        (dict(kind="link_loss", t=1.0, agents=("a0",), probability=-0.1), "must be > 0"),
        (dict(kind="link_loss", t=1.0, agents=("a0",), probability=2.0), "must be in [0, 1]"),
        (dict(kind="freeze", t=1.0, agents=("a0",), duration=0.0), "duration: must be > 0"),
        (dict(kind="kill", t=float("nan"), agents=("a0",)), "t: expected a finite number"),
        (dict(kind="kill", t=1.0), "names the agents it hits"),
        (dict(kind="plant_freeze", t=1.0, agents=("a0",), duration=1.0), "hits no agent"),
        (dict(kind="duplicate_id", t=1.0, agents=("a0", "a1")), "names exactly one agent"),
        (dict(kind="calibration_bias", t=0.0, agents=("a0",), offset=(0.1,)), "[dx, dy]"),
    ],
)
def test_a_fault_its_kind_cannot_run_is_refused_naming_the_field(window, says) -> None:
    with pytest.raises(FaultSpecError) as exc:
        FaultWindow(**window)
    assert says in str(exc.value)


def test_every_kind_round_trips_through_its_dict() -> None:
    params = {
        "freeze": dict(duration=2.0),
        "motor_weak": dict(share=0.3),
        "calibration_bias": dict(offset=(0.05, -0.02)),
        "sensor_noise": dict(sigma=0.01),
        "sensor_delay": dict(delay=0.05),
        "link_loss": dict(probability=0.2),
        "link_delay": dict(delay=0.03, jitter=0.01),
        "link_cut": dict(duration=1.0),
        "babbler": dict(rate=500.0),
        "plant_freeze": dict(duration=1.0),
    }
    for kind, spec in KINDS.items():
        agents = () if spec.targets == "none" else ("a1",)
        window = FaultWindow(kind, 1.0, agents, **params.get(kind, {}))
        assert FaultWindow.from_dict(window.to_dict()) == window, kind


def test_a_window_is_active_from_its_start_to_its_end() -> None:
    w = FaultWindow("link_cut", 1.0, ("a0",), duration=0.5)
    assert [w.active(t) for t in (0.99, 1.0, 1.49, 1.5)] == [False, True, True, False]
    assert FaultWindow("motor_dead", 1.0, ("a0",)).end == float("inf")


# --- scenario files ------------------------------------------------------------------------


def test_every_shipped_scenario_loads_into_a_run_and_says_what_it_shows() -> None:
    files = sorted(SCENARIOS.glob("*.toml"))
    kinds = set()
    for path in files:
        assert path.read_text().startswith("# "), f"{path.name}: no comment saying what it shows"
        if "campaign" in tomllib.loads(path.read_text()):
            continue  # a campaign file (`eciton faults`): tests/test_campaign.py expands it
        spec = run_cmd.spec_from_args(parse(str(path)))
        kinds |= {f.kind for f in spec.faults}
        if spec.joins:
            kinds.add("join")
    assert kinds >= {*KINDS, "join"}, f"no shipped scenario for { ({*KINDS, 'join'} - kinds) }"


def test_a_file_sets_the_run_and_flags_override_it(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        angles = [0, 90, 180, 270]
        clock = "lockstep"
        f_max = 3.0
        seed = 7
        [[faults]]
        kind = "motor_weak"
        t = 1.5
        agents = ["a2"]
        share = 0.25
        [[joins]]
        t = 2.0
        angle = 45
        """,
    )
    spec = run_cmd.spec_from_args(parse(str(path), "--seed", "9"))
    assert [a.agent_id for a in spec.agents] == ["a0", "a1", "a2", "a3"]
    assert (spec.clock, spec.f_max, spec.seed) == ("lockstep", 3.0, 9)
    assert spec.faults == (FaultWindow("motor_weak", 1.5, ("a2",), share=0.25),)
    (join,) = spec.joins
    assert (join.t, join.agent.agent_id) == (2.0, "j0")
    assert join.agent.r_i == pytest.approx((0.5**0.5 * spec.radius, 0.5**0.5 * spec.radius))


def test_a_fraction_picks_that_share_of_the_agents_by_the_seed(tmp_path: Path) -> None:
    text = "agents = 8\nseed = {seed}\n[[faults]]\nkind = 'kill'\nt = 1.0\nfraction = 0.25\n"
    picked = {
        seed: scenario_file.load(write(tmp_path, text.format(seed=seed)))["faults"][0].agents
        for seed in range(6)
    }
    assert all(len(a) == 2 and set(a) <= {f"a{i}" for i in range(8)} for a in picked.values())
    again = scenario_file.load(write(tmp_path, text.format(seed=3)))["faults"][0].agents
    assert again == picked[3]
    assert len(set(picked.values())) > 1  # the seed draws them


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("agents = 4\nratee = 100\n", "ratee: not a scenario key; valid keys: description"),
        ("agents = 4\nrate = 'fast'\n", "rate: expected a finite number, got 'fast'"),
        ("agents = 4\nclock = 'sundial'\n", "clock: expected one of realtime, lockstep"),
        ("agents = 0\n", "agents: expected a number of agents >= 1"),
        ("agents = 4\nangles = [0, 90]\n", "give one formation key, not several"),
        ("angles = [0, 400]\n", "angles: the angle 400 deg is outside [0, 360) deg"),
        (
            "agents = 4\n[[faults]]\nkind = 'melt'\nt = 1.0\nagents = ['a0']\n",
            "faults[0].kind: unknown fault kind 'melt'; valid kinds: kill, leave, freeze",
        ),
        (
            "agents = 4\n[[faults]]\nkind = 'kill'\nt = 1.0\nagent = ['a0']\n",
            "faults[0].agent: not a fault field; valid fields: kind, t, agents",
        ),
        (
            "agents = 4\n[[faults]]\nkind = 'freeze'\nt = 1.0\nagents = ['a0']\n",
            "faults[0].duration: a freeze fault needs duration",
        ),
        (
            "agents = 4\n[[faults]]\nkind = 'kill'\nt = 1.0\nagents = ['a0']\nfraction = 0.5\n",
            "faults[0]: give agents or fraction, not both",
        ),
        ("agents = 4\n[[joins]]\nt = 1.0\n", "joins[0]: give the joining agent's angle"),
        ("agents = 4\n[[joins]]\nt = 1.0\nangel = 3\n", "joins[0].angel: not a join field"),
    ],
)
def test_a_bad_file_is_refused_naming_the_file_and_the_field(
    tmp_path: Path, text: str, says: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ScenarioFileError) as exc:
        scenario_file.load(path)
    message = str(exc.value)
    assert message.startswith(f"{path}: "), message
    assert says in message, message


def test_toml_syntax_errors_name_the_line(tmp_path: Path) -> None:
    path = write(tmp_path, "agents = 4\n\n[[faults]\nkind = 'kill'\n")
    with pytest.raises(ScenarioFileError) as exc:
        scenario_file.load(path)
    assert str(exc.value).startswith(f"{path}: not valid TOML") and "line 3" in str(exc.value)


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ScenarioFileError, match="cannot read the scenario"):
        scenario_file.load(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    ("text", "says"),
    [
        (
            "agents = 4\nduration = 5\n[[faults]]\nkind = 'kill'\nt = 1.0\nagents = ['a7']\n",
            "the run has no agent 'a7'",
        ),
        ("agents = 4\nduration = 5\n[[faults]]\nkind = 'kill'\nt = 9.0\nagents = ['a1']\n", "9"),
        ("agents = 4\nduration = 5\n[[faults]]\nkind = 'kill'\nt = -1\nagents = ['a1']\n", "-1"),
    ],
)
def test_a_fault_the_run_cannot_hold_is_refused_naming_the_file(
    tmp_path: Path, text: str, says: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ValueError) as exc:
        run_cmd.spec_from_args(parse(str(path)))
    assert str(exc.value).startswith(f"{path}: ") and says in str(exc.value), str(exc.value)


def test_the_run_spec_round_trips_with_its_faults_and_joins() -> None:
    spec = run_cmd.spec_from_args(parse(str(SCENARIOS / "join.toml")))
    again = RunSpec.from_dict(spec.to_dict())
    assert again.faults == spec.faults and again.joins == spec.joins
    assert again.agents == spec.agents and again.to_dict() == spec.to_dict()
