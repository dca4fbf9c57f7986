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
from numba import njit

from gcs.config import ImuConfig
from gcs.geometry import quat_to_rotation
from gcs.inertial import strapdown_step
from gcs.slam.state import BA_SLICE, BG_SLICE, IMU_DIM, P_SLICE, THETA_SLICE, V_SLICE, State, propagate_covariance


# First indices of the IMU error blocks, as ints: numba freezes int globals, not slices.
_P0, _TH0, _V0, _BA0, _BG0 = P_SLICE.start, THETA_SLICE.start, V_SLICE.start, BA_SLICE.start, BG_SLICE.start


@njit(cache=True)
def left_jacobian_so3(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): ``Exp(φ + δ) ≈ Exp(J_l(φ) δ) Exp(φ)``.

    ``J_l = I + (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×²``, θ = |φ| (series below 1e-6).
    Compiled (numba): it is evaluated at every IMU sample.
    """
    x, y, z = phi[0], phi[1], phi[2]
    theta2 = x * x + y * y + z * z
    theta = math.sqrt(theta2)
    if theta < 1e-6:
        a, b = 0.5, 1.0 / 6.0
    else:
        a, b = (1.0 - math.cos(theta)) / theta2, (theta - math.sin(theta)) / (theta2 * theta)
    c = 1.0 - b * theta2  # [φ]×² = φφᵀ − θ² I
    J = np.empty((3, 3))
    J[0, 0], J[0, 1], J[0, 2] = c + b * x * x, b * x * y - a * z, b * x * z + a * y
    J[1, 0], J[1, 1], J[1, 2] = b * x * y + a * z, c + b * y * y, b * y * z - a * x
    J[2, 0], J[2, 1], J[2, 2] = b * x * z - a * y, b * y * z + a * x, c + b * z * z
    return J


def imu_transition(q_WB: np.ndarray, f_B: np.ndarray, omega_B: np.ndarray, dt: float) -> np.ndarray:
    """Error-state transition Φ (23 × 23) of one :func:`strapdown_step` with bias-corrected inputs
    (the camera's calibration is constant: its rows are the identity's).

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
    return _transition(quat_to_rotation(q_WB), np.asarray(f_B, dtype=float), np.asarray(omega_B, dtype=float), dt)


@njit(cache=True)
def _transition(R: np.ndarray, f_B: np.ndarray, omega_B: np.ndarray, dt: float) -> np.ndarray:
    """:func:`imu_transition` from ``R = R(q̂_WB)``, compiled (numba): 23 × 23 is small enough that
    numpy's per-call cost would dominate at every IMU sample."""
    a = R @ f_B
    ax, ay, az = a[0], a[1], a[2]
    h = 0.5 * dt * dt
    # ∂a/∂δθ = −[a]× = [[0, az, −ay], [−az, 0, ax], [ay, −ax, 0]]
    da = np.array([[0.0, az, -ay], [-az, 0.0, ax], [ay, -ax, 0.0]])
    RJ = R @ left_jacobian_so3(omega_B * dt)
    Phi = np.eye(IMU_DIM)
    for i in range(3):
        Phi[_P0 + i, _V0 + i] = dt
        for j in range(3):
            # rows δp and δv, columns δθ and δb_a: [½dt² ∂a/∂δθ, −½dt² R] and [dt ∂a/∂δθ, −dt R]
            Phi[_P0 + i, _TH0 + j] = h * da[i, j]
            Phi[_P0 + i, _BA0 + j] = -h * R[i, j]
            Phi[_V0 + i, _TH0 + j] = dt * da[i, j]
            Phi[_V0 + i, _BA0 + j] = -dt * R[i, j]
            Phi[_TH0 + i, _BG0 + j] = -dt * RJ[i, j]
    return Phi


def imu_process_noise(imu: ImuConfig, dt: float, scale: float = 1.0) -> np.ndarray:
    """Discrete process noise Q (23 × 23) of one step from the continuous noise densities (none on
    the camera's calibration, a constant).

    A sample's white noise has σ = density/√dt (see :mod:`gcs.sim.imu`); it enters like a bias
    held for ``dt``: ``δv += −R n_a dt``, ``δp += −½ R n_a dt²``, ``δθ += −R n_g dt``; the biases
    random-walk by ``walk·√dt``. Covariances: ``σ_a² dt² = density_a² dt`` and so on (the
    rotation R drops out of the isotropic blocks).

    Args:
        scale: multiplies every standard deviation (gaps, tuning).
    """
    return _noise(*_noise_terms(imu, scale), dt)


@njit(cache=True)
def _noise(A: np.ndarray, B: np.ndarray, C: np.ndarray, dt: float) -> np.ndarray:
    """``Q(dt) = dt (A + dt (B + dt C))``, compiled (numba): one pass instead of five numpy calls."""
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
    state.p_B_in_W_m, state.v_B_in_W_mps, state.q_WB = strapdown_step(state.p_B_in_W_m, state.v_B_in_W_mps, state.q_WB, f_B, omega_B, dt)
    state.omega_B = omega_B
    state.t_s += dt
    propagate_covariance(state, Phi, Q)
