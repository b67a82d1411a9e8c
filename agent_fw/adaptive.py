"""The adaptive decentralized law: each agent estimates how the swarm answers its signal.

Why. With the paper's law (10) every agent commands f_i = K_i phi(e), and the resultant on the
object is F = T phi(e) (eq. 15), with T -> (N/2) I as N grows (eq. 17). The closed loop is the
centralized one with its gains multiplied by about N/2: it depends on N, loses delay margin as N
grows, and jumps when agents die or join. No agent may learn N from another.

What each agent sees. Every agent reads the same published state (e, e_dot) and knows the
object's mass m and inertia I. Forces are held constant in the object frame over a control
period h (zero-order hold), so the resultant W_k = (F_x, F_y, M_z) that acted on [t_k, t_k+1)
follows from two successive states (measured_wrench):

    M_z = I (omega_k+1 - omega_k) / h                                          (A1)
    F_xy = (m / h) (R(dtheta / 2) v_k+1 - R(-dtheta / 2) v_k),  dtheta = theta_k+1 - theta_k

with v = -(e_dot_x, e_dot_y), omega = -e_dot_theta (the README's reading of e_dot) and
dtheta = e_theta,k - e_theta,k+1. (A1) is eqs. (3)-(4) integrated over one period in the
rotating frame: R(theta_k)^T (u_k+1 - u_k) = (1/m) int R(theta(s) - theta_k) ds F, with the
integral's rotation taken at the half angle (exact for constant omega, relative error
O((omega h)^2) otherwise).

The law. Every agent feeds the common signal v_k = G_hat^-1 phi(e_k) to its own K_i:

    f_i = sat(K_i v_k),   so   W_k = sum_j J_j K_j v_k = T v_k                  (A2)

and estimates T by recursive least squares on the pairs (v_k, W_k), one 3 x 3 matrix Theta with
a shared 3 x 3 covariance P and forgetting factor lambda = exp(-h / memory):

    k = P v / (lambda + v^T P v),   Theta += (W - Theta v) k^T,   P = (P - k v^T P) / lambda

with Theta's singular values clipped to [g_min, g_max] after each step. Beside it a scalar gain
g_s = sqrt(sum lambda^j |W_j|^2 / sum lambda^j |v_j|^2) (with the prior's weight s0). G_hat is
g_s I until every direction is learned (trace(P) <= p_trust and sigma_min(Theta) > 2 g_min),
Theta after: inverting a half-learned Theta of a far-from-symmetric T can ask for huge forces,
the scalar cannot (|W| is then about |phi|, in T's direction). If G_hat = T the
resultant is W = T T^-1 phi = phi: the centralized response (12), for any N and formation.
Agents with identical data (the same published states, the same starting estimate, neither
saturated) compute the same G_hat, hence the same v_k, so (A2) holds exactly.

Lag candidates and probing (A3). Each lag candidate's cost J_d is RLS's own least-squares
cost (J = lambda J + lambda |r|^2 / (lambda + v^T P v), r the a priori residual), counted from
the first sample after it is learned (trace(P_d) <= p_trust). A candidate competes with its
Theta once learned from more than 3 samples; the first time, also only if J_d <= fit_tol s_ww,d
(at the start a candidate paired with the wrong v fits its first 3 samples exactly). Until one
has, every command carries a probe: v += probe |v| q, with q = P_0 e_j / |P_0 e_j| for the axis
j of lag 0's largest variance (the direction its samples have spanned least), so that three
successive v span R^3. Without it v = G_hat^-1 phi points where phi does, and phi turns only as
the object moves: on an 18-degree arc the scalar phase lasted about 20 ticks and its resultant,
|T v - phi| ~ 1.2 |phi|, cost an RMS of 0.11-0.13 against the centralized response (each tick
without the right resultant costs about 0.005 of it at Table 1 gains).

Reference tracking (A4). Until Theta is learned (about 4 ticks) the resultant is not phi, and
the object falls behind the centralized response; feeding phi alone afterwards leaves that lag
to decay at the centralized loop's own pace (an RMS of about 0.03 on the 18-degree arcs with
the lag candidates 0..5, where the goal is 0.02). Each agent
therefore runs the centralized sampled loop itself, from the first state it saw: the
reference (e_ref, e_dot_ref) moves one period per tick under F = phi(e_ref) held over h, by the
rigid body (eqs. 3-4) in the error coordinates (reference_step, one RK4 step per period), and
the agent asks for

    phi_k + c_k,   c_k = track phi(e_k - e_ref,k) clipped to ||c_k|| <= track_max ||phi_k||

instead of phi_k (phi linear: the deviation from the reference is driven back with (1 + track)
times phi's gains). Every input is the agent's own (the published states, m, I, phi's gains),
so agents that saw the same states hold the same reference and (A2) still holds. The
reference is anchored at the state again where it cannot be owed: after a failsafe or a gap of
more than REFERENCE_GAP periods (a state or two missed move it on by as many periods), and
while the agent's own force is clipped (what a saturated swarm could not do is not made up
for later).

Safety and bounds.
- Start: Theta_0 = g_0 I with g_0 large (default 50, i.e. N up to 100 is no stiffer than the
  centralized loop): the first commands are small at any N. With P_0 = p_0 I large the first
  informative sample already fixes Theta along the direction it excites.
- Freeze (no update, no forgetting) when the sample carries no information: ||phi_k|| <
  phi_min (near the target), the agent's own force was saturated or rate limited, the two
  states are not successive ticks (a lost state, a failsafe in between), or W is not finite.
- Bounds: the singular values of Theta are clipped to [g_min, g_max] after every update, so
  G_hat is always invertible and never asks for more than phi / g_min (50 phi); trace(P) is
  capped at p_max, so a long stretch of one-directional excitation cannot wind the covariance
  up. The bound g_min = 0.02 is also why formations with sigma_min(T) below 2 g_min (two agents
  18 degrees apart: 0.005) keep the scalar gain: 0.001 lets them follow the centralized
  response in the sampled simulation, but in real time an agent whose Theta was fitted to
  mixed delays then asked for 1000 phi, and the wrench it caused spoilt every other agent's
  estimate (tests/test_adaptive.py, the jittered delays).
- Fit guard: Theta is used only while its candidate's cost stays within fit_keep (5 %) of the
  wrench's energy, J_d <= fit_keep s_ww,d; otherwise the scalar gain. In real time agents miss
  and repeat states at their own ticks, their estimates and so their v differ, and W is then
  not T v for any one agent's v: a Theta fitted to that can be far from T, and without the
  guard a real-time run of 32 agents diverged in about one run of three (a few agents'
  inverted Theta asking for hundreds of newtons). The scalar |W| / |v| stays meaningful.

Assumptions, and where it fails.
- The plant's tick period equals the agent's control period h, and the force computed from
  state k acts on [t_k+d, t_k+d+1) for one d in 0..max_lag. Each lag candidate d learns from
  (v_k-d, W_k); the one with the smallest a priori residual is used (AdaptiveBank). Paired with
  the wrong v, Theta is biased by about T (v_k - v_k-d) v_k^+, enough to destabilise large N.
  Delays beyond max_lag are not modelled.
- Other agents' saturation is invisible: while they saturate, W < T v and Theta shrinks
  (commands grow), bounded by g_min. An agent whose own force is clipped uses the scalar gain
  for sat_hold: saturated, its force then points where the fixed law's does.
- Membership changes while the object rests at the target (phi ~ 0) are not seen until the
  next disturbance excites the loop; the estimate then re-converges within about one memory.
- Agents that see different data (jittered real-time ticks, different saturation) hold slightly
  different estimates; the resultant is then sum_j J_j K_j G_j^-1 phi, near phi when every
  G_j is near T.
- Directions of v that are never excited keep the prior g_0 there: the loop is slow (never
  stiff) in them.
- The reference is the undelayed centralized loop from the state the agent first saw: an agent
  that joins a moving swarm, or a delay of d periods, makes it differ from the centralized run
  it is compared with. The tracking term then pulls toward it with at most track_max ||phi||.
  A disturbance (a push, a stuck object) is driven back to the reference as well, not only
  answered from where it left the object: up to (1 + track_max) times the centralized force.

Everything here works on arrays with leading batch axes (one agent, N agents, B formations):
the firmware, the reference simulator and the batched engine call the same functions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

REFERENCE_GAP = 10  # [periods] a longer gap between states re-anchors the reference (A4)


@dataclass(frozen=True)
class AdaptiveParams:
    """The estimator's constants (see the module docstring for each symbol)."""

    g0: float = 50.0  # starting scalar gain: Theta_0 = g0 I (conservative: large)
    p0: float = 1e4  # starting covariance P_0 = p0 I
    memory: float = 0.5  # [s] forgetting time constant: lambda = exp(-h / memory)
    g_min: float = 0.02  # lower bound on Theta's singular values and on the scalar gain
    g_max: float = 200.0  # upper bound on Theta's singular values
    phi_min: float = 1e-2  # [N] below this ||phi|| a sample is not used
    p_max: float = 3e4  # cap on trace(P)
    p_trust: float = 1e3  # the full matrix is used once trace(P) <= p_trust
    s0: float = 1e-4  # weight of the prior g0 in the scalar estimate
    max_lag: int = 5  # lag candidates 0..max_lag [ticks], each with its own estimate
    sat_hold: float = 0.2  # [s] after its own saturation an agent uses the scalar gain
    probe: float = 0.5  # probing term |q| / |v| until a candidate is learned (0: no probing)
    fit_tol: float = 1e-3  # first use of Theta: its cost <= fit_tol of the wrench's energy
    fit_keep: float = 0.05  # Theta is used while its cost <= fit_keep of the wrench's energy
    track: float = 2.0  # reference tracking (A4): the command adds track * phi(e - e_ref)
    track_max: float = 1.0  # the tracking term's norm is at most track_max * ||phi||

    def __post_init__(self) -> None:
        names = ("g0", "p0", "memory", "g_min", "g_max", "phi_min", "p_max", "p_trust", "s0")
        names = (*names, "fit_tol", "fit_keep", "track_max")
        for name in (*names, "sat_hold"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"adaptive {name} must be a positive finite number, got {value!r}")
        if not (isinstance(self.probe, int | float) and 0.0 <= self.probe <= 1.0):
            raise ValueError(f"adaptive probe must be a number in [0, 1], got {self.probe!r}")
        if not self.g_min <= self.g0 <= self.g_max:
            raise ValueError(
                f"adaptive g0 must lie in [g_min, g_max] = [{self.g_min}, {self.g_max}], "
                f"got {self.g0}"
            )
        if not (math.isfinite(self.track) and self.track >= 0):
            raise ValueError(f"adaptive track must be a finite number >= 0, got {self.track!r}")
        lag = self.max_lag
        if isinstance(lag, bool) or not isinstance(lag, int) or not 0 <= lag <= 10:
            raise ValueError(f"adaptive max_lag must be an int in [0, 10], got {lag!r}")

    def forgetting(self, h: float) -> float:
        """lambda = exp(-h / memory) for control period h."""
        return math.exp(-h / self.memory)

    def hold_ticks(self, h: float) -> int:
        """sat_hold in control periods h (at least one)."""
        return max(1, round(self.sat_hold / h))


def measured_wrench(
    e0: np.ndarray,
    e_dot0: np.ndarray,
    e1: np.ndarray,
    e_dot1: np.ndarray,
    h: float,
    m: float,
    I: float,
) -> np.ndarray:
    """The object-frame resultant (F_x, F_y, M_z) held over one period h, eq. (A1).

    From two successive published states (e, e_dot) (arrays (..., 3)), the period h and the
    object's mass m and inertia I. Frame: the object frame at the first state.
    """
    e0, e_dot0 = np.asarray(e0, dtype=float), np.asarray(e_dot0, dtype=float)
    e1, e_dot1 = np.asarray(e1, dtype=float), np.asarray(e_dot1, dtype=float)
    half = 0.5 * (e0[..., 2] - e1[..., 2])  # dtheta / 2 (e_theta = theta_d - theta)
    c, s = np.cos(half), np.sin(half)
    vx0, vy0 = -e_dot0[..., 0], -e_dot0[..., 1]
    vx1, vy1 = -e_dot1[..., 0], -e_dot1[..., 1]
    # R(dtheta/2) v1 - R(-dtheta/2) v0
    dx = (c * vx1 - s * vy1) - (c * vx0 + s * vy0)
    dy = (s * vx1 + c * vy1) - (-s * vx0 + c * vy0)
    dw = e_dot0[..., 2] - e_dot1[..., 2]  # omega1 - omega0
    return np.stack([m * dx / h, m * dy / h, I * dw / h], axis=-1)


def _error_rates(
    e: np.ndarray, u: np.ndarray, F: np.ndarray, m: float, I: float
) -> tuple[np.ndarray, np.ndarray]:
    """d/dt of the object-frame error e and of the body velocity u = (v_x, v_y, omega) under
    the resultant F held in the object frame (eqs. 3-4 written in the error coordinates)."""
    ex, ey = e[..., 0], e[..., 1]
    vx, vy, w = u[..., 0], u[..., 1], u[..., 2]
    de = np.stack([w * ey - vx, -w * ex - vy, -w], axis=-1)
    du = np.stack([F[..., 0] / m + w * vy, F[..., 1] / m - w * vx, F[..., 2] / I], axis=-1)
    return de, du


def reference_step(
    e: np.ndarray,
    e_dot: np.ndarray,
    h: float,
    m: float,
    I: float,
    K_p: float | np.ndarray,
    K_d: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The centralized sampled loop's next state (e, e_dot) after one control period h, eq. (A4).

    F = phi(e) = K_p e + K_d e_dot held over h in the object frame, one RK4 step of the rigid
    body (eqs. 3-4) in the error coordinates: e_xy' = omega (e_y, -e_x) - v, e_theta' = -omega,
    v' = F_xy / m + omega (v_y, -v_x), omega' = M_z / I, with (v, omega) = -e_dot. Batched over
    leading axes. One step per period: its local error is O(h^5) (about 1e-8 of the state at
    100 Hz and Table 1 gains, far below what tracking corrects)."""
    e = np.asarray(e, dtype=float)
    u = -np.asarray(e_dot, dtype=float)
    F = K_p * e - K_d * u  # phi(e), with e_dot = -u
    a1, b1 = _error_rates(e, u, F, m, I)
    a2, b2 = _error_rates(e + 0.5 * h * a1, u + 0.5 * h * b1, F, m, I)
    a3, b3 = _error_rates(e + 0.5 * h * a2, u + 0.5 * h * b2, F, m, I)
    a4, b4 = _error_rates(e + h * a3, u + h * b3, F, m, I)
    e_next = e + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    u_next = u + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
    return e_next, -u_next


def reference_step_floats(
    e: Sequence[float],
    e_dot: Sequence[float],
    h: float,
    m: float,
    I: float,
    K_p: float,
    K_d: float,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """reference_step() for one agent in plain floats: the same equations.

    A twin for speed (one RK4 step is four evaluations, where numpy's per-call overhead on
    three numbers dominates a firmware tick); tests/test_adaptive.py checks the two agree."""
    Fx = K_p * e[0] + K_d * e_dot[0]
    Fy = K_p * e[1] + K_d * e_dot[1]
    Mz = K_p * e[2] + K_d * e_dot[2]

    def rates(s: tuple[float, ...]) -> tuple[float, ...]:
        ex, ey, _, vx, vy, w = s
        return (w * ey - vx, -w * ex - vy, -w, Fx / m + w * vy, Fy / m - w * vx, Mz / I)

    s0 = (e[0], e[1], e[2], -e_dot[0], -e_dot[1], -e_dot[2])
    k1 = rates(s0)
    k2 = rates(tuple(a + 0.5 * h * b for a, b in zip(s0, k1, strict=True)))
    k3 = rates(tuple(a + 0.5 * h * b for a, b in zip(s0, k2, strict=True)))
    k4 = rates(tuple(a + h * b for a, b in zip(s0, k3, strict=True)))
    s1 = [
        a + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        for a, b1, b2, b3, b4 in zip(s0, k1, k2, k3, k4, strict=True)
    ]
    return (s1[0], s1[1], s1[2]), (-s1[3], -s1[4], -s1[5])


def tracking_term(
    phi_value: np.ndarray,
    e_dev: np.ndarray,
    e_dot_dev: np.ndarray,
    K_p: float | np.ndarray,
    K_d: float | np.ndarray,
    params: AdaptiveParams,
) -> np.ndarray:
    """track * phi(e - e_ref) with its norm clipped to track_max * ||phi(e)||, eq. (A4).

    e_dev, e_dot_dev: the state's deviation from the reference. The clip keeps the command
    within (1 + track_max) of the one without tracking, whatever the deviation."""
    term = params.track * (K_p * e_dev + K_d * e_dot_dev)
    size = np.linalg.norm(term, axis=-1, keepdims=True)
    limit = params.track_max * np.linalg.norm(phi_value, axis=-1, keepdims=True)
    return term * np.where(size > limit, limit / np.where(size > 0, size, 1.0), 1.0)


@dataclass
class Estimate:
    """The estimator's state, with leading batch axes: Theta, P and the scalar sums.

    In the law the last batch axis is the lag candidate d = 0..max_lag (AdaptiveBank)."""

    theta: np.ndarray  # (..., 3, 3) the estimate of T
    P: np.ndarray  # (..., 3, 3) its covariance
    s_vv: np.ndarray  # (...) forgetting sum of v.v (with the prior's weight s0)
    s_ww: np.ndarray  # (...) forgetting sum of W.W (with the prior's g0^2 s0)
    s_rr: np.ndarray  # (...) the least-squares cost of the fit, forgetting (rls_update)

    @property
    def g_scalar(self) -> np.ndarray:
        """The scalar estimate g_s = sqrt(s_ww / s_vv): how much |W| answers |v|.

        A gain norm, not a projection: it is positive for any invertible T (v.T v is not, for
        a lopsided formation's far-from-symmetric T), and v = phi / g_s makes |W| about |phi|.
        """
        return np.sqrt(self.s_ww / self.s_vv)


def initial_estimate(params: AdaptiveParams, batch: tuple[int, ...] = ()) -> Estimate:
    """Theta_0 = g0 I, P_0 = p0 I, g_s = g0 (prior weight s0), with leading axes ``batch``."""
    eye = np.broadcast_to(np.eye(3), (*batch, 3, 3))
    return Estimate(
        theta=params.g0 * eye.copy(),
        P=params.p0 * eye.copy(),
        s_vv=np.full(batch, params.s0),
        s_ww=np.full(batch, params.g0**2 * params.s0),
        s_rr=np.zeros(batch),
    )


def clip_singular_values(theta: np.ndarray, g_min: float, g_max: float) -> np.ndarray:
    """Theta with its singular values clipped to [g_min, g_max] (directions kept)."""
    u, s, vt = np.linalg.svd(theta)
    return (u * np.clip(s, g_min, g_max)[..., None, :]) @ vt


def rls_update(
    est: Estimate,
    v: np.ndarray,
    W: np.ndarray,
    use: np.ndarray | bool,
    lam: float,
    params: AdaptiveParams,
) -> Estimate:
    """One RLS step on (v, W) where ``use`` holds; elsewhere the estimate is kept as it is.

    Shapes: v, W (..., 3); use (...) bool, broadcast to the estimate's batch.
    s_rr is the fit's least-squares cost, by the exact recursion of RLS's cost
    J_k = lambda J_k-1 + lambda |r|^2 / (lambda + v^T P v) (r the a priori residual), counted
    from the first sample after Theta is learned (trace(P) <= p_trust): a lag candidate paired
    with the wrong v pays once its samples outnumber Theta's 3 columns, the right one only the
    measurement's error.
    """
    use = np.broadcast_to(np.asarray(use, dtype=bool), est.s_vv.shape)
    if not np.any(use):
        return est
    W = np.where(use[..., None], W, 0.0)
    v = np.where(use[..., None], v, 0.0)
    theta, P = est.theta, est.P
    Pv = (P @ v[..., None])[..., 0]
    denom = lam + np.sum(v * Pv, axis=-1)
    k = Pv / denom[..., None]
    resid = W - (theta @ v[..., None])[..., 0]
    theta_new = theta + resid[..., :, None] * k[..., None, :]
    P_new = (P - k[..., :, None] * Pv[..., None, :]) / lam
    P_new = 0.5 * (P_new + np.swapaxes(P_new, -1, -2))
    tr = np.trace(P_new, axis1=-2, axis2=-1)
    P_new = P_new * np.minimum(1.0, params.p_max / tr)[..., None, None]
    theta_new = clip_singular_values(theta_new, params.g_min, params.g_max)
    s_vv = lam * est.s_vv + np.sum(v * v, axis=-1)
    s_ww = lam * est.s_ww + np.sum(W * W, axis=-1)
    # The cost counts from the sample after Theta is learned: before, the prior's shrinkage
    # (the residual of g0 I on the first samples) would dominate it.
    counted = np.trace(P, axis1=-2, axis2=-1) <= params.p_trust
    s_rr = lam * est.s_rr + np.where(counted, lam * np.sum(resid * resid, axis=-1) / denom, 0.0)
    ok = (
        use
        & np.all(np.isfinite(theta_new), axis=(-2, -1))
        & np.all(np.isfinite(P_new), axis=(-2, -1))
    )
    ok &= np.isfinite(s_ww) & np.isfinite(s_rr)
    return Estimate(
        theta=np.where(ok[..., None, None], theta_new, theta),
        P=np.where(ok[..., None, None], P_new, P),
        s_vv=np.where(ok, s_vv, est.s_vv),
        s_ww=np.where(ok, s_ww, est.s_ww),
        s_rr=np.where(ok, s_rr, est.s_rr),
    )


def informative(phi_value: np.ndarray, W: np.ndarray, params: AdaptiveParams) -> np.ndarray:
    """Whether a sample is worth an update: ||phi|| >= phi_min and W finite (the dead zone)."""
    return (np.linalg.norm(phi_value, axis=-1) >= params.phi_min) & np.all(np.isfinite(W), axis=-1)


def trusted(est: Estimate, params: AdaptiveParams) -> np.ndarray:
    """Whether Theta may be inverted: every direction learned (trace(P) <= p_trust) and its
    smallest singular value clear of the bound g_min (a clipped Theta is no longer T's)."""
    learned = np.trace(est.P, axis1=-2, axis2=-1) <= params.p_trust
    s_min = np.linalg.svd(est.theta, compute_uv=False)[..., -1]
    return learned & (s_min > 2.0 * params.g_min)


def gain_matrix(
    est: Estimate, params: AdaptiveParams, held: np.ndarray | bool = False
) -> np.ndarray:
    """G_hat: Theta once trusted and not ``held``, otherwise g_s I (clipped to [g_min, g_max])."""
    g = np.clip(est.g_scalar, params.g_min, params.g_max)
    scalar = g[..., None, None] * np.eye(3)
    use_theta = trusted(est, params) & ~np.asarray(held, dtype=bool)
    return np.where(use_theta[..., None, None], est.theta, scalar)


def select_lag(est: Estimate, ready: np.ndarray | None = None) -> Estimate:
    """The lag candidate (last batch axis) whose a priori residual sum is smallest, per agent.

    Only candidates ``ready`` (updated at least once: a candidate not yet updated has no
    residual to compare) compete; ties, and the start, go to the smallest lag."""
    s_rr = est.s_rr if ready is None else np.where(ready, est.s_rr, np.inf)
    d = np.argmin(s_rr, axis=-1)
    if d.ndim == 0:  # one agent (the firmware): plain indexing, the same values
        return Estimate(est.theta[d], est.P[d], est.s_vv[d], est.s_ww[d], est.s_rr[d])

    def take(a: np.ndarray, tail: int) -> np.ndarray:
        axis = a.ndim - 1 - tail
        idx = d.reshape(d.shape + (1,) * (1 + tail))
        return np.take_along_axis(a, idx, axis=axis).squeeze(axis=axis)

    return Estimate(
        take(est.theta, 2), take(est.P, 2), take(est.s_vv, 0), take(est.s_ww, 0), take(est.s_rr, 0)
    )


def probe_direction(P: np.ndarray) -> np.ndarray:
    """The unit direction least excited so far: P e_j / |P e_j| for the axis j of the largest
    variance P_jj (ties to the smaller j). A deterministic function of P with no sign to choose;
    P e_j lies in the subspace the samples have not spanned (scaled there by p0)."""
    j = np.argmax(np.diagonal(P, axis1=-2, axis2=-1), axis=-1)
    col = np.take_along_axis(P, j[..., None, None], axis=-1)[..., 0]  # P e_j (P symmetric)
    return col / np.linalg.norm(col, axis=-1, keepdims=True)


def signal(G: np.ndarray, phi_value: np.ndarray) -> np.ndarray:
    """v = G_hat^-1 phi (G_hat is kept invertible by its singular-value bounds)."""
    return np.linalg.solve(G, phi_value[..., None])[..., 0]


class AdaptiveBank:
    """The law's estimators with leading shape ``batch`` (one agent: (), N agents, B by N).

    Each agent keeps one estimate per lag candidate d = 0..max_lag (the ticks between the
    state a force is computed from and the period it acts on), each updated from the pairs
    (v_k-d, W_k), and commands from the candidate that predicts W best (select_lag): in
    lockstep that is d = 0, in real time (the plant applies a force from state k from tick
    k + 1) d = 1, with no configuration. After its own saturation (or rate limit) an agent
    uses the scalar gain for sat_hold: saturated, the scalar law's forces point as the fixed
    law's do, whatever a stale Theta says.

    Calls per control tick: ``observe(seq, e, e_dot)`` (learn from the previous state and this
    one when they are successive ticks), ``command(seq, phi)`` -> v, ``mark_saturated(seq,
    mask)``; ``step`` does the first two for the simulators, whose calls are successive ticks.
    Deterministic: agents given the same calls hold the same estimate, so a lockstep run over
    the bus equals the reference simulator.
    """

    def __init__(
        self,
        params: AdaptiveParams,
        period: float,
        m: float | np.ndarray,
        I: float | np.ndarray,
        batch: tuple[int, ...] = (),
        *,
        K_p: float | np.ndarray,
        K_d: float | np.ndarray,
    ) -> None:
        self.params = params
        self.period = period
        self.m, self.I = m, I
        self.K_p, self.K_d = K_p, K_d  # phi's gains (arrays: broadcast to (*batch, 1))
        self.lam = params.forgetting(period)
        self.batch = batch
        self.lags = params.max_lag + 1
        self.estimate = initial_estimate(params, (*batch, self.lags))
        self._prev: tuple[int, np.ndarray, np.ndarray] | None = None  # (seq, e, e_dot)
        self._history: dict[int, list[np.ndarray]] = {}  # seq -> [phi, v, saturated]
        self._hold_until = np.full(batch, -1, dtype=np.int64)  # scalar gain while seq < this
        self._seq = 0  # step()'s tick counter
        self.updates = np.zeros((*batch, self.lags), dtype=int)
        self._locked = np.zeros(batch, dtype=bool)  # a candidate has passed fit_tol
        self.reference: tuple[np.ndarray, np.ndarray] | None = None  # (e_ref, e_dot_ref) (A4)

    def reset_link(self) -> None:
        """Forget the last state and commands (after a failsafe): the next pair spans a gap, and
        the reference starts again from the next state."""
        self._prev = None
        self._history.clear()
        self.reference = None

    def observe(self, seq: int, e: np.ndarray, e_dot: np.ndarray) -> None:
        """Update every lag candidate from (previous state, this one) where informative."""
        e = np.asarray(e, dtype=float)
        e_dot = np.asarray(e_dot, dtype=float)
        prev = self._prev
        if prev is not None and seq == prev[0] + 1:
            W = measured_wrench(prev[1], prev[2], e, e_dot, self.period, self.m, self.I)
            W = np.broadcast_to(W, (*self.batch, 3))
            v = np.zeros((*self.batch, self.lags, 3))
            phis = np.zeros((*self.batch, self.lags, 3))
            clipped = np.zeros((*self.batch, self.lags), dtype=bool)
            paired_lags = np.zeros(self.lags, dtype=bool)
            for d in range(self.lags):
                paired = self._history.get(prev[0] - d)
                if paired is None:
                    continue
                phi_k, v_k, saturated = paired
                v[..., d, :], phis[..., d, :], clipped[..., d] = v_k, phi_k, saturated
                paired_lags[d] = True
            use = informative(phis, W[..., None, :], self.params) & ~clipped & paired_lags
            self.estimate = rls_update(
                self.estimate, v, W[..., None, :], use, self.lam, self.params
            )
            self.updates += use
        if prev is None or seq != prev[0]:
            self._prev = (seq, e, e_dot)
            self._advance_reference(0 if prev is None else seq - prev[0], e, e_dot)

    def _advance_reference(self, periods: int, e: np.ndarray, e_dot: np.ndarray) -> None:
        """The reference ``periods`` periods on (A4: a state or two missed in real time are
        periods the reference lived through), or anchored at the state: the first, after a
        failsafe (reset_link), after more than REFERENCE_GAP periods without a state."""
        if self.reference is not None and 1 <= periods <= REFERENCE_GAP:
            e_ref, e_dot_ref = self.reference
            args = (self.period, self.m, self.I, self.K_p, self.K_d)
            for _ in range(periods):
                if self.batch == ():  # one agent (the firmware): the plain-float twin
                    a, b = reference_step_floats(e_ref.tolist(), e_dot_ref.tolist(), *args)
                    e_ref, e_dot_ref = np.array(a), np.array(b)
                else:
                    e_ref, e_dot_ref = reference_step(e_ref, e_dot_ref, *args)
            self.reference = (e_ref, e_dot_ref)
        else:
            shape = (*self.batch, 3)
            e_ref, e_dot_ref = np.broadcast_to(e, shape), np.broadcast_to(e_dot, shape)
            self.reference = (e_ref.copy(), e_dot_ref.copy())

    def command(self, seq: int, phi_value: np.ndarray) -> np.ndarray:
        """v = G_hat^-1 phi for state seq, remembered for the updates it will be paired with."""
        phi_b = np.broadcast_to(np.asarray(phi_value, dtype=float), (*self.batch, 3))
        params = self.params
        ready = self.updates > 0
        # A candidate competes with Theta once it is learned (trace(P) <= p_trust) from more
        # samples than Theta has columns, so that its cost says how well it fits; before any
        # is, the candidates with a sample compete with their scalar gains.
        est = self.estimate
        learned = np.trace(est.P, axis1=-2, axis2=-1) <= params.p_trust
        eligible = learned & (self.updates > 3)
        # The first time, also consistent (cost <= fit_tol of the wrench's energy): at the
        # start a candidate paired with the wrong v fits its first samples exactly.
        first = eligible & (est.s_rr <= params.fit_tol * est.s_ww)
        self._locked |= np.any(first, axis=-1)
        eligible &= self._locked[..., None] | first
        # And while it fits (cost <= fit_keep of the wrench's energy): in real time agents see
        # different states and commands, W is no longer T v for any one agent's v, and a
        # Theta fitted to such data can be far from T; the scalar gain stays near |W| / |v|.
        eligible &= est.s_rr <= params.fit_keep * est.s_ww
        any_eligible = np.any(eligible, axis=-1)
        competing = np.where(any_eligible[..., None], eligible, ready)
        held = seq < self._hold_until
        if params.track > 0 and self._prev is not None and self.reference is not None:
            phi_b = phi_b + self._tracking(phi_b, held)
        G = gain_matrix(select_lag(self.estimate, competing), params, held | ~any_eligible)
        # The prior g0 I until every candidate has a sample: a delayed plant first shows W = 0,
        # which the lag-0 candidate would read as T = 0 (the largest commands).
        G = np.where(np.all(ready, axis=-1)[..., None, None], G, params.g0 * np.eye(3))
        v = signal(G, phi_b)
        if params.probe > 0:
            # Probing (A3): until a candidate is learned, add |v| probe along the direction
            # lag 0's samples have spanned least, so that three successive v span R^3 and every
            # candidate (the same v, shifted) learns Theta within three samples of its own. Not
            # while held: a saturated sample teaches nothing.
            q = probe_direction(self.estimate.P[..., 0, :, :])
            size = params.probe * np.linalg.norm(v, axis=-1, keepdims=True)
            probing = ~np.any(learned & (self.updates > 3), axis=-1) & ~held
            v = v + np.where(probing[..., None], size * q, 0.0)
        old = self._history.get(seq)
        saturated = old[2] if old is not None else np.zeros(self.batch, dtype=bool)
        self._history[seq] = [phi_b, v, saturated]
        for s in [s for s in self._history if s < seq - self.params.max_lag]:
            del self._history[s]
        return v

    def _tracking(self, phi_value: np.ndarray, held: np.ndarray) -> np.ndarray:
        """The tracking term for the current state and its phi. Where held (own saturation) the
        reference is re-anchored at the state first: what a saturated swarm lost is not owed."""
        assert self._prev is not None and self.reference is not None
        _, e, e_dot = self._prev
        e_ref, e_dot_ref = self.reference
        if np.any(held):
            here = np.broadcast_to(np.asarray(held, dtype=bool), self.batch)[..., None]
            e_ref = np.where(here, np.broadcast_to(e, e_ref.shape), e_ref)
            e_dot_ref = np.where(here, np.broadcast_to(e_dot, e_dot_ref.shape), e_dot_ref)
            self.reference = (e_ref, e_dot_ref)
        K_p, K_d = self.K_p, self.K_d
        return tracking_term(phi_value, e - e_ref, e_dot - e_dot_ref, K_p, K_d, self.params)

    def mark_saturated(self, seq: int, saturated: np.ndarray | bool = True) -> None:
        """Which of the commands from state seq were clipped: not learned from, and the scalar
        gain for the next sat_hold."""
        sat = np.broadcast_to(np.asarray(saturated, dtype=bool), self.batch)
        entry = self._history.get(seq)
        if entry is not None:
            entry[2] = entry[2] | sat
        until = seq + 1 + self.params.hold_ticks(self.period)
        self._hold_until = np.where(sat, np.maximum(self._hold_until, until), self._hold_until)

    def step(self, e: np.ndarray, e_dot: np.ndarray, phi_value: np.ndarray) -> np.ndarray:
        """The next tick (the simulators' form): observe this state, return v."""
        self._seq += 1
        self.observe(self._seq, e, e_dot)
        return self.command(self._seq, phi_value)

    def mark_step_saturated(self, saturated: np.ndarray) -> None:
        """mark_saturated for the latest step."""
        self.mark_saturated(self._seq, saturated)
