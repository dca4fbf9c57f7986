"""The simulated AR.Drone 2.0's firmware (``gcs.sim.firmware``).

Navdata modes and flags, the AT command rules, the watchdog, emergency, video start on a new TCP
client, determinism, and hostile input (unit level on :class:`SimDrone`, then over real UDP and
TCP on loopback against a :class:`SimServer`).
"""

from __future__ import annotations

import asyncio
import copy
import dataclasses
import random
import socket
import struct

import numpy as np
import pytest

from gcs.config import Config
from gcs.link.ardrone import at
from gcs.link.ardrone.navdata import (
    CHECKSUM_TAG,
    SIM_TRUTH_CONFIG_KEY,
    SIM_TRUTH_TAG,
    AltitudeOption,
    CtrlState,
    DemoOption,
    DroneFlags,
    EulerAnglesOption,
    Navdata,
    PhysMeasuresOption,
    RawMeasuresOption,
    TimeOption,
    decode_navdata,
)
from gcs.link.ardrone.pave import PaveFrameType, PaveSplitter
from gcs.link.video import H264Decoder, NalType, annexb_nal_units
from gcs.messages import FlightState, TakeOff
from gcs.sim.firmware import (
    CONFIG_KEY_MAX_BYTES,
    CONFIG_VALUE_MAX_BYTES,
    OTHER_CONFIG_KEYS_MAX,
    TICK_S,
    Lockstep,
    SimDrone,
    SimServer,
)

# SDK 2.0 block sizes of the options the simulator sends: pyardrone
# refuses a packet whose block differs from its struct by one byte.
SDK_OPTION_SIZES = {0: 148, 1: 8, 2: 52, 3: 46, 5: 12, 10: 56, CHECKSUM_TAG: 8}
FULL_OPTIONS = [DemoOption, TimeOption, RawMeasuresOption, PhysMeasuresOption, EulerAnglesOption,
                AltitudeOption]
WAKE = b"\x01\x00\x00\x00"  # what the Python clients send to the navdata port

NAN_BITS = 0x7FC00000  # quiet NaN
SIGNALLING_NAN_BITS = 0x7F800001
INF_BITS = 0x7F800000
HUGE_BITS = at.float_to_bits(3.0e38)
TINY_NEGATIVE_NAN_BITS = -1  # 0xFFFFFFFF: a negative NaN


class Pilot:
    """Drives a :class:`SimDrone` as a client does: numbered AT datagrams, one tick at a time."""

    def __init__(self, drone: SimDrone) -> None:
        self.drone = drone
        self.next_seq = 1

    def take_seq(self) -> int:
        seq = self.next_seq
        self.next_seq += 1
        return seq

    def send(self, *commands: at.AtCommand) -> None:
        numbered = [at.NumberedCommand(self.take_seq(), command) for command in commands]
        for datagram in at.pack_datagrams(numbered):
            self.drone.handle_datagram(datagram)

    def raw(self, template: str) -> None:
        """Send a hand-written datagram; ``{seq}`` takes the next sequence number."""
        self.drone.handle_datagram(template.format(seq=self.take_seq()).encode())

    def run(self, duration_s: float, keepalive: bool = True) -> list[Navdata]:
        """Tick for ``duration_s``; ``keepalive`` sends a COMWDG before every tick."""
        navdata = []
        for _ in range(round(duration_s / TICK_S)):
            if keepalive:
                self.send(at.Comwdg())
            datagram = self.drone.tick()
            if datagram is not None:
                navdata.append(decode_navdata(datagram))
        return navdata

    def run_until(self, state: FlightState, timeout_s: float) -> None:
        for _ in range(round(timeout_s / TICK_S)):
            if self.drone.dynamics.flight_state == state:
                return
            self.run(TICK_S)
        raise AssertionError(f"not {state} after {timeout_s} s: {self.drone.dynamics.flight_state}")


def _woken(pilot: Pilot, demo: str | None = "FALSE") -> Pilot:
    """``pilot`` with navdata woken and, unless ``demo`` is ``None``, configured and acked."""
    pilot.drone.wake()
    if demo is not None:
        pilot.send(at.Config("general:navdata_demo", demo), at.Ctrl(at.CTRL_ACK))
    return pilot


@pytest.fixture(scope="module")
def _fresh_template() -> Pilot:
    return Pilot(SimDrone(Config()))


@pytest.fixture
def fresh(_fresh_template: Pilot) -> Pilot:
    """A just-booted, landed drone nobody has talked to (a copy for each test)."""
    return copy.deepcopy(_fresh_template)


@pytest.fixture(scope="module")
def _hovering_template(_fresh_template: Pilot) -> Pilot:
    pilot = _woken(copy.deepcopy(_fresh_template))
    pilot.send(at.Ref(at.REF_TAKEOFF))
    pilot.run_until(FlightState.HOVERING, 4.0)
    return pilot


@pytest.fixture
def hovering(_hovering_template: Pilot) -> Pilot:
    """A drone hovering at ~1 m with full navdata (a copy for each test)."""
    return copy.deepcopy(_hovering_template)


def _assert_flies_normally(pilot: Pilot) -> None:
    """The drone obeys a forward PCMD."""
    d = pilot.drone.dynamics
    assert d.flight_state in (FlightState.HOVERING, FlightState.FLYING)
    x0_m = d.p_B_in_W_m[0]
    pilot.send(at.Pcmd(at.PCMD_PROGRESSIVE, 0.0, -0.5, 0.0, 0.0))  # pitch < 0: forward
    pilot.run(0.4)
    assert d.flight_state == FlightState.FLYING
    assert d.p_B_in_W_m[0] - x0_m > 0.03


# ---------------------------------------------------------------------------------------------
# Navdata modes


def test_navdata_waits_for_a_wake_up_then_starts_in_bootstrap(fresh: Pilot):
    pilot = fresh
    pilot.send(at.Comwdg())
    assert pilot.run(0.1) == []  # commands alone do not start navdata
    pilot.drone.wake()
    packets = pilot.run(0.1)
    assert len(packets) == round(0.1 / TICK_S)  # every tick
    for navdata in packets:
        assert navdata.flags & DroneFlags.BOOTSTRAP
        assert list(navdata.options) == []  # header + checksum only
    raw = pilot.drone.tick()
    assert raw is not None and len(raw) == 24
    sequences = [n.sequence for n in packets]
    assert sequences == list(range(sequences[0], sequences[0] + len(sequences)))


def test_demo_mode_sends_the_demo_option_at_15_hz(fresh: Pilot):
    pilot = _woken(fresh, demo="TRUE")
    packets = pilot.run(2.0)
    assert 29 <= len(packets) <= 32  # ~15 Hz
    for navdata in packets:
        assert [type(o) for o in navdata.options] == [DemoOption]
        assert navdata.flags & DroneFlags.NAVDATA_DEMO
        assert not navdata.flags & DroneFlags.BOOTSTRAP


def test_full_mode_sends_every_option_every_tick_at_the_sdk_sizes(fresh: Pilot):
    pilot = _woken(fresh, demo="FALSE")
    packets = pilot.run(0.2)
    assert len(packets) == round(0.2 / TICK_S)
    for navdata in packets:
        assert [type(o) for o in navdata.options] == FULL_OPTIONS
        assert not navdata.flags & (DroneFlags.NAVDATA_DEMO | DroneFlags.BOOTSTRAP)
    # walk the raw blocks: the sizes strict clients demand
    raw = pilot.drone.tick()
    offset, sizes = 16, {}
    while offset < len(raw):
        tag, size = struct.unpack_from("<HH", raw, offset)
        sizes[tag] = size
        offset += size
    assert offset == len(raw)
    assert sizes == SDK_OPTION_SIZES


def test_demo_option_reports_battery_attitude_and_altitude(hovering: Pilot):
    navdata = hovering.run(0.05)[-1]
    demo, d = navdata.demo, hovering.drone.dynamics
    assert demo.ctrl_major == CtrlState.HOVERING
    assert demo.battery_percent == round(d.battery_percent)
    # The ultrasound's height: its noise, and up to 40 ms old while the climb ends.
    assert demo.altitude_m == pytest.approx(d.altitude_m, abs=0.04)
    roll, pitch, yaw = d.euler_zyx_rad
    assert (demo.roll_rad, demo.pitch_rad, demo.yaw_rad) == pytest.approx((roll, -pitch, -yaw), abs=1e-4)
    assert navdata.flags & DroneFlags.FLYING


def test_config_sets_the_ack_bit_until_ctrl_5(fresh: Pilot):
    pilot = _woken(fresh, demo=None)
    assert not pilot.run(0.02)[-1].flags & DroneFlags.COMMAND_ACK
    pilot.send(at.Config("general:navdata_demo", "FALSE"))
    pilot.send(at.Ctrl(at.CTRL_GET_CONFIG))  # not an ack
    assert all(n.flags & DroneFlags.COMMAND_ACK for n in pilot.run(0.2))
    pilot.send(at.Ctrl(at.CTRL_ACK))
    assert not any(n.flags & DroneFlags.COMMAND_ACK for n in pilot.run(0.1))


def test_truth_option_only_after_the_sim_truth_key(fresh: Pilot):
    pilot = _woken(fresh)
    assert all(SIM_TRUTH_TAG not in n.options.tags for n in pilot.run(0.1))
    pilot.send(at.Config(SIM_TRUTH_CONFIG_KEY, "TRUE"))
    navdata = pilot.run(0.05)[-1]
    assert navdata.options.tags[-1] == SIM_TRUTH_TAG
    truth = navdata.sim_truth.to_message()
    np.testing.assert_allclose(truth.p_B_in_W_m, pilot.drone.dynamics.p_B_in_W_m)
    assert truth.t_s == pytest.approx(pilot.drone.t_s)
    pilot.send(at.Config(SIM_TRUTH_CONFIG_KEY, "FALSE"))
    assert all(SIM_TRUTH_TAG not in n.options.tags for n in pilot.run(0.05))


# ---------------------------------------------------------------------------------------------
# Altitude hold on the ultrasound


def _turn_right_to_the_corridor(pilot: Pilot) -> None:
    """Yaw clockwise until the drone faces down the start corridor (W's −y), then hover."""
    d = pilot.drone.dynamics
    while d.euler_zyx_rad[2] > -np.pi / 2 + 0.03:  # the yaw loop's lag carries it the rest
        pilot.send(at.Pcmd(at.PCMD_PROGRESSIVE, 0.0, 0.0, 0.0, 0.1))  # yaw > 0: clockwise
        pilot.run(TICK_S)
    pilot.send(at.Pcmd(0))
    pilot.run(1.5)
    assert abs(d.euler_zyx_rad[2] + np.pi / 2) < 0.03


@pytest.mark.parametrize(("pitch", "roll"), [
    (0.15, 0.0),
    pytest.param(1.0, 0.0, marks=pytest.mark.slow),  # the same at other tilts: enough in the slow run
    pytest.param(0.0, 1.0, marks=pytest.mark.slow),
], ids=["pitch-15%", "pitch-max", "roll-max"])
def test_altitude_holds_through_a_7_m_flight_at_any_tilt(hovering: Pilot, pitch: float, roll: float):
    pilot, d = hovering, hovering.drone.dynamics
    if pitch:
        _turn_right_to_the_corridor(pilot)  # forward is down the corridor
    else:  # rolling right from the start heading is down the corridor as well
        pilot.run(1.5)  # the end of the climb
    z_hold_m, y0_m = pilot.drone.config.drone.takeoff_altitude_m, d.p_B_in_W_m[1]
    heights_m, errors_m = [], []
    while y0_m - d.p_B_in_W_m[1] < 7.0:
        pilot.send(at.Pcmd(at.PCMD_PROGRESSIVE, roll, -pitch, 0.0, 0.0))  # PCMD pitch < 0: forward
        for navdata in pilot.run(10 * TICK_S):
            heights_m.append(d.altitude_m)
            errors_m.append(navdata.demo.altitude_m - d.altitude_m)
        assert d.flight_state == FlightState.FLYING and pilot.drone.t_s < 60.0
    tilt_rad = max(abs(a) for a in d.euler_zyx_rad[:2])
    assert tilt_rad > 0.9 * max(pitch, roll) * pilot.drone.config.drone.euler_angle_max_rad
    assert max(abs(h - z_hold_m) for h in heights_m) < 0.03
    assert max(abs(e) for e in errors_m) < 0.05  # 5 σ: navdata's altitude is the firmware's estimate
    assert np.std(errors_m) > 0.003  # ...made of the ultrasound's noisy readings: not the truth copied


def test_the_ultrasound_reads_the_height_at_its_rate(hovering: Pilot):
    """The raw ultrasound altitude changes only with a new reading, 25 a second; navdata's
    altitude follows it, and both read 0 on the floor."""
    raw_m, altitude_m, heights_m = [], [], []
    for _ in range(400):  # 2 s
        navdata = hovering.run(TICK_S)[-1]
        raw_m.append(navdata.option(AltitudeOption).raw_m)
        assert navdata.option(RawMeasuresOption).alt_temp_m == raw_m[-1]
        assert navdata.option(RawMeasuresOption).nb_echo == 1
        altitude_m.append(navdata.demo.altitude_m)
        heights_m.append(hovering.drone.dynamics.altitude_m)
    changes = sum(a != b for a, b in zip(raw_m, raw_m[1:]))
    assert 40 <= changes <= 50
    assert np.mean(raw_m) == pytest.approx(np.mean(heights_m), abs=0.005)
    assert np.mean(altitude_m) == pytest.approx(np.mean(heights_m), abs=0.005)
    hovering.send(at.Ref(0))  # land
    hovering.run_until(FlightState.LANDED, 6.0)
    navdata = hovering.run(0.1)[-1]
    assert navdata.demo.altitude_m == navdata.option(AltitudeOption).raw_m == 0.0


def _fly_to(pilot: Pilot, goal_xy: tuple[float, float], timeout_s: float = 20.0) -> list[tuple[np.ndarray, float]]:
    """Fly a drone facing W's x to ``goal_xy`` [m] on roll and pitch alone (a PD law on the truth),
    hover there 2 s; returns ``(p_B_in_W_m, navdata altitude)`` every 50 ms on the way."""
    d, goal, start_s = pilot.drone.dynamics, np.asarray(goal_xy, dtype=float), pilot.drone.t_s
    assert abs(d.euler_zyx_rad[2]) < 0.01  # body x is W's x, body y is W's y
    track, arrived_s = [], None
    while arrived_s is None or pilot.drone.t_s - arrived_s < 2.0:
        error, v = goal - d.p_B_in_W_m[:2], d.v_W_mps[:2]
        stick = np.clip(0.6 * error - 0.9 * v, -0.4, 0.4)  # stick fractions for W's x, y
        if arrived_s is None and np.linalg.norm(error) < 0.05 and np.linalg.norm(v) < 0.05:
            arrived_s = pilot.drone.t_s
        # PCMD roll > 0 moves right (−y), pitch < 0 moves forward (+x)
        pilot.send(at.Pcmd(at.PCMD_PROGRESSIVE, -float(stick[1]), -float(stick[0]), 0.0, 0.0))
        navdata = pilot.run(10 * TICK_S)[-1]
        track.append((d.p_B_in_W_m, navdata.demo.altitude_m))
        assert d.flight_state in (FlightState.FLYING, FlightState.HOVERING) and not d.collided
        assert pilot.drone.t_s - start_s < timeout_s
    return track


def _a_box_to_fly_over(world) -> tuple[np.ndarray, float]:
    """The centre (x, y) and height of a box top in ``world`` reachable from the start in a
    straight line at 1 m without coming near anything else."""
    for top in (s for s in world.surfaces if s.name == "box" and s.normal_W[2] != 0.0):
        centre_W = top.p0_W + 0.5 * (top.u_W + top.v_W)
        line = [np.array([*(k * centre_W[:2]), 1.0]) for k in np.linspace(0.0, 1.0, 50)]
        if min(world.distance_to_surfaces(p) for p in line) > 0.5:
            return centre_W[:2], float(centre_W[2])
    raise AssertionError("no box to fly over in this world")


@pytest.mark.slow  # 20 s of flight
def test_over_a_box_the_drone_keeps_its_height_above_the_box():
    """As the real one does: the ultrasound hears the box top, so the hold climbs by the box's
    height over it, and comes down again past it; navdata's altitude is the height above what is
    below."""
    pilot = _woken(Pilot(SimDrone(Config(), scenario="office", seed=0)))
    pilot.send(at.Ref(at.REF_TAKEOFF))
    pilot.run_until(FlightState.HOVERING, 4.0)
    pilot.run(1.5)
    box_xy, box_top_m = _a_box_to_fly_over(pilot.drone.world)
    assert box_top_m > 0.3
    over = _fly_to(pilot, tuple(box_xy))
    z_m, altitude_m = over[-1][0][2], over[-1][1]
    assert z_m == pytest.approx(box_top_m + 1.0, abs=0.03)  # true height above the floor
    assert altitude_m == pytest.approx(1.0, abs=0.04)  # what navdata says: above the box
    back = _fly_to(pilot, (0.0, 0.0))
    assert back[-1][0][2] == pytest.approx(1.0, abs=0.03)
    assert back[-1][1] == pytest.approx(1.0, abs=0.04)


def test_without_an_echo_the_altitude_is_carried_on():
    """An ultrasound that hears nothing above 0.6 m: the take-off still ends at 1 m and the hold
    still holds it through a flight, on the altitude carried on from the last echo (a firmware
    that kept the last reading would climb into the ceiling)."""
    config = Config()
    config = dataclasses.replace(config, ultrasound=dataclasses.replace(config.ultrasound, range_max_m=0.6))
    pilot = _woken(Pilot(SimDrone(config)))
    pilot.send(at.Ref(at.REF_TAKEOFF))
    pilot.run_until(FlightState.HOVERING, 4.0)
    d, z_hold_m = pilot.drone.dynamics, config.drone.takeoff_altitude_m
    heights_m, altitudes_m, echoes = [], [], []
    for _ in range(60):  # 3 s of hover, then 3 s rolling right down the corridor
        roll = 0.0 if len(heights_m) < 30 else 0.5
        pilot.send(at.Pcmd(at.PCMD_PROGRESSIVE if roll else 0, roll, 0.0, 0.0, 0.0))
        navdata = pilot.run(20 * TICK_S)[-1]
        heights_m.append(d.altitude_m)
        altitudes_m.append(navdata.demo.altitude_m)
        echoes.append(navdata.option(RawMeasuresOption).nb_echo)
    assert d.flight_state == FlightState.FLYING and d.p_B_in_W_m[1] < -2.0
    assert not any(echoes)
    assert max(abs(h - z_hold_m) for h in heights_m[15:]) < 0.04  # from 1.5 s after the take-off
    np.testing.assert_allclose(altitudes_m, heights_m, atol=0.04)


# ---------------------------------------------------------------------------------------------
# Watchdog


def test_com_watchdog_bit_after_50_ms_without_a_command(fresh: Pilot):
    pilot = _woken(fresh)
    pilot.send(at.Comwdg())
    quiet = pilot.run(0.1, keepalive=False)
    silence_s = [(i + 1) * TICK_S for i in range(len(quiet))]
    for navdata, s in zip(quiet, silence_s):
        if abs(s - 0.05) > 1e-6:  # the boundary itself is float rounding
            assert bool(navdata.flags & DroneFlags.COM_WATCHDOG) == (s > 0.05), s
    pilot.send(at.Comwdg())
    assert not pilot.run(0.01, keepalive=False)[0].flags & DroneFlags.COM_WATCHDOG


def test_lost_link_stops_navdata_hovers_and_a_wake_up_resumes(hovering: Pilot):
    d = hovering.drone.dynamics
    hovering.send(at.Pcmd(at.PCMD_PROGRESSIVE, 0.0, -0.2, 0.0, 0.0))
    hovering.run(0.3)
    assert d.flight_state == FlightState.FLYING
    watchdog_s = hovering.drone.config.sim.watchdog_s
    quiet = hovering.run(watchdog_s + 0.5, keepalive=False)
    assert len(quiet) == pytest.approx(watchdog_s / TICK_S, abs=1)  # then navdata stopped
    assert not quiet[-1].flags & DroneFlags.COM_LOST
    assert d.flight_state == FlightState.HOVERING
    assert hovering.run(1.0, keepalive=False) == []
    assert d.altitude_m == pytest.approx(1.0, abs=0.1)
    assert np.linalg.norm(d.v_W_mps) < 0.05

    hovering.drone.wake()
    resumed = hovering.run(0.05, keepalive=False)
    assert resumed and all(n.flags & DroneFlags.COM_LOST for n in resumed)
    # the link was lost: the AT counter restarted, so a low sequence number is accepted
    before = hovering.drone.counters.commands
    hovering.drone.handle_datagram(at.encode_at(7, at.Comwdg()))
    assert hovering.drone.counters.commands == before + 1
    assert not hovering.run(0.01, keepalive=False)[0].flags & DroneFlags.COM_LOST


# ---------------------------------------------------------------------------------------------
# AT command rules


def test_out_of_order_and_repeated_sequence_numbers_are_ignored(hovering: Pilot):
    drone, counters = hovering.drone, hovering.drone.counters
    seq = hovering.next_seq
    drone.handle_datagram(at.encode_at(seq + 10, at.Comwdg()))
    before = dataclasses.replace(counters)
    climb = at.Pcmd(at.PCMD_PROGRESSIVE, 0.0, 0.0, 1.0, 0.0)
    drone.handle_datagram(at.encode_at(seq + 10, climb))  # repeated
    drone.handle_datagram(at.encode_at(seq + 3, climb))  # older
    assert counters.out_of_order == before.out_of_order + 2
    assert counters.commands == before.commands
    drone.tick()
    assert drone.dynamics.flight_state == FlightState.HOVERING  # not obeyed
    # seq 1 restarts the count: 1 and then 2 are accepted
    drone.handle_datagram(at.encode_at(1, at.Comwdg()) + at.encode_at(2, at.Comwdg()))
    assert counters.commands == before.commands + 2
    hovering.next_seq = 3
    _assert_flies_normally(hovering)


def test_two_seconds_of_silence_restart_the_count(fresh: Pilot):
    pilot = _woken(fresh)
    pilot.drone.handle_datagram(at.encode_at(500, at.Comwdg()))
    pilot.run(pilot.drone.config.sim.watchdog_s + 0.1, keepalive=False)
    before = pilot.drone.counters.commands
    pilot.drone.handle_datagram(at.encode_at(40, at.Comwdg()))
    assert pilot.drone.counters.commands == before + 1


def test_oversize_datagram_is_rejected_whole(fresh: Pilot):
    pilot = _woken(fresh)
    commands = [at.Comwdg()] * 100 + [at.Ref(at.REF_TAKEOFF)]
    datagram = b"".join(at.encode_at(pilot.take_seq(), command) for command in commands)
    assert len(datagram) > 1024
    before = dataclasses.replace(pilot.drone.counters)
    pilot.drone.handle_datagram(datagram)
    pilot.run(0.1)
    assert pilot.drone.dynamics.flight_state == FlightState.LANDED  # the REF inside was not obeyed
    assert pilot.drone.counters.malformed == before.malformed + 1


def test_good_commands_of_a_datagram_act_beside_bad_ones(fresh: Pilot):
    pilot = _woken(fresh)
    seq = pilot.next_seq
    datagram = (b"AT*ZAP=%d,2\r" % seq + b"AT*PCMD=%d,1,0\r" % (seq + 1) + b"\xff\xfe\r"
                + at.encode_at(seq + 2, at.Ref(at.REF_TAKEOFF)) + b"AT*COMWDG=%d" % (seq + 3))
    before = dataclasses.replace(pilot.drone.counters)
    pilot.drone.handle_datagram(datagram)
    assert pilot.drone.counters.malformed == before.malformed + 4
    assert pilot.drone.counters.commands == before.commands + 1
    pilot.drone.tick()
    assert pilot.drone.dynamics.flight_state == FlightState.TAKING_OFF


HOSTILE = [
    # (datagram template, the counter it lands in)
    pytest.param("", "malformed", id="empty"),
    pytest.param("\r\n\r", "malformed", id="terminators-only"),
    pytest.param("AT*REF={seq},290718208", "malformed", id="unterminated"),
    pytest.param("AT*REF\r", "malformed", id="no-seq"),
    pytest.param("AT*REF=,290718208\r", "malformed", id="empty-seq"),
    pytest.param("AT*REF={seq}\r", "malformed", id="missing-arg"),
    pytest.param("AT*REF={seq},290718208,7\r", "malformed", id="extra-arg"),
    pytest.param('AT*REF={seq},"takeoff"\r', "malformed", id="string-for-int"),
    pytest.param("AT*REF={seq},99999999999\r", "malformed", id="int-overflow"),
    pytest.param("AT*PCMD={seq},1,0\r", "malformed", id="pcmd-short"),
    pytest.param("AT*PCMD={seq},1,0.5,0,0,0\r", "malformed", id="pcmd-decimal-float"),
    pytest.param("AT*REF=99999999999,290718208\r", "malformed", id="seq-overflow"),
    pytest.param("at*ref={seq},290718208\r", "malformed", id="lower-case"),
    pytest.param("AT*ZAP={seq},2\r", "malformed", id="unknown-zap"),
    pytest.param("AT*LED={seq},3,1065353216,2\r", "malformed", id="unknown-led"),
    pytest.param("AT*ANIM={seq},3,2\r", "malformed", id="unknown-anim"),
    pytest.param('AT*CONFIG={seq},"control:altitude_max\r', "malformed", id="unclosed-string"),
    pytest.param("\x00" * 64, "malformed", id="zeros"),
    pytest.param("AT*REF={seq},290718208\r" * 50, "malformed", id="oversize-valid"),
    pytest.param("A" * 1025, "malformed", id="oversize-junk"),
    pytest.param(f"AT*PCMD={{seq}},1,{NAN_BITS},0,0,0\r", "absurd", id="pcmd-nan"),
    pytest.param(f"AT*PCMD={{seq}},1,0,{SIGNALLING_NAN_BITS},0,0\r", "absurd", id="pcmd-snan"),
    pytest.param(f"AT*PCMD={{seq}},1,0,0,{TINY_NEGATIVE_NAN_BITS},0\r", "absurd", id="pcmd-negative-nan"),
    pytest.param(f"AT*PCMD={{seq}},1,0,0,0,{INF_BITS}\r", "absurd", id="pcmd-inf"),
    pytest.param(f"AT*PCMD={{seq}},1,{HUGE_BITS},0,0,0\r", "absurd", id="pcmd-huge"),
    pytest.param(f"AT*PCMD={{seq}},1,0,{at.float_to_bits(1.5)},0,0\r", "absurd", id="pcmd-1.5"),
    pytest.param(f"AT*PCMD={{seq}},1,0,0,{at.float_to_bits(-2.0)},0\r", "absurd", id="pcmd-minus-2"),
    pytest.param(f"AT*PCMD_MAG={{seq}},1,{NAN_BITS},0,0,0,0,0\r", "absurd", id="pcmd-mag-nan"),
]


@pytest.mark.parametrize(("template", "counter"), HOSTILE)
def test_hostile_datagram_is_ignored_and_counted(hovering: Pilot, template: str, counter: str):
    drone = hovering.drone
    p0_m = drone.dynamics.p_B_in_W_m
    before = dataclasses.replace(drone.counters)
    hovering.raw(template)
    after = drone.counters
    assert after.datagrams == before.datagrams + 1
    assert getattr(after, counter) > getattr(before, counter)
    hovering.run(0.2)
    assert drone.dynamics.flight_state == FlightState.HOVERING  # nothing was obeyed
    np.testing.assert_allclose(drone.dynamics.p_B_in_W_m, p0_m, atol=0.02)
    _assert_flies_normally(hovering)


def test_binary_garbage_is_counted_and_harmless(hovering: Pilot):
    rng = random.Random(7)
    before = dataclasses.replace(hovering.drone.counters)
    for _ in range(200):
        hovering.drone.handle_datagram(rng.randbytes(rng.randrange(1, 1500)))
        hovering.run(TICK_S)
    counters = hovering.drone.counters
    assert counters.datagrams - before.datagrams == 2 * 200  # garbage and keepalives
    assert counters.malformed - before.malformed >= 200
    _assert_flies_normally(hovering)


def test_absurd_altitude_limits_are_ignored_and_counted(fresh: Pilot):
    pilot = _woken(fresh)
    pilot.send(at.Config("control:altitude_max", "600"))
    before = pilot.drone.counters.malformed
    absurd = ["-5", "0", "499", "100001", "100000000", "3.5", "1e4", "high", ""]
    for value in absurd:
        pilot.send(at.Config("control:altitude_max", value))
    assert pilot.drone.counters.malformed == before + len(absurd)
    assert "control:altitude_max = 600\n" in pilot.drone.config_file()
    pilot.send(at.Ref(at.REF_TAKEOFF))
    pilot.run(3.0)
    assert pilot.drone.dynamics.altitude_m == pytest.approx(0.6, abs=0.07)  # the valid limit holds


@pytest.mark.parametrize("key", ["general:navdata_demo", SIM_TRUTH_CONFIG_KEY])
def test_a_boolean_key_ignores_a_value_that_is_not_a_boolean(fresh: Pilot, key: str):
    pilot = _woken(fresh, demo="TRUE")
    before = pilot.drone.counters.malformed
    pilot.send(at.Config(key, "maybe"))
    assert pilot.drone.counters.malformed == before + 1
    packets = pilot.run(0.5)
    assert all([type(o) for o in n.options] == [DemoOption] for n in packets)  # still demo, no truth


def test_the_configuration_stays_bounded_whatever_keys_arrive(fresh: Pilot):
    pilot = _woken(fresh)
    drone = pilot.drone
    before = dataclasses.replace(drone.counters)
    for k in range(OTHER_CONFIG_KEYS_MAX + 500):  # a client inventing keys
        pilot.send(at.Config(f"hostile:key_{k}", "1"))
    refused = 500
    assert drone.counters.config_refused == before.config_refused + refused
    assert drone.counters.commands == before.commands + OTHER_CONFIG_KEYS_MAX + refused  # taken, then refused
    lines = drone.config_file().splitlines()
    assert len(lines) == 2 + OTHER_CONFIG_KEYS_MAX  # the two the drone boots with, and the first others
    assert f"hostile:key_{OTHER_CONFIG_KEYS_MAX - 1} = 1" in lines and f"hostile:key_{OTHER_CONFIG_KEYS_MAX} = 1" \
        not in lines
    pilot.send(at.Ctrl(at.CTRL_ACK))
    pilot.send(at.Config("hostile:key_999", "1"))  # refused: not acknowledged
    assert not any(n.flags & DroneFlags.COMMAND_ACK for n in pilot.run(0.05))
    # A key already stored still takes new values, and the keys the firmware acts on always do.
    pilot.send(at.Config("hostile:key_0", "2"), at.Config("video:video_channel", "1"),
               at.Config("control:altitude_max", "700"), at.Config(SIM_TRUTH_CONFIG_KEY, "TRUE"))
    assert drone.counters.config_refused == before.config_refused + refused + 1
    assert "hostile:key_0 = 2" in drone.config_file() and drone.camera == "bottom"
    assert "control:altitude_max = 700" in drone.config_file()
    assert pilot.run(0.02)[-1].options.tags[-1] == SIM_TRUTH_TAG
    assert all(n.flags & DroneFlags.COMMAND_ACK for n in pilot.run(0.05))


@pytest.mark.parametrize(("key", "value"), [
    ("general:ardrone_name", "x" * (CONFIG_VALUE_MAX_BYTES + 1)),
    ("video:video_channel", "0" * (CONFIG_VALUE_MAX_BYTES + 1)),
    ("k" * (CONFIG_KEY_MAX_BYTES + 1), "1"),
], ids=["other-key-long-value", "modelled-key-long-value", "long-key"])
def test_an_oversize_key_or_value_is_refused(fresh: Pilot, key: str, value: str):
    pilot = _woken(fresh)
    pilot.send(at.Config("general:ardrone_name", "gcs"), at.Ctrl(at.CTRL_ACK))
    before = pilot.drone.config_file()
    refused = pilot.drone.counters.config_refused
    pilot.raw(f'AT*CONFIG={{seq}},"{key}","{value}"\r')  # one datagram under 1024 bytes
    assert pilot.drone.counters.config_refused == refused + 1
    assert pilot.drone.config_file() == before and pilot.drone.camera == "front"
    pilot.send(at.Config("general:ardrone_name", "x" * CONFIG_VALUE_MAX_BYTES))  # the longest taken
    assert pilot.drone.counters.config_refused == refused + 1


def _mutate(rng: random.Random, datagram: bytes) -> bytes:
    data = bytearray(datagram)
    for _ in range(rng.randrange(1, 4)):
        op = rng.randrange(7)
        i = rng.randrange(len(data) + 1)
        if op == 0 and data:  # flip a bit
            j = rng.randrange(len(data))
            data[j] ^= 1 << rng.randrange(8)
        elif op == 1:  # insert a byte, often a delimiter
            data[i:i] = bytes([rng.choice(b',"\r\n=*-0123456789' + bytes([rng.randrange(256)]))])
        elif op == 2 and data:  # delete a run
            del data[i:i + rng.randrange(1, 8)]
        elif op == 3:  # truncate
            del data[i:]
        elif op == 4:  # a random 32-bit number (a float's bits, a sequence number)
            data[i:i] = str(rng.randrange(-(1 << 31), 1 << 32)).encode()
        elif op == 5:  # duplicate a slice
            data[i:i] = data[rng.randrange(len(data) + 1):][: rng.randrange(1, 40)]
        else:  # grow past the 1024-byte limit now and then
            data += data * rng.randrange(0, 3)
    return bytes(data)


def _seed_corpus(seq: int) -> list[bytes]:
    return [
        at.encode_at(seq, at.Pcmd(at.PCMD_PROGRESSIVE, 0.1, -0.2, 0.0, 0.1)),
        at.encode_at(seq, at.PcmdMag(at.PCMD_PROGRESSIVE, 0.0, 0.1, 0.0, 0.0, 0.5, 0.1)),
        at.encode_at(seq, at.Ref(at.REF_TAKEOFF)) + at.encode_at(seq + 1, at.Pcmd(0)),
        at.encode_at(seq, at.Ref(at.REF_EMERGENCY)),
        at.encode_at(seq, at.Config("general:navdata_demo", "TRUE")),
        at.encode_at(seq, at.Config("control:altitude_max", "2000")),
        at.encode_at(seq, at.Config("video:video_channel", "1")),
        at.encode_at(seq, at.ConfigIds("ad1efdac", "992f7f4f", "510acf97")),
        at.encode_at(seq, at.Ctrl(at.CTRL_ACK)) + at.encode_at(seq + 1, at.Ftrim()),
        b"AT*FTRIM=%d,\rAT*CALIB=%d,0\r" % (seq, seq + 1),
    ]


@pytest.mark.slow
def test_fuzzed_datagrams_never_crash_the_firmware(hovering: Pilot):
    rng = random.Random(2024)
    drone = hovering.drone
    before = dataclasses.replace(drone.counters)
    sent = 3000
    for i in range(sent):
        # sequence numbers mostly rising, some repeated or late
        corpus = _seed_corpus(hovering.next_seq + 2 * i + rng.randrange(-6, 3))
        drone.handle_datagram(_mutate(rng, rng.choice(corpus)))
        if i % 2 == 0:  # the physics keeps running through it
            datagram = drone.tick()
            if datagram is not None:
                decode_navdata(datagram)
        p_B_in_W_m = drone.dynamics.p_B_in_W_m
        assert np.all(np.isfinite(p_B_in_W_m)) and p_B_in_W_m[2] > -0.01  # on or above the floor (within a step)
    counters = drone.counters
    assert counters.datagrams - before.datagrams == sent
    assert counters.malformed - before.malformed > sent // 10
    assert counters.out_of_order - before.out_of_order > 0
    assert counters.absurd - before.absurd > 0

    # a client that starts over flies it normally
    pilot = Pilot(drone)
    drone.wake()
    pilot.send(at.Config("general:navdata_demo", "FALSE"), at.Config("video:video_channel", "0"),
               at.Ctrl(at.CTRL_ACK), at.Pcmd(0), at.Ref(at.REF_LAND))
    pilot.run(3.0)  # whatever it was doing: land (or stay down)
    if drone.dynamics.flight_state == FlightState.EMERGENCY:
        pilot.send(at.Ref(at.REF_EMERGENCY), at.Ref(at.REF_LAND))
    assert pilot.run(0.1)[-1].demo is not None
    pilot.send(at.Ref(at.REF_TAKEOFF))
    pilot.run_until(FlightState.HOVERING, 30.0)
    _assert_flies_normally(pilot)


# ---------------------------------------------------------------------------------------------
# Emergency


def test_emergency_toggles_on_the_rising_edge_only(fresh: Pilot):
    pilot = _woken(fresh)
    d = pilot.drone.dynamics
    for _ in range(10):  # clients repeat REF until navdata shows the new state
        pilot.send(at.Ref(at.REF_EMERGENCY))
        pilot.run(0.03)
    assert d.flight_state == FlightState.EMERGENCY
    navdata = pilot.run(0.01)[-1]
    assert navdata.flags & DroneFlags.EMERGENCY and navdata.flags & DroneFlags.USER_EMERGENCY
    pilot.send(at.Ref(at.REF_TAKEOFF))  # ignored in emergency
    pilot.run(0.1)
    assert d.flight_state == FlightState.EMERGENCY
    pilot.send(at.Ref(at.REF_EMERGENCY))  # a new rising edge: leave the emergency
    pilot.run(0.01)
    assert d.flight_state == FlightState.LANDED
    assert not pilot.run(0.01)[-1].flags & DroneFlags.EMERGENCY


def test_emergency_in_flight_cuts_the_motors(hovering: Pilot):
    d = hovering.drone.dynamics
    hovering.send(at.Ref(at.REF_EMERGENCY))
    hovering.run(0.3)
    assert d.flight_state == FlightState.EMERGENCY
    assert d.v_W_mps[2] < -2.0  # falling: 1 m takes ~0.45 s
    packets = hovering.run(0.5)
    assert d.altitude_m < 0.01
    assert not packets[-1].flags & DroneFlags.FLYING
    assert packets[-1].flags & DroneFlags.EMERGENCY
    hovering.send(at.Ref(at.REF_TAKEOFF))  # the emergency bit is clear now: still no take-off
    hovering.run(0.5)
    assert d.flight_state == FlightState.EMERGENCY and d.altitude_m < 0.01


# ---------------------------------------------------------------------------------------------
# Determinism


def _scripted_flight(seed: int, ticks: int = 520) -> tuple[list[bytes], list[np.ndarray]]:
    pilot = Pilot(SimDrone(Config(), seed=seed))
    pilot.drone.wake()
    pilot.send(at.Config("general:navdata_demo", "FALSE"), at.Config(SIM_TRUTH_CONFIG_KEY, "TRUE"),
               at.Ref(at.REF_TAKEOFF))
    script = {300: at.Pcmd(at.PCMD_PROGRESSIVE, 0.0, 0.0, 0.0, 0.0),  # ignored while taking off
              450: at.Pcmd(at.PCMD_PROGRESSIVE, 0.2, -0.3, 0.1, 0.4)}
    raw, images = [], []
    for tick in range(ticks):
        pilot.send(script.get(tick, at.Comwdg()))
        raw.append(pilot.drone.tick())
        if tick in (0, 449, 519):
            images.append(pilot.drone.render()[2].image)
    return raw, images


@pytest.mark.slow
def test_same_seed_same_commands_same_navdata_and_images():
    raw_a, images_a = _scripted_flight(seed=3)
    raw_b, images_b = _scripted_flight(seed=3)
    assert raw_a == raw_b
    for a, b in zip(images_a, images_b, strict=True):
        np.testing.assert_array_equal(a, b)
    raw_c, _ = _scripted_flight(seed=4, ticks=20)
    assert raw_c != raw_a[:20]  # the seed reaches the sensors


def _lockstep_stream(seed: int) -> list:
    lockstep = Lockstep(SimDrone(Config(), seed=seed))
    lockstep.send(TakeOff())
    return list(lockstep.run(0.4))


@pytest.mark.slow
def test_lockstep_is_repeatable():
    a, b = _lockstep_stream(seed=5), _lockstep_stream(seed=5)
    assert len(a) == len(b) == round(0.4 / TICK_S)
    # The link's CONFIG handshake (full navdata, then the truth option) takes a few keep-alive ticks.
    configured = next(k for k, step in enumerate(a) if step.state is not None and step.state.truth is not None)
    assert configured * TICK_S <= 0.1
    frames = 0
    for sa, sb in zip(a[configured:], b[configured:]):
        assert sa.t_s == sb.t_s
        assert sa.imu is not None and sb.imu is not None
        np.testing.assert_array_equal(sa.imu.accel_mps2, sb.imu.accel_mps2)
        np.testing.assert_array_equal(sa.imu.gyro_rad_s, sb.imu.gyro_rad_s)
        np.testing.assert_array_equal(sa.state.truth.p_B_in_W_m, sb.state.truth.p_B_in_W_m)
        assert (sa.frame is None) == (sb.frame is None)
        if sa.frame is not None:
            frames += 1
            np.testing.assert_array_equal(sa.frame.image, sb.frame.image)
    assert frames >= 11
    assert a[-1].state.truth.p_B_in_W_m[2] > 0.05  # it took off: the stream is not constant


# ---------------------------------------------------------------------------------------------
# Over real sockets


class _Receiver(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.queue: asyncio.Queue[tuple[bytes, tuple]] = asyncio.Queue()

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.queue.put_nowait((data, addr))


async def _latest(receiver: _Receiver, wait_s: float = 0.1) -> Navdata:
    await asyncio.sleep(wait_s)
    data, _ = await asyncio.wait_for(receiver.queue.get(), 1.0)
    while not receiver.queue.empty():
        data, _ = receiver.queue.get_nowait()
    return decode_navdata(data)


@pytest.mark.slow
def test_hostile_udp_traffic_against_a_server():
    async def scenario() -> None:
        server = SimServer(SimDrone(Config()), "127.0.0.1", 0, 0, 0, 0)
        await server.start()
        loop = asyncio.get_running_loop()
        transport, receiver = await loop.create_datagram_endpoint(_Receiver, local_addr=("127.0.0.1", 0))
        at_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # asyncio will not send b""
        try:
            at_addr = ("127.0.0.1", server.ports["at"])
            transport.sendto(WAKE, ("127.0.0.1", server.ports["navdata"]))
            data, addr = await asyncio.wait_for(receiver.queue.get(), 1.0)
            assert addr == ("127.0.0.1", server.ports["navdata"])  # from the navdata port itself
            assert decode_navdata(data).flags & DroneFlags.BOOTSTRAP
            sequencer = at.AtSequencer()

            def send(*commands: at.AtCommand) -> None:
                for datagram in at.pack_datagrams(sequencer.stamp(commands)):
                    at_socket.sendto(datagram, at_addr)

            send(at.Config("general:navdata_demo", "FALSE"), at.Ctrl(at.CTRL_ACK))
            seq = sequencer.next_seq
            hostile = [
                b"",
                b"\x00\xff" * 700,
                at.encode_at(seq, at.Ref(at.REF_TAKEOFF)) * 60,  # > 1024 B: rejected whole
                b"AT*REF=%d,290718208" % seq * 300,  # 6 kB in one datagram
                b"AT*PCMD=%d,1,%d,0,0,0\r" % (seq, NAN_BITS),
                b"AT*ZAP=%d,1\r" % seq,
                at.encode_at(1_000_000, at.Comwdg()) + at.encode_at(3, at.Ref(at.REF_TAKEOFF)),
            ]
            for datagram in hostile:
                at_socket.sendto(datagram, at_addr)
            await asyncio.sleep(0.05)
            counters = server.drone.counters
            assert counters.datagrams == 1 + len(hostile)
            assert (counters.malformed, counters.absurd, counters.out_of_order) == (5, 1, 1)
            navdata = await _latest(receiver)
            assert navdata.demo.ctrl_major == CtrlState.LANDED  # none of the take-offs was obeyed
            assert [type(o) for o in navdata.options] == FULL_OPTIONS

            sequencer.reset()  # a fresh client: seq 1 restarts the count
            send(at.Ref(at.REF_TAKEOFF))
            for _ in range(20):
                send(at.Ref(at.REF_TAKEOFF), at.Pcmd(0))
                await asyncio.sleep(0.03)
            navdata = await _latest(receiver, 0.0)
            assert navdata.demo.ctrl_major == CtrlState.TAKING_OFF
            assert navdata.demo.altitude_m > 0.1
            assert not navdata.flags & DroneFlags.COM_WATCHDOG
        finally:
            at_socket.close()
            transport.close()
            await server.stop()

    asyncio.run(asyncio.wait_for(scenario(), 10.0))


async def _first_packet(reader: asyncio.StreamReader):
    splitter = PaveSplitter()
    while True:
        packets = splitter.feed(await asyncio.wait_for(reader.read(65536), 2.0))
        if packets:
            return packets[0], splitter, packets[1:]


@pytest.mark.slow
def test_each_video_client_starts_on_an_idr():
    async def scenario() -> None:
        server = SimServer(SimDrone(Config()), "127.0.0.1", 0, 0, 0, 0)
        await server.start()
        try:
            port = server.ports["video"]
            reader_a, writer_a = await asyncio.open_connection("127.0.0.1", port)
            first_a, splitter_a, rest_a = await _first_packet(reader_a)
            await asyncio.sleep(0.2)  # mid-GOP for the first client
            reader_b, writer_b = await asyncio.open_connection("127.0.0.1", port)
            first_b, _, _ = await _first_packet(reader_b)
            for packet in (first_a, first_b):
                assert packet.header.header_size == 64
                assert packet.header.frame_type == PaveFrameType.IDR
                assert [t for t, _, _ in annexb_nal_units(packet.payload)][:2] == [NalType.SPS, NalType.PPS]
                (image,) = H264Decoder().decode(packet.payload, packet.header.display_size)
                assert image.shape == (360, 640, 3)
            assert first_b.header.frame_number > first_a.header.frame_number + 3
            # the first client's stream decodes on, frame after frame
            decoder = H264Decoder()
            more = await asyncio.wait_for(reader_a.read(1 << 20), 2.0)
            packets = [first_a, *rest_a, *splitter_a.feed(more)]
            assert len(packets) >= 2
            for packet in packets:
                assert len(decoder.decode(packet.payload, packet.header.display_size)) == 1
            for writer in (writer_a, writer_b):
                writer.close()
        finally:
            await server.stop()

    asyncio.run(asyncio.wait_for(scenario(), 10.0))
