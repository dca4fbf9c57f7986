"""Rotations and the camera model against independent constructions."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import geometry as g
from gcs.config import CameraConfig

angles = st.floats(-3.0, 3.0)
unit = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1)


def rot_x(a):
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def rot_y(a):
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rot_z(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@given(angles, st.floats(-1.5, 1.5), angles)
def test_euler_zyx_matches_composed_rotations(roll, pitch, yaw):
    q = g.euler_zyx_to_quat(roll, pitch, yaw)
    np.testing.assert_allclose(g.quat_to_rotation(q), rot_z(yaw) @ rot_y(pitch) @ rot_x(roll), atol=1e-12)
    np.testing.assert_allclose(g.quat_to_euler_zyx(q), [roll, pitch, yaw], atol=1e-9)


@given(unit, unit)
def test_product_is_matrix_product(a, b):
    qa, qb = g.quat_normalize(np.array(a)), g.quat_normalize(np.array(b))
    np.testing.assert_allclose(
        g.quat_to_rotation(g.quat_multiply(qa, qb)), g.quat_to_rotation(qa) @ g.quat_to_rotation(qb), atol=1e-12
    )
    np.testing.assert_allclose(g.quat_multiply(qa, g.quat_conjugate(qa)), [1, 0, 0, 0], atol=1e-12)


@given(unit)
def test_rotation_matrix_round_trip(a):
    q = g.quat_normalize(np.array(a))
    back = g.rotation_to_quat(g.quat_to_rotation(q))
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9  # q and -q: one rotation


@settings(max_examples=50)
@given(st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_rotvec_round_trip(v):
    v = np.array(v)
    if np.linalg.norm(v) >= np.pi:
        v = v / np.linalg.norm(v) * 3.0
    np.testing.assert_allclose(g.quat_to_rotvec(g.quat_from_rotvec(v)), v, atol=1e-9)


@given(unit)
def test_normalize_is_unit_with_non_negative_w_and_the_same_rotation(a):
    q = g.quat_normalize(np.array(a))
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[0] >= 0.0
    np.testing.assert_allclose(g.quat_to_rotation(q), g.quat_to_rotation(np.array(a) / np.linalg.norm(a)), atol=1e-12)


def test_normalize_of_no_rotation_is_nan_not_an_exception():
    assert np.all(np.isnan(g.quat_normalize(np.zeros(4))))


def test_camera_looks_along_body_x():
    # A point ahead of the drone is on the optical axis; one to its left is left in the image.
    ahead_B, left_B, up_B = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
    np.testing.assert_allclose(g.R_BC.T @ ahead_B, [0, 0, 1])
    assert (g.R_BC.T @ left_B)[0] < 0  # image x points right
    assert (g.R_BC.T @ up_B)[1] < 0  # image y points down
    assert np.isclose(np.linalg.det(g.R_BC), 1.0)


def test_projection_inverts_and_matches_opencv():
    import cv2

    cam = CameraConfig()
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-0.6, 0.6, 50), rng.uniform(1, 5, 50)])
    uv = g.project(p, cam)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), g.camera_matrix(cam), g.distortion_coefficients(cam))
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(g.undistort_normalized(uv, cam), p[:, :2] / p[:, 2:], atol=1e-6)


def test_diagonal_field_of_view_is_93_degrees():
    cam = CameraConfig()
    half_diag = np.hypot(cam.width_px, cam.height_px) / 2
    assert np.degrees(2 * np.arctan(half_diag / cam.fx_px)) == pytest.approx(93.0)
