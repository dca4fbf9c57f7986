"""The measurement step's pieces: innovation covariances per feature."""

from __future__ import annotations

import numpy as np

from gcs.slam.update import innovation_covariances


def test_innovation_covariances_are_the_diagonal_blocks_of_h_p_ht_plus_the_pixel_noise():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(9, 9))
    P = A @ A.T
    H = rng.normal(size=(6, 9))  # three features' (u, v) rows
    full = H @ P @ H.T
    S = innovation_covariances(H, P @ H.T, 4.0)
    assert S.shape == (3, 2, 2)
    for i in range(3):
        np.testing.assert_allclose(S[i], full[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] + 4.0 * np.eye(2), rtol=1e-12)


def _subpixel(line, k):
    """The reference parabola vertex through ``line[k-1:k+2]`` (0 at an edge or without a peak)."""
    if k == 0 or k == len(line) - 1 or line[k - 1] < -0.5 or line[k + 1] < -0.5:
        return 0.0
    denom = line[k - 1] - 2.0 * line[k] + line[k + 1]
    if denom >= -1e-9:
        return 0.0
    return min(0.5, max(-0.5, 0.5 * (line[k - 1] - line[k + 1]) / denom))


def _search_patch_one_by_one(grey, patch, uv_pred, S, config):
    """The per-feature active search that :func:`search_patches` replaced, kept as the reference."""
    import math

    import cv2

    from gcs.slam.features import PATCH_HALF_PX

    h_img, w_img = grey.shape
    s_uu, s_uv, s_vv = float(S[0, 0]), float(S[0, 1]), float(S[1, 1])
    u_pred, v_pred = float(uv_pred[0]), float(uv_pred[1])
    cap = config.max_search_half_px
    half_u = min(max(math.sqrt(config.chi2_gate * max(s_uu, 0.0)), 1.0), cap)
    half_v = min(max(math.sqrt(config.chi2_gate * max(s_vv, 0.0)), 1.0), cap)
    u0 = max(math.floor(u_pred - half_u), PATCH_HALF_PX)
    u1 = min(math.ceil(u_pred + half_u), w_img - 1 - PATCH_HALF_PX)
    v0 = max(math.floor(v_pred - half_v), PATCH_HALF_PX)
    v1 = min(math.ceil(v_pred + half_v), h_img - 1 - PATCH_HALF_PX)
    if u1 < u0 or v1 < v0:
        return None
    region = grey[v0 - PATCH_HALF_PX : v1 + PATCH_HALF_PX + 1, u0 - PATCH_HALF_PX : u1 + PATCH_HALF_PX + 1]
    score = cv2.matchTemplate(region, patch, cv2.TM_CCOEFF_NORMED)
    det = s_uu * s_vv - s_uv * s_uv
    _, best, _, (j, i) = cv2.minMaxLoc(score)
    if math.isfinite(best) and best < config.ncc_threshold:
        return None
    du, dv = u0 + j - u_pred, v0 + i - v_pred
    if not (math.isfinite(best) and (s_vv * du * du - 2.0 * s_uv * du * dv + s_uu * dv * dv) / det <= config.chi2_gate):
        du = np.arange(u0, u1 + 1) - u_pred
        dv = np.arange(v0, v1 + 1) - v_pred
        m2 = (s_vv / det * du * du)[None, :] + (s_uu / det * dv * dv)[:, None] - np.outer(2.0 * s_uv / det * dv, du)
        outside = ~(m2 <= config.chi2_gate)
        if outside.all():
            outside.flat[int(np.argmin(m2))] = False
        outside |= np.isnan(score)
        score[outside] = -1.0
        _, best, _, (j, i) = cv2.minMaxLoc(score)
        if best < config.ncc_threshold:
            return None
    row, col = score[i].tolist(), score[:, j].tolist()
    return np.array([u0 + j + _subpixel(row, j), v0 + i + _subpixel(col, i)])


def test_the_batched_active_search_finds_what_the_per_feature_search_found():
    """Every branch: matches inside the ellipse, the box's best outside it (masked), a sub-pixel
    ellipse, a flat template (no correlation), below the threshold, off the image, no template."""
    import cv2

    from gcs.config import EkfConfig
    from gcs.slam.update import search_patches

    rng = np.random.default_rng(1)
    grey = cv2.GaussianBlur(rng.integers(0, 256, (120, 160), dtype=np.uint8), (5, 5), 1.2)
    config = EkfConfig()
    truth = rng.uniform(20, 140, size=(40, 2)).round()
    truth[:, 1] = np.clip(truth[:, 1], 15, 100)
    templates = [grey[int(v) - 7 : int(v) + 8, int(u) - 7 : int(u) + 8].copy() for u, v in truth]
    uv_pred = truth + rng.normal(0.0, 2.0, size=truth.shape)
    S = np.array([[[a, c], [c, b]] for a, b, c in zip(rng.uniform(0.05, 40, 40), rng.uniform(0.05, 40, 40),
                                                       rng.uniform(-0.3, 0.3, 40))])
    S[:, 0, 1] = S[:, 1, 0] = S[:, 0, 1] * np.sqrt(S[:, 0, 0] * S[:, 1, 1])
    S[5] = [[400.0, 0.0], [0.0, 0.02]]  # flat ellipse: the box's best is often outside it
    S[6] = [[0.01, 0.0], [0.0, 0.01]]  # under a pixel
    uv_pred[7] = [-50.0, 60.0]  # off the image
    templates[8] = np.full((15, 15), 99, np.uint8)  # no texture: NaN correlation
    templates[9] = None
    templates[10] = 255 - templates[10]  # anti-correlated: below the threshold
    found = search_patches(grey, templates, uv_pred, S, config)
    reference = [None if t is None else _search_patch_one_by_one(grey, t, uv, s, config)
                 for t, uv, s in zip(templates, uv_pred, S, strict=True)]
    for k, (got, want) in enumerate(zip(found, reference, strict=True)):
        if want is None:
            assert np.all(np.isnan(got)), k
        else:
            np.testing.assert_array_equal(got, want, err_msg=str(k))
    assert 10 <= sum(r is not None for r in reference) < 38


def test_the_compiled_sub_pixel_peak_is_the_python_parabola_in_double_precision():
    """On float32 scores whose neighbours differ enough for float32 arithmetic to round."""
    from gcs.slam.update import _match_in_ellipse

    rng = np.random.default_rng(2)
    out = np.zeros((1, 2))
    for _ in range(2000):
        score = rng.uniform(-1.0, 1.0, (9, 11)).astype(np.float32)
        i, j = int(rng.integers(0, 9)), int(rng.integers(0, 11))
        score[i, j] = rng.choice([1.0, 0.99])
        assert _match_in_ellipse(score, j, i, float(score[i, j]), 100, 50, 0.0, 0.0, 1.0, 0.0, 1.0, 9.21, False, out, 0)
        assert out[0].tolist() == [100 + j + _subpixel(score[i].tolist(), j), 50 + i + _subpixel(score[:, j].tolist(), i)]
