"""One agent as a node: its firmware and its ports (the latest state in; force and telemetry out).

After rclcpp's Node: a node owns what makes it an agent (its Firmware with its calibration,
watchdog and actuator, its force and telemetry publishers, its liveliness token and, in
centralized mode, its command subscription) and knows nothing of threads or of the loop that
drives it. An executor (agent_fw/executor.py) drives one node or several: the real-time
executor calls ``tick(now)`` from its fixed-rate loop after putting the newest plant state on
every node's state port (``feed_state``); the lockstep executor calls ``answer(msg)`` for every
plant tick. The plant's state and events are subscribed once per process, by the executor and
the process, never by a node.

Real time: the watchdog ages the state from its arrival (``feed_state``'s ``arrived``, the
monotonic time the sample reached this process), and the dwell the node reports with its force
runs from that arrival to the force going out, so the plant can tell transport latency from the
agent's own hold. Lockstep: the firmware's clock is the plant's sim time; the node steps when
its own period has elapsed in sim time, otherwise answers with its held output, and answers
every tick once, tagged with the tick.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections.abc import Callable

import numpy as np

from agent_fw.clock import LoopStats
from agent_fw.faults import windows_for
from agent_fw.firmware import AgentConfig, Command, Firmware, Inputs, Outputs, Phase, PlantSample
from agent_fw.live_faults import window_at
from agent_fw.node_faults import NodeFaults
from bus.keys import RunKeys
from bus.messages import (
    AgentAttachment,
    AgentForce,
    AgentHardware,
    AgentTelemetry,
    ForceCommand,
    PlantState,
    encode_force,
)
from bus.session import Bus, Latest, Publisher

logger = logging.getLogger(__name__)

CLOCKS = ("realtime", "lockstep")
ATTACHMENT_WAIT = 5.0  # [s] wall: at most this long for the coordinator to be known
HARDWARE_WAIT = 5.0  # [s] wall: at most this long for the plant's declaration subscriber


class AgentNode:
    """One agent's firmware wired to its ports; driven by an executor, never by itself.

    ``loop_stats`` are the timings this node reports: its own answers' in lockstep; in real
    time the executor's loop's, which every node of that loop shares.
    """

    def __init__(
        self,
        config: AgentConfig,
        keys: RunKeys,
        clock: str,
        alone: bool = True,
        on_leave: Callable[[str], None] | None = None,
    ) -> None:
        """``alone``: the node has its process to itself, so a kill fault kills the process
        and a freeze is a SIGSTOP from outside; else it crashes, leaves or freezes alone.
        ``on_leave``: how a leave fault stops the process of a node alone in it."""
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        self.config = config
        self.alone = alone
        self.on_leave = on_leave
        self.faults = NodeFaults(
            windows_for(config.faults, config.agent_id, "process", "sensing", "link"),
            config.seed,
            config.index,
            own_freeze=not alone,
        )
        self._bus: Bus | None = None
        self._gone = False  # crashed or left by a fault: no tick, no answer, no last force
        self._gone_reason = ""  # why, for the status line (its process runs on)
        self._frozen_until = 0.0  # monotonic time a node's own freeze ends
        self.keys = keys
        self.clock = clock
        self.firmware = Firmware(config)
        self.loop_stats = LoopStats(config.period)
        self.force_pub: Publisher | None = None
        self.telemetry_pub: Publisher | None = None
        self.hardware_pub: Publisher | None = None
        self.hardware = AgentHardware(config.agent_id, config.r_i, config.f_max)
        self.joined = False  # the plant's `join` event for this agent has come
        self.last_seq = -1  # newest plant tick answered
        self.published = 0  # forces published
        # Ports in: the newest state and its arrival time (real time), the newest command.
        self._state: PlantState | None = None
        self._state_arrived = 0.0
        self._command: ForceCommand | None = None
        self._command_received = 0.0
        self._command_in: Latest[ForceCommand] | None = None
        # Lockstep: answers run on Zenoh's threads under this lock (finish() on the main one).
        self._lock = threading.Lock()
        self._finished = False
        self._held: Outputs | None = None  # the output of the last firmware step
        self._next_step = 0.0  # sim time of the next firmware step (its own rate)
        self._tick_state: PlantState | None = None  # the pending tick's state
        self._tick_started = 0.0  # monotonic time it arrived

    # --- lifecycle ----------------------------------------------------------------------
    def boot(self) -> np.ndarray:
        """Calibrate (DegenerateFormationError if the attachment is degenerate); r_hat."""
        r_hat = self.firmware.calibrate()
        logger.info("agent %s calibrated: r_hat = %s", self.config.agent_id, r_hat.tolist())
        return r_hat

    def declare(self, bus: Bus, r_hat: np.ndarray) -> None:
        """Declare this node's ports on ``bus``: force and telemetry out, its command in.

        In centralized mode the attachment goes out before the token (``go_live``), on the
        same link: the coordinator knows r_hat by the time the plant counts this agent in.
        """
        agent_id = self.config.agent_id
        self.force_pub = bus.publisher(self.keys.force(agent_id))
        self.telemetry_pub = bus.publisher(self.keys.telemetry(agent_id))
        self.hardware_pub = bus.publisher(self.keys.hardware(agent_id))
        if self.config.controller != "centralized":
            return
        command_key = self.keys.command(agent_id)
        if self.clock == "lockstep":
            bus.subscribe(command_key, ForceCommand, self._on_command)
        else:
            self._command_in = bus.latest(command_key, ForceCommand)
        attachment = bus.publisher(self.keys.attachment(agent_id))
        attachment.wait_for_subscribers(ATTACHMENT_WAIT)
        attachment.put(AgentAttachment(agent_id, (float(r_hat[0]), float(r_hat[1]))))

    def go_live(self, bus: Bus) -> None:
        """Declare the hardware, then the liveliness token: the plant counts this agent in once
        it holds both (bus/PROTOCOL.md, "Joining"); ``declare_hardware`` repeats the
        declaration until the plant's `join` event for this agent comes."""
        assert self.hardware_pub is not None, "declare() the node's ports first"
        self.hardware_pub.wait_for_subscribers(HARDWARE_WAIT)
        self.declare_hardware()
        self._bus = bus
        bus.declare_token(self.keys.alive(self.config.agent_id))

    def declare_hardware(self) -> None:
        """Publish this agent's AgentHardware (the plant ignores identical repeats)."""
        assert self.hardware_pub is not None, "declare() the node's ports first"
        self.hardware_pub.put(self.hardware)

    def finish(self) -> None:
        """Shut the firmware down (no tick after this) and, in real time, publish a zero force.

        In lockstep a force acts only on the tick it answers, and this agent has answered its
        last one: a zero force tagged with it would be a second answer to that tick (dropped by
        the plant, or counted late). Leaving is withdrawing the token.
        """
        with self._lock:  # no lockstep answer in progress, none after this
            self._finished = True
            out = self.firmware.shutdown(time.monotonic())
        if self._gone:
            return  # a fault ended this node already
        try:
            if self.clock == "realtime":
                self._publish(out, time.monotonic())
            if self.joined:
                self.publish_telemetry()
        except Exception:  # the bus may already be gone; shutting down regardless
            logger.debug("final publish failed", exc_info=True)

    # --- real time: one tick of the executor's loop -------------------------------------
    def feed_state(self, msg: PlantState, arrived: float) -> None:
        """The newest plant state, which arrived at monotonic time ``arrived``."""
        if not self.faults.empty:
            if self._gone or arrived < self._frozen_until:
                return
            msg = self.faults.link_in(msg, arrived)
            if msg is None or self._process_fault(msg.t):
                return
            msg = self.faults.sense(msg)
        self._state, self._state_arrived = msg, arrived

    # --- faults that hit this node (agent_fw/node_faults.py) ----------------------------
    @property
    def sim_t(self) -> float:
        """Sim time of the newest plant state this node has taken (0 before any)."""
        states = [s.t for s in (self._state, self._tick_state) if s is not None]
        return max([self.faults.sim_t, *states])

    def add_live_fault(self, fault: dict) -> float:
        """Carry out live fault ``fault`` (agent_fw.live_faults) from this node's sim time on;
        returns that time."""
        with self._lock:  # lockstep: no answer is being computed meanwhile
            t = self.sim_t
            self.faults.add(window_at(fault, t))
        logger.warning("agent %s: live fault %s from t = %.4f", self.config.agent_id, fault, t)
        return t

    def _process_fault(self, t: float) -> bool:
        """Carry out a kill, leave or own freeze due at sim time t; True if one ended or
        froze the node."""
        fault = self.faults.due_process(t)
        if fault is None:
            return False
        agent_id = self.config.agent_id
        logger.warning("agent %s: fault %s at t = %.4f", agent_id, fault.kind, t)
        if fault.kind == "kill" and self.alone:
            os.kill(os.getpid(), signal.SIGKILL)  # the robot dies here, as a crash does
        if fault.kind == "leave" and self.alone and self.on_leave is not None:
            self.on_leave(f"fault: leave at t = {t:g} s")
            return True
        if fault.kind == "freeze":
            self._frozen_until = time.monotonic() + float(fault.duration or 0.0)
            self._state = None  # on waking, only a state that arrives after counts
            return True
        # A member of a group crashes (no last word) or leaves (a last zero force) alone.
        if fault.kind == "leave" and self.clock == "realtime":
            self._publish(self.firmware.shutdown(time.monotonic()), time.monotonic())
        self._gone = True
        self._gone_reason = f"fault: {fault.kind} at t = {t:g} s"
        if self._bus is not None:
            self._bus.withdraw_token(self.keys.alive(agent_id))
        return True

    def _release_held(self, now: float) -> None:
        """Messages a delaying link held that are due by monotonic time ``now``."""
        for msg in self.faults.due_in(now):
            if not self._process_fault(msg.t):
                self._state, self._state_arrived = self.faults.sense(msg), now
        assert self.force_pub is not None, "declare() the node's ports first"
        for force in self.faults.due_out(now):
            self.force_pub.put(force)

    def tick(self, now: float) -> None:
        """Step the firmware at monotonic time ``now`` on the newest inputs; publish its force."""
        if not self.faults.empty:
            if self._gone or now < self._frozen_until:
                return
            self._release_held(now)
        if self._command_in is not None:
            cmd = self._command_in.take()
            if cmd is not None:
                self._command, self._command_received = cmd, now
        state, arrived, cmd = self._state, self._state_arrived, self._command
        # The message's tuples as they are: phi() makes the arrays it needs.
        sample = None if state is None else PlantSample(state.seq, state.e, state.e_dot, arrived)
        command = None if cmd is None else Command(cmd.seq, cmd.f, self._command_received)
        out = self.firmware.step(now, Inputs(sample, command))
        if out.phase is not Phase.WAITING:
            self._publish(out, arrived)

    def _publish(self, out: Outputs, arrived: float) -> None:
        seq = out.seq if out.seq >= 0 else self.last_seq
        if seq < 0:
            return  # nothing heard from the plant yet: nothing to answer
        self.last_seq = max(self.last_seq, seq)
        now = time.monotonic()
        assert self.force_pub is not None, "declare() the node's ports first"
        dwell = max(0.0, now - arrived) if out.seq >= 0 else 0.0
        self.published += 1
        if self.faults.empty:  # the common case: encoded as it goes, no message object
            self.force_pub.put_raw(encode_force(self.config.agent_id, int(seq), out.f, now, dwell))
            return
        force = AgentForce(self.config.agent_id, int(seq), out.f, now, dwell)
        if self.faults.link_out(force, now) is None:
            return  # lost, or held by a delaying link until a later tick
        self.force_pub.put(force)

    # --- lockstep: one answer per plant tick --------------------------------------------
    def answer(self, msg: PlantState) -> None:
        """Answer plant tick ``msg.seq`` (on the state callback's thread).

        In centralized mode tick k's data includes the coordinator's command tagged k: the
        answer goes out when both are in, on whichever callback brings the second.
        """
        started = time.monotonic()
        with self._lock:
            if self._finished or msg.seq <= self.last_seq:
                return  # shut down, or a tick already answered
            if not self.faults.empty:
                if self._gone or started < self._frozen_until or self._process_fault(msg.t):
                    return  # crashed, left or frozen: this tick goes unanswered
                msg = self.faults.sense(msg)
            self._tick_state, self._tick_started = msg, started
            self._answer_pending()

    def _on_command(self, _key: str, msg: ForceCommand) -> None:
        with self._lock:
            self._command, self._command_received = msg, time.monotonic()
            if not self._finished:
                self._answer_pending()

    def _answer_pending(self) -> None:
        """Answer the pending tick if its data is complete (called with _lock held)."""
        msg = self._tick_state
        if msg is None or msg.seq <= self.last_seq:
            return
        now = msg.t
        held = self._held
        if held is None or now >= self._next_step - 1e-9:
            command = None
            if self.config.controller == "centralized":
                cmd = self._command
                if cmd is None or cmd.seq != msg.seq:
                    return  # the coordinator's command for this tick is not in yet
                command = Command(cmd.seq, cmd.f, now)
            sample = PlantSample(msg.seq, msg.e, msg.e_dot, now)
            held = self._held = self.firmware.step(now, Inputs(sample, command))
            self._next_step = now + self.config.period
        self.last_seq = msg.seq
        started, sent = self._tick_started, time.monotonic()
        assert self.force_pub is not None, "declare() the node's ports first"
        self.force_pub.put_raw(
            encode_force(self.config.agent_id, msg.seq, held.f, sent, sent - started)
        )
        self.published += 1
        self.loop_stats.record(started, started, time.monotonic())

    # --- status -------------------------------------------------------------------------
    def publish_telemetry(self) -> None:
        c, rep = self.firmware.counters, self.loop_stats.report()
        r_hat = self.firmware.r_hat if self.firmware.r_hat is not None else np.zeros(2)
        assert self.telemetry_pub is not None, "declare() the node's ports first"
        self.telemetry_pub.put(
            AgentTelemetry(
                agent_id=self.config.agent_id,
                phase=self.firmware.phase.value,
                ticks=c.ticks,
                overruns=rep.overruns,
                failsafe_ticks=c.failsafe_ticks,
                saturated_ticks=c.saturated_ticks,
                loop_time_p50_us=rep.loop_time_p50_us,
                loop_time_max_us=rep.loop_time_max_us,
                jitter_p99_us=rep.jitter_p99_us,
                r_hat=(float(r_hat[0]), float(r_hat[1])),
            )
        )

    def status(self, stop_reason: str, session_closed: bool) -> dict[str, object]:
        """The counters the process prints for this agent at exit (the stop reason its own
        when a kill or leave fault ended the node alone in a shared process)."""
        c, rep = self.firmware.counters, self.loop_stats.report()
        return {
            "agent_id": self.config.agent_id,
            "stop_reason": self._gone_reason or stop_reason,
            "ticks": c.ticks,
            "running_ticks": c.running_ticks,
            "failsafe_ticks": c.failsafe_ticks,
            "failsafe_entries": c.failsafe_entries,
            "saturated_ticks": c.saturated_ticks,
            "forces_published": self.published,
            "session_closed": session_closed,
            **rep.as_dict(),
        }
