"""Strapdown integration against closed-form motion."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.geometry import euler_zyx_to_quat, quat_from_rotvec, quat_multiply, quat_to_rotation
from gcs.inertial import GRAVITY_W_MPS2, specific_force_B, strapdown_step

DT = 0.005


def test_at_rest_and_level_the_accelerometer_reads_plus_g_and_nothing_moves():
    p, v, q = np.array([1.0, 2.0, 3.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    f_B = specific_force_B(q, np.zeros(3))
    np.testing.assert_allclose(f_B, [0.0, 0.0, 9.80665], atol=1e-15)
    for _ in range(1000):
        p, v, q = strapdown_step(p, v, q, f_B, np.zeros(3), DT)
    np.testing.assert_allclose(p, [1.0, 2.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)


def test_constant_world_acceleration_gives_the_parabola():
    q = euler_zyx_to_quat(0.3, -0.2, 1.1)  # tilted: gravity and thrust mix in every body axis
    a_W = np.array([0.4, -1.2, 0.7])
    p0, v0 = np.array([0.5, -0.5, 1.0]), np.array([1.0, 0.3, -0.2])
    f_B = specific_force_B(q, a_W)
    p, v = p0, v0
    n = 2000
    for _ in range(n):
        p, v, q_next = strapdown_step(p, v, q, f_B, np.zeros(3), DT)
        np.testing.assert_allclose(quat_to_rotation(q_next), quat_to_rotation(q), atol=1e-14)
    t = n * DT
    np.testing.assert_allclose(p, p0 + v0 * t + 0.5 * a_W * t * t, atol=1e-9)
    np.testing.assert_allclose(v, v0 + a_W * t, atol=1e-11)


def test_constant_rotation_is_exact_and_stays_unit():
    omega_B = np.array([0.7, -1.9, 2.3])  # rad/s, far from small
    q0 = euler_zyx_to_quat(0.1, 0.2, -0.4)
    q = q0
    n = 3000
    for _ in range(n):
        _, _, q = strapdown_step(np.zeros(3), np.zeros(3), q, np.zeros(3), omega_B, DT)
    expected = quat_multiply(q0, quat_from_rotvec(omega_B * n * DT))
    np.testing.assert_allclose(quat_to_rotation(q), quat_to_rotation(expected), atol=1e-11)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-14


def test_free_fall_reads_zero_and_falls_with_g():
    q = euler_zyx_to_quat(0.5, 0.2, 0.0)
    p, v, _ = strapdown_step(np.zeros(3), np.zeros(3), q, np.zeros(3), np.zeros(3), 1.0)
    np.testing.assert_allclose(v, GRAVITY_W_MPS2)
    np.testing.assert_allclose(p, 0.5 * GRAVITY_W_MPS2)


unit_range = st.floats(-3.0, 3.0)


@settings(max_examples=50)
@given(unit_range, st.floats(-1.5, 1.5), unit_range, st.lists(st.floats(-20, 20), min_size=3, max_size=3))
def test_specific_force_inverts_the_strapdown_acceleration(roll, pitch, yaw, a_W):
    q = euler_zyx_to_quat(roll, pitch, yaw)
    a_W = np.array(a_W)
    _, v, _ = strapdown_step(np.zeros(3), np.zeros(3), q, specific_force_B(q, a_W), np.zeros(3), 1.0)
    np.testing.assert_allclose(v, a_W, atol=1e-12)


def test_dead_reckoning_follows_a_perfect_imu_and_skips_gaps():
    from gcs.inertial import DeadReckoning
    from gcs.messages import ImuSample

    dr = DeadReckoning()
    assert dr.estimate() is None
    dr.feed(ImuSample(0.0, np.array([1.0, 0, 9.80665]), np.zeros(3)))  # before start: ignored
    dr.start(0.0)
    dt = 0.005
    for k in range(1, 201):  # 1 s of 1 m/s² forward
        dr.feed(ImuSample(k * dt, np.array([1.0, 0, 9.80665]), np.zeros(3)))
    est = dr.estimate()
    np.testing.assert_allclose(est.p_B_in_W_m, [0.5, 0, 0], atol=1e-9)
    np.testing.assert_allclose(est.v_B_in_W_mps, [1.0, 0, 0], atol=1e-9)
    # A 2 s gap and a NaN sample are skipped, not integrated.
    dr.feed(ImuSample(3.0, np.array([1.0, 0, 9.80665]), np.zeros(3)))
    dr.feed(ImuSample(3.005, np.array([np.nan, 0, 9.8]), np.zeros(3)))
    np.testing.assert_allclose(dr.estimate().p_B_in_W_m, est.p_B_in_W_m)
