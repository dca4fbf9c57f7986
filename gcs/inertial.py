"""Strapdown inertial integration: one IMU sample advances position, velocity and attitude.

The IMU is the control input ``u = [a_x a_y a_z ω_x ω_y ω_z]`` (paper eq. 7): the specific force
``f_B`` (what an accelerometer reads, gravity included: ``(0, 0, +9.81)`` at rest and level) and
the body rate ``ω_B``, both in the body frame B (FLU). The simulator's dynamics, IMU-only dead
reckoning and the EKF's propagation all advance the state with :func:`strapdown_step`, so the
noise-free IMU of the simulator re-integrates to its truth exactly.
"""

from __future__ import annotations

import numpy as np

from gcs.geometry import euler_zyx_to_quat, quat_from_rotvec, quat_multiply, quat_normalize, quat_to_rotation
from gcs.messages import ImuSample, PoseEstimate

GRAVITY_MPS2 = 9.80665  # standard gravity
GRAVITY_W_MPS2 = np.array([0.0, 0.0, -GRAVITY_MPS2])  # gravity in W (z up)
GRAVITY_W_MPS2.setflags(write=False)
MAX_GAP_S = 0.1  # a longer silence between IMU samples is a gap, not one integration step


def strapdown_step(
    p_B_in_W_m: np.ndarray,
    v_B_in_W_mps: np.ndarray,
    q_WB: np.ndarray,
    f_B: np.ndarray,
    omega_B: np.ndarray,
    dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance ``(p_B_in_W_m, v_B_in_W_mps, q_WB)`` over ``dt`` with a specific force and body rate held constant.

    The paper's state update (eq. 8) with the IMU as control input (eq. 7)::

        a_W  = R(q_WB) f_B + g_W,            g_W = (0, 0, -9.80665)
        p_B_in_W_m ← p_B_in_W_m + v_B_in_W_mps dt + ½ a_W dt²
        v_B_in_W_mps ← v_B_in_W_mps + a_W dt
        q_WB ← q_WB ⊗ q(ω_B dt)              q(θ) = exp(θ/2), the rotation vector's quaternion

    ``a_W`` uses the attitude at the start of the step; the attitude update is exact for a
    constant ``ω_B``, and position and velocity are exact for a constant ``a_W``.

    Args:
        p_B_in_W_m: (3,) position of B in W [m].
        v_B_in_W_mps: (3,) velocity of B in W [m/s].
        q_WB: (4,) wxyz unit quaternion, body to world.
        f_B: (3,) specific force in B [m/s²].
        omega_B: (3,) angular rate of B relative to W, in B [rad/s].
        dt: step [s].

    Returns:
        ``(p_B_in_W_m, v_B_in_W_mps, q_WB)`` after the step: new (3,), (3,) and unit (4,) arrays (w ≥ 0).
    """
    a_W = quat_to_rotation(q_WB) @ np.asarray(f_B, dtype=float) + GRAVITY_W_MPS2
    p_next = p_B_in_W_m + v_B_in_W_mps * dt + 0.5 * a_W * dt * dt
    v_next = v_B_in_W_mps + a_W * dt
    q_next = quat_normalize(quat_multiply(q_WB, quat_from_rotvec(np.asarray(omega_B, dtype=float) * dt)))
    return p_next, v_next, q_next


def specific_force_B(q_WB: np.ndarray, a_W: np.ndarray) -> np.ndarray:
    """Specific force in B that an accelerometer reads under the world acceleration ``a_W``.

    ``f_B = R(q_WB)ᵀ (a_W − g_W)``, the inverse of the first line of :func:`strapdown_step`.

    Args:
        q_WB: (4,) wxyz body attitude.
        a_W: (3,) acceleration of B in W [m/s²].

    Returns:
        (3,) specific force in B [m/s²].
    """
    return quat_to_rotation(q_WB).T @ (np.asarray(a_W, dtype=float) - GRAVITY_W_MPS2)


class DeadReckoning:
    """IMU-only navigation: every sample integrated with :func:`strapdown_step`, nothing else.

    What the paper's Figs 6–11 call "IMU": with MEMS biases it drifts within seconds, which is
    the point of comparing it with the EKF. W is fixed where :meth:`start` is called (take-off):
    origin, zero velocity, the given roll and pitch and zero yaw.
    """

    def __init__(self) -> None:
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._t_s: float | None = None

    @property
    def started(self) -> bool:
        return self._t_s is not None

    def start(self, t_s: float, roll_rad: float = 0.0, pitch_rad: float = 0.0) -> None:
        """Fix W here: the pose is the origin, level but for ``roll``/``pitch`` [rad], at rest."""
        self._p, self._v = np.zeros(3), np.zeros(3)
        self._q = euler_zyx_to_quat(roll_rad, pitch_rad, 0.0)
        self._t_s = t_s

    def feed(self, sample: ImuSample) -> None:
        """Integrate one sample over the interval since the previous one (ignored before start,
        out of order, after a gap over ``MAX_GAP_S``, or when not finite)."""
        if self._t_s is None:
            return
        dt = sample.t_s - self._t_s
        if not 0.0 < dt <= MAX_GAP_S:
            if dt > MAX_GAP_S:
                self._t_s = sample.t_s  # a gap: skip it rather than integrate one huge step
            return
        if not (np.all(np.isfinite(sample.accel_mps2)) and np.all(np.isfinite(sample.gyro_rad_s))):
            return
        self._p, self._v, self._q = strapdown_step(
            self._p, self._v, self._q, sample.accel_mps2, sample.gyro_rad_s, dt
        )
        self._t_s = sample.t_s

    def estimate(self) -> PoseEstimate | None:
        """The current pose, or ``None`` before :meth:`start`."""
        if self._t_s is None:
            return None
        return PoseEstimate(self._t_s, self._p.copy(), self._q.copy(), self._v.copy())
