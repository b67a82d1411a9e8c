"""Tests for plant/record.py (the MCAP run recorder) and plant/record_cli.py (show, plot)."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import signal
import time
from multiprocessing.connection import Connection
from multiprocessing.synchronize import Event as EventType
from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter

from plant.record import (
    TOPICS,
    RunRecord,
    RunRecorder,
    _json_bytes,
    read_record,
    resolve_record_path,
)
from plant.record_cli import plot, register, show
from plant.scene import SCENE_TOPICS

AGENTS = ("a0", "a1", "a2", "a3")
DT = 0.01
SCENARIO = {"name": "square-4", "agents": 4, "target": [1.0, 0.5, 0.3], "dt": DT}


class FakeClock:
    """A wall clock the test advances by hand, so the periodic flush is deterministic."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _state(k: int, agents_alive: int = 4) -> dict:
    err = 1.0 * np.exp(-0.05 * k)
    return {
        "seq": k,
        "t": k * DT,
        "pose": [1.0 - err, 0.5 - 0.5 * err, 0.3 - 0.3 * err],
        "velocity": [0.05 * err, 0.02 * err, 0.01 * err],
        "e": [err, 0.5 * err, 0.3 * err],
        "e_dot": [-0.05 * err, -0.02 * err, -0.01 * err],
        "error_norm": float(np.linalg.norm([err, 0.5 * err, 0.3 * err])),
        "agents_alive": agents_alive,
    }


def _force(k: int, agent: str) -> dict:
    i = AGENTS.index(agent)
    return {
        "t": k * DT,
        "seq": k,
        "agent_id": agent,
        "f": [0.1 * i, -0.1 * i],
        "r": [0.5 * (-1) ** i, 0.25],
        "state_seq": max(k - 1, 0),
        "age": DT if k else 0.0,
    }


def _forces(k: int, agents: list[str]) -> dict:
    """The /forces message of tick k: _force(k, a) for each agent, keyed by agent_id."""
    per_agent = {}
    for a in agents:
        f = _force(k, a)
        per_agent[a] = {name: f[name] for name in ("f", "r", "state_seq", "age")}
    return {"t": k * DT, "seq": k, "forces": per_agent}


def _write_run(
    path: Path, ticks: int = 200, summary: bool = True, writer: Any = None
) -> dict[str, list[dict]]:
    """A run: 4 agents join, an intruder is refused at tick 60, a2 goes stale at tick 120, an
    end event; returns what was written.

    ``writer`` is RunRecorder's (None: the MCAP file in this process).
    """
    written: dict[str, list[dict]] = {"states": [], "forces": [], "events": [], "telemetry": []}
    with RunRecorder(path, SCENARIO, writer=writer) as rec:
        for agent in AGENTS:
            ev = {"t": 0.0, "kind": "join", "agent_id": agent, "detail": "", "data": {}}
            rec.event(ev)
            written["events"].append(ev)
        for k in range(ticks):
            alive = 3 if k >= 120 else 4
            if k == 60:  # refused, never a member: not one of the agents seen
                ev = {"t": k * DT, "kind": "intruder", "agent_id": "ghost",
                      "detail": "refused: no_token", "data": {"reason": "no_token"}}  # fmt: skip
                rec.event(ev)
                written["events"].append(ev)
            if k == 120:
                ev = {
                    "t": k * DT,
                    "kind": "stale",
                    "agent_id": "a2",
                    "detail": "no force for 5 ticks",
                    "data": {"last_seq": 115},
                }
                rec.event(ev)
                written["events"].append(ev)
            state = _state(k, alive)
            rec.state(state)
            written["states"].append(state)
            acting = [a for a in AGENTS if not (a == "a2" and k >= 120)]
            rec.forces(_forces(k, acting))
            written["forces"].extend(_force(k, a) for a in acting)
            if k % 50 == 0:
                for agent in AGENTS:
                    tm = {
                        "agent_id": agent,
                        "loop_us": 42.5 + k,
                        "overruns": k // 50,
                        "mode": "run",
                    }
                    rec.telemetry(tm)
                    written["telemetry"].append(tm)
        end = {"t": ticks * DT, "kind": "end", "agent_id": "", "detail": "converged", "data": {}}
        rec.event(end)
        written["events"].append(end)
        if summary:
            rec.summary(
                {
                    "settling_time": 0.93,
                    "converged": True,
                    "final_error": 0.000123,
                    "rejections": {"bad_schema": 2, "stale_state": 5},
                }
            )
    return written


# -- round trip -------------------------------------------------------------------------------


def test_round_trip_every_channel(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    written = _write_run(path)
    record = read_record(path)
    assert record.complete
    assert record.scenario == SCENARIO
    assert record.states == written["states"]
    assert record.forces == written["forces"]
    assert record.events == written["events"]
    assert record.telemetry == written["telemetry"]
    assert record.summary == {
        "settling_time": 0.93,
        "converged": True,
        "final_error": 0.000123,
        "rejections": {"bad_schema": 2, "stale_state": 5},
    }
    assert record.state_array("pose").shape == (200, 3)
    np.testing.assert_allclose(record.state_array("t"), np.arange(200) * DT)
    assert record.duration == pytest.approx(199 * DT)


def test_file_is_an_indexed_mcap_with_json_channels_and_sim_time_log_times(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _write_run(path)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == set(TOPICS) | set(SCENE_TOPICS)  # tests/test_scene.py
        for channel in channels.values():
            assert channel.message_encoding == "json"
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        state_schema = json.loads(summary.schemas[channels["/state"].schema_id].data)
        assert {"pose", "error_norm", "e_dot"} <= set(state_schema["properties"])

        last: dict[str, int] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            payload = json.loads(message.data)
            if channel.topic in ("/state", "/forces", "/events"):
                assert message.log_time == round(payload["t"] * 1e9)
            assert message.publish_time == message.log_time
            assert message.log_time >= last.get(channel.topic, 0)
            last[channel.topic] = message.log_time
        assert last["/summary"] == 2_000_000_000  # the latest sim time seen (the end event)
        assert last["/scenario"] == 0


def test_log_time_never_goes_back_on_a_channel(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with RunRecorder(path, {}) as rec:
        rec.event({"t": 2.0, "kind": "join", "agent_id": "a0", "detail": "", "data": {}})
        rec.event({"t": 1.0, "kind": "leave", "agent_id": "a0", "detail": "", "data": {}})
        assert rec.clamped_count == 1
    with path.open("rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/events"])]
    assert times == [2_000_000_000, 2_000_000_000]
    assert [e["t"] for e in read_record(path).events] == [2.0, 1.0]  # the payload keeps its t


def test_numpy_values_are_recorded_as_plain_json(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with RunRecorder(path, {"target": np.array([1.0, 2.0, 0.5])}) as rec:
        state = _state(3)
        state.update(
            pose=np.array([0.1, 0.2, 0.3]),
            error_norm=np.float32(0.5),
            agents_alive=np.int64(4),
            seq=np.int32(3),
        )
        rec.state(state)
    record = read_record(path)
    assert record.scenario == {"target": [1.0, 2.0, 0.5]}
    assert record.states[0]["pose"] == [0.1, 0.2, 0.3]
    assert record.states[0]["error_norm"] == 0.5
    assert record.states[0]["agents_alive"] == 4
    assert record.states[0]["seq"] == 3


def test_recorder_rejects_writes_after_close_and_a_second_summary(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run.mcap", {})
    rec.summary({"converged": False})
    with pytest.raises(RuntimeError, match="summary already written"):
        rec.summary({"converged": True})
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        rec.state(_state(0))
    assert read_record(tmp_path / "run.mcap").summary == {"converged": False}


# -- durability -------------------------------------------------------------------------------


def test_periodic_flush_puts_everything_on_disk_without_close(tmp_path: Path) -> None:
    clock = FakeClock()
    path = tmp_path / "run.mcap"
    rec = RunRecorder(path, SCENARIO, flush_interval_s=0.5, clock=clock)
    try:
        for k in range(50):
            rec.state(_state(k))
        rec.event({"t": 0.2, "kind": "join", "agent_id": "a0", "detail": "", "data": {}})
        clock.now += 0.49
        rec.forces(_forces(49, ["a0"]))
        # Not yet due: only the scenario (flushed at the start) is on disk.
        before = tmp_path / "before.mcap"
        shutil.copyfile(path, before)
        early = read_record(before)
        assert early.scenario == SCENARIO
        assert early.states == [] and early.forces == [] and not early.complete

        clock.now += 0.01  # 0.5 s of wall time since the last flush: the next write flushes
        rec.telemetry({"agent_id": "a0", "loop_us": 40.0})
        crashed = tmp_path / "crashed.mcap"
        shutil.copyfile(path, crashed)  # the bytes a SIGKILL would leave: close() never runs
        record = read_record(crashed)
        assert not record.complete
        assert record.summary is None
        assert record.scenario == SCENARIO
        assert [s["seq"] for s in record.states] == list(range(50))
        assert record.events[0]["kind"] == "join"
        assert record.forces == [_force(49, "a0")]
        assert record.telemetry == [{"agent_id": "a0", "loop_us": 40.0}]
    finally:
        rec.close()
    assert read_record(path).complete


def test_default_clock_flushes_once_the_interval_has_passed(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run.mcap", {}, flush_interval_s=0.02)
    try:
        start_flushes, start = rec.flush_count, time.monotonic()
        k = 0
        while rec.flush_count == start_flushes and time.monotonic() - start < 10.0:
            rec.state(_state(k))  # real work, not a sleep: the flush is due after 20 ms of it
            k += 1
        assert rec.flush_count == start_flushes + 1
        assert time.monotonic() - start >= 0.02
        shutil.copyfile(tmp_path / "run.mcap", tmp_path / "copy.mcap")
        assert len(read_record(tmp_path / "copy.mcap").states) == k
    finally:
        rec.close()


def _record_then_hang(path: str, conn: Connection, stop: EventType) -> None:
    """Child process: record, flush, record an unflushed tail, report, wait to be SIGKILLed."""
    clock = FakeClock()
    rec = RunRecorder(path, SCENARIO, flush_interval_s=0.5, clock=clock)
    for k in range(100):
        rec.state(_state(k))
    clock.now += 1.0
    rec.state(_state(100))  # due: this write flushes states 0..100
    flushed = rec.flush_count
    for k in range(101, 151):
        rec.state(_state(k))  # the clock stands still: these stay in the open chunk
    conn.send((101, flushed))
    stop.wait(60.0)  # the parent SIGKILLs us long before this


def test_sigkilled_recorder_leaves_a_readable_truncated_file(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    stop = ctx.Event()
    child = ctx.Process(target=_record_then_hang, args=(str(path), child_conn, stop), daemon=True)
    child.start()
    try:
        assert parent_conn.poll(60.0), "child never reported its flush"
        n_flushed, flush_count = parent_conn.recv()
        assert flush_count == 2  # the one at start (scenario) and the periodic one
        os.kill(child.pid, signal.SIGKILL)
        child.join(10.0)
        assert child.exitcode == -signal.SIGKILL
    finally:
        if child.is_alive():
            child.kill()
        child.join(10.0)
    assert not child.is_alive()
    record = read_record(path)
    assert not record.complete
    assert record.summary is None
    assert record.scenario == SCENARIO
    assert [s["seq"] for s in record.states] == list(range(n_flushed))


@pytest.fixture(scope="module")
def chunked_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, RunRecord]:
    """A complete file flushed every 10 ticks (many chunks), and its full read-back."""
    clock = FakeClock()
    path = tmp_path_factory.mktemp("chunked") / "run.mcap"
    with RunRecorder(path, SCENARIO, flush_interval_s=0.5, clock=clock) as rec:
        for k in range(60):
            rec.state(_state(k))
            rec.forces(_forces(k, ["a1"]))
            if k % 10 == 9:
                clock.now += 0.5
        rec.summary({"converged": True})
    return path.read_bytes(), read_record(path)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_a_file_cut_anywhere_reads_back_a_prefix(
    chunked_run: tuple[bytes, RunRecord],
    tmp_path_factory: pytest.TempPathFactory,
    data: st.DataObject,
) -> None:
    full_bytes, full = chunked_run
    cut = data.draw(st.integers(min_value=0, max_value=len(full_bytes)), label="cut")
    path = tmp_path_factory.getbasetemp() / "cut.mcap"
    path.write_bytes(full_bytes[:cut])
    if cut < 8:
        with pytest.raises(ValueError, match="not an MCAP file"):
            read_record(path)
        return
    record = read_record(path)
    assert record.complete == (cut == len(full_bytes))
    assert record.states == full.states[: len(record.states)]
    assert record.forces == full.forces[: len(record.forces)]
    assert record.summary in (None, full.summary)
    if record.states:
        assert record.scenario == SCENARIO


# -- show and plot ----------------------------------------------------------------------------


def test_show_reports_the_key_figures(tmp_path: Path) -> None:
    _write_run(tmp_path / "run.mcap")
    text = show(tmp_path)  # a run directory works as well as the file
    assert "square-4" in text
    assert "complete" in text and "TRUNCATED" not in text
    assert "1.990 s" in text  # duration
    assert "200 (seq 0..199)" in text  # ticks
    assert "final error    0.000123" in text
    assert "settling time  0.93 s" in text
    assert "converged      yes" in text
    assert "agents seen    4: a0, a1, a2, a3" in text
    assert "agents dropped 1: a2 (stale at 1.200 s)" in text
    assert "bad_schema" in text and "stale_state" in text  # rejections
    rows = [line.split() for line in text.splitlines()]
    assert ["0.000", "join", "a0"] in [r[:3] for r in rows]
    assert ["1.200", "stale", "a2", "no", "force"] in [r[:5] for r in rows]
    assert ["2.000", "end", "-", "converged"] in [r[:4] for r in rows]


def test_show_json_prints_the_summary(tmp_path: Path) -> None:
    _write_run(tmp_path / "run.mcap")
    assert json.loads(show(tmp_path / "run.mcap", as_json=True))["final_error"] == 0.000123


def test_show_a_crashed_run(tmp_path: Path) -> None:
    clock = FakeClock()
    rec = RunRecorder(tmp_path / "run.mcap", SCENARIO, clock=clock)
    try:
        for k in range(30):
            rec.state(_state(k))
        clock.now += 1.0
        rec.state(_state(30))
        shutil.copyfile(tmp_path / "run.mcap", tmp_path / "crashed.mcap")
    finally:
        rec.close()
    text = show(tmp_path / "crashed.mcap")
    assert "TRUNCATED" in text
    assert "31 (seq 0..30)" in text
    assert f"final error    {_state(30)['error_norm']:.4g} (last state)" in text
    assert "no summary" in text
    assert show(tmp_path / "crashed.mcap", as_json=True) == "null"


def test_plot_writes_a_png_next_to_the_record(tmp_path: Path) -> None:
    _write_run(tmp_path / "run.mcap")
    out = plot(tmp_path)
    assert out == tmp_path / "run.png"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 400 and image.shape[1] > 400
    assert image[..., :3].std() > 0.05  # something was drawn, not a blank canvas


def test_plot_to_a_chosen_path(tmp_path: Path) -> None:
    _write_run(tmp_path / "run.mcap", summary=False)
    out = plot(tmp_path / "run.mcap", out=tmp_path / "figs" / "x.png")
    assert out == tmp_path / "figs" / "x.png"
    assert out.stat().st_size > 10_000


def test_plot_without_states_is_a_clear_error(tmp_path: Path) -> None:
    RunRecorder(tmp_path / "empty.mcap", SCENARIO).close()
    with pytest.raises(ValueError, match="no /state messages"):
        plot(tmp_path / "empty.mcap")


def test_register_adds_show_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_run(tmp_path / "run.mcap")
    parser = argparse.ArgumentParser(prog="eciton")
    register(parser.add_subparsers(dest="command", required=True))

    args = parser.parse_args(["show", str(tmp_path), "--json"])
    assert args.func(args) == 0
    assert json.loads(capsys.readouterr().out)["converged"] is True

    args = parser.parse_args(["plot", str(tmp_path), "--out", str(tmp_path / "p.png")])
    assert args.func(args) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 0

    args = parser.parse_args(["show", str(tmp_path / "missing")])
    assert args.func(args) == 1
    assert "missing" in capsys.readouterr().err

    with pytest.raises(SystemExit):
        parser.parse_args(["plot", "--help"])
    assert "--out PNG" in capsys.readouterr().out


def _write_raw_mcap(path: Path, messages: list[tuple[str, dict]]) -> None:
    """An MCAP file with the given (topic, JSON payload) messages and nothing else."""
    with path.open("wb") as f:
        writer = McapWriter(f)
        writer.start()
        channels: dict[str, int] = {}
        for topic, msg in messages:
            if topic not in channels:
                schema = writer.register_schema("x", "jsonschema", b'{"type":"object"}')
                channels[topic] = writer.register_channel(topic, "json", schema)
            writer.add_message(channels[topic], 0, json.dumps(msg).encode(), 0)
        writer.finish()


def test_a_record_with_one_force_message_per_agent_reads_back_the_same(tmp_path: Path) -> None:
    """Records written before /forces (one /force message per agent per tick) still read."""
    per_agent = [_force(k, a) for k in range(3) for a in AGENTS]
    old = tmp_path / "old.mcap"
    _write_raw_mcap(old, [("/force", f) for f in per_agent])
    new = tmp_path / "new.mcap"
    _write_raw_mcap(new, [("/forces", _forces(k, list(AGENTS))) for k in range(3)])
    assert read_record(old).forces == per_agent
    assert read_record(new).forces == per_agent


def test_a_malformed_forces_message_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    _write_raw_mcap(path, [("/forces", {"t": 0.0, "seq": 0, "forces": [1, 2]})])
    with pytest.raises(ValueError, match=r"bad\.mcap: malformed /forces message"):
        read_record(path)


# -- bad paths --------------------------------------------------------------------------------


def test_read_record_names_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="nope.mcap"):
        read_record(tmp_path / "nope.mcap")


def test_read_record_rejects_what_is_not_mcap(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("just some text, long enough to have eight bytes")
    with pytest.raises(ValueError, match=r"notes\.mcap: not an MCAP file"):
        read_record(bad)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.mcap: not an MCAP file"):
        read_record(empty)
    with pytest.raises(ValueError, match="not an existing file"):
        read_record(tmp_path)


def test_resolve_record_path(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such run"):
        resolve_record_path(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="no run.mcap"):
        resolve_record_path(tmp_path)

    new, old = tmp_path / "a.mcap", tmp_path / "b.mcap"
    new.write_bytes(b"x")
    old.write_bytes(b"x")
    os.utime(new, (2_000_000_000, 2_000_000_000))
    os.utime(old, (1_000_000_000, 1_000_000_000))
    assert resolve_record_path(tmp_path) == new  # newest by mtime, not last by name
    assert resolve_record_path(old) == old

    (tmp_path / "run.mcap").write_bytes(b"x")
    os.utime(tmp_path / "run.mcap", (0, 0))
    assert resolve_record_path(tmp_path) == tmp_path / "run.mcap"  # run.mcap wins
    assert resolve_record_path(str(tmp_path)) == tmp_path / "run.mcap"


@pytest.mark.parametrize(
    "msg",
    [
        {"seq": 3, "t": 0.03, "pose": [0.1, -2.5e-7, 3.0], "n": 10**18, "ok": True},
        {"t": 1.0, "f": (float("nan"), 1.0)},  # NaN: json.dumps writes NaN, never null
        {"t": 1.0, "e": [float("inf"), -float("inf")]},
        {"settling_time": None, "converged": False},
        {"detail": "null pointer", "data": {"x": "null"}},
        {"y": np.array([1.0, 2.0]), "k": np.float64(0.5), "i": np.int64(7)},
        {"unicode": "é ✓", "empty": {}, "list": []},
    ],
)
def test_json_bytes_read_back_as_what_json_dumps_writes(msg: dict) -> None:
    expected = json.dumps(msg, separators=(",", ":"), default=lambda o: o.tolist()).encode()
    got = _json_bytes(msg)
    if b"NaN" in expected or b"Infinity" in expected:
        assert got == expected  # never null for a non-finite float
    else:
        assert json.loads(got) == json.loads(expected)


def test_a_run_is_found_by_its_name_under_runs(tmp_path: Path, monkeypatch) -> None:
    record = tmp_path / "runs" / "fig3-a" / "run.mcap"
    _write_run(record, ticks=5)
    monkeypatch.chdir(tmp_path)
    assert resolve_record_path("fig3-a") == Path("runs") / "fig3-a" / "run.mcap"
    with pytest.raises(FileNotFoundError):
        resolve_record_path("fig3-b")
