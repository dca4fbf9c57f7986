"""The rendered front camera: geometry truth, the laser dot, flow truth, determinism."""

import cv2
import numpy as np
import pytest

from gcs.config import CameraConfig, LaserConfig
from gcs.geometry import R_BC, euler_zyx_to_quat, project, quat_to_rotation, rotation_to_quat, undistort_normalized
from gcs.sim.render import Renderer
from gcs.sim.world import SCENARIOS, make_world

CAMERA = CameraConfig()
LASER = LaserConfig()
FACE_MINUS_Y = euler_zyx_to_quat(0.0, 0.0, -np.pi / 2)  # down the start corridor


@pytest.fixture(scope="module")
def corridor():
    return Renderer(make_world("corridor", 0), CAMERA, LASER, seed=0)


@pytest.fixture(scope="module")
def dead_end():
    return Renderer(make_world("dead_end", 0), CAMERA, LASER, seed=0)


def _corners(image: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    found = cv2.goodFeaturesToTrack(gray, maxCorners=500, qualityLevel=0.01, minDistance=7)
    return np.zeros((0, 2)) if found is None else found.reshape(-1, 2)


def _back_project(depth_m: np.ndarray, uv: np.ndarray, p_B_in_W_m: np.ndarray, q_WB: np.ndarray) -> np.ndarray:
    """(N, 3) world points seen at integer pixels ``uv`` given the depth truth."""
    xy = undistort_normalized(uv.astype(float), CAMERA)
    z = depth_m[uv[:, 1], uv[:, 0]].astype(float)
    p_C = np.column_stack([xy * z[:, None], z])
    return p_B_in_W_m + p_C @ (quat_to_rotation(q_WB) @ R_BC).T


def test_shapes_and_types(corridor):
    out = corridor.render(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0, 0, 0]), 0)
    assert out.image.shape == (360, 640, 3) and out.image.dtype == np.uint8
    assert out.depth_m.shape == (360, 640) and out.depth_m.dtype == np.float32
    assert np.all(np.isfinite(out.depth_m))  # a closed world: every pixel sees a surface


def test_same_seed_and_frame_give_the_same_image_and_noise_varies(corridor):
    p, q = np.array([0.5, -2.0, 1.0]), FACE_MINUS_Y
    a, b, c = corridor.render(p, q, 5), corridor.render(p, q, 5), corridor.render(p, q, 6)
    np.testing.assert_array_equal(a.image, b.image)
    other = Renderer(corridor.world, CAMERA, LASER, seed=0).render(p, q, 5)
    np.testing.assert_array_equal(a.image, other.image)
    diff = a.image.astype(int) - c.image.astype(int)
    assert np.any(diff != 0) and np.abs(diff).mean() < 4.0  # only the sensor noise differs


@pytest.mark.parametrize("name", SCENARIOS)
def test_start_view_is_rich_in_corners_and_shows_the_target(name):
    renderer = Renderer(make_world(name, 1), CAMERA, LASER)
    out = renderer.render(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0, 0, 0]), 0)
    assert len(_corners(out.image)) >= 100
    # the target's inner corners are in view, where project() puts them
    R_CW = (quat_to_rotation(np.array([1.0, 0, 0, 0])) @ R_BC).T
    uv = project((renderer.world.target_corners_W - [0, 0, 1.0]) @ R_CW.T, CAMERA)
    assert np.all((uv > 0) & (uv < [640, 360]))
    gray = cv2.cvtColor(out.image, cv2.COLOR_BGR2GRAY)
    found, board = cv2.findChessboardCorners(gray, (7, 5))
    assert found
    board = board.reshape(-1, 2)
    nearest = np.min(np.linalg.norm(board[:, None] - uv[None], axis=2), axis=1)
    assert np.median(nearest) < 0.5


def test_dead_end_wall_gives_almost_no_corners(dead_end):
    p = np.array([0.5, -9.0, 1.0])  # 3 m from the featureless wall at y = −12
    out = dead_end.render(p, FACE_MINUS_Y, 0)
    rows, cols = np.mgrid[0:360, 0:640]
    uv = np.column_stack([cols.ravel(), rows.ravel()])
    on_wall = (_back_project(out.depth_m, uv, p, FACE_MINUS_Y)[:, 1] < -11.99).reshape(360, 640)
    inner = cv2.erode(on_wall.astype(np.uint8), np.ones((21, 21), np.uint8)) > 0
    assert inner.mean() > 0.15
    corners = _corners(out.image).round().astype(int)
    on_inner = inner[corners[:, 1], corners[:, 0]]
    assert len(corners) >= 100 and on_inner.sum() <= 2
    # while the textured side walls, in an area of the same size, are full of them
    assert (~on_wall)[corners[:, 1], corners[:, 0]].sum() >= 50


@pytest.mark.parametrize("pose", [((0.5, -2.0, 1.0), (0.0, 0.0, -1.57)), ((0.2, -6.0, 1.3), (0.1, -0.15, -1.2))])
def test_depth_truth_back_projects_onto_surfaces(corridor, pose):
    p, q = np.array(pose[0]), euler_zyx_to_quat(*pose[1])
    out = corridor.render(p, q, 0)
    rng = np.random.default_rng(0)
    uv = np.column_stack([rng.integers(0, 640, 600), rng.integers(0, 360, 600)])
    xy = undistort_normalized(uv.astype(float), CAMERA)
    rays_C = np.column_stack([xy, np.ones(len(xy))])
    R_WC = quat_to_rotation(q) @ R_BC
    cast = corridor.world.ray_cast(np.tile(p, (len(uv), 1)), rays_C @ R_WC.T)
    from_depth = out.depth_m[uv[:, 1], uv[:, 0]] * np.linalg.norm(rays_C, axis=1)
    rel = np.abs(from_depth / cast - 1.0)
    # exact inside surfaces; pixels straddling an occlusion edge blend two depths
    assert np.median(rel) < 1e-4
    assert np.mean(rel < 2e-3) >= 0.97


def _green_excess(image: np.ndarray) -> np.ndarray:
    """G − max(R, B) in the strip where a laser parallel to the optical axis can put its dot
    (image column cx, below the centre); zero elsewhere."""
    b, g, r = (image[..., k].astype(float) for k in range(3))
    excess = np.zeros(image.shape[:2])
    cx, cy = int(CAMERA.cx_px), int(CAMERA.cy_px)
    strip = np.s_[cy : cy + 120, cx - 20 : cx + 21]
    excess[strip] = (g - np.maximum(r, b))[strip]
    return excess


def _dot_centroid(image: np.ndarray) -> tuple[float, float, float]:
    """Green-excess weighted centroid of the dot; returns (x, y, peak green excess)."""
    excess = _green_excess(image)
    peak = excess.max()
    y, x = np.unravel_index(np.argmax(excess), excess.shape)
    win = excess[y - 6 : y + 7, x - 6 : x + 7]
    w = np.where(win > 0.1 * peak, win, 0.0)
    gy, gx = np.mgrid[y - 6 : y + 7, x - 6 : x + 7]
    return float((w * gx).sum() / w.sum()), float((w * gy).sum() / w.sum()), float(peak)


@pytest.mark.parametrize("distance_m", np.linspace(0.25, 3.0, 12))
def test_laser_dot_follows_the_default_calibration(dead_end, distance_m):
    p = np.array([0.5, -12.0 + distance_m, 1.0])  # facing the white featureless wall
    out = dead_end.render(p, FACE_MINUS_Y, 3)
    assert out.laser_range_m == pytest.approx(distance_m, rel=1e-9)
    assert out.laser_pixel is not None
    x, y, peak = _dot_centroid(out.image)
    assert abs(x - out.laser_pixel[0]) < 0.2 and abs(y - out.laser_pixel[1]) < 0.2
    delta_y = y - CAMERA.cy_px
    estimate = LASER.baseline_m / np.tan(LASER.m_rad_per_px * delta_y + LASER.b_rad)
    assert estimate == pytest.approx(distance_m, rel=0.02)
    # green-dominant, not white, and clearly stands out on the white wall
    bgr = out.image[int(round(y)), int(round(x))].astype(float)
    assert bgr[1] > 200 and bgr[1] > 1.8 * max(bgr[0], bgr[2])
    assert peak > 100


def test_no_dot_beyond_range(dead_end):
    out = dead_end.render(np.array([0.5, -12.0 + 3.5, 1.0]), FACE_MINUS_Y, 0)
    assert out.laser_pixel is None and np.isnan(out.laser_range_m)
    assert _green_excess(out.image).max() < 40  # nothing green on the wall


def test_lk_flow_matches_the_motion_projected_from_truth(corridor):
    p1, q1 = np.array([0.5, -2.0, 1.0]), euler_zyx_to_quat(0.0, 0.0, -np.pi / 2)
    p2, q2 = p1 + [0.03, -0.06, 0.02], euler_zyx_to_quat(0.01, 0.005, -np.pi / 2 + 0.012)
    a, b = corridor.render(p1, q1, 0), corridor.render(p2, q2, 1)
    g1, g2 = (cv2.cvtColor(r.image, cv2.COLOR_BGR2GRAY) for r in (a, b))
    start = cv2.goodFeaturesToTrack(g1, maxCorners=300, qualityLevel=0.01, minDistance=8)
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(g1, g2, start, None, winSize=(21, 21), maxLevel=3)
    ok = status.ravel() == 1
    start, tracked = start.reshape(-1, 2)[ok], tracked.reshape(-1, 2)[ok]
    assert len(start) >= 150
    points_W = _back_project(a.depth_m, start.round().astype(int), p1, q1)
    R_CW2 = (quat_to_rotation(q2) @ R_BC).T
    predicted = project((points_W - p2) @ R_CW2.T, CAMERA)
    # the corner pixel rounded to the grid: compare the motion, not the absolute position
    moved_truth = predicted - project((points_W - p1) @ (quat_to_rotation(q1) @ R_BC), CAMERA)
    error = np.linalg.norm((tracked - start) - moved_truth, axis=1)
    assert np.median(np.linalg.norm(moved_truth, axis=1)) > 2.0  # a real motion
    assert np.median(error) < 0.5


def test_the_camera_sits_where_its_mount_puts_it(corridor):
    """A camera mounted 9 cm ahead of B, and turned, sees from B + R_WB p_C_in_B_m along R_WB R_BC: the
    image is the one a camera at the body origin takes from there."""
    turn = quat_to_rotation(euler_zyx_to_quat(0.0, 0.02, 0.03))  # a mount a little off, too
    R_BC_mounted = R_BC @ turn
    mounted = CameraConfig(p_C_in_B_m=(0.09, 0.0, 0.0), R_BC=tuple(map(tuple, R_BC_mounted)))
    p, q = np.array([0.5, -2.0, 1.0]), euler_zyx_to_quat(0.05, -0.03, -np.pi / 2 + 0.1)
    seen = Renderer(corridor.world, mounted, LASER, seed=0).render(p, q, 3)
    R_WB = quat_to_rotation(q)
    # the same camera at the origin of a body posed as the camera is
    q_camera = rotation_to_quat(R_WB @ R_BC_mounted @ R_BC.T)
    same = corridor.render(p + R_WB @ np.array([0.09, 0.0, 0.0]), q_camera, 3)
    assert np.abs(seen.image.astype(int) - same.image.astype(int)).mean() < 0.5
    naive = corridor.render(p, q, 3)  # mount ignored: another view
    assert np.abs(seen.image.astype(int) - naive.image.astype(int)).mean() > 5.0
    np.testing.assert_allclose(seen.laser_range_m, same.laser_range_m, atol=1e-9)  # NaN alike: no dot
