"""What `eciton run` tells a person around a run: the summary it prints after the run, and the
notes it prints before and after one (crowded CPUs, a formation that cannot settle, a loop that
the sampling or the control delay destabilises, a plant behind real time, the VM's steal)."""

from __future__ import annotations

import numpy as np

from agent_fw.control_law import (
    DegenerateFormationError,
    Gains,
    centralized_pinv,
    resultant_map,
)
from deploy.host_cpu import STEAL_NOTE_PCT
from deploy.run_spec import RunSpec
from plant.stability import delay_margin, sampled_stability, stability

# Real time, one process per agent: beyond this many per CPU the machine is mostly waking
# processes (see `eciton bench runtime`), so `eciton run` suggests --agents-per-process.
PROCESSES_PER_CPU = 16


def _fmt(v: object, unit: str = "", spec: str = ".3f") -> str:
    return "n/a" if v is None else f"{v:{spec}}{unit}"


def print_summary(s: dict) -> None:
    print(
        f"run {s['run']} ({s['clock']}): ended by {s['end_reason']} at "
        f"t = {s['sim_time']:.2f} s after {s['wall_time']:.2f} s of wall time "
        f"(x{_fmt(s.get('real_time_factor'), '', '.2f')} real time)"
    )
    print(
        f"  settling time   : {_fmt(s['settling_time'], ' s')}   converged: {s['converged']}"
        f"   final ||e|| = {s['final_error']:.3g}"
    )
    print(
        f"  agents          : {len(s['agents_seen'])} seen, dropped: "
        f"{', '.join(s['agents_dropped']) or 'none'}"
    )
    print(
        f"  latency p50/p99 : {_fmt(s['latency_p50_ms'], ' ms', '.2f')} / "
        f"{_fmt(s['latency_p99_ms'], ' ms', '.2f')} (plant -> agent -> plant, less"
        " the agent's hold from arrival to answer)"
    )
    print(
        f"  control delay   : {_fmt(s['control_delay_p50_ms'], ' ms', '.2f')} / "
        f"{_fmt(s['control_delay_p99_ms'], ' ms', '.2f')} (state published -> its force acts)"
    )
    share = s.get("fresh_tick_share")
    print(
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
    print(
        f"  overruns        : {s['agent_overruns']} of {s['agent_ticks']} agent ticks; "
        f"plant stalls: {s['plant_stalls']}{barrier}"
    )
    print(f"  cold start      : {_fmt(s.get('cold_start_s'), ' s', '.2f')}")
    for f in s.get("faults") or []:
        print(
            f"  fault           : {f['kind']} on {', '.join(f['agents']) or 'the run'} asked "
            f"at t = {f['asked_t']:.3f} s, injected at {_fmt(f['applied_t'], ' s')}, noticed "
            f"at {_fmt(f['noticed_t'], ' s')}"
        )
    rej = s.get("rejections") or {}
    print(f"  rejected msgs   : {sum(rej.values())} {rej if rej else ''}")
    print(
        f"  record          : {s['record']}"
        + (f"\n  plot            : {s['plot']}" if s.get("plot") else "")
    )


def crowding_note(spec: RunSpec, cpus: int) -> str | None:
    """A hint when a real-time run has more agent processes than the machine can wake in time."""
    n = len(spec.agents)
    if spec.clock != "realtime" or spec.agents_per_process != 1 or n <= PROCESSES_PER_CPU * cpus:
        return None
    rt = (
        ""
        if spec.rt_priority
        else "; --rt-priority 10 (root or `ulimit -r 11`) runs them as real-time tasks: "
        "on time more often, but a harder collapse when the CPUs run out"
    )
    return (
        f"note: {n} agent processes on {cpus} CPUs: in real time expect late ticks (waking "
        f"each process costs CPU time at every tick); --agents-per-process 8 runs them 8 "
        f"to a process{rt}"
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
