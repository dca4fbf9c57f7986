"""Optical-flow balancing on synthetic images moved by known amounts."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs.config import CameraConfig, FlowConfig
from gcs.errors import VisionError
from gcs.geometry import R_BC, camera_matrix, project, quat_from_rotvec, quat_multiply, quat_to_rotation
from gcs.messages import FlowResult, ImuSample
from gcs.vision.flow import (
    FlowBalancer,
    balance,
    confidence,
    expansion_rate,
    integrate_gyro,
    rotate_pixels,
    to_grey,
)

from .conftest import make_texture, shifted

DT = 1.0 / 30.0


def gyro_samples(t0: float, t1: float, rate_rad_s, hz: float = 200.0) -> list[ImuSample]:
    """Samples of a constant body rate at ``hz`` strictly after ``t0`` up to ``t1``."""
    times = np.arange(t1, t0, -1.0 / hz)[::-1]
    return [ImuSample(float(t), np.array([0.0, 0.0, 9.81]), np.asarray(rate_rad_s, dtype=float)) for t in times]


def still_gyro(k: int) -> list[ImuSample]:
    """The gyro of a camera that does not rotate, between frames k − 1 and k."""
    return gyro_samples((k - 1) * DT, k * DT, [0.0, 0.0, 0.0]) if k else []


def run(balancer: FlowBalancer, frames, imu=still_gyro) -> list[FlowResult]:
    return [balancer.step(frame, k * DT, imu(k)) for k, frame in enumerate(frames)]


# --- pure functions ---------------------------------------------------------------------------


def test_balance_is_the_papers_law_and_the_floor_damps_it():
    assert balance(3.0, 1.0) == pytest.approx(0.5)
    assert balance(1.0, 3.0) == pytest.approx(-0.5)
    assert balance(2.0, 0.0) == pytest.approx(1.0)
    assert balance(0.0, 0.0) == 0.0
    assert balance(3.0, 1.0, floor=4.0) == pytest.approx(0.25)
    assert balance(0.1, 0.2, floor=1.0) == pytest.approx(-0.1 / 1.3)


def test_confidence_needs_both_hemifields_and_motion():
    c = FlowConfig()
    moving = c.flow_noise_px + c.min_flow_px
    assert confidence(200, 200, moving, c) == pytest.approx(1.0)
    assert confidence(200, 0, moving, c) == 0.0  # a blank hemifield: no balance
    assert confidence(200, 200, 0.0, c) == 0.0  # nothing moves
    assert confidence(200, 200, c.flow_noise_px, c) == 0.0  # only noise moves
    assert 0.0 < confidence(c.min_features_per_side // 2, 200, moving, c) < 1.0


def test_integrate_gyro_is_exact_for_a_constant_rate_and_skips_bad_samples():
    rate = np.array([0.1, -0.2, 0.6])
    samples = gyro_samples(0.0, DT, rate)
    R = integrate_gyro(samples, 0.0, DT)
    np.testing.assert_allclose(R, quat_to_rotation(quat_from_rotvec(rate * DT)), atol=1e-12)
    shuffled = samples[::-1]
    np.testing.assert_allclose(integrate_gyro(shuffled, 0.0, DT), R, atol=1e-12)
    bad = [ImuSample(0.01, np.zeros(3), np.array([np.nan, 0.0, 0.0])),
           ImuSample(float("nan"), np.zeros(3), np.zeros(3)),
           ImuSample(0.02, np.zeros(3), np.zeros(2))]
    np.testing.assert_allclose(integrate_gyro(samples + bad, 0.0, DT), R, atol=1e-12)
    assert integrate_gyro(bad, 0.0, DT) is None
    assert integrate_gyro([], 0.0, DT) is None
    assert integrate_gyro(samples, DT, 0.0) is None  # time going backwards


def test_rotate_pixels_matches_projecting_rotated_points_at_any_depth():
    camera = CameraConfig()
    rng = np.random.default_rng(3)
    p_C0 = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-0.5, 0.5, 50), np.ones(50)])
    p_C0 *= rng.uniform(0.3, 20.0, size=(50, 1))  # depth does not matter for rotational flow
    R_B0B1 = quat_to_rotation(quat_from_rotvec(np.array([0.02, -0.03, 0.05])))
    R_C0C1 = R_BC.T @ R_B0B1 @ R_BC
    truth = project(p_C0 @ R_C0C1, camera)  # the same points seen from the rotated camera
    predicted, ok = rotate_pixels(project(p_C0, camera), R_B0B1, camera)
    assert ok.all()
    np.testing.assert_allclose(predicted, truth, atol=1e-3)


def test_integrate_gyro_holds_samples_of_equal_time_in_their_order():
    a, b = np.array([0.0, 0.0, 0.4]), np.array([0.3, 0.0, 0.0])
    samples = [ImuSample(0.5 * DT, np.zeros(3), a), ImuSample(0.5 * DT, np.zeros(3), b)]
    # the first is held from t0 to its time, the second from there to t1
    expected = quat_to_rotation(quat_multiply(quat_from_rotvec(a * 0.5 * DT), quat_from_rotvec(b * 0.5 * DT)))
    np.testing.assert_allclose(integrate_gyro(samples, 0.0, DT), expected, atol=1e-12)
    assert not np.allclose(integrate_gyro(samples[::-1], 0.0, DT), expected, atol=1e-6)


def test_rotate_pixels_marks_bearings_turned_behind_the_camera():
    camera = CameraConfig()
    points = np.array([[5.0, 180.0], [320.0, 180.0], [635.0, 180.0]])
    R_B0B1 = quat_to_rotation(quat_from_rotvec(np.array([0.0, 0.0, np.radians(120.0)])))  # yaw 120° left
    predicted, ok = rotate_pixels(points, R_B0B1, camera)
    assert ok.tolist() == [True, False, False]  # only the leftmost bearing stays in front
    np.testing.assert_array_equal(predicted[1:], 0.0)
    alone, ok_alone = rotate_pixels(points[:1], R_B0B1, camera)
    assert ok_alone.all() and predicted.dtype == alone.dtype == np.float32
    np.testing.assert_array_equal(predicted[:1], alone)  # the same whether or not others fall behind


def test_expansion_rate_recovers_one_over_ttc():
    rng = np.random.default_rng(1)
    centre = (320.0, 180.0)
    p0 = rng.uniform([200, 100], [440, 260], size=(60, 2))
    scale = 1.02  # Z0 / Z1 over one frame
    flow = (scale - 1.0) * (p0 - centre) + [0.3, -0.2]  # plus a translation, which must not matter
    assert expansion_rate(p0, flow, centre, DT) == pytest.approx((scale - 1.0) / DT)
    assert np.isnan(expansion_rate(p0[:2], flow[:2], centre, DT))
    assert np.isnan(expansion_rate(p0, flow, centre, 0.0))


# --- the step on synthetic frames --------------------------------------------------------------


def test_translation_is_tracked_in_both_hemifields(texture):
    balancer = FlowBalancer()
    frames = [shifted(texture, 2.5 * k, -1.25 * k) for k in range(6)]
    results = run(balancer, frames)
    assert results[0].confidence == 0.0 and len(results[0].points_left) == 0  # first frame: no flow
    for r in results[1:]:
        assert 150 <= len(r.points_left) <= 200 and 150 <= len(r.points_right) <= 200
        flows = np.concatenate([r.flow_left, r.flow_right])
        np.testing.assert_allclose(np.median(flows, axis=0), [2.5, -1.25], atol=0.05)
        assert np.all(r.points_left[:, 0] < 320) and np.all(r.points_right[:, 0] >= 320)
        assert abs(r.omega) < 0.05  # the same flow on both sides: balanced
        assert r.confidence > 0.9


def test_more_flow_on_the_left_turns_right(texture):
    """Fig. 2: the closer side flows faster: Ω > 0 when the left side flows more."""
    left_texture, right_texture = texture[:, :450], make_texture(600, 450, seed=7)

    def frame(k: int, left_px: float, right_px: float) -> np.ndarray:
        left = shifted(left_texture, -left_px * k, 0.0, size=(320, 360))
        right = shifted(right_texture, right_px * k, 0.0, size=(320, 360))
        return np.ascontiguousarray(np.concatenate([left, right], axis=1))

    for left_px, right_px, sign in ((4.0, 1.0, +1), (1.0, 4.0, -1)):
        results = run(FlowBalancer(), [frame(k, left_px, right_px) for k in range(8)])
        for r in results[1:]:
            assert np.sign(r.omega) == sign
        assert abs(results[-1].omega) > 0.4


def test_forward_backward_check_drops_tracks_into_an_occlusion(texture):
    first = shifted(texture, 0.0, 0.0)
    second = shifted(texture, 2.0, 0.0)
    rng = np.random.default_rng(5)
    second[100:260, 150:500] = cv2.GaussianBlur(rng.integers(0, 256, (160, 350, 3), dtype=np.uint8), (0, 0), 1.5)

    def wrong_fraction(fb_check: bool) -> tuple[float, int]:
        balancer = FlowBalancer(config=dataclasses.replace(FlowConfig(), fb_check=fb_check))
        balancer.step(first, 0.0)
        r = balancer.step(second, DT)
        flows = np.concatenate([r.flow_left, r.flow_right])
        wrong = np.linalg.norm(flows - [2.0, 0.0], axis=1) > 1.0
        return float(wrong.mean()), len(flows)

    wrong_on, kept_on = wrong_fraction(True)
    wrong_off, kept_off = wrong_fraction(False)
    assert kept_on < kept_off
    assert wrong_off > 0.05
    assert wrong_on < 0.2 * wrong_off


def test_derotation_removes_a_pure_camera_rotation(texture):
    """A rotating camera sees the homography K·R_C0C1ᵀ·K⁻¹; the gyro predicts all of that flow."""
    camera = dataclasses.replace(CameraConfig(), k1=0.0)  # a homography is exact without distortion
    K = camera_matrix(camera)
    rate = np.array([0.0, 0.1, 0.5])  # body FLU: yawing left and pitching
    view = np.array([[1.0, 0.0, -130.0], [0.0, 1.0, -120.0], [0.0, 0.0, 1.0]])  # inside the texture

    def frame(k: int) -> np.ndarray:
        R_B0Bk = quat_to_rotation(quat_from_rotvec(rate * k * DT))
        H = K @ (R_BC.T @ R_B0Bk @ R_BC).T @ np.linalg.inv(K) @ view
        grey = cv2.warpPerspective(texture, H, (640, 360), flags=cv2.INTER_LINEAR)
        return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)

    frames = [frame(k) for k in range(5)]
    imu = lambda k: gyro_samples((k - 1) * DT, k * DT, rate) if k else []  # noqa: E731
    on = run(FlowBalancer(camera), frames, imu)
    off = run(FlowBalancer(camera, dataclasses.replace(FlowConfig(), derotate=False)), frames, imu)
    for r_on, r_off in zip(on[1:], off[1:], strict=True):
        assert r_on.derotated and not r_off.derotated
        raw = np.median(np.linalg.norm(np.concatenate([r_off.flow_left, r_off.flow_right]), axis=1))
        left_over = np.median(np.linalg.norm(np.concatenate([r_on.flow_left, r_on.flow_right]), axis=1))
        assert raw > 5.0  # the yaw moves the image by several pixels per frame
        assert left_over < 0.1
        assert abs(r_on.omega) < 0.1
        assert r_on.confidence == 0.0  # what is left is noise: nothing to steer by
        assert r_off.confidence > 0.9  # without the gyro, rotation looks like motion


def test_expansion_of_a_zooming_view_gives_the_ttc(texture):
    scale_per_frame = 1.015
    base = shifted(texture, 0.0, 0.0)

    def frame(k: int) -> np.ndarray:
        s = scale_per_frame**k
        M = np.array([[s, 0.0, 320.0 * (1 - s)], [0.0, s, 180.0 * (1 - s)]])
        return cv2.warpAffine(base, M, (640, 360), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    results = run(FlowBalancer(), [frame(k) for k in range(16)])
    expected_rate = (scale_per_frame - 1.0) / DT
    assert results[-1].expansion_rate_per_s == pytest.approx(expected_rate, rel=0.1)
    assert results[-1].ttc_s == pytest.approx(1.0 / expected_rate, rel=0.1)
    assert abs(results[-1].omega) < 0.1  # symmetric expansion is balanced


def test_a_still_view_is_not_a_balanced_one(texture):
    frame = shifted(texture, 0.0, 0.0)
    results = run(FlowBalancer(), [frame] * 4)
    assert all(r.confidence == 0.0 and r.omega == 0.0 for r in results)
    assert len(results[-1].points_left) > 100  # tracked, just not moving


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((360, 640, 3), np.uint8),
        np.full((360, 640, 3), 255, np.uint8),
        np.dstack([np.zeros((360, 640), np.uint8), np.full((360, 640), 255, np.uint8), np.zeros((360, 640), np.uint8)]),
        np.zeros((10, 10, 3), np.uint8),
        np.zeros((1, 1, 3), np.uint8),
        np.zeros((1, 640, 3), np.uint8),
        np.zeros((47, 641, 3), np.uint8),
    ],
    ids=["black", "saturated", "all-green", "tiny", "1x1", "one-row", "below-min"],
)
def test_blank_and_tiny_frames_give_low_confidence_results(image):
    balancer = FlowBalancer()
    for k in range(3):
        r = balancer.step(image, k * DT, gyro_samples((k - 1) * DT, k * DT, [0, 0, 0.3]))
        assert r.confidence == 0.0 and r.omega == 0.0
        assert np.isinf(r.ttc_s)


def test_odd_sized_frames_and_size_changes_are_tracked(texture):
    grey = make_texture(600, 900, seed=2)
    balancer = FlowBalancer()
    for k in range(3):  # 641 × 359: no intrinsics for that size, so no de-rotation
        image = cv2.cvtColor(cv2.warpAffine(grey, np.float32([[1, 0, 2 * k - 50], [0, 1, -40]]), (641, 359)), cv2.COLOR_GRAY2BGR)
        r = balancer.step(image, k * DT)
    assert len(r.points_left) > 100 and not r.derotated
    np.testing.assert_allclose(np.median(r.flow_left, axis=0), [2.0, 0.0], atol=0.1)
    r = balancer.step(shifted(texture, 0.0, 0.0), 3 * DT)  # back to 640 × 360: starts over
    assert r.confidence == 0.0 and len(r.points_left) == 0
    r = balancer.step(shifted(texture, 1.0, 0.0)[:, :, 0], 4 * DT)  # a grey frame of the same size
    assert len(r.points_left) > 100


def test_bad_gyro_samples_disable_derotation_not_the_step(texture):
    balancer = FlowBalancer()
    nan_imu = [ImuSample(t, np.zeros(3), np.full(3, np.nan)) for t in (0.01, 0.02, 0.03)]
    huge_imu = [ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 1e4])) for t in (0.04, 0.05, 0.06)]
    balancer.step(shifted(texture, 0.0, 0.0), 0.0)
    r1 = balancer.step(shifted(texture, 3.0, 0.0), DT, nan_imu)
    r2 = balancer.step(shifted(texture, 6.0, 0.0), 2 * DT, huge_imu)
    r3 = balancer.step(shifted(texture, 9.0, 0.0), 2 * DT, ())  # no time passed
    r4 = balancer.step(shifted(texture, 12.0, 0.0), float("nan"), ())
    for r in (r1, r2, r3, r4):
        assert not r.derotated
        assert 0.0 < r.confidence <= 0.5  # halved: rotation may be inside the balance
        assert np.isfinite(r.omega)


@pytest.mark.parametrize(
    "image",
    [np.zeros((360, 640, 3), np.float32), np.zeros((360, 640, 4), np.uint8), np.zeros((0, 0, 3), np.uint8),
     np.zeros((360, 640, 3, 1), np.uint8), "not an image", None],
    ids=["float", "bgra", "empty", "4-d", "str", "none"],
)
def test_non_images_raise_a_vision_error(image):
    with pytest.raises(VisionError):
        FlowBalancer().step(image, 0.0)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    height=st.integers(1, 80), width=st.integers(1, 120), channels=st.sampled_from([None, 1, 3]),
    seed=st.integers(0, 2**16), t_s=st.floats(allow_nan=True, allow_infinity=True),
)
def test_any_uint8_frame_gives_a_result_or_a_vision_error(height, width, channels, seed, t_s):
    rng = np.random.default_rng(seed)
    shape = (height, width) if channels is None else (height, width, channels)
    balancer = FlowBalancer()
    for k in range(2):
        image = rng.integers(0, 256, shape, dtype=np.uint8)
        try:
            r = balancer.step(image, t_s + k, [ImuSample(t_s, np.zeros(3), rng.normal(size=3))])
        except VisionError:
            continue
        assert -1.0 <= r.omega <= 1.0 and 0.0 <= r.confidence <= 1.0


def test_to_grey_passes_grey_through():
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert to_grey(grey) is not None and np.array_equal(to_grey(grey), grey)
    assert to_grey(np.dstack([grey] * 3)).shape == (3, 4)
