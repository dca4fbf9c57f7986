"""The simulated AR.Drone's flight: behaviour a pilot expects, crashes, and exact IMU consistency."""

import dataclasses
import math

import numpy as np
import pytest

from gcs.config import DroneLimitsConfig, DynamicsConfig
from gcs.errors import SimError
from gcs.geometry import quat_to_rotation
from gcs.inertial import strapdown_step
from gcs.messages import FlightState
from gcs.sim.dynamics import DroneDynamics, body_rate_from_euler_rates
from gcs.sim.imu import ImuModel

DT = 1.0 / 200.0
LIMITS = DroneLimitsConfig()
CONFIG = DynamicsConfig()


def run(drone, seconds):
    for _ in range(int(round(seconds / DT))):
        drone.step(DT)


def hovering_drone(**kwargs):
    drone = DroneDynamics(LIMITS, CONFIG, **kwargs)
    drone.takeoff()
    run(drone, 5.0)
    assert drone.flight_state == FlightState.HOVERING
    return drone


def wall_at_x3(point_W_m):
    return abs(3.0 - point_W_m[0])


def wall_at_x3_and_floor(point_W_m):
    return min(abs(3.0 - point_W_m[0]), point_W_m[2])


def test_starts_landed_at_rest_on_the_floor():
    drone = DroneDynamics(LIMITS, CONFIG, p_B_in_W_m=(1.0, 2.0, 0.0), yaw_rad=0.5)
    run(drone, 1.0)
    assert drone.flight_state == FlightState.LANDED
    np.testing.assert_allclose(drone.p_B_in_W_m, [1.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(drone.euler_zyx_rad, [0.0, 0.0, 0.5], atol=1e-12)
    assert drone.battery_percent == 100.0  # the motors never ran


def test_takeoff_climbs_to_the_takeoff_altitude_and_hovers():
    drone = DroneDynamics(LIMITS, CONFIG)
    drone.takeoff()
    run(drone, 0.5)
    assert drone.flight_state == FlightState.TAKING_OFF
    assert 0.05 < drone.altitude_m < LIMITS.takeoff_altitude_m
    run(drone, 4.5)
    assert drone.flight_state == FlightState.HOVERING
    assert abs(drone.altitude_m - LIMITS.takeoff_altitude_m) < 0.05
    run(drone, 3.0)
    assert abs(drone.altitude_m - LIMITS.takeoff_altitude_m) < 0.01
    assert np.linalg.norm(drone.v_W_mps) < 0.01
    np.testing.assert_allclose(drone.p_B_in_W_m[:2], 0.0, atol=1e-9)


def test_full_forward_stick_accelerates_forward_to_a_bounded_speed():
    drone = hovering_drone()
    drone.set_sticks(0.0, 1.0, 0.0, 0.0)
    assert drone.flight_state == FlightState.FLYING
    run(drone, 1.0)
    roll, pitch, _ = drone.euler_zyx_rad
    assert pitch == pytest.approx(LIMITS.euler_angle_max_rad, abs=0.01)  # nose down
    speeds = []
    for _ in range(8):
        run(drone, 1.0)
        speeds.append(drone.v_W_mps[0])
    assert np.all(np.diff(speeds) > -1e-9)  # accelerates, never reverses
    assert 2.0 < speeds[-1] < 3.0  # the AR.Drone's full-tilt indoor speed
    assert speeds[-1] - speeds[-2] < 0.01  # settled at the drag limit
    assert abs(drone.v_W_mps[1]) < 1e-9 and abs(drone.altitude_m - 1.0) < 0.02


def test_forward_follows_the_heading():
    drone = hovering_drone(yaw_rad=math.pi / 2)  # facing W's +y
    drone.set_sticks(0.0, 1.0, 0.0, 0.0)
    run(drone, 3.0)
    v = drone.v_W_mps
    assert v[1] > 1.5 and abs(v[0]) < 1e-6


def test_positive_roll_moves_right():
    drone = hovering_drone()
    drone.set_sticks(1.0, 0.0, 0.0, 0.0)
    run(drone, 3.0)
    assert drone.euler_zyx_rad[0] == pytest.approx(LIMITS.euler_angle_max_rad, abs=0.01)  # right side down
    assert drone.v_W_mps[1] < -1.5 and drone.p_B_in_W_m[1] < -1.0  # FLU: right is −y
    assert abs(drone.p_B_in_W_m[0]) < 1e-9


def test_positive_yaw_turns_left_at_the_yaw_rate_limit():
    drone = hovering_drone()
    drone.set_sticks(0.0, 0.0, 0.0, 0.5)
    run(drone, 1.0)
    yaw0 = drone.euler_zyx_rad[2]
    run(drone, 0.5)
    yaw1 = drone.euler_zyx_rad[2]
    assert yaw0 > 0.0
    assert (yaw1 - yaw0) / 0.5 == pytest.approx(0.5 * LIMITS.yaw_rate_max_rad_s, rel=0.01)
    assert drone.omega_B_rad_s[2] == pytest.approx(0.5 * LIMITS.yaw_rate_max_rad_s, rel=0.01)
    drone.set_sticks(0.0, 0.0, 0.0, -1.0)
    run(drone, 1.0)
    assert drone.omega_B_rad_s[2] < -0.95 * LIMITS.yaw_rate_max_rad_s  # and right for < 0
    np.testing.assert_allclose(drone.p_B_in_W_m, [0.0, 0.0, 1.0], atol=0.01)  # turning in place


def test_gaz_sets_the_climb_rate_and_the_ceiling_holds():
    drone = hovering_drone()
    drone.set_sticks(0.0, 0.0, 1.0, 0.0)
    run(drone, 1.0)
    assert drone.v_W_mps[2] == pytest.approx(LIMITS.vz_max_mps, rel=0.02)
    run(drone, 5.0)
    assert drone.altitude_m == pytest.approx(LIMITS.altitude_max_m, abs=0.01)
    assert drone.altitude_m <= LIMITS.altitude_max_m + 1e-3
    drone.set_sticks(0.0, 0.0, -0.5, 0.0)
    run(drone, 1.0)
    assert drone.v_W_mps[2] == pytest.approx(-0.5 * LIMITS.vz_max_mps, rel=0.02)
    z_released = drone.altitude_m
    drone.set_sticks(0.0, 0.0, 0.0, 0.0)  # gaz 0: altitude hold where it was released
    run(drone, 4.0)
    assert abs(drone.altitude_m - z_released) < 0.02 and abs(drone.v_W_mps[2]) < 0.01


def test_hover_brakes_to_a_standstill():
    drone = hovering_drone()
    drone.set_sticks(-0.7, 1.0, 0.0, 0.0)
    run(drone, 4.0)
    assert np.linalg.norm(drone.v_W_mps[:2]) > 2.0
    drone.hover()
    assert drone.flight_state == FlightState.HOVERING
    run(drone, 4.0)
    assert np.linalg.norm(drone.v_W_mps) < 0.02
    np.testing.assert_allclose(drone.euler_zyx_rad[:2], 0.0, atol=0.01)
    p = drone.p_B_in_W_m
    run(drone, 2.0)
    assert np.linalg.norm(drone.p_B_in_W_m - p) < 0.02


def test_land_ends_landed_on_the_floor():
    drone = hovering_drone()
    drone.set_sticks(0.0, 0.0, 1.0, 0.0)
    run(drone, 1.0)
    drone.land()
    assert drone.flight_state == FlightState.LANDING
    drone.set_sticks(0.0, 1.0, 0.0, 0.0)  # ignored while landing, as on the real drone
    run(drone, 8.0)
    assert drone.flight_state == FlightState.LANDED and not drone.collided
    assert abs(drone.p_B_in_W_m[2]) < 1e-9 and np.linalg.norm(drone.v_W_mps) < 1e-9
    np.testing.assert_allclose(drone.p_B_in_W_m[:2], 0.0, atol=0.01)
    drone.takeoff()  # and it can fly again
    run(drone, 5.0)
    assert drone.flight_state == FlightState.HOVERING


def test_emergency_falls_and_stays_down_until_reset():
    drone = hovering_drone()
    drone.emergency()
    assert drone.flight_state == FlightState.EMERGENCY
    run(drone, 0.2)
    assert drone.v_W_mps[2] < -1.5  # free fall
    run(drone, 1.0)
    assert abs(drone.p_B_in_W_m[2]) < 1e-9 and np.linalg.norm(drone.v_W_mps) < 1e-9
    drone.takeoff()
    drone.set_sticks(0.0, 0.0, 1.0, 0.0)
    run(drone, 2.0)
    assert drone.flight_state == FlightState.EMERGENCY and drone.altitude_m == 0.0
    assert not drone.collided  # the pilot cut the motors: not a crash
    drone.emergency()  # the REF toggle leaves emergency
    assert drone.flight_state == FlightState.LANDED
    drone.takeoff()
    run(drone, 5.0)
    assert drone.flight_state == FlightState.HOVERING


@pytest.mark.parametrize("distance_fn", [wall_at_x3, wall_at_x3_and_floor])
def test_flying_into_a_wall_is_a_crash(distance_fn):
    drone = hovering_drone(distance_fn=distance_fn)
    assert not drone.collided
    drone.set_sticks(0.0, 1.0, 0.0, 0.0)
    xs = []
    for _ in range(int(6.0 / DT)):
        drone.step(DT)
        xs.append(drone.p_B_in_W_m[0])
    assert drone.collided and drone.flight_state == FlightState.EMERGENCY
    assert 3.0 - CONFIG.radius_m - 0.02 < max(xs) < 3.0  # stopped at the wall, never through it
    assert abs(drone.p_B_in_W_m[2]) < 1e-9 and np.linalg.norm(drone.v_W_mps) < 1e-9  # fell to the floor
    assert drone.truth(12.0).collided
    drone.emergency()
    assert not drone.collided and drone.flight_state == FlightState.LANDED


def test_a_wall_beside_the_landed_drone_is_no_crash():
    drone = DroneDynamics(LIMITS, CONFIG, distance_fn=wall_at_x3_and_floor, p_B_in_W_m=(2.9, 0.0, 0.0))
    run(drone, 1.0)
    assert not drone.collided
    drone.takeoff()
    run(drone, 1.0)  # but its rotors hit the wall as soon as it rises beside it
    assert drone.collided


def test_the_surfaces_are_asked_only_when_the_drone_may_have_come_near_one():
    """Far from the wall the distance is asked again only once the drone has moved as far as it
    was from it, less its radius; the flight into the wall is the one of a drone that asks at
    every step, to the last bit."""
    asked = []

    def counted(point_W_m):
        asked.append(point_W_m)
        return wall_at_x3(point_W_m)

    def into_the_wall(drone, forget: bool) -> tuple[list[float], int, int]:
        """x at each step flying into the wall, the step it crashed at, the asks until then."""
        asked.clear()
        run(drone, 2.0)  # hovering 3 m from the wall
        drone.set_sticks(0.0, 1.0, 0.0, 0.0)
        xs, crash_step, asks = [], -1, -1
        for k in range(int(4.0 / DT)):
            if forget:
                drone._clear_m = -math.inf  # what it knew of the distance: forgotten
            drone.step(DT)
            xs.append(drone.p_B_in_W_m[0])
            if drone.collided and crash_step < 0:
                crash_step, asks = k, len(asked)
        return xs, crash_step, asks

    xs, crash_step, asks = into_the_wall(hovering_drone(distance_fn=counted), forget=False)
    reference, reference_step, reference_asks = into_the_wall(hovering_drone(distance_fn=counted), forget=True)
    assert crash_step > 0 and (xs, crash_step) == (reference, reference_step)
    assert reference_asks >= crash_step  # asked at every step of the approach
    assert asks < 0.1 * reference_asks  # 10 of 438 on this flight


def test_hard_floor_contact_is_a_crash_a_soft_one_a_landing():
    soft = hovering_drone()
    soft.set_sticks(0.0, 0.0, -1.0, 0.0)  # 0.7 m/s into the floor
    run(soft, 3.0)
    assert soft.flight_state == FlightState.LANDED and not soft.collided
    hard = DroneDynamics(dataclasses.replace(LIMITS, vz_max_mps=2.0), CONFIG)
    hard.takeoff()
    run(hard, 5.0)
    hard.set_sticks(0.0, 0.0, -1.0, 0.0)
    run(hard, 2.0)
    assert hard.flight_state == FlightState.EMERGENCY and hard.collided
    assert abs(hard.p_B_in_W_m[2]) < 1e-9


def test_the_altitude_hold_flies_on_the_altimeter_and_carries_it_on_between_readings():
    """A reading 0.2 m short (a box top below, as the ultrasound sees it) makes the hold climb
    0.2 m; with no reading after it the estimate follows the climb, so the hold stops there."""
    drone = hovering_drone()
    run(drone, 2.0)
    z0_m = drone.p_B_in_W_m[2]
    assert drone.altitude_estimate_m == z0_m  # no altimeter yet: the true height
    drone.sense_altitude(z0_m - 0.2)
    assert drone.altitude_estimate_m == pytest.approx(z0_m - 0.2)
    run(drone, 6.0)
    assert drone.p_B_in_W_m[2] == pytest.approx(z0_m + 0.2, abs=0.005)
    assert drone.altitude_estimate_m == pytest.approx(drone.p_B_in_W_m[2] - 0.2, abs=1e-9)
    assert drone.flight_state == FlightState.HOVERING


@pytest.mark.parametrize("reading_m", [math.nan, math.inf, -math.inf])
def test_a_reading_that_is_no_number_is_ignored(reading_m: float):
    drone = hovering_drone()
    drone.sense_altitude(0.5)
    drone.sense_altitude(reading_m)
    assert drone.altitude_estimate_m == pytest.approx(0.5)


def test_no_altimeter_reading_counts_with_the_motors_off():
    drone = DroneDynamics(LIMITS, CONFIG)
    drone.sense_altitude(3.0)  # landed: ignored
    assert drone.altitude_estimate_m == 0.0
    drone = hovering_drone()
    drone.sense_altitude(0.4)
    drone.emergency()  # a stale reading must not outlive the motors
    run(drone, 2.0)
    assert drone.altitude_estimate_m == drone.p_B_in_W_m[2] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    "sticks",
    [(math.nan, 0.0, 0.0, 0.0), (0.0, math.inf, 0.0, 0.0), (0.0, 0.0, -math.inf, math.nan)],
)
def test_non_finite_sticks_mean_hover(sticks):
    drone = hovering_drone()
    drone.set_sticks(0.0, 1.0, 0.0, 0.0)
    run(drone, 2.0)
    drone.set_sticks(*sticks)
    assert drone.flight_state == FlightState.HOVERING
    run(drone, 4.0)
    assert np.linalg.norm(drone.v_W_mps) < 0.02
    assert np.all(np.isfinite(drone.p_B_in_W_m)) and np.all(np.isfinite(drone.q_WB))


def test_absurd_sticks_are_clipped():
    clipped, absurd = hovering_drone(), hovering_drone()
    clipped.set_sticks(1.0, -1.0, 1.0, -1.0)
    absurd.set_sticks(1e9, -1e300, 42.0, -7.5)
    for _ in range(400):
        clipped.step(DT)
        absurd.step(DT)
    np.testing.assert_array_equal(absurd.p_B_in_W_m, clipped.p_B_in_W_m)
    np.testing.assert_array_equal(absurd.q_WB, clipped.q_WB)


def test_commands_out_of_place_are_ignored():
    drone = DroneDynamics(LIMITS, CONFIG)
    drone.set_sticks(0.0, 1.0, 1.0, 1.0)  # landed: sticks do nothing
    drone.land()
    drone.hover()
    run(drone, 1.0)
    assert drone.flight_state == FlightState.LANDED and np.linalg.norm(drone.p_B_in_W_m) < 1e-12
    assert drone.flat_trim()
    drone.takeoff()
    assert not drone.flat_trim()  # only on the ground
    drone.takeoff()  # again: still one take-off
    run(drone, 5.0)
    assert drone.flight_state == FlightState.HOVERING


@pytest.mark.parametrize("dt", [0.0, -DT, math.nan, math.inf])
def test_bad_step_is_refused(dt):
    with pytest.raises(SimError, match="positive"):
        DroneDynamics(LIMITS, CONFIG).step(dt)


def test_battery_drains_while_flying_and_an_empty_one_lands():
    drone = DroneDynamics(LIMITS, CONFIG, battery_percent=1.0, battery_drain_percent_per_min=30.0)
    drone.takeoff()
    run(drone, 1.0)
    assert drone.battery_percent == pytest.approx(0.5, abs=1e-6)
    run(drone, 1.5)
    assert drone.battery_percent == 0.0 and drone.flight_state == FlightState.LANDING
    run(drone, 5.0)
    assert drone.flight_state == FlightState.LANDED
    drone.takeoff()
    assert drone.flight_state == FlightState.LANDED  # no charge, no take-off


def test_set_limits_rescales_the_sticks():
    drone = hovering_drone()
    drone.set_limits(dataclasses.replace(LIMITS, euler_angle_max_rad=0.1))
    drone.set_sticks(0.0, 1.0, 0.0, 0.0)
    run(drone, 2.0)
    assert drone.euler_zyx_rad[1] == pytest.approx(0.1, abs=0.005)


def test_the_same_commands_fly_the_same_flight():
    def flight():
        drone = hovering_drone(distance_fn=wall_at_x3)
        drone.set_sticks(0.2, 1.0, 0.1, 0.3)
        run(drone, 5.0)
        return drone.p_B_in_W_m, drone.q_WB

    (p1, q1), (p2, q2) = flight(), flight()
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(q1, q2)


def test_truth_and_accessors_agree():
    drone = hovering_drone()
    drone.set_sticks(0.3, 0.5, 0.2, 0.4)
    run(drone, 1.5)
    truth = drone.truth(6.5)
    assert truth.t_s == 6.5 and math.isnan(truth.laser_range_m) and not truth.collided
    np.testing.assert_array_equal(truth.p_B_in_W_m, drone.p_B_in_W_m)
    np.testing.assert_array_equal(truth.q_WB, drone.q_WB)
    np.testing.assert_array_equal(truth.v_B_in_W_mps, drone.v_W_mps)
    np.testing.assert_allclose(quat_to_rotation(drone.q_WB) @ drone.v_B_mps, drone.v_W_mps, atol=1e-12)
    assert drone.altitude_m == drone.p_B_in_W_m[2]
    truth.p_B_in_W_m[0] = 99.0  # a copy: the caller cannot move the drone
    assert drone.p_B_in_W_m[0] != 99.0


def test_body_rate_of_pure_yaw_rate_at_level_is_about_z():
    np.testing.assert_allclose(body_rate_from_euler_rates(0.0, 0.0, 0.0, 0.0, 1.3), [0.0, 0.0, 1.3])
    np.testing.assert_allclose(body_rate_from_euler_rates(0.4, -0.3, 0.5, 0.2, 0.0)[0], 0.5)


def scripted_flight(drone):
    """≈ 30 s: take-off, moves in every axis, yaw turns both ways, hover, landing."""
    script = [
        (drone.takeoff, 4.0),
        (lambda: drone.set_sticks(0.0, 1.0, 0.0, 0.0), 3.0),
        (lambda: drone.set_sticks(0.8, -0.3, 0.0, 0.0), 3.0),
        (lambda: drone.set_sticks(0.0, 0.0, 1.0, 0.0), 2.0),
        (lambda: drone.set_sticks(0.0, 0.0, -0.6, 0.0), 1.5),
        (lambda: drone.set_sticks(0.0, 0.0, 0.0, 1.0), 2.0),
        (lambda: drone.set_sticks(-0.5, 0.7, 0.3, -0.8), 3.0),
        (drone.hover, 3.0),
        (lambda: drone.set_sticks(0.3, 0.4, -0.2, 0.5), 2.0),
        (drone.land, 6.0),
    ]
    for command, seconds in script:
        command()
        for _ in range(int(round(seconds / DT))):
            yield drone.step(DT)


def test_noise_free_imu_reintegrates_to_the_truth():
    drone = DroneDynamics(LIMITS, CONFIG, p_B_in_W_m=(0.5, -0.2, 0.0), yaw_rad=0.3)
    imu = ImuModel.ideal()
    p, v, q = drone.p_B_in_W_m, drone.v_W_mps, drone.q_WB
    errors_m, errors_q, truth_p = [], [], []
    for k, (f_B, omega_B) in enumerate(scripted_flight(drone)):
        sample = imu.measure((k + 1) * DT, f_B, omega_B, DT)
        p, v, q = strapdown_step(p, v, q, sample.accel_mps2, sample.gyro_rad_s, DT)
        errors_m.append(np.linalg.norm(p - drone.p_B_in_W_m))
        errors_q.append(np.linalg.norm(q - drone.q_WB))
        truth_p.append(drone.p_B_in_W_m)
    truth_p = np.array(truth_p)
    assert len(truth_p) * DT > 20.0
    # The flight went somewhere in every axis and turned, so the check means something.
    assert np.ptp(truth_p, axis=0).min() > 0.8
    assert drone.flight_state == FlightState.LANDED and not drone.collided
    assert max(errors_m) < 1e-3
    assert max(errors_m) < 1e-9 and max(errors_q) < 1e-12  # in fact: floating-point exact
    assert np.linalg.norm(v - drone.v_W_mps) < 1e-9


def test_noise_free_imu_reintegrates_through_a_crash():
    drone = hovering_drone(distance_fn=wall_at_x3_and_floor)
    p, v, q = drone.p_B_in_W_m, drone.v_W_mps, drone.q_WB
    drone.set_sticks(0.2, 1.0, 0.0, 0.3)
    for _ in range(int(8.0 / DT)):
        f_B, omega_B = drone.step(DT)
        p, v, q = strapdown_step(p, v, q, f_B, omega_B, DT)
    assert drone.collided
    assert np.linalg.norm(p - drone.p_B_in_W_m) < 1e-9 and np.linalg.norm(q - drone.q_WB) < 1e-12
