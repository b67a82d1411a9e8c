"""Offline stability analysis of the decentralized loop: what eq. (18) and the firmware's loop say.

Not firmware: the CLI (`eciton run`'s warnings, `eciton sim`, `eciton paper`), the plant and
the reference simulators share these; the agents never run them. `stability` is the paper's
condition (eq. 18) beside the continuous closed loop linearized at the target;
`sampled_loop_map` / `sampled_stability` / `delay_margin` are the same loop as firmware runs
it: sampled at its rate, held for a period and acting some delay after its sample.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from agent_fw.control_law import Gains


@dataclass(frozen=True)
class StabilityVerdict:
    """What eq. (18) and the linearized closed loop say about a formation."""

    T_eigenvalues: np.ndarray  # 1/2 [N, N +- delta] (complex dtype; real on a circle)
    paper_condition: bool  # every eigenvalue of T real and positive: -N < delta < N
    closed_loop_poles: np.ndarray  # eigenvalues of the linearized closed loop at the target
    stable: bool  # every closed-loop pole strictly in the left half-plane

    def as_dict(self) -> dict[str, object]:
        return {
            "eigenvalues": [_complex_to_json(x) for x in self.T_eigenvalues],
            "paper_condition": self.paper_condition,
            "closed_loop_poles": [_complex_to_json(x) for x in self.closed_loop_poles],
            "stable": self.stable,
        }


def _complex_to_json(x: complex) -> float | list[float]:
    x = complex(x)
    return x.real if abs(x.imag) < 1e-12 else [x.real, x.imag]


def stability(T: np.ndarray, gains: Gains, m: float, I: float) -> StabilityVerdict:
    """Stability verdict for the resultant map T.

    The paper's condition (eigenvalues of T positive) is necessary, not sufficient. The verdict
    also linearizes the closed loop at the target: with M = diag(m, m, I) the deviation q obeys
    M q'' = -T (K_p q + K_d q') (the frame rotation is constant at the target, and a rotation of
    T is a similarity), so the poles are the eigenvalues of [[0, I], [-M^-1 T K_p, -M^-1 T K_d]].
    """
    eig_T = np.linalg.eigvals(T).astype(complex)
    tol = 1e-9 * max(1.0, float(np.abs(eig_T).max()))
    paper_condition = bool(np.all(np.abs(eig_T.imag) < tol) and np.all(eig_T.real > tol))
    Minv_T = np.diag([1.0 / m, 1.0 / m, 1.0 / I]) @ T
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-gains.K_p * Minv_T, -gains.K_d * Minv_T]])
    poles = np.linalg.eigvals(A)
    return StabilityVerdict(
        T_eigenvalues=np.sort_complex(eig_T),
        paper_condition=paper_condition,
        closed_loop_poles=np.sort_complex(poles),
        stable=bool(np.all(poles.real < -1e-12)),
    )


# --- the sampled loop: what a firmware's rate and its control delay do to stability ---------


@dataclass(frozen=True)
class SampledVerdict:
    """The closed loop at the target as the firmware runs it: sampled, held, delayed."""

    period: float  # [s] control period (1 / rate)
    delay: float  # [s] control delay: from the state's sample to its force acting
    spectral_radius: float  # of the map over one period; < 1: disturbances die out
    stable: bool

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def sampled_loop_map(
    T: np.ndarray, gains: Gains, m: float, I: float, period: float, delay: float = 0.0
) -> np.ndarray:
    """The linearized closed loop at the target over one control period, as a matrix.

    The continuous linearization of `stability`, M q'' = -T (K_p q + K_d q'), with the
    controller sampled every `period` and its output held (zero-order hold), acting `delay`
    seconds after its sample: the force computed from the sample at t_j acts on
    [t_j + delay, t_j + delay + period). With delay = d * period + tau (0 <= tau < period), a
    period sees the older held acceleration for tau and the newer one for the rest, so the state
    is z_k = (q_k, q'_k, a_(k-1), ..., a_(k-d-1)) and z_(k+1) = A z_k, with a_j = -G x_j and
    G = [K_p M^-1 T, K_d M^-1 T]. Lockstep is delay 0 (the force tagged k acts on tick k);
    in real time the delay is what `eciton run` reports as control delay.
    """
    if not (np.isfinite(period) and period > 0):
        raise ValueError(f"period must be > 0, got {period!r}")
    if not (np.isfinite(delay) and delay >= 0):
        raise ValueError(f"delay must be >= 0, got {delay!r}")
    h = period
    d = int(delay // h)
    tau = delay - d * h
    eye = np.eye(3)
    Minv_T = np.diag([1.0 / m, 1.0 / m, 1.0 / I]) @ np.asarray(T, dtype=float)
    G = np.hstack([gains.K_p * Minv_T, gains.K_d * Minv_T])  # a = -G x
    # The double integrator over one period, and what a held acceleration adds to it.
    Phi = np.block([[eye, h * eye], [np.zeros((3, 3)), eye]])
    gamma_old = np.vstack([(tau * h - tau * tau / 2) * eye, tau * eye])  # acts for tau
    gamma_new = np.vstack([((h - tau) ** 2 / 2) * eye, (h - tau) * eye])  # then the rest
    n = 6 + 3 * (d + 1)
    A = np.zeros((n, n))

    def past(j: int) -> slice:  # the block of a_(k-1-j) in z_k
        return slice(6 + 3 * j, 9 + 3 * j)

    A[:6, :6] = Phi
    A[:6, past(d)] += gamma_old  # a_(k-d-1)
    if d == 0:
        A[:6, :6] -= gamma_new @ G  # a_k, from this very sample
    else:
        A[:6, past(d - 1)] += gamma_new  # a_(k-d)
    A[past(0), :6] = -G  # a_k becomes the newest past acceleration
    for j in range(1, d + 1):
        A[past(j), past(j - 1)] = eye
    return A


def sampled_stability(
    T: np.ndarray, gains: Gains, m: float, I: float, period: float, delay: float = 0.0
) -> SampledVerdict:
    """Whether the sampled, held and delayed loop at the target is stable (see sampled_loop_map).

    The continuous verdict (`stability`) is the limit of a short period and no delay; a slow
    rate, a large delay or gains that grow with N (T grows with the number of agents) can make
    a formation that `stability` calls stable diverge in the firmware.
    """
    A = sampled_loop_map(T, gains, m, I, period, delay)
    rho = float(np.abs(np.linalg.eigvals(A)).max())
    return SampledVerdict(period, delay, rho, rho < 1.0 - 1e-12)


DELAY_SCAN_STEP = 0.05  # [periods] delay_margin's scan, refined by bisection


def delay_margin(
    T: np.ndarray, gains: Gains, m: float, I: float, period: float, max_periods: float = 10.0
) -> float | None:
    """The control delay [s] at which the sampled loop first loses stability.

    None if it is unstable even without delay; max_periods * period if it is still stable
    there. Scans in steps of DELAY_SCAN_STEP periods, then bisects to 1e-4 of a period.
    """
    if not sampled_stability(T, gains, m, I, period).stable:
        return None
    stable_at = 0.0
    steps = int(round(max_periods / DELAY_SCAN_STEP))
    for k in range(1, steps + 1):
        delay = k * DELAY_SCAN_STEP * period
        if not sampled_stability(T, gains, m, I, period, delay).stable:
            lo, hi = stable_at, delay
            while hi - lo > 1e-4 * period:
                mid = (lo + hi) / 2
                if sampled_stability(T, gains, m, I, period, mid).stable:
                    lo = mid
                else:
                    hi = mid
            return lo
        stable_at = delay
    return max_periods * period
