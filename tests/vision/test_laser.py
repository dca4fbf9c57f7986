"""The laser range finder on drawn dots: detection, sub-pixel centroid, range, TTC, the fit."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from gcs.config import CameraConfig, LaserConfig, LaserFinderConfig
from gcs.errors import VisionError
from gcs.geometry import project
from gcs.vision.laser import (
    RangeFinder,
    delta_y_px,
    find_dot,
    fit_calibration,
    green_dominance,
    range_from_delta_y,
    search_window,
)

from .conftest import draw_dot, halved_chroma, shifted

FINDER = LaserFinderConfig()


def dot_pixel(range_m: float, camera: CameraConfig = CameraConfig(), laser: LaserConfig = LaserConfig()):
    """Where the dot of a laser ``h`` below the camera, parallel to its axis, shows at ``range_m``."""
    return project(np.array([[0.0, laser.baseline_m, range_m]]), camera)[0]


def test_green_dominance_is_not_raw_green():
    image = np.array([[[255, 255, 255], [60, 255, 90], [0, 200, 250], [10, 30, 20]]], np.uint8)
    np.testing.assert_array_equal(green_dominance(image), [[0, 165, 0, 10]])


@pytest.mark.parametrize("x, y", [(320.0, 200.0), (100.37, 300.81), (601.5, 20.25)])
def test_the_dot_is_found_to_a_tenth_of_a_pixel_on_texture(texture, x, y):
    image = draw_dot(shifted(texture, 0.0, 0.0), x, y)
    pixel, reason = find_dot(image, FINDER)
    assert reason == ""
    assert pixel == pytest.approx((x, y), abs=0.1)


def test_a_white_wall_does_not_fool_it():
    white = np.full((360, 640, 3), 250, np.uint8)
    assert find_dot(white, FINDER) == (None, "no dot")
    pixel, _ = find_dot(draw_dot(white, 330.2, 215.7), FINDER)
    assert pixel == pytest.approx((330.2, 215.7), abs=0.1)


def test_no_dot_two_dots_and_green_areas_are_rejected(texture):
    scene = shifted(texture, 0.0, 0.0)
    assert find_dot(scene, FINDER) == (None, "no dot")
    assert find_dot(np.zeros((360, 640, 3), np.uint8), FINDER) == (None, "no dot")
    two = draw_dot(draw_dot(scene, 320.0, 200.0), 100.0, 50.0)
    assert find_dot(two, FINDER) == (None, "ambiguous")
    near_two = draw_dot(draw_dot(scene, 320.0, 200.0), 328.0, 200.0)  # within the dot's window
    assert find_dot(near_two, FINDER) == (None, "ambiguous")
    green = np.zeros((360, 640, 3), np.uint8)
    green[..., 1] = 255
    assert find_dot(green, FINDER) == (None, "no dot")  # green everywhere: nothing stands out
    board = scene.copy()
    board[50:150, 50:200] = (30, 220, 30)  # a green poster is a surface, not a dot
    assert find_dot(draw_dot(board, 320.0, 250.0), FINDER)[0] == pytest.approx((320.0, 250.0), abs=0.1)
    dim = scene.copy()
    dim[240:243, 300:303] = (20, 130, 20)  # a small speck far dimmer than the dot is scene colour
    assert find_dot(draw_dot(dim, 320.0, 200.0), FINDER)[0] == pytest.approx((320.0, 200.0), abs=0.1)


@pytest.mark.parametrize("seed", range(4))
def test_hostile_images_give_no_dot(seed):
    rng = np.random.default_rng(seed)
    window = search_window(CameraConfig(), LaserConfig(), FINDER, 640, 360)
    noise = rng.integers(0, 256, (360, 640, 3), dtype=np.uint8)
    green_noise = noise.copy()
    green_noise[..., 1] = np.maximum(green_noise[..., 1], 200)  # green speckle everywhere
    saturated = np.full((360, 640, 3), 255, np.uint8)
    green = np.zeros((360, 640, 3), np.uint8)
    green[..., 1] = 255
    for image in (noise, green_noise, saturated, green):
        assert find_dot(image, FINDER)[0] is None
        assert find_dot(image, FINDER, window)[0] is None
        assert not RangeFinder().step(image, 0.0).valid


def test_a_dot_the_video_dimmed_is_found_and_floor_patches_are_not(texture):
    """What H.264 does to a small dot (its green well under 255, its colour washed out) does not
    lose it; green patches larger than the dot, or long and thin as the far floor's are, are not
    taken for one, even where they are greener than the dot."""
    scene = shifted(texture, 0.0, 0.0)
    u, v = dot_pixel(0.8)
    row = int(round(v))
    dimmed = draw_dot(scene, u, v, bgr=(90.0, 190.0, 100.0))  # green 180-190 at its peak, dominance ~80
    assert find_dot(dimmed, FINDER)[0] == pytest.approx((u, v), abs=0.3)
    floor = scene.copy()
    floor[row - 30 : row - 28, 312:324] = (30, 230, 40)  # a far floor patch: 12 x 2 px
    floor[row + 20 : row + 32, 314:326] = (30, 230, 40)  # a nearer one: 12 x 12 px
    window = search_window(CameraConfig(), LaserConfig(), FINDER, 640, 360)
    assert find_dot(floor, FINDER, window) == (None, "no dot")
    assert find_dot(draw_dot(floor, u, v), FINDER, window)[0] == pytest.approx((u, v), abs=0.1)


@pytest.mark.parametrize("wall", [(40, 150, 50), (20, 20, 20), (245, 245, 245), (90, 200, 60)],
                         ids=["green", "black", "white", "bright-green"])
def test_the_dot_is_found_on_any_wall(wall):
    u, v = dot_pixel(1.0)
    image = np.full((360, 640, 3), wall, np.uint8)
    reading = RangeFinder().step(draw_dot(image, u, v), 0.0)
    assert reading.valid and reading.range_m == pytest.approx(1.0, rel=0.02)


@pytest.mark.parametrize("wall", [(219, 59, 209), (114, 48, 175), (200, 40, 60), (40, 40, 200)],
                         ids=["magenta", "purple", "blue", "red"])
def test_the_dot_is_found_on_a_strongly_coloured_wall_through_the_videos_halved_colour(wall):
    """On a wall of a strong colour that is not green, the video's halved chroma mixes the wall's
    colour into the small dot's: its own green dominance falls to 17-30 (the flights' magenta and
    purple walls: 15-40, so that it went unread for 1-2 s at 1.4-0.4 m, and the drone flew into
    the wall), but it is far greener than everything round it. A white speck on a grey wall is
    not: it stays no dot."""
    u, v = dot_pixel(1.0)
    image = halved_chroma(draw_dot(np.full((360, 640, 3), wall, np.uint8), u, v))
    averaged = cv2.blur(green_dominance(image), (3, 3))  # as the finder weighs it
    assert averaged[int(round(v)), int(round(u))] < FINDER.min_dominance  # not green enough on its own
    reading = RangeFinder().step(image, 0.0)
    assert reading.valid and reading.range_m == pytest.approx(1.0, rel=0.02)
    speck = halved_chroma(draw_dot(np.full((360, 640, 3), 90, np.uint8), u, v, bgr=(255.0, 255.0, 255.0)))
    assert find_dot(speck, FINDER) == (None, "no dot")


def test_the_search_window_follows_the_laser_column(texture):
    camera, laser = CameraConfig(), LaserConfig()
    x0, x1, y0, y1 = search_window(camera, laser, FINDER, 640, 360)
    assert x0 < camera.cx_px < x1 and x1 - x0 <= 2 * FINDER.search_half_width_px + 1
    for range_m in (FINDER.min_range_m, laser.max_range_m):
        u, v = dot_pixel(range_m)
        assert x0 <= u < x1 and y0 <= v < y1
    scene = shifted(texture, 0.0, 0.0)
    off_column = draw_dot(draw_dot(scene, *dot_pixel(1.0)), 100.0, 300.0)  # green elsewhere
    reading = RangeFinder().step(off_column, 0.0)
    assert reading.valid and reading.range_m == pytest.approx(1.0, rel=0.02)
    assert search_window(camera, laser, FINDER, 641, 360) == (0, 641, 0, 360)  # another size: all
    odd = dataclasses.replace(laser, m_rad_per_px=0.0)  # not invertible: search all
    assert search_window(camera, odd, FINDER, 640, 360) == (0, 640, 0, 360)


def test_range_model_is_eq_1_to_3():
    m, b, h = 0.004, 0.01, 0.06
    ranges = np.array([0.3, 1.0, 2.5])
    theta = np.arctan(h / ranges)
    np.testing.assert_allclose(range_from_delta_y((theta - b) / m, m, b, h), ranges)
    assert np.isnan(range_from_delta_y(-10.0, m, b, h))  # beyond infinity: θ ≤ 0


@pytest.mark.parametrize("range_m", [0.25, 0.5, 1.0, 1.75, 2.5])
def test_the_default_calibration_ranges_a_drawn_dot_within_2_percent(texture, range_m):
    u, v = dot_pixel(range_m)
    reading = RangeFinder().step(draw_dot(shifted(texture, 0.0, 0.0), u, v), 0.0)
    assert reading.valid and reading.reason == ""
    assert reading.range_m == pytest.approx(range_m, rel=0.02)
    assert reading.delta_y_px == pytest.approx(delta_y_px((u, v), CameraConfig()), abs=0.1)


def test_beyond_max_range_is_invalid_not_a_number(texture):
    u, v = dot_pixel(5.0)
    reading = RangeFinder().step(draw_dot(shifted(texture, 0.0, 0.0), u, v), 0.0)
    assert not reading.valid and reading.reason == "out of range" and np.isnan(reading.range_m)
    above = RangeFinder().step(draw_dot(shifted(texture, 0.0, 0.0), 320.0, 100.0), 0.0)  # θ < 0
    assert not above.valid and np.isnan(above.range_m)


def test_ttc_from_a_constant_approach(texture):
    finder = RangeFinder()
    scene = shifted(texture, 0.0, 0.0)
    speed, dt = 0.6, 1.0 / 30.0
    for k in range(60):
        range_m = 2.4 - speed * k * dt
        reading = finder.step(draw_dot(scene, *dot_pixel(range_m)), k * dt)
    assert reading.range_rate_mps == pytest.approx(-speed, rel=0.05)
    assert reading.ttc_s == pytest.approx(range_m / speed, rel=0.1)
    # a short gap coasts (the TTC keeps counting down), a long one restarts the filter
    coasting = finder.step(scene, 60 * dt)
    assert not coasting.valid and coasting.ttc_s == pytest.approx(reading.ttc_s - dt, rel=1e-6)
    restarted = finder.step(draw_dot(scene, *dot_pixel(1.0)), 60 * dt + 1.0)
    assert restarted.range_rate_mps == 0.0 and np.isinf(restarted.ttc_s)


def test_receding_or_still_gives_infinite_ttc(texture):
    finder = RangeFinder()
    scene = shifted(texture, 0.0, 0.0)
    for k in range(20):
        reading = finder.step(draw_dot(scene, *dot_pixel(1.0 + 0.01 * k)), k / 30.0)
    assert reading.range_rate_mps > 0 and np.isinf(reading.ttc_s)


@pytest.mark.parametrize(
    "image", [np.zeros((360, 640), np.uint8), np.zeros((360, 640, 3), np.float64), np.zeros((0, 0, 3), np.uint8), None],
    ids=["grey", "float", "empty", "none"],
)
def test_non_images_raise_a_vision_error(image):
    with pytest.raises(VisionError):
        RangeFinder().step(image, 0.0)


@pytest.mark.parametrize("shape", [(1, 1, 3), (5, 7, 3), (359, 641, 3)])
def test_tiny_and_odd_frames_are_read(shape):
    image = np.zeros(shape, np.uint8)
    assert not RangeFinder().step(image, 0.0).valid
    image[shape[0] // 2, shape[1] // 2] = (0, 255, 0)
    RangeFinder().step(image, 0.0)  # a dot or a reason, no exception


# --- the fit ---------------------------------------------------------------------------------


def test_fit_recovers_m_b_and_h_when_the_angles_are_large_enough():
    m, b, h = 0.003, 0.02, 0.1
    delta_y = np.linspace(20.0, 250.0, 10)
    ranges = range_from_delta_y(delta_y, m, b, h)
    fit = fit_calibration(delta_y, ranges)
    assert fit.baseline_fitted
    assert (fit.m_rad_per_px, fit.b_rad, fit.baseline_m) == pytest.approx((m, b, h), rel=1e-4)
    assert np.max(np.abs(fit.relative_errors)) < 1e-6


def test_fit_holds_h_when_the_samples_cannot_determine_it():
    """Small angles: (h, m, b) and (k·h, k·m, k·b) range alike, so h stays at the fallback."""
    m, b, h = 0.0012, -0.01, 0.05
    delta_y = np.linspace(15.0, 60.0, 8)
    rng = np.random.default_rng(0)
    ranges = range_from_delta_y(delta_y, m, b, h) * (1 + 0.02 * rng.standard_normal(8))
    fit = fit_calibration(delta_y, ranges, fallback_baseline_m=0.08)
    assert not fit.baseline_fitted and fit.baseline_m == 0.08
    assert np.mean(np.abs(fit.relative_errors)) < 0.03
    given = fit_calibration(delta_y, ranges, baseline_m=0.05)
    assert not given.baseline_fitted and given.baseline_m == 0.05


@pytest.mark.parametrize(
    "delta_y, ranges, baseline",
    [
        ([30.0], [1.0], None),
        ([30.0, 40.0], [1.0, np.nan], None),
        ([30.0, 40.0], [1.0, -0.5], None),
        ([30.0, 30.0], [1.0, 0.5], None),
        ([30.0, 40.0], [1.0, 0.5], -0.05),
        ([30.0, 40.0, 50.0], [1.0, 0.5], None),
    ],
    ids=["one-sample", "nan", "negative-range", "same-delta-y", "negative-baseline", "unequal-lengths"],
)
def test_fit_rejects_bad_samples(delta_y, ranges, baseline):
    with pytest.raises(VisionError):
        fit_calibration(np.array(delta_y), np.array(ranges), baseline_m=baseline)


def test_the_fitted_calibration_ranges_through_the_finder(texture):
    """Calibrate on drawn dots, then range with the fitted config: the loop closes."""
    camera = CameraConfig()
    truth = LaserConfig(baseline_m=0.07)
    ranges = np.array([0.3, 0.5, 0.8, 1.2, 1.8, 2.5])
    scene = shifted(texture, 0.0, 0.0)
    finder = RangeFinder(camera, truth)
    delta_y = [finder.step(draw_dot(scene, *dot_pixel(r, camera, truth)), 0.0).delta_y_px for r in ranges]
    fit = fit_calibration(np.array(delta_y), ranges, baseline_m=0.07)
    calibrated = dataclasses.replace(truth, m_rad_per_px=fit.m_rad_per_px, b_rad=fit.b_rad)
    for r in (0.4, 1.0, 2.2):
        reading = RangeFinder(camera, calibrated).step(draw_dot(scene, *dot_pixel(r, camera, truth)), 0.0)
        assert reading.range_m == pytest.approx(r, rel=0.01)


def test_a_dot_found_is_tracked_where_a_bright_edge_beside_it_takes_its_contrast_down():
    u, v = dot_pixel(1.0)
    wall = np.full((360, 640, 3), 90, np.uint8)
    wall[:, int(round(u)) + 4 :] = 255  # a white door frame 4 px right of the dot
    image = draw_dot(wall, u, v, bgr=(60.0, 220.0, 90.0))  # dimmed by the video
    window = search_window(CameraConfig(), LaserConfig(), FINDER, 640, 360)
    assert find_dot(image, FINDER, window) == (None, "no dot")  # alone, too little contrast
    tracked, reason = find_dot(image, FINDER, window, previous=(u, v + 1.5))
    assert reason == "" and tracked == pytest.approx((u, v), abs=0.5)
    assert find_dot(image, FINDER, window, previous=(u, v + 20.0))[0] is None  # not where it was
    finder = RangeFinder()
    assert finder.step(draw_dot(np.full((360, 640, 3), 90, np.uint8), u, v), 0.0).valid  # found in the clear...
    assert finder.step(image, 1 / 30).valid  # ...then kept beside the edge
    finder.reset()
    assert not finder.step(image, 2 / 30).valid
