"""What the EKF believes of its calibration: the camera's late clock and the spread it is told."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gcs.config import Config
from gcs.geometry import quat_to_rotation, quat_to_rotvec
from gcs.messages import Frame, ImuSample
from gcs.slam import Ekf
from gcs.slam.state import ACCEL_SCALE_SLICE, GYRO_MISALIGNMENT_SLICE, GYRO_SCALE_SLICE, TD_SLICE

from .test_ekf import AT_REST, IMU_DT

BLANK = np.full((360, 640, 3), 128, np.uint8)  # nothing to track: vision leaves the state as it is


def _turning(ekf: Ekf, seconds: float, rate_rad_s: float):
    """IMU samples of a level body turning about z; a blank frame at the end: its snapshot."""
    gyro = np.array([0.0, 0.0, rate_rad_s])
    steps = int(round(seconds / IMU_DT))
    for k in range(1, steps + 1):
        ekf.feed_imu(ImuSample(k * IMU_DT, AT_REST.copy(), gyro.copy()))
    return ekf.feed_frame(Frame(steps * IMU_DT, BLANK, 1))


def test_the_exposure_rewind_is_undone_for_the_estimate():
    """A late clock moves the pose vision sees, never the estimate the filter reports at the frame's time."""
    config = Config()
    late = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, camera_time_offset_s=0.03))
    plain, rewound = _turning(Ekf(config), 0.5, 0.8), _turning(Ekf(late), 0.5, 0.8)
    np.testing.assert_allclose(rewound.q_WB, plain.q_WB, atol=1e-12)
    np.testing.assert_allclose(rewound.p_B_in_W_m, plain.p_B_in_W_m, atol=1e-12)
    assert quat_to_rotvec(plain.q_WB)[2] == pytest.approx(0.8 * 99 * IMU_DT, abs=1e-9)  # from the first sample on


def test_the_time_offset_is_a_state_with_the_prior_it_is_told_and_no_pixel_noise():
    config = Config()
    told = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, camera_time_offset_s=0.015,
                                                               camera_time_offset_sigma_s=0.01,
                                                               calibration_pixel_sigma_px=1.0))
    still, turning = Ekf(told), Ekf(told)
    _turning(still, 0.2, 0.0)
    _turning(turning, 0.2, 1.0)
    assert still.state.t_d_s == 0.015 and np.sqrt(still.state.P[TD_SLICE, TD_SLICE]) == pytest.approx(0.01)
    base = config.ekf.pixel_sigma_px**2 + 1.0
    assert still._pixel_var() == pytest.approx(base) and turning._pixel_var() == pytest.approx(base)
    assert Ekf(config)._pixel_var() == pytest.approx(config.ekf.pixel_sigma_px**2)  # told nothing: as before
    assert _turning(Ekf(config), 0.2, 1.0) is not None and Ekf(config)._P0[TD_SLICE, TD_SLICE] == 0.0  # known: not estimated


def test_the_mount_spread_is_on_the_reported_heading_only():
    config = Config()
    told = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, mount_heading_sigma_rad=0.01))
    a, b = _turning(Ekf(config), 0.2, 0.0), _turning(Ekf(told), 0.2, 0.0)
    z_W = quat_to_rotation(b.q_WB)[:, 2]  # the body's vertical axis, in W
    np.testing.assert_allclose(b.pose_covariance[3:, 3:] - a.pose_covariance[3:, 3:], 1e-4 * np.outer(z_W, z_W), atol=1e-12)
    np.testing.assert_allclose(b.pose_covariance[:3, :3], a.pose_covariance[:3, :3], atol=1e-15)
    np.testing.assert_array_equal(b.p_B_in_W_m, a.p_B_in_W_m)  # the estimate itself is untouched


def test_the_accelerometer_bias_prior_is_per_axis_when_given():
    config = Config()
    told = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, accel_bias_prior_mps2=(0.25, 0.25, 0.67)))
    P0 = Ekf(told)._P0
    np.testing.assert_allclose(np.sqrt(np.diag(P0)[9:12]), [0.25, 0.25, 0.67])
    assert np.sqrt(np.diag(Ekf(config)._P0)[9:12]) == pytest.approx([config.imu.accel_turn_on_bias] * 3)


def test_the_imus_scale_and_misalignment_are_states_with_the_priors_told():
    config = Config()
    told = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, accel_scale_sigma=0.02, gyro_scale_sigma=0.01,
                                                               gyro_misalignment_sigma_rad=0.005))
    P0 = Ekf(told)._P0
    np.testing.assert_allclose(np.sqrt(np.diag(P0)[ACCEL_SCALE_SLICE]), [0.02] * 3)
    np.testing.assert_allclose(np.sqrt(np.diag(P0)[GYRO_SCALE_SLICE]), [0.01] * 3)
    np.testing.assert_allclose(np.sqrt(np.diag(P0)[GYRO_MISALIGNMENT_SLICE]), [0.005] * 3)
    assert not np.any(np.diag(Ekf(config)._P0)[ACCEL_SCALE_SLICE.start:GYRO_MISALIGNMENT_SLICE.stop])  # told nothing: exact


def test_a_turn_makes_the_gyro_scale_uncertain_in_yaw_and_its_correction_turns_the_estimate():
    """Turning at 1 rad/s for 0.5 s, a gyro scale σ of 1 % adds (0.5 rad · 1 %)² to the yaw's
    variance; a scale correction of the state turns the estimate by that fraction more."""
    config = Config()
    told = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, gyro_scale_sigma=0.01))
    exact, scaled = Ekf(config), Ekf(told)
    a, b = _turning(exact, 0.5, 1.0), _turning(scaled, 0.5, 1.0)
    yaw = 99 * IMU_DT  # the first sample starts the filter
    assert b.pose_covariance[5, 5] - a.pose_covariance[5, 5] == pytest.approx((0.01 * yaw) ** 2, rel=1e-3)
    corrected = Ekf(told)
    _turning(corrected, 0.0, 0.0)  # started
    corrected.state.s_g = np.array([0.0, 0.0, 0.02])
    c = _turning_from(corrected, 0.5, 1.0)
    assert quat_to_rotvec(c.q_WB)[2] == pytest.approx(1.02 * 0.5, abs=1e-9)
    # the snapshot says what the filter holds of the unit, and how well
    np.testing.assert_array_equal(c.imu_calibration, [0, 0, 0, 0, 0, 0.02, 0, 0, 0])
    np.testing.assert_allclose(c.imu_calibration_sigma[3:6], [0.01] * 3, rtol=1e-9)
    assert not np.any(a.imu_calibration_sigma)  # taken as exact


def _turning_from(ekf: Ekf, seconds: float, rate_rad_s: float):
    """:func:`_turning` continued from the filter's current time."""
    t0, gyro = ekf.state.t_s, np.array([0.0, 0.0, rate_rad_s])
    steps = int(round(seconds / IMU_DT))
    for k in range(1, steps + 1):
        ekf.feed_imu(ImuSample(t0 + k * IMU_DT, AT_REST.copy(), gyro.copy()))
    return ekf.feed_frame(Frame(t0 + steps * IMU_DT, BLANK, 1))
