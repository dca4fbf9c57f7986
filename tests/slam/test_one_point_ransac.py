"""1-point RANSAC (:func:`gcs.slam.update.one_point_ransac`) on cases whose inliers are known.

The state is a 2-D image shift ``δ`` [px] with a Gaussian prior ``P``; match ``j`` moves by
``a_j δ`` (``H_j = a_j I``: near features move more than far ones, as with depth), so an inlier's
innovation is ``a_j δ`` plus a small, bounded noise, and an outlier's is that plus a gross error.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs.config import EkfConfig
from gcs.slam.update import one_point_ransac

PIXEL_VAR = 4.0  # σ = 2 px, the EKF's default
NOISE_PX = 0.25  # inliers' noise bound per axis: a residual stays ≤ ~1.1 px, well inside the 2 px threshold


def linear_model(a: np.ndarray, prior_var: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(H, P Hᵀ, S)`` of matches that move by ``a_j δ`` under a prior ``P = prior_var · I``."""
    m = len(a)
    H = np.zeros((2 * m, 2))
    H[0::2, 0] = a
    H[1::2, 1] = a
    P = prior_var * np.eye(2)
    PHt = P @ H.T
    S = np.array([H[2 * j : 2 * j + 2] @ PHt[:, 2 * j : 2 * j + 2] + PIXEL_VAR * np.eye(2) for j in range(m)])
    return H, PHt, S


def innovations(rng: np.random.Generator, a: np.ndarray, shift_px: np.ndarray, outliers: np.ndarray) -> np.ndarray:
    """``a_j δ`` plus bounded noise, and a gross error of 15–30 px in a random direction where ``outliers``."""
    nu = a[:, None] * shift_px + rng.uniform(-NOISE_PX, NOISE_PX, (len(a), 2))
    angle = rng.uniform(0, 2 * np.pi, outliers.sum())
    nu[outliers] += rng.uniform(15, 30, outliers.sum())[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    return nu


def test_the_inliers_of_a_known_shift_are_found_among_gross_outliers():
    rng = np.random.default_rng(0)
    a = rng.uniform(0.7, 1.5, 20)
    outliers = np.zeros(20, bool)
    outliers[rng.choice(20, 6, replace=False)] = True
    H, PHt, S = linear_model(a, prior_var=1e4)  # a vague prior: the matches decide the shift
    nu = innovations(rng, a, np.array([4.0, -3.0]), outliers)
    config = EkfConfig()
    assert config.ransac_hypotheses >= 20  # every match is a hypothesis: the result does not hang on the draw
    inlier = one_point_ransac(nu, H, PHt, S, config, np.random.default_rng(1))
    assert inlier.dtype == bool and inlier.shape == (20,)
    np.testing.assert_array_equal(inlier, ~outliers)


def test_fewer_hypotheses_than_matches_still_find_the_inliers():
    """5 hypotheses of 20 matches, 14 of them inliers: a draw of outliers only is 6 in 15,504."""
    a = np.linspace(0.7, 1.5, 20)
    outliers = np.arange(20) % 10 < 3
    config = dataclasses.replace(EkfConfig(), ransac_hypotheses=5)
    H, PHt, S = linear_model(a, prior_var=1e4)
    nu = innovations(np.random.default_rng(2), a, np.array([-6.0, 2.0]), outliers)
    for seed in range(10):
        np.testing.assert_array_equal(one_point_ransac(nu, H, PHt, S, config, np.random.default_rng(seed)), ~outliers)


def test_the_prior_decides_between_two_consistent_groups():
    """10 matches agree on a 10 px shift, 6 on none. With a vague prior the larger group wins; with
    a confident prior of no shift, one match cannot move the state 10 px, and the 6 win."""
    rng = np.random.default_rng(3)
    a = rng.uniform(0.8, 1.2, 16)
    shifted = np.arange(16) < 10
    nu = rng.uniform(-NOISE_PX, NOISE_PX, (16, 2))
    nu[shifted] += a[shifted, None] * np.array([10.0, 0.0])
    config = EkfConfig()
    vague = one_point_ransac(nu, *linear_model(a, prior_var=1e4), config, np.random.default_rng(0))
    np.testing.assert_array_equal(vague, shifted)
    confident = one_point_ransac(nu, *linear_model(a, prior_var=1e-6), config, np.random.default_rng(0))
    np.testing.assert_array_equal(confident, ~shifted)


@pytest.mark.parametrize("m", [0, 1])
def test_too_few_matches_to_vote_are_all_kept(m):
    H, PHt, S = linear_model(np.ones(m), prior_var=1e4)
    inlier = one_point_ransac(np.full((m, 2), 50.0), H, PHt, S, EkfConfig(), np.random.default_rng(0))
    assert inlier.dtype == bool and inlier.tolist() == [True] * m


def test_two_matches_that_disagree_keep_one():
    """Each explains only itself: the best hypothesis keeps exactly one of them, never both or none."""
    a = np.ones(2)
    nu = np.array([[5.0, 0.0], [-5.0, 8.0]])
    for seed in range(5):
        inlier = one_point_ransac(nu, *linear_model(a, prior_var=1e4), EkfConfig(), np.random.default_rng(seed))
        assert inlier.sum() == 1, inlier


def test_a_match_is_an_inlier_within_the_threshold_and_not_beyond():
    """With a vague prior, match i's hypothesis predicts every match at ``ν_i`` (all ``a = 1``), so a
    match's residual is its distance to ``ν_i``: 0.9 threshold is in, 1.1 threshold out."""
    H, PHt, S = linear_model(np.ones(3), prior_var=1e8)
    config = EkfConfig()
    t = config.ransac_threshold_px
    nu = np.array([[3.0, 3.0], [3.0 + 0.9 * t, 3.0], [3.0, 3.0 - 1.1 * t]])  # 2 is 1.1 t from 0, 1.4 t from 1
    assert one_point_ransac(nu, H, PHt, S, config, np.random.default_rng(0)).tolist() == [True, True, False]
    tighter = dataclasses.replace(config, ransac_threshold_px=0.8 * t)  # now no two agree
    assert one_point_ransac(nu, H, PHt, S, tighter, np.random.default_rng(0)).sum() == 1
