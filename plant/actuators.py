"""The actuator model: where an agent's commanded force meets the object, and its motor faults.

Every force the plant applies goes through ``ActuatorModel.apply(agent_id, f, f_max, t)``: the
commanded force f of the agent, its declared rating f_max and the sim time t of the tick the
force acts on (lockstep: core.t of the tick being closed, k / rate; real time: the sim time of
the tick the force arrived in). With no fault on the agent it is ``clamp_to_rating`` to the bit.
The faults of kind ``where == "actuator"`` (agent_fw.faults) act while ``window.active(t)``:

- motor_dead     the motor applies (0, 0); the agent still publishes its command and stays a
                 member (nothing on the wire shows the fault);
- motor_stuck    the motor applies the force it last applied to that agent before the window's
                 first active tick, for the whole window; (0, 0) if it had applied none;
- motor_weak     the rating falls to share * f_max: the command is clamped to that. An agent
                 without a rating (f_max None) has its command scaled by share instead; the
                 reference simulator refuses motor_weak without f_max (check_ratings);
- motor_inverted the clamped force, negated.

Windows of one agent that overlap compose: a dead motor applies nothing whatever else acts; a
stuck one holds its force; otherwise weak lowers the rating and inverted flips the result.
``clamped`` says whether the rating (or the weakened rating) clipped the force.

FaultTimeline says, tick by tick, which windows of a run are due (any kind: an actuator fault
starts acting, the others are due from the plant's point of view) and which have ended, so
the plant can emit its ``fault`` and ``fault_end`` events (bus/PROTOCOL.md, PlantEvent).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence

from agent_fw.faults import PARAMS, FaultSpecError, FaultWindow
from agent_fw.live_faults import LiveFaults, window_at
from plant.core import clamp_to_rating

Vec2 = tuple[float, float]
ZERO: Vec2 = (0.0, 0.0)
ACTUATOR = "actuator"


def check_ratings(faults: Sequence[FaultWindow], f_max: float | None) -> None:
    """Refuse a motor_weak fault when the agents have no rating to weaken (FaultSpecError)."""
    if f_max is not None:
        return
    for w in faults:
        if w.kind == "motor_weak":
            raise FaultSpecError(
                f"share: a motor_weak fault (on {', '.join(w.agents)} at t = {w.t:g} s) lowers "
                "the rated force f_max, but the agents have none; give f_max"
            )


class ActuatorModel:
    """Applies each agent's commanded force through its motor, faulty or not."""

    def __init__(self, faults: Sequence[FaultWindow] = ()) -> None:
        self.windows = tuple(w for w in faults if w.where == ACTUATOR)
        self._of: dict[str, tuple[tuple[int, FaultWindow], ...]] = {}
        for i, w in enumerate(self.windows):
            for agent_id in w.agents:
                self._of[agent_id] = (*self._of.get(agent_id, ()), (i, w))
        self._last: dict[str, Vec2] = {}  # agent -> the force last applied (faulted agents)
        self._stuck: dict[tuple[int, str], Vec2] = {}  # (window index, agent) -> held force

    @property
    def faulted(self) -> Mapping[str, object]:
        """The agents with an actuator fault window, past, present or to come (live ones
        included as they are added): any other agent's motor only clips to its rating."""
        return self._of

    def add(self, w: FaultWindow) -> None:
        """A window injected while the run goes (live injection); other kinds are ignored."""
        if w.where != ACTUATOR:
            return
        i = len(self.windows)
        self.windows = (*self.windows, w)
        for agent_id in w.agents:
            self._of[agent_id] = (*self._of.get(agent_id, ()), (i, w))

    def apply(self, agent_id: str, f, f_max: float | None, t: float) -> tuple[Vec2, bool]:
        """(the force the motor applies at sim time t, whether a rating clipped it)."""
        windows = self._of.get(agent_id)
        if windows is None:
            return clamp_to_rating(f, f_max)
        out = self._faulted(agent_id, windows, f, f_max, t)
        self._last[agent_id] = out[0]
        return out

    def _faulted(
        self,
        agent_id: str,
        windows: tuple[tuple[int, FaultWindow], ...],
        f,
        f_max: float | None,
        t: float,
    ) -> tuple[Vec2, bool]:
        active = [(i, w) for i, w in windows if w.active(t)]
        kinds = {w.kind for _, w in active}
        if "motor_dead" in kinds:
            return ZERO, False
        for i, w in active:
            if w.kind == "motor_stuck":
                key = (i, agent_id)
                if key not in self._stuck:  # the window's first active tick
                    self._stuck[key] = self._last.get(agent_id, ZERO)
                return self._stuck[key], False
        shares = [w.share for _, w in active if w.kind == "motor_weak" and w.share is not None]
        if shares:
            share = min(shares)
            if f_max is None:
                applied, clamped = (share * float(f[0]), share * float(f[1])), False
            else:
                applied, clamped = clamp_to_rating(f, share * f_max)
        else:
            applied, clamped = clamp_to_rating(f, f_max)
        if "motor_inverted" in kinds:
            applied = (-applied[0], -applied[1])
        return applied, clamped


def fault_event_data(w: FaultWindow) -> dict[str, float | int | str | bool | None]:
    """The data of a window's ``fault`` and ``fault_end`` events (bus/PROTOCOL.md, PlantEvent).

    An event's data holds scalars only, so ``agents`` is the ids joined by commas ("" for a
    fault that hits no agent) and ``params`` the window's parameters other than duration as a
    JSON object (e.g. '{"share": 0.5}').
    """
    params = {p: getattr(w, p) for p in PARAMS if p != "duration" and getattr(w, p) is not None}
    if "offset" in params:
        params["offset"] = [float(v) for v in params["offset"]]
    return {
        "fault_kind": w.kind,
        "agents": ",".join(w.agents),
        "asked_t": w.t,
        "duration": w.duration,
        "params": json.dumps(params, sort_keys=True),
    }


def fault_event_agents(data: dict, agent_id: str = "") -> list[str]:
    """The agents of a ``fault`` / ``fault_end`` event from its data (``fault_event_data``'s
    comma-joined ids; a list, as a hand-written record may hold, is taken as it is), else
    the event's own ``agent_id``."""
    agents = data.get("agents")
    if isinstance(agents, str):
        return [a for a in agents.split(",") if a]
    if agents:
        return [str(a) for a in agents]
    return [agent_id] if agent_id else []


class FaultTimeline:
    """Which windows of a run begin or end at a tick: each once, in the order they were given.

    ``due(t)`` with the sim time of each tick in turn returns ("fault", window) for every window
    with ``window.t <= t`` not reported yet, then ("fault_end", window) for every window with a
    duration whose end (``window.t + duration``) is <= t: the first tick at which it acts, and
    the first tick at which it no longer does.
    """

    def __init__(self, faults: Sequence[FaultWindow] = ()) -> None:
        self.faults = tuple(faults)
        self._begun: set[int] = set()
        self._ended: set[int] = set()
        self.live: set[int] = set()  # id() of the windows injected live (``add``)

    def add(self, w: FaultWindow) -> None:
        """A window injected while the run goes: reported from the next ``due`` on."""
        self.faults = (*self.faults, w)
        self.live.add(id(w))

    def due(self, t: float) -> list[tuple[str, FaultWindow]]:
        out: list[tuple[str, FaultWindow]] = []
        if len(self._ended) == len(self.faults):
            return out
        for i, w in enumerate(self.faults):
            if i not in self._begun and w.t <= t:
                self._begun.add(i)
                out.append(("fault", w))
                if w.duration is None:
                    self._ended.add(i)
        for i, w in enumerate(self.faults):
            if i in self._begun and i not in self._ended and math.isfinite(w.end) and w.end <= t:
                self._ended.add(i)
                out.append(("fault_end", w))
        return out


def emit_due(
    events,
    timeline: FaultTimeline,
    t: float,
    live: LiveFaults | None = None,
    actuators: ActuatorModel | None = None,
) -> None:
    """Emit (on a plant.outlets.EventLog) the fault and fault_end events due at sim time t.

    With ``live`` (agent_fw.live_faults) signalled, the faults injected since start at t
    first: into the timeline and the motor model, each acknowledged once its event is out.
    """
    taken: list[int] = []
    if live is not None and live.signalled:
        for n, fault in live.take():
            try:
                w = window_at(fault, t)
            except FaultSpecError:
                continue  # the injector checked it; a file that is not a fault is nobody's
            timeline.add(w)
            if actuators is not None:
                actuators.add(w)
            taken.append(n)
    for kind, w in timeline.due(t):
        agent_id = w.agents[0] if len(w.agents) == 1 else ""
        who = ", ".join(w.agents) or "the run"
        live_one = id(w) in timeline.live
        if kind == "fault" and live_one:
            detail = f"{w.kind} on {who}, injected live at t = {w.t:g} s"
        elif kind == "fault":
            detail = f"{w.kind} on {who}, asked for t = {w.t:g} s"
        else:
            detail = f"{w.kind} on {who} over after {w.duration:g} s"
        data = fault_event_data(w) | ({"live": True} if live_one else {})
        events.emit(kind, agent_id, detail, **data)
    for n in taken:
        assert live is not None
        live.acknowledge(n, "plant", t)
