"""What `eciton run` says at once while a run goes: a change of the acting agents that leaves
an unstable or degenerate formation, in the plant's words."""

from __future__ import annotations

from bus.messages import PlantEvent
from deploy.monitor import verdict_warning


def verdict(detail: str, **data) -> PlantEvent:
    base = {"stable": True, "sampled_stable": True, "degenerate": None}
    return PlantEvent("verdict", 1.0, "", detail, base | data)


def test_a_stable_change_is_not_warned_about() -> None:
    assert verdict_warning(verdict("a1 killed -> 5 agents, stable")) is None
    assert verdict_warning(PlantEvent("leave", 1.0, "a1", "token withdrawn")) is None


def test_unstable_sampled_unstable_and_degenerate_changes_are_said_in_the_plants_words() -> None:
    unstable = verdict("a0, a1 killed -> 2 agents, unstable", stable=False)
    assert verdict_warning(unstable) == "warning: t = 1.00 s: a0, a1 killed -> 2 agents, unstable"
    late = verdict("j0 joined -> 65 agents, unstable at 100 Hz", sampled_stable=False)
    assert (
        verdict_warning(late) == "warning: t = 1.00 s: j0 joined -> 65 agents, unstable at 100 Hz"
    )
    side = verdict("a2 killed -> 2 agents; all agents on one side", degenerate="all on one side")
    assert verdict_warning(side) is not None and "one side" in verdict_warning(side)
