"""Strapdown inertial integration: one IMU sample advances position, velocity and attitude.

The IMU is the control input ``u = [a_x a_y a_z ω_x ω_y ω_z]`` (paper eq. 7): the specific force
``f_B`` (what an accelerometer reads, gravity included: ``(0, 0, +9.81)`` at rest and level) and
the body rate ``ω_B``, both in the body frame B (FLU). The simulator's dynamics, IMU-only dead
reckoning and the EKF's propagation all advance the state with :func:`strapdown_step`, so the
noise-free IMU of the simulator re-integrates to its truth exactly.
"""

from __future__ import annotations

import numpy as np

from gcs.geometry import quat_from_rotvec, quat_multiply, quat_normalize, quat_to_rotation

GRAVITY_MPS2 = 9.80665  # standard gravity
GRAVITY_W_MPS2 = np.array([0.0, 0.0, -GRAVITY_MPS2])  # gravity in W (z up)
GRAVITY_W_MPS2.setflags(write=False)


def strapdown_step(
    p_W: np.ndarray,
    v_W: np.ndarray,
    q_WB: np.ndarray,
    f_B: np.ndarray,
    omega_B: np.ndarray,
    dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance ``(p_W, v_W, q_WB)`` over ``dt`` with a specific force and body rate held constant.

    The paper's state update (eq. 8) with the IMU as control input (eq. 7)::

        a_W  = R(q_WB) f_B + g_W,            g_W = (0, 0, -9.80665)
        p_W ← p_W + v_W dt + ½ a_W dt²
        v_W ← v_W + a_W dt
        q_WB ← q_WB ⊗ q(ω_B dt)              q(θ) = exp(θ/2), the rotation vector's quaternion

    ``a_W`` uses the attitude at the start of the step; the attitude update is exact for a
    constant ``ω_B``, and position and velocity are exact for a constant ``a_W``.

    Args:
        p_W: (3,) position of B in W [m].
        v_W: (3,) velocity of B in W [m/s].
        q_WB: (4,) wxyz unit quaternion, body to world.
        f_B: (3,) specific force in B [m/s²].
        omega_B: (3,) angular rate of B relative to W, in B [rad/s].
        dt: step [s].

    Returns:
        ``(p_W, v_W, q_WB)`` after the step: new (3,), (3,) and unit (4,) arrays (w ≥ 0).
    """
    a_W = quat_to_rotation(q_WB) @ np.asarray(f_B, dtype=float) + GRAVITY_W_MPS2
    p_next = p_W + v_W * dt + 0.5 * a_W * dt * dt
    v_next = v_W + a_W * dt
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
