"""The strategy's state machine, one pure step at a time: its transitions, their reasons, and the
failsafes ahead of everything."""

import dataclasses
import math

import numpy as np
import pytest

from gcs.config import NavConfig
from gcs.messages import DroneState, FlightState, FlowResult, Hover, Land, LaserReading, Move, TakeOff
from gcs.nav.autopilot import NavInput, NavMemory, NavState, cruise_mps, engage, hold, nav_step, path_clear, take_over

CONFIG = NavConfig()
PERIOD = CONFIG.control_period_s
FEATURES = np.zeros((60, 2), np.float32)


def drone(flight=FlightState.HOVERING, yaw_rad=0.0, v_x=0.0, battery=80.0, altitude_m=1.0) -> DroneState:
    return DroneState(0.0, flight, battery, 0.0, 0.0, yaw_rad, altitude_m, np.array([v_x, 0.0, 0.0]))


def flow(t_s: float, omega=0.0, confidence=1.0, features=FEATURES, ttc_s=math.inf) -> FlowResult:
    return FlowResult(t_s, features, features, features, features, 1.0, 1.0, omega, confidence, 0.0, ttc_s)


def laser(t_s: float, range_m=math.nan, reason="no dot", ttc_s=math.inf) -> LaserReading:
    if math.isfinite(range_m):
        return LaserReading(t_s, True, range_m, (320.0, 180.0), 10.0, "", 0.0, ttc_s)
    return LaserReading(t_s, False, reason=reason)


def tick(memory, t_s, state=None, age_s=0.01, omega=0.0, range_m=math.nan, reason="no dot", config=CONFIG,
         laser_ttc_s=math.inf, flow_ttc_s=math.inf, features=FEATURES):
    inputs = NavInput(t_s, state if state is not None else drone(), age_s,
                      flow(t_s, omega, features=features, ttc_s=flow_ttc_s), laser(t_s, range_m, reason, laser_ttc_s))
    return nav_step(memory, inputs, config)


def following(t_s=10.0) -> NavMemory:
    return dataclasses.replace(engage(NavMemory(), 0.0, drone()), state=NavState.FOLLOW_CORRIDOR, entered_s=t_s)


def test_manual_sends_nothing_and_engaging_on_the_ground_takes_off():
    memory, command, status = tick(NavMemory(), 0.0, drone(FlightState.LANDED))
    assert command is None and status.state == NavState.MANUAL and status.mode == "manual"
    memory = engage(memory, 0.0, drone(FlightState.LANDED))
    memory, command, status = tick(memory, 0.0, drone(FlightState.LANDED))
    assert isinstance(command, TakeOff) and status.state == NavState.TAKE_OFF
    memory, command, _ = tick(memory, PERIOD, drone(FlightState.TAKING_OFF))
    assert command is None  # once
    memory, command, status = tick(memory, 2 * PERIOD, drone(FlightState.HOVERING))
    assert status.state == NavState.ACQUIRE_TARGET and status.previous == NavState.TAKE_OFF
    assert "airborne" in status.reason and isinstance(command, Move)


def test_the_time_in_the_first_state_counts_from_the_first_step_not_from_the_clock_origin():
    memory, _, status = tick(NavMemory(), 7400.0, drone(FlightState.LANDED))  # a machine up for 2 h
    assert status.state_s == 0.0
    _, _, status = tick(memory, 7403.0, drone(FlightState.LANDED))
    assert status.state_s == pytest.approx(3.0)


def test_engaged_in_the_air_hovers_then_searches_clockwise_until_the_path_is_clear():
    memory = engage(NavMemory(), 0.0, drone())
    t, status = 0.0, None
    while t < CONFIG.hover_s + PERIOD:
        memory, command, status = tick(memory, t, range_m=1.0)
        t += PERIOD
    assert status.state == NavState.SEARCH and "clockwise" in status.reason
    assert isinstance(command, Move) and command.yaw < 0  # clockwise
    memory, command, status = tick(memory, t, range_m=CONFIG.clear_range_m + 1.0)
    assert status.state == NavState.SEARCH and command.yaw == 0  # one clear frame: hold, confirm
    memory, command, status = tick(memory, t + PERIOD, range_m=1.0)
    assert command.yaw < 0  # not confirmed: turning on
    t += 2 * PERIOD
    for _ in range(CONFIG.clear_frames + 1):
        memory, command, status = tick(memory, t, range_m=CONFIG.clear_range_m + 1.0)
        t += PERIOD
    assert status.state == NavState.FOLLOW_CORRIDOR and "path clear" in status.reason
    assert command.pitch > 0  # cruising forward


def test_a_wall_ahead_stops_then_turns_towards_less_flow():
    memory = following()
    memory, command, status = tick(memory, 10.0, drone(v_x=0.9), omega=0.4)
    assert status.state == NavState.FOLLOW_CORRIDOR and command.yaw < 0  # the left is nearer: right
    t = 10.0
    for _ in range(CONFIG.near_frames):
        t += PERIOD
        memory, command, status = tick(memory, t, drone(v_x=0.9), omega=-0.5, range_m=CONFIG.stop_range_m - 0.2)
    assert status.state == NavState.AVOID and "turn left" in status.reason
    assert command.pitch < 0 and command.yaw == 0  # braking first
    memory, command, status = tick(memory, t + PERIOD, drone(v_x=0.05), omega=-0.5, range_m=1.0)
    assert status.state == NavState.AVOID and command.yaw > 0  # stopped: turning left


def test_a_short_laser_ttc_stops_once_it_is_seen_again():
    memory, t = following(), 10.0
    memory, _, status = tick(memory, t, drone(v_x=0.9), range_m=2.0, laser_ttc_s=CONFIG.ttc_stop_s / 2)
    assert status.state == NavState.FOLLOW_CORRIDOR  # one frame's range rate could be a stray dot
    for _ in range(CONFIG.near_frames):
        t += PERIOD
        memory, _, status = tick(memory, t, drone(v_x=0.9), range_m=2.0, laser_ttc_s=CONFIG.ttc_stop_s / 2)
    assert status.state == NavState.AVOID and "laser TTC" in status.reason
    far, _, status = tick(following(), 10.0, drone(v_x=0.9), range_m=CONFIG.clear_range_m + 0.1, laser_ttc_s=0.1)
    far, _, status = tick(far, 10.03, drone(v_x=0.9), range_m=CONFIG.clear_range_m + 0.1, laser_ttc_s=0.1)
    assert status.state == NavState.FOLLOW_CORRIDOR  # far beyond the stopping range: not yet


def test_without_the_laser_the_flow_ttc_stops_and_turns_go_by_angle():
    config = dataclasses.replace(CONFIG, use_laser=False)
    memory, _, status = tick(following(), 10.0, drone(v_x=0.9), range_m=0.5, config=config)
    assert status.state == NavState.FOLLOW_CORRIDOR  # the laser is not looked at
    memory, _, status = tick(memory, 10.03, drone(v_x=0.9), flow_ttc_s=1.0, config=config)
    assert status.state == NavState.AVOID and "flow TTC" in status.reason
    t, yaw = 10.06, 0.0
    while status.state == NavState.AVOID and t < 20:
        memory, command, status = tick(memory, t, drone(yaw_rad=yaw), config=config)
        yaw += 0.05 * math.copysign(1.0, command.yaw) if command.yaw else 0.0
        t += PERIOD
    assert status.state == NavState.FOLLOW_CORRIDOR and "turned" in status.reason
    assert abs(yaw) == pytest.approx(config.turn_rad, abs=0.06)


def test_vision_lost_hovers():
    memory, t = following(), 10.0
    for _ in range(int(CONFIG.vision_lost_s / PERIOD) + 2):
        memory, command, status = tick(memory, t, features=FEATURES[:2])
        t += PERIOD
    assert status.state == NavState.HOVER and "vision lost" in status.reason


def test_navdata_silence_hovers_then_lands_and_its_return_resumes():
    memory = following()
    memory, command, status = tick(memory, 10.0, age_s=CONFIG.navdata_hover_s)
    assert status.state == NavState.FAILSAFE and isinstance(command, Hover) and "navdata silent" in status.reason
    memory, command, _ = tick(memory, 10.03, age_s=CONFIG.navdata_hover_s + 0.03)
    assert command is None  # hover sent once; the drone holds it
    back, _, status = tick(memory, 10.06, age_s=0.01)
    assert status.state == NavState.HOVER and status.reason == "navdata back"
    memory, command, status = tick(memory, 12.5, age_s=CONFIG.navdata_land_s)
    assert status.state == NavState.LAND and isinstance(command, Land)
    memory, command, status = tick(memory, 12.53, age_s=0.01)
    assert status.state == NavState.LAND and command is None  # landing is not undone by navdata


def test_a_low_battery_lands():
    memory, command, status = tick(following(), 10.0, drone(battery=CONFIG.battery_land_percent - 1))
    assert status.state == NavState.LAND and isinstance(command, Land) and "battery" in status.reason


def test_emergency_disengages_and_the_operator_takes_over():
    memory, command, status = tick(following(), 10.0, drone(FlightState.EMERGENCY))
    assert command is None and status.mode == "manual" and "emergency" in status.reason
    memory = take_over(following(), 10.0, "operator: move")
    memory, command, status = tick(memory, 10.0, drone(v_x=0.9))
    assert command is None and status.state == NavState.MANUAL and status.reason == "operator: move"


def test_hold_flies_the_speed_and_altitude_and_damps_side_slip():
    config = CONFIG
    level = hold(drone(v_x=config.cruise_mps), config.cruise_mps, 0.1, config)
    assert level.pitch == pytest.approx(config.speed_feed_forward_per_mps * config.cruise_mps) and level.yaw == 0.1
    slow_low = hold(drone(v_x=0.0, altitude_m=0.5), config.cruise_mps, 0.0, config)
    assert slow_low.pitch > level.pitch and slow_low.gaz > 0
    sliding = hold(DroneState(0.0, FlightState.FLYING, 80.0, 0, 0, 0, 1.0, np.array([0.0, 0.4, 0.0])), 0.0, 0.0, config)
    assert sliding.roll > 0  # moving left: tilt right
    broken = hold(DroneState(0.0, FlightState.FLYING, 80.0, 0, 0, 0, math.nan, np.array([math.nan] * 3)), 0.5, 0.0, config)
    assert all(math.isfinite(v) for v in (broken.roll, broken.pitch, broken.gaz, broken.yaw))
    assert all(abs(v) <= config.stick_max for v in (slow_low.pitch, sliding.roll))



def test_a_dot_too_near_to_be_a_wall_ahead_is_taken_for_no_dot():
    memory, t = following(), 10.0
    for _ in range(CONFIG.near_frames + 1):
        memory, _, status = tick(memory, t, drone(v_x=0.9), range_m=CONFIG.min_trusted_range_m - 0.2, laser_ttc_s=0.1)
        t += PERIOD
    assert status.state == NavState.FOLLOW_CORRIDOR
    assert path_clear(laser(t, CONFIG.min_trusted_range_m - 0.2), CONFIG)[0]
    assert not path_clear(laser(t, CONFIG.min_trusted_range_m + 0.2), CONFIG)[0]
    assert not path_clear(laser(t, reason="ambiguous"), CONFIG)[0]


def test_a_wall_come_nearer_than_the_trusted_range_is_no_clear_path():
    """A drone that stopped for a wall at stop_range_m can brake or turn to nearer than
    min_trusted_range_m (corridor seed 0: from 1.03 m at 0.69 m/s to 0.43 m); that dot, read right
    after the near ones, is the wall, not the far floor: the turn goes on, it does not fly on."""
    memory, t = following(), 10.0
    for _ in range(CONFIG.near_frames + 1):
        memory, _, status = tick(memory, t, drone(v_x=0.9), range_m=1.0)
        t += PERIOD
    assert status.state == NavState.AVOID
    for range_m in np.linspace(0.9, CONFIG.min_trusted_range_m, 10):  # braking towards it
        memory, _, status = tick(memory, t, drone(v_x=0.05), range_m=float(range_m))
        t += PERIOD
    for _ in range(3 * CONFIG.clear_frames):
        memory, command, status = tick(memory, t, drone(v_x=0.0), range_m=CONFIG.min_trusted_range_m - 0.03)
        t += PERIOD
        assert status.state == NavState.AVOID and command.yaw != 0  # turning on, away from the wall
    memory, t = following(), 10.0  # no wall read before: the far floor, taken for no dot
    memory, _, _ = tick(memory, t, drone(v_x=0.9), range_m=CONFIG.clear_range_m + 0.5)
    memory, _, _ = tick(memory, t + PERIOD, drone(v_x=0.9), range_m=CONFIG.min_trusted_range_m - 0.03)
    assert memory.clear_frames == 2 and memory.near_frames == 0


def test_ambiguous_frames_near_a_wall_do_not_break_the_count_and_the_flow_backs_the_laser_up():
    memory, t = following(), 10.0
    near = CONFIG.stop_range_m - 0.3
    for k in range(2 * CONFIG.near_frames):  # near, ambiguous, near, ambiguous, ...
        reading = {"range_m": near} if k % 2 == 0 else {"reason": "ambiguous"}
        memory, _, status = tick(memory, t, drone(v_x=0.9), **reading)
        t += PERIOD
    assert status.state == NavState.AVOID and "laser range" in status.reason
    memory, _, status = tick(following(), 10.0, drone(v_x=0.9), range_m=2.0, reason="", flow_ttc_s=2.0)
    assert status.state == NavState.FOLLOW_CORRIDOR  # a far flow TTC: nothing to do
    memory, _, status = tick(following(), 10.0, drone(v_x=0.9), reason="ambiguous",
                             flow_ttc_s=CONFIG.flow_ttc_stop_s / 2)
    assert status.state == NavState.AVOID and "flow TTC" in status.reason


def test_the_autopilot_reports_a_take_over_at_once_and_as_a_change_at_its_next_step():
    from gcs.nav.autopilot import Autopilot  # noqa: PLC0415

    pilot = Autopilot(CONFIG)
    pilot.engage(0.0, drone())
    assert pilot.status.mode == "autonomous" and pilot.status.state == NavState.HOVER
    pilot.step(NavInput(0.03, drone(), 0.01))
    assert pilot.status.previous == NavState.MANUAL  # engaged between steps: a change all the same
    pilot.take_over(0.05, "the operator took over: emergency")
    assert pilot.status.mode == "manual" and "emergency" in pilot.status.reason  # before any step
    assert pilot.step(NavInput(0.06, drone(), 0.01)) is None
    assert pilot.status.previous == NavState.HOVER and pilot.status.state == NavState.MANUAL


def test_a_near_dot_the_finder_misses_for_a_few_frames_still_stops_and_a_far_one_does_not():
    """No dot, soon after a dot near enough to matter, is the dot missed (the video dimmed it), not
    a clear path: the near count holds through it. After a far dot, or once the near one has been
    missing for longer than ``lost_dot_s``, no dot is no dot."""
    near = CONFIG.stop_range_m - 0.3
    memory, t = following(), 10.0
    for k in range(2 * CONFIG.near_frames):  # near, missed, near, missed, ...
        reading = {"range_m": near} if k % 2 == 0 else {"reason": "no dot"}
        memory, _, status = tick(memory, t, drone(v_x=0.9), **reading)
        t += PERIOD
    assert status.state == NavState.AVOID and "laser range" in status.reason
    memory, t = following(), 10.0  # the same with the near dot last seen too long ago
    memory, _, _ = tick(memory, t, drone(v_x=0.9), range_m=near)
    t += CONFIG.lost_dot_s + PERIOD
    for k in range(2 * CONFIG.near_frames):
        memory, _, status = tick(memory, t, drone(v_x=0.9), reason="no dot")
        t += PERIOD
        assert status.state == NavState.FOLLOW_CORRIDOR and memory.near_frames == 0
    memory, t = following(), 10.0  # a far dot gone: nothing held
    memory, _, _ = tick(memory, t, drone(v_x=0.9), range_m=CONFIG.clear_range_m + 0.2)
    memory, _, _ = tick(memory, t + PERIOD, drone(v_x=0.9), range_m=near)
    memory, _, _ = tick(memory, t + 2 * PERIOD, drone(v_x=0.9), range_m=near)
    assert memory.near_frames == 2
    memory, _, _ = tick(memory, t + 3 * PERIOD, drone(v_x=0.9), reason="no dot")
    assert memory.near_frames == 2  # held: the near dot was seen a frame ago
    far, _, _ = tick(following(), t, drone(v_x=0.9), range_m=CONFIG.clear_range_m + 0.2)
    far, _, _ = tick(far, t + PERIOD, drone(v_x=0.9), reason="no dot")
    assert far.near_frames == 0 and far.clear_frames == 2  # beyond range: clear


def test_a_turn_goes_on_through_a_dot_missed_after_a_near_one():
    """Turning away from a wall, frames without a dot just after it was read near are the dot
    missed (a green patch of the wall: t_junction seed 2 turned away twice at 0.78 and 0.52 m),
    not a clear path: the turn does not hold its heading on them, so the dot moves off what hid
    it. Once no dot has been read for lost_dot_s, no dot is a clear path, confirmed as before."""
    memory, t = following(), 10.0
    for _ in range(CONFIG.near_frames + 1):
        memory, _, status = tick(memory, t, drone(v_x=0.9), range_m=0.8)
        t += PERIOD
    memory, _, status = tick(memory, t, drone(v_x=0.0), range_m=0.8)  # braked: turning
    t += PERIOD
    assert status.state == NavState.AVOID and memory.braked
    last_dot = t - PERIOD
    while t - last_dot <= CONFIG.lost_dot_s:
        memory, command, status = tick(memory, t, drone(v_x=0.0), reason="no dot")
        t += PERIOD
        assert status.state == NavState.AVOID and memory.clear_frames == 0 and command.yaw != 0
    for _ in range(CONFIG.clear_frames + 1):
        memory, command, status = tick(memory, t, drone(v_x=0.0), reason="no dot")
        t += PERIOD
    assert status.state == NavState.FOLLOW_CORRIDOR and "laser: no dot" in status.reason


def test_a_station_that_keeps_few_frames_follows_slower():
    """At 30 frames a second the corridor is followed at cruise_mps; at 2.5 (a station short of CPU)
    at most max_step_per_frame_m per frame, so that a wall is still seen in time: such a flight
    once met the corridor's end at 0.9 m/s, its stop counts taking 1.6 s."""
    for fps, expected in ((30.0, CONFIG.cruise_mps), (2.5, CONFIG.max_step_per_frame_m * 2.5)):
        memory, t = following(), 10.0
        for _ in range(40):
            t += 1.0 / fps
            memory, command, status = tick(memory, t, drone(v_x=0.5))
        assert status.state == NavState.FOLLOW_CORRIDOR
        assert memory.frame_period_s == pytest.approx(1.0 / fps)
        assert status.speed_set_mps == pytest.approx(expected) == cruise_mps(memory, CONFIG)
    assert cruise_mps(NavMemory(), CONFIG) == CONFIG.cruise_mps  # no frames yet: nothing to go by
