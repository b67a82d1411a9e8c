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


def test_an_answer_overtaken_by_its_agents_leave_is_dropped_but_not_called_late(
    tmp_path: Path,
) -> None:
    """Forces and liveliness reach the plant's code on two zenoh-python hand-off threads, so an
    agent's last answer, sent before its token went, can come after the leave that closed its
    tick."""
    config = PlantRunConfig("unit", BusConfig(), tmp_path / "run.mcap", clock="lockstep")
    plant = PlantProcess(config)
    plant.open_tick, plant.waiting, plant.live = 7, {"a1"}, {"a0", "a1"}
    plant.lockstep_done = True  # the barrier's bookkeeping only: no tick is run here
    plant._on_alive(plant.keys.alive("a1"), False)
    assert plant.waiting == set() and plant.left == {"a1"}  # tick 7 no longer waits for a1
    plant.open_tick = 8  # tick 7 closed without a1
    plant._on_force("", answer("a1", 7, (1.0, 0.0)))  # a1's answer to 7, overtaken
    assert (plant.answers_after_leave, plant.late_answers, plant.late_from) == (1, 0, set())
    assert "a1" not in plant.answers  # dropped: it acts on no tick
    plant._on_force("", answer("a0", 6, (1.0, 0.0)))  # a live agent's answer to a closed tick
    assert (plant.answers_after_leave, plant.late_answers, plant.late_from) == (1, 1, {"a0"})
    plant._on_alive(plant.keys.alive("a1"), True)  # back: its lateness counts again
    plant._on_force("", answer("a1", 7, (1.0, 0.0)))
    assert plant.left == set() and plant.late_answers == 2 and plant.late_from == {"a0", "a1"}
