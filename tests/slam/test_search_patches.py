"""The active search (:func:`gcs.slam.update.search_patches`) on synthetic images where the answer is known.

The scene is band-limited noise (white noise blurred by a Gaussian, in the Fourier domain), so an
image of it moved by a sub-pixel amount is exact: the same spectrum times a phase ramp. A template
cut from the unmoved image at an integer pixel then sits in the moved image at that pixel plus the
shift.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs.config import EkfConfig
from gcs.slam.features import PATCH_HALF_PX
from gcs.slam.update import search_patches

HEIGHT, WIDTH = 120, 160
HALF = PATCH_HALF_PX
BLUR_PX = 1.5  # the texture's Gaussian blur σ: detail at a few pixels, like a room's, and no aliasing


def render(shift_px: tuple[float, float] = (0.0, 0.0), seed: int = 0) -> np.ndarray:
    """(HEIGHT, WIDTH) uint8 image of the texture ``seed`` moved by ``shift_px`` = (du, dv) [px]
    (periodic: what leaves one side comes in at the other)."""
    rng = np.random.default_rng(seed)
    fv, fu = np.fft.fftfreq(HEIGHT)[:, None], np.fft.fftfreq(WIDTH)[None, :]
    spectrum = np.fft.fft2(rng.normal(size=(HEIGHT, WIDTH))) * np.exp(-2 * (np.pi * BLUR_PX) ** 2 * (fu**2 + fv**2))
    du, dv = shift_px
    image = np.fft.ifft2(spectrum * np.exp(-2j * np.pi * (fu * du + fv * dv))).real
    scale = np.fft.ifft2(spectrum).real.std()  # the same grey levels whatever the shift
    return np.clip(np.round(128 + 40 * image / scale), 0, 255).astype(np.uint8)


def template(image: np.ndarray, u: int, v: int) -> np.ndarray:
    return image[v - HALF : v + HALF + 1, u - HALF : u + HALF + 1].copy()


def isotropic(var_px2: float, n: int = 1) -> np.ndarray:
    return np.repeat((var_px2 * np.eye(2))[None], n, axis=0)


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Normalised cross-correlation of two patches (``TM_CCOEFF_NORMED`` at one place)."""
    a, b = a.astype(float) - a.mean(), b.astype(float) - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


CONFIG = EkfConfig()
PLACES = [(40, 30), (80, 60), (120, 90), (60, 85), (100, 25)]  # template centres, well inside the image


def test_a_patch_moved_by_a_sub_pixel_shift_is_found_there():
    """To better than 0.15 px, where the best integer pixel is 0.3 px or more off (the parabola's
    own bias near half a pixel is ~0.1 px on this texture)."""
    reference = render()
    templates = [template(reference, u, v) for u, v in PLACES]
    truth = np.array(PLACES, dtype=float)
    for shift in [(0.0, 0.0), (0.3, -0.3), (-0.35, 0.35), (2.3, -1.7)]:
        moved = render(shift)
        prediction = truth + np.array([1.5, -1.0])  # the prediction is off; the ellipse (±9.6 px) holds the match
        found = search_patches(moved, templates, prediction, isotropic(10.0, len(PLACES)), CONFIG)
        np.testing.assert_allclose(found, truth + shift, atol=0.15, err_msg=str(shift))


def test_a_patch_that_is_not_there_is_not_matched():
    image = render()
    other = render(seed=1)  # another texture: its patches are nowhere in the image
    inverted = 255 - template(image, 80, 60)  # the right place, contrast reversed: NCC −1
    templates = [template(other, u, v) for u, v in PLACES] + [inverted, None]
    uv = np.array(PLACES + [(80, 60)] * 2, dtype=float)
    found = search_patches(image, templates, uv, isotropic(10.0, len(templates)), CONFIG)
    assert np.isnan(found).all(), found
    assert found.shape == (len(templates), 2)


def test_the_score_threshold_is_the_configured_ncc():
    """Templates blended with noise peak at their place with a score ``c`` (computed here, not by
    OpenCV): the default threshold 0.80 keeps the one at ~0.85 and rejects the one at ~0.78, and
    for each, a threshold just below its ``c`` finds it and one just above rejects it."""
    image = render()
    u, v = 80, 60
    clean = template(image, u, v).astype(float)
    S = isotropic(1.5)  # ±3.7 px: the box's centres are the ones scored below
    box = range(-4, 5)
    assert CONFIG.ncc_threshold == 0.80  # the paper's §5
    for noise, c_range in ((0.25, (0.82, 0.88)), (0.3, (0.75, 0.79))):
        noisy = (1 - noise) * clean + noise * np.random.default_rng(4).uniform(0, 255, clean.shape)
        blended = np.clip(noisy, 0, 255).astype(np.uint8)
        scores = {(du, dv): ncc(blended, template(image, u + du, v + dv)) for du in box for dv in box}
        peak, c = max(scores.items(), key=lambda item: item[1])
        assert peak == (0, 0) and c_range[0] < c < c_range[1], (noise, peak, c)
        for threshold in (CONFIG.ncc_threshold, c - 0.01, c + 0.01):
            found = search_patches(image, [blended], np.array([[u, v]], float), S,
                                   dataclasses.replace(CONFIG, ncc_threshold=threshold))
            if c >= threshold:
                np.testing.assert_allclose(found[0], [u, v], atol=0.5)
            else:
                assert np.isnan(found).all(), (noise, threshold, found)


def test_only_the_ellipse_is_searched():
    """An exact copy outside the innovation ellipse is not found, though it lies in the ellipse's
    bounding box and scores higher than a noisy copy inside it, which is the one found."""
    image = render().astype(float)
    rng = np.random.default_rng(5)
    patch = template(image.astype(np.uint8), 40, 30)
    # An ellipse along the diagonal u = v round (80, 60): S = [[a, b], [b, a]] with b close to a.
    S = np.array([[[30.0, 28.5], [28.5, 30.0]]])
    inside, outside = (88, 68), (88, 52)  # on the long axis / across it, both in the box's ±17 px, apart
    d = np.subtract(outside, (80, 60))
    assert d @ np.linalg.solve(S[0], d) > CONFIG.chi2_gate  # outside the ellipse
    assert max(abs(d)) <= np.sqrt(CONFIG.chi2_gate * 30.0)  # but inside its bounding box
    for (u, v), noise in ((outside, 0.0), (inside, 25.0)):
        image[v - HALF : v + HALF + 1, u - HALF : u + HALF + 1] = patch + rng.normal(0, noise, patch.shape)
    image = np.clip(image, 0, 255).astype(np.uint8)
    assert ncc(patch, template(image, *inside)) < 0.95  # the inside copy is the worse one
    assert ncc(patch, template(image, *outside)) == pytest.approx(1.0)
    found = search_patches(image, [patch], np.array([[80.0, 60.0]]), S, CONFIG)
    np.testing.assert_allclose(found[0], inside, atol=0.5)
    # ...and with an ellipse round the outside copy, that one is found
    round_it = search_patches(image, [patch], np.array([outside], float), isotropic(2.0), CONFIG)
    np.testing.assert_allclose(round_it[0], outside, atol=0.5)


def test_a_patch_too_far_from_its_prediction_is_not_found():
    image = render()
    u, v = 80, 60
    far = np.array([[u + 20.0, v]])  # 20 px off, the ellipse spans ±4.3 px
    assert np.isnan(search_patches(image, [template(image, u, v)], far, isotropic(2.0), CONFIG)).all()


def test_at_the_border():
    """A centre is a candidate only where the whole template stays in the image: a patch centred
    ``PATCH_HALF_PX`` from the edge is found (at that pixel, with no neighbour to refine it on the
    outer side), one closer to the edge is not, and a prediction off the image finds nothing."""
    wide = render()
    image = np.ascontiguousarray(wide[:, 10:])  # the crop's left edge cuts through texture
    edge = template(image, HALF, 60)  # centred HALF from the left edge: fully inside
    beyond = template(wide, 10 + HALF - 4, 60)  # centred at u = HALF − 4 in the crop: sticks out
    predictions = np.array([[HALF + 1.0, 60.0], [HALF - 4.0, 60.0], [-30.0, 60.0]])
    found = search_patches(image, [edge, beyond, edge], predictions, isotropic(4.0, 3), CONFIG)
    assert found[0, 0] == HALF and abs(found[0, 1] - 60) <= 0.5
    assert np.isnan(found[1:]).all(), found
