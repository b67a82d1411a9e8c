"""Batched closed-loop integration: many formations integrated at once, vectorized over the batch.

The paper's sweeps (Figs. 5-7) are hundreds of small closed loops; integrating them one at a
time with solve_ivp is dominated by Python overhead per right-hand-side call. This engine
integrates B closed loops together: every array carries a leading batch axis and the whole batch
advances one Runge-Kutta attempt per loop iteration, each member with its own step size.

The method is scipy's RK45 (Dormand-Prince 5(4), the paper's integrator), vectorized: the same
tableau, the same RMS error norm, the same step-size controller (safety 0.9, factors 0.2..10,
no growth right after a rejection), the same initial-step selection and the same quartic dense
output. So with the same tolerances it takes the same steps as plant.reference.simulate, up to
rounding.

What is the same as plant.reference.simulate (continuous control only):
- the closed loop: forces from the measured points r_hat (seeded noise), applied at the true
  r_i, saturated per agent at f_max; with no saturation the resultant is F = T phi(e), with
  T = J(r) [K_1; ...; K_N] (eq. 15) for the decentralized law (10) and J(r) J+(r_hat) for the
  centralized law (8), which is how the batch evaluates it;
- the adaptive horizon: chunks of 20 s, then doubling (restarting the step-size selection, as a
  fresh solve_ivp does), until |(e, e_dot)| <= SETTLE_THRESHOLD * 1e-3 or max_horizon;
- the settling time: the first time after which ||e|| <= 0.01 holds to the end of the horizon,
  found on the dense output (every step that ends in the band but comes near its edge is
  sub-sampled at 9 points, and the last exit is refined by bisection to float resolution).

Formations of different N share a batch: per-agent arrays are padded with zero-gain dummy
agents, which apply no force.

Sampled control (the firmware's rate, and the adaptive law, which exists only sampled) is
plant.batched_sampled.simulate_sampled_batch: the same batch layout with the plant's RK4 and
forces held over each control period.

One module over 400 lines for a reason: it is one vectorised integrator (the batch's closed
loop, its RK45 steps, horizon and settling-time search share the same batch arrays).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import numpy as np
from scipy.integrate import RK45

from agent_fw.control_law import (
    centralized_pinv,
    decentralized_gains,
    full_jacobian,
    saturate,
)
from plant.model import (
    STATE_SIZE,
    ObjectParams,
    dynamics,
    initial_state,
    object_error,
    object_error_rate,
    resultant,
)
from plant.reference import SETTLE_THRESHOLD, Scenario

log = logging.getLogger(__name__)

FIRST_CHUNK = 20.0  # [s] first chunk of the adaptive horizon (as plant.reference.simulate)
STOP_TOL = SETTLE_THRESHOLD * 1e-3  # |(e, e_dot)| below which ||e|| cannot leave the band

# scipy's RungeKutta step-size controller constants.
_SAFETY = 0.9
_MIN_FACTOR = 0.2
_MAX_FACTOR = 10.0
_ERROR_EXPONENT = -1.0 / 5.0  # -1 / (error estimator order 4 + 1)
_N_SUB = 9  # sub-samples per step when looking for excursions out of the band
_BISECTIONS = 60  # halvings of a sub-interval (h / 8): far below float resolution of t


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


# The Dormand-Prince tableau and its dense-output matrix, read from scipy's RK45 so that both
# engines use one definition of the method.
_A = _readonly(RK45.A)  # (6, 6)
_B = _readonly(RK45.B)  # (6,)
_E = _readonly(RK45.E)  # (7,)
_P = _readonly(RK45.P)  # (7, 4)
_SUB_X = _readonly(np.linspace(0.0, 1.0, _N_SUB))  # sub-sample points, in units of the step


@dataclass
class BatchResult:
    """One member of a batch: what plant.reference.SimResult reports, on a requested grid."""

    scenario: Scenario
    t: np.ndarray  # (K,) the requested time grid [s] (empty if none was requested)
    y: np.ndarray  # (K, 6) states on the grid; NaN where the grid is past the horizon
    error_norm: np.ndarray  # (K,) ||e|| on the grid
    settling_time: float | None  # first time after which ||e|| <= 0.01 to the end; None if not
    converged: bool  # settled and the state reached the target to 1e-3 of the band
    final_error: float  # ||e|| at the end of the horizon
    horizon: float  # [s] how long was integrated
    final_state: np.ndarray  # (6,) the state at the horizon
    n_steps: int  # accepted integrator steps
    n_rejected: int  # rejected integrator attempts

    def summary(self) -> dict[str, object]:
        return {
            "settling_time": self.settling_time,
            "converged": self.converged,
            "final_error": self.final_error,
            "horizon": self.horizon,
        }


@dataclass(frozen=True)
class _ClosedLoop:
    """The closed loops of a group of members sharing m and I: y (B, 6) -> dy/dt (B, 6).

    phi(e) = K_p e + K_d e_dot (eq. 7) with each member's own gains (control_law.phi takes one
    scalar Gains, so the batch applies the formula with (B, 1) gain columns). Without saturation
    the resultant is F = T phi(e) (eqs. 8, 15); with it, every agent's force f_i = G_i phi(e)
    (G_i = K_i of eq. 16, or agent i's rows of J+ of eq. 8) is clipped to f_max and the
    resultant is taken at the true attachment points.
    """

    params: ObjectParams
    K_p: np.ndarray  # (B, 1)
    K_d: np.ndarray  # (B, 1)
    target: np.ndarray  # (B, 3)
    T: np.ndarray  # (B, 3, 3)
    G: np.ndarray | None  # (B, n_max, 2, 3) per-agent gains, zero for padding agents
    r: np.ndarray | None  # (B, n_max, 2) true attachment points, zero for padding agents
    f_max: np.ndarray | None  # (B, 1, 1) per-agent force limit of each member

    def take(self, rows: np.ndarray) -> _ClosedLoop:
        """The same closed loops restricted to some members (index or boolean array)."""

        per_agent = (None, None, None) if self.G is None else (self.G, self.r, self.f_max)
        return _ClosedLoop(
            self.params,
            self.K_p[rows],
            self.K_d[rows],
            self.target[rows],
            self.T[rows],
            *(None if a is None else a[rows] for a in per_agent),
        )

    def __call__(self, y: np.ndarray) -> np.ndarray:
        p = self.K_p * object_error(y, self.target) + self.K_d * object_error_rate(y)
        if self.G is None:
            F = np.matmul(self.T, p[:, :, None])[:, :, 0]
        else:
            f = np.matmul(self.G, p[:, None, :, None])[..., 0]
            # saturate() takes one scalar limit; the clip is positively homogeneous, so
            # L * saturate(f / L, 1) applies each member's own limit L.
            f = self.f_max * saturate(f / self.f_max, 1.0)
            F = resultant(f, self.r)
        return dynamics(y, F, self.params)


def _gain_rows(scenario: Scenario) -> np.ndarray:
    """(N, 2, 3): agent i's map from phi(e) to its force f_i, built from the measured r_hat."""
    r_hat = scenario.r_hat()
    if scenario.controller == "decentralized":
        return decentralized_gains(r_hat)  # K_i (eq. 16)
    return centralized_pinv(r_hat).reshape(scenario.N, 2, 3)  # rows of J+ (eq. 8)


def _closed_loop(members: Sequence[Scenario], saturating: bool) -> _ClosedLoop:
    first = members[0]
    gains = [_gain_rows(s) for s in members]
    K_p = np.array([[s.gains.K_p] for s in members], dtype=float)
    K_d = np.array([[s.gains.K_d] for s in members], dtype=float)
    T = np.stack(
        [full_jacobian(s.r) @ g.reshape(-1, 3) for s, g in zip(members, gains, strict=True)]
    )
    target = np.array([s.params.target for s in members], dtype=float)
    params = ObjectParams(m=first.params.m, I=first.params.I, R=first.params.R)
    if not saturating:
        return _ClosedLoop(params, K_p, K_d, target, T, None, None, None)
    n_max = max(s.N for s in members)
    G = np.zeros((len(members), n_max, 2, 3))
    r = np.zeros((len(members), n_max, 2))
    for b, (s, g) in enumerate(zip(members, gains, strict=True)):
        G[b, : s.N] = g
        r[b, : s.N] = s.r
    f_max = np.array([s.f_max for s in members], dtype=float)[:, None, None]
    return _ClosedLoop(params, K_p, K_d, target, T, G, r, f_max)


def _rms(x: np.ndarray) -> np.ndarray:
    """scipy's error norm (RMS over the state), per member."""
    return np.sqrt(np.mean(x * x, axis=-1))


def _error_norm(y: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.linalg.norm(object_error(y, target), axis=-1)


def _initial_step(
    model: _ClosedLoop,
    y0: np.ndarray,
    f0: np.ndarray,
    interval: np.ndarray,
    rtol: float,
    atol: float,
) -> np.ndarray:
    """scipy's select_initial_step (Hairer, Norsett, Wanner II.4) for every member at once."""
    scale = atol + np.abs(y0) * rtol
    d0, d1 = _rms(y0 / scale), _rms(f0 / scale)
    with np.errstate(divide="ignore", invalid="ignore"):
        h0 = np.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / d1)
    h0 = np.minimum(h0, interval)
    f1 = model(y0 + h0[:, None] * f0)
    d2 = _rms((f1 - f0) / scale) / h0
    flat = (d1 <= 1e-15) & (d2 <= 1e-15)
    with np.errstate(divide="ignore"):
        h1 = np.where(
            flat,
            np.maximum(1e-6, h0 * 1e-3),
            (0.01 / np.maximum(d1, d2)) ** (-_ERROR_EXPONENT),
        )
    return np.minimum(np.minimum(100.0 * h0, h1), interval)


@dataclass
class _Rows:
    """Per-member integrator state of the members still running (leading axis: member)."""

    ids: np.ndarray  # index of the member in its group
    t: np.ndarray
    y: np.ndarray
    f: np.ndarray  # dy/dt at (t, y) (first-same-as-last)
    h_abs: np.ndarray
    rejected: np.ndarray  # the last attempt was rejected: the next accepted step may not grow
    t_bound: np.ndarray  # end of the current horizon chunk
    chunk: np.ndarray
    en: np.ndarray  # ||e|| at t
    ptr: np.ndarray  # next index of the output grid to fill
    n_steps: np.ndarray
    n_rejected: np.ndarray
    exits: _Exits

    def take(self, rows: np.ndarray) -> _Rows:
        return _Rows(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})


@dataclass
class _Exits:
    """Per member, the last step in which ||e|| was seen above the band: its start t0, size h,
    start state y0 and dense-output coefficients, and the sub-interval x = [x_lo, x_hi] (in
    units of the step) where ||e|| leaves the band for the last time."""

    has: np.ndarray  # (B,) bool
    t0: np.ndarray  # (B,)
    h: np.ndarray  # (B,)
    x: np.ndarray  # (B, 2)
    y0: np.ndarray  # (B, 6)
    coef: np.ndarray  # (B, 6, 4)

    @classmethod
    def none(cls, n: int) -> _Exits:
        return cls(
            has=np.zeros(n, dtype=bool),
            t0=np.zeros(n),
            h=np.ones(n),
            x=np.zeros((n, 2)),
            y0=np.zeros((n, STATE_SIZE)),
            coef=np.zeros((n, STATE_SIZE, 4)),
        )

    def __getitem__(self, rows: np.ndarray) -> _Exits:
        return _Exits(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})

    def __setitem__(self, rows: np.ndarray, other: _Exits) -> None:
        for f in fields(self):
            getattr(self, f.name)[rows] = getattr(other, f.name)


def _dense(y_old: np.ndarray, h: np.ndarray, Q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """RK45's quartic interpolant: y(t_old + x h) for x (B, k) -> (B, k, 6)."""
    powers = x[..., None] ** np.arange(1, 5)
    return y_old[:, None, :] + h[:, None, None] * np.einsum("bjp,bkp->bkj", Q, powers)


@dataclass
class _GroupOut:
    grid: np.ndarray  # (B, K, 6)
    settling_time: list[float | None]
    converged: np.ndarray
    final_error: np.ndarray
    horizon: np.ndarray
    final_state: np.ndarray
    n_steps: np.ndarray
    n_rejected: np.ndarray


def _integrate(
    model: _ClosedLoop,
    y0: np.ndarray,
    *,
    t_end: float | None,
    max_horizon: float,
    rtol: float,
    atol: float,
    t_eval: np.ndarray,
    progress: Callable[[int], None] | None,
) -> _GroupOut:
    """Vectorized RK45 over the members of one group, with the adaptive horizon."""
    n = y0.shape[0]
    thr = SETTLE_THRESHOLD
    first = t_end if t_end is not None else min(FIRST_CHUNK, max_horizon)
    out_grid = np.full((n, t_eval.size, STATE_SIZE), np.nan)
    out_final = np.zeros((n, STATE_SIZE))
    out_horizon = np.zeros(n)
    out_dev = np.zeros(n)
    out_steps = np.zeros(n, dtype=int)
    out_rej = np.zeros(n, dtype=int)
    out_exits = _Exits.none(n)
    full = model
    f0 = model(y0)
    t_bound = np.full(n, first)
    rows = _Rows(
        ids=np.arange(n),
        t=np.zeros(n),
        y=y0.copy(),
        f=f0,
        h_abs=_initial_step(model, y0, f0, t_bound.copy(), rtol, atol),
        rejected=np.zeros(n, dtype=bool),
        t_bound=t_bound,
        chunk=np.full(n, first),
        en=_error_norm(y0, model.target),
        ptr=np.zeros(n, dtype=int),
        n_steps=np.zeros(n, dtype=int),
        n_rejected=np.zeros(n, dtype=int),
        exits=_Exits.none(n),
    )
    K = np.empty((7, n, STATE_SIZE))  # the stages; K2 is the same memory as (7, B * 6)
    K2 = K.reshape(7, -1)
    while rows.ids.size:
        t, y = rows.t, rows.y
        # -- one RK45 attempt for every running member (scipy's RungeKutta._step_impl) --
        min_step = 10.0 * np.abs(np.nextafter(t, np.inf) - t)
        h_abs = np.where(rows.rejected, rows.h_abs, np.maximum(rows.h_abs, min_step))
        if np.any(h_abs < min_step):
            bad = rows.ids[h_abs < min_step]
            raise RuntimeError(f"integration failed: step size too small for members {bad}")
        t_new = np.minimum(t + h_abs, rows.t_bound)
        h = t_new - t
        hh = h[:, None]
        shape = y.shape
        K[0] = rows.f
        for s in range(1, 6):
            K[s] = model(y + hh * (_A[s, :s] @ K2[:s]).reshape(shape))
        y_new = y + hh * (_B @ K2[:6]).reshape(shape)
        f_new = model(y_new)
        K[6] = f_new
        scale = atol + np.maximum(np.abs(y), np.abs(y_new)) * rtol
        err = _rms(hh * (_E @ K2).reshape(shape) / scale)
        acc = err < 1.0
        with np.errstate(divide="ignore"):
            factor = _SAFETY * err**_ERROR_EXPONENT
        grow = np.where(err == 0.0, _MAX_FACTOR, np.minimum(_MAX_FACTOR, factor))
        grow = np.where(rows.rejected, np.minimum(1.0, grow), grow)
        rows.h_abs = h * np.where(acc, grow, np.maximum(_MIN_FACTOR, factor))
        rows.rejected = ~acc
        rows.n_rejected += ~acc
        if not acc.any():
            continue
        rows.n_steps += acc
        accm = acc[:, None]
        rows.t = np.where(acc, t_new, t)
        rows.y = np.where(accm, y_new, y)
        rows.f = np.where(accm, f_new, rows.f)
        en_old = rows.en
        en_new = _error_norm(y_new, model.target)
        rows.en = np.where(acc, en_new, en_old)
        Q: np.ndarray | None = None

        # -- settling time: where does ||e|| leave the band for the last time? --
        near = acc & (en_new <= thr) & (np.maximum(en_old, en_new) > 0.5 * thr)
        if near.any():
            Q = (_P.T @ K2).T.reshape(*shape, 4)  # (B, 6, 4)
            idx = np.flatnonzero(near)
            hit, bracket = _band_exit(y[idx], h[idx], Q[idx], model.target[idx])
            if hit.any():
                idx = idx[hit]
                rows.exits[idx] = _Exits(
                    np.ones(idx.size, dtype=bool), t[idx], h[idx], bracket[hit], y[idx], Q[idx]
                )

        # -- the requested output grid: evaluate the dense output on the points just passed --
        if t_eval.size:
            i1 = np.searchsorted(t_eval, rows.t, side="right")
            fresh = acc & (i1 > rows.ptr)
            if fresh.any():
                if Q is None:
                    Q = (_P.T @ K2).T.reshape(*shape, 4)
                idx = np.flatnonzero(fresh)
                k = np.arange(int((i1[idx] - rows.ptr[idx]).max()))
                gi = rows.ptr[idx, None] + k[None, :]
                valid = gi < i1[idx, None]
                gi = np.minimum(gi, t_eval.size - 1)
                x = (t_eval[gi] - t[idx, None]) / h[idx, None]
                vals = _dense(y[idx], h[idx], Q[idx], x)
                member = np.broadcast_to(rows.ids[idx, None], gi.shape)
                out_grid[member[valid], gi[valid]] = vals[valid]
                rows.ptr = np.maximum(rows.ptr, i1)

        # -- end of a horizon chunk: stop (settled, fixed horizon, max_horizon) or go on --
        at_bound = acc & (rows.t >= rows.t_bound)
        if not at_bound.any():
            continue
        idx = np.flatnonzero(at_bound)
        yb = rows.y[idx]
        eb, edb = object_error(yb, model.target[idx]), object_error_rate(yb)
        dev = np.sqrt(np.sum(eb * eb, axis=-1) + np.sum(edb * edb, axis=-1))
        stop = (dev <= STOP_TOL) | (rows.t[idx] >= max_horizon - 1e-9)
        if t_end is not None:
            stop[:] = True
        go = idx[~stop]
        if go.size:
            rows.chunk[go] *= 2.0
            rows.t_bound[go] = np.minimum(rows.t[go] + rows.chunk[go], max_horizon)
            rows.h_abs[go] = _initial_step(
                model.take(go),
                rows.y[go],
                rows.f[go],
                rows.t_bound[go] - rows.t[go],
                rtol,
                atol,
            )
            rows.rejected[go] = False
        done = idx[stop]
        if done.size:
            ids = rows.ids[done]
            out_final[ids] = rows.y[done]
            out_horizon[ids] = rows.t[done]
            out_dev[ids] = dev[stop]
            out_steps[ids] = rows.n_steps[done]
            out_rej[ids] = rows.n_rejected[done]
            out_exits[ids] = rows.exits[done]
            keep = np.ones(rows.ids.size, dtype=bool)
            keep[done] = False
            rows = rows.take(keep)
            model = model.take(keep)
            K = np.empty((7, rows.ids.size, STATE_SIZE))
            K2 = K.reshape(7, -1)
            if progress is not None:
                progress(int(done.size))

    final_error = _error_norm(out_final, full.target)
    trusted = np.full(n, t_end is not None) | (out_dev <= STOP_TOL)
    settled = trusted & (final_error <= thr)
    exit_t = _refine_exit(out_exits, full.target)
    settling: list[float | None] = [
        (float(exit_t[b]) if out_exits.has[b] else 0.0) if settled[b] else None for b in range(n)
    ]
    converged = (out_dev <= STOP_TOL) & settled
    return _GroupOut(
        grid=out_grid,
        settling_time=settling,
        converged=converged,
        final_error=final_error,
        horizon=out_horizon,
        final_state=out_final,
        n_steps=out_steps,
        n_rejected=out_rej,
    )


def _band_exit(
    y_old: np.ndarray, h: np.ndarray, Q: np.ndarray, target: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Does ||e|| exceed the band anywhere in these steps, and where for the last time?

    Each step is sampled at 9 points of its dense output (ends included), as
    plant.reference.settling_time sub-samples its grid intervals. Returns hit (k,) and, for
    the hits, the bracket (k, 2) [x_lo, x_hi] in units of the step: ||e|| > 0.01 at x_lo, the
    sample after it is inside the band.
    """
    x = np.broadcast_to(_SUB_X, (y_old.shape[0], _N_SUB))
    above = _error_norm(_dense(y_old, h, Q, x), target[:, None, :]) > SETTLE_THRESHOLD
    last = np.minimum(_N_SUB - 1 - np.argmax(above[:, ::-1], axis=1), _N_SUB - 2)
    return above.any(axis=1), _SUB_X[np.stack([last, last + 1], axis=1)]


def _refine_exit(exits: _Exits, target: np.ndarray) -> np.ndarray:
    """The last exit from the band, t where ||e(t)|| = 0.01, by bisection on the dense output.

    Each bracket [x_lo, x_hi] has ||e|| > 0.01 at x_lo and <= 0.01 at x_hi; halving it
    _BISECTIONS times pins the crossing to below the float resolution of t.
    """
    lo, hi = exits.x[:, 0].copy(), exits.x[:, 1].copy()
    y0, h, Q = exits.y0, exits.h, exits.coef
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        outside = _error_norm(_dense(y0, h, Q, mid[:, None])[:, 0], target) > SETTLE_THRESHOLD
        lo = np.where(outside, mid, lo)
        hi = np.where(outside, hi, mid)
    return exits.t0 + h * 0.5 * (lo + hi)


def simulate_batch(
    scenarios: Sequence[Scenario],
    *,
    t_eval: Sequence[float] | np.ndarray | None = None,
    t_end: float | None = None,
    max_horizon: float = 1200.0,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    y0: np.ndarray | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[BatchResult]:
    """Integrate the closed loops of many scenarios at once (continuous control only).

    Same contract as plant.reference.simulate with its default RK45 integrator: t_end fixes the
    horizon, otherwise it grows (20 s, then doubling) until the state is within
    SETTLE_THRESHOLD * 1e-3 of the target or max_horizon; rtol/atol are solve_ivp's (the same
    defaults). t_eval: a sorted grid of times at which every member's state is returned (from
    the dense output; NaN past a member's horizon). y0: initial state (6,) or (B, 6), default
    at rest at the origin. progress(k) is called whenever k more members have finished.
    """
    scenarios = list(scenarios)
    grid = np.zeros(0) if t_eval is None else np.asarray(t_eval, dtype=float).reshape(-1)
    if grid.size and (not np.all(np.isfinite(grid)) or np.any(np.diff(grid) < 0) or grid[0] < 0):
        raise ValueError("t_eval must be a sorted grid of finite times >= 0")
    if t_end is not None and not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive duration, got {t_end!r}")
    if not (np.isfinite(max_horizon) and max_horizon > 0):
        raise ValueError(f"max_horizon must be a positive duration, got {max_horizon!r}")
    if not (rtol > 0 and atol > 0):
        raise ValueError(f"rtol and atol must be positive, got {rtol!r}, {atol!r}")
    for i, s in enumerate(scenarios):
        if s.rate is not None:
            raise ValueError(
                f"scenario {i}: the batched engine integrates continuous control only "
                f"(rate={s.rate!r}); use plant.reference.simulate for sampled control"
            )
    if not scenarios:
        return []
    if y0 is None:
        Y0 = np.tile(initial_state(), (len(scenarios), 1))
    else:
        Y0 = np.broadcast_to(np.asarray(y0, dtype=float), (len(scenarios), STATE_SIZE)).copy()

    groups: dict[tuple[object, ...], list[int]] = {}
    for i, s in enumerate(scenarios):
        key = (s.params.m, s.params.I, s.f_max is not None)
        groups.setdefault(key, []).append(i)

    results: list[BatchResult | None] = [None] * len(scenarios)
    for key, members in groups.items():
        model = _closed_loop([scenarios[i] for i in members], saturating=bool(key[-1]))
        log.debug("batch group %s: %d members", key, len(members))
        out = _integrate(
            model,
            Y0[members],
            t_end=t_end,
            max_horizon=max_horizon,
            rtol=rtol,
            atol=atol,
            t_eval=grid,
            progress=progress,
        )
        for b, i in enumerate(members):
            results[i] = BatchResult(
                scenario=scenarios[i],
                t=grid.copy(),
                y=out.grid[b],
                error_norm=_error_norm(out.grid[b], model.target[b]),
                settling_time=out.settling_time[b],
                converged=bool(out.converged[b]),
                final_error=float(out.final_error[b]),
                horizon=float(out.horizon[b]),
                final_state=out.final_state[b],
                n_steps=int(out.n_steps[b]),
                n_rejected=int(out.n_rejected[b]),
            )
    return [r for r in results if r is not None]


__all__ = ["BatchResult", "FIRST_CHUNK", "STOP_TOL", "simulate_batch"]
