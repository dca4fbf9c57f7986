"""Trajectory metrics against cases worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.eval import metrics
from gcs.geometry import euler_zyx_to_quat, quat_from_rotvec, quat_multiply, quat_to_rotation


def line(n: int = 11, speed_mps: float = 1.0, dt_s: float = 0.1):
    t = np.arange(n) * dt_s
    p = np.column_stack([speed_mps * t, np.zeros(n), np.ones(n)])
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    return t, p, q


def test_path_length_of_a_square_and_of_one_point():
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]], float)
    assert metrics.path_length_m(square) == pytest.approx(4.0)
    assert metrics.path_length_m(square[:1]) == 0.0


def test_constant_offset_gives_its_norm_as_ate_and_is_not_aligned_away():
    _, p, _ = line()
    offset = np.array([0.3, -0.4, 0.0])  # |offset| = 0.5
    assert metrics.ate_rmse_m(p + offset, p) == pytest.approx(0.5)
    # 1 m travelled, 0.5 m off at the end: 50 %
    assert metrics.final_drift_percent(p + offset, p) == pytest.approx(50.0)


def test_ate_is_the_rms_not_the_mean():
    p_ref = np.zeros((4, 3))
    p_est = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [2.0, 0, 0]])
    assert metrics.ate_rmse_m(p_est, p_ref) == pytest.approx(1.0)  # sqrt(4 / 4)


def test_linear_drift_percent():
    _, p, _ = line(n=101, dt_s=0.1)  # 10 m
    drift = p.copy()
    drift[:, 1] += np.linspace(0.0, 0.2, len(p))  # 0.2 m sideways at the end
    assert metrics.final_drift_percent(drift, p) == pytest.approx(2.0)
    assert metrics.final_drift_percent(drift, p, distance_m=20.0) == pytest.approx(1.0)
    assert np.isnan(metrics.final_drift_percent(np.zeros((3, 3)), np.zeros((3, 3))))


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_a_known_transform(with_scale):
    rng = np.random.default_rng(3)
    p_ref = rng.normal(size=(50, 3))
    R = quat_to_rotation(euler_zyx_to_quat(0.3, -0.2, 1.1))
    t = np.array([1.0, -2.0, 0.5])
    s = 1.7 if with_scale else 1.0
    # p_ref = s R p_est + t  ⇔  p_est = Rᵀ (p_ref − t) / s
    p_est = (p_ref - t) @ R / s
    R_fit, t_fit, s_fit = metrics.align_umeyama(p_est, p_ref, with_scale=with_scale)
    np.testing.assert_allclose(R_fit, R, atol=1e-10)
    np.testing.assert_allclose(t_fit, t, atol=1e-10)
    assert s_fit == pytest.approx(s)
    aligned = metrics.apply_alignment(p_est, R_fit, t_fit, s_fit)
    assert metrics.ate_rmse_m(aligned, p_ref) == pytest.approx(0.0, abs=1e-10)
    assert metrics.ate_rmse_m(p_est, p_ref) > 0.5


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(4)
    p_ref = rng.normal(size=(30, 3))
    p_est = p_ref * np.array([1.0, 1.0, -1.0])  # a mirror image
    R, _, _ = metrics.align_umeyama(p_est, p_ref)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_rpe_of_a_constant_offset_is_zero_and_of_a_velocity_error_is_per_delta():
    t, p, q = line(n=31, dt_s=0.1)
    rpe = metrics.relative_pose_error(t, p + [5.0, 5.0, 5.0], q, p, q, delta_s=1.0)
    assert rpe.pairs == 21
    assert rpe.translation_rmse_m == pytest.approx(0.0, abs=1e-12)
    slow = p.copy()
    slow[:, 0] *= 0.9  # 0.9 m/s instead of 1 m/s: 0.1 m short per second
    rpe = metrics.relative_pose_error(t, slow, q, p, q, delta_s=1.0)
    assert rpe.translation_rmse_m == pytest.approx(0.1)
    assert rpe.rotation_rmse_deg == pytest.approx(0.0, abs=1e-6)


def test_rpe_of_a_yaw_rate_error():
    t, p, _ = line(n=21, dt_s=0.1)
    p = np.zeros_like(p)  # rotating on the spot
    q_ref = np.array([euler_zyx_to_quat(0, 0, 0.0) for _ in t])
    q_est = np.array([euler_zyx_to_quat(0, 0, np.radians(2.0) * ti) for ti in t])  # 2 °/s off
    rpe = metrics.relative_pose_error(t, p, q_est, p, q_ref, delta_s=0.5)
    assert rpe.rotation_rmse_deg == pytest.approx(1.0)
    assert rpe.translation_rmse_m == pytest.approx(0.0, abs=1e-12)


def test_rpe_without_pairs_and_across_a_gap():
    t, p, q = line(n=5, dt_s=0.1)
    assert metrics.relative_pose_error(t, p, q, p, q, delta_s=1.0).pairs == 0
    gap_t = np.array([0.0, 0.1, 0.2, 3.0, 3.1])
    assert metrics.relative_pose_error(gap_t, p, q, p, q, delta_s=1.0).pairs == 0


def test_attitude_errors_wrap_around_pi():
    q_ref = np.array([euler_zyx_to_quat(0.0, 0.0, np.radians(179.0))])
    q_est = np.array([euler_zyx_to_quat(np.radians(2.0), np.radians(-1.0), np.radians(-179.0))])
    err = np.degrees(metrics.attitude_errors_rad(q_est, q_ref))[0]
    np.testing.assert_allclose(err, [2.0, -1.0, 2.0], atol=1e-9)


def test_pose_error_is_truth_minus_estimate_with_a_world_frame_rotation():
    q_est = euler_zyx_to_quat(0.1, 0.2, 0.3)
    delta = np.array([0.01, -0.02, 0.03])
    q_ref = quat_multiply(quat_from_rotvec(delta), q_est)  # q_true = exp(δθ) ⊗ q_est
    p_est = np.array([[1.0, 2.0, 3.0]])
    e = metrics.pose_errors(p_est, [q_est], p_est + [0.1, 0.0, -0.2], [q_ref])
    np.testing.assert_allclose(e[0], [0.1, 0.0, -0.2, *delta], atol=1e-12)


def test_nees_by_hand():
    e = np.array([[1.0, 2.0], [0.0, 3.0]])
    P = np.array([np.diag([1.0, 4.0]), np.diag([2.0, 9.0])])
    np.testing.assert_allclose(metrics.nees(e, P), [1.0 + 1.0, 1.0])
    singular = np.zeros((1, 2, 2))
    assert np.isnan(metrics.nees(e[:1], singular)[0])
    with pytest.raises(ValueError):
        metrics.nees(e, P[:, :1, :1])


def test_nees_of_a_consistent_estimator_is_its_dimension_and_inside_the_bounds():
    rng = np.random.default_rng(7)
    n, d = 4000, 3
    A = rng.normal(size=(n, d, d))
    P = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(d)  # a different covariance every sample
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(P), rng.normal(size=(n, d)))
    values = metrics.nees(e, P)
    low, high = metrics.nees_bounds(n, d)
    assert low < values.mean() < high
    assert values.mean() == pytest.approx(d, rel=0.05)
    # an overconfident estimator (covariance 4× too small) is far outside
    assert metrics.nees(e, P / 4.0).mean() > high


def test_nees_bounds_shrink_with_samples():
    low1, high1 = metrics.nees_bounds(1, 3)
    low, high = metrics.nees_bounds(1000, 3)
    assert low1 < low < 3.0 < high < high1
    assert np.isnan(metrics.nees_bounds(0, 3)[0])


def test_monte_carlo_nees_of_honest_runs_is_inside_its_band_at_95_percent_of_frames():
    """Each run's errors correlated in time (AR(1), 0.9 from frame to frame, unit variance), runs
    independent: the mean across runs is χ²(M·d)/M frame by frame, where one run's time average
    would be far outside its (independent-sample) bounds half the time."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(3)
    runs, frames, d, rho = 20, 4000, 6, 0.9
    # e[k] = ρ e[k−1] + √(1−ρ²) w[k] along each run, e[0] = w[0] (all runs at once: a linear filter)
    w = rng.normal(size=(runs, frames, d))
    w[:, 0] /= np.sqrt(1.0 - rho**2)
    errors = lfilter([np.sqrt(1.0 - rho**2)], [1.0, -rho], w, axis=1)
    # the NEES of a unit covariance is the squared norm (metrics.nees, checked on one run, loops per frame)
    per_run = list((errors**2).sum(axis=2))
    np.testing.assert_allclose(metrics.nees(errors[0], np.broadcast_to(np.eye(d), (frames, d, d))), per_run[0],
                               rtol=1e-12)
    result = metrics.monte_carlo_nees(per_run, d)
    assert result["runs"] == runs and result["frames"] == frames
    assert result["bounds95"] == list(metrics.nees_bounds(runs, d))
    assert 0.92 < result["inside_fraction"] < 0.98
    low, high = metrics.nees_bounds(frames, d)
    outside = sum(not low <= r.mean() <= high for r in per_run)
    assert 5 <= outside <= 15  # expected ~53 %: the time average's spread is 3.1× the band's
    assert result["inside_fraction"] + result["above_fraction"] + result["below_fraction"] == pytest.approx(1.0)
    over = metrics.monte_carlo_nees([2.25 * r for r in per_run], d)  # σ 1.5× too small
    assert over["above_fraction"] > 0.95 and over["anees_median"] == pytest.approx(2.25 * result["anees_median"])


def test_a_consistent_estimate_of_a_random_walk_fails_the_per_run_bounds_and_passes_monte_carlo():
    """What nothing observes (VIO's position and yaw once the target is out of view) has a
    random-walk error: with P_k = k·q the estimate is exactly consistent, yet a 60 s run's mean NEES
    lands anywhere in ~2.4–11.5 (d = 6, 1801 frames), outside the independent-sample bounds
    [5.84, 6.16] in ~95 % of runs. The Monte Carlo band holds it, but a table of 20 runs is itself a
    draw: the fraction of its frames inside scatters widely round 95 %."""
    rng = np.random.default_rng(5)
    runs, frames, d = 400, 1801, 6
    x = np.cumsum(rng.normal(size=(runs, frames, d)), axis=1)
    per_run = (x**2).sum(axis=2) / np.arange(1, frames + 1)
    means = per_run.mean(axis=1)
    assert means.mean() == pytest.approx(d, rel=0.05)
    low, high = metrics.nees_bounds(frames, d)
    assert np.mean((means >= low) & (means <= high)) < 0.1
    spread = np.quantile(means, [0.025, 0.975])
    assert spread[0] < 3.0 and spread[1] > 10.0
    inside = [metrics.monte_carlo_nees(list(per_run[i:i + 20]), d)["inside_fraction"] for i in range(0, runs, 20)]
    assert np.median(inside) > 0.9
    assert min(inside) < 0.85  # an honest table can read 85 % inside, or less


def test_monte_carlo_nees_drops_frames_without_nees_and_beyond_the_shortest_run():
    a, b = np.array([6.0, np.nan, 6.0, 6.0]), np.array([6.0, 6.0, 6.0])
    result = metrics.monte_carlo_nees([a, b], 6)
    assert result["frames"] == 2 and result["anees_mean"] == 6.0
    assert metrics.monte_carlo_nees([np.full(3, np.nan)], 6)["frames"] == 0
    with pytest.raises(ValueError, match="no runs"):
        metrics.monte_carlo_nees([], 6)


def test_shape_errors_are_specific():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        metrics.ate_rmse_m(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="equal length"):
        metrics.ate_rmse_m(np.zeros((3, 3)), np.zeros((4, 3)))
    t, p, q = line()
    with pytest.raises(ValueError, match="increasing"):
        metrics.relative_pose_error(t[::-1], p, q, p, q)
