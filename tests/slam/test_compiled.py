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


def _transition_reference(q_WB, f_B, omega_B, dt, F_a=None, F_g=None):
    """Φ with the inputs' Jacobians ``F_a`` (3, 6) and ``F_g`` (3, 9); ``None``: a calibration of zero."""
    skew = lambda x: np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])  # noqa: E731
    F_a = np.hstack([-np.eye(3), np.diag(f_B)]) if F_a is None else F_a
    F_g = np.hstack([-np.eye(3), np.diag(omega_B), -skew(omega_B)]) if F_g is None else F_g
    R = quat_to_rotation(q_WB)
    da = -skew(R @ f_B)
    accel, gyro = np.r_[9:12, 23:26], np.r_[12:15, 26:32]
    Phi = np.eye(IMU_DIM)
    Phi[0:3, 3:6], Phi[0:3, 6:9], Phi[0:3, accel] = 0.5 * dt * dt * da, dt * np.eye(3), 0.5 * dt * dt * R @ F_a
    Phi[6:9, 3:6], Phi[6:9, accel] = dt * da, dt * R @ F_a
    Phi[3:6, gyro] = dt * R @ _left_jacobian_reference(omega_B * dt) @ F_g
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
        F_a, F_g = rng.normal(size=(3, 6)), rng.normal(size=(3, 9))
        np.testing.assert_allclose(imu_transition(q, f_B, omega_B, dt, (F_a, F_g)),
                                   _transition_reference(q, f_B, omega_B, dt, F_a, F_g), rtol=1e-12, atol=1e-15)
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


def _predict_reference(state, features, camera):
    """The stacked-numpy prediction that the compiled kernels replaced: ``(uv, H, in_front)``."""
    from gcs.geometry import R_BC, project

    R_WC = quat_to_rotation(state.q_WB) @ R_BC
    n = len(features)
    idp = np.array([f.kind == "inverse_depth" for f in features])
    y = np.array([np.r_[f.value, np.zeros(6 - len(f.value))] for f in features])
    s_t, c_t, s_p, c_p = np.sin(y[:, 3]), np.cos(y[:, 3]), np.sin(y[:, 4]), np.cos(y[:, 4])
    m = np.column_stack([c_p * s_t, -s_p, c_p * c_t]) @ R_BC.T
    dm_t = np.column_stack([c_p * c_t, 0 * c_p, -c_p * s_t]) @ R_BC.T
    dm_p = np.column_stack([-s_p * s_t, -c_p, -s_p * c_t]) @ R_BC.T
    rho = np.where(idp, y[:, 5], 1.0)
    h_W = np.where(idp[:, None], y[:, 5:6] * (y[:, :3] - state.p_B_in_W_m) + m, y[:, :3] - state.p_B_in_W_m)
    h_C = h_W @ R_WC
    in_front = h_C[:, 2] > 0.1 * np.linalg.norm(h_C, axis=1)
    uv, H = np.zeros((n, 2)), np.zeros((2 * n, state.dim))
    for i in np.flatnonzero(in_front):
        x, yy, z = h_C[i] / h_C[i, 2]
        r2 = x * x + yy * yy
        d, dd = 1 + camera.k1 * r2 + camera.k2 * r2 * r2, 2 * (camera.k1 + 2 * camera.k2 * r2)
        J_uv_xy = np.array([[camera.fx_px * (d + x * x * dd), camera.fx_px * x * yy * dd],
                            [camera.fy_px * x * yy * dd, camera.fy_px * (d + yy * yy * dd)]])
        J_xy_h = np.array([[1 / h_C[i, 2], 0, -x / h_C[i, 2]], [0, 1 / h_C[i, 2], -yy / h_C[i, 2]]])
        J = J_uv_xy @ J_xy_h @ R_WC.T
        hw = h_W[i]
        skew = np.array([[0, -hw[2], hw[1]], [hw[2], 0, -hw[0]], [-hw[1], hw[0], 0]])
        rows, o = slice(2 * i, 2 * i + 2), features[i].offset
        H[rows, 0:3], H[rows, 3:6] = -J * rho[i], J @ skew
        # the camera's calibration: its mount ∂uv/∂h_C [h_C]×, its intrinsics [[x_d, 0, 1, 0], [0, y_d, 0, 1]]
        hc = h_C[i]
        H[rows, 16:19] = J_uv_xy @ J_xy_h @ np.array([[0, -hc[2], hc[1]], [hc[2], 0, -hc[0]], [-hc[1], hc[0], 0]])
        H[rows, 19:23] = [[d * x, 0, 1, 0], [0, d * yy, 0, 1]]
        if idp[i]:
            H[rows, o : o + 6] = np.column_stack([rho[i] * J, J @ dm_t[i], J @ dm_p[i], J @ (y[i, :3] - state.p_B_in_W_m)])
        else:
            H[rows, o : o + 3] = J
        uv[i] = project(h_C[i][None], camera)[0]
    return uv, H, in_front


def test_compiled_prediction_equals_numpy():
    from gcs.config import CameraConfig
    from gcs.slam.update import predict
    from tests.slam.test_jacobians import random_state

    camera = CameraConfig()
    for seed in range(4):
        state = random_state(np.random.default_rng(seed))
        state.features[2].value = 2.0 * state.p_B_in_W_m - state.features[2].value  # behind the camera
        prediction = predict(state, state.features, camera)
        uv, H, in_front = _predict_reference(state, state.features, camera)
        np.testing.assert_array_equal(prediction.in_front, in_front)
        assert not in_front.all()
        np.testing.assert_allclose(prediction.uv, uv, rtol=1e-13, atol=1e-10)
        np.testing.assert_allclose(prediction.H, H, rtol=1e-12, atol=1e-10)
        subset = predict(state, state.features[1:4], camera, jacobian=False)
        np.testing.assert_allclose(subset.uv, uv[1:4], rtol=1e-13, atol=1e-10)
        assert subset.H.shape == (0, state.dim)


def test_compiled_symmetric_sum_equals_numpy():
    from gcs.slam.state import _plus_symmetric_part

    rng = np.random.default_rng(3)
    M, X = rng.normal(size=(40, 40)), rng.normal(size=(40, 40))
    P = 0.5 * (M + M.T)
    total, finite = _plus_symmetric_part(P, X)
    np.testing.assert_array_equal(total, (X + X.T) + P)
    assert finite and np.array_equal(total, total.T)
    X[3, 7] = np.inf
    assert not _plus_symmetric_part(P, X)[1]


def test_compiled_map_points_and_jacobians_equal_numpy():
    """Eq. 12 with ρ clamped, and [I, m_θ/ρ, m_φ/ρ, −m/ρ²] ([I 0] for XYZ), as numpy computes them."""
    from gcs.geometry import R_BC
    from gcs.slam.features import feature_points_and_jacobians, feature_points_W
    from gcs.slam.state import INVERSE_DEPTH, XYZ, Feature

    rng = np.random.default_rng(4)
    patch = np.zeros((31, 31), np.uint8)
    features = [Feature(i, INVERSE_DEPTH, np.r_[rng.normal(size=3), rng.uniform(-1, 1, 2), rho], patch, 0.5)
                for i, rho in enumerate([0.5, 2.0, 1e-4, -0.3])]
    features.insert(2, Feature(9, XYZ, rng.normal(size=3), patch, 0.5))
    points, J = feature_points_and_jacobians(features, 0.01)
    np.testing.assert_array_equal(points, feature_points_W(features, 0.01))
    for f, p, Jf in zip(features, points, J, strict=True):
        if f.kind == XYZ:
            np.testing.assert_array_equal(p, f.value)
            np.testing.assert_array_equal(Jf, np.eye(3, 6))
            continue
        x, y, z, theta, phi, rho = f.value
        rho = max(rho, 0.01)
        m = R_BC @ [np.cos(phi) * np.sin(theta), -np.sin(phi), np.cos(phi) * np.cos(theta)]
        dm_t = R_BC @ [np.cos(phi) * np.cos(theta), 0.0, -np.cos(phi) * np.sin(theta)]
        dm_p = R_BC @ [-np.sin(phi) * np.sin(theta), -np.cos(phi), -np.sin(phi) * np.cos(theta)]
        np.testing.assert_allclose(p, [x, y, z] + m / rho, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(Jf, np.column_stack([np.eye(3), dm_t / rho, dm_p / rho, -m / rho**2]),
                                   rtol=1e-14, atol=1e-14)


def _warp_maps_reference(points_W, views, p_C_in_W_m, R_WC, camera):
    """The stacked-numpy warp maps that the compiled kernels replaced."""
    from gcs.geometry import project
    from gcs.slam.features import MAX_WARP_SCALE, WARP_STEP_PX

    ref_p, rays_W = np.array([v.p_C_in_W_m for v in views]), np.array([v.rays_W for v in views])
    to_point = points_W - ref_p
    dist = np.linalg.norm(to_point, axis=1)
    normal = to_point / np.maximum(dist, 1e-9)[:, None]
    along = np.einsum("nkj,nj->nk", rays_W, normal)
    lam = dist[:, None] / np.where(along > 1e-6, along, np.nan)
    h_C = (ref_p[:, None, :] + lam[:, :, None] * rays_W - p_C_in_W_m) @ R_WC
    front = np.all(h_C[:, :, 2] > 1e-6, axis=1) & np.all(np.isfinite(lam), axis=1)
    uv_now = np.full((len(views), 3, 2), np.nan)
    uv_now[front] = project(h_C[front].reshape(-1, 3), camera).reshape(-1, 3, 2)
    A = np.stack([uv_now[:, 1] - uv_now[:, 0], uv_now[:, 2] - uv_now[:, 0]], axis=2) / WARP_STEP_PX
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    A[~(np.isfinite(det) & (det > MAX_WARP_SCALE**-2) & (det < MAX_WARP_SCALE**2))] = np.nan
    return A


def test_compiled_warp_maps_equal_numpy():
    """Views from around the points, some behind the current camera, some scaled past the limit."""
    from gcs.config import CameraConfig
    from gcs.geometry import R_BC, euler_zyx_to_quat
    from gcs.slam.features import patch_view, warp_templates

    camera = CameraConfig()
    rng = np.random.default_rng(5)
    points = np.column_stack([rng.uniform(1.0, 6.0, 30), rng.uniform(-2, 2, 30), rng.uniform(0, 2, 30)])
    views = []
    for point in points:
        p_ref = point - np.array([rng.uniform(0.2, 5.0), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5)])
        R_ref = quat_to_rotation(euler_zyx_to_quat(*rng.uniform(-0.3, 0.3, 3))) @ R_BC
        views.append(patch_view(p_ref, R_ref, rng.uniform([50, 50], [590, 310]), camera))
    p_now = np.array([0.5, 0.0, 1.0])
    R_now = quat_to_rotation(euler_zyx_to_quat(0.1, -0.05, 0.2)) @ R_BC
    got = warp_templates(points, views, p_now, R_now, camera)
    want = _warp_maps_reference(points, views, p_now, R_now, camera)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert 5 < np.isfinite(got[:, 0, 0]).sum() < 30


def test_sparse_rows_dot_is_the_dense_product():
    """On a measurement Jacobian's pattern (pose + one block per row pair), for C and F operands."""
    from gcs.slam.state import covariance_times, sparse_rows_dot

    rng = np.random.default_rng(6)
    n = IMU_DIM + 30
    H = np.zeros((10, n))
    H[:, :6] = rng.normal(size=(10, 6))
    for i in range(5):
        H[2 * i : 2 * i + 2, IMU_DIM + 6 * i : IMU_DIM + 6 * i + 6] = rng.normal(size=(2, 6))
    M = rng.normal(size=(n, n))
    state = State(0.0, M @ M.T)
    for B in (state.P, np.asfortranarray(rng.normal(size=(n, 7))), rng.normal(size=(n, 3))):
        np.testing.assert_allclose(sparse_rows_dot(H, B), H @ B, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(covariance_times(state, H), state.P @ H.T, rtol=1e-13, atol=1e-13)
