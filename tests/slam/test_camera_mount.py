"""The camera beyond the AR.Drone's: a rotated, displaced mount and tangential distortion.

Against finite differences and OpenCV for a EuRoC-like camera (its IMU's x points up, the camera
sits centimetres off it, radial-tangential lens), and against today's figures for the default one.
"""

from __future__ import annotations

import numpy as np
import pytest

from gcs.config import CameraConfig, Config
from gcs.geometry import (
    camera_matrix,
    camera_mount,
    distortion_coefficients,
    level_attitude,
    project,
    quat_from_rotvec,
    quat_multiply,
    quat_to_rotation,
    undistort_normalized,
)
from gcs.slam.features import inverse_depth_from_pixel, inverse_depth_to_xyz, projection_jacobian_normalized, ray_angles
from gcs.slam.state import IMU_DIM, INVERSE_DEPTH, XYZ, Feature, State, augment
from gcs.slam.target import pose_from_target
from gcs.slam.update import camera_centre, camera_rotation, predict
from tests.slam.test_jacobians import numeric_jacobian, rotation_error

# EuRoC MAV cam0 as its sensor.yaml gives it: T_BS (rotation and translation in the IMU's frame),
# fu fv cu cv, radial-tangential k1 k2 p1 p2, 752 × 480.
EUROC_T_BS = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])
EUROC = CameraConfig(
    width_px=752, height_px=480, fx_px=458.654, fy_px=457.296, cx_px=367.215, cy_px=248.375,
    k1=-0.28340811, k2=0.07395907, p1=0.00019359, p2=1.76187114e-05, fps=20.0,
    R_BC=tuple(tuple(row) for row in EUROC_T_BS[:3, :3].tolist()), p_C_in_B_m=tuple(EUROC_T_BS[:3, 3].tolist()),
)


def euroc_state(rng: np.random.Generator) -> State:
    """A body with x up (as EuRoC's IMU at rest), a little off level, seeing XYZ and inverse-depth
    features 1–4 m ahead of its camera."""
    state = State(0.0, np.eye(IMU_DIM))
    state.camera = EUROC  # its calibration is in the state: the Jacobian has its columns
    R_BC, _ = camera_mount(EUROC)
    tilt = rng.normal(scale=0.1, size=3)
    state.q_WB = level_attitude(np.array([9.8, 0.0, 0.0]) + tilt, R_BC[:, 2])
    state.p_B_in_W_m = rng.normal(scale=0.3, size=3)
    p_C_in_W_m, R_WC = camera_centre(state, EUROC), camera_rotation(state, EUROC)
    for i in range(6):
        ray_C = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), 1.0])
        point = p_C_in_W_m + R_WC @ ray_C * rng.uniform(1.0, 4.0)
        if i % 2:
            anchor = p_C_in_W_m + rng.normal(scale=0.2, size=3)
            d = point - anchor
            theta, phi, _ = ray_angles(d)
            feature = Feature(i, INVERSE_DEPTH, np.array([*anchor, theta, phi, 1.0 / np.linalg.norm(d)]),
                              np.zeros((15, 15), np.uint8), 0.5)
        else:
            feature = Feature(i, XYZ, point, np.zeros((15, 15), np.uint8), 0.5)
        augment(state, feature, np.zeros((feature.dim, IMU_DIM)), np.eye(feature.dim))
    return state


def test_the_mount_puts_the_camera_where_t_bs_says():
    R_BC, p_C_in_B_m = camera_mount(EUROC)
    np.testing.assert_array_equal(R_BC, EUROC_T_BS[:3, :3])
    np.testing.assert_array_equal(p_C_in_B_m, EUROC_T_BS[:3, 3])
    assert not R_BC.flags.writeable and not p_C_in_B_m.flags.writeable  # cached: nobody may change it
    state = euroc_state(np.random.default_rng(0))
    R_WB = quat_to_rotation(state.q_WB)
    np.testing.assert_allclose(camera_centre(state, EUROC), state.p_B_in_W_m + R_WB @ EUROC_T_BS[:3, 3], atol=1e-15)
    # the image's down axis points down: the camera of a body with x up is upright
    assert camera_rotation(state, EUROC)[:, 1] @ [0, 0, 1] < -0.9


def test_radial_tangential_projection_is_opencvs_and_inverts():
    import cv2

    rng = np.random.default_rng(1)
    p_C = np.column_stack([rng.uniform(-1.2, 1.2, 200), rng.uniform(-0.8, 0.8, 200), rng.uniform(1, 5, 200)])
    uv = project(p_C, EUROC)
    ref, _ = cv2.projectPoints(p_C, np.zeros(3), np.zeros(3), camera_matrix(EUROC), distortion_coefficients(EUROC))
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 752) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
    assert inside.sum() > 100
    xy = undistort_normalized(uv[inside], EUROC)
    np.testing.assert_allclose(project(np.column_stack([xy, np.ones(len(xy))]), EUROC), uv[inside], atol=0.02)


def test_projection_jacobian_with_tangential_distortion():
    xy = np.array([[0.3, -0.2], [-0.6, 0.4], [0.0, 0.0], [0.8, 0.5]])
    J = projection_jacobian_normalized(xy, EUROC)
    for i, point in enumerate(xy):
        numeric = numeric_jacobian(lambda p: project(np.array([[p[0], p[1], 1.0]]), EUROC)[0], point)
        np.testing.assert_allclose(J[i], numeric, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_measurement_jacobian_of_a_rotated_displaced_camera(seed):
    state = euroc_state(np.random.default_rng(seed))

    def measure(dx):
        trial = state.copy_nominal()
        trial.inject(dx)
        return predict(trial, trial.features, trial.camera).uv.reshape(-1)

    prediction = predict(state, state.features, EUROC)
    assert prediction.in_front.all()
    np.testing.assert_allclose(prediction.H, numeric_jacobian(measure, np.zeros(state.dim)), rtol=1e-5, atol=1e-4)
    # and the pixels are the points seen from the camera centre, not from the body origin
    R_CW, p_C_in_W_m = camera_rotation(state, EUROC).T, camera_centre(state, EUROC)
    for i, f in enumerate(state.features):
        point = inverse_depth_to_xyz(f.value)[0] if f.kind == INVERSE_DEPTH else f.value
        np.testing.assert_allclose(prediction.uv[i], project(R_CW @ (point - p_C_in_W_m), EUROC)[0], atol=1e-9)


def test_a_new_feature_is_anchored_at_the_camera_centre_with_its_jacobians():
    rng = np.random.default_rng(4)
    state = euroc_state(rng)
    R_WB, uv = quat_to_rotation(state.q_WB), np.array([500.0, 120.0])
    y, J_imu, J_uv = inverse_depth_from_pixel(state.p_B_in_W_m, R_WB, uv, EUROC, 0.5)
    np.testing.assert_allclose(y[:3], camera_centre(state, EUROC), atol=1e-15)
    point = inverse_depth_to_xyz(y)[0]
    np.testing.assert_allclose(project(camera_rotation(state, EUROC).T @ (point - y[:3]), EUROC)[0], uv, atol=1e-3)

    def seen(dx):  # the feature made from the pose perturbed by [δp, δθ]
        R_true = quat_to_rotation(quat_multiply(quat_from_rotvec(dx[3:6]), state.q_WB))
        return inverse_depth_from_pixel(state.p_B_in_W_m + dx[0:3], R_true, uv, EUROC, 0.5)[0]

    numeric = numeric_jacobian(seen, np.zeros(6))
    np.testing.assert_allclose(J_imu[:, :6], numeric, rtol=1e-6, atol=1e-6)
    numeric_uv = numeric_jacobian(lambda z: inverse_depth_from_pixel(state.p_B_in_W_m, R_WB, z, EUROC, 0.5)[0], uv, eps=1e-3)
    np.testing.assert_allclose(J_uv, numeric_uv, rtol=1e-4, atol=1e-6)


def test_the_target_pose_of_a_displaced_camera_is_the_bodys():
    rng = np.random.default_rng(5)
    state = euroc_state(rng)
    p_C_in_W_m, R_WC = camera_centre(state, EUROC), camera_rotation(state, EUROC)
    grid = np.array([[0.0, 0.05 * i, 0.05 * j] for j in range(5) for i in range(7)])  # a board 1.5 m ahead
    corners_W = p_C_in_W_m + R_WC @ [0.0, 0.0, 1.5] + grid @ R_WC[:, [2, 0, 1]].T
    px = project((corners_W - p_C_in_W_m) @ R_WC, EUROC)
    p_B_in_W_m, q_WB, ordered, rms = pose_from_target(px, corners_W, EUROC)
    assert rms < 1e-4
    np.testing.assert_array_equal(ordered, px)
    np.testing.assert_allclose(p_B_in_W_m, state.p_B_in_W_m, atol=1e-6)
    np.testing.assert_allclose(rotation_error(q_WB, state.q_WB), np.zeros(3), atol=1e-6)


def test_level_attitude_puts_gravity_up_and_the_camera_heading_along_x():
    rng = np.random.default_rng(6)
    R_BC, _ = camera_mount(EUROC)
    for _ in range(20):
        f_B = rng.normal(size=3) * 9.81
        R_WB = quat_to_rotation(level_attitude(f_B, R_BC[:, 2]))
        np.testing.assert_allclose(R_WB @ f_B, [0, 0, np.linalg.norm(f_B)], atol=1e-9)
        axis_W = R_WB @ R_BC[:, 2]
        assert abs(axis_W[1]) < 1e-9 and axis_W[0] > 0  # seen from above, the camera looks along x
    # a camera looking straight up leaves the heading to the body axis nearest the horizontal
    R_WB = quat_to_rotation(level_attitude(np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, 1.0])))
    np.testing.assert_allclose(R_WB @ [0, 0, 1], [0, 0, 1], atol=1e-12)
    with pytest.raises(ValueError):
        level_attitude(np.zeros(3), R_BC[:, 2])


# `gcs eval --ideal --scenario corridor --seed 0 --duration 3` (the ideal drone, altitude held on
# its ultrasound, the iterated vision update): the default camera, however the camera model is generalised, must give these
# figures. Within 1e-4: the last digits differ between CPUs (BLAS and SIMD sum in different orders),
# a change of the model moves more. (The calibration in the state, the camera's and the IMU's, 15 → 32 IMU-block
# entries with zero variance here, changes nothing: the same figures.)
BEFORE_EKF = {"ate_rmse_m": 0.013397, "ate_rmse_se3_m": 0.006731, "rpe_m": 0.012412, "drift_percent": 0.867116,
              "final_error_m": 0.008526, "nees_mean": 2.726975, "samples": 89}
BEFORE_IMU = {"ate_rmse_m": 0.228505, "final_error_m": 0.520595}


@pytest.mark.slow
def test_the_default_camera_gives_todays_figures():
    from gcs.eval.run import fly
    from gcs.eval.scoring import report

    result = report(fly(Config(), "corridor", 0, 3.0))
    assert {k: result["ekf"][k] for k in BEFORE_EKF} == pytest.approx(BEFORE_EKF, rel=1e-4)
    assert {k: result["imu"][k] for k in BEFORE_IMU} == pytest.approx(BEFORE_IMU, rel=1e-4)
