"""Read a record's drawing channels back with the MCAP reader and check them.

Shared by tests/test_scene.py and tests/integration/test_view_record.py. Every message of
/tf, /scene and /log is validated against the JSON schema stored in the file for its channel,
and the schema must carry Foxglove's well-known name, so that Foxglove draws it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
from mcap.reader import make_reader

from plant.scene import SCENE_TOPICS, SCHEMA_NAMES


def drawing_messages(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """Topic -> [(log_ns, message)] of the drawing channels, each checked against its schema."""
    out: dict[str, list[tuple[int, dict]]] = {topic: [] for topic in SCENE_TOPICS}
    validators: dict[int, jsonschema.protocols.Validator] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=list(SCENE_TOPICS)):
            assert schema is not None and schema.name == SCHEMA_NAMES[channel.topic]
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            if schema.id not in validators:
                definition = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(definition)
                validators[schema.id] = jsonschema.Draft202012Validator(definition)
            msg = json.loads(message.data)
            validators[schema.id].validate(msg)
            out[channel.topic].append((message.log_time, msg))
    return out


def metadata(entity: dict) -> dict[str, str]:
    return {kv["key"]: kv["value"] for kv in entity.get("metadata", [])}


def agents_of(update: dict) -> dict[str, dict]:
    """agent_id -> that agent's entity in one SceneUpdate."""
    return {metadata(e)["agent_id"]: e for e in update["entities"] if e["id"].startswith("agent/")}


def arrow_force(entity: dict) -> tuple[float, float] | None:
    """The force an agent entity's arrow draws [N], from the arrow's geometry alone."""
    if not entity["arrows"]:
        return None
    (arrow,) = entity["arrows"]
    scale = float(metadata(entity)["force_scale"])
    q = arrow["pose"]["orientation"]  # a rotation about z: an arrow points along its x axis
    assert q["x"] == 0.0 and q["y"] == 0.0
    angle = 2 * math.atan2(q["z"], q["w"])
    length = (arrow["shaft_length"] + arrow["head_length"]) / scale
    return length * math.cos(angle), length * math.sin(angle)
