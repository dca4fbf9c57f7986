"""The MEMS IMU model: noise statistics, biases, determinism, and the hover reading."""

import math

import numpy as np
import pytest

from gcs.config import DroneLimitsConfig, DynamicsConfig, ImuConfig
from gcs.errors import SimError
from gcs.sim.dynamics import DroneDynamics
from gcs.sim.imu import ImuModel

DT = 1.0 / 200.0
F_HOVER = np.array([0.0, 0.0, 9.80665])


def sample_run(imu, n, f_B=F_HOVER, omega_B=(0.1, -0.2, 0.3)):
    """(accel, gyro, accel_bias, gyro_bias), each (n, 3), of n samples of a constant truth."""
    rows = []
    for k in range(n):
        s = imu.measure((k + 1) * DT, f_B, np.array(omega_B), DT)
        rows.append((s.accel_mps2, s.gyro_rad_s, imu.accel_bias_mps2, imu.gyro_bias_rad_s))
    return [np.array(col) for col in zip(*rows)]


def test_white_noise_std_is_density_over_sqrt_dt():
    config = ImuConfig()
    accel, gyro, b_a, b_g = sample_run(ImuModel(config, seed=1), 4000)
    white_accel = accel - F_HOVER - b_a
    white_gyro = gyro - np.array([0.1, -0.2, 0.3]) - b_g
    expected_accel = config.accel_noise_density / math.sqrt(DT)
    expected_gyro = config.gyro_noise_density / math.sqrt(DT)
    np.testing.assert_allclose(white_accel.std(axis=0), expected_accel, rtol=0.1)
    np.testing.assert_allclose(white_gyro.std(axis=0), expected_gyro, rtol=0.1)
    np.testing.assert_allclose(white_accel.mean(axis=0), 0.0, atol=4 * expected_accel / math.sqrt(4000))
    # The raw samples scatter the same: the bias walk is small over 20 s.
    np.testing.assert_allclose((accel - F_HOVER).std(axis=0), expected_accel, rtol=0.1)


def test_bias_random_walk_steps_have_the_configured_std():
    config = ImuConfig()
    _, _, b_a, b_g = sample_run(ImuModel(config, seed=2), 4000)
    step_a, step_g = np.diff(b_a, axis=0), np.diff(b_g, axis=0)
    np.testing.assert_allclose(step_a.std(axis=0), config.accel_bias_walk * math.sqrt(DT), rtol=0.1)
    np.testing.assert_allclose(step_g.std(axis=0), config.gyro_bias_walk * math.sqrt(DT), rtol=0.1)


def test_turn_on_bias_spread_matches_config():
    config = ImuConfig()
    accel_biases = np.array([ImuModel(config, seed=s).accel_bias_mps2 for s in range(400)])
    gyro_biases = np.array([ImuModel(config, seed=s).gyro_bias_rad_s for s in range(400)])
    np.testing.assert_allclose(accel_biases.std(), config.accel_turn_on_bias, rtol=0.1)
    np.testing.assert_allclose(gyro_biases.std(), config.gyro_turn_on_bias, rtol=0.1)
    assert abs(accel_biases.mean()) < 4 * config.accel_turn_on_bias / math.sqrt(accel_biases.size)


def test_the_turn_on_bias_is_in_the_samples():
    config = ImuConfig(
        accel_noise_density=0.0, gyro_noise_density=0.0, accel_bias_walk=0.0, gyro_bias_walk=0.0
    )
    imu = ImuModel(config, seed=5)
    b_a, b_g = imu.accel_bias_mps2, imu.gyro_bias_rad_s
    assert np.linalg.norm(b_a) > 0.0 and np.linalg.norm(b_g) > 0.0
    s = imu.measure(DT, F_HOVER, np.zeros(3), DT)
    np.testing.assert_allclose(s.accel_mps2, F_HOVER + b_a, atol=1e-15)
    np.testing.assert_allclose(s.gyro_rad_s, b_g, atol=1e-15)


def test_deterministic_for_a_seed_and_different_across_seeds():
    a1, g1, _, _ = sample_run(ImuModel(ImuConfig(), seed=7), 200)
    a2, g2, _, _ = sample_run(ImuModel(ImuConfig(), seed=7), 200)
    a3, g3, _, _ = sample_run(ImuModel(ImuConfig(), seed=8), 200)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(g1, g2)
    assert np.all(a1 != a3) and np.all(g1 != g3)


def test_ideal_imu_reports_the_truth_bit_for_bit():
    imu = ImuModel.ideal()
    f_B, omega_B = np.array([0.1234, -5.6789, 9.81]), np.array([1e-3, -2.5, 0.7])
    for k in range(10):
        s = imu.measure(k * DT, f_B, omega_B, DT)
        np.testing.assert_array_equal(s.accel_mps2, f_B)
        np.testing.assert_array_equal(s.gyro_rad_s, omega_B)
        assert s.t_s == k * DT
    np.testing.assert_array_equal(imu.accel_bias_mps2, 0.0)


@pytest.mark.parametrize("dt", [0.0, -DT, math.nan, math.inf])
def test_bad_sample_period_is_refused(dt):
    with pytest.raises(SimError, match="positive"):
        ImuModel(ImuConfig(), seed=0).measure(0.0, F_HOVER, np.zeros(3), dt)


def test_at_hover_the_mean_specific_force_is_g_up():
    drone = DroneDynamics(DroneLimitsConfig(), DynamicsConfig())
    drone.takeoff()
    for _ in range(1200):  # 6 s: climb and settle
        drone.step(DT)
    assert drone.flight_state == "hovering"
    imu = ImuModel(ImuConfig(), seed=3)
    n = 2000
    accel, bias = np.zeros((n, 3)), np.zeros((n, 3))
    for k in range(n):
        f_B, omega_B = drone.step(DT)
        accel[k] = imu.measure(k * DT, f_B, omega_B, DT).accel_mps2
        bias[k] = imu.accel_bias_mps2
    white_std = ImuConfig().accel_noise_density / math.sqrt(DT)
    # Within noise of +9.81 up once the IMU's own bias is taken out...
    np.testing.assert_allclose((accel - bias).mean(axis=0), F_HOVER, atol=4 * white_std / math.sqrt(n) + 1e-3)
    # ...and within the bias's spread of it as read.
    np.testing.assert_allclose(accel.mean(axis=0), F_HOVER, atol=4 * ImuConfig().accel_turn_on_bias)


def test_a_plant_unit_reads_through_its_scale_factors_misalignment_and_biases():
    """A plant's IMU reads ``M x + b``: M = diag(1 + s) R(δ)ᵀ from its drawn scale factors and
    misalignment, b its turn-on bias drawn round the real drone's mean (0.92–0.946 g at rest)."""
    from gcs.config import PlantConfig
    from gcs.geometry import quat_from_rotvec, quat_to_rotation

    quiet = PlantConfig(accel_noise_density=0.0, gyro_noise_density=0.0, accel_bias_walk=0.0, gyro_bias_walk=0.0)
    imu = ImuModel(quiet, seed=4)
    u = imu.unit
    f, w = np.array([0.3, -0.2, 9.81]), np.array([0.1, 0.2, -0.5])
    sample = imu.measure(0.005, f, w, 0.005)
    M_a = np.diag(u.accel_scale) @ quat_to_rotation(quat_from_rotvec(u.accel_misalignment_rad)).T
    M_g = np.diag(u.gyro_scale) @ quat_to_rotation(quat_from_rotvec(u.gyro_misalignment_rad)).T
    np.testing.assert_allclose(sample.accel_mps2, M_a @ f + u.accel_bias_mps2, atol=1e-12)
    np.testing.assert_allclose(sample.gyro_rad_s, M_g @ w + u.gyro_bias_rad_s, atol=1e-12)
    units = [ImuModel(PlantConfig(), seed=s).unit for s in range(300)]
    z_bias = np.array([x.accel_bias_mps2[2] for x in units])
    assert z_bias.mean() == pytest.approx(-0.65, abs=0.03) and z_bias.std() == pytest.approx(0.15, rel=0.2)
    scale = np.array([x.accel_scale for x in units])
    assert scale.std() == pytest.approx(0.02, rel=0.2) and abs(scale.mean() - 1.0) < 0.005
    at_rest_g = np.array([np.linalg.norm(np.diag(x.accel_scale) @ [0, 0, 9.81] + x.accel_bias_mps2) for x in units]) / 9.81
    assert 0.90 < np.median(at_rest_g) < 0.96  # the real drones' 0.920 and 0.946 g are typical
