"""`eciton fault`: inject a fault into a running run from another terminal (after PX4's
`failure` console command).

    eciton fault RUN AGENT[,AGENT...] KIND [--for S] [--share X] [--offset DX DY] [--sigma S]
        [--delay D] [--jitter J] [--probability P]
    eciton fault RUN plant_freeze --for S
    eciton fault RUN babbler [--for S] [--rate HZ]

The fault is checked as a FaultWindow starting "now" (agent_fw/faults.py), against the run's
pids.json and config.json; anything wrong (no such run, a run that has ended, an unknown agent
or kind, a parameter the kind does not take) is refused with exit code 2 before anything is
sent. Then it is written as RUN/live_faults/<n>.json (agent_fw/live_faults.py) and:

- the plant gets SIGUSR1, always: it takes the file on its next tick, records a `fault` event
  (and `fault_end` after --for s of sim time) and runs the actuator kinds in its motor model;
  its acknowledgement says the sim time t it took the fault at;
- an agent's process gets SIGUSR1 for its firmware's kinds (sensing, link) and for a process
  kind on an agent that shares its process (`--agents-per-process`): its firmware carries the
  fault out from its own sim time on, and says so;
- a process kind on an agent alone in its process is a signal to it, sent here once the plant
  has recorded the fault: kill SIGKILL, leave SIGTERM, freeze SIGSTOP, then SIGCONT after --for
  s of wall time (always: also on Ctrl-C); plant_freeze likewise on the plant;
- babbler: a babbler process (deploy/hostile.py) runs from here for --for s (60 by default).

One line is printed per action, e.g. "a3 (pid 12345): freeze for 2 s at t = 4.31 s ...
continued".
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agent_fw.faults import KINDS, FaultSpecError, FaultWindow
from agent_fw.live_faults import LIVE_SIGNAL, ack_path, firmware_takes, live_dir, write_live_fault
from deploy.run_spec import REALTIME_ONLY
from plant.record import RUNS_DIR, nearest_runs

EXIT_REFUSED = 2
EXIT_UNCONFIRMED = 1  # sent, but a process did not acknowledge it in time
ACK_TIMEOUT = 10.0  # [s] wall: for the plant's and the firmware's acknowledgement
ACK_POLL = 0.02  # [s]
BABBLE_FOR = 60.0  # [s] wall: a live babbler's default
NOT_LIVE = ("calibration_bias", "duplicate_id")  # acts at boot; a second process by hand
SIGNAL_OF = {"kill": signal.SIGKILL, "leave": signal.SIGTERM, "freeze": signal.SIGSTOP}


class RefusedError(Exception):
    """Input that is not a fault of this run; the message says what is valid."""


# --- finding the run and its processes ---------------------------------------------------------
def live_runs(runs_dir: Path) -> list[str]:
    """The runs under ``runs_dir`` that a launcher started (they hold pids.json)."""
    if not runs_dir.is_dir():
        return []
    return sorted(d.name for d in runs_dir.iterdir() if (d / "pids.json").is_file())


def find_run(run: str, runs_dir: Path) -> Path:
    """RUN as a run directory, or as a run's name under ``runs_dir``."""
    p = Path(run)
    if p.is_dir() and (p / "pids.json").is_file():
        return p
    if len(p.parts) == 1 and (runs_dir / p / "pids.json").is_file():
        return runs_dir / p
    names = live_runs(runs_dir)
    near = nearest_runs(p.name, names)
    hint = (
        f"did you mean: {', '.join(near)}?"
        if near
        else f"runs under {runs_dir}/: {', '.join(names) or 'none'} (--runs-dir: where "
        "`eciton run --out` wrote)"
    )
    raise RefusedError(f"{run}: no such run (a run directory holding pids.json); {hint}")


def pid_alive(pid: int) -> bool:
    """Whether ``pid`` is a process that is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def catches(pid: int, sig: int) -> bool:
    """Whether ``pid`` has a handler for ``sig`` (/proc/PID/status SigCgt): without one,
    SIGUSR1 would end it."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    except OSError:
        return False
    return False


def comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def is_plant_of(pid: int, run_dir: Path) -> bool:
    """Whether ``pid`` is the plant of ``run_dir`` (`python -m plant --config RUN/config.json`),
    not another process that has taken over its pid."""
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
        config = Path(args[args.index("--config") + 1])
        if not config.is_absolute():
            config = Path(os.readlink(f"/proc/{pid}/cwd")) / config
        return os.path.samefile(config, run_dir / "config.json")
    except (OSError, ValueError, IndexError):
        return False


@dataclass(frozen=True)
class LiveRun:
    """A running run as its files describe it."""

    run_dir: Path
    name: str
    plant: int
    agents: dict[str, int]  # agent id -> pid of its process
    connect: str
    secrets: str | None
    clock: str = "realtime"
    f_max: float | None = None

    @classmethod
    def open(cls, run_dir: Path) -> LiveRun:
        try:
            pids = json.loads((run_dir / "pids.json").read_text())
            config = json.loads((run_dir / "config.json").read_text())
            run = cls(
                run_dir,
                str(config["scenario"]["run"]),
                int(pids["plant"]),
                {str(a): int(p) for a, p in pids["agents"].items()},
                str(config["launch"]["connect"]),
                config["launch"].get("secrets"),
                str(config["scenario"].get("clock", "realtime")),
                config["scenario"].get("f_max"),
            )
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise RefusedError(f"{run_dir}: not a run started by `eciton run`: {exc!r}") from None
        if not pid_alive(run.plant) or not is_plant_of(run.plant, run_dir):
            raise RefusedError(
                f"run {run.name} is not running (its plant, pid {run.plant}, has exited): "
                "a live fault needs a live run"
            )
        return run

    def grouped(self, agent_id: str) -> bool:
        """Whether the agent shares its process with others (--agents-per-process)."""
        pid = self.agents[agent_id]
        return sum(p == pid for p in self.agents.values()) > 1

    def mates(self, agent_id: str) -> list[str]:
        pid = self.agents[agent_id]
        return [a for a, p in self.agents.items() if p == pid and a != agent_id]


# --- the fault ---------------------------------------------------------------------------------
def parse_target(target: list[str]) -> tuple[tuple[str, ...], str]:
    """[AGENTS, KIND] or [KIND] -> (agent ids, kind)."""
    if len(target) == 1:
        return (), target[0]
    if len(target) == 2:
        return tuple(a for a in target[0].split(",") if a), target[1]
    raise RefusedError(f"expected AGENT[,AGENT...] KIND or KIND, got {' '.join(target)!r}")


def window_of(args: argparse.Namespace) -> FaultWindow:
    """The fault the options ask for, as a window starting at t = 0 (its t is the plant's
    "now"); RefusedError names the field and what is valid."""
    agents, kind = parse_target(args.target)
    if kind not in KINDS:
        raise RefusedError(f"unknown fault kind {kind!r}; valid kinds: {', '.join(KINDS)}")
    if kind == NOT_LIVE[0]:
        raise RefusedError(
            "calibration_bias acts at boot (the measured mounting point): it cannot be injected "
            "live; schedule it in the scenario ([[faults]] in a scenario file)"
        )
    if kind == NOT_LIVE[1]:
        raise RefusedError(
            "duplicate_id is not injected live; start a second agent by hand with that id "
            "(eciton agent --config RUN/config.json --id ID) or schedule it in the scenario"
        )
    d: dict[str, Any] = {"kind": kind, "t": 0.0, "agents": list(agents)}
    params = {
        "duration": args.duration, "share": args.share, "offset": args.offset,
        "sigma": args.sigma, "delay": args.delay, "jitter": args.jitter,
        "probability": args.probability, "rate": args.rate,
    }  # fmt: skip
    d |= {k: v for k, v in params.items() if v is not None}
    try:
        return FaultWindow.from_dict(d)
    except FaultSpecError as exc:
        raise RefusedError(str(exc)) from None


@dataclass(frozen=True)
class Plan:
    """Who gets what: SIGUSR1 to ``notify`` (pid -> why), acknowledgements awaited from
    ``acks`` ("plant" and agent ids), a signal sent here to ``direct`` (name, pid)."""

    notify: dict[int, str]
    acks: tuple[str, ...]
    direct: tuple[tuple[str, int], ...]


def plan(run: LiveRun, w: FaultWindow) -> Plan:
    """What injecting ``w`` into ``run`` takes; RefusedError for an agent not in it or not alive."""
    unknown = [a for a in w.agents if a not in run.agents]
    if unknown:
        raise RefusedError(
            f"agent {', '.join(unknown)} is not in run {run.name}; its agents: "
            f"{', '.join(run.agents)}"
        )
    for a in w.agents:
        pid = run.agents[a]
        if not pid_alive(pid) or not comm(pid).startswith("eciton-"):
            raise RefusedError(f"agent {a} (pid {pid}) is not running")
    if w.kind in REALTIME_ONLY and run.clock == "lockstep":
        raise RefusedError(
            f"{w.kind} needs a real-time run; run {run.name} is lockstep (every agent waits "
            "for every message, so a lost or late one only holds the barrier for its timeout)"
        )
    if w.kind == "motor_weak" and run.f_max is None:
        raise RefusedError(
            f"motor_weak lowers the rated force f_max, and run {run.name} has none (--fmax)"
        )
    notify = {run.plant: "plant"}
    acks = ["plant"]
    direct: list[tuple[str, int]] = []
    if w.kind == "plant_freeze":
        direct.append(("plant", run.plant))
    for a in w.agents:
        pid = run.agents[a]
        if firmware_takes(w.kind, alone=not run.grouped(a)):
            notify[pid] = a
            acks.append(a)
        elif w.where == "process":
            direct.append((a, pid))
    for pid, who in notify.items():
        if not catches(pid, LIVE_SIGNAL):
            raise RefusedError(
                f"{who} (pid {pid}) does not take live faults (no SIGUSR1 handler: it is "
                "still starting, or runs a program without them)"
            )
    return Plan(notify, tuple(acks), tuple(direct))


# --- carrying it out ---------------------------------------------------------------------------
def await_ack(directory: Path, n: int, who: str, timeout: float = ACK_TIMEOUT) -> float | None:
    """The sim time ``who`` took live fault ``n`` at (None: no word within ``timeout``)."""
    path = ack_path(directory, n, who)
    deadline = time.monotonic() + timeout
    while True:
        with contextlib.suppress(OSError, ValueError, KeyError):
            return float(json.loads(path.read_text())["t"])
        if time.monotonic() > deadline:
            return None
        time.sleep(ACK_POLL)


def what(w: FaultWindow) -> str:
    """ "freeze for 2 s", "motor_weak (share 0.5)"."""
    text = w.kind + ("" if w.duration is None else f" for {w.duration:g} s")
    params = {k: v for k, v in w.to_dict().items() if k not in ("kind", "t", "agents", "duration")}
    if params:
        text += " (" + ", ".join(f"{k} {v}" for k, v in params.items()) + ")"
    return text


def inject(run: LiveRun, w: FaultWindow, p: Plan, out=None) -> int:
    """Write the fault, signal whom ``p`` says, print one line per action; the exit code."""
    out = out or sys.stdout
    directory = live_dir(run.run_dir)
    fault = {k: v for k, v in w.to_dict().items() if k != "t"}
    n, _ = write_live_fault(directory, fault)
    for pid, who in p.notify.items():
        try:
            os.kill(pid, LIVE_SIGNAL)
        except ProcessLookupError:
            print(f"{who} (pid {pid}) exited meanwhile", file=out, flush=True)
    taken = {who: await_ack(directory, n, who) for who in p.acks}
    missing = [who for who, t in taken.items() if t is None]
    t_plant = taken["plant"]
    if t_plant is None:
        print(
            f"live fault {n} ({what(w)}) written, but the plant (pid {run.plant}) did not take "
            f"it within {ACK_TIMEOUT:g} s: nothing else was done",
            file=out,
            flush=True,
        )
        return EXIT_UNCONFIRMED
    if w.kind == "babbler":
        return babble(run, w, t_plant, out)
    for a in w.agents:
        pid = run.agents[a]
        who = f"{a} (pid {pid}" + (f", with {', '.join(run.mates(a))})" if run.grouped(a) else ")")
        if a in p.acks:
            t = taken[a]
            done = "its firmware" if t is not None else "no word from its firmware"
            at = "" if t is None else f" at t = {t:.2f} s"
            print(f"{who}: {what(w)}{at} ({done})", file=out, flush=True)
        elif w.where == "actuator":
            print(f"{who}: {what(w)} at t = {t_plant:.2f} s (the plant's motor model)", file=out)
    signal_all(p.direct, w, t_plant, out)
    if missing:
        print(f"no acknowledgement from {', '.join(missing)}", file=out, flush=True)
        return EXIT_UNCONFIRMED
    return 0


def hold(seconds: float) -> None:
    """Let a freeze last: its own length, not a wait for anything (Ctrl-C cuts it short)."""
    time.sleep(seconds)


def signal_all(direct: tuple[tuple[str, int], ...], w: FaultWindow, t: float, out) -> None:
    """kill, leave, freeze or plant_freeze of the processes ``direct`` (name, pid): a freeze
    is continued after its duration, whatever happens meanwhile (Ctrl-C too)."""
    if not direct:
        return
    sig = signal.SIGSTOP if w.kind == "plant_freeze" else SIGNAL_OF[w.kind]
    heads = [f"{name} (pid {pid}): {what(w)} at t = {t:.2f} s ({sig.name})" for name, pid in direct]
    if sig is not signal.SIGSTOP:
        for (_, pid), head in zip(direct, heads, strict=True):
            os.kill(pid, sig)
            print(head, file=out, flush=True)
        return
    stopped: list[int] = []
    try:
        for (_, pid), head in zip(direct, heads, strict=True):
            os.kill(pid, signal.SIGSTOP)
            stopped.append(pid)
            print(head + " ...", end="" if len(direct) == 1 else "\n", file=out, flush=True)
        hold(float(w.duration or 0.0))
    finally:
        for pid in stopped:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        if stopped:
            names = "" if len(direct) == 1 else ", ".join(n for n, _ in direct) + ":"
            print(f" {names} continued (SIGCONT)".replace("  ", " "), file=out, flush=True)


def babble(run: LiveRun, w: FaultWindow, t: float, out) -> int:
    """Run a babbler (deploy/hostile.py) on the run for the fault's duration, from here."""
    from agent_fw.faults import BABBLE_RATE
    from bus.security import RunSecrets
    from deploy import hostile

    credentials = None
    if run.secrets is not None:
        try:
            credentials = RunSecrets(Path(run.secrets)).claim_spare()
        except ValueError as exc:
            print(f"babbler: not started: {exc}", file=out, flush=True)
            return EXIT_REFUSED
    duration = w.duration or BABBLE_FOR
    argv = hostile.babbler_argv(
        sys.executable, run.name, run.connect, credentials, w.rate or BABBLE_RATE, duration
    )
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    print(f"babbler (pid {proc.pid}): {what(w)} from t = {t:.2f} s ...", end="", file=out)
    out.flush()
    try:
        proc.wait(timeout=duration + hostile.CONNECT_TIMEOUT + 5.0)
    except subprocess.TimeoutExpired:
        pass
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        print(f" ended (exit code {proc.returncode})", file=out, flush=True)
    return 0


# --- the command -------------------------------------------------------------------------------
def run_command(args: argparse.Namespace) -> int:
    try:
        w = window_of(args)
        run = LiveRun.open(find_run(args.run, args.runs_dir))
        p = plan(run, w)
    except RefusedError as exc:
        print(f"eciton fault: error: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    return inject(run, w, p)


def register(sub: argparse._SubParsersAction) -> None:
    kinds = "\n".join(
        f"  {k:<16} {s.where:<9} {s.doc}" + (" (not live)" if k in NOT_LIVE else "")
        for k, s in KINDS.items()
    )
    p = sub.add_parser(
        "fault",
        help="inject a fault into a running run, now (as PX4's `failure` command)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Inject a fault into a run that is going, from another terminal. The fault starts\n"
            "now (the plant's current sim time) and is recorded as a `fault` event in the\n"
            "run's record and summary. Kill, leave and freeze of an agent alone in its process\n"
            "are signals sent from here (SIGKILL, SIGTERM, SIGSTOP then SIGCONT after --for s;\n"
            "this command waits and always continues the process, also on Ctrl-C); the\n"
            "firmware kinds, and process kinds of an agent sharing its process, are carried\n"
            "out by the agent's firmware; the motor kinds by the plant's motor model.\n\n"
            "Examples:\n"
            "  eciton fault fig3 a2 freeze --for 2\n"
            "  eciton fault fig3 a1,a3 motor_weak --share 0.3\n"
            "  eciton fault fig3 a0 link_delay --delay 0.05 --jitter 0.02 --for 5\n"
            "  eciton fault runs/fig3 plant_freeze --for 1\n\n"
            "To do it by hand instead: RUN/pids.json maps each agent id to its process, and\n"
            "`ps -o pid,comm,args` shows each agent process as eciton-<id>, titled\n"
            "`eciton-agent <id> run <run>`, so\n"
            "`kill -STOP PID` ... `kill -CONT PID` freezes one (the record then shows only\n"
            "what the plant noticed, not a `fault` event).\n\n"
            "Exit code 2: refused (no such run, run not running, unknown agent or kind, a\n"
            "parameter the kind does not take); nothing was sent. 1: sent, but not\n"
            "acknowledged in time."
        ),
        usage="eciton fault [options] RUN [AGENT[,AGENT...]] KIND",
        epilog=f"kinds (where each acts):\n{kinds}",
    )
    p.add_argument("run", metavar="RUN", help="the run's name under --runs-dir, or its directory")
    p.add_argument(
        "target",
        nargs="+",
        metavar="[AGENT[,AGENT...]] KIND",
        help="the agents hit (comma-separated) and the fault's kind; plant_freeze and babbler "
        "take no agent",
    )
    p.add_argument(
        "--for", dest="duration", type=float, metavar="SECONDS", help="how long it lasts [s]"
    )
    p.add_argument("--share", type=float, help="motor_weak: the rating's remaining share [0-1]")
    p.add_argument(
        "--offset",
        type=float,
        nargs=2,
        metavar=("DX", "DY"),
        help="calibration_bias: [m]; it acts at boot, so it is refused live",
    )
    p.add_argument("--sigma", type=float, help="sensor_noise: std of the noise on e, e_dot")
    p.add_argument("--delay", type=float, help="sensor_delay, link_delay: the delay [s]")
    p.add_argument("--jitter", type=float, help="link_delay: up to this much more [s]")
    p.add_argument("--probability", type=float, help="link_loss: each message's loss [0-1]")
    p.add_argument("--rate", type=float, help="babbler: messages per second")
    p.add_argument(
        "--runs-dir",
        type=Path,
        default=RUNS_DIR,
        help="where `eciton run` writes its runs (its --out; default ./runs)",
    )
    p.set_defaults(func=run_command)
