"""The agent process's command line: `eciton agent ...` and `python -m agent_fw ...`.

One robot's firmware (or several, with --members) on its own clock, talking only to the plant.
Boot calibrates (refusing to start on a degenerate attachment point, exit code 3), then the
firmware steps at its own fixed rate on the monotonic clock (real time) or once per plant tick
(lockstep) and publishes its force. SIGTERM / SIGINT, or the plant's end-of-run event, shut it
down: a last zero force, its liveliness token withdrawn, the session closed within a bounded
time, and its counters printed. The options become one AgentConfig per agent, run as one
AgentProcess (agent_fw/process.py): one executor with one node per agent.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from agent_fw.control_law import Gains
from agent_fw.faults import FaultWindow, windows_for
from agent_fw.firmware import CONTROLLERS, AgentConfig
from agent_fw.live_faults import LiveFaults, live_dir
from agent_fw.node import CLOCKS
from agent_fw.process import AgentProcess, set_process_title
from bus import security_options
from bus.keys import validate_agent_id
from bus.scheduling import check_priority, set_realtime_priority
from bus.security import Credentials, RunSecrets
from bus.session import BusConfig, BusError
from bus.signals import StopSignals

EXIT_NO_BUS = 4  # the session could not open: the run is unreachable or refused this agent

__all__ = [
    "AgentProcess",
    "add_arguments",
    "apply_config",
    "bus_config_from_args",
    "config_from_args",
    "connect_endpoints",
    "main",
]


def _pair(text: str) -> tuple[float, float]:
    try:
        x, y = (float(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    return (x, y)


def _members(text: str) -> list[tuple[str, tuple[float, float], int]]:
    """--members JSON -> [(agent_id, r_i, noise index)], with a clear error for bad input."""
    try:
        items = json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from None
    if not isinstance(items, list) or not items:
        raise argparse.ArgumentTypeError("expected a non-empty JSON list of agents")
    out = []
    for i, item in enumerate(items):
        try:
            agent_id = validate_agent_id(item["id"])
            x, y = (float(v) for v in item["r"])
            index = item.get("index", i)
            if isinstance(index, bool) or not isinstance(index, int):
                raise ValueError(f"index must be an int, got {index!r}")
        except (KeyError, TypeError, ValueError) as exc:
            raise argparse.ArgumentTypeError(
                f'agent {i}: expected {{"id": ID, "r": [X, Y], "index": I}}: {exc}'
            ) from None
        if not (np.isfinite(x) and np.isfinite(y)):
            raise argparse.ArgumentTypeError(f"agent {i}: r must be finite, got {item['r']!r}")
        out.append((agent_id, (x, y), index))
    ids = [m[0] for m in out]
    if len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"agent ids must be unique, got {ids}")
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The agent's options (shared by `eciton agent` and `python -m agent_fw`)."""
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="the run's configuration (RUN/config.json, written by `eciton run`): the run, the "
        "endpoints and every setting below from it, and each agent of --id (comma-separated: "
        "several in this process) at its place in the formation, with its faults; options "
        "given as well override it",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--angle",
        type=float,
        metavar="DEG",
        help="mounting point on the rim at DEG from the object's x axis",
    )
    where.add_argument(
        "--r", type=_pair, metavar="X,Y", help="mounting point in the object frame [m]"
    )
    where.add_argument(
        "--members",
        type=_members,
        metavar="JSON",
        help="several agents in this one process, sharing its session and clock: a JSON list "
        'of {"id": ID, "r": [X, Y], "index": I} (index: noise stream, default its position); '
        "--id and --index are then ignored. See agent_fw/group.py for what they share",
    )
    p.add_argument("--run", help="name of the run to join (required)")
    p.add_argument(
        "--id", dest="agent_id", default=None, help="agent id, [A-Za-z0-9_-] (default: agent-<pid>)"
    )
    p.add_argument("--radius", type=float, default=0.2, help="object radius for --angle [m]")
    p.add_argument("--rate", type=float, default=100.0, help="control loop rate [Hz] (100)")
    p.add_argument("--fmax", type=float, default=None, help="actuator saturation [N]")
    p.add_argument("--rate-limit", type=float, default=None, help="force slew limit [N/s]")
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="std dev of the boot-time attachment measurement [m] (0)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    p.add_argument("--index", type=int, default=0, help="noise stream index (0)")
    p.add_argument(
        "--watchdog",
        type=float,
        default=None,
        help="failsafe after this long without fresh plant state [s] (default: 5 control periods)",
    )
    p.add_argument("--kp", type=float, default=Gains().K_p, help="K_p (10)")
    p.add_argument("--kd", type=float, default=Gains().K_d, help="K_d (5)")
    p.add_argument("--controller", choices=CONTROLLERS, default="decentralized")
    p.add_argument(
        "--mass", type=float, default=1.0, help="the object's mass, for --controller adaptive [kg]"
    )
    p.add_argument(
        "--inertia",
        type=float,
        default=1.0,
        help="the object's moment of inertia, for --controller adaptive [kg m^2]",
    )
    p.add_argument(
        "--clock",
        choices=CLOCKS,
        default="realtime",
        help="realtime: own fixed-rate loop; lockstep: one step per plant tick",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint of the plant, e.g. tcp/127.0.0.1:7447 (default: read "
        "from RUNS_DIR/RUN/run.json)",
    )
    p.add_argument(
        "--mode", choices=("client", "peer"), default="client", help="Zenoh session mode (client)"
    )
    p.add_argument("--runs-dir", default="runs", help="where `eciton run` writes runs (./runs)")
    p.add_argument(
        "--lease-ms",
        type=int,
        default=1000,
        help="Zenoh link lease: how fast a frozen agent is noticed [ms] (1000)",
    )
    p.add_argument(
        "--connect-timeout",
        type=float,
        default=20.0,
        metavar="S",
        help="keep trying to reach the plant this long at boot [s] (20)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="P",
        help="run this firmware SCHED_FIFO at real-time priority P (1-98), as firmware runs "
        "its loop; needs root, CAP_SYS_NICE or `ulimit -r` >= P (0: time-sharing, default)",
    )
    security_options.add_client_arguments(p)
    p.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="shut down if the launching process dies (used by `eciton run`)",
    )


def options_from_config(path: Path, ids: list[str]) -> dict[str, Any]:
    """The options of agents ``ids`` from a run's configuration file (deploy.launcher writes
    it: the RunSpec as ``scenario``, how the run was launched as ``launch``). ValueError naming
    the file or the id for anything it cannot give."""
    try:
        config = json.loads(path.read_text())
        s, launch = config["scenario"], config["launch"]
        places = {a["agent_id"]: a for a in [*s["agents"], *s.get("joins", ())]}
        options: dict[str, Any] = {
            "run": s["run"],
            "connect": [launch["connect"]],
            "rate": s["rate"],
            "noise": s["noise"],
            "seed": s["seed"],
            "kp": s["kp"],
            "kd": s["kd"],
            "controller": s["controller"],
            "clock": s["clock"],
            "fmax": s["f_max"],
            "rate_limit": s["rate_limit"],
            "watchdog": s["watchdog"],
            "rt_priority": s["rt_priority"],
            "mass": s["mass"],
            "inertia": s["inertia"],
            "exit_with_parent": True,
        }
        faults = tuple(FaultWindow.from_dict(f) for f in s.get("faults", ()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--config {path}: not a run configuration: {exc!r}") from None
    unknown = [i for i in ids if i not in places]
    if not ids or unknown:
        raise ValueError(
            f"--config {path}: give --id with agents of the run ({', '.join(places)}), "
            f"got {','.join(ids) or 'none'}"
        )
    if len(ids) == 1:
        place = places[ids[0]]
        options |= {"agent_id": ids[0], "r": tuple(place["r"]), "index": place["index"]}
    else:
        options["members"] = [(i, tuple(places[i]["r"]), places[i]["index"]) for i in ids]
    options["faults"] = faults
    return options


def apply_config(args: argparse.Namespace) -> None:
    """With --config, each option left at its default takes the file's value (one given on
    the command line with another value overrides it); then --run and a place are required."""
    if args.config is not None:
        defaults = argparse.ArgumentParser()
        add_arguments(defaults)
        default = vars(defaults.parse_args([])) | {"faults": ()}
        ids = (args.agent_id or "").split(",") if args.agent_id else []
        args.agent_id = None
        for name, value in options_from_config(args.config, ids).items():
            if getattr(args, name, ()) == default[name]:
                setattr(args, name, value)
    if args.run is None:
        raise ValueError("--run RUN is required (or --config FILE)")
    if args.angle is None and args.r is None and args.members is None:
        raise ValueError("one of --angle, --r or --members is required (or --config FILE)")


def connect_endpoints(args: argparse.Namespace) -> tuple[str, ...]:
    if args.connect:
        return tuple(args.connect)
    run_file = Path(args.runs_dir) / args.run / "run.json"
    if not run_file.exists():
        raise ValueError(
            f"no --connect endpoint given and {run_file} does not exist: is run {args.run!r} "
            f"live? (start one with `eciton run`, or pass --connect tcp/HOST:PORT)"
        )
    info = json.loads(run_file.read_text())
    return tuple(info["connect"])


def credentials_from_args(args: argparse.Namespace) -> Path | None:
    """This agent's credentials file: --credentials, else a spare one of a secured local run.

    A run started by `eciton run` leaves spare agent credentials in RUNS_DIR/RUN/secrets; an
    agent given neither --credentials nor --connect claims one (its agent id is the
    credential's user, so --id, if given, must name a spare). An agent of an unsecured run, or
    one given --connect to a run elsewhere without --credentials, connects without any.
    """
    if args.credentials is not None:
        return Path(args.credentials)
    secrets = RunSecrets(security_options.run_secrets_dir(args.runs_dir, args.run))
    if args.connect or not secrets.users_file.is_file():
        return None
    if args.members is not None:
        raise ValueError("--members in a secured run needs --credentials FILE (its group's)")
    return secrets.claim_spare(args.agent_id)


def check_role(args: argparse.Namespace, credentials: Path | None) -> None:
    """With one agent and credentials, its id is the credential's user (what the run's rules
    let it publish as); --id defaults to it and must match it if given."""
    if credentials is None or args.members is not None:
        return
    user = Credentials.read(credentials).user
    if args.agent_id is None:
        args.agent_id = user
    elif args.agent_id != user:
        raise ValueError(
            f"--id {args.agent_id} but --credentials {credentials} are user {user!r}: the run "
            f"lets this user publish only as agent {user!r}; pass --id {user} or its own "
            "credentials"
        )


def configs_from_args(args: argparse.Namespace) -> list[AgentConfig]:
    """One AgentConfig per agent this process runs (several with --members)."""
    if args.members is None:
        return [config_from_args(args)]
    return [config_from_args(args, agent_id, r_i, index) for agent_id, r_i, index in args.members]


def config_from_args(
    args: argparse.Namespace,
    agent_id: str | None = None,
    r_i: tuple[float, float] | None = None,
    index: int | None = None,
) -> AgentConfig:
    """The AgentConfig of --id/--r/--angle/--index, or of the one member given."""
    agent_id = validate_agent_id(agent_id or args.agent_id or f"agent-{os.getpid()}")
    if r_i is None and args.r is not None:
        r_i = args.r
    elif r_i is None:
        a = np.deg2rad(args.angle)
        r_i = (args.radius * float(np.cos(a)), args.radius * float(np.sin(a)))
    watchdog = args.watchdog if args.watchdog is not None else 5.0 / args.rate
    return AgentConfig(
        agent_id=agent_id,
        r_i=r_i,
        rate=args.rate,
        gains=Gains(K_p=args.kp, K_d=args.kd),
        f_max=args.fmax,
        rate_limit=args.rate_limit,
        noise=args.noise,
        seed=args.seed,
        index=args.index if index is None else index,
        watchdog_timeout=watchdog,
        controller=args.controller,
        mass=args.mass,
        inertia=args.inertia,
        faults=windows_for(getattr(args, "faults", ()), agent_id),
    )


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    """The agent's BusConfig from its options, its credentials included; ValueError naming the
    option to fix. Any program that speaks for an agent (the benches' echo agent too) joins a
    run this way."""
    connect = connect_endpoints(args)
    credentials = credentials_from_args(args)
    check_role(args, credentials)
    security = security_options.client_fields(
        argparse.Namespace(**{**vars(args), "connect": connect}), "agent", credentials
    )
    return BusConfig(
        mode=args.mode,
        connect=connect,
        lease_ms=args.lease_ms,
        connect_timeout_ms=int(args.connect_timeout * 1000),
        **security,
    )


def run_from_args(args: argparse.Namespace) -> int:
    try:
        apply_config(args)
        bus_config = bus_config_from_args(args)
        configs = configs_from_args(args)
        set_realtime_priority(check_priority(args.rt_priority))  # before any thread starts
    except ValueError as exc:
        print(f"eciton agent: error: {exc}", file=sys.stderr)
        return 2
    set_process_title([c.agent_id for c in configs], args.run)  # ps: eciton-a3, its run
    agent = AgentProcess(configs, args.run, bus_config, args.clock)
    agent.exit_with_parent = args.exit_with_parent
    if args.config is not None:  # a run's agent: `eciton fault` may inject into it live
        agent.live = LiveFaults(live_dir(args.config.parent))
        agent.live.install()
    try:
        with StopSignals(agent.request_stop):  # SIGTERM / SIGINT stop it, off the main thread
            return agent.run()
    except BusError as exc:
        print(
            "eciton agent: error: "
            + security_options.open_error(
                "agent",
                {
                    "credentials_file": bus_config.credentials_file,
                    "tls_root_ca": bus_config.tls_root_ca,
                },
                bus_config.connect,
                exc,
            ),
            file=sys.stderr,
        )
        return EXIT_NO_BUS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agent_fw", description=__doc__)
    add_arguments(parser)
    logging.basicConfig(level=logging.WARNING)
    return run_from_args(parser.parse_args(argv))
