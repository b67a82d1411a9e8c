"""The paper's control laws as small pure numpy functions.

Faal, Kalat, Onal, "Towards Collective Manipulation Without Inter-Agent Communication".
Everything here is shared: the agent firmware runs the decentralized law (10) on its own
measured attachment point, the plant's reference simulator and the centralized coordinator run
the same functions. Nothing here knows about processes, clocks or the bus.

Conventions (object frame {O}, planar):
- r_i = (r_xi, r_yi): agent i's attachment point relative to the object's centre of mass [m].
- e = (e_x, e_y, e_theta): the object-frame error (eqs. 1-2), e_dot its rate (see plant.model).
- phi(e) = K_p e + K_d e_dot (eq. 7): the desired resultant (F_x, F_y, M_z) on the object.
- f_i = (f_xi, f_yi): the force agent i applies, in the object frame [N].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

# A point closer than this to the centre of mass (or to its virtual agent) makes the local
# Jacobian's pseudoinverse blow up; we refuse it instead of producing huge forces.
MIN_LEVER_ARM = 1e-9


class DegenerateFormationError(ValueError):
    """A formation or attachment point for which the paper's laws are undefined."""


@dataclass(frozen=True)
class Gains:
    """PD gains of the control function phi (eq. 7, Table 1)."""

    K_p: float = 10.0
    K_d: float = 5.0

    def __post_init__(self) -> None:
        for name in ("K_p", "K_d"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise ValueError(f"gain {name} must be finite, got {value!r}")


def as_points(r: object, name: str = "r") -> np.ndarray:
    """Attachment points as an (N, 2) float array; clear errors for bad shapes or values."""
    arr = np.asarray(r, dtype=float)
    if arr.ndim == 1 and arr.shape == (2,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2) (one (x, y) per agent), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite numbers: {arr.tolist()}")
    return arr


def as_vector(v: object, size: int, name: str) -> np.ndarray:
    """A finite float vector of the given size, or a ValueError naming the problem."""
    arr = np.asarray(v, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite numbers: {arr.tolist()}")
    return arr


def phi(e: np.ndarray, e_dot: np.ndarray, gains: Gains) -> np.ndarray:
    """The PD control function phi(e) = K_p e + K_d e_dot (eq. 7): desired (F_x, F_y, M_z)."""
    return gains.K_p * np.asarray(e, dtype=float) + gains.K_d * np.asarray(e_dot, dtype=float)


def full_jacobian(r: object) -> np.ndarray:
    """The full 3 x 2N Jacobian J of eq. (6), mapping stacked agent forces to (F_x, F_y, M_z)."""
    pts = as_points(r)
    n = pts.shape[0]
    J = np.zeros((3, 2 * n))
    J[0, 0::2] = 1.0
    J[1, 1::2] = 1.0
    J[2, 0::2] = -pts[:, 1]
    J[2, 1::2] = pts[:, 0]
    return J


def centralized_pinv(r: object) -> np.ndarray:
    """J+ for the centralized law (eq. 8), with the checks the paper assumes (N >= 2, rank 3)."""
    pts = as_points(r)
    if pts.shape[0] < 2:
        raise DegenerateFormationError(
            f"the centralized law needs at least two agents (eq. 6 is under-actuated for N = 1), "
            f"got N = {pts.shape[0]}"
        )
    J = full_jacobian(pts)
    if np.linalg.matrix_rank(J) < 3:
        raise DegenerateFormationError(
            "the full Jacobian has rank < 3: every agent sits at the same point, so no moment "
            "can be produced independently of the force"
        )
    return np.linalg.pinv(J)


def centralized_forces(r: object, phi_value: np.ndarray) -> np.ndarray:
    """The centralized law f = J+ phi(e) (eq. 8); returns the forces as an (N, 2) array."""
    pts = as_points(r)
    return (centralized_pinv(pts) @ np.asarray(phi_value, dtype=float)).reshape(pts.shape[0], 2)


def mirrored_virtual_agent(r_i: object) -> np.ndarray:
    """The paper's default virtual agent a_i = -r_i (its mirror through the CoM, before eq. 16)."""
    return -as_vector(r_i, 2, "r_i")


def local_jacobian(r_i: object, a_i: object | None = None) -> np.ndarray:
    """Agent i's local 3 x 4 Jacobian J_i of eq. (9), with virtual agent a_i (default -r_i)."""
    r = as_vector(r_i, 2, "r_i")
    a = mirrored_virtual_agent(r) if a_i is None else as_vector(a_i, 2, "a_i")
    return np.array(
        [
            [1.0, 0.0, 1.0, 0.0],
            [0.0, 1.0, 0.0, 1.0],
            [-r[1], r[0], -a[1], a[0]],
        ]
    )


def local_gain(r_i: object, a_i: object | None = None) -> np.ndarray:
    """K_i, rows 1-2 of J_i+ (eq. 14) in closed form; a_i defaults to the mirror -r_i (eq. 16).

    Refuses an agent at the centre of mass (the mirror coincides with it) and a_i = r_i: in both
    cases J_i has rank 2 and the closed form divides by zero.
    """
    r = as_vector(r_i, 2, "r_i")
    if a_i is None and float(np.hypot(r[0], r[1])) < MIN_LEVER_ARM:
        raise DegenerateFormationError(
            f"attachment point r_i = {r.tolist()} is at the centre of mass: an agent there "
            "cannot produce a moment, and its mirrored virtual agent coincides with it"
        )
    a = mirrored_virtual_agent(r) if a_i is None else as_vector(a_i, 2, "a_i")
    ax, ay = a
    rx, ry = r
    Re = (ax - rx) ** 2 + (ay - ry) ** 2  # the paper's fraktur R_i
    if np.sqrt(Re) < MIN_LEVER_ARM:
        raise DegenerateFormationError(
            f"virtual agent a_i = {a.tolist()} coincides with r_i = {r.tolist()}: J_i has rank 2"
        )
    k = np.array(
        [
            [Re + ay**2 - ry**2, -(ax + rx) * (ay - ry), 2.0 * (ay - ry)],
            [-(ax - rx) * (ay + ry), Re + ax**2 - rx**2, -2.0 * (ax - rx)],
        ]
    )
    return k / (2.0 * Re)


def decentralized_force(K_i: np.ndarray, phi_value: np.ndarray) -> np.ndarray:
    """The decentralized law f_i = K_i phi(e) (eq. 10: the agent's own rows of J_i+ phi(e))."""
    return K_i @ phi_value


Rows2x3 = tuple[tuple[float, float, float], tuple[float, float, float]]


def decentralized_force_floats(
    K_rows: Rows2x3, e: Sequence[float], e_dot: Sequence[float], gains: Gains
) -> tuple[float, float]:
    """decentralized_force(K_i, phi(e, e_dot, gains)) for one agent, in plain floats.

    The firmware runs this every control tick: each numpy call costs a microsecond or more of
    overhead, several times that with the caches cold after a process wakes up. ``K_rows`` is
    K_i's two rows as tuples of floats; tests/test_control_law.py checks it against the numpy
    form.
    """
    K_p, K_d = gains.K_p, gains.K_d
    phi_x = K_p * e[0] + K_d * e_dot[0]
    phi_y = K_p * e[1] + K_d * e_dot[1]
    phi_m = K_p * e[2] + K_d * e_dot[2]
    (a, b, c), (d, g, h) = K_rows
    return (a * phi_x + b * phi_y + c * phi_m, d * phi_x + g * phi_y + h * phi_m)


def decentralized_gains(r: object, a: object | None = None) -> np.ndarray:
    """Every agent's K_i stacked as an (N, 2, 3) array (a: (N, 2) virtual agents or None)."""
    pts = as_points(r)
    virt = [None] * pts.shape[0] if a is None else as_points(a, "a")
    if len(virt) != pts.shape[0]:
        raise ValueError(f"a has {len(virt)} rows but r has {pts.shape[0]}")
    return np.stack([local_gain(r_i, a_i) for r_i, a_i in zip(pts, virt, strict=True)])


def resultant_map(r: object, a: object | None = None) -> np.ndarray:
    """T = J [K_1; ...; K_N] (eq. 15): how phi(e) becomes the resultant on the object."""
    pts = as_points(r)
    K = decentralized_gains(pts, a)
    return full_jacobian(pts) @ K.reshape(-1, 3)


def mirrored_T(r: object) -> np.ndarray:
    """T in the closed form of eq. (17), for mirrored virtual agents a_i = -r_i."""
    pts = as_points(r)
    n = pts.shape[0]
    d2 = np.einsum("ij,ij->i", pts, pts)
    if np.any(np.sqrt(d2) < MIN_LEVER_ARM):
        raise DegenerateFormationError("an attachment point is at the centre of mass")
    sx, sy = pts[:, 0].sum(), pts[:, 1].sum()
    return 0.5 * np.array(
        [
            [n, 0.0, -(pts[:, 1] / d2).sum()],
            [0.0, n, (pts[:, 0] / d2).sum()],
            [-sy, sx, n],
        ]
    )


def delta(r: object) -> complex:
    """delta of eq. (19), corrected: the root covers the whole sum.

    delta^2 = sum(r_y/|r|^2) sum(r_y) + sum(r_x/|r|^2) sum(r_x). On a circular object it is
    |sum r_i| / R >= 0; for general shapes delta^2 can be negative, so delta is returned as a
    complex number (purely imaginary then).
    """
    pts = as_points(r)
    d2 = np.einsum("ij,ij->i", pts, pts)
    if np.any(np.sqrt(d2) < MIN_LEVER_ARM):
        raise DegenerateFormationError("an attachment point is at the centre of mass")
    sq = (pts[:, 1] / d2).sum() * pts[:, 1].sum() + (pts[:, 0] / d2).sum() * pts[:, 0].sum()
    return complex(np.sqrt(complex(sq)))


def T_eigenvalues(r: object) -> np.ndarray:
    """Eigenvalues of T for mirrored agents, eq. (18) corrected: 1/2 [N, N + delta, N - delta]."""
    n = as_points(r).shape[0]
    d = delta(r)
    return 0.5 * np.array([n, n + d, n - d], dtype=complex)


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


def saturate(f: np.ndarray, f_max: float | None) -> np.ndarray:
    """Actuator saturation |f_i| <= f_max: clip the norm, keep the direction. Works on (..., 2)."""
    if f_max is None or not np.isfinite(f_max):
        return f
    if f_max < 0:
        raise ValueError(f"f_max must be >= 0, got {f_max}")
    norm = np.linalg.norm(f, axis=-1, keepdims=True)
    scale = np.where(norm > f_max, f_max / np.where(norm > 0, norm, 1.0), 1.0)
    return f * scale


def measured_attachment(r_i: object, noise: float, seed: int, agent_index: int) -> np.ndarray:
    """An agent's boot-time measurement r_hat_i of its own attachment point r_i.

    Gaussian sensor noise of standard deviation `noise` [m] per axis, drawn from a generator
    seeded by (seed, agent_index), so an agent process and the reference simulator that model
    the same agent measure the same r_hat_i.
    """
    r = as_vector(r_i, 2, "r_i")
    if not (np.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite standard deviation >= 0, got {noise!r}")
    if noise == 0:
        return r.copy()
    rng = np.random.default_rng([int(seed), int(agent_index)])
    return r + noise * rng.standard_normal(2)
