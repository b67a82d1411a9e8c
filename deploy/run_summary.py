"""What `eciton run` tells a person around a run: the summary it prints after the run, and the
notes it prints before and after one (crowded CPUs, a formation that cannot settle, a loop that
the sampling or the control delay destabilises, a plant behind real time, the VM's steal)."""

from __future__ import annotations

import json

import numpy as np

from agent_fw.control_law import (
    DegenerateFormationError,
    Gains,
    centralized_pinv,
    resultant_map,
)
from agent_fw.executor import TELEMETRY_PERIOD
from deploy.host_cpu import STEAL_NOTE_PCT
from deploy.layout import auto_agents_per_process, process_budget
from deploy.run_spec import RunSpec
from plant.actuators import fault_event_agents
from plant.stability import delay_margin, sampled_stability, stability


def _fmt(v: object, unit: str = "", spec: str = ".3f") -> str:
    return "n/a" if v is None else f"{v:{spec}}{unit}"


def print_summary(s: dict) -> None:
    for line in summary_lines(s):
        print(line)


def summary_lines(s: dict) -> list[str]:
    """The summary `eciton run` prints, line by line, from the run's summary dict alone.

    Reads the plant's figures (``run``, ``clock``, ``end_reason``, ``sim_time``, ...), and where
    present ``formation``, ``faults``, ``membership`` (or the plant's ``membership_events``),
    ``verdicts``, ``agents_failed``, ``rejections``, ``record`` and ``plot``.
    """
    lines = [
        f"run {s['run']} ({s['clock']}): ended by {s['end_reason']} at "
        f"t = {s['sim_time']:.2f} s after {s['wall_time']:.2f} s of wall time "
        f"(x{_fmt(s.get('real_time_factor'), '', '.2f')} real time)",
        f"  settling time   : {_fmt(s['settling_time'], ' s')}   converged: {s['converged']}"
        f"   final ||e|| = {s['final_error']:.3g}",
    ]
    formation = formation_text(s.get("formation") or [])
    if formation:
        lines.append(f"  formation       : {formation}")
    lines.append(
        f"  agents          : {len(s['agents_seen'])} seen, dropped: {dropped_text(dropped(s))}"
    )
    lines += [
        f"  latency p50/p99 : {_fmt(s['latency_p50_ms'], ' ms', '.2f')} / "
        f"{_fmt(s['latency_p99_ms'], ' ms', '.2f')} (plant -> agent -> plant, less"
        " the agent's hold from arrival to answer)",
        f"  control delay   : {_fmt(s['control_delay_p50_ms'], ' ms', '.2f')} / "
        f"{_fmt(s['control_delay_p99_ms'], ' ms', '.2f')} (state published -> its force acts)",
    ]
    share = s.get("fresh_tick_share")
    lines.append(
        f"  fresh ticks     : {_fmt(None if share is None else 100 * share, ' %', '.1f')} "
        f"(every live agent's force from state <= 2 ticks old)"
    )
    barrier = ""
    if s["clock"] == "lockstep":
        barrier = (
            f"; barrier timeouts: {s['barrier_timeouts']}, late answers: "
            f"{s.get('late_answers', 0)}, duplicate answers: {s.get('duplicate_answers', 0)}"
        )
        if s.get("answers_after_leave"):
            barrier += f", answers after their agent left: {s['answers_after_leave']}"
    overruns = (
        f"{s['agent_overruns']} of {s['agent_ticks']} agent ticks"
        if s["agent_ticks"]
        else f"none known (agents report every {TELEMETRY_PERIOD:g} s of wall time; none did)"
    )
    lines.append(f"  overruns        : {overruns}; plant stalls: {s['plant_stalls']}{barrier}")
    lines.append(f"  cold start      : {_fmt(s.get('cold_start_s'), ' s', '.2f')}")
    lines += [f"  fault           : {fault_text(f)}" for f in faults(s)]
    changes = change_lines(s)
    if changes:
        lines.append("  changes of the acting agents, each with its verdict:")
        lines += [f"    {line}" for line in changes]
    rej = s.get("rejections") or {}
    lines.append(f"  rejected msgs   : {sum(rej.values())} {rej if rej else ''}")
    lines.append(f"  record          : {s['record']}{record_size_text(s)}")
    if s.get("plot"):
        lines.append(f"  plot            : {s['plot']}")
    return lines


def _megabytes(n: float) -> str:
    return f"{n / 1e6:.2f} MB" if n < 1e9 else f"{n / 1e9:.2f} GB"


def record_size_text(s: dict) -> str:
    """ " (7.31 MB: 1.46 MB per sim s, 0.18 MB per wall s)" from ``record_bytes`` and the
    run's sim and wall time ("" without ``record_bytes``): what an hour of this swarm takes."""
    size = s.get("record_bytes")
    if size is None:
        return ""
    rates = [
        f"{_megabytes(size / float(s[key]))} per {word} s"
        for key, word in (("sim_time", "sim"), ("wall_time", "wall"))
        if isinstance(s.get(key), int | float) and s[key] > 0
    ]
    return f" ({_megabytes(size)}" + (f": {', '.join(rates)}" if rates else "") + ")"


# --- the formation, the faults and the membership, in words ---------------------------------

FORMATION_SHOWN = 12  # agents listed one by one; a larger formation is shortened


def formation_text(formation: list[dict]) -> str:
    """[{agent_id, angle_deg, r, joins_at}] -> "4 agents: a0 0°, a1 90°, ...; j0 45° joins at
    t = 1.00 s" ("" for none). A mounting point off the object's rim shows its radius."""
    if not formation:
        return ""
    radii = [float(np.hypot(*a["r"])) for a in formation if a.get("r") is not None]
    common = radii and max(radii) - min(radii) < 1e-9

    def one(a: dict) -> str:
        text = f"{a['agent_id']} {float(a['angle_deg']):.4g}°"
        if not common and a.get("r") is not None:
            text += f" (|r| = {float(np.hypot(*a['r'])):.3g} m)"
        if a.get("joins_at") is not None:
            text += f" joins at t = {float(a['joins_at']):.2f} s"
        return text

    start = [a for a in formation if a.get("joins_at") is None]
    later = [a for a in formation if a.get("joins_at") is not None]
    parts = [one(a) for a in start]
    if len(parts) > FORMATION_SHOWN:
        parts = [*parts[:4], "...", *parts[-2:]]
    text = f"{len(start)} agent{'' if len(start) == 1 else 's'}: {', '.join(parts)}"
    if common:
        text += f" at |r| = {radii[0]:.3g} m"
    if later:
        text += "; " + ", ".join(one(a) for a in later)
    return text


SIGNAL_KINDS = {"SIGKILL": "kill", "SIGTERM": "leave", "SIGSTOP": "freeze"}


def faults(s: dict) -> list[dict]:
    """The run's faults as {kind, agents, asked_t, applied_t, noticed_t, duration, params}.

    From ``faults``; an entry of one signal to one agent ({agent_id, signal, ...}) is read as
    its kind. Without ``faults``, the plant's `fault` events in ``membership_events`` (when
    they were applied; what noticed them is not known there)."""
    if "faults" in s:
        out = []
        for f in s["faults"] or []:
            if "kind" not in f:  # one signal to one agent
                signal = str(f.get("signal", ""))
                f = {
                    **f,
                    "kind": SIGNAL_KINDS.get(signal, signal.lower() or "fault"),
                    "agents": [f["agent_id"]] if f.get("agent_id") else [],
                }
            out.append(f)
        return out
    return [
        {
            "kind": (e.get("data") or {}).get("fault_kind", ""),
            "agents": fault_event_agents(e.get("data") or {}, str(e.get("agent_id") or "")),
            "asked_t": (e.get("data") or {}).get("asked_t"),
            "applied_t": e.get("t"),
            "noticed_t": None,
            "duration": (e.get("data") or {}).get("duration"),
            "params": _params((e.get("data") or {}).get("params")),
            "live": bool((e.get("data") or {}).get("live")),
        }
        for e in s.get("membership_events") or []
        if e.get("kind") == "fault"
    ]


def _params(v: object) -> dict:
    """A fault event's params: the JSON text the plant sends, or a map already."""
    if isinstance(v, str):
        try:
            v = json.loads(v)
        except ValueError:
            return {}
    return v if isinstance(v, dict) else {}


def _t(v: object) -> str:
    return f"{float(v):.3f} s"  # type: ignore[arg-type]


def fault_text(f: dict) -> str:
    """ "kill a2, a4 asked at t = 1.000 s, applied at 1.000 s, noticed at 1.020 s"."""
    from plant.verdict import ids_text

    agents = ids_text([str(a) for a in f.get("agents") or []]) or "the run"
    what = f"{f.get('kind', 'fault')} {agents}"
    if f.get("duration") is not None:
        what += f" for {float(f['duration']):g} s"
    params = f.get("params") or {}
    if params:
        what += " (" + ", ".join(f"{k} {v}" for k, v in params.items()) + ")"
    asked = f.get("asked_t")
    if f.get("live"):  # `eciton fault`: no time was asked, it acted when the plant took it
        text = what + " injected live"
    else:
        text = what + ("" if asked is None else f" asked at t = {_t(asked)}")
    if f.get("applied_t") is None:
        return text + ", never applied"
    text += f", applied at {_t(f['applied_t'])}"
    if f.get("noticed_t") is None:
        return text + ", the plant noticed nothing"
    late = float(f["noticed_t"]) - float(f["applied_t"])
    return text + f", noticed at {_t(f['noticed_t'])} ({1e3 * late:.0f} ms after)"


# The plant's own names for the same changes, as the launcher's ``membership`` names them.
MEMBERSHIP_ALIASES = {
    "join": "join",
    "leave": "leave",
    "stale": "stale",
    "barrier_timeout": "stale",
    "fresh": "fresh",
    "recovered": "fresh",
    "barrier_rejoin": "fresh",
}


def membership(s: dict) -> list[dict]:
    """Every membership change {kind: join|leave|stale|fresh, t, agent_id, detail}, in order:
    ``membership`` if present, else the plant's ``membership_events``."""
    source = s.get("membership")
    if source is None:
        source = s.get("membership_events") or []
    out = []
    for e in source:
        kind = MEMBERSHIP_ALIASES.get(str(e.get("kind")))
        if kind is not None:
            out.append(
                {
                    "kind": kind,
                    "t": float(e["t"]),
                    "agent_id": str(e.get("agent_id") or ""),
                    "detail": str(e.get("detail") or ""),
                }
            )
    return out


def _fault_before(fs: list[dict], agent: str, t: float, kinds: tuple[str, ...]) -> dict | None:
    """The last fault of one of ``kinds`` on ``agent`` applied (or asked) at or before t."""
    best = None
    for f in fs:
        at = f.get("applied_t", f.get("asked_t"))
        if f.get("kind") not in kinds or agent not in (f.get("agents") or []) or at is None:
            continue
        if float(at) <= t + 1e-9 and (best is None or float(at) >= float(best["_at"])):
            best = {**f, "_at": at}
    return best


def dropped(s: dict) -> list[dict]:
    """Each time an agent stopped acting, and how: {agent_id, how, t, stale_t, back_t, why}.

    ``how`` is ``crashed`` (its token went after a kill, or its process exited with an error,
    or its link's lease expired), ``left`` (its token went after a clean leave, or with no
    fault asked: the token alone cannot tell a clean exit from a crash), ``stale_back`` (its
    forces went stale at ``t`` and came back at ``back_t``) or ``stale`` (stale to the end).
    A stale that ends in a leave is that leave, from ``stale_t``.
    """
    fs = faults(s)
    failed = s.get("agents_failed") or {}
    out: list[dict] = []
    stale_since: dict[str, float] = {}
    for e in membership(s):
        agent, t = e["agent_id"], e["t"]
        if e["kind"] == "stale":
            stale_since.setdefault(agent, t)
        elif e["kind"] == "fresh" and agent in stale_since:
            since = stale_since.pop(agent)
            fault = _fault_before(fs, agent, since, ("freeze", "link_cut", "link_loss"))
            why = "" if fault is None else f"{fault['kind']}"
            out.append(dict(agent_id=agent, how="stale_back", t=since, back_t=t, why=why))
        elif e["kind"] == "leave":
            since = stale_since.pop(agent, None)
            kill = _fault_before(fs, agent, since if since is not None else t, ("kill",))
            clean = _fault_before(fs, agent, since if since is not None else t, ("leave",))
            detail = e["detail"].lower()
            if kill is not None and (clean is None or kill["_at"] >= clean["_at"]):
                how, why = "crashed", "killed"
            elif clean is not None:
                how, why = "left", "clean leave"
            elif agent in failed:
                how, why = "crashed", f"exited with code {failed[agent]}"
            elif "lease" in detail:
                how, why = "crashed", e["detail"]
            else:
                how, why = "left", "token withdrawn, no fault asked"
            out.append(dict(agent_id=agent, how=how, t=t, stale_t=since, why=why))
    for agent, since in stale_since.items():
        fault = _fault_before(fs, agent, since, ("freeze", "link_cut", "link_loss", "kill"))
        why = "" if fault is None else f"{fault['kind']}"
        out.append(dict(agent_id=agent, how="stale", t=since, why=why))
    return sorted(out, key=lambda d: (d["t"], d["agent_id"]))


DROPS_LISTED = 8  # drops listed one by one; beyond, those of one kind and cause are summed up
DROPS_OF_A_KIND_LISTED = 3  # ... except a kind with no more than this many drops
DROP_WORDS = {
    "crashed": "crashed",
    "left": "left",
    "stale_back": "went stale and came back",
    "stale": "went stale and never came back",
}


def dropped_text(entries: list[dict]) -> str:
    """The ``dropped`` entries in words, "none" for none. Up to DROPS_LISTED one by one; more
    (an overloaded swarm's agents going stale and back by the hundred) as one part per kind
    and cause: its agents (plant.verdict.ids_text), how often, and from when to when; a kind
    with only a few drops (a fault's) is still listed one by one."""
    if not entries:
        return "none"
    if len(entries) <= DROPS_LISTED:
        return _drops_one_by_one(entries)
    from plant.verdict import ids_text

    kinds: dict[tuple[str, str], list[dict]] = {}
    for d in entries:
        kinds.setdefault((d["how"], d.get("why") or ""), []).append(d)
    parts = []
    for (how, why), ds in kinds.items():
        if len(ds) <= DROPS_OF_A_KIND_LISTED:
            parts.append(_drops_one_by_one(ds))
            continue
        agents = ids_text([d["agent_id"] for d in ds])
        first, last = min(d["t"] for d in ds), max(d["t"] for d in ds)
        because = f" ({why})" if why else ""
        parts.append(
            f"{agents} {DROP_WORDS[how]}{because}: {len(ds)} times from t = {first:.2f} s to "
            f"{last:.2f} s"
        )
    agents = len({d["agent_id"] for d in entries})
    return f"{len(entries)} times, {agents} agents: " + "; ".join(parts)


def _drops_one_by_one(entries: list[dict]) -> str:
    parts = []
    for d in entries:
        why = f" ({d['why']})" if d.get("why") else ""
        at = f"at t = {d['t']:.2f} s"
        if d["how"] == "crashed":
            text = f"{d['agent_id']} crashed {at}{why}"
        elif d["how"] == "left":
            text = f"{d['agent_id']} left {at}{why}"
        elif d["how"] == "stale_back":
            text = f"{d['agent_id']} went stale {at}{why} and came back at {d['back_t']:.2f} s"
        else:
            text = f"{d['agent_id']} went stale {at}{why} and never came back"
        if d.get("stale_t") is not None and d["stale_t"] < d["t"] - 1e-9:
            text += f", its forces stale from {d['stale_t']:.2f} s"
        parts.append(text)
    return "; ".join(parts)


def change_lines(s: dict) -> list[str]:
    """One line per change of the acting set with its verdict (the plant's ``verdicts``:
    plant.verdict.summary_line); without verdicts, one line per membership change."""
    from plant.verdict import first_and_last, summary_line

    if s.get("verdicts"):
        return first_and_last(
            [summary_line(d) for d in s["verdicts"]],
            "every one is in the run's summary.json, verdicts",
        )
    words = {"join": "joined", "leave": "left", "stale": "went stale", "fresh": "came back"}
    return first_and_last(
        [
            f"t = {e['t']:.2f} s: {e['agent_id']} {words[e['kind']]}"
            + (f" ({e['detail']})" if e["detail"] else "")
            for e in membership(s)
        ],
        "every one is in the run's summary.json, membership",
    )


def crowding_note(spec: RunSpec, cpus: int) -> str | None:
    """A hint when a real-time run has more agent processes than the machine can wake in time
    (deploy/layout.py; `eciton run` groups such a swarm itself unless told one per process)."""
    n = len(spec.agents)
    if (
        spec.clock != "realtime"
        or spec.agents_per_process != 1
        or n <= process_budget(cpus, spec.rate)
    ):
        return None
    k = auto_agents_per_process(n, spec.rate, cpus)
    rt = (
        ""
        if spec.rt_priority
        else "; --rt-priority 10 (root or `ulimit -r 11`) runs them as real-time tasks: "
        "on time more often, but a harder collapse when the CPUs run out"
    )
    return (
        f"note: {n} agent processes on {cpus} CPUs: in real time expect late ticks (waking "
        f"each process costs CPU time at every tick); --agents-per-process {k} (what the run "
        f"chooses without the flag) runs them {k} to a process{rt}"
    )


def steal_note(summary: dict) -> str | None:
    """One line when the VM's host took more than STEAL_NOTE_PCT of its CPUs during the run
    (steal); nothing below it, where it does not change what the run's figures mean."""
    steal = summary.get("host_steal_pct")
    if steal is None or steal <= STEAL_NOTE_PCT:
        return None
    return (
        f"note: this VM's host took {steal:.0f} % of its CPU time during the run (steal in "
        f"/proc/stat): late ticks and delays above are partly the host's, not the swarm's"
    )


def formation_note(spec: RunSpec) -> str | None:
    """A warning when the starting formation can never settle under the run's controller.

    Decentralized: the closed loop linearized at the target with the true mounting points
    (``plant.stability.stability``, what `eciton sim` refuses to run open-ended); centralized: the
    full Jacobian must have rank 3 (``centralized_pinv``). The run still goes ahead: watching
    firmware fail is a use too. Agents that join later are not counted.
    """
    r = np.array([a.r_i for a in spec.agents], dtype=float)
    ids = ", ".join(a.agent_id for a in spec.agents)
    until = f"it runs until --duration ({spec.duration:g} s)"
    try:
        if spec.controller == "centralized":
            centralized_pinv(r)
            return None
        verdict = stability(resultant_map(r), Gains(spec.kp, spec.kd), spec.mass, spec.inertia)
    except DegenerateFormationError as exc:
        return f"warning: the formation ({ids}) cannot be controlled: {exc}; {until}"
    if verdict.stable:
        return sampled_note(spec, resultant_map(r))
    eig = np.array2string(np.real_if_close(verdict.T_eigenvalues, tol=1e3), precision=3)
    return (
        f"warning: the formation ({ids}) is unstable under the decentralized law (eig(T) = "
        f"{eig}; closed-loop poles not all in the left half-plane), so it will not settle; "
        f"{until}"
    )


# A real-time firmware's force acts up to two periods after the state it was computed from
# while its ticks are fresh (the fresh-tick criterion), and later on a loaded machine.
DELAY_BUDGET_PERIODS = 2.0
GAIN_SCALES = tuple(2.0**-k for k in range(1, 9))  # what sampled_note tries: 1/2 .. 1/256


def _tolerates(spec: RunSpec, T: np.ndarray, gains: Gains) -> tuple[bool, float | None]:
    """Whether the sampled loop survives this run's clock with gains; and its delay margin."""
    period = 1.0 / spec.rate
    if spec.clock == "lockstep":  # the force tagged k acts on tick k: no delay
        return sampled_stability(T, gains, spec.mass, spec.inertia, period).stable, None
    margin = delay_margin(T, gains, spec.mass, spec.inertia, period)
    return margin is not None and margin >= DELAY_BUDGET_PERIODS * period, margin


def held_gains(spec: RunSpec) -> tuple[float, float | None] | None:
    """The largest scale (1, or one of GAIN_SCALES) of the run's gains whose sampled loop this
    run's clock holds with its starting formation, and that loop's delay margin (None in
    lockstep); None where no scale helps: another controller than the decentralized one, a
    formation that cannot settle (formation_note says why), or none of the scales holds."""
    if spec.controller != "decentralized":
        return None
    r = np.array([a.r_i for a in spec.agents], dtype=float)
    try:
        T = resultant_map(r)
        if not stability(T, Gains(spec.kp, spec.kd), spec.mass, spec.inertia).stable:
            return None
    except DegenerateFormationError:
        return None
    for scale in (1.0, *GAIN_SCALES):
        ok, margin = _tolerates(spec, T, Gains(spec.kp * scale, spec.kd * scale))
        if ok:
            return scale, margin
    return None


def gains_note(spec: RunSpec, scale: float, margin: float | None) -> str:
    """The one line `eciton run` prints when it scaled the gains nobody gave (held_gains)."""
    keeps = (
        "which keep it stable"
        if margin is None
        else f"which tolerate {1e3 * margin:.1f} ms of control delay"
    )
    late = (
        "" if spec.clock == "lockstep" else f", acting up to {DELAY_BUDGET_PERIODS:g} periods late"
    )
    return (
        f"note: the paper's K_p = {spec.kp / scale:g}, K_d = {spec.kd / scale:g} are too stiff "
        f"for {len(spec.agents)} agents as the firmware samples the loop at {spec.rate:g} Hz "
        f"({spec.clock}{late}): running with --kp {spec.kp:.4g} --kd {spec.kd:.4g} (the "
        f"paper's gains times {scale:g}), {keeps}; --kp and --kd set the gains"
    )


def sampled_note(spec: RunSpec, T: np.ndarray) -> str | None:
    """A warning when the firmware's rate (and in real time its control delay) would make a
    formation that is stable in continuous time diverge, with gains that would not.

    The more agents, the larger T and the stiffer the loop the same gains make: at 100 Hz the
    paper's K_p = 10, K_d = 5 tolerate less than a tenth of the control delay with 64 agents on
    a circle that they tolerate with 8 (``plant.stability.delay_margin``).
    """
    gains = Gains(spec.kp, spec.kd)
    ok, margin = _tolerates(spec, T, gains)
    if ok:
        return None
    period = 1.0 / spec.rate
    n = len(spec.agents)
    what = f"at {spec.rate:g} Hz with K_p = {spec.kp:g}, K_d = {spec.kd:g} the loop of {n} agents"
    if spec.clock == "lockstep" or margin is None:
        rho = sampled_stability(T, gains, spec.mass, spec.inertia, period).spectral_radius
        problem = (
            f"{what} is unstable as the firmware samples it (spectral radius {rho:.3f} per "
            f"period): the object will diverge"
        )
    else:
        problem = (
            f"{what} stays stable only up to {1e3 * margin:.1f} ms of control delay "
            f"({margin / period:.2f} periods); real-time firmware acts up to "
            f"{DELAY_BUDGET_PERIODS:g} periods late, later on a loaded machine (control delay "
            f"in the summary), so the object may diverge"
        )
    for scale in GAIN_SCALES:
        scaled = Gains(spec.kp * scale, spec.kd * scale)
        ok, scaled_margin = _tolerates(spec, T, scaled)
        if ok:
            keeps = (
                "would keep it stable"
                if scaled_margin is None
                else f"would tolerate {1e3 * scaled_margin:.1f} ms"
            )
            return (
                f"warning: {problem}; --kp {scaled.K_p:.4g} --kd {scaled.K_d:.4g} (the gains "
                f"times {scale:g}) {keeps}"
            )
    return f"warning: {problem}; a higher --rate would help"


BEHIND_RATE = 0.95  # a real-time plant below this sim/wall rate fell behind real time


def behind_note(spec: RunSpec, summary: dict) -> str | None:
    """A warning when a real-time run's plant could not keep up with the wall clock."""
    rate = summary.get("real_time_factor")
    if spec.clock != "realtime" or rate is None or rate >= BEHIND_RATE:
        return None
    # A plant_freeze fault stops the plant on purpose: only the rest of the wall time counts.
    frozen = sum(f.duration or 0.0 for f in spec.faults if f.kind == "plant_freeze")
    wall = summary.get("wall_time")
    if frozen > 0 and wall:
        running = wall - frozen
        rate = rate * wall / running if running > 0 else None
        if rate is None or rate >= BEHIND_RATE:
            return None
    hint = (
        "; --agents-per-process 8 runs them 8 to a process"
        if spec.agents_per_process == 1 and len(spec.agents) > 1
        else ""
    )
    return (
        f"warning: the plant ran at {rate:.2f}x real time (stalls: "
        f"{summary.get('plant_stalls')}): the machine could not keep up with "
        f"{len(spec.agents)} agents, and the run's timing figures show the overload{hint}"
    )


def diverged_note(spec: RunSpec, summary: dict) -> str | None:
    """Why a decentralized real-time run diverged, when its control delay says why."""
    p99 = summary.get("control_delay_p99_ms")
    if summary.get("end_reason") != "diverged" or spec.clock != "realtime" or p99 is None:
        return None
    if spec.controller != "decentralized":
        return None
    try:
        T = resultant_map(np.array([a.r_i for a in spec.agents], dtype=float))
    except DegenerateFormationError:
        return None
    margin = delay_margin(T, Gains(spec.kp, spec.kd), spec.mass, spec.inertia, 1.0 / spec.rate)
    if margin is None or 1e3 * margin >= p99:
        return None
    return (
        f"note: the loop of these gains tolerates {1e3 * margin:.1f} ms of control delay and "
        f"this run's p99 was {p99:.1f} ms: lower gains or a higher rate hold it "
        f"(see the warning before the run)"
    )
