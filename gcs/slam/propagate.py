"""Propagation with the IMU as control input ``u = [f_B, ω_B]`` (paper eq. 7–8).

Each IMU sample advances the nominal state with :func:`gcs.inertial.strapdown_step` (the same
integration as the simulator and dead reckoning) after removing the bias estimates, and the error
covariance with the exact Jacobian of that discrete step (:func:`imu_transition`) and the
discretised noise densities of :class:`gcs.config.ImuConfig` (:func:`imu_process_noise`).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from gcs.config import ImuConfig
from gcs.geometry import quat_to_rotation
from gcs.inertial import strapdown_step
from gcs.slam.state import BA_SLICE, BG_SLICE, IMU_DIM, P_SLICE, THETA_SLICE, V_SLICE, State, propagate_covariance


def left_jacobian_so3(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): ``Exp(φ + δ) ≈ Exp(J_l(φ) δ) Exp(φ)``.

    ``J_l = I + (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×²``, θ = |φ| (series below 1e-6).
    """
    x, y, z = np.asarray(phi, dtype=float).tolist()
    theta2 = x * x + y * y + z * z
    theta = math.sqrt(theta2)
    if theta < 1e-6:
        a, b = 0.5, 1.0 / 6.0
    else:
        a, b = (1.0 - math.cos(theta)) / theta2, (theta - math.sin(theta)) / (theta2 * theta)
    c = 1.0 - b * theta2  # [φ]×² = φφᵀ − θ² I
    return np.array([
        [c + b * x * x, b * x * y - a * z, b * x * z + a * y],
        [b * x * y + a * z, c + b * y * y, b * y * z - a * x],
        [b * x * z - a * y, b * y * z + a * x, c + b * z * z],
    ])


_P_AND_V_ROWS = np.r_[P_SLICE, V_SLICE]  # the rows of Φ that depend on the attitude and the specific force


def imu_transition(q_WB: np.ndarray, f_B: np.ndarray, omega_B: np.ndarray, dt: float) -> np.ndarray:
    """Error-state transition Φ (15 × 15) of one :func:`strapdown_step` with bias-corrected inputs.

    With ``f = f_m − b_a``, ``ω = ω_m − b_g``, ``R = R(q̂_WB)`` and the world-frame attitude error
    (``R_true = (I + [δθ]×) R``), the step ``a = R f + g``, ``p' = p + v dt + ½ a dt²``,
    ``v' = v + a dt``, ``R' = R Exp(ω dt)`` differentiates to::

        ∂a/∂δθ = −[R f]×          ∂a/∂δb_a = −R
        δθ' = δθ − R J_l(ω dt) dt δb_g   (Exp(ω dt) J_r = J_l, so R' J_r = R J_l)
        δp' = δp + δv dt + ½ (∂a) dt²,   δv' = δv + (∂a) dt

    Args:
        q_WB: (4,) attitude at the start of the step.
        f_B: (3,) bias-corrected specific force [m/s²].
        omega_B: (3,) bias-corrected body rate [rad/s].
        dt: step [s].
    """
    R = quat_to_rotation(q_WB)
    Ra = R.tolist()
    ax, ay, az = (R @ f_B).tolist()
    h = 0.5 * dt * dt
    # Rows δp and δv, columns δθ, δv, δb_a: [½dt² ∂a/∂δθ, dt I, −½dt² R] and [dt ∂a/∂δθ, I, −dt R],
    # with ∂a/∂δθ = −[a]× = [[0, az, −ay], [−az, 0, ax], [ay, −ax, 0]]. Python floats: 15 × 15 is
    # small enough that numpy's per-call cost would dominate.
    da = ((0.0, az, -ay), (-az, 0.0, ax), (ay, -ax, 0.0))
    block = [
        [k * d for d in da[i]] + [identity if j == i else 0.0 for j in range(3)] + [-k * r for r in Ra[i]]
        for k, identity in ((h, dt), (dt, 1.0)) for i in range(3)
    ]
    Phi = np.eye(IMU_DIM)
    Phi[_P_AND_V_ROWS, THETA_SLICE.start : BA_SLICE.stop] = block
    Phi[THETA_SLICE, BG_SLICE] = -dt * (R @ left_jacobian_so3(omega_B * dt))
    return Phi


def imu_process_noise(imu: ImuConfig, dt: float, scale: float = 1.0) -> np.ndarray:
    """Discrete process noise Q (15 × 15) of one step from the continuous noise densities.

    A sample's white noise has σ = density/√dt (see :mod:`gcs.sim.imu`); it enters like a bias
    held for ``dt``: ``δv += −R n_a dt``, ``δp += −½ R n_a dt²``, ``δθ += −R n_g dt``; the biases
    random-walk by ``walk·√dt``. Covariances: ``σ_a² dt² = density_a² dt`` and so on (the
    rotation R drops out of the isotropic blocks).

    Args:
        scale: multiplies every standard deviation (gaps, tuning).
    """
    A, B, C = _noise_terms(imu, scale)
    return dt * (A + dt * (B + dt * C))


@functools.lru_cache(maxsize=16)
def _noise_terms(imu: ImuConfig, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, C)`` with ``Q(dt) = A dt + B dt² + C dt³`` (:func:`imu_process_noise`), read-only."""
    var_a = (scale * imu.accel_noise_density) ** 2
    eye = np.eye(3)
    A, B, C = (np.zeros((IMU_DIM, IMU_DIM)) for _ in range(3))
    A[V_SLICE, V_SLICE] = var_a * eye
    A[THETA_SLICE, THETA_SLICE] = (scale * imu.gyro_noise_density) ** 2 * eye
    A[BA_SLICE, BA_SLICE] = (scale * imu.accel_bias_walk) ** 2 * eye
    A[BG_SLICE, BG_SLICE] = (scale * imu.gyro_bias_walk) ** 2 * eye
    B[P_SLICE, V_SLICE] = B[V_SLICE, P_SLICE] = 0.5 * var_a * eye
    C[P_SLICE, P_SLICE] = 0.25 * var_a * eye
    for term in (A, B, C):
        term.setflags(write=False)
    return A, B, C


def propagate(state: State, accel_mps2: np.ndarray, gyro_rad_s: np.ndarray, dt: float, imu: ImuConfig,
              noise_scale: float = 1.0) -> None:
    """Advance ``state`` (nominal and ``P``) by one IMU step of length ``dt`` (eq. 8).

    Args:
        accel_mps2: (3,) measured specific force in B [m/s²] (gravity included).
        gyro_rad_s: (3,) measured body rate in B [rad/s].
        dt: step [s] (> 0).
        imu: noise densities.
        noise_scale: multiplies the noise standard deviations (e.g. across a gap).
    """
    f_B = np.asarray(accel_mps2, dtype=float) - state.b_a
    omega_B = np.asarray(gyro_rad_s, dtype=float) - state.b_g
    Phi = imu_transition(state.q_WB, f_B, omega_B, dt)
    Q = imu_process_noise(imu, dt, noise_scale)
    state.p_W, state.v_W, state.q_WB = strapdown_step(state.p_W, state.v_W, state.q_WB, f_B, omega_B, dt)
    state.omega_B = omega_B
    state.t_s += dt
    propagate_covariance(state, Phi, Q)
