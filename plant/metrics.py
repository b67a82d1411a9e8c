"""The plant's run metrics: latency, fresh ticks, the counters, and the summary they end in.

RunMetrics observes the run and judges nothing: the drivers tell it when a state went out
(state_sent), when an answer came in (answer_received) and which ticks closed (on_tick), and
count their own events into its counters. It takes no lock: its callers hold the plant's lock
where a Zenoh callback thread and the loop share it.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from bus.messages import AgentForce, AgentTelemetry
from plant.core import PlantCore
from plant.tick_record import TickRecord

FRESH_TICKS = 2  # a force is fresh if computed from state at most this many ticks old
LATENCY_SAMPLES = 200_000  # latency / control-delay samples kept for the percentiles
SENT_KEPT = 1000  # publication times kept: an answer to an older state has no latency


def percentiles_ms(values: list[float]) -> tuple[float | None, float | None]:
    """(p50, p99) of values given in seconds, in milliseconds; (None, None) for no values."""
    if not values:
        return None, None
    a = np.asarray(values) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


class RunMetrics:
    """What the summary reports of one run besides the object's own state."""

    def __init__(self, expected_agents: int) -> None:
        self.expected_agents = expected_agents
        self.sent_at: dict[int, float] = {}  # state seq -> monotonic time it was published
        # The most recent LATENCY_SAMPLES of each (bounded: a long run must not grow memory).
        self.latency: deque[float] = deque(maxlen=LATENCY_SAMPLES)  # less the agent's dwell [s]
        self.control_delay: deque[float] = deque(maxlen=LATENCY_SAMPLES)  # publish -> acting
        self.telemetry: dict[str, AgentTelemetry] = {}  # each agent's latest
        self.fresh_ticks = 0
        self.counted_ticks = 0
        self.all_in_wall: float | None = None  # monotonic time of the first tick with all N
        # Counted by the drivers:
        self.barrier_timeouts = 0  # lockstep: agents released at a tick's deadline
        self.late_answers = 0  # lockstep: answers that came after their tick closed (dropped)
        self.answers_after_leave = 0  # lockstep: answers overtaken by their agent's leave
        self.duplicate_answers = 0  # lockstep: second answers from one agent to a tick
        self.stalls = 0  # real time: the plant fell behind wall time and re-anchored its clock
        self.forces_clamped = 0  # forces above their agent's rated force, clipped to it

    def state_sent(self, seq: int, now: float) -> None:
        self.sent_at[seq] = now
        self.sent_at.pop(seq - SENT_KEPT, None)

    def answer_received(self, msg: AgentForce, received: float) -> None:
        """Control delay and plant -> agent -> plant latency of one answer."""
        self.answer(msg.seq, msg.dwell, received)

    def answer(self, seq: int, dwell: float, received: float) -> None:
        """answer_received of an answer to state ``seq`` held ``dwell`` s by its agent."""
        sent = self.sent_at.get(seq)
        if sent is not None and dwell > 0:
            self.control_delay.append(received - sent)
            self.latency.append(max(0.0, received - sent - dwell))

    def on_telemetry(self, msg: AgentTelemetry) -> None:
        self.telemetry[msg.agent_id] = msg

    def on_tick(self, tick: TickRecord) -> None:
        """Fresh-tick share: every live agent's force from state at most FRESH_TICKS old.

        Counted from the first tick on which the expected number of forces acted.
        """
        forces, live = tick.forces, tick.live
        if self.all_in_wall is None:
            if len(forces) < max(self.expected_agents, 1):
                return
            self.all_in_wall = tick.wall
        if live:
            self.counted_ticks += 1
            seq = tick.seq
            fresh = forces.keys() >= live and all(seq - forces[a].seq <= FRESH_TICKS for a in live)
            self.fresh_ticks += int(fresh)

    def summary(
        self,
        *,
        run: str,
        clock: str,
        end_reason: str,
        core: PlantCore,
        sim_wall: float,
        wall_start: float,
        agents_seen: list[str],
        agents_dropped: list[str],
        rejections: dict[str, int],
        agents_gone: dict[str, str] | None = None,
        rejected: dict[str, int] | None = None,
        intruders: dict[str, dict[str, int]] | None = None,
        duplicate_ids: dict[str, dict[str, int]] | None = None,
        silent_tokens: list[str] | None = None,
    ) -> dict[str, Any]:
        """The run's summary, as the record and `eciton run` report it (its fields are listed
        in bus/PROTOCOL.md, "Run summary")."""
        settled = core.settle.entered_at
        lat50, lat99 = percentiles_ms(list(self.latency))
        del50, del99 = percentiles_ms(list(self.control_delay))
        telemetry = list(self.telemetry.values())
        return {
            "run": run,
            "clock": clock,
            "end_reason": end_reason,
            "settling_time": settled,
            # settled: ended by settling, or ran its full duration and ended inside the band
            "converged": end_reason == "settled"
            or (end_reason == "duration" and settled is not None),
            "final_error": core.error_norm(),
            "final_pose": core.y[:3].tolist(),
            "sim_time": core.t,
            "wall_time": sim_wall,
            "real_time_factor": core.t / sim_wall if sim_wall > 0 else None,
            "ticks": core.seq,
            "agents_seen": agents_seen,
            "agents_dropped": agents_dropped,
            "fresh_tick_share": self.fresh_ticks / self.counted_ticks
            if self.counted_ticks
            else None,
            "latency_p50_ms": lat50,
            "latency_p99_ms": lat99,
            "control_delay_p50_ms": del50,
            "control_delay_p99_ms": del99,
            "cold_start_plant_s": None
            if self.all_in_wall is None
            else self.all_in_wall - wall_start,
            "all_forces_monotonic": self.all_in_wall,
            "barrier_timeouts": self.barrier_timeouts,
            "late_answers": self.late_answers,
            "answers_after_leave": self.answers_after_leave,
            "duplicate_answers": self.duplicate_answers,
            "physics_dt": core.config.physics_dt,
            "plant_stalls": self.stalls,
            "agent_overruns": int(sum(t.overruns for t in telemetry)),
            "agent_ticks": int(sum(t.ticks for t in telemetry)),
            "rejections": rejections,
            "agents_gone": dict(agents_gone or {}),
            "rejected": dict(rejected or {}),
            "intruders": {a: dict(n) for a, n in (intruders or {}).items()},
            "duplicate_ids": {a: dict(n) for a, n in (duplicate_ids or {}).items()},
            "silent_tokens": list(silent_tokens or []),
            "forces_clamped": self.forces_clamped,
        }
