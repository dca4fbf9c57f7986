"""The EKF's start: level as before on a level body, from gravity on one that is not (EuRoC's IMU
has x up)."""

from __future__ import annotations

import dataclasses

import numpy as np

from gcs.config import Config
from gcs.geometry import camera_mount, quat_to_rotation
from gcs.inertial import GRAVITY_MPS2
from gcs.messages import Frame, ImuSample
from gcs.slam.ekf import START_SAMPLES, Ekf
from tests.slam.test_camera_mount import EUROC

IMU_DT = 0.005


def tilted_config() -> Config:
    return dataclasses.replace(Config(), camera=EUROC)


def at_rest(f_B: np.ndarray, rng: np.random.Generator, k: int, t0: float = 1.0) -> ImuSample:
    """Sample ``k`` of a body at rest reading ``f_B`` with 0.03 m/s² and 1 mrad/s of noise."""
    return ImuSample(t0 + k * IMU_DT, f_B + rng.normal(scale=0.03, size=3), rng.normal(scale=1e-3, size=3))


def test_a_level_body_starts_level_at_its_first_sample_as_before():
    ekf = Ekf(Config())
    ekf.feed_imu(ImuSample(1.0, np.array([0.2, -0.1, GRAVITY_MPS2]), np.zeros(3)))  # ~1.3° of accelerometer bias
    assert ekf.state is not None and ekf.state.t_s == 1.0
    np.testing.assert_array_equal(ekf.state.q_WB, [1.0, 0.0, 0.0, 0.0])


def test_a_body_with_x_up_takes_its_attitude_from_gravity_at_its_first_samples_time():
    rng = np.random.default_rng(0)
    f_B = np.array([GRAVITY_MPS2 * np.cos(0.1), 0.3, GRAVITY_MPS2 * np.sin(0.1)])  # x up, 6° off and a bit
    ekf = Ekf(tilted_config())
    for k in range(START_SAMPLES - 1):
        ekf.feed_imu(at_rest(f_B, rng, k))
        assert ekf.state is None  # waiting for gravity
    ekf.feed_imu(at_rest(f_B, rng, START_SAMPLES - 1))
    state = ekf.state
    assert state is not None and state.t_s == 1.0 + (START_SAMPLES - 1) * IMU_DT  # started at 1.0, propagated since
    R_WB = quat_to_rotation(state.q_WB)
    up = R_WB @ (f_B / np.linalg.norm(f_B))
    assert np.degrees(np.arccos(up[2])) < 0.1  # the mean of 20 noisy samples: within a tenth of a degree
    axis_W = R_WB @ camera_mount(EUROC)[0][:, 2]
    assert abs(np.degrees(np.arctan2(axis_W[1], axis_W[0]))) < 0.2  # W's x: the camera's axis seen from above
    assert np.linalg.norm(state.p_B_in_W_m) < 1e-4 and np.linalg.norm(state.v_B_in_W_mps) < 1e-3


def test_held_at_rest_a_tilted_start_stays_put_where_a_level_one_would_fall():
    rng = np.random.default_rng(1)
    f_B = np.array([GRAVITY_MPS2, 0.0, 0.0])
    ekf = Ekf(tilted_config())
    for k in range(200):  # 1 s
        ekf.feed_imu(at_rest(f_B, rng, k))
    # started level, gravity along the body's x would be a horizontal 1 g: 4.9 m in the second
    assert np.linalg.norm(ekf.state.p_B_in_W_m) < 0.01


def test_a_frame_does_not_wait_for_gravity():
    rng = np.random.default_rng(2)
    ekf = Ekf(tilted_config())
    for k in range(5):
        ekf.feed_imu(at_rest(np.array([GRAVITY_MPS2, 0.0, 0.0]), rng, k))
    snapshot = ekf.feed_frame(Frame(1.0 + 4 * IMU_DT, np.zeros((EUROC.height_px, EUROC.width_px), np.uint8), 0))
    assert ekf.state is not None and ekf.state.t_s == 1.0 + 4 * IMU_DT
    up = quat_to_rotation(snapshot.q_WB) @ [1.0, 0.0, 0.0]
    assert up[2] > 0.999


def test_corrupt_and_old_samples_while_waiting_are_dropped_and_counted():
    rng = np.random.default_rng(3)
    f_B = np.array([GRAVITY_MPS2, 0.0, 0.0])
    ekf = Ekf(tilted_config())
    ekf.feed_imu(at_rest(f_B, rng, 1))
    ekf.feed_imu(ImuSample(1.1, np.array([np.nan, 0.0, 0.0]), np.zeros(3)))
    ekf.feed_imu(at_rest(f_B, rng, 0))  # older than the first
    for k in range(2, START_SAMPLES + 1):
        ekf.feed_imu(at_rest(f_B, rng, k))
    assert ekf.state is not None
    assert ekf.feed_frame(Frame(2.0, np.zeros((2, 2), np.uint8), 0)).imu_dropped == 2
