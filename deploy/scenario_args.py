"""Command-line options shared by the commands that describe a formation and its controller."""

from __future__ import annotations

import argparse
import math

import numpy as np

from agent_fw.control_law import Gains
from plant.model import ObjectParams, rim_points

FIG3_ANGLES = (0.0, 90.0, 100.0, 220.0)


def float_list(text: str) -> list[float]:
    """Parse '0,90,100' into floats, with an argparse error naming the bad item."""
    items = [s for s in text.replace(" ", "").split(",") if s != ""]
    if not items:
        raise argparse.ArgumentTypeError("expected a comma-separated list of numbers")
    out = []
    for s in items:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None
        if not np.isfinite(v):
            raise argparse.ArgumentTypeError(f"{s!r} is not a finite number")
        out.append(v)
    return out


def count_list(text: str) -> tuple[int, ...]:
    """Parse agent counts '4,16,32' (each >= 1), with an argparse error naming the problem."""
    try:
        counts = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N,N,... (integers), got {text!r}") from None
    if not counts or any(n < 1 for n in counts):
        raise argparse.ArgumentTypeError(f"agent counts must be >= 1, got {text!r}")
    return counts


def positive_int(text: str) -> int:
    """An integer >= 1, with an argparse error naming the problem."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return v


def target3(text: str) -> tuple[float, float, float]:
    values = float_list(text)
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"target needs three numbers x,y,theta; got {text!r}")
    return (values[0], values[1], values[2])


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (np.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def add_object_args(p: argparse.ArgumentParser, defaults: bool = True) -> None:
    """The object's and the gains' options; ``defaults=False`` leaves each None unless given
    (`eciton run`, where a scenario file or RunSpec's own default fills it)."""
    d = ObjectParams()
    g = Gains()

    def default(v):
        return v if defaults else None

    p.add_argument(
        "--target",
        type=target3,
        default=default(d.target),
        metavar="X,Y,THETA",
        help="target pose in the world frame [m, m, rad] (default: 1,1,1 as in Fig. 3)",
    )
    p.add_argument(
        "--mass", type=positive_float, default=default(d.m), help="object mass m [kg] (1)"
    )
    p.add_argument(
        "--inertia",
        type=positive_float,
        default=default(d.I),
        help="moment of inertia I [kg m^2] (1)",
    )
    p.add_argument(
        "--radius",
        type=positive_float,
        default=default(d.R),
        help="object radius R: agents sit on its rim [m] (0.2)",
    )
    # Checked where they are used (RunSpec, `eciton sim`'s verdict), so that `eciton sim --json`
    # can answer a bad gain with a JSON error.
    p.add_argument(
        "--kp", type=float, default=default(g.K_p), help="proportional gain K_p > 0 (10)"
    )
    p.add_argument("--kd", type=float, default=default(g.K_d), help="derivative gain K_d > 0 (5)")


def add_actuator_args(p: argparse.ArgumentParser, defaults: bool = True) -> None:
    p.add_argument(
        "--fmax",
        type=positive_float,
        default=None,
        metavar="F",
        help="per-agent actuator saturation |f_i| <= F [N] (default: unlimited)",
    )
    p.add_argument(
        "--noise",
        type=nonneg_float,
        default=0.0 if defaults else None,
        metavar="SIGMA",
        help="attachment-point measurement noise, std dev per axis [m] (default 0)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0 if defaults else None,
        help="seed of the measurement noise, of a random formation and of the random parts "
        "of faults (0)",
    )


def object_params(args: argparse.Namespace) -> ObjectParams:
    return ObjectParams(m=args.mass, I=args.inertia, R=args.radius, target=args.target)


def gains(args: argparse.Namespace) -> Gains:
    """The gains of --kp / --kd; ValueError naming the gain unless both are finite and > 0."""
    for flag, name, value in (("--kp", "K_p", args.kp), ("--kd", "K_d", args.kd)):
        if not math.isfinite(value):
            raise ValueError(f"{flag}: the gain {name} must be finite, got {value!r}")
        if value <= 0:
            raise ValueError(f"{flag}: the gain {name} must be > 0, got {value!r}")
    return Gains(K_p=args.kp, K_d=args.kd)


def points_from_angles(angles: list[float], R: float) -> np.ndarray:
    return rim_points(angles, R)


def run_spec_fields(args: argparse.Namespace) -> dict:
    """The RunSpec fields that the object and actuator options set (see add_*_args); with
    ``defaults=False`` only those given."""
    fields = {
        "f_max": args.fmax,
        "noise": args.noise,
        "seed": args.seed,
        "kp": args.kp,
        "kd": args.kd,
        "target": args.target,
        "mass": args.mass,
        "inertia": args.inertia,
        "radius": args.radius,
    }
    return {k: v for k, v in fields.items() if v is not None}
