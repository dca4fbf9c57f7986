"""Navdata codec: the real capture, round trips, frames and units, hostile input."""

from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.errors import ProtocolError
from gcs.geometry import euler_zyx_to_quat, quat_to_rotation
from gcs.link.ardrone.navdata import (
    NAVDATA_MAGIC,
    SIM_TRUTH_TAG,
    BadMagicError,
    DemoOption,
    DroneFlags,
    EulerAnglesOption,
    Navdata,
    NavdataError,
    OpaqueOption,
    OptionBlocks,
    OptionOverrunError,
    OptionSizeError,
    SimTruthOption,
    TimeOption,
    TrailingDataError,
    TruncatedNavdataError,
    decode_navdata,
    encode_navdata,
    encode_option,
    flight_state,
    split_navdata,
    state_dict,
    to_drone_state,
    to_imu_sample,
)
from gcs.messages import FlightState, SimTruth

# A bootstrap packet from Parrot's forum: header + checksum only.
BOOTSTRAP = bytes.fromhex("88776655100c804f0100000000000000ffff0800a6020000")
MILLIDEG = math.pi / 180_000


@pytest.fixture(scope="module")
def capture(ardrone_captures) -> bytes:
    return ardrone_captures["navdata.bin"].read_bytes()


def _opaque(navdata: Navdata, name: str) -> bytes:
    (option,) = [o for o in navdata.options if isinstance(o, OpaqueOption) and o.name == name]
    return option.payload


def _packet(*blocks: bytes, magic: int = NAVDATA_MAGIC) -> bytes:
    """A packet with a correct checksum, assembled by hand (independently of the encoder)."""
    body = struct.pack("<IIII", magic, 0x4F8000D0, 7, 1) + b"".join(blocks)
    return body + struct.pack("<HHI", 0xFFFF, 8, sum(body) & 0xFFFFFFFF)


# --------------------------------------------------------------------------------------------
# The real capture


def test_capture_header_and_checksum(capture):
    navdata = decode_navdata(capture)
    assert len(capture) == 2120
    assert navdata.state == 0x4F8000D0
    assert navdata.sequence == 300711
    assert navdata.vision_flag == 1
    assert navdata.checksum == 46179 and navdata.checksum_ok
    assert navdata.option_names[:6] == [
        "demo", "time", "raw_measures", "phys_measures", "gyros_offsets", "euler_angles",
    ]
    assert len(navdata.options) == 28 and navdata.option_names[-1] == "gps"
    assert len(_opaque(navdata, "gps")) == 216 - 4  # firmware 2.4.1 size, kept, not an error


def test_capture_state_bits(capture):
    state = state_dict(decode_navdata(capture).state)
    on = {name for name, value in state.items() if value}
    assert len(state) == 32
    assert on == {
        "altitude_control", "command_ack", "camera_ready", "pic_version_ok", "at_codec_thread",
        "navdata_thread", "video_thread", "acquisition_thread", "com_watchdog",
    }  # bits 4, 6, 7, 23-27, 30
    assert list(state)[0] == "flying" and list(state)[-1] == "emergency"


def test_capture_demo(capture):
    demo = decode_navdata(capture).demo
    assert (demo.ctrl_major, demo.ctrl_minor, demo.ctrl_name) == (2, 0, "landed")
    assert demo.battery_percent == 50
    assert math.degrees(demo.pitch_rad) == pytest.approx(2.974, abs=1e-9)
    assert math.degrees(demo.roll_rad) == pytest.approx(0.55, abs=1e-9)
    assert math.degrees(demo.yaw_rad) == pytest.approx(1.933, abs=1e-9)
    assert demo.altitude_m == 0.0
    assert demo.velocity_mps == pytest.approx((0.0585307739675045e-3, -0.8817979097366333e-3, 0.0))


def test_capture_time_raw_phys_euler_altitude(capture):
    navdata = decode_navdata(capture)
    assert navdata.time.t_s == pytest.approx(362.979125, abs=1e-9)
    raw = navdata.raw_measures
    assert raw.accs_lsb == (2040, 2036, 2528)
    assert raw.gyros_lsb == (-23, 15, 0)
    assert raw.vbat_v == pytest.approx(11.686)
    phys = navdata.phys_measures
    assert phys.accs_temp == pytest.approx(45.3093, abs=1e-4)
    assert phys.gyro_temp == 55738
    g = 9.80665e-3
    assert phys.accs_mps2 == pytest.approx((80.2971 * g, -33.3186 * g, -942.5283 * g), abs=1e-5)
    deg = math.pi / 180
    assert phys.gyros_rad_s == pytest.approx((-0.112365 * deg, 0.068721 * deg, 0.062010 * deg), abs=1e-8)
    euler = navdata.euler_angles
    assert (euler.theta_a_rad, euler.phi_a_rad) == pytest.approx((4866 * MILLIDEG, 2024 * MILLIDEG))
    altitude = navdata.altitude
    assert altitude.vision_m == altitude.raw_m == pytest.approx(0.243)


def test_capture_opaque_options_are_split_at_their_boundaries(capture):
    navdata = decode_navdata(capture)
    assert struct.unpack("<i", _opaque(navdata, "watchdog")) == (4822,)
    assert struct.unpack_from("<ihii", _opaque(navdata, "pressure_raw"))[3] == 101586
    latitude, longitude = struct.unpack_from("<dd", _opaque(navdata, "gps"))
    assert (latitude, longitude) == pytest.approx((34.0905016, -118.2766877))


def test_capture_reencodes_byte_exact(capture):
    navdata = decode_navdata(capture)
    assert encode_navdata(navdata) == capture
    # also through eagerly decoded option objects, not just the lazy view of the bytes
    eager = Navdata(navdata.state, navdata.sequence, navdata.vision_flag, tuple(navdata.options))
    assert encode_navdata(eager) == capture
    assert eager == navdata and hash(eager) == hash(navdata)


def test_bootstrap_packet():
    navdata = decode_navdata(BOOTSTRAP)
    assert navdata.checksum_ok and navdata.options == ()
    assert navdata.flags & DroneFlags.BOOTSTRAP and navdata.flags & DroneFlags.NAVDATA_DEMO
    assert encode_navdata(navdata) == BOOTSTRAP
    state = to_drone_state(navdata, 1.0)
    assert state.flight_state is FlightState.UNKNOWN and math.isnan(state.battery_percent)
    assert to_imu_sample(navdata, 1.0) is None


def test_alternative_magic_is_accepted_and_kept():
    packet = _packet(struct.pack("<HHI", 17, 8, 4822), magic=0x55667789)
    navdata = decode_navdata(packet)
    assert navdata.magic == 0x55667789 and navdata.checksum_ok
    assert encode_navdata(navdata) == packet


def test_option_blocks_behave_like_a_tuple(capture):
    options = decode_navdata(capture).options
    assert isinstance(options, OptionBlocks)
    eager = tuple(options)
    assert options == eager and eager == options and hash(options) == hash(eager)
    assert options[0] == eager[0] and options[-1] == eager[-1] and options[1:3] == eager[1:3]
    assert "demo" in repr(options)


# --------------------------------------------------------------------------------------------
# To the station's frames


def test_drone_state_uses_flu_signs(capture):
    navdata = decode_navdata(capture)
    demo = navdata.demo
    state = to_drone_state(navdata, 362.979125)
    assert state.flight_state is FlightState.LANDED
    assert state.battery_percent == 50.0
    assert state.roll_rad == demo.roll_rad
    assert (state.pitch_rad, state.yaw_rad) == (-demo.pitch_rad, -demo.yaw_rad)
    vx, vy, vz = demo.velocity_mps
    np.testing.assert_array_equal(state.velocity_mps, [vx, -vy, -vz])
    assert state.flags == 0x4F8000D0 and state.truth is None


def test_imu_sample_reads_plus_g_at_rest(capture):
    sample = to_imu_sample(decode_navdata(capture), 2.0)
    assert sample.t_s == 2.0
    assert 9.0 < sample.accel_mps2[2] < 10.0  # +z up: the specific force at rest
    phys = decode_navdata(capture).phys_measures
    np.testing.assert_array_equal(sample.gyro_rad_s, np.array(phys.gyros_rad_s) * [1, -1, -1])


def test_accelerometer_agrees_with_the_flu_attitude(capture):
    """The drone's accelerometer angles, converted to FLU, predict its FLU specific force.

    This checks the signs end to end on real data: roll = φ and pitch = −θ, so the specific force
    ``R_WBᵀ (0, 0, g)`` must point where the accelerometer (converted to FLU) points.
    """
    navdata = decode_navdata(capture)
    euler = navdata.euler_angles
    q_WB = euler_zyx_to_quat(euler.phi_a_rad, -euler.theta_a_rad, 0.0)
    predicted = quat_to_rotation(q_WB).T @ np.array([0.0, 0.0, 1.0])
    measured = to_imu_sample(navdata, 0.0).accel_mps2
    measured = measured / np.linalg.norm(measured)
    assert np.degrees(np.arccos(np.clip(predicted @ measured, -1, 1))) < 0.1
    assert np.sign(predicted[:2]).tolist() == np.sign(measured[:2]).tolist() == [1.0, 1.0]


@pytest.mark.parametrize(
    ("major", "state", "expected"),
    [
        (1, 0, FlightState.INIT), (2, 0, FlightState.LANDED), (3, 0, FlightState.FLYING),
        (4, 0, FlightState.HOVERING), (6, 0, FlightState.TAKING_OFF), (8, 0, FlightState.LANDING),
        (7, 0, FlightState.FLYING), (9, 0, FlightState.FLYING), (0, 0, FlightState.UNKNOWN),
        (5, 0, FlightState.UNKNOWN), (42, 0, FlightState.UNKNOWN),
        (3, DroneFlags.EMERGENCY, FlightState.EMERGENCY),
    ],
)
def test_flight_state(major, state, expected):
    demo = DemoOption(major << 16, 80, 0.0, 0.0, 0.0, 1.0, (0.0, 0.0, 0.0))
    assert flight_state(Navdata(int(state), 1, 0, (demo,))) is expected


def test_sim_truth_travels_in_its_option():
    truth = SimTruth(12.5, np.array([1.0, -2.0, 0.5]), np.array([0.5, 0.5, 0.5, 0.5]),
                     np.array([0.1, 0.0, -0.1]), math.nan, True)
    packet = encode_navdata(Navdata(0, 9, 0, (TimeOption(1.5), SimTruthOption.from_message(truth))))
    navdata = decode_navdata(packet)
    assert navdata.option_names == ["time", "sim_truth"]
    assert struct.unpack_from("<H", packet, 16 + 8)[0] == SIM_TRUTH_TAG
    got = to_drone_state(navdata, 1.5).truth
    assert got.t_s == 12.5 and got.collided and math.isnan(got.laser_range_m)
    for name in ("p_B_in_W_m", "q_WB", "v_B_in_W_mps"):
        np.testing.assert_array_equal(getattr(got, name), getattr(truth, name))


# --------------------------------------------------------------------------------------------
# Round trips (hypothesis). Wire values are drawn per the SDK 2.0 option layouts, packed here
# with formats written out independently of the codec.

f32 = st.floats(width=32, allow_nan=False)
u16, i16 = st.integers(0, 0xFFFF), st.integers(-(1 << 15), (1 << 15) - 1)
u32, i32 = st.integers(0, 0xFFFFFFFF), st.integers(-(1 << 31), (1 << 31) - 1)
f64 = st.floats(allow_nan=False)

legacy = st.binary(min_size=104, max_size=104)
time_fields = st.builds(lambda s, us: s << 21 | us, st.integers(0, 2047), st.integers(0, 999_999))
LAYOUTS = {  # tag: (format after the option header, field strategies)
    0: ("<IIfffifffI104s", [u32, u32] + [f32] * 3 + [i32] + [f32] * 3 + [u32, legacy]),
    1: ("<I", [time_fields]),
    2: ("<3H3h2hI8HHIih", [u16] * 3 + [i16] * 5 + [u32] + [u16] * 9 + [u32, i32, i16]),
    3: ("<fH3f3f3I", [f32, u16] + [f32] * 6 + [u32] * 3),
    5: ("<ff", [f32, f32]),
    10: ("<ifiiff3fI2fI", [i32, f32, i32, i32, f32, f32, f32, f32, f32, u32, f32, f32, u32]),
    SIM_TRUTH_TAG: ("<d3d4d3ddI", [f64] * 11 + [st.floats(), st.integers(0, 1)]),
}


@st.composite
def typed_blocks(draw, tag=None) -> bytes:
    tag = draw(st.sampled_from(sorted(LAYOUTS))) if tag is None else tag
    fmt, fields = LAYOUTS[tag]
    payload = struct.pack(fmt, *(draw(field) for field in fields))
    return struct.pack("<HH", tag, 4 + len(payload)) + payload


OPAQUE_TAGS = st.integers(0, 0xFFFE).filter(lambda t: t not in LAYOUTS)
opaque_options = st.builds(OpaqueOption, OPAQUE_TAGS, st.binary(max_size=300))


@pytest.mark.parametrize("tag", sorted(LAYOUTS))
@given(data=st.data())
@settings(max_examples=150, deadline=None)
def test_typed_option_round_trips(tag, data):
    block = data.draw(typed_blocks(tag))
    (option,) = decode_navdata(_packet(block)).options
    assert type(option).TAG == tag
    assert encode_option(option) == block  # decode → encode is byte exact
    (again,) = decode_navdata(_packet(encode_option(option))).options
    if tag != SIM_TRUTH_TAG:  # NaN laser range: compare the bytes instead
        assert again == option  # encode → decode gives the same values


@given(st.lists(st.one_of(typed_blocks(), opaque_options.map(encode_option)), max_size=12),
       u32, u32, u32)
@settings(max_examples=200, deadline=None)
def test_packet_round_trips(blocks, state, sequence, vision_flag):
    body = struct.pack("<IIII", NAVDATA_MAGIC, state, sequence, vision_flag) + b"".join(blocks)
    packet = body + struct.pack("<HHI", 0xFFFF, 8, sum(body) & 0xFFFFFFFF)
    navdata = decode_navdata(packet)
    assert (navdata.state, navdata.sequence, navdata.vision_flag) == (state, sequence, vision_flag)
    assert navdata.checksum_ok and len(navdata.options) == len(blocks)
    assert encode_navdata(navdata) == packet
    assert encode_navdata(Navdata(state, sequence, vision_flag, tuple(navdata.options))) == packet


@given(
    st.builds(
        DemoOption, u32, u32, st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi),
        st.floats(-math.pi, math.pi), st.integers(-10**6, 10**6).map(lambda mm: mm / 1000),
        st.tuples(f32, f32, f32).map(lambda v: tuple(x / 1000 for x in v)),
    ),
    st.builds(TimeOption, st.integers(0, 2047 * 10**6 + 999_999).map(lambda us: us / 1e6)),
)
@settings(max_examples=200, deadline=None)
def test_si_values_survive_encoding(demo, time):
    """Options built from SI values come back within the wire's float32/µs resolution."""
    got = decode_navdata(encode_navdata(Navdata(0, 1, 0, (demo, time))))
    assert got.time.t_s == pytest.approx(time.t_s, abs=1e-6)
    for name in ("pitch_rad", "roll_rad", "yaw_rad"):
        assert getattr(got.demo, name) == pytest.approx(getattr(demo, name), rel=1e-6, abs=1e-9)
    assert got.demo.altitude_m == demo.altitude_m and got.demo.velocity_mps == demo.velocity_mps


def test_time_option_normalises_a_microsecond_overflow():
    # 21 bits hold up to 2097151 µs; the drone never sends ≥ 10⁶, the encoder carries it.
    (time,) = decode_navdata(_packet(struct.pack("<HHI", 1, 8, 5 << 21 | 1_500_000))).options
    assert time.t_s == pytest.approx(6.5)
    assert encode_option(time) == struct.pack("<HHI", 1, 8, 6 << 21 | 500_000)


@pytest.mark.parametrize(
    "option",
    [TimeOption(2048.0), TimeOption(-1.0), DemoOption(-1, 0, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0)),
     DemoOption(0, 0, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), legacy=b"short"),
     EulerAnglesOption(1e300, 0.0), OpaqueOption(0xFFFF, b""), OpaqueOption(30, bytes(70_000))],
)
def test_unencodable_values_raise_protocol_error(option):
    with pytest.raises(ProtocolError):
        encode_navdata(Navdata(0, 1, 0, (option,)))


# --------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    ("length", "error"),
    [(0, TruncatedNavdataError), (3, TruncatedNavdataError), (15, TruncatedNavdataError),
     (16, TruncatedNavdataError), (19, TruncatedNavdataError), (100, OptionOverrunError),
     (2119, OptionOverrunError)],
)
def test_truncated_packets(capture, length, error):
    with pytest.raises(error):
        decode_navdata(capture[:length])


def test_packet_ending_without_checksum(capture):
    with pytest.raises(TruncatedNavdataError, match="without a checksum"):
        decode_navdata(capture[:16] + capture[16 : 16 + 148])  # ends cleanly after demo


def test_wrong_magic(capture):
    with pytest.raises(BadMagicError, match="0x55667787"):
        decode_navdata(struct.pack("<I", 0x55667787) + capture[4:])


def test_bad_checksum_still_decodes(capture):
    corrupt = bytearray(capture)
    corrupt[40] ^= 0x01  # inside demo
    navdata = decode_navdata(bytes(corrupt))
    assert not navdata.checksum_ok and navdata.checksum == 46179
    assert navdata.demo is not None
    assert encode_navdata(navdata)[-4:] != capture[-4:]  # the encoder computes a fresh checksum


@pytest.mark.parametrize("size", [0, 1, 3])
def test_option_size_below_four(size):
    with pytest.raises(OptionSizeError, match=f"size {size} < 4"):
        decode_navdata(_packet(struct.pack("<HH", 17, size) + bytes(8)))


def test_option_overrunning_the_packet():
    with pytest.raises(OptionOverrunError):
        decode_navdata(_packet(struct.pack("<HH", 17, 0xFFFF) + bytes(4)))


def test_typed_option_of_the_wrong_size():
    with pytest.raises(OptionSizeError, match="demo has size 12, its layout has 148"):
        decode_navdata(_packet(struct.pack("<HH", 0, 12) + bytes(8)))


def test_checksum_option_of_the_wrong_size(capture):
    with pytest.raises(OptionSizeError, match="checksum"):
        decode_navdata(capture[:-6] + struct.pack("<H", 12) + capture[-4:] + bytes(4))


def test_bytes_after_the_checksum(capture):
    with pytest.raises(TrailingDataError, match="3 bytes"):
        decode_navdata(capture + b"abc")


def test_split_resynchronises_on_garbage(capture):
    bad_checksum = bytearray(capture)
    bad_checksum[100] ^= 0xFF
    stream = b"junk" + capture + capture[:500] + bytes(bad_checksum) + BOOTSTRAP + capture[:10]
    chunks = list(split_navdata(stream))
    kinds = [(chunk.offset, len(chunk.data), type(chunk.error).__name__) for chunk in chunks]
    assert kinds == [
        (0, 4, "BadMagicError"),
        (4, 2120, "NoneType"),
        # the cut packet's last option reaches into the next packet, whose bytes then read as
        # option headers until one is impossible; framing resumes at the next magic
        (2124, 500, type(chunks[2].error).__name__),
        (2624, 2120, "NoneType"),
        (4744, 24, "NoneType"),
        (4768, 10, "TruncatedNavdataError"),
    ]
    assert isinstance(chunks[2].error, NavdataError)
    assert not decode_navdata(chunks[3].data).checksum_ok
    assert b"".join(chunk.data for chunk in chunks) == stream


def _mutations(packets: list[bytes], count: int, seed: int):
    rng = random.Random(seed)
    for _ in range(count):
        data = bytearray(rng.choice(packets))
        for _ in range(rng.randint(1, 4)):
            kind = rng.randrange(5)
            at = rng.randrange(len(data) + 1)
            if kind == 0 and data:  # bit flip
                data[at % len(data)] ^= 1 << rng.randrange(8)
            elif kind == 1:  # truncation
                del data[at:]
            elif kind == 2:  # insertion
                data[at:at] = rng.randbytes(rng.randint(1, 16))
            elif kind == 3 and len(data) > 20:  # an option's size field set to 0, tiny or huge
                offset = rng.randrange(16, len(data) - 3)
                size = rng.choice([0, 1, 3, 4, 0xFFFF, rng.randrange(0x10000)])
                data[offset : offset + 2] = struct.pack("<H", size)
            elif kind == 4:  # deletion
                del data[at : at + rng.randint(1, 16)]
        yield bytes(data)


def test_fuzz_only_protocol_errors_escape(capture):
    sim = encode_navdata(Navdata(0, 3, 0, (TimeOption(1.0), SimTruthOption(
        1.0, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2.0, False))))
    decoded = errors = 0
    for data in _mutations([capture, BOOTSTRAP, sim], 12_000, seed=20121):
        try:
            navdata = decode_navdata(data)
        except ProtocolError:
            errors += 1
            continue
        decoded += 1
        tuple(navdata.options)  # reading the options of a packet that decoded never fails
        to_drone_state(navdata, 0.0)
        to_imu_sample(navdata, 0.0)
    assert decoded > 1000 and errors > 1000
    chunks = list(split_navdata(b"".join(_mutations([capture, BOOTSTRAP], 300, seed=7))))
    assert sum(chunk.error is None for chunk in chunks) > 0
