"""Mutation testing: plant small bugs one at a time and check that the tests covering each fail.

Not part of the test run (pytest collects test_*.py only). Usage, from the repository root:

    .venv/bin/python tests/mutants.py [--list] [--timeout S] [NAME ...]

Each mutant is (name, file, the exact original snippet, its replacement, the pytest arguments
that cover it). For each one the repository is copied to a temporary directory (without .venv,
.git and caches), the snippet is replaced there (it must occur exactly once), and the covering
tests run with this venv's python (`python -m pytest -x -q`, bounded by --timeout). The table
says `caught` when they failed, `survived` when they passed, `stale` when the snippet was not
found (the code moved: update the mutant), `timeout` when they did not finish. The exit code is
0 only if every mutant run was caught.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SKIP = shutil.ignore_patterns(
    ".venv",
    ".git",
    "__pycache__",
    ".pytest_cache",
    ".ruff_cache",
    ".hypothesis",
    "runs",
    "*.egg-info",
)


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str
    original: str
    replacement: str
    tests: tuple[str, ...]


MUTANTS: tuple[Mutant, ...] = (
    Mutant(
        "plant-applies-forces-above-the-rating",
        "plant/core.py",
        "    if norm <= f_max * (1.0 + RATING_TOLERANCE):",
        "    if True:",
        ("tests/test_plant_admission.py",),
    ),
    Mutant(
        "acl-lets-an-agent-publish-on-every-agents-keys",
        "bus/security.py",
        '[f"{keys.root}/agent/{a}/**" for a in ids],',
        '[f"{keys.root}/agent/**" for a in ids],',
        ("tests/integration/test_bus_security.py",),
    ),
    Mutant(
        "agent-stamps-state-with-its-own-clock",
        "agent_fw/node.py",
        "PlantSample(state.seq, state.e, state.e_dot, arrived)",
        "PlantSample(state.seq, state.e, state.e_dot, now)",
        ("tests/integration/test_agent_watchdog.py",),
    ),
    Mutant(
        "firmware-watchdog-15pct-slow",
        "agent_fw/firmware.py",
        "if state is None or now - state.received_at > timeout:",
        "if state is None or now - state.received_at > 1.15 * timeout:",
        ("tests/test_firmware.py",),
    ),
    Mutant(
        "settle-tracker-never-resets",
        "plant/core.py",
        "        elif not inside:\n            self.entered_at = None",
        "        elif not inside:\n            pass",
        ("tests/test_plant_core.py",),
    ),
    Mutant(
        "lockstep-barrier-accepts-an-old-tick",
        "plant/lockstep.py",
        "if seq == self.open_tick:",
        "if seq <= self.open_tick:",
        ("tests/test_plant_barrier.py", "tests/integration/test_stale_answers.py"),
    ),
    Mutant(
        "firmware-watchdog-late",
        "agent_fw/firmware.py",
        "if state is None or now - state.received_at > timeout:",
        "if state is None or now - state.received_at > 2 * timeout:",
        ("tests/test_firmware.py",),
    ),
    Mutant(
        "firmware-calibration-uses-true-r",
        "agent_fw/firmware.py",
        "self.K_i = local_gain(self.r_hat)",
        "self.K_i = local_gain(c.r_i)",
        ("tests/test_firmware.py", "tests/integration/test_lockstep.py", "-k", "reference"),
    ),
    Mutant(
        "saturate-clips-at-twice-f_max",
        "agent_fw/control_law.py",
        "scale = np.where(norm > f_max, f_max / np.where(norm > 0, norm, 1.0), 1.0)",
        "scale = np.where(norm > 2 * f_max, f_max / np.where(norm > 0, norm, 1.0), 1.0)",
        ("tests/test_control_law.py",),
    ),
    Mutant(
        "phi-K_d-sign",
        "agent_fw/control_law.py",
        "return gains.K_p * np.asarray(e, dtype=float) + gains.K_d * np.asarray(e_dot",
        "return gains.K_p * np.asarray(e, dtype=float) - gains.K_d * np.asarray(e_dot",
        ("tests/test_control_law.py", "tests/test_reference.py"),
    ),
    Mutant(
        "local_gain-moment-term-sign",
        "agent_fw/control_law.py",
        "[Re + ay * ay - ry * ry, -(ax + rx) * (ay - ry), 2.0 * (ay - ry)],",
        "[Re + ay * ay - ry * ry, -(ax + rx) * (ay - ry), -2.0 * (ay - ry)],",
        ("tests/test_control_law.py",),
    ),
    Mutant(
        "plant-staleness-expiry-20x-late",
        "plant/core.py",
        "too_old = now - received > self.config.stale_timeout",
        "too_old = now - received > 20 * self.config.stale_timeout",
        ("tests/test_plant_core.py", "tests/integration/test_runtime.py", "-k", "frozen"),
    ),
    Mutant(
        "plant-accepts-an-older-seq",
        "plant/core.py",
        "if slot is not None and seq < slot.seq:",
        "if slot is not None and seq < slot.seq - 1:",
        ("tests/test_plant_core.py",),
    ),
    Mutant(
        "plant-resultant-ignores-only_seq",
        "plant/core.py",
        "slots = [s for _, s in sorted(self.forces.items()) if s.seq == only_seq]",
        "slots = [s for _, s in sorted(self.forces.items()) if s.seq >= only_seq - 1]",
        ("tests/test_plant_core.py",),
    ),
    Mutant(
        "lockstep-resultant-moment-sign",
        "plant/lockstep.py",
        "                Mz += rx * fy - ry * fx",
        "                Mz += rx * fy + ry * fx",
        ("tests/integration/test_lockstep.py",),
    ),
    Mutant(
        "plant-resultant-moment-sign",
        "plant/model.py",
        "Mz += rx * fy - ry * fx",
        "Mz += rx * fy + ry * fx",
        ("tests/test_model.py", "tests/test_plant_core.py"),
    ),
    Mutant(
        "dynamics-coriolis-sign",
        "plant/model.py",
        "F[..., 0] / params.m + omega * vy,",
        "F[..., 0] / params.m - omega * vy,",
        ("tests/test_model.py", "tests/test_reference.py"),
    ),
    Mutant(
        "dynamics-floats-no-coriolis",
        "plant/model.py",
        "Fy / m - omega * vx,",
        "Fy / m,",
        ("tests/test_model.py",),
    ),
    Mutant(
        "codec-python-vectors-accept-non-finite",
        "bus/messages.py",
        "            if not _isfinite(x):\n"
        '                raise DecodeError("non_finite", f"{name} = {v!r}")',
        '            if False:\n                raise DecodeError("non_finite", f"{name} = {v!r}")',
        ("tests/test_bus_messages.py",),
    ),
    Mutant(
        "codec-python-floats-accept-non-finite",
        "bus/messages.py",
        "        if _isfinite(v):\n            return v",
        "        if True:\n            return v",
        ("tests/test_bus_messages.py",),
    ),
    Mutant(
        "codec-fast-vec3-accepts-non-finite",
        "bus/messages.py",
        '"vec3": tuple[_FINITE, _FINITE, _FINITE],',
        '"vec3": tuple[_FINITE, float, _FINITE],',
        ("tests/test_bus_messages.py",),
    ),
    Mutant(
        "codec-fast-duration-accepts-negative",
        "bus/messages.py",
        '"duration": Annotated[float, msgspec.Meta(ge=0.0, le=sys.float_info.max)],',
        '"duration": Annotated[float, msgspec.Meta(ge=-1.0, le=sys.float_info.max)],',
        ("tests/test_bus_messages.py",),
    ),
    Mutant(
        "codec-python-count-accepts-minus-one",
        "bus/messages.py",
        '    if v < 0:\n        raise DecodeError("bad_value", f"{name} = {v} is negative")',
        '    if v < -1:\n        raise DecodeError("bad_value", f"{name} = {v} is negative")',
        ("tests/test_bus_messages.py",),
    ),
    Mutant(
        "reference-unsaturated",
        "plant/reference.py",
        "return saturate(K @ phi(object_error(y, target), object_error_rate(y), gains), f_max)",
        "return K @ phi(object_error(y, target), object_error_rate(y), gains)",
        ("tests/test_reference.py", "tests/integration/test_lockstep.py", "-k", "reference"),
    ),
    Mutant(
        "reference-centralized-error-rate-dropped",
        "plant/reference.py",
        "p = phi(object_error(y, target), object_error_rate(y), gains)",
        "p = phi(object_error(y, target), 0.0 * object_error_rate(y), gains)",
        ("tests/test_reference.py",),
    ),
)


def run_mutant(m: Mutant, timeout: float) -> tuple[str, float]:
    """(verdict, seconds) of one mutant: caught, survived, stale or timeout."""
    started = time.monotonic()
    source = (ROOT / m.file).read_text()
    if source.count(m.original) != 1:
        return "stale", 0.0
    with tempfile.TemporaryDirectory(prefix=f"mutant-{m.name}-") as tmp:
        work = Path(tmp) / "repo"
        shutil.copytree(ROOT, work, ignore=SKIP)
        (work / m.file).write_text(source.replace(m.original, m.replacement))
        env = {**os.environ, "PYTHONPATH": str(work), "PYTHONDONTWRITEBYTECODE": "1"}
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *m.tests]
        proc = subprocess.Popen(
            cmd, cwd=work, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True,
        )  # fmt: skip
        try:
            code = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)  # the group of the pytest we started, and its children
            proc.wait(10)
            return "timeout", time.monotonic() - started
    return ("survived" if code == 0 else "caught"), time.monotonic() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", metavar="NAME", help="mutants to run (default: all)")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--timeout", type=float, default=600.0, help="per mutant [s] (600)")
    args = parser.parse_args()
    by_name = {m.name: m for m in MUTANTS}
    unknown = [n for n in args.names if n not in by_name]
    if unknown:
        parser.error(f"unknown mutants: {', '.join(unknown)}")
    chosen = [by_name[n] for n in args.names] or list(MUTANTS)
    if args.list:
        for m in chosen:
            print(f"{m.name:42s} {m.file:26s} {' '.join(m.tests)}")
        return 0
    width = max(len(m.name) for m in chosen)
    print(f"{'mutant':{width}s} | verdict  | seconds")
    print(f"{'-' * width}-|----------|--------")
    verdicts = []
    for m in chosen:
        verdict, seconds = run_mutant(m, args.timeout)
        verdicts.append(verdict)
        print(f"{m.name:{width}s} | {verdict:8s} | {seconds:7.1f}", flush=True)
    return 0 if all(v == "caught" for v in verdicts) else 1


if __name__ == "__main__":
    raise SystemExit(main())
