"""The numba-compiled kernels against the numpy code they replaced (kept here as the reference)."""

from __future__ import annotations

import numpy as np

from gcs.config import ImuConfig
from gcs.geometry import quat_to_rotation
from gcs.slam.propagate import imu_process_noise, imu_transition, left_jacobian_so3
from gcs.slam.state import IMU_DIM, State, propagate_covariance


def _left_jacobian_reference(phi: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(phi)
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if theta < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return np.eye(3) + (1 - np.cos(theta)) / theta**2 * K + (theta - np.sin(theta)) / theta**3 * K @ K


def _transition_reference(q_WB, f_B, omega_B, dt):
    R = quat_to_rotation(q_WB)
    a = R @ f_B
    da = -np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    Phi = np.eye(IMU_DIM)
    Phi[0:3, 3:6], Phi[0:3, 6:9], Phi[0:3, 9:12] = 0.5 * dt * dt * da, dt * np.eye(3), -0.5 * dt * dt * R
    Phi[6:9, 3:6], Phi[6:9, 9:12] = dt * da, -dt * R
    Phi[3:6, 12:15] = -dt * R @ _left_jacobian_reference(omega_B * dt)
    return Phi


def test_compiled_imu_transition_and_noise_equal_numpy():
    rng = np.random.default_rng(0)
    imu = ImuConfig()
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        f_B, omega_B, dt = rng.normal(size=3) * 5, rng.normal(size=3) * rng.choice([1e-7, 1.0]), rng.uniform(1e-3, 0.03)
        np.testing.assert_allclose(left_jacobian_so3(omega_B * dt), _left_jacobian_reference(omega_B * dt),
                                   rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(imu_transition(q, f_B, omega_B, dt), _transition_reference(q, f_B, omega_B, dt),
                                   rtol=1e-12, atol=1e-15)
        A = np.zeros((IMU_DIM, IMU_DIM))
        var_a = imu.accel_noise_density**2
        A[6:9, 6:9], A[3:6, 3:6] = var_a * np.eye(3), imu.gyro_noise_density**2 * np.eye(3)
        A[9:12, 9:12], A[12:15, 12:15] = imu.accel_bias_walk**2 * np.eye(3), imu.gyro_bias_walk**2 * np.eye(3)
        B = np.zeros_like(A)
        B[0:3, 6:9] = B[6:9, 0:3] = 0.5 * var_a * np.eye(3)
        C = np.zeros_like(A)
        C[0:3, 0:3] = 0.25 * var_a * np.eye(3)
        np.testing.assert_allclose(imu_process_noise(imu, dt), A * dt + B * dt**2 + C * dt**3, rtol=1e-12, atol=0)


def test_compiled_imu_covariance_step_equals_numpy():
    rng = np.random.default_rng(1)
    M = rng.normal(size=(IMU_DIM, IMU_DIM))
    state = State(0.0, M @ M.T)
    Phi = np.eye(IMU_DIM) + 0.05 * rng.normal(size=(IMU_DIM, IMU_DIM))
    Q = np.diag(rng.uniform(1e-6, 1e-3, IMU_DIM))
    expected = Phi @ state.P @ Phi.T + Q
    propagate_covariance(state, Phi, Q)
    np.testing.assert_allclose(state.P, 0.5 * (expected + expected.T), rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(state.P, state.P.T)


def test_compiled_position_sigmas_equal_numpy():
    """Against the stacked numpy version: blocks gathered by fancy indexing, J P Jᵀ, eigvalsh;
    a NaN block is capped."""
    from gcs.slam.features import inverse_depth_jacobians, position_sigmas

    rng = np.random.default_rng(2)
    dims = np.array([3, 6, 6, 3, 6])
    offsets = IMU_DIM + np.concatenate([[0], np.cumsum(dims)[:-1]])
    n = IMU_DIM + dims.sum()
    M = rng.normal(size=(n, n))
    P = M @ M.T / n
    y = np.column_stack([rng.normal(size=(5, 3)), rng.uniform(-1, 1, (5, 2)), rng.uniform(0.2, 2.0, 5)])
    J = np.zeros((5, 3, 6))
    J[:, :, :3] = np.eye(3)
    J[dims == 6] = inverse_depth_jacobians(y[dims == 6], y[dims == 6, 5])
    P[offsets[3], offsets[3]] = np.nan
    cov = np.array([J[i, :, :d] @ P[o : o + d, o : o + d] @ J[i, :, :d].T for i, (o, d) in enumerate(zip(offsets, dims))])
    cov = np.nan_to_num(0.5 * (cov + cov.transpose(0, 2, 1)), nan=100.0**2, posinf=100.0**2)
    expected = np.minimum(np.sqrt(np.clip(np.linalg.eigvalsh(cov)[:, -1], 0.0, None)), 100.0)
    got = position_sigmas(P, offsets, dims, J, 100.0)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    assert got[3] == 100.0
