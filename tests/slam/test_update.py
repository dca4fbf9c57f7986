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
