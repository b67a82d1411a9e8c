"""The stability verdict as agents come and go: an observer of the plant's membership events.

``VerdictObserver`` is shown every event the plant emits (plant.outlets.EventLog's listeners)
and keeps the set of ACTING agents: joined, not left, not stale (real time) or released by the
barrier (lockstep), not under a motor_dead fault. Whenever that set changes after the run's
`start`, it emits a `verdict` event at once with the agents now acting, the cause (which agents,
what happened), eig(T) of that set (T = sum_i J_i K_i, eq. 15, from the declared mounting
points), the continuous verdict (plant.stability.stability) and the sampled-and-delayed verdict
at the firmware rate (plant.stability.sampled_stability), and says a degenerate formation in
words (no agent, one agent, all agents on one side of the centre, an agent on the centre of
mass). All of that is a few 3 x 3 and small eigenvalue problems, well under a millisecond.

What costs more is deferred to the end of the run (``finish``, after the driver stops, never on
a tick): the delay margin (plant.stability.delay_margin, tens to hundreds of ms) and the
settling time the reference simulator (plant.reference.simulate) predicts from the state of the
object when the set changed. Changes at the same sim time (two agents killed on one tick) are
merged there into one verdict. The plant puts the list in its summary (``verdicts``).

The cause of a leave or a stale is the fault that was due for the agent before it (the plant's
`fault` event): a leave after a kill is "killed", a stale after a freeze "frozen".
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from re import fullmatch
from typing import Any

import numpy as np

from agent_fw.control_law import (
    MIN_LEVER_ARM,
    DegenerateFormationError,
    Gains,
    centralized_pinv,
    full_jacobian,
    resultant_map,
)
from plant.actuators import fault_event_agents
from plant.model import ObjectParams
from plant.stability import delay_margin, sampled_stability, stability

logger = logging.getLogger(__name__)

# The events that can change who acts; everything else is ignored at the first line.
MEMBERSHIP_KINDS = frozenset(
    {"start", "end", "join", "leave", "stale", "recovered", "barrier_timeout",
     "barrier_rejoin", "fault", "fault_end"}
)  # fmt: skip
# A real-time firmware's force acts up to about two periods after the state it was computed
# from while its ticks are fresh: the delay the sampled verdict assumes in real time.
REALTIME_DELAY_PERIODS = 2.0
MARGIN_MAX_PERIODS = 10.0  # delay_margin's scan bound (a margin there is "at least")
PREDICTION_HORIZON = 120.0  # [s sim] the reference simulator's longest prediction
ONE_SIDE_TOL = 1e-9  # [rad] a gap this close to half a turn is half a turn (mirrored agents)
FINISH_BUDGET = 3.0  # [s wall] at the end of the run, for the deferred margins and predictions
# What a fault that was due does to the next leave or stale of its agent.
LEAVE_CAUSE = {"kill": "killed", "leave": "left"}
# A killed agent's forces may stop before its token goes (the stale comes first): still killed.
STALE_CAUSE = {
    "freeze": "frozen",
    "link_cut": "cut off",
    "link_loss": "lost its link",
    "plant_freeze": "stale after the plant froze",
    **LEAVE_CAUSE,
}


@dataclass(frozen=True)
class VerdictSettings:
    """What the verdict needs of the run: the agents' gains and rate, the object, the clock."""

    gains: Gains
    params: ObjectParams
    rate: float  # [Hz] the firmware's control rate (the plant's tick rate)
    delay: float = 0.0  # [s] control delay the sampled verdict assumes (lockstep: 0)
    controller: str = "decentralized"

    @property
    def period(self) -> float:
        return 1.0 / self.rate

    @classmethod
    def for_run(
        cls, gains: Gains, params: ObjectParams, rate: float, lockstep: bool, controller: str
    ) -> VerdictSettings:
        """Lockstep's force tagged k acts on tick k (no delay); real time's some periods late."""
        delay = 0.0 if lockstep else REALTIME_DELAY_PERIODS / rate
        return cls(gains, params, rate, delay, controller)


def degenerate_words(r: dict[str, tuple[float, float]]) -> str:
    """A degenerate formation said in words ("" when it is not one)."""
    if not r:
        return "no agent left: nothing holds the object"
    centred = [a for a, p in sorted(r.items()) if math.hypot(*p) < MIN_LEVER_ARM]
    if centred:
        return (
            f"{', '.join(centred)} on the centre of mass: an agent there produces no moment "
            "and its K_i is undefined"
        )
    if len(r) == 1:
        return "one agent: it cannot hold the object's position and heading at once"
    if one_side(list(r.values())):
        return (
            "all agents on one side of the centre: eig(T) comes close to 0, so the object "
            "settles slowly or not at all"
        )
    return ""


def one_side(points: list[tuple[float, float]]) -> bool:
    """Whether every point lies strictly on one side of some line through the centre (all r_i
    in one open half-plane).

    So it is when, going round the centre, some angular gap between neighbouring points is
    wider than half a turn: the line through the centre inside that gap has them all on one
    side. Two mirrored points (a gap of exactly half a turn) are not on one side.
    """
    if not points:
        return False
    angles = np.sort(np.arctan2([p[1] for p in points], [p[0] for p in points]))
    gaps = np.diff(np.concatenate([angles, [angles[0] + 2 * np.pi]]))
    return bool(gaps.max() > np.pi + ONE_SIDE_TOL)


def resultant_T(r: np.ndarray, controller: str) -> np.ndarray:
    """T of the acting set: J K (eq. 15) for the decentralized law, J J+ for the centralized.

    Raises DegenerateFormationError where the law is undefined."""
    if controller == "centralized":
        return full_jacobian(r) @ centralized_pinv(r)
    return resultant_map(r)


def assess(r: dict[str, tuple[float, float]], settings: VerdictSettings) -> dict[str, Any]:
    """The immediate verdict of an acting set (cheap): eig(T), continuous and sampled verdicts.

    ``eigenvalues`` are [re, im] pairs; ``stable`` is None when there is no T to judge (no
    agent, or a law undefined for the set); ``degenerate`` says why in words.
    """
    words = degenerate_words(r)
    out: dict[str, Any] = {
        "eigenvalues": [],
        "stable": None,
        "paper_condition": None,
        "sampled_stable": None,
        "spectral_radius": None,
        "degenerate": words,
        "adaptive": settings.controller == "adaptive",
    }
    ok = {a: p for a, p in r.items() if math.hypot(*p) >= MIN_LEVER_ARM}
    if not ok:
        out["stable"] = False if not r else None
        return out
    pts = np.array([ok[a] for a in sorted(ok)], dtype=float)
    try:
        T = resultant_T(pts, settings.controller)
    except DegenerateFormationError as exc:
        out["degenerate"] = words or str(exc)
        out["stable"] = False
        return out
    p = settings.params
    v = stability(T, settings.gains, p.m, p.I)
    s = sampled_stability(T, settings.gains, p.m, p.I, settings.period, settings.delay)
    out.update(
        eigenvalues=[[float(x.real), float(x.imag)] for x in v.T_eigenvalues],
        stable=bool(v.stable),
        paper_condition=bool(v.paper_condition),
        sampled_stable=bool(s.stable),
        spectral_radius=float(s.spectral_radius),
    )
    return out


def predict(
    r: dict[str, tuple[float, float]],
    settings: VerdictSettings,
    y0: np.ndarray,
    horizon: float = PREDICTION_HORIZON,
) -> float | None:
    """The settling time [s from now] the reference simulator predicts for the acting set from
    state ``y0`` (continuous control, no saturation); None if it does not settle."""
    from plant.reference import Scenario, simulate  # scipy: only at the end of a run

    ok = {a: p for a, p in r.items() if math.hypot(*p) >= MIN_LEVER_ARM}
    if not ok or settings.controller == "adaptive":
        return None
    pts = np.array([ok[a] for a in sorted(ok)], dtype=float)
    scenario = Scenario(
        r=pts, controller=settings.controller, params=settings.params, gains=settings.gains
    )
    try:
        result = simulate(scenario, y0=y0, max_horizon=horizon)
    except (DegenerateFormationError, RuntimeError, ValueError):
        return None
    return result.settling_time if result.converged else None


@dataclass
class Verdict:
    """One change of the acting set and what it leaves."""

    t: float
    acting: dict[str, tuple[float, float]]  # id -> declared mounting point r_i
    causes: list[tuple[str, str]]  # (agent_id, what happened), in order
    y: np.ndarray  # the object's state when it changed
    assessed: dict[str, Any]
    margin: float | None = None  # [s] delay margin (deferred)
    margin_capped: bool = False  # the margin is the scan's bound: at least that
    settling: float | None = None  # [s from t] predicted (deferred)
    deferred: str = "pending"  # pending, done, or why not

    def cause_text(self) -> str:
        return cause_text(self.causes)

    def as_dict(self) -> dict[str, Any]:
        return {
            "t": self.t,
            "acting": sorted(self.acting),
            "cause": self.cause_text(),
            "causes": [list(c) for c in self.causes],
            "n": len(self.acting),
            **self.assessed,
            "delay_s": None,
            "margin_s": self.margin,
            "margin_capped": self.margin_capped,
            "settling_s": self.settling,
            "deferred": self.deferred,
        }


IDS_SHOWN = 8  # a longer list of agents is shortened to its first and last few
RUNS_SHOWN = 4  # a longer list written as up to this many ranges (a0..a31, a64..a95)


def _id_key(agent_id: str) -> tuple[str, int]:
    """ "a12" -> ("a", 12): ids in their numbers' order (a2 before a10); (id, -1) without."""
    m = fullmatch(r"(.*?)(\d+)", agent_id)
    return (agent_id, -1) if m is None else (m.group(1), int(m.group(2)))


def _ranges(ids: list[str]) -> list[str]:
    """Sorted ids -> consecutive numbers with the same prefix as "a0..a31", others alone."""
    out: list[list[str]] = []
    for agent_id in ids:
        prefix, number = _id_key(agent_id)
        if out and number >= 0:
            last_prefix, last_number = _id_key(out[-1][-1])
            if last_prefix == prefix and last_number == number - 1:
                out[-1].append(agent_id)
                continue
        out.append([agent_id])
    return [run[0] if len(run) == 1 else f"{run[0]}..{run[-1]}" for run in out]


def ids_text(ids: list[str], shown: int = IDS_SHOWN) -> str:
    """The ids as given up to ``shown`` of them; beyond, in their numbers' order, as ranges
    ("a0..a31, a64..a95 (64 agents)") when a few ranges say it, else shortened to the first
    and last few ("a0, a1, a2, a3, ..., a254, a255 (128 agents)")."""
    if len(ids) <= shown:
        return ", ".join(ids)
    ordered = sorted(dict.fromkeys(ids), key=_id_key)
    ranges = _ranges(ordered)
    if len(ranges) <= RUNS_SHOWN:
        return f"{', '.join(ranges)} ({len(ordered)} agents)"
    return f"{', '.join(ordered[:4])}, ..., {', '.join(ordered[-2:])} ({len(ordered)} agents)"


CHANGES_SHOWN = (8, 3)  # beyond their sum, the first and the last changes of the acting set


def first_and_last(lines: list[str], where: str) -> list[str]:
    """``lines`` whole, or the first and last few (CHANGES_SHOWN) around one line that says
    how many are left out and ``where`` every one of them is."""
    head, tail = CHANGES_SHOWN
    if len(lines) <= head + tail + 1:
        return lines
    left_out = len(lines) - head - tail
    return [*lines[:head], f"... {left_out} more changes ({where})", *lines[-tail:]]


def cause_text(causes: Iterable[tuple[str, str]]) -> str:
    """(a2, killed), (a4, killed), (j0, joined) -> "a2, a4 killed; j0 joined"."""
    grouped: dict[str, list[str]] = {}
    for agent, what in causes:
        ids = grouped.setdefault(what, [])
        if agent not in ids:
            ids.append(agent)
    return "; ".join(f"{ids_text(ids)} {what}" for what, ids in grouped.items())


@dataclass
class VerdictObserver:
    """Keeps the acting set from the plant's events; emits a `verdict` when it changes.

    ``emit`` is the plant's EventLog.emit; ``state`` returns the object's state now (a copy).
    Called on whichever thread emitted the event, with whatever lock it holds: it only updates
    its own sets and emits on the same thread, never waits.
    """

    settings: VerdictSettings
    emit: Callable[..., None]
    state: Callable[[], np.ndarray]
    mounting: dict[str, tuple[float, float]] = field(default_factory=dict)
    joined: set[str] = field(default_factory=set)
    out: set[str] = field(default_factory=set)  # stale or released: not acting for now
    dead: set[str] = field(default_factory=set)  # under a motor_dead fault
    due: dict[str, str] = field(default_factory=dict)  # agent -> fault kind due, not seen yet
    started: bool = False
    ended: bool = False
    verdicts: list[Verdict] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)  # the membership events seen
    # Between hold() and release(): the changes wait, merged into one verdict at the release.
    held: int = 0
    held_before: dict[str, tuple[float, float]] | None = None  # the acting set at the hold
    held_causes: list[tuple[str, str]] = field(default_factory=list)
    held_t: float | None = None  # sim time of the last change held
    held_start: bool = False  # the start came while held

    def acting(self) -> dict[str, tuple[float, float]]:
        ids = self.joined - self.out - self.dead
        return {a: self.mounting[a] for a in sorted(ids)}

    def on_event(self, ev: dict[str, Any]) -> None:
        kind = ev.get("kind")
        if kind not in MEMBERSHIP_KINDS or self.ended:
            return
        self.history.append({k: ev.get(k) for k in ("t", "kind", "agent_id", "detail", "data")})
        agent, data = str(ev.get("agent_id") or ""), ev.get("data") or {}
        if self.held:
            if self.held_before is None:
                self.held_before = self.acting()
            self.held_causes += self._apply(kind, agent, data)
            self.held_t = ev["t"]
            self.held_start = self.held_start or kind == "start"
            return
        before = self.acting()
        causes = self._apply(kind, agent, data)
        if kind == "start":
            self.started = True
            self._verdict(ev["t"], [(a, "present at the start") for a in self.acting()])
        elif self.started and self.acting() != before:
            self._verdict(ev["t"], causes)

    def hold(self) -> None:
        """Hold the verdicts until release(): the changes of one tick (a stall's hundreds of
        stale agents and their recoveries) are one verdict, not one eigenvalue problem of the
        whole swarm per agent. Nested holds are released by the outermost."""
        self.held += 1

    def release(self) -> None:
        """End a hold: one verdict for what changed during it, at the last change's time."""
        self.held -= 1
        if self.held or self.held_before is None:
            return
        before, causes, t = self.held_before, self.held_causes, self.held_t
        start, self.held_start = self.held_start, False
        self.held_before, self.held_causes, self.held_t = None, [], None
        if start:
            self.started = True
            self._verdict(t, [(a, "present at the start") for a in self.acting()])
        elif self.started and self.acting() != before:
            self._verdict(t, causes)

    def _apply(self, kind: str, agent: str, data: dict[str, Any]) -> list[tuple[str, str]]:
        """Update the sets; returns the causes, (agent, what happened)."""
        if kind == "end":
            self.ended = True
        elif kind == "join":
            self.mounting[agent] = (float(data.get("r_x", 0.0)), float(data.get("r_y", 0.0)))
            self.joined.add(agent)
            self.out.discard(agent)
            return [(agent, "joined")]
        elif kind == "leave":
            self.joined.discard(agent)
            self.out.discard(agent)
            return [(agent, LEAVE_CAUSE.get(self.due.pop(agent, ""), "left"))]
        elif kind in ("stale", "barrier_timeout"):
            self.out.add(agent)
            return [(agent, STALE_CAUSE.get(self.due.get(agent, ""), "stale"))]
        elif kind in ("recovered", "barrier_rejoin"):
            self.out.discard(agent)
            self.due.pop(agent, None)
            return [(agent, "recovered")]
        elif kind in ("fault", "fault_end"):
            fault_kind = str(data.get("fault_kind", ""))
            agents = fault_event_agents(data, agent)
            if fault_kind == "motor_dead":
                (self.dead.update if kind == "fault" else self.dead.difference_update)(agents)
                return [(a, "motor dead" if kind == "fault" else "motor back") for a in agents]
            if kind == "fault":
                for a in agents:
                    self.due[a] = fault_kind
        return []

    def _verdict(self, t: float, causes: list[tuple[str, str]]) -> None:
        acting = self.acting()
        v = Verdict(float(t), acting, causes, np.array(self.state(), dtype=float), {})
        v.assessed = assess(acting, self.settings)
        self.verdicts.append(v)
        d = v.as_dict()
        d["delay_s"] = self.settings.delay
        self.emit(
            "verdict",
            "",
            immediate_line(d, self.settings),
            **{k: d[k] for k in ("acting", "cause", "eigenvalues", "stable", "paper_condition",
                                 "sampled_stable", "spectral_radius", "degenerate", "delay_s")},
        )  # fmt: skip

    def finish(self, budget: float = FINISH_BUDGET) -> list[dict[str, Any]]:
        """The verdicts, same-time changes merged, with their delay margins and predicted
        settling times, computed now (after the run) within ``budget`` s of wall time."""
        merged: list[Verdict] = []
        for v in self.verdicts:
            if merged and abs(merged[-1].t - v.t) < 1e-9:
                last = merged[-1]
                merged[-1] = Verdict(last.t, v.acting, last.causes + v.causes, last.y, v.assessed)
            else:
                merged.append(Verdict(v.t, v.acting, list(v.causes), v.y, v.assessed))
        deadline = time.monotonic() + budget
        margins: dict[frozenset[str], tuple[float | None, bool]] = {}
        s = self.settings
        for v in merged:
            if time.monotonic() > deadline:
                v.deferred = f"not computed: past the {budget:g} s budget at the end of the run"
                continue
            if not v.assessed.get("stable") or v.assessed.get("adaptive"):
                v.deferred = "done"  # no margin (unstable in continuous time), no settling
                continue
            key = frozenset(v.acting)
            if key not in margins:
                pts = np.array([v.acting[a] for a in sorted(v.acting)], dtype=float)
                T = resultant_T(pts, s.controller)
                m = delay_margin(T, s.gains, s.params.m, s.params.I, s.period, MARGIN_MAX_PERIODS)
                margins[key] = (m, m is not None and m >= MARGIN_MAX_PERIODS * s.period - 1e-12)
            # The margin also where the assumed delay is past it: by how much it is short.
            v.margin, v.margin_capped = margins[key]
            if v.assessed.get("sampled_stable"):  # a prediction only for a loop that holds
                v.settling = predict(v.acting, s, v.y)
            v.deferred = "done"
        out = []
        for v in merged:
            d = v.as_dict()
            d["delay_s"] = s.delay
            d["rate_hz"] = s.rate
            out.append(d)
        return out


# -- words ------------------------------------------------------------------------------------


def eig_text(eigenvalues: list[list[float]]) -> str:
    """[[re, im], ...] as "[1, 2, 3]" (or "1.5+0.3j" where complex)."""
    parts = []
    for re, im in eigenvalues:
        if abs(im) < 1e-9 * max(1.0, abs(re)):
            parts.append(f"{re:.3g}")
        else:
            parts.append(f"{re:.3g}{im:+.3g}j")
    return "[" + ", ".join(parts) + "]"


def verdict_words(d: dict[str, Any], rate: float | None = None) -> str:
    """The verdict of one change in words: stable, unstable, or why it cannot be judged."""
    if d.get("adaptive"):
        head = "adaptive law: not analysed"
    elif d.get("stable") is None:
        head = "no verdict"
    elif not d["stable"]:
        head = "UNSTABLE (closed-loop poles not all in the left half-plane)"
    elif not d.get("sampled_stable"):
        at = "" if rate is None else f" at {rate:g} Hz"
        delay = d.get("delay_s") or 0.0
        head = (
            f"stable in continuous time but UNSTABLE as the firmware samples it{at}"
            + (f" with {1e3 * delay:.0f} ms delay" if delay else "")
            + f" (spectral radius {d.get('spectral_radius', float('nan')):.3f})"
        )
    else:
        head = "stable"
    return head + (f"; {d['degenerate']}" if d.get("degenerate") else "")


def _agents(n: int) -> str:
    return f"{n} agent" + ("" if n == 1 else "s")


def immediate_line(d: dict[str, Any], settings: VerdictSettings) -> str:
    """The `verdict` event's detail: "a2, a4 killed -> 4 agents, eig(T) = [...], stable"."""
    eig = f", eig(T) = {eig_text(d['eigenvalues'])}" if d.get("eigenvalues") else ""
    return (
        f"{d['cause'] or 'change'} -> {_agents(len(d['acting']))}{eig}, "
        f"{verdict_words(d, settings.rate)}"
    )


def summary_line(d: dict[str, Any]) -> str:
    """One verdict of the summary: "t = 1.00 s: a2, a4 killed -> 4 agents, eig(T) = [...],
    stable, margin 38 ms, settles in 2.31 s"."""
    eig = f", eig(T) = {eig_text(d['eigenvalues'])}" if d.get("eigenvalues") else ""
    text = (
        f"t = {d['t']:.2f} s: {d.get('cause') or 'change'} -> {_agents(len(d['acting']))}{eig}, "
        f"{verdict_words(d, d.get('rate_hz'))}"
    )
    if d.get("margin_s") is not None:
        text += f", margin {'>= ' if d.get('margin_capped') else ''}{1e3 * d['margin_s']:.0f} ms"
    if d.get("settling_s") is not None:
        text += f", settles in {d['settling_s']:.2f} s"
    elif d.get("deferred") == "done" and d.get("stable") and d.get("sampled_stable"):
        text += f", does not settle within {PREDICTION_HORIZON:g} s"
    elif d.get("deferred", "done") not in ("done", "pending"):
        text += f" ({d['deferred']})"
    return text
