"""Generate the Foxglove files the repository ships, from Foxglove's own SDK (foxglove-sdk).

Two outputs, both committed, so that recording and viewing need no foxglove-sdk (a 54 MB Rust
extension) at run time:

- ``plant/foxglove_schemas.json``: the JSON schemas of the well-known Foxglove messages the
  record writes (foxglove.FrameTransform, foxglove.SceneUpdate, foxglove.Log). The SDK ships
  each schema as a protobuf FileDescriptorSet (``foxglove.messages.X.get_schema()``); this module
  reads those descriptors and writes the JSON schema of the same message in Foxglove's JSON
  mapping (times and durations as ``{sec, nsec}``, enums as integers, bytes as base64 strings),
  the mapping Foxglove uses to read JSON-encoded well-known messages. Field names, nesting,
  types and enum values all come from the SDK; nothing is typed in by hand. Every object schema
  gets ``additionalProperties: false`` so that a misspelt field fails validation.
- ``deploy/foxglove_layout.json``: a Foxglove layout built with ``foxglove.layouts``.

``python -m plant.foxglove_gen`` rewrites both; tests/test_scene_schemas.py checks that the
shipped files equal what the installed SDK generates.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

SCHEMA_NAMES = ("foxglove.FrameTransform", "foxglove.SceneUpdate", "foxglove.Log")
ROOT = Path(__file__).resolve().parent.parent
SCHEMAS_PATH = ROOT / "plant" / "foxglove_schemas.json"
LAYOUT_PATH = ROOT / "deploy" / "foxglove_layout.json"

# google/protobuf/descriptor.proto, the parts read here (field numbers of that frozen file)
_LABEL_REPEATED = 3
_TYPE_MESSAGE, _TYPE_ENUM, _TYPE_BYTES, _TYPE_BOOL, _TYPE_STRING = 11, 14, 12, 8, 9
_FLOAT_TYPES = {1, 2}  # double, float
_UNSIGNED_TYPES = {4, 6, 7, 13}  # uint64, fixed64, fixed32, uint32
_SIGNED_TYPES = {3, 5, 15, 16, 17, 18}  # int64, int32, sfixed32, sfixed64, sint32, sint64


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _fields(data: bytes) -> Iterator[tuple[int, int | bytes]]:
    """(field number, value) of one protobuf message: ints for varints, bytes for the rest."""
    pos = 0
    while pos < len(data):
        tag, pos = _varint(data, pos)
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            value, pos = _varint(data, pos)
            yield number, value
        elif wire == 2:
            length, pos = _varint(data, pos)
            yield number, data[pos : pos + length]
            pos += length
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            yield number, data[pos : pos + size]
            pos += size
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")


def _descriptors(fds: bytes) -> tuple[dict[str, list[dict]], dict[str, list[tuple[str, int]]]]:
    """Messages (full name -> fields) and enums (full name -> values) of a FileDescriptorSet."""
    messages: dict[str, list[dict]] = {}
    enums: dict[str, list[tuple[str, int]]] = {}

    def enum(prefix: str, data: bytes) -> None:
        name, values = "", []
        for n, v in _fields(data):
            if n == 1:
                name = v.decode()
            elif n == 2:
                vals = dict(_fields(v))
                values.append((vals[1].decode(), int(vals.get(2, 0))))
        enums[f"{prefix}.{name}"] = values

    def message(prefix: str, data: bytes) -> None:
        name, fields, nested = "", [], []
        for n, v in _fields(data):
            if n == 1:
                name = v.decode()
            elif n == 2:
                f = dict(_fields(v))
                fields.append(
                    {
                        "name": f[1].decode(),
                        "label": int(f.get(4, 1)),
                        "type": int(f[5]),
                        "type_name": f.get(6, b"").decode(),
                    }
                )
            elif n in (3, 4):
                nested.append((n, v))
        full = f"{prefix}.{name}"
        messages[full] = fields
        for n, v in nested:
            (message if n == 3 else enum)(full, v)

    for n, file_data in _fields(fds):
        if n != 1:
            continue
        package, bodies = "", []
        for fn, fv in _fields(file_data):
            if fn == 2:
                package = fv.decode()
            elif fn in (4, 5):
                bodies.append((fn, fv))
        for fn, fv in bodies:
            (message if fn == 4 else enum)(f".{package}", fv)
    return messages, enums


def _time_schema(title: str, signed: bool) -> dict[str, Any]:
    sec: dict[str, Any] = {"type": "integer"} if signed else {"type": "integer", "minimum": 0}
    return {
        "title": title,
        "type": "object",
        "properties": {
            "sec": sec,
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
        "additionalProperties": False,
    }


def _field_schema(field: dict, messages: dict, enums: dict) -> dict[str, Any]:
    kind, type_name = field["type"], field["type_name"]
    if kind == _TYPE_MESSAGE:
        if type_name == ".google.protobuf.Timestamp":
            schema = _time_schema("time", signed=False)
        elif type_name == ".google.protobuf.Duration":
            schema = _time_schema("duration", signed=True)
        else:
            schema = _message_schema(type_name, messages, enums)
    elif kind == _TYPE_ENUM:
        schema = {
            "title": type_name.lstrip("."),
            "oneOf": [{"title": n, "const": v} for n, v in enums[type_name]],
        }
    elif kind in _FLOAT_TYPES:
        schema = {"type": "number"}
    elif kind in _UNSIGNED_TYPES:
        schema = {"type": "integer", "minimum": 0}
    elif kind in _SIGNED_TYPES:
        schema = {"type": "integer"}
    elif kind == _TYPE_BOOL:
        schema = {"type": "boolean"}
    elif kind == _TYPE_STRING:
        schema = {"type": "string"}
    elif kind == _TYPE_BYTES:
        schema = {"type": "string", "contentEncoding": "base64"}
    else:
        raise ValueError(f"{field['name']}: unsupported protobuf type {kind}")
    if field["label"] == _LABEL_REPEATED:
        return {"type": "array", "items": schema}
    return schema


def _message_schema(full_name: str, messages: dict, enums: dict) -> dict[str, Any]:
    fields = messages[full_name]
    return {
        "title": full_name.lstrip("."),
        "type": "object",
        "properties": {f["name"]: _field_schema(f, messages, enums) for f in fields},
        "additionalProperties": False,
    }


def json_schema(name: str) -> dict[str, Any]:
    """The JSON schema of well-known Foxglove message ``name`` (e.g. "foxglove.Log")."""
    import foxglove.messages as fm  # the SDK: only here, at generation time

    sdk_schema = getattr(fm, name.split(".", 1)[1]).get_schema()
    if sdk_schema.name != name or sdk_schema.encoding != "protobuf":
        raise ValueError(f"unexpected SDK schema {sdk_schema.name} ({sdk_schema.encoding})")
    messages, enums = _descriptors(bytes(sdk_schema.data))
    schema = _message_schema(f".{name}", messages, enums)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}


def all_schemas() -> dict[str, dict[str, Any]]:
    return {name: json_schema(name) for name in SCHEMA_NAMES}


def layout() -> dict[str, Any]:
    """The run layout: the 3D scene, ||e|| and x/y/theta plots, the log."""
    import foxglove.layouts as fl

    from plant.scene import TOPIC_LOG, TOPIC_SCENE

    def series(path: str, label: str) -> Any:
        return fl.PlotSeries(value=path, label=label)

    three_d = fl.ThreeDeePanel(
        config=fl.ThreeDeeConfig(
            follow_tf="world",
            fixed_frame="world",
            follow_mode="follow-none",
            topics={TOPIC_SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
            camera_state=fl.ThreeDeeCameraState(
                perspective=False, distance=4.0, phi=0.0, theta_offset=90.0,
                target_offset=(0.6, 0.6, 0.0),
            ),
        ),
    )  # fmt: skip
    error_plot = fl.PlotPanel(
        config=fl.PlotConfig(
            paths=[series("/state.error_norm", "||e||")],
        ),
        title="||e||",
    )
    pose_plot = fl.PlotPanel(
        config=fl.PlotConfig(
            paths=[
                series("/state.pose[0]", "x [m]"),
                series("/state.pose[1]", "y [m]"),
                series("/state.pose[2]", "theta [rad]"),
            ],
        ),
        title="pose x, y, theta",
    )
    log_panel = fl.LogPanel(config=fl.LogConfig(topic_to_render=TOPIC_LOG))
    content = fl.SplitContainer(
        direction="row",
        items=[
            fl.SplitItem(content=three_d, proportion=3),
            fl.SplitItem(
                proportion=2,
                content=fl.SplitContainer(
                    direction="column",
                    items=[
                        fl.SplitItem(content=error_plot),
                        fl.SplitItem(content=pose_plot),
                        fl.SplitItem(content=log_panel),
                    ],
                ),
            ),
        ],
    )
    return json.loads(fl.Layout(content=content).to_json())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m plant.foxglove_gen", description=__doc__)
    parser.parse_args(argv)
    SCHEMAS_PATH.write_text(json.dumps(all_schemas(), indent=1, sort_keys=True) + "\n")
    LAYOUT_PATH.write_text(json.dumps(layout(), indent=1, sort_keys=True) + "\n")
    print(SCHEMAS_PATH)
    print(LAYOUT_PATH)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
