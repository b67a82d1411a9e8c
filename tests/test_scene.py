"""Tests for plant/scene.py: the record's /tf, /scene and /log channels (Foxglove's schemas).

A record is written through RunRecorder (in this process, and through the record writer
process), read back with mcap.reader, every drawing message validated against the JSON schema
stored for its channel (tests/scene_check.py), and the drawing compared with the data recorded:
the pose, the agents at their mounting points, the arrows against the applied forces, the
agents' states and the events.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import pytest

from plant.record import TOPIC_STATE, RunRecorder, read_record
from plant.record_writer import WriterProcess
from plant.scene import (
    SCENE_ENTITY_RATE,
    SCENE_PERIOD,
    SCHEMA_NAMES,
    STATE_COLOURS,
    TOPIC_LOG,
    TOPIC_SCENE,
    TOPIC_TF,
)
from tests.scene_check import agents_of, arrow_force, drawing_messages, metadata

DT = 0.01
R = 0.25
MOUNTS = {"a0": [R, 0.0], "a1": [0.0, R], "a2": [-R, 0.0], "a3": [0.0, -R]}
TARGET = [1.0, 0.5, 0.3]
FAULT_T = 0.05  # the scenario kills a1 then
SCENARIO = {
    "agents": [{"agent_id": a, "r": r, "index": i} for i, (a, r) in enumerate(MOUNTS.items())],
    "object": {"m": 1.0, "I": 1.0, "R": R},
    "target": TARGET,
    "faults": [{"kind": "kill", "t": FAULT_T, "agents": ["a1"]}],
}
TICKS = 30
FAILSAFE_TICKS = range(5, 8)  # a2's force computed from no state (state_seq -1)
A1_GONE, A1_LEAVE = 6, 9  # a1 stops acting at tick 6, its leave event at tick 9
A3_STALE = 12  # a3 stops acting at tick 12: stale (joined, not left)


def pose(k: int) -> list[float]:
    return [0.03 * k, -0.01 * k, 0.05 * k - 0.4]


def force(agent: int, k: int) -> list[float]:
    return [math.cos(0.3 * k + agent) * (1 + agent), math.sin(0.3 * k + agent) * (2 - 0.3 * agent)]


def acting(k: int) -> dict[str, dict]:
    out = {}
    for i, agent_id in enumerate(MOUNTS):
        if agent_id == "a1" and k >= A1_GONE or agent_id == "a3" and k >= A3_STALE:
            continue
        state_seq = -1 if agent_id == "a2" and k in FAILSAFE_TICKS else k
        out[agent_id] = {"f": force(i, k), "r": MOUNTS[agent_id], "state_seq": state_seq}
    return out


def expected_state(agent_id: str, k: int) -> str:
    """Closed form of the states the scenario above goes through."""
    if agent_id == "a1" and k >= A1_GONE:
        return "dead" if k >= A1_LEAVE else "stale"
    if agent_id == "a3" and k >= A3_STALE:
        return "stale"
    if agent_id == "a2" and k in FAILSAFE_TICKS:
        return "failsafe"
    return "running"


def write_run(path: Path, writer=None) -> None:
    with RunRecorder(path, SCENARIO, writer=writer) as rec:
        for k in range(TICKS):
            t = k * DT
            if k == 0:
                for agent_id in MOUNTS:
                    rec.event({"t": t, "kind": "join", "agent_id": agent_id, "detail": "first"})
            if k == A1_LEAVE:
                rec.event({"t": t, "kind": "leave", "agent_id": "a1", "detail": "token gone"})
            rec.state(
                {"seq": k, "t": t, "pose": pose(k), "velocity": [0.0] * 3, "e": [0.0] * 3,
                 "e_dot": [0.0] * 3, "error_norm": 1.0 / (k + 1)}
            )  # fmt: skip
            rec.forces({"t": t, "seq": k, "forces": acting(k)})
        rec.summary({"converged": True})


def tick_of(log_ns: int) -> int:
    return round(log_ns * 1e-9 / DT)


@pytest.mark.parametrize("writer", [None, WriterProcess], ids=["in-process", "writer-process"])
def test_the_drawing_channels_validate_and_match_the_recorded_run(tmp_path, writer):
    path = tmp_path / "run.mcap"
    write_run(path, writer)
    drawing = drawing_messages(path)

    # /tf: one transform per state, world -> object, the recorded pose
    assert len(drawing[TOPIC_TF]) == TICKS
    for log_ns, tf in drawing[TOPIC_TF]:
        x, y, theta = pose(tick_of(log_ns))
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "object")
        assert tf["translation"] == pytest.approx({"x": x, "y": y, "z": 0.0}, abs=1e-12)
        rot = tf["rotation"]
        assert rot == pytest.approx(
            {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)}, abs=1e-12
        )
        assert tf["timestamp"]["sec"] * 10**9 + tf["timestamp"]["nsec"] == log_ns

    # /scene: every tick where a state changes has an update, the rest at most every period
    scenes = drawing[TOPIC_SCENE]
    ticks = [tick_of(ns) for ns, _ in scenes]
    assert ticks == sorted(ticks) and ticks[0] == 0 and ticks[-1] == TICKS - 1
    for k in (A1_GONE, A1_LEAVE, A3_STALE, FAILSAFE_TICKS[0], FAILSAFE_TICKS[-1] + 1):
        assert k in ticks, f"no scene update when a state changed at tick {k}"
    assert max(b - a for a, b in zip(ticks, ticks[1:], strict=False)) <= round(SCENE_PERIOD / DT)
    for log_ns, update in scenes:
        k = tick_of(log_ns)
        entities = {e["id"]: e for e in update["entities"]}
        disc = entities["object"]
        assert disc["frame_id"] == "object" and disc["frame_locked"]
        assert disc["cylinders"][0]["size"]["x"] == pytest.approx(2 * R)
        target = entities["target"]
        assert target["frame_id"] == "world"
        p = target["lines"][0]["pose"]
        assert [p["position"]["x"], p["position"]["y"]] == TARGET[:2]
        assert 2 * math.atan2(p["orientation"]["z"], p["orientation"]["w"]) == pytest.approx(
            TARGET[2]
        )
        agents = agents_of(update)
        assert sorted(agents) == sorted(MOUNTS)
        forces = acting(k)
        for agent_id, entity in agents.items():
            assert entity["frame_id"] == "object" and entity["frame_locked"]
            position = entity["spheres"][0]["pose"]["position"]
            assert [position["x"], position["y"]] == MOUNTS[agent_id]
            assert metadata(entity)["state"] == expected_state(agent_id, k), (agent_id, k)
            drawn = arrow_force(entity)
            if agent_id in forces:
                assert drawn == pytest.approx(forces[agent_id]["f"], rel=1e-9, abs=1e-12)
                arrow_at = entity["arrows"][0]["pose"]["position"]
                assert [arrow_at["x"], arrow_at["y"]] == MOUNTS[agent_id]
            else:
                assert drawn is None, f"{agent_id} did not act on tick {k} but has an arrow"

    # /log: each event, and the scheduled fault when the run reaches it, in time order
    logs = drawing[TOPIC_LOG]
    texts = [m["message"] for _, m in logs]
    assert len(logs) == len(read_record(path).events) + 1
    assert [ns for ns, _ in logs] == sorted(ns for ns, _ in logs)
    (fault,) = [(ns, m) for ns, m in logs if m["message"].startswith("fault")]
    assert fault[0] == round(FAULT_T * 1e9) and fault[1]["level"] == 4  # ERROR
    assert "leave a1: token gone" in texts


def test_the_record_channels_are_still_there(tmp_path):
    """The drawing channels are extra: the record reads back as before."""
    path = tmp_path / "run.mcap"
    write_run(path)
    record = read_record(path)
    assert record.complete and len(record.states) == TICKS
    assert [s["pose"] for s in record.states] == [pose(k) for k in range(TICKS)]
    assert len(record.forces) == sum(len(acting(k)) for k in range(TICKS))


def test_a_misspelt_field_fails_the_shipped_schema():
    """The schemas are strict enough to catch a wrong field name or type."""
    from plant.scene import scene_schemas

    scene = jsonschema.Draft202012Validator(scene_schemas()[SCHEMA_NAMES[TOPIC_SCENE]])
    scene.validate({"entities": [{"id": "x", "frame_id": "object", "arrows": []}]})
    with pytest.raises(jsonschema.ValidationError):
        scene.validate({"entities": [{"id": "x", "frame": "object"}]})
    with pytest.raises(jsonschema.ValidationError):
        scene.validate({"entities": [{"timestamp": {"sec": 1.5, "nsec": 0}}]})
    log = jsonschema.Draft202012Validator(scene_schemas()[SCHEMA_NAMES[TOPIC_LOG]])
    with pytest.raises(jsonschema.ValidationError):
        log.validate({"level": 7, "message": "no such level"})


def test_the_shipped_schemas_and_layout_are_what_the_foxglove_sdk_generates():
    pytest.importorskip("foxglove", reason="foxglove-sdk not installed (pip install foxglove-sdk)")
    from plant import foxglove_gen

    assert json.loads(foxglove_gen.SCHEMAS_PATH.read_text()) == foxglove_gen.all_schemas()
    assert json.loads(foxglove_gen.LAYOUT_PATH.read_text()) == foxglove_gen.layout()


def test_the_layout_draws_channels_the_record_has(tmp_path):
    """Every topic the shipped layout names is written by a record."""
    from plant import foxglove_gen

    text = foxglove_gen.LAYOUT_PATH.read_text()
    layout = json.loads(text)
    assert layout["content"]["items"], "empty layout"
    path = tmp_path / "run.mcap"
    write_run(path)
    from mcap.reader import make_reader

    with path.open("rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    named = {TOPIC_SCENE, TOPIC_LOG, TOPIC_STATE}
    for topic in named:
        assert f'"{topic}' in text, f"the layout does not show {topic}"
    assert named <= topics


def test_a_non_finite_force_is_drawn_from_what_the_record_wrote(tmp_path):
    """The recorder writes a non-finite float as json writes it (NaN), which msgspec does not
    read: the scene still comes, and the agent's f reads back as the recorded values."""
    path = tmp_path / "run.mcap"
    with RunRecorder(path, SCENARIO) as rec:
        rec.state(
            {"seq": 0, "t": 0.0, "pose": pose(0), "velocity": [0.0] * 3, "e": [0.0] * 3,
             "e_dot": [0.0] * 3, "error_norm": 1.0}
        )  # fmt: skip
        forces = acting(0)
        forces["a0"]["f"] = [float("nan"), 1.5]
        forces["a1"]["f"] = [float("inf"), -2.0]
        rec.forces({"t": 0.0, "seq": 0, "forces": forces})
        rec.summary({"converged": False})
    (scene,) = [update for _, update in drawing_messages(path)[TOPIC_SCENE]]
    agents = agents_of(scene)
    f_a0 = json.loads(metadata(agents["a0"])["f"])
    assert math.isnan(f_a0[0]) and f_a0[1] == 1.5
    assert json.loads(metadata(agents["a1"])["f"]) == [math.inf, -2.0]
    assert json.loads(metadata(agents["a2"])["f"]) == forces["a2"]["f"]


def test_an_agent_s_colour_label_and_f_follow_its_state_and_force_on_every_scene(tmp_path):
    """Each scene's agent entity shows that tick's state (colour and label) and force (its f
    text), not those of an earlier scene."""
    path = tmp_path / "run.mcap"
    write_run(path)
    seen_states = set()
    for log_ns, update in drawing_messages(path)[TOPIC_SCENE]:
        k = tick_of(log_ns)
        forces = acting(k)
        for agent_id, entity in agents_of(update).items():
            state = expected_state(agent_id, k)
            seen_states.add(state)
            rgba = entity["spheres"][0]["color"]
            assert (rgba["r"], rgba["g"], rgba["b"], rgba["a"]) == STATE_COLOURS[state]
            assert entity["texts"][0]["text"] == f"{agent_id} {state}"
            f = json.loads(metadata(entity)["f"])
            assert f == (forces[agent_id]["f"] if agent_id in forces else [0.0, 0.0])
    assert seen_states == {"running", "failsafe", "stale", "dead"}


def test_a_swarm_of_hundreds_is_drawn_within_the_entity_budget_and_a_change_still_shows(tmp_path):
    """512 agents: at most SCENE_ENTITY_RATE entities per sim second (about 10 scenes a
    second, not 25), and an agent that stops acting is drawn stale within one budget
    interval of it."""
    n, ticks, gone_at = 512, 100, 57  # 1 s of sim at 100 Hz; a7 stops acting at tick 57
    mounts = {f"a{i}": [R * math.cos(i), R * math.sin(i)] for i in range(n)}
    scenario = {
        "agents": [{"agent_id": a, "r": r, "index": i} for i, (a, r) in enumerate(mounts.items())],
        "object": {"m": 1.0, "I": 1.0, "R": R},
    }
    path = tmp_path / "run.mcap"
    with RunRecorder(path, scenario) as rec:
        for agent_id in mounts:
            rec.event({"t": 0.0, "kind": "join", "agent_id": agent_id, "detail": ""})
        for k in range(ticks):
            rec.state(
                {"seq": k, "t": k * DT, "pose": pose(k), "velocity": [0.0] * 3, "e": [0.0] * 3,
                 "e_dot": [0.0] * 3, "error_norm": 1.0}
            )  # fmt: skip
            forces = {
                a: {"f": [0.1, 0.0], "r": r, "state_seq": k}
                for a, r in mounts.items()
                if not (a == "a7" and k >= gone_at)
            }
            rec.forces({"t": k * DT, "seq": k, "forces": forces})
        rec.summary({"converged": True})
    scenes = drawing_messages(path)[TOPIC_SCENE]
    interval = (n + 2) / SCENE_ENTITY_RATE  # [s] sim between two scenes at most this often
    times = [ns * 1e-9 for ns, _ in scenes]
    assert min(b - a for a, b in zip(times, times[1:-1], strict=False)) >= interval - 1e-9
    assert len(scenes) <= ticks * DT / interval + 2  # the last one is forced out at the end
    first_stale = next(t for t, (_, u) in zip(times, scenes, strict=True)
                       if metadata(agents_of(u)["a7"])["state"] == "stale")  # fmt: skip
    assert gone_at * DT <= first_stale <= gone_at * DT + interval + DT
    assert all(len(agents_of(u)) == n for _, u in scenes)
