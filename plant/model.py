"""The carried object: its error (eqs. 1-2) and rigid-body dynamics (eqs. 3-4), as pure functions.

State y = (x, y, theta, v_x, v_y, omega): world pose of the centre of mass and the velocity in the
object frame {O} (the paper writes the dynamics in the body frame). Forces f_i and attachment
points r_i are in {O}. The same functions serve the reference simulator, the batched sweeps and
the plant process.

Reading of e_dot (the paper leaves it open). We take e_dot as the world-frame error rate expressed
in the object frame, e_dot = R^T d(We)/dt = -(v_x, v_y, omega): the body-frame velocity an agent
can sense, with no term from the frame's own rotation. With it the centralized closed loop is,
in the world frame, exactly m p'' = K_p (p_d - p) - K_d p', I theta'' = K_p (theta_d - theta) -
K_d theta' -- the paper's claim after eq. (12) that the centralized response is that of phi
alone, independent of N and of the formation. (Differentiating Oe itself would add -omega x e,
a coupling the paper never mentions.) tests/test_model.py checks the claim.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

STATE_SIZE = 6
SETTLE_THRESHOLD = 0.01  # ||e|| band of the paper's settling time (Section 4)


@dataclass(frozen=True)
class ObjectParams:
    """The carried object and its target (Table 1 defaults; target as in Fig. 3)."""

    m: float = 1.0  # mass [kg]
    I: float = 1.0  # moment of inertia about the CoM [kg m^2]
    R: float = 0.2  # radius of the (circular) object: agents sit on its rim [m]
    target: tuple[float, float, float] = field(default=(1.0, 1.0, 1.0))  # (x_d, y_d, theta_d)

    def __post_init__(self) -> None:
        for name in ("m", "I", "R"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        target = tuple(float(v) for v in self.target)
        if len(target) != 3 or not all(np.isfinite(target)):
            raise ValueError(
                f"target must be three finite numbers (x, y, theta), got {self.target}"
            )
        object.__setattr__(self, "target", target)


def rotation(theta: float) -> np.ndarray:
    """R_z(theta): maps object-frame vectors to the world frame. Its transpose is O_W R of eq. 1."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def world_error(y: np.ndarray, target: tuple[float, float, float]) -> np.ndarray:
    """We = (x_d - x, y_d - y, theta_d - theta) (eq. 2)."""
    return np.asarray(target, dtype=float) - y[..., :3]


def object_error(y: np.ndarray, target: tuple[float, float, float]) -> np.ndarray:
    """Oe = O_W R We (eq. 1): the linear error rotated into the object frame; theta unchanged.

    Works on a single state (6,) or a batch (..., 6). A single state takes a plain-float path
    (the plant observes one object every tick); tests/test_model.py checks both paths agree.
    """
    if np.ndim(y) == 1:
        x, y_, theta = float(y[0]), float(y[1]), float(y[2])
        wx, wy, wtheta = target[0] - x, target[1] - y_, target[2] - theta
        c, s = math.cos(theta), math.sin(theta)
        return np.array([c * wx + s * wy, -s * wx + c * wy, wtheta])
    we = world_error(y, target)
    c, s = np.cos(y[..., 2]), np.sin(y[..., 2])
    return np.stack(
        [c * we[..., 0] + s * we[..., 1], -s * we[..., 0] + c * we[..., 1], we[..., 2]], -1
    )


def object_error_rate(y: np.ndarray) -> np.ndarray:
    """e_dot = O_W R d(We)/dt = -(v_x, v_y, omega): our documented reading (module docstring)."""
    return -y[..., 3:6]


def resultant(forces: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(F_x, F_y, M_z) in {O} from forces f_i (N, 2) applied at r_i (N, 2): eq. (5) without J."""
    F = forces.sum(axis=-2)
    M = (r[..., 0] * forces[..., 1] - r[..., 1] * forces[..., 0]).sum(axis=-1)
    return np.concatenate([F, M[..., None]], axis=-1)


def resultant_floats(
    forces: list[tuple[float, float]], r: list[tuple[float, float]]
) -> tuple[float, float, float]:
    """resultant() for one formation in plain floats, summed in the order given.

    A twin of resultant() for speed: the plant sums a handful of forces every tick, where
    numpy's per-call overhead dominates. tests/test_model.py checks the two agree.
    """
    Fx = Fy = Mz = 0.0
    for (fx, fy), (rx, ry) in zip(forces, r, strict=True):
        Fx += fx
        Fy += fy
        Mz += rx * fy - ry * fx
    return (Fx, Fy, Mz)


def dynamics(y: np.ndarray, F: np.ndarray, params: ObjectParams) -> np.ndarray:
    """dy/dt for resultant F = (F_x, F_y, M_z) in {O} (eqs. 3-4). Batched over leading axes.

    m (v' + omega k x v) = F_xy  ->  v_x' = F_x/m + omega v_y,  v_y' = F_y/m - omega v_x
    I omega' = M_z;  the pose moves with the velocity rotated into the world frame.
    """
    theta, vx, vy, omega = y[..., 2], y[..., 3], y[..., 4], y[..., 5]
    c, s = np.cos(theta), np.sin(theta)
    return np.stack(
        [
            c * vx - s * vy,
            s * vx + c * vy,
            omega,
            F[..., 0] / params.m + omega * vy,
            F[..., 1] / params.m - omega * vx,
            F[..., 2] / params.I,
        ],
        axis=-1,
    )


def _dynamics_floats(y: tuple, Fx: float, Fy: float, Mz: float, m: float, I: float) -> tuple:
    """dynamics() for one state in plain floats: the same equations.

    A twin of dynamics() for speed: the plant's per-tick path evaluates it four times a physics
    step, where numpy's per-call overhead dominates. tests/test_model.py checks the two agree.
    """
    _, _, theta, vx, vy, omega = y
    c, s = math.cos(theta), math.sin(theta)
    return (
        c * vx - s * vy,
        s * vx + c * vy,
        omega,
        Fx / m + omega * vy,
        Fy / m - omega * vx,
        Mz / I,
    )


def rk4_step(y: np.ndarray, F: np.ndarray, dt: float, params: ObjectParams) -> np.ndarray:
    """One classical Runge-Kutta step with the object-frame resultant F held constant.

    The plant's fixed physics step: forces are held in the object frame between control updates
    (agents are attached to the object), so F is constant across the step. A single state (6,)
    takes a plain-float path (the plant steps one object 1000 times a second); batches use
    numpy. tests/test_model.py checks that both paths agree.
    """
    if np.ndim(y) == 1:
        return _rk4_step_floats(y, F, dt, params)
    k1 = dynamics(y, F, params)
    k2 = dynamics(y + 0.5 * dt * k1, F, params)
    k3 = dynamics(y + 0.5 * dt * k2, F, params)
    k4 = dynamics(y + dt * k3, F, params)
    return y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _rk4_step_floats(y: np.ndarray, F: np.ndarray, dt: float, params: ObjectParams) -> np.ndarray:
    """rk4_step() for one state in plain floats (the same classical RK4 tableau).

    A twin of the numpy path of rk4_step() for speed: the plant steps one object every physics
    step. tests/test_model.py checks the two agree.
    """
    y0 = [float(v) for v in y]
    Fx, Fy, Mz = (float(v) for v in F)
    m, I = params.m, params.I

    def shifted(k: tuple, h: float) -> tuple:
        return tuple(y0[i] + h * k[i] for i in range(6))

    k1 = _dynamics_floats(tuple(y0), Fx, Fy, Mz, m, I)
    k2 = _dynamics_floats(shifted(k1, 0.5 * dt), Fx, Fy, Mz, m, I)
    k3 = _dynamics_floats(shifted(k2, 0.5 * dt), Fx, Fy, Mz, m, I)
    k4 = _dynamics_floats(shifted(k3, dt), Fx, Fy, Mz, m, I)
    w = dt / 6.0
    return np.array([y0[i] + w * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(6)])


def rim_points(angles_deg: object, R: float) -> np.ndarray:
    """Attachment points on the rim of a circular object at the given angles from Ox [deg]."""
    a = np.deg2rad(np.asarray(angles_deg, dtype=float).reshape(-1))
    if not np.all(np.isfinite(a)):
        raise ValueError(f"angles must be finite numbers, got {angles_deg!r}")
    return R * np.stack([np.cos(a), np.sin(a)], axis=-1)


def initial_state() -> np.ndarray:
    """The object at rest at the world origin (the paper's runs start there)."""
    return np.zeros(STATE_SIZE)
