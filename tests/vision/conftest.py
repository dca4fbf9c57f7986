"""Synthetic images for the vision tests: textures moved by known amounts, drawn laser dots."""

from __future__ import annotations

import cv2
import numpy as np
import pytest


def make_texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A grey (H, W) uint8 texture rich in corners: smoothed noise plus random rectangles."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur((rng.random((height, width)) * 255).astype(np.uint8), (0, 0), 1.5)
    for _ in range(height * width // 4000):
        x, y = int(rng.integers(0, width - 20)), int(rng.integers(0, height - 20))
        w, h = (int(v) for v in rng.integers(6, 20, size=2))
        cv2.rectangle(texture, (x, y), (x + w, y + h), int(rng.integers(0, 256)), -1)
    return texture


def shifted(texture: np.ndarray, dx: float, dy: float, size: tuple[int, int] = (640, 360)) -> np.ndarray:
    """A (H, W, 3) BGR view of ``texture`` whose content moved by (dx, dy) px (sub-pixel)."""
    width, height = size
    M = np.array([[1.0, 0.0, dx - 100.0], [0.0, 1.0, dy - 60.0]])  # the view starts at (100, 60)
    grey = cv2.warpAffine(texture, M, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def draw_dot(image: np.ndarray, x: float, y: float, sigma_px: float = 1.6, bgr=(60.0, 255.0, 90.0)) -> np.ndarray:
    """A copy of ``image`` with a green Gaussian laser spot centred at sub-pixel (x, y)."""
    out = image.astype(np.float64)
    ys, xs = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    alpha = 0.92 * np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2 * sigma_px**2))
    out += alpha[..., None] * (np.asarray(bgr) - out)
    return np.round(out).astype(np.uint8)


def halved_chroma(image: np.ndarray) -> np.ndarray:
    """``image`` with its colour at half resolution each way, as H.264's 4:2:0 video keeps it (the
    brightness, luma, at full resolution): a small dot takes on the colour of the surface round it."""
    ycc = cv2.cvtColor(image, cv2.COLOR_BGR2YCrCb)
    height, width = image.shape[:2]
    for channel in (1, 2):
        half = cv2.resize(ycc[..., channel], (width // 2, height // 2), interpolation=cv2.INTER_AREA)
        ycc[..., channel] = cv2.resize(half, (width, height), interpolation=cv2.INTER_LINEAR)
    return cv2.cvtColor(ycc, cv2.COLOR_YCrCb2BGR)


@pytest.fixture(scope="session")
def texture() -> np.ndarray:
    return make_texture(600, 900)
