"""The overlay: every layer draws, switches off, and never touches the input frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs.config import OverlayConfig
from gcs.errors import VisionError
from gcs.messages import FlowResult, LaserReading
from gcs.vision.overlay import LAYERS, draw_overlay, layers_of


def flow_result(n: int = 50, confidence: float = 1.0, ttc_s: float = 1.0) -> FlowResult:
    rng = np.random.default_rng(0)
    left = rng.uniform([10, 40], [310, 330], (n, 2)).astype(np.float32)
    right = rng.uniform([330, 40], [630, 330], (n, 2)).astype(np.float32)
    flow = np.full((n, 2), [2.0, 0.5], np.float32)
    return FlowResult(0.0, left, flow, right, -flow, 100.0, 60.0, 0.25, confidence, 1.0 / ttc_s, ttc_s)


LASER = LaserReading(0.0, True, 0.4, (320.0, 250.0), 70.0, "", -0.5, 0.8)


def test_every_layer_draws_and_the_input_is_untouched():
    image = np.full((360, 640, 3), 90, np.uint8)
    before = image.copy()
    flow = flow_result()
    for layer in LAYERS:
        out = draw_overlay(image, flow, LASER, layers={layer})
        assert out.shape == image.shape and out.dtype == np.uint8
        assert np.count_nonzero(np.any(out != image, axis=2)) > 20, layer
    np.testing.assert_array_equal(image, before)
    assert np.array_equal(draw_overlay(image, flow, LASER, layers=()), image)


def test_layers_follow_the_config_and_unknown_names_are_errors():
    config = dataclasses.replace(OverlayConfig(), flow=False, ttc=False)
    assert layers_of(config) == set(LAYERS) - {"flow", "ttc"}
    image = np.zeros((360, 640, 3), np.uint8)
    off = dataclasses.replace(OverlayConfig(), **{name: False for name in LAYERS})
    assert np.array_equal(draw_overlay(image, flow_result(), LASER, off), image)
    with pytest.raises(VisionError):
        draw_overlay(image, flow_result(), LASER, layers={"heatmap"})
    with pytest.raises(VisionError):
        draw_overlay(np.zeros((360, 640), np.uint8))


def test_warnings_appear_only_when_due():
    image = np.zeros((360, 640, 3), np.uint8)
    calm = draw_overlay(image, flow_result(confidence=1.0, ttc_s=np.inf),
                        dataclasses.replace(LASER, range_m=2.0, ttc_s=np.inf), layers={"warnings"})
    assert not calm.any()
    alarmed = draw_overlay(image, flow_result(confidence=0.0), LASER, layers={"warnings"})
    assert alarmed.any()


def test_empty_nan_and_invalid_inputs_draw_without_error():
    empty = np.zeros((0, 2), np.float32)
    flow = FlowResult(0.0, empty, empty, empty, empty, 0.0, 0.0, 0.0, 0.0, 0.0)
    nan_points = dataclasses.replace(flow_result(), points_left=np.full((3, 2), np.nan, np.float32),
                                     flow_left=np.full((3, 2), np.nan, np.float32))
    invalid = LaserReading(0.0, False, reason="no dot")
    for image in (np.zeros((360, 640, 3), np.uint8), np.zeros((7, 9, 3), np.uint8), np.zeros((721, 1281, 3), np.uint8)):
        for f in (None, flow, nan_points):
            for laser in (None, invalid, LASER):
                out = draw_overlay(image, f, laser)
                assert out.shape == image.shape and out.dtype == np.uint8 and out is not image
