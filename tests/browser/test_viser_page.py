"""The 3D view in a real browser: viser's page renders the scene's canvas in headless Chromium."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import pytest
from playwright.sync_api import Page

from gcs.config import CameraConfig
from gcs.server.scene import Scene
from tests.server.snapshots import ekf_snapshot, flight, target_grid_W

RENDER_TIMEOUT_S = 30.0  # software WebGL is slow; bounded all the same


# The EKF's map: precise features only, so two of its three σ bins are empty (they once went to
# the browser as clouds of no points, and viser's client logged an error for each).
MAP_W_M = np.array([[3.0, 1.0, 1.0], [3.0, -1.0, 1.5], [4.0, 0.0, 0.5]])


@pytest.fixture
def flown_scene() -> Iterator[Scene]:
    """A scene on a free port after a 50-frame flight with an EKF estimate and map, everything
    published."""
    scene = Scene(CameraConfig(), port=0, target_corners_W=target_grid_W())
    scene.start()
    snapshots = flight(50)
    for snapshot in snapshots:
        truth = snapshot.state.truth
        ekf = ekf_snapshot(snapshot.t_s, truth.p_B_in_W_m + np.array([0.0, 0.0, 0.6]), truth.q_WB, MAP_W_M,
                           np.full(len(MAP_W_M), 0.9), np.full(len(MAP_W_M), 0.01))
        scene.update(dataclasses.replace(snapshot, ekf=ekf))
    deadline = time.monotonic() + 5.0
    while len(scene.trajectory_points_W_m("truth")) < len(snapshots):
        assert time.monotonic() < deadline, "the flight was not published"
        time.sleep(0.05)
    yield scene
    scene.stop()


def canvas_image(page: Page) -> np.ndarray:
    """(H, W, 3) uint8 BGR screenshot of the page's 3D canvas."""
    png = page.locator("canvas").first.screenshot()
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def colour_pixels(image_bgr: np.ndarray, rgb: tuple[int, int, int], tolerance: int = 25) -> int:
    """Pixels within ``tolerance`` of colour ``rgb`` on every channel."""
    bgr = np.array(rgb[::-1], dtype=int)
    return int(np.all(np.abs(image_bgr.astype(int) - bgr) <= tolerance, axis=2).sum())


def wait_until(page: Page, check: Callable[[np.ndarray], bool], what: str) -> np.ndarray:
    """Screenshot the canvas until ``check`` holds on it, at most ``RENDER_TIMEOUT_S``."""
    deadline = time.monotonic() + RENDER_TIMEOUT_S
    while True:
        image = canvas_image(page)
        if check(image):
            return image
        if time.monotonic() > deadline:
            pytest.fail(f"after {RENDER_TIMEOUT_S} s the canvas still does not show {what}")
        page.wait_for_timeout(500)


def test_viser_page_renders_the_scene(flown_scene: Scene, browser_page: Page,
                                      save_screenshot: Callable[[Page, str], object]) -> None:
    page = browser_page
    response = page.goto(f"http://127.0.0.1:{flown_scene.port}/", timeout=RENDER_TIMEOUT_S * 1000)
    assert response is not None and response.ok

    canvas = page.locator("canvas").first
    canvas.wait_for(state="visible", timeout=RENDER_TIMEOUT_S * 1000)
    box = canvas.bounding_box()
    assert box is not None and box["width"] > 100 and box["height"] > 100, box

    truth_rgb = Scene.TRAJECTORIES["truth"].color_rgb
    imu_rgb = Scene.TRAJECTORIES["imu"].color_rgb

    def drawn(im: np.ndarray) -> bool:
        return im.std() > 10.0 and colour_pixels(im, truth_rgb) > 200 and colour_pixels(im, imu_rgb) > 200

    image = wait_until(page, drawn, "the grid and both trajectories")
    save_screenshot(page, "viser_page")
    assert image.std() > 10.0  # not a blank canvas
    imu_pixels = colour_pixels(image, imu_rgb)  # the line, and the orange of viser's notices

    # A layer's checkbox hides its line nodes in the browser (children of the hidden layer node),
    # and only those.
    flown_scene.layers["truth"].value = False
    image = wait_until(page, lambda im: colour_pixels(im, truth_rgb) < 20, "the truth trajectory hidden")
    # The IMU line is still drawn (its count moves a little: transient viser notices share its orange).
    still = colour_pixels(image, imu_rgb)
    assert still > 200, still
    flown_scene.layers["imu"].value = False
    wait_until(page, lambda im: colour_pixels(im, imu_rgb) < min(imu_pixels, still) - 200, "the IMU trajectory hidden")
