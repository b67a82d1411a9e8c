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

import math
from collections.abc import Sequence
from dataclasses import dataclass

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
    # Squares as products (correctly rounded, where a scalar's ** 2 goes through pow), as in
    # decentralized_gains: an agent's own K_i and the plant's are the same bits.
    Re = (ax - rx) * (ax - rx) + (ay - ry) * (ay - ry)  # the paper's fraktur R_i
    if np.sqrt(Re) < MIN_LEVER_ARM:
        raise DegenerateFormationError(
            f"virtual agent a_i = {a.tolist()} coincides with r_i = {r.tolist()}: J_i has rank 2"
        )
    k = np.array(
        [
            [Re + ay * ay - ry * ry, -(ax + rx) * (ay - ry), 2.0 * (ay - ry)],
            [-(ax - rx) * (ay + ry), Re + ax * ax - rx * rx, -2.0 * (ax - rx)],
        ]
    )
    return k / (2.0 * Re)


Rows2x3 = tuple[tuple[float, float, float], tuple[float, float, float]]
Vec2 = tuple[float, float]


def decentralized_force_floats(
    K_rows: Rows2x3, e: Sequence[float], e_dot: Sequence[float], gains: Gains
) -> tuple[float, float]:
    """The decentralized law f_i = K_i phi(e) (eq. 10: the agent's own rows of J_i+ phi(e)).

    In plain floats, for one agent: the firmware runs this every control tick, and each numpy
    call costs a microsecond or more of overhead, several times that with the caches cold after
    a process wakes up. ``K_rows`` is K_i's two rows as tuples of floats (``local_gain``);
    tests/test_control_law.py checks the result against numpy.linalg.pinv of J_i (eq. 9). The
    simulators apply the same law to all agents at once on arrays (``decentralized_gains``).
    """
    K_p, K_d = gains.K_p, gains.K_d
    phi_x = K_p * e[0] + K_d * e_dot[0]
    phi_y = K_p * e[1] + K_d * e_dot[1]
    phi_m = K_p * e[2] + K_d * e_dot[2]
    (a, b, c), (d, g, h) = K_rows
    return (a * phi_x + b * phi_y + c * phi_m, d * phi_x + g * phi_y + h * phi_m)


def decentralized_gains(r: object, a: object | None = None) -> np.ndarray:
    """Every agent's K_i stacked as an (N, 2, 3) array (a: (N, 2) virtual agents or None).

    ``local_gain``'s closed form on arrays, the same operations in the same order, so each
    K_i is bit for bit the one the agent computes for itself (the plant judges a swarm of
    hundreds at every change of who acts); the first agent the closed form refuses raises
    ``local_gain``'s error."""
    pts = as_points(r)
    virt = -pts if a is None else as_points(a, "a")
    if len(virt) != pts.shape[0]:
        raise ValueError(f"a has {len(virt)} rows but r has {pts.shape[0]}")
    rx, ry, ax, ay = pts[:, 0], pts[:, 1], virt[:, 0], virt[:, 1]
    Re = (ax - rx) * (ax - rx) + (ay - ry) * (ay - ry)  # the paper's fraktur R_i
    bad = np.sqrt(Re) < MIN_LEVER_ARM
    if a is None:
        bad |= np.hypot(rx, ry) < MIN_LEVER_ARM
    if bad.any():
        i = int(np.argmax(bad))
        local_gain(pts[i], None if a is None else virt[i])  # raises, naming agent i's problem
    k = np.empty((pts.shape[0], 2, 3))
    k[:, 0, 0] = Re + ay * ay - ry * ry
    k[:, 0, 1] = -(ax + rx) * (ay - ry)
    k[:, 0, 2] = 2.0 * (ay - ry)
    k[:, 1, 0] = -(ax - rx) * (ay + ry)
    k[:, 1, 1] = Re + ax * ax - rx * rx
    k[:, 1, 2] = -2.0 * (ax - rx)
    return k / (2.0 * Re)[:, None, None]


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


class Actuator:
    """Saturating motors: |f| <= f_max (norm clip, direction kept) and an optional rate limit.

    In plain floats (this runs every control tick; see decentralized_force_floats).
    """

    def __init__(self, f_max: float | None, rate_limit: float | None) -> None:
        self.f_max = f_max
        self.rate_limit = rate_limit
        self.f: Vec2 = (0.0, 0.0)
        self._last_time: float | None = None

    def apply(self, now: float, f_cmd: Vec2) -> tuple[Vec2, bool]:
        fx, fy = f_cmd
        saturated = False
        if self.f_max is not None:
            norm = math.hypot(fx, fy)
            if norm > self.f_max:
                scale = self.f_max / norm
                fx, fy, saturated = fx * scale, fy * scale, True
        if self.rate_limit is not None and self._last_time is not None:
            max_step = self.rate_limit * max(0.0, now - self._last_time)
            dx, dy = fx - self.f[0], fy - self.f[1]
            norm = math.hypot(dx, dy)
            if norm > max_step:
                scale = max_step / norm
                fx, fy, saturated = self.f[0] + dx * scale, self.f[1] + dy * scale, True
        self._last_time = now
        self.f = (fx, fy)
        return self.f, saturated
