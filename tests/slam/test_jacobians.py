"""Every Jacobian of the filter against central finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.config import PLANT_CAMERA, CameraConfig
from gcs.geometry import (
    R_BC, euler_zyx_to_quat, project, quat_conjugate, quat_from_rotvec, quat_multiply, quat_to_rotation,
    quat_to_rotvec,
)
from gcs.inertial import strapdown_step
from gcs.slam.features import (
    inverse_depth_from_pixel, inverse_depth_to_xyz, projection_jacobian_normalized, ray_angles, ray_direction,
)
from gcs.config import ImuConfig
from gcs.slam.propagate import corrected_imu, imu_process_noise, imu_transition, left_jacobian_so3
from gcs.slam.state import (
    ACCEL_SCALE_SLICE, BA_SLICE, BG_SLICE, GYRO_MISALIGNMENT_SLICE, GYRO_SCALE_SLICE, IMU_DIM, INTRINSICS_SLICE,
    INVERSE_DEPTH, MOUNT_SLICE, P_SLICE, TD_SLICE, THETA_SLICE, V_SLICE, XYZ, Feature, State, augment, corrected_camera, remove_features,
)
from gcs.slam.update import predict

EPS = 1e-6
CAMERA = CameraConfig()


def numeric_jacobian(fn, x0: np.ndarray, eps: float = EPS) -> np.ndarray:
    """Central differences of ``fn`` at ``x0``: (len(fn(x0)), len(x0))."""
    cols = []
    for i in range(len(x0)):
        dx = np.zeros_like(x0)
        dx[i] = eps
        cols.append((fn(x0 + dx) - fn(x0 - dx)) / (2 * eps))
    return np.column_stack(cols)


def rotation_error(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """World-frame rotation vector δθ with ``q = exp(δθ) ⊗ q_ref``."""
    return quat_to_rotvec(quat_multiply(q, quat_conjugate(q_ref)))


def test_left_jacobian_so3():
    rng = np.random.default_rng(1)
    for phi in (rng.normal(size=3), np.array([1e-8, 0.0, 2e-8]), np.array([0.0, 0.0, 2.5])):
        base = quat_from_rotvec(phi)
        numeric = numeric_jacobian(lambda d, phi=phi, base=base: rotation_error(quat_from_rotvec(phi + d), base),
                                   np.zeros(3))
        np.testing.assert_allclose(left_jacobian_so3(phi), numeric, atol=1e-7)


def _corrected_inputs(f_m, w_m, b_a, b_g, s_a, s_g, m_g):
    """The model :func:`corrected_imu` documents, written out: ``(1 + s_a) ⊙ (f_m − b_a)`` and
    ``(I + [m_g]×) ((1 + s_g) ⊙ (ω_m − b_g))``."""
    w = (1.0 + s_g) * (w_m - b_g)
    return (1.0 + s_a) * (f_m - b_a), w + np.cross(m_g, w)


@pytest.mark.parametrize(("seed", "calibrated"), [(0, False), (1, False), (2, False), (3, True), (4, True), (5, True)])
def test_imu_transition_is_the_jacobian_of_the_strapdown_step(seed, calibrated):
    """Φ against the step's central differences, the IMU's scale corrections and gyro misalignment
    included (zero, as a unit taken as exact, or drawn as a plant's)."""
    rng = np.random.default_rng(seed)
    p, v = rng.normal(size=3), rng.normal(size=3)
    q = euler_zyx_to_quat(*rng.uniform(-1.0, 1.0, 3))
    b_a, b_g = 0.2 * rng.normal(size=3), 0.01 * rng.normal(size=3)
    s_a, s_g, m_g = ((0.02 * rng.normal(size=3), 0.01 * rng.normal(size=3), 0.005 * rng.normal(size=3)) if calibrated
                     else (np.zeros(3), np.zeros(3), np.zeros(3)))
    f_m = np.array([0.3, -0.5, 9.8]) + rng.normal(size=3)
    w_m = rng.normal(size=3)
    dt = 0.05  # long, so that second-order terms in dt would show

    def step(dx):
        q_true = quat_multiply(quat_from_rotvec(dx[3:6]), q)
        f, w = _corrected_inputs(f_m, w_m, b_a + dx[BA_SLICE], b_g + dx[BG_SLICE], s_a + dx[ACCEL_SCALE_SLICE],
                                 s_g + dx[GYRO_SCALE_SLICE], m_g + dx[GYRO_MISALIGNMENT_SLICE])
        p1, v1, q1 = strapdown_step(p + dx[0:3], v + dx[6:9], q_true, f, w, dt)
        return np.concatenate([p1, rotation_error(q1, q_nominal), v1, dx[9:IMU_DIM]])  # the biases and the calibration: constants

    state = State(0.0, np.eye(IMU_DIM))
    state.b_a, state.b_g, state.s_a, state.s_g, state.m_g = b_a, b_g, s_a, s_g, m_g
    f_B, omega_B, F_a, F_g = corrected_imu(state, f_m, w_m)
    np.testing.assert_allclose(np.concatenate([f_B, omega_B]), np.concatenate(_corrected_inputs(f_m, w_m, b_a, b_g, s_a, s_g, m_g)),
                               rtol=0, atol=1e-12)
    p_nominal, v_nominal, q_nominal = strapdown_step(p, v, q, f_B, omega_B, dt)
    numeric = numeric_jacobian(step, np.zeros(IMU_DIM))
    Phi = imu_transition(q, f_B, omega_B, dt, (F_a, F_g))
    np.testing.assert_allclose(Phi, numeric, atol=1e-7)
    if not calibrated:  # the calibration's own default: inputs only bias-corrected
        np.testing.assert_array_equal(imu_transition(q, f_B, omega_B, dt), Phi)


def test_an_imu_taken_as_exact_is_only_bias_corrected():
    """Zero scale corrections and misalignment leave the inputs ``a_m − b_a`` and ``ω_m − b_g``
    bit for bit (what keeps the ideal filter's figures)."""
    rng = np.random.default_rng(7)
    state = State(0.0, np.eye(IMU_DIM))
    state.b_a, state.b_g = rng.normal(size=3), rng.normal(size=3)
    f_m, w_m = rng.normal(size=3) * 9.8, rng.normal(size=3)
    f_B, omega_B, _, _ = corrected_imu(state, f_m, w_m)
    np.testing.assert_array_equal(f_B, f_m - state.b_a)
    np.testing.assert_array_equal(omega_B, w_m - state.b_g)


@pytest.mark.parametrize(("dt", "scale"), [(0.005, 1.0), (0.0123, 2.5)])
def test_imu_process_noise_is_the_discretised_densities(dt, scale):
    """Block by block, as :func:`imu_process_noise`'s docstring derives them."""
    imu = ImuConfig()
    var_a, var_g = (scale * imu.accel_noise_density) ** 2 * dt, (scale * imu.gyro_noise_density) ** 2 * dt
    expected = np.zeros((IMU_DIM, IMU_DIM))
    I3 = np.eye(3)
    expected[V_SLICE, V_SLICE] = var_a * I3
    expected[P_SLICE, P_SLICE] = 0.25 * var_a * dt**2 * I3
    expected[P_SLICE, V_SLICE] = expected[V_SLICE, P_SLICE] = 0.5 * var_a * dt * I3
    expected[THETA_SLICE, THETA_SLICE] = var_g * I3
    expected[BA_SLICE, BA_SLICE] = (scale * imu.accel_bias_walk) ** 2 * dt * I3
    expected[BG_SLICE, BG_SLICE] = (scale * imu.gyro_bias_walk) ** 2 * dt * I3
    Q = imu_process_noise(imu, dt, scale)
    np.testing.assert_allclose(Q, expected, rtol=1e-12, atol=0)
    Q[0, 0] = -1.0  # the caller's copy: the next call is not changed by it
    np.testing.assert_allclose(imu_process_noise(imu, dt, scale), expected, rtol=1e-12, atol=0)


def random_state(rng: np.random.Generator) -> State:
    """A pose looking roughly along +x at features 1–4 m ahead, XYZ and inverse depth mixed."""
    state = State(0.0, np.eye(IMU_DIM))
    state.camera = CAMERA  # its calibration is in the state: the Jacobian has its columns
    state.p_B_in_W_m = rng.normal(scale=0.3, size=3) + np.array([0.0, 0.0, 1.0])
    state.q_WB = euler_zyx_to_quat(*rng.uniform(-0.2, 0.2, 3))
    R_WC = quat_to_rotation(state.q_WB) @ R_BC
    for i in range(6):
        ray_C = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), 1.0])
        point = state.p_B_in_W_m + R_WC @ ray_C * rng.uniform(1.0, 4.0)
        if i % 2:
            anchor = state.p_B_in_W_m + rng.normal(scale=0.2, size=3)
            d = point - anchor
            theta, phi, _ = ray_angles(d)
            value = np.array([*anchor, theta, phi, 1.0 / np.linalg.norm(d)])
            feature = Feature(i, INVERSE_DEPTH, value, np.zeros((15, 15), np.uint8), 0.5)
        else:
            feature = Feature(i, XYZ, point, np.zeros((15, 15), np.uint8), 0.5)
        augment(state, feature, np.zeros((feature.dim, IMU_DIM)), np.eye(feature.dim))
    return state


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_measurement_jacobian(seed):
    state = random_state(np.random.default_rng(seed))

    def measure(dx):
        trial = state.copy_nominal()
        trial.inject(dx)
        return predict(trial, trial.features, trial.camera).uv.reshape(-1)

    prediction = predict(state, state.features, CAMERA)
    assert prediction.in_front.all()
    numeric = numeric_jacobian(measure, np.zeros(state.dim))
    np.testing.assert_allclose(prediction.H, numeric, rtol=1e-5, atol=1e-4)


def test_a_prediction_cut_to_the_features_kept_is_the_prediction_of_the_reduced_state():
    state = random_state(np.random.default_rng(7))
    prediction = predict(state, state.features, CAMERA)
    keep = np.array([True, False, True, True, False, True])
    columns = remove_features(state, {f.id for f, k in zip(state.features, keep, strict=True) if not k})
    assert columns.shape == (IMU_DIM + 27,) and columns.sum() == state.dim
    cut = prediction.subset(keep, columns)
    again = predict(state, state.features, CAMERA)
    np.testing.assert_array_equal(cut.uv, again.uv)
    np.testing.assert_array_equal(cut.H, again.H)
    np.testing.assert_array_equal(cut.in_front, again.in_front)


def test_inverse_depth_measurement_is_the_point_projection():
    state = random_state(np.random.default_rng(5))
    prediction = predict(state, state.features, CAMERA)
    R_CW = (quat_to_rotation(state.q_WB) @ R_BC).T
    for i, f in enumerate(state.features):
        point = inverse_depth_to_xyz(f.value)[0] if f.kind == INVERSE_DEPTH else f.value
        np.testing.assert_allclose(prediction.uv[i], project(R_CW @ (point - state.p_B_in_W_m), CAMERA)[0], atol=1e-9)


def test_projection_jacobian_normalized():
    xy = np.array([[0.3, -0.2], [-0.6, 0.4], [0.0, 0.0]])
    J = projection_jacobian_normalized(xy, CAMERA)
    for i, point in enumerate(xy):
        numeric = numeric_jacobian(lambda p: project(np.array([[p[0], p[1], 1.0]]), CAMERA)[0], point)
        np.testing.assert_allclose(J[i], numeric, rtol=1e-6, atol=1e-5)


def test_ray_angles_round_trip_and_jacobian():
    rng = np.random.default_rng(3)
    for _ in range(5):
        d = rng.normal(size=3)
        theta, phi, J = ray_angles(d)
        np.testing.assert_allclose(ray_direction(np.array([theta]), np.array([phi]))[0], d / np.linalg.norm(d),
                                   atol=1e-12)
        numeric = numeric_jacobian(lambda x: np.array(ray_angles(x)[:2]), d)
        np.testing.assert_allclose(J, numeric, rtol=1e-6, atol=1e-7)


def test_inverse_depth_to_xyz_jacobian():
    y = np.array([0.1, -0.2, 1.0, 0.3, -0.1, 0.7])
    _, J = inverse_depth_to_xyz(y)
    np.testing.assert_allclose(J, numeric_jacobian(lambda x: inverse_depth_to_xyz(x)[0], y), rtol=1e-6, atol=1e-6)


def test_inverse_depth_from_pixel_jacobians_and_ray():
    p_B_in_W_m = np.array([0.2, -0.1, 1.0])
    q = euler_zyx_to_quat(0.05, -0.1, 0.4)
    uv = np.array([410.0, 95.0])
    y, J_imu, J_uv = inverse_depth_from_pixel(p_B_in_W_m, quat_to_rotation(q), uv, CAMERA, 0.5)
    # the ray projects back onto the pixel
    R_CW = (quat_to_rotation(q) @ R_BC).T
    point = inverse_depth_to_xyz(y)[0]
    np.testing.assert_allclose(project(R_CW @ (point - p_B_in_W_m), CAMERA)[0], uv, atol=1e-6)

    def from_error(dx):  # the body's error and the camera's calibration's
        q_true = quat_multiply(quat_from_rotvec(dx[3:6]), q)
        camera = corrected_camera(CAMERA, dx[MOUNT_SLICE], dx[INTRINSICS_SLICE])
        return inverse_depth_from_pixel(p_B_in_W_m + dx[0:3], quat_to_rotation(q_true), uv, camera, 0.5)[0]

    np.testing.assert_allclose(J_imu, numeric_jacobian(from_error, np.zeros(IMU_DIM)), rtol=1e-5, atol=1e-6)
    numeric_uv = numeric_jacobian(
        lambda z: inverse_depth_from_pixel(p_B_in_W_m, quat_to_rotation(q), z, CAMERA, 0.5)[0], uv, eps=1e-3
    )
    np.testing.assert_allclose(J_uv, numeric_uv, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("camera", [CAMERA, PLANT_CAMERA], ids=["default", "lever"])
def test_measurement_jacobian_at_the_exposure_carries_the_time_offset(seed, camera):
    """A frame is measured from the pose ``t_d`` before the state's time: its Jacobian w.r.t. the
    state's error (the time offset's and the velocity's columns too) is the derivative of the
    pixels of the rewound pose, and a correction injected at exposure moves that pose alike."""
    rng = np.random.default_rng(seed)
    state = random_state(rng)
    state.camera = camera
    state.v_B_in_W_mps = rng.normal(scale=1.0, size=3)
    state.omega_B = rng.normal(scale=0.5, size=3)
    state.t_d_s = 0.03

    def rewound_after(dx):  # the error is the state's, at its own time; then rewound
        trial = state.copy_nominal()
        trial.inject(dx)
        trial.to_exposure()
        return predict(trial, trial.features, trial.camera).uv.reshape(-1)

    at_exposure = state.copy_nominal()
    at_exposure.to_exposure()

    def injected_at_exposure(dx):
        trial = at_exposure.copy_nominal()
        trial.inject(dx)
        return predict(trial, trial.features, trial.camera).uv.reshape(-1)

    prediction = predict(at_exposure, at_exposure.features, camera)
    assert prediction.in_front.all() and np.any(prediction.H[:, TD_SLICE])
    zero = np.zeros(state.dim)
    np.testing.assert_allclose(prediction.H, numeric_jacobian(rewound_after, zero), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(prediction.H, numeric_jacobian(injected_at_exposure, zero), rtol=1e-5, atol=1e-4)
    # and back at the state's time, the pose is where it was
    at_exposure.from_exposure()
    np.testing.assert_allclose(at_exposure.p_B_in_W_m, state.p_B_in_W_m, atol=1e-15)
    np.testing.assert_allclose(at_exposure.q_WB, state.q_WB, atol=1e-15)
