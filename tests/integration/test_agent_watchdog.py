"""A real agent process's watchdog, end to end: the test plays the plant.

One `python -m agent_fw` process (its own run name, a loopback endpoint the test listens on)
gets PlantState from the test; the test reads its force and telemetry. When the state stream
stops, the agent's force must go to zero within its watchdog timeout (and not before it) and its
telemetry must show failsafe ticks; when the stream resumes it runs again. This is what the
firmware's unit tests cannot see: how the process stamps the state it feeds the firmware (a
process that stamped each tick's state with its own clock would never let the watchdog fire).
Every wait is on a message, bounded; the process is ended on every path.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest

from bus.keys import RunKeys
from bus.messages import AgentForce, AgentTelemetry, PlantEvent, PlantState
from bus.session import Bus, BusConfig, free_loopback_port, loopback_endpoint
from tests.integration.conftest import pid_alive, unique_run

pytestmark = pytest.mark.timeout(120)

WATCHDOG = 0.25  # [s] the agent's --watchdog
STATE_PERIOD = 0.02  # [s] between two states of the test's plant
SLACK = 2.0  # [s] on top of the watchdog for a loaded machine (the bound on "within")
WAIT = 30.0  # [s] bound on a wait for the agent to join or to run
E = (0.3, -0.2, 0.1)  # a non-zero error: a running agent pushes


@dataclass(frozen=True)
class Heard:
    at: float  # monotonic time the test received it
    msg: AgentForce | AgentTelemetry


class FakePlant:
    """Publishes PlantState (and the agent's `join` event) every STATE_PERIOD while
    ``streaming`` is set; hears the agent."""

    def __init__(self, bus: Bus, keys: RunKeys, agent_id: str) -> None:
        self.bus, self.keys = bus, keys
        self.heard: queue.SimpleQueue[Heard] = queue.SimpleQueue()
        self.streaming = threading.Event()
        self.closed = threading.Event()
        self.last_put = 0.0  # monotonic time of the newest state put
        self.seq = 0
        self._lock = threading.Lock()  # held while a state is put
        self._pub = bus.publisher(keys.state)
        self._events = bus.publisher(keys.events)
        self.agent_id = agent_id
        bus.subscribe(keys.force(agent_id), AgentForce, self._on_message)
        bus.subscribe(keys.telemetry(agent_id), AgentTelemetry, self._on_message)
        self._thread = threading.Thread(target=self._stream, daemon=True)
        self._thread.start()

    def _on_message(self, _key: str, msg: AgentForce | AgentTelemetry) -> None:
        self.heard.put(Heard(time.monotonic(), msg))

    def _stream(self) -> None:
        while not self.closed.is_set():
            if not self.streaming.wait(0.1):
                continue
            with self._lock:
                if self.streaming.is_set():
                    self.seq += 1
                    z = (0.0, 0.0, 0.0)
                    self._pub.put(PlantState(self.seq, self.seq * STATE_PERIOD, E, z, z, z))
                    # counted in, as the plant says it (repeats are ignored): telemetry follows
                    self._events.put(PlantEvent("join", self.seq * STATE_PERIOD, self.agent_id))
                    self.last_put = time.monotonic()
            self.closed.wait(STATE_PERIOD)  # the plant's own clock, not a synchronisation

    def stop_stream(self) -> float:
        """Stop publishing (no state goes out after this); the time of the last state put."""
        with self._lock:
            self.streaming.clear()
            return self.last_put

    def wait_for(self, what: Callable[[Heard], bool], timeout: float, why: str) -> Heard:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                heard = self.heard.get(timeout=left)
            except queue.Empty:
                break
            if what(heard):
                return heard
        raise AssertionError(f"within {timeout:.1f} s: no {why}")

    def drain(self) -> None:
        while True:
            try:
                self.heard.get_nowait()
            except queue.Empty:
                return

    def close(self) -> None:
        self.closed.set()
        self._thread.join(5.0)


def is_force(heard: Heard) -> bool:
    return isinstance(heard.msg, AgentForce)


def pushing(heard: Heard) -> bool:
    return is_force(heard) and heard.msg.f != (0.0, 0.0)


@pytest.fixture
def agent_and_plant() -> Iterator[tuple[subprocess.Popen[bytes], FakePlant]]:
    run, agent_id = unique_run("wd"), "w0"
    endpoint = loopback_endpoint(free_loopback_port())
    keys = RunKeys(run)
    with Bus(BusConfig(mode="router", listen=(endpoint,))) as bus:
        joined = threading.Event()
        bus.watch_liveliness(
            keys.alive(agent_id), lambda _key, alive: joined.set() if alive else None
        )
        plant = FakePlant(bus, keys, agent_id)
        agent = subprocess.Popen(
            [sys.executable, "-m", "agent_fw", "--run", run, "--id", agent_id, "--r=0.2,0.0",
             "--connect", endpoint, "--rate", "100", "--watchdog", str(WATCHDOG)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            assert joined.wait(WAIT), "the agent never declared its token"
            yield agent, plant
        finally:
            if agent.poll() is None:
                agent.terminate()
                try:
                    agent.wait(15)
                except subprocess.TimeoutExpired:
                    agent.kill()
                    agent.wait(5)
            plant.close()
    assert not pid_alive(agent.pid)


def test_the_agent_process_fails_safe_when_the_state_stops_and_recovers(agent_and_plant):
    agent, plant = agent_and_plant
    plant.streaming.set()
    plant.wait_for(pushing, WAIT, "non-zero force while the state streams")
    plant.wait_for(lambda h: isinstance(h.msg, AgentTelemetry) and h.msg.phase == "running",
                   WAIT, "telemetry in phase running")  # fmt: skip
    # Stop right after a fresh push: the agent is running on the newest state.
    plant.drain()
    plant.wait_for(lambda h: pushing(h) and h.msg.seq >= plant.seq - 1, WAIT, "fresh push")
    last_put = plant.stop_stream()

    zero = plant.wait_for(lambda h: is_force(h) and h.msg.f == (0.0, 0.0), WATCHDOG + SLACK,
                          "zero force after the state stopped")  # fmt: skip
    # Not before the watchdog: the last state arrived at the agent after it was put.
    assert zero.at - last_put >= WATCHDOG, (zero.at - last_put, zero.msg)
    failsafe = plant.wait_for(
        lambda h: isinstance(h.msg, AgentTelemetry) and h.msg.phase == "failsafe", WAIT,
        "telemetry in phase failsafe",
    )  # fmt: skip
    assert failsafe.msg.failsafe_ticks > 0, failsafe.msg

    # Resume: the agent runs again on the new states.
    resumed_from = plant.seq
    plant.streaming.set()
    plant.wait_for(lambda h: pushing(h) and h.msg.seq > resumed_from, WAIT, "push after resume")
    plant.wait_for(lambda h: isinstance(h.msg, AgentTelemetry) and h.msg.phase == "running",
                   WAIT, "telemetry in phase running after resume")  # fmt: skip

    agent.terminate()
    out, _ = agent.communicate(timeout=15)
    assert agent.returncode == 0, out
    (status,) = [json.loads(line) for line in out.decode().splitlines() if line.startswith("{")]
    assert status["failsafe_entries"] >= 1 and status["failsafe_ticks"] > 0, status
    assert status["stop_reason"] == "SIGTERM" and status["session_closed"], status
