"""The plant's lockstep barrier, driven by hand: which answer to a tick acts."""

from __future__ import annotations

from pathlib import Path

from bus.messages import AgentForce
from bus.session import BusConfig
from plant.process import PlantProcess, PlantRunConfig


def answer(agent_id: str, seq: int, f: tuple[float, float]) -> AgentForce:
    return AgentForce(agent_id, seq, f, (0.2, 0.0), t_agent=0.0, dwell=0.0)


def test_the_first_answer_to_the_open_tick_acts_and_a_second_is_dropped(tmp_path: Path) -> None:
    config = PlantRunConfig("unit", BusConfig(), tmp_path / "run.mcap", clock="lockstep")
    plant = PlantProcess(config)
    plant.open_tick, plant.waiting, plant.live = 7, {"a0", "a1"}, {"a0", "a1"}
    plant._on_force("", answer("a0", 7, (1.0, 0.0)))
    plant._on_force("", answer("a0", 7, (0.0, 0.0)))  # e.g. a zero force on shutting down
    plant._on_force("", answer("a0", 6, (5.0, 5.0)))  # a tick already closed
    assert plant.answers["a0"][0].f == (1.0, 0.0)
    assert plant.waiting == {"a1"}  # still open: a1 has not answered
    assert (plant.duplicate_answers, plant.late_answers) == (1, 1)
    assert plant.late_from == {"a0"}
