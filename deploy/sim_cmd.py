"""`eciton sim`: one closed-loop run of the reference simulator, summarized or as JSON."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from agent_fw.control_law import (
    DegenerateFormationError,
    centralized_pinv,
    decentralized_gains,
    full_jacobian,
    mirrored_T,
    resultant_map,
)
from deploy import scenario_args
from plant.reference import CONTROLLERS, INTEGRATORS, Scenario, simulate
from plant.stability import delay_margin, sampled_stability, stability


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="run the in-process reference simulator once",
        description=(
            "Integrate the paper's closed loop in-process (no agents, no bus) and report the "
            "settling time (||e|| <= 0.01 to the end), the final error, and for the "
            "decentralized law the map T (eq. 15), its eigenvalues (eq. 18) and a stability "
            "verdict."
        ),
    )
    p.add_argument(
        "--angles",
        type=scenario_args.float_list,
        default=list(scenario_args.FIG3_ANGLES),
        metavar="A,B,...",
        help="agent angles on the rim [deg] (default: Fig. 3's 0,90,100,220)",
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="decentralized",
        help="decentralized (eq. 10, default), centralized (eq. 8) or adaptive (each agent "
        "learns T and feeds K_i G_hat^-1 phi; needs --rate; agent_fw/adaptive.py)",
    )
    p.add_argument(
        "--rate",
        type=scenario_args.positive_float,
        default=None,
        metavar="HZ",
        help="sampled control at HZ with zero-order hold (default: continuous)",
    )
    p.add_argument(
        "--method",
        choices=INTEGRATORS,
        default="RK45",
        help="integrator: RK45 (Dormand-Prince, the paper's), DOP853, or rk4 "
        "(fixed 1 ms step, sampled control only)",
    )
    p.add_argument("--rtol", type=scenario_args.positive_float, default=1e-8)
    p.add_argument("--atol", type=scenario_args.positive_float, default=1e-10)
    p.add_argument(
        "--duration",
        type=scenario_args.positive_float,
        default=None,
        metavar="S",
        help="fixed horizon [s] (default: adaptive until settled, at most 1200 s; "
        "an unstable formation is refused unless a horizon is given)",
    )
    scenario_args.add_object_args(p)
    scenario_args.add_actuator_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _matrix(m: np.ndarray) -> list[list[float]]:
    return [[float(x) for x in row] for row in m]


def _refuse_unstable(scenario: Scenario) -> None:
    """An unstable formation never settles: refuse the adaptive horizon (up to 1200 s) for it."""
    T = resultant_map(scenario.r_hat())
    verdict = stability(T, scenario.gains, scenario.params.m, scenario.params.I)
    if not verdict.stable:
        eig = np.array2string(np.real_if_close(verdict.T_eigenvalues, tol=1e3), precision=3)
        raise DegenerateFormationError(
            f"the formation is unstable under the decentralized law (eig(T) = {eig}, "
            "closed-loop poles not all in the left half-plane), so it would never settle; "
            "give --duration to simulate it anyway"
        )


def run(args: argparse.Namespace) -> int:
    try:
        params = scenario_args.object_params(args)
        scenario = Scenario(
            r=scenario_args.points_from_angles(args.angles, params.R),
            controller=args.controller,
            params=params,
            gains=scenario_args.gains(args),
            f_max=args.fmax,
            noise=args.noise,
            seed=args.seed,
            rate=args.rate,
        )
        if scenario.controller == "decentralized" and args.duration is None:
            _refuse_unstable(scenario)
        result = simulate(
            scenario, t_end=args.duration, method=args.method, rtol=args.rtol, atol=args.atol
        )
    except (ValueError, DegenerateFormationError) as exc:
        if args.json:
            print(json.dumps({"error": str(exc)}))
        else:
            print(f"eciton sim: error: {exc}", file=sys.stderr)
        return 2
    out: dict[str, object] = {
        "controller": scenario.controller,
        "N": scenario.N,
        "angles_deg": list(args.angles),
        "rate_hz": args.rate,
        **result.summary(),
    }
    # T maps phi(e) to the resultant the object feels: the gains come from the measured points
    # r_hat, the forces act at the true r (with noise, T differs from what the agents assume).
    r_hat = scenario.r_hat()
    if scenario.controller == "adaptive":  # the T its agents learn; the loop is time-varying
        out["T"] = _matrix(full_jacobian(scenario.r) @ decentralized_gains(r_hat).reshape(-1, 3))
        return _print_or_json(out, scenario, args)
    if scenario.controller == "decentralized":
        T = full_jacobian(scenario.r) @ decentralized_gains(r_hat).reshape(-1, 3)
        if scenario.noise == 0:
            out["T_closed_form"] = _matrix(mirrored_T(r_hat))  # eq. (17)
    else:
        T = full_jacobian(scenario.r) @ centralized_pinv(r_hat)  # = I without noise (eq. 12)
    out["T"] = _matrix(T)
    out.update(stability(T, scenario.gains, params.m, params.I).as_dict())
    if args.rate is not None:  # the loop as the firmware samples it (stability.sampled_loop_map)
        period = 1.0 / args.rate
        sampled = sampled_stability(T, scenario.gains, params.m, params.I, period)
        margin = delay_margin(T, scenario.gains, params.m, params.I, period)
        out["sampled"] = {**sampled.as_dict(), "delay_margin": margin}
    return _print_or_json(out, scenario, args)


def _print_or_json(out: dict[str, object], scenario: Scenario, args: argparse.Namespace) -> int:
    if args.json:
        print(json.dumps(out))
        return 0
    ts = out["settling_time"]
    print(
        f"{scenario.controller} controller, N = {scenario.N} agents at {args.angles} deg, "
        f"{'continuous' if args.rate is None else f'{args.rate:g} Hz sampled'} control"
    )
    print(f"  settling time : {'never (within horizon)' if ts is None else f'{ts:.4f} s'}")
    print(
        f"  converged     : {out['converged']}   final ||e|| = {out['final_error']:.3g} "
        + (
            f"(diverged: stopped at t = {out['horizon']:.2f} s)"
            if out["diverged"]
            else f"after {out['horizon']:.0f} s"
        )
    )
    if scenario.controller == "decentralized":
        print(
            "  T (eq. 15)    : "
            + "\n                  ".join("  ".join(f"{x:+.4f}" for x in row) for row in out["T"])
        )
        print(f"  eig(T)        : {out['eigenvalues']}")
        print(
            f"  stable        : {out['stable']} (paper's condition eig(T) > 0: "
            f"{out['paper_condition']})"
        )
    if "sampled" in out:
        sampled, margin = out["sampled"], out["sampled"]["delay_margin"]
        tolerates = (
            "unstable even without control delay"
            if margin is None
            else f"tolerates a control delay of {1e3 * margin:.1f} ms"
            + (" or more" if margin >= 10 * sampled["period"] else "")
        )
        print(
            f"  sampled       : stable {sampled['stable']} at {args.rate:g} Hz (spectral radius "
            f"{sampled['spectral_radius']:.4f}); {tolerates}"
        )
    return 0
