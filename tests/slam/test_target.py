"""The known target: found in a rendered frame, its PnP pose, and where to look for it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gcs.config import Config
from gcs.geometry import R_BC, euler_zyx_to_quat, quat_multiply, quat_conjugate, quat_to_rotation, quat_to_rotvec
from gcs.sim.render import Renderer
from gcs.sim.world import make_world
from gcs.slam.target import find_target, pose_from_target, predicted_roi


@pytest.fixture(scope="module")
def scene():
    config = Config()
    world = make_world("corridor", 0)
    return config, world, Renderer(world, config.camera, config.laser, seed=0)


def _grey(renderer, p, q):
    return cv2.cvtColor(renderer.render(np.asarray(p, float), q, 0).image, cv2.COLOR_BGR2GRAY)


@pytest.mark.parametrize(("p", "euler"), [((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),
                                          ((0.2, 0.3, 0.9), (0.02, 0.05, 0.3)),
                                          ((-0.3, -0.2, 1.1), (-0.03, 0.0, -0.25))])
def test_the_board_gives_the_pose_within_the_reinitialisation_prior(scene, p, euler):
    config, world, renderer = scene
    q = euler_zyx_to_quat(*euler)
    px = find_target(_grey(renderer, p, q), config.ekf.target_cols, config.ekf.target_rows)
    assert px is not None and px.shape == (35, 2)
    p_B_in_W_m, q_WB, ordered, rms = pose_from_target(px, world.target_corners_W, config.camera)
    assert np.linalg.norm(p_B_in_W_m - p) < Config().lifecycle.target_position_sigma_m  # 0.2–2.4 cm measured
    assert np.degrees(np.linalg.norm(quat_to_rotvec(quat_multiply(q_WB, quat_conjugate(q))))) < np.degrees(Config().lifecycle.target_attitude_sigma_rad)
    assert rms < 0.5
    # the order handed back is the board's: the first corner projects where the first known one does
    R_CW = (quat_to_rotation(q) @ R_BC).T
    first_C = R_CW @ (world.target_corners_W[0] - np.asarray(p))
    assert np.linalg.norm(ordered[0] - (config.camera.fx_px * first_C[:2] / first_C[2]
                                        + (config.camera.cx_px, config.camera.cy_px))) < 5.0


def test_either_detection_order_gives_the_same_upright_pose(scene):
    config, world, renderer = scene
    px = find_target(_grey(renderer, (0.0, 0.1, 1.0), euler_zyx_to_quat(0.0, 0.0, 0.1)), 7, 5)
    a = pose_from_target(px, world.target_corners_W, config.camera)
    b = pose_from_target(px[::-1].copy(), world.target_corners_W, config.camera)
    np.testing.assert_allclose(a[0], b[0], atol=1e-6)
    np.testing.assert_allclose(a[2], b[2])


def test_no_board_no_corners_and_a_roi_is_searched_only(scene):
    config, world, renderer = scene
    away = _grey(renderer, (0.5, -3.0, 1.0), euler_zyx_to_quat(0.0, 0.0, -1.57))
    assert find_target(away, 7, 5) is None
    facing = _grey(renderer, (0.0, 0.0, 1.0), euler_zyx_to_quat(0.0, 0.0, 0.0))
    assert find_target(facing, 7, 5, roi=(0, 0, 100, 100)) is None  # the board is not in that corner
    assert find_target(facing, 7, 5, roi=(0, 0, 10, 10)) is None  # too small to hold anything
    full = find_target(facing, 7, 5)
    inside = find_target(facing, 7, 5, roi=(150, 50, 500, 320))
    np.testing.assert_allclose(inside, full, atol=0.05)  # pixels of the whole frame


def test_the_roi_is_where_the_board_is_predicted(scene):
    config, world, _ = scene
    R_CW = (quat_to_rotation(np.array([1.0, 0, 0, 0])) @ R_BC).T
    corners_C = (world.target_corners_W - (0.0, 0.0, 1.0)) @ R_CW.T
    x0, y0, x1, y1 = predicted_roi(corners_C, config.camera, margin=0.5)
    assert 0 <= x0 < 320 < x1 <= 640 and 0 <= y0 < 180 < y1 <= 360
    assert predicted_roi(-corners_C, config.camera, margin=0.5) is None  # behind the camera
    shifted = corners_C + (2.0, 0.0, 0.0)  # far to the right: mostly outside the image
    assert predicted_roi(shifted, config.camera, margin=0.5) is None
