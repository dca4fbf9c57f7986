"""Propagation with the IMU as control input ``u = [f_B, ω_B]`` (paper eq. 7–8).

Each IMU sample advances the nominal state with :func:`gcs.inertial.strapdown_step` (the same
integration as the simulator and dead reckoning) after correcting it by the state's estimates of
the unit's biases, scale factors and gyro misalignment (:func:`corrected_imu`), and the error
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
from gcs.slam.state import (
    ACCEL_SCALE_SLICE, BA_SLICE, BG_SLICE, GYRO_MISALIGNMENT_SLICE, GYRO_SCALE_SLICE, IMU_DIM, P_SLICE, THETA_SLICE,
    V_SLICE, State, propagate_covariance,
)


# First indices of the IMU error blocks, as ints: numba freezes int globals, not slices.
_P0, _TH0, _V0, _BA0, _BG0 = P_SLICE.start, THETA_SLICE.start, V_SLICE.start, BA_SLICE.start, BG_SLICE.start
_SA0, _SG0, _MG0 = ACCEL_SCALE_SLICE.start, GYRO_SCALE_SLICE.start, GYRO_MISALIGNMENT_SLICE.start


def corrected_imu(state: State, accel_mps2: np.ndarray, gyro_rad_s: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The body's specific force and rate from one sample, by the state's IMU calibration, and
    their Jacobians w.r.t. that calibration's errors.

    ``f_B = (1 + s_a) ⊙ (a_m − b_a)`` and ``ω_B = (I + [m_g]×) ((1 + s_g) ⊙ (ω_m − b_g))``: the
    inverse, to first order in the misalignment, of the unit's ``y = diag(1 + s) R(δ)ᵀ x + b``
    (:mod:`gcs.sim.imu`), with ``s_a ≈ −s``. With ``u = a_m − b_a``, ``w = (1 + s_g) ⊙ (ω_m − b_g)``::

        ∂f/∂[δb_a, δs_a] = [−diag(1 + s_a), diag(u)]
        ∂ω/∂[δb_g, δs_g, δm_g] = [−(I + [m_g]×) diag(1 + s_g), (I + [m_g]×) diag(ω_m − b_g), −[w]×]

    The accelerometer's misalignment is not a state: at the AR.Drone's small tilts the specific
    force in B is nearly gravity's, so it reads as a constant bias on x and y that ``b_a``
    takes (:func:`gcs.sim.perturb.real_world` widens its prior by it).

    Args:
        accel_mps2, gyro_rad_s: (3,) a sample's specific force [m/s²] and rate [rad/s] in the sensor's axes.

    Returns:
        ``(f_B (3,), ω_B (3,), F_a (3, 6), F_g (3, 9))``; exactly ``a_m − b_a`` and ``ω_m − b_g``
        while the calibration is zero (a unit taken as known).
    """
    u_a = np.asarray(accel_mps2, dtype=float) - state.b_a
    u_g = np.asarray(gyro_rad_s, dtype=float) - state.b_g
    return _corrected(u_a, u_g, state.s_a, state.s_g, state.m_g)


@njit(cache=True)
def _corrected(u_a: np.ndarray, u_g: np.ndarray, s_a: np.ndarray, s_g: np.ndarray, m_g: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`corrected_imu` from the bias-corrected readings, compiled (numba): at every sample."""
    F_a = np.zeros((3, 6))
    F_g = np.zeros((3, 9))
    f = np.empty(3)
    w = np.empty(3)
    for i in range(3):
        f[i] = u_a[i] if s_a[i] == 0.0 else (1.0 + s_a[i]) * u_a[i]
        w[i] = u_g[i] if s_g[i] == 0.0 else (1.0 + s_g[i]) * u_g[i]
        F_a[i, i] = -(1.0 + s_a[i])
        F_a[i, 3 + i] = u_a[i]
    mx, my, mz = m_g[0], m_g[1], m_g[2]
    # G = I + [m]×
    G = np.array([[1.0, -mz, my], [mz, 1.0, -mx], [-my, mx, 1.0]])
    if mx == 0.0 and my == 0.0 and mz == 0.0:
        omega = w.copy()
    else:
        omega = G @ w
    for i in range(3):
        for j in range(3):
            F_g[i, j] = -G[i, j] * (1.0 + s_g[j])
            F_g[i, 3 + j] = G[i, j] * u_g[j]
    # −[w]×
    F_g[0, 7], F_g[0, 8] = w[2], -w[1]
    F_g[1, 6], F_g[1, 8] = -w[2], w[0]
    F_g[2, 6], F_g[2, 7] = w[1], -w[0]
    return f, omega, F_a, F_g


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


def imu_transition(q_WB: np.ndarray, f_B: np.ndarray, omega_B: np.ndarray, dt: float,
                   input_jacobians: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Error-state transition Φ (32 × 32) of one :func:`strapdown_step` with corrected inputs
    (the calibration is constant: its rows are the identity's).

    With ``f``, ``ω`` the corrected inputs (:func:`corrected_imu`), ``F_a = ∂f/∂[δb_a, δs_a]``,
    ``F_g = ∂ω/∂[δb_g, δs_g, δm_g]``, ``R = R(q̂_WB)`` and the world-frame attitude error
    (``R_true = (I + [δθ]×) R``), the step ``a = R f + g``, ``p' = p + v dt + ½ a dt²``,
    ``v' = v + a dt``, ``R' = R Exp(ω dt)`` differentiates to::

        ∂a/∂δθ = −[R f]×          ∂a/∂[δb_a, δs_a] = R F_a
        δθ' = δθ + R J_l(ω dt) dt F_g [δb_g, δs_g, δm_g]   (Exp(ω dt) J_r = J_l, so R' J_r = R J_l)
        δp' = δp + δv dt + ½ (∂a) dt²,   δv' = δv + (∂a) dt

    Args:
        q_WB: (4,) attitude at the start of the step.
        f_B: (3,) corrected specific force [m/s²].
        omega_B: (3,) corrected body rate [rad/s].
        dt: step [s].
        input_jacobians: ``(F_a (3, 6), F_g (3, 9))`` from :func:`corrected_imu`; ``None``: those
            of a calibration of zero, whose inputs are just bias-corrected (``F_a = [−I, diag(f)]``).
    """
    if input_jacobians is None:
        zero = np.zeros(3)
        _, _, F_a, F_g = _corrected(np.asarray(f_B, dtype=float), np.asarray(omega_B, dtype=float), zero, zero, zero)
    else:
        F_a, F_g = input_jacobians
    return _transition(quat_to_rotation(q_WB), np.asarray(f_B, dtype=float), np.asarray(omega_B, dtype=float), dt,
                       F_a, F_g)


@njit(cache=True)
def _transition(R: np.ndarray, f_B: np.ndarray, omega_B: np.ndarray, dt: float, F_a: np.ndarray,
                F_g: np.ndarray) -> np.ndarray:
    """:func:`imu_transition` from ``R = R(q̂_WB)``, compiled (numba): 32 × 32 is small enough that
    numpy's per-call cost would dominate at every IMU sample."""
    a = R @ f_B
    ax, ay, az = a[0], a[1], a[2]
    h = 0.5 * dt * dt
    # ∂a/∂δθ = −[a]× = [[0, az, −ay], [−az, 0, ax], [ay, −ax, 0]]
    da = np.array([[0.0, az, -ay], [-az, 0.0, ax], [ay, -ax, 0.0]])
    RJ = R @ left_jacobian_so3(omega_B * dt)
    # The inputs' columns: f's on δb_a then δs_a, ω's on δb_g, δs_g, δm_g.
    accel_cols = (_BA0, _BA0 + 1, _BA0 + 2, _SA0, _SA0 + 1, _SA0 + 2)
    gyro_cols = (_BG0, _BG0 + 1, _BG0 + 2, _SG0, _SG0 + 1, _SG0 + 2, _MG0, _MG0 + 1, _MG0 + 2)
    Phi = np.eye(IMU_DIM)
    for i in range(3):
        Phi[_P0 + i, _V0 + i] = dt
        for j in range(3):
            # rows δp and δv, column δθ: ½dt² ∂a/∂δθ and dt ∂a/∂δθ
            Phi[_P0 + i, _TH0 + j] = h * da[i, j]
            Phi[_V0 + i, _TH0 + j] = dt * da[i, j]
        for c in range(6):
            RF = R[i, 0] * F_a[0, c] + R[i, 1] * F_a[1, c] + R[i, 2] * F_a[2, c]
            Phi[_P0 + i, accel_cols[c]] = h * RF
            Phi[_V0 + i, accel_cols[c]] = dt * RF
        for c in range(9):
            Phi[_TH0 + i, gyro_cols[c]] = dt * (RJ[i, 0] * F_g[0, c] + RJ[i, 1] * F_g[1, c] + RJ[i, 2] * F_g[2, c])
    return Phi


def imu_process_noise(imu: ImuConfig, dt: float, scale: float = 1.0) -> np.ndarray:
    """Discrete process noise Q (32 × 32) of one step from the continuous noise densities (none on
    the calibration, a constant).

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
        accel_mps2: (3,) measured specific force [m/s²] (gravity included), in the sensor's axes.
        gyro_rad_s: (3,) measured body rate [rad/s], in the sensor's axes.
        dt: step [s] (> 0).
        imu: noise densities.
        noise_scale: multiplies the noise standard deviations (e.g. across a gap).
    """
    f_B, omega_B, F_a, F_g = corrected_imu(state, accel_mps2, gyro_rad_s)
    Phi = _transition(quat_to_rotation(state.q_WB), f_B, omega_B, dt, F_a, F_g)
    Q = imu_process_noise(imu, dt, noise_scale)
    state.p_B_in_W_m, state.v_B_in_W_mps, state.q_WB = strapdown_step(state.p_B_in_W_m, state.v_B_in_W_mps, state.q_WB, f_B, omega_B, dt)
    state.omega_B = omega_B
    state.t_s += dt
    propagate_covariance(state, Phi, Q)
