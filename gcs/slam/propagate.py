"""Propagation with the IMU as control input ``u = [f_B, ω_B]`` (paper eq. 7–8).

Each IMU sample advances the nominal state with :func:`gcs.inertial.strapdown_step` (the same
integration as the simulator and dead reckoning) after removing the bias estimates, and the error
covariance with the exact Jacobian of that discrete step (:func:`imu_transition`) and the
discretised noise densities of :class:`gcs.config.ImuConfig` (:func:`imu_process_noise`).
"""

from __future__ import annotations

import math

import numpy as np

from gcs.config import ImuConfig
from gcs.geometry import quat_to_rotation, skew
from gcs.inertial import strapdown_step
from gcs.slam.state import BA_SLICE, BG_SLICE, IMU_DIM, P_SLICE, THETA_SLICE, V_SLICE, State, propagate_covariance


def left_jacobian_so3(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): ``Exp(φ + δ) ≈ Exp(J_l(φ) δ) Exp(φ)``.

    ``J_l = I + (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×²``, θ = |φ| (series below 1e-6).
    """
    theta = float(np.linalg.norm(phi))
    Phi = skew(phi)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * Phi + Phi @ Phi / 6.0
    return (
        np.eye(3)
        + (1.0 - math.cos(theta)) / theta**2 * Phi
        + (theta - math.sin(theta)) / theta**3 * Phi @ Phi
    )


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
    da_dtheta = -skew(R @ f_B)
    Phi = np.eye(IMU_DIM)
    Phi[P_SLICE, V_SLICE] = np.eye(3) * dt
    Phi[P_SLICE, THETA_SLICE] = 0.5 * da_dtheta * dt * dt
    Phi[P_SLICE, BA_SLICE] = -0.5 * R * dt * dt
    Phi[V_SLICE, THETA_SLICE] = da_dtheta * dt
    Phi[V_SLICE, BA_SLICE] = -R * dt
    Phi[THETA_SLICE, BG_SLICE] = -R @ left_jacobian_so3(omega_B * dt) * dt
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
    var_a = (scale * imu.accel_noise_density) ** 2 * dt
    var_g = (scale * imu.gyro_noise_density) ** 2 * dt
    Q = np.zeros((IMU_DIM, IMU_DIM))
    eye = np.eye(3)
    Q[V_SLICE, V_SLICE] = var_a * eye
    Q[P_SLICE, P_SLICE] = 0.25 * var_a * dt * dt * eye
    Q[P_SLICE, V_SLICE] = Q[V_SLICE, P_SLICE] = 0.5 * var_a * dt * eye
    Q[THETA_SLICE, THETA_SLICE] = var_g * eye
    Q[BA_SLICE, BA_SLICE] = (scale * imu.accel_bias_walk) ** 2 * dt * eye
    Q[BG_SLICE, BG_SLICE] = (scale * imu.gyro_bias_walk) ** 2 * dt * eye
    return Q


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
