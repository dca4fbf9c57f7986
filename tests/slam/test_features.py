"""Patches and their warping to the current view (MonoSLAM's patch prediction)."""

from __future__ import annotations

import cv2
import numpy as np

from gcs.config import CameraConfig, EkfConfig
from gcs.geometry import R_BC, project
from gcs.slam import features as feat

CAMERA = CameraConfig()


def textured(seed: int = 3, cell_px: int = 8, size: tuple[int, int] = (CAMERA.height_px, CAMERA.width_px)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (size[0] // cell_px, size[1] // cell_px)).astype(np.float32)
    return cv2.resize(noise, (size[1], size[0]), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    return float(cv2.matchTemplate(a, b, cv2.TM_CCOEFF_NORMED)[0, 0])


def rotation_about_optical_axis(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # in C: z is the optical axis


def point_seen_at(uv: np.ndarray, depth_m: float, p_C_in_W_m: np.ndarray, R_WC: np.ndarray) -> np.ndarray:
    from gcs.geometry import undistort_normalized

    xy = undistort_normalized(uv, CAMERA)[0]
    return p_C_in_W_m + R_WC @ np.array([xy[0], xy[1], 1.0]) * depth_m


def test_the_reference_view_maps_by_the_identity():
    uv = np.array([200.0, 150.0])
    view = feat.patch_view(np.zeros(3), R_BC, uv, CAMERA)
    point = point_seen_at(uv, 3.0, view.p_C_in_W_m, view.R_WC)
    A = feat.warp_templates(point[None], [view], view.p_C_in_W_m, view.R_WC, CAMERA)[0]
    np.testing.assert_allclose(A, np.eye(2), atol=1e-6)


def test_halfway_to_the_point_the_patch_is_twice_as_large():
    uv = np.array([CAMERA.cx_px, CAMERA.cy_px])
    view = feat.patch_view(np.zeros(3), R_BC, uv, CAMERA)
    point = point_seen_at(uv, 4.0, view.p_C_in_W_m, view.R_WC)
    A = feat.warp_templates(point[None], [view], 0.5 * point, view.R_WC, CAMERA)[0]
    np.testing.assert_allclose(A, 2.0 * np.eye(2), rtol=0.02, atol=0.02)


def test_a_camera_rolled_about_its_axis_sees_the_patch_rotated():
    uv = np.array([CAMERA.cx_px, CAMERA.cy_px])
    view = feat.patch_view(np.zeros(3), R_BC, uv, CAMERA)
    point = point_seen_at(uv, 2.0, view.p_C_in_W_m, view.R_WC)
    angle = np.radians(30.0)
    A = feat.warp_templates(point[None], [view], view.p_C_in_W_m, view.R_WC @ rotation_about_optical_axis(angle), CAMERA)[0]
    # the camera turned by +angle about z_C: the image content turns by −angle
    np.testing.assert_allclose(A, rotation_about_optical_axis(-angle)[:2, :2], atol=0.02)


def test_views_beyond_the_scale_limit_or_behind_the_plane_give_no_map_and_none_is_the_identity():
    uv = np.array([CAMERA.cx_px, CAMERA.cy_px])
    view = feat.patch_view(np.zeros(3), R_BC, uv, CAMERA)
    point = point_seen_at(uv, 4.0, view.p_C_in_W_m, view.R_WC)
    maps = feat.warp_templates(
        np.array([point, point, point]), [view, view, None],
        0.9 * point, view.R_WC, CAMERA,  # 10× nearer: beyond MAX_WARP_SCALE
    )
    assert np.all(np.isnan(maps[0])) and np.all(np.isnan(maps[1]))
    np.testing.assert_array_equal(maps[2], np.eye(2))
    behind = feat.warp_templates(point[None], [view], 2.0 * point, view.R_WC, CAMERA)[0]
    assert np.all(np.isnan(behind))
    assert feat.warped_templates([np.zeros((31, 31), np.uint8)], behind[None]) == [None]


def test_extract_patch_is_centred_on_a_sub_pixel_corner():
    grey = textured()
    patch = feat.extract_patch(grey, np.array([100.5, 80.0]))
    assert patch.shape == (2 * feat.REFERENCE_HALF_PX + 1,) * 2
    expected = 0.5 * (grey[80, 100].astype(float) + grey[80, 101])
    assert abs(float(patch[feat.REFERENCE_HALF_PX, feat.REFERENCE_HALF_PX]) - expected) <= 1.0
    assert feat.extract_patch(grey, np.array([feat.PATCH_HALF_PX - 0.5, 80.0])) is None
    assert feat.extract_patch(grey, np.array([100.0, grey.shape[0] - feat.PATCH_HALF_PX])) is None
    # the replicated border beyond the template does not stop a patch 7 px from the edge
    assert feat.extract_patch(grey, np.array([feat.PATCH_HALF_PX, 80.0])) is not None


def test_the_warped_template_matches_a_zoomed_view_the_unwarped_one_does_not():
    grey = textured(cell_px=4)
    centre = (320.0, 180.0)
    zoom = cv2.warpAffine(grey, cv2.getRotationMatrix2D(centre, 20.0, 1.8), (grey.shape[1], grey.shape[0]),
                          flags=cv2.INTER_LINEAR)  # 1.8× larger and turned 20° about the centre
    reference = feat.extract_patch(grey, np.array(centre))
    seen = feat.extract_patch(zoom, np.array(centre))
    target = feat.central_template(seen)
    M = cv2.getRotationMatrix2D((0.0, 0.0), 20.0, 1.8)[:, :2]  # the same map, on offsets
    warped = feat.warped_templates([reference], M[None])[0]
    assert warped.shape == target.shape
    assert ncc(warped, target) > 0.95
    assert ncc(feat.central_template(reference), target) < 0.5
    np.testing.assert_array_equal(feat.warped_templates([target.copy()], np.eye(2)[None])[0], target)


def test_warp_maps_agree_with_projecting_a_plane_patch():
    """A: the derivative of the current pixel w.r.t. the reference pixel, on the fronto-parallel plane."""
    uv = np.array([180.0, 120.0])
    view = feat.patch_view(np.array([0.1, -0.2, 1.0]), R_BC, uv, CAMERA)
    depth = 2.5
    point = point_seen_at(uv, depth, view.p_C_in_W_m, view.R_WC)
    p_now = view.p_C_in_W_m + np.array([0.6, 0.3, -0.1])
    yaw = np.radians(10.0)
    R_yaw = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    R_now = R_yaw @ view.R_WC
    A = feat.warp_templates(point[None], [view], p_now, R_now, CAMERA)[0]
    normal = (point - view.p_C_in_W_m) / np.linalg.norm(point - view.p_C_in_W_m)
    step = 0.5

    def now_pixel(offset):
        from gcs.geometry import undistort_normalized

        xy = undistort_normalized(uv + offset, CAMERA)[0]
        ray = view.R_WC @ np.array([xy[0], xy[1], 1.0])
        on_plane = view.p_C_in_W_m + ray * (normal @ (point - view.p_C_in_W_m)) / (normal @ ray)
        return project(((on_plane - p_now) @ R_now)[None], CAMERA)[0]

    numeric = np.column_stack([(now_pixel(np.array([step, 0])) - now_pixel(np.array([-step, 0]))) / (2 * step),
                               (now_pixel(np.array([0, step])) - now_pixel(np.array([0, -step]))) / (2 * step)])
    np.testing.assert_allclose(A, numeric, rtol=0.02, atol=0.01)


# -------------------------------------------------------------------------------------------------
# Seeding: one Shi–Tomasi corner per empty grid cell

EKF = EkfConfig()


def test_seed_corners_one_per_empty_cell_are_full_resolution_corner_maxima_goodfeaturestotrack_finds():
    image = textured(seed=5, cell_px=6)
    mask = feat.empty_cells_mask(image.shape, np.array([[100.0, 100.0], [300.0, 200.0], [500.0, 300.0]]), EKF)
    corners = feat.detect_new_corners(image, mask, 100, EKF)
    assert len(corners) >= 30  # 37 empty cells of 40, a corner in nearly every one
    cells = (corners[:, 1] // 72).astype(int) * EKF.grid_cols + (corners[:, 0] // 80).astype(int)
    assert len(np.unique(cells)) == len(corners)
    u, v = corners[:, 0].astype(int), corners[:, 1].astype(int)
    assert np.all(mask[v, u] == 255)
    pairwise = np.linalg.norm(corners[:, None] - corners[None], axis=2) + np.eye(len(corners)) * 1e9
    assert pairwise.min() >= EKF.corner_min_distance_px
    # Refined at full resolution: local maxima of the corner score there (bar the few that the
    # refinement window's edge cut off)...
    eig = cv2.cornerMinEigenVal(image, EKF.corner_block_size_px, ksize=3)
    local_max = [eig[b, a] >= eig[b - 1 : b + 2, a - 1 : a + 2].max() for a, b in zip(u, v, strict=True)]
    assert np.mean(local_max) >= 0.9, np.mean(local_max)
    # ...and they are corners goodFeaturesToTrack finds too (where its own spacing rule keeps them).
    reference = cv2.goodFeaturesToTrack(image, 1000, EKF.corner_quality, EKF.corner_min_distance_px, mask=mask,
                                        blockSize=EKF.corner_block_size_px).reshape(-1, 2)
    near = np.linalg.norm(corners[:, None] - reference[None], axis=2).min(axis=1) <= 1.0
    assert near.mean() >= 0.8, near.mean()


def test_seed_corners_stay_in_the_mask_respect_the_count_and_find_none_on_a_flat_image():
    image = textured(seed=6)
    mask = np.zeros(image.shape, np.uint8)
    mask[100:140, 200:260] = 255  # part of two cells
    corners = feat.detect_new_corners(image, mask, 10, EKF)
    assert 1 <= len(corners) <= 2
    assert np.all((corners >= [200, 100]) & (corners < [260, 140]))
    assert len(feat.detect_new_corners(image, feat.empty_cells_mask(image.shape, np.zeros((0, 2)), EKF), 3, EKF)) == 3
    assert len(feat.detect_new_corners(image, np.zeros_like(mask), 10, EKF)) == 0
    assert len(feat.detect_new_corners(np.full_like(image, 128), mask, 10, EKF)) == 0


def test_empty_cells_mask_opens_only_unoccupied_cells_inside_the_border():
    mask = feat.empty_cells_mask((360, 640), np.array([[40.0, 40.0], [639.0, 359.0]]), EKF)
    border = feat.PATCH_HALF_PX + EKF.seed_border_px
    assert not mask[:72, :80].any() and not mask[288:, 560:].any()  # the two occupied cells
    assert mask[100, 100] == 255 and mask[200, 400] == 255
    assert not mask[:border].any() and not mask[:, -border:].any()
