"""Fault campaigns (`eciton faults`): many runs of fault scenarios, each checked against a model.

Pure logic, no processes: deploy/faults_cmd.py runs the plan this module makes and hands each
finished run back here to be checked; deploy/campaign_report.py aggregates and writes.

A campaign is a list of scenarios (deploy/scenario_file.py documents) times a list of seeds.
Each (scenario, seed) is one run, plus its baseline: the same RunSpec with no faults and no
joins. Baselines that come out identical (two scenarios on the same formation and seed) are run
once and shared. A seed is put into the scenario document before it is read, so a ``random``
formation and a fault's ``fraction`` are drawn again for every seed.

A campaign file expands into scenario documents itself::

    [campaign]
    description = "..."
    agents = [4, 8, 16]              # one scenario per N ...
    formation = "random"             # ... at random angles (drawn by the seed), or "even"
    kinds = ["kill", "freeze", "motor_stuck"]
    fractions = [0, 0.25, 0.5]       # share of the agents failing; 0: no fault at all
    t = 1.0                          # when they fail [s sim]
    seeds = 3
    [campaign.params.freeze]         # parameters a kind needs (agent_fw/faults.py)
    duration = 10.0
    [base]                           # scenario keys every expanded scenario shares
    clock = "lockstep"

Every run is checked on its summary and record (``check_run``), Jepsen-style: what the run did
against what a model says it should have done. The lockstep reference simulator
(plant/reference.py) for the kinds it models, else the analytic stability verdict the plant
took (plant/verdict.py, ``summary["verdicts"]``). A run that contradicts its prediction, or
leaves a process behind, or has no summary in its record, is flagged and kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent_fw.faults import FaultSpecError
from deploy import scenario_file
from deploy.run_spec import RunSpec, RunSpecError, rim_agents
from deploy.scenario_args import FIG3_ANGLES

RECOVERY_BAND = 0.01  # [m] ||e|| a run must come back within after its fault (1 cm)
REFERENCE_TOL = 1e-6  # [m, rad] largest pose difference to the lockstep reference
STALE_TIMEOUT_TICKS = 5.0  # the plant's default staleness timeout, in ticks (plant/process.py)
GONE_KINDS = ("kill", "leave")  # an agent hit by one must not push after the staleness timeout
LOST_KINDS = (
    "kill", "leave", "freeze", "motor_dead", "motor_stuck", "motor_weak", "motor_inverted",
)  # fmt: skip  # kinds that take an agent out of the carrying: its share is "lost"
CAMPAIGN_KEYS = ("description", "agents", "formation", "kinds", "fractions", "t", "seeds",
                 "params")  # fmt: skip
_NAME_BAD = re.compile(r"[^A-Za-z0-9_-]+")


class CampaignError(ValueError):
    """A campaign file that cannot be expanded; the message names the file and the key."""


@dataclass(frozen=True)
class Scenario:
    """One scenario of a campaign: a name, its document, and where it came from."""

    name: str
    doc: dict[str, Any]
    origin: str
    seeds: int | None = None  # how many seeds its campaign file asks for (None: not said)

    def seed_list(self, count: int | None) -> list[int]:
        """``count`` seeds (else its campaign's, else one) from the document's own seed on."""
        first = self.doc.get("seed", 0)
        return [first + k for k in range(count or self.seeds or 1)]


@dataclass(frozen=True)
class PlannedRun:
    """One run to make: its RunSpec, or why it cannot be made (``error``)."""

    run: str
    scenario: str
    seed: int
    baseline: bool
    spec: RunSpec | None
    baseline_run: str | None = None  # a faulted run's baseline (itself if it has no faults)
    error: str | None = None

    @property
    def n_agents(self) -> int:
        return 0 if self.spec is None else len(self.spec.agents)


@dataclass(frozen=True)
class Source:
    """What one command-line argument gave: scenarios, the seed count a campaign file asks
    for, or why it cannot be read."""

    origin: str
    scenarios: tuple[Scenario, ...] = ()
    error: str | None = None


def run_name(text: str) -> str:
    """``text`` as a run name (a Zenoh key chunk: letters, digits, ``_`` and ``-``)."""
    return _NAME_BAD.sub("-", text).strip("-") or "scenario"


# --- reading and expanding -----------------------------------------------------------------


def load_source(path: str | Path) -> Source:
    """The scenarios of a scenario file (one) or a campaign file (its expansion); a Source
    with ``error`` naming the file and what is wrong if it cannot be read."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except OSError as exc:
        return Source(str(path), error=f"{path}: cannot read the scenario: {exc.strerror}")
    except tomllib.TOMLDecodeError as exc:
        return Source(str(path), error=f"{path}: not valid TOML: {exc}")
    try:
        if "campaign" in doc:
            return Source(str(path), tuple(expand_campaign(doc, path.stem)))
        scenario_file.fields_from_doc(doc)  # refuse a bad file before any run starts
    except (CampaignError, RunSpecError, FaultSpecError) as exc:
        return Source(str(path), error=f"{path}: {exc}")
    return Source(str(path), (Scenario(run_name(path.stem), doc, str(path)),))


def expand_campaign(doc: Mapping[str, Any], stem: str) -> list[Scenario]:
    """A campaign document's scenarios: N x kind x fraction (fraction 0: one no-fault scenario
    per N), each with the campaign's seed count."""
    unknown = sorted(set(doc) - {"campaign", "base"})
    if unknown:
        raise CampaignError(f"{unknown[0]}: not a campaign file key; valid keys: campaign, base")
    c, base = doc["campaign"], dict(doc.get("base", {}))
    if not isinstance(c, dict) or not isinstance(base, dict):
        raise CampaignError("[campaign] and [base] must be tables")
    bad = sorted(set(c) - set(CAMPAIGN_KEYS))
    if bad:
        valid = ", ".join(CAMPAIGN_KEYS)
        raise CampaignError(f"campaign.{bad[0]}: not a campaign key; valid: {valid}")
    clash = sorted(set(base) & {*scenario_file.FORMATION_KEYS, "faults", "seed"})
    if clash:
        raise CampaignError(f"base.{clash[0]}: the campaign sets the formation, faults and seed")
    counts = _list(c, "agents", int, lambda n: n >= 1, "numbers of agents >= 1")
    kinds = _list(c, "kinds", str, lambda k: True, "fault kinds")
    fractions = _list(c, "fractions", float, lambda x: 0 <= x <= 1, "shares in [0, 1]")
    formation = c.get("formation", "random")
    if formation not in ("random", "even"):
        raise CampaignError(f"campaign.formation: expected random or even, got {formation!r}")
    t = c.get("t", 1.0)
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
        raise CampaignError(f"campaign.t: expected a time >= 0 [s], got {t!r}")
    seeds = c.get("seeds")
    if seeds is not None and (isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1):
        raise CampaignError(f"campaign.seeds: expected a number of seeds >= 1, got {seeds!r}")
    params = c.get("params", {})
    if not isinstance(params, dict) or not all(isinstance(v, dict) for v in params.values()):
        raise CampaignError("campaign.params: expected [campaign.params.KIND] tables")
    key = "random" if formation == "random" else "agents"
    out: list[Scenario] = []
    for n in counts:
        for x in fractions:
            if x == 0:
                where = f"{stem}: N = {n}, no fault"
                out.append(Scenario(f"none-N{n}", base | {key: n}, where, seeds))
                continue
            for kind in kinds:
                fault = {"kind": kind, "t": float(t), "fraction": x, **params.get(kind, {})}
                name = f"{kind}-N{n}-{round(100 * x)}pct"
                where = f"{stem}: N = {n}, {kind} on {100 * x:g}% at {t:g} s"
                out.append(Scenario(name, base | {key: n, "faults": [fault]}, where, seeds))
    for s in out:  # a kind or parameter that cannot run is refused before any run starts
        try:
            scenario_file.fields_from_doc(s.doc)
        except (RunSpecError, FaultSpecError) as exc:
            raise CampaignError(f"{s.name}: {exc}") from None
    return out


def _list(c: Mapping[str, Any], key: str, kind: type, ok: Callable[[Any], bool], what: str):
    value = c.get(key)
    if not isinstance(value, list) or not value:
        raise CampaignError(f"campaign.{key}: expected a non-empty list of {what}, got {value!r}")
    out = []
    for v in value:
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if isinstance(v, bool) or not isinstance(v, kind) or not ok(v):
            raise CampaignError(f"campaign.{key}: expected {what}, got {v!r}")
        out.append(v)
    return out


def spec_for(
    scenario: Scenario, seed: int, run: str, out_dir: Path, clock: str | None = None
) -> RunSpec:
    """The RunSpec of ``scenario`` under ``seed`` (formation and fractions drawn by it), with
    the clock overridden if given; ValueError naming the scenario and the field."""
    doc = dict(scenario.doc) | {"seed": seed}
    if clock is not None:
        doc["clock"] = clock
    try:
        fields = scenario_file.fields_from_doc(doc)
        if "agents" not in fields:  # as `eciton run`: Fig. 3's formation
            radius = fields.get("radius", RunSpec.__dataclass_fields__["radius"].default)
            fields["agents"] = rim_agents(list(FIG3_ANGLES), radius)
        return RunSpec(run=run, out_dir=out_dir, **fields)
    except (RunSpecError, FaultSpecError, ValueError) as exc:
        raise ValueError(f"{scenario.origin}: {exc}") from None


def _baseline_key(spec: RunSpec) -> str:
    d = spec.to_dict()
    for name in ("run", "out_dir"):
        d.pop(name)
    return json.dumps(d, sort_keys=True)


def plan(
    scenarios: Iterable[Scenario],
    seeds: int | None,
    out_dir: Path,
    clock: str | None = None,
) -> list[PlannedRun]:
    """Every run of scenarios x seeds (``Scenario.seed_list``), each faulted run after its
    baseline (identical baselines once: a later one is a PlannedRun with no spec naming it in
    ``baseline_run``); a scenario that cannot be built for a seed is a PlannedRun with its
    error."""
    out: list[PlannedRun] = []
    baselines: dict[str, str] = {}  # baseline key -> its run name
    for sc in scenarios:
        for seed in sc.seed_list(seeds):
            name = f"{sc.name}-s{seed}"
            try:
                spec = spec_for(sc, seed, name, out_dir, clock)
            except ValueError as exc:
                out.append(PlannedRun(name, sc.name, seed, False, None, error=str(exc)))
                continue
            if not spec.faults and not spec.joins:  # its own baseline
                key = _baseline_key(spec)
                if key in baselines:
                    out.append(PlannedRun(name, sc.name, seed, False, None, baselines[key]))
                    continue
                baselines[key] = name
                out.append(PlannedRun(name, sc.name, seed, False, spec, name))
                continue
            base = dataclasses.replace(spec, faults=(), joins=(), run=f"{name}-base")
            key = _baseline_key(base)
            if key not in baselines:
                baselines[key] = base.run
                out.append(PlannedRun(base.run, sc.name, seed, True, base, base.run))
            out.append(PlannedRun(name, sc.name, seed, False, spec, baselines[key]))
    return out


# --- checks on one finished run --------------------------------------------------------------


def first_fault_time(faults: list[dict[str, Any]]) -> float | None:
    """Sim time of the run's first fault (applied, else asked; None: no fault)."""
    times = [f["applied_t"] if f.get("applied_t") is not None else f["asked_t"] for f in faults]
    return min(times) if times else None


def max_error_after(states: list[dict[str, Any]], t0: float | None) -> float | None:
    """Largest ||e|| from sim time t0 on (None: no fault or no state after it)."""
    if t0 is None:
        return None
    after = [float(s["error_norm"]) for s in states if s["t"] >= t0 - 1e-12]
    return max(after) if after else None


def recovery_time(
    states: list[dict[str, Any]], t0: float | None, band: float = RECOVERY_BAND
) -> float | None:
    """Seconds from t0 until ||e|| is within ``band`` and stays there to the end of the
    record (0: it never left the band; None: no fault, or it never came back)."""
    if t0 is None:
        return None
    after = [s for s in states if s["t"] >= t0 - 1e-12]
    if not after or after[-1]["error_norm"] > band:
        return None
    outside = [i for i, s in enumerate(after) if s["error_norm"] > band]
    if not outside:
        return 0.0
    return max(0.0, float(after[outside[-1] + 1]["t"]) - t0)


def detection_latencies(faults: list[dict[str, Any]]) -> list[float]:
    """noticed_t - applied_t of every fault the plant noticed [s sim]."""
    return [
        f["noticed_t"] - f["applied_t"]
        for f in faults
        if f.get("noticed_t") is not None and f.get("applied_t") is not None
    ]


def stale_timeout(scenario: Mapping[str, Any]) -> float:
    """The staleness timeout the plant ran with [s] (the recorded one, else its default)."""
    t = scenario.get("stale_timeout")
    return float(t) if t is not None else STALE_TIMEOUT_TICKS / float(scenario.get("rate", 100.0))


def forces_after_death(
    forces: list[dict[str, Any]], faults: list[dict[str, Any]], timeout: float
) -> dict[str, int]:
    """Per killed or left agent, how many of its forces acted later than ``timeout`` after its
    fault was applied (there should be none)."""
    gone: dict[str, float] = {}
    for f in faults:
        if f["kind"] in GONE_KINDS and f.get("applied_t") is not None:
            for a in f["agents"]:
                gone[a] = min(gone.get(a, math.inf), f["applied_t"])
    out: dict[str, int] = {}
    for entry in forces:
        t_off = gone.get(entry["agent_id"])
        if t_off is not None and entry["t"] > t_off + timeout + 1e-9:
            out[entry["agent_id"]] = out.get(entry["agent_id"], 0) + 1
    return out


STALE_SLACK_TICKS = 2  # an answer may take up to two ticks from its state to the plant


def stale_answers_applied(
    forces: list[dict[str, Any]], timeout: float, rate: float
) -> dict[str, int]:
    """Per agent, how many of its forces acted although computed from a state older than the
    staleness timeout when they arrived (``age - held``: the state's age when the force came
    in; a frozen agent's answer from before its freeze, say). There should be none."""
    bound = timeout + STALE_SLACK_TICKS / rate + 1e-9
    out: dict[str, int] = {}
    for entry in forces:
        age, held = entry.get("age"), entry.get("held")
        if age is not None and held is not None and age - held > bound:
            out[entry["agent_id"]] = out.get(entry["agent_id"], 0) + 1
    return out


def reference_applies(scenario: Mapping[str, Any]) -> bool:
    """Whether the lockstep reference simulator models this run: lockstep, and every fault
    kind one it models (joins it models too)."""
    from plant.reference import REFERENCE_FAULTS

    kinds = {f["kind"] for f in scenario.get("faults", ())}
    return scenario.get("clock") == "lockstep" and kinds <= set(REFERENCE_FAULTS)


def reference_deviation(scenario: Mapping[str, Any], states: list[dict[str, Any]]) -> float:
    """Largest |pose - reference pose| over the record's ticks (the reference of the recorded
    scenario, plant/reference.py simulate_record, sampled at the ticks)."""
    from plant.reference import simulate_record

    if not states:
        raise ValueError("the record has no state")
    rate, dt = float(scenario["rate"]), float(scenario["physics_dt"])
    steps = round(1.0 / (rate * dt))
    ref = simulate_record(scenario, t_end=float(states[-1]["t"]) + 1.0 / rate)
    rows = np.arange(len(states)) * steps
    rows = rows[rows < ref.y.shape[0]]
    pose = np.array([s["pose"] for s in states[: rows.size]], dtype=float)
    return float(np.abs(pose - ref.y[rows, :3]).max())


def final_verdict(summary: Mapping[str, Any]) -> dict[str, Any] | None:
    """The plant's last stability verdict (of the agents acting at the end), if any."""
    verdicts = summary.get("verdicts") or []
    return verdicts[-1] if verdicts else None


def verdict_stable(v: Mapping[str, Any] | None) -> bool | None:
    """The verdict's answer: the sampled one (at the firmware rate), else the continuous one;
    None: no verdict, or none could be taken (a law undefined for the set)."""
    if v is None:
        return None
    s = v.get("sampled_stable")
    return v.get("stable") if s is None else bool(s)


def verdict_flag(stable: bool | None, converged: bool) -> str | None:
    """The contradiction between verdict and outcome, in words (None: they agree or no
    verdict)."""
    if stable is None:
        return None
    if converged and not stable:
        return "converged where the verdict said unstable"
    if not converged and stable:
        return "did not converge where the verdict said stable"
    return None


def leftover_pids(pids: Mapping[str, Any] | None, alive: Callable[[int], bool]) -> list[int]:
    """Every pid of OUT/RUN/pids.json that ``alive`` says is still running."""
    if not pids:
        return []
    found: list[int] = []
    for value in pids.values():
        if isinstance(value, dict):
            found += [v for v in value.values() if isinstance(v, int)]
        elif isinstance(value, int):
            found.append(value)
    return sorted(p for p in set(found) if alive(p))


def share_lost(faults: list[dict[str, Any]], n_agents: int) -> float:
    """The share of the starting agents a fault takes out of the carrying (LOST_KINDS)."""
    hit = {a for f in faults if f["kind"] in LOST_KINDS for a in f["agents"]}
    return len(hit) / n_agents if n_agents else 0.0


def check_run(
    summary: Mapping[str, Any],
    record: Any,
    pids: Mapping[str, Any] | None,
    alive: Callable[[int], bool],
) -> dict[str, Any]:
    """Every check of one finished run, from its summary, its record (a plant.record.RunRecord,
    None if it could not be read) and its pids.json; ``flags`` lists what is wrong."""
    faults = list(summary.get("faults") or [])
    states = [] if record is None else record.states
    scenario = {} if record is None else record.scenario
    converged = bool(summary.get("converged"))
    t0 = first_fault_time(faults)
    latencies = detection_latencies(faults)
    flags: list[str] = []
    dead: dict[str, int] = {}
    stale: dict[str, int] = {}
    if record is not None:
        timeout = stale_timeout(scenario)
        dead = forces_after_death(record.forces, faults, timeout)
        stale = stale_answers_applied(record.forces, timeout, float(scenario.get("rate", 100.0)))
    if dead:
        flags.append(
            "forces after death: " + ", ".join(f"{a} x{n}" for a, n in sorted(dead.items()))
        )
    if stale:
        flags.append(
            "stale answers applied: " + ", ".join(f"{a} x{n}" for a, n in sorted(stale.items()))
        )
    prediction, detail, agrees = "none", None, None
    if record is not None and scenario and reference_applies(scenario):
        try:
            detail = reference_deviation(scenario, states)
            prediction, agrees = "reference", detail <= REFERENCE_TOL
            if not agrees:
                flags.append(f"differs from the reference by {detail:.3g} (> {REFERENCE_TOL:g})")
        except (ValueError, RuntimeError, KeyError) as exc:
            prediction, detail = "reference failed", str(exc)
    if prediction in ("none", "reference failed"):
        stable = verdict_stable(final_verdict(summary))
        if stable is not None:
            word = verdict_flag(stable, converged)
            prediction, detail, agrees = "verdict", "stable" if stable else "unstable", word is None
            if word:
                flags.append(word)
    left = leftover_pids(pids, alive)
    if left:
        flags.append(f"processes left behind: {left}")
    complete = record is not None and record.summary is not None
    if not complete:
        flags.append("record incomplete: no summary in it")
    starting = [a for a in summary.get("formation") or [] if a.get("joins_at") is None]
    n = len(starting) or len(scenario.get("agents") or [])
    return {
        "converged": converged,
        "settling_time": summary.get("settling_time"),
        "final_error": summary.get("final_error"),
        "sim_time": summary.get("sim_time"),
        "fault_t": t0,
        "kinds": "+".join(sorted({f["kind"] for f in faults})) or "none",
        "share_lost": share_lost(faults, n),
        "fault_windows": [
            [start, None if f.get("duration") is None else start + f["duration"]]
            for f in faults
            for start in [f["applied_t"] if f.get("applied_t") is not None else f["asked_t"]]
        ],
        "max_error_after_fault": max_error_after(states, t0),
        "recovery_time": recovery_time(states, t0),
        "detection_latency": max(latencies) if latencies else None,
        "forces_after_death": sum(dead.values()),
        "stale_answers_applied": sum(stale.values()),
        "rejections": dict(summary.get("rejections") or {}),
        "prediction": prediction,
        "prediction_detail": detail,
        "prediction_agrees": agrees,
        "leftovers": left,
        "record_complete": complete,
        "flags": flags,
    }
