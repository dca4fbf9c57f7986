"""The sans-IO AR.Drone decoder and commander: bytes and times in, messages out; hostile input."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.link.ardrone import at
from gcs.link.ardrone.commander import CONFIG_ACK_TIMEOUT_S, ArDroneCommander, session_configs
from gcs.link.ardrone.decoder import ArDroneDecoder
from gcs.link.ardrone.navdata import (
    SIM_TRUTH_CONFIG_KEY,
    DemoOption,
    DroneFlags,
    Navdata,
    PhysMeasuresOption,
    TimeOption,
    encode_navdata,
)
from gcs.link.ardrone.pave import decode_pave_header, encode_pave, h264_pave_header
from gcs.config import Config
from gcs.link.video import H264Encoder
from gcs.messages import Emergency, FlatTrim, Hover, Land, Move, SelectCamera, TakeOff
from gcs.sim.firmware import VideoEncoder


def _navdata(sequence: int, t_s: float | None = 10.0, state: int = 0) -> bytes:
    options = [DemoOption(2 << 16, 80, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0))]
    if t_s is not None:
        options.append(TimeOption(t_s))
        options.append(PhysMeasuresOption(35.0, 0, (0.0, 0.0, -9.81), (0.01, 0.0, 0.0)))
    return encode_navdata(Navdata(state, sequence, 0, tuple(options)))


def _video(frames: int, t0_s: float) -> list[bytes]:
    """PaVE packets of ``frames`` encoded frames, timed from ``t0_s`` at 30 fps."""
    encoder = H264Encoder(640, 368, 30.0, gop=15)
    image = np.zeros((360, 640, 3), np.uint8)
    packets = []
    for k in range(frames):
        image[:, :, 1] = (k * 7) % 255
        for payload in encoder.encode(image, keyframe=k == 0):
            header = h264_pave_header(payload, frame_number=k, timestamp_ms=round((t0_s + k / 30) * 1000),
                                      display_size=(640, 360), stream_position=0)
            packets.append(encode_pave(header, payload))
    return packets


# --------------------------------------------------------------------------------------------
# Navdata


def test_navdata_gives_a_state_and_an_imu_sample_on_the_drones_clock():
    decoder = ArDroneDecoder()
    got = decoder.navdata(_navdata(1, t_s=10.5), received_s=1000.0)
    assert got is not None and not got.resumed
    assert got.state.t_s == pytest.approx(10.5) and got.imu.t_s == got.state.t_s
    np.testing.assert_allclose(got.imu.accel_mps2, [0.0, 0.0, 9.81], atol=1e-5)  # FRD z down → FLU up
    assert decoder.state is got.state
    health = decoder.navdata_health(1000.5)
    assert (health.packets, health.drops, health.age_s) == (1, 0, pytest.approx(0.5))


def test_demo_navdata_is_timed_by_the_receive_clock():
    decoder = ArDroneDecoder(full_navdata=False)
    got = decoder.navdata(_navdata(1, t_s=None), received_s=1234.5)
    assert got.state.t_s == 1234.5 and got.imu is None


def test_the_time_option_is_unwrapped():
    decoder = ArDroneDecoder()
    a = decoder.navdata(_navdata(1, t_s=2047.9), 0.0)
    b = decoder.navdata(_navdata(2, t_s=0.1), 0.2)
    assert b.state.t_s - a.state.t_s == pytest.approx(0.2, abs=1e-5)


@pytest.mark.parametrize("datagram", [
    b"", b"\x00", b"\x88\x77\x66\x55", _navdata(1)[:-3], _navdata(1)[:30], bytes(range(256)) * 200,
])
def test_malformed_navdata_is_dropped_and_counted(datagram):
    decoder = ArDroneDecoder()
    assert decoder.navdata(datagram, 0.0) is None
    assert decoder.navdata_health(0.0).drops == 1
    assert decoder.navdata(_navdata(1), 0.0) is not None  # and the next good one is taken


def test_a_bad_checksum_is_counted_apart():
    data = bytearray(_navdata(1))
    data[-1] ^= 0xFF
    decoder = ArDroneDecoder()
    assert decoder.navdata(bytes(data), 0.0) is None
    assert decoder.checksum_failures == 1 and decoder.navdata_health(0.0).drops == 1


def test_old_and_repeated_sequences_are_dropped_until_a_silence():
    decoder = ArDroneDecoder()
    assert decoder.navdata(_navdata(5), 0.0) is not None
    assert decoder.navdata(_navdata(5), 0.0) is None  # repeated
    assert decoder.navdata(_navdata(3), 0.0) is None  # reordered
    decoder.navdata_silent()  # the link heard nothing for a while: a rebooted drone counts from 1
    got = decoder.navdata(_navdata(1), 1.0)
    assert got is not None and got.resumed
    assert decoder.navdata_health(1.0).drops == 2


def test_skipped_sequences_are_counted_lost_and_silences_as_gaps():
    decoder = ArDroneDecoder()
    for sequence, received_s in ((1, 0.0), (2, 0.005), (5, 0.02), (6, 0.2), (7, 0.205)):
        decoder.navdata(_navdata(sequence, t_s=10.0 + received_s), received_s)
    assert decoder.navdata_lost == 2  # 3 and 4
    assert decoder.navdata_gaps == 1 and decoder.navdata_longest_gap_s == pytest.approx(0.18)


def test_a_drone_whose_clock_started_again_after_a_silence_goes_on_in_time():
    """A reboot: after the silence its sequence starts at 1 and its clock near 0; the IMU samples and
    frames go on from the last time by the silence, never back (an integrator would drop them)."""
    decoder = ArDroneDecoder()
    before = decoder.navdata(_navdata(100, t_s=500.0), received_s=1000.0)
    decoder.navdata_silent()
    bootstrap = decoder.navdata(_navdata(1, t_s=None), received_s=1003.0)  # no time option yet
    assert bootstrap is not None and bootstrap.imu is None
    after = decoder.navdata(_navdata(2, t_s=0.5), received_s=1003.5)
    assert decoder.clock_restarts == 1
    assert after.imu.t_s == pytest.approx(before.imu.t_s + 3.5)
    later = decoder.navdata(_navdata(3, t_s=0.505), received_s=1003.505)
    assert later.imu.t_s == pytest.approx(after.imu.t_s + 0.005)
    frames = [f for p in _video(2, t0_s=0.49) for f in decoder.video(p, 1003.51)]  # its video clock restarted too
    assert frames and frames[0].t_s == pytest.approx(503.49, abs=1e-3)
    # A silence without a reboot (the clock went on) changes nothing.
    decoder.navdata_silent()
    again = decoder.navdata(_navdata(1, t_s=2.0), received_s=1005.0)
    assert decoder.clock_restarts == 1 and again.imu.t_s == pytest.approx(505.0)


def test_frames_of_a_rebooted_drone_wait_for_its_navdata_time():
    """A reboot: the drone's video is back before its navdata is woken. Its PaVE clock restarted
    near 0 and no navdata has said so yet: stamped through the old clock maps these frames fell
    500 s in the past, and the EKF, fed them beside the IMU, lost its way and re-initialised on
    them. They are dropped and counted until the navdata's time arrives."""
    decoder = ArDroneDecoder()
    decoder.navdata(_navdata(100, t_s=500.0), received_s=1000.0)
    decoder.navdata_silent()
    decoder.new_video_stream()
    packets = _video(4, t0_s=0.4)
    early = [f for p in packets[:2] for f in decoder.video(p, 1001.2)]
    assert early == [] and decoder.video_health(1001.2).drops == 2
    decoder.navdata(_navdata(1, t_s=None), received_s=1001.3)  # bootstrap: no time option yet
    assert [f for f in decoder.video(packets[2], 1001.35)] == []
    decoder.navdata(_navdata(2, t_s=0.5), received_s=1001.4)
    frames = decoder.video(packets[3], 1001.45)
    assert len(frames) == 1 and frames[0].t_s == pytest.approx(500.0 + 1.4 - 0.5 + 0.4 + 3 / 30, abs=1e-3)


def test_foreign_datagrams_add_to_the_drops():
    decoder = ArDroneDecoder()
    assert decoder.navdata_health(0.0, foreign_drops=3).drops == 3


# --------------------------------------------------------------------------------------------
# Video


def test_frames_wait_for_the_navdata_clock_then_share_it():
    decoder = ArDroneDecoder()
    packets = _video(4, t0_s=10.0)
    early = decoder.video(packets[0], 5.0)
    assert early == []  # no navdata time yet: the frame is dropped, not mistimed
    assert decoder.video_health(5.0).drops == 1
    decoder.navdata(_navdata(1, t_s=10.03), 5.0)
    frames = [f for p in packets[1:] for f in decoder.video(p, 5.1, camera="bottom")]
    assert [f.frame_number for f in frames] == [1, 2, 3]
    assert frames[0].t_s == pytest.approx(10.0 + 1 / 30, abs=1e-3)  # one clock: kept as it is
    assert frames[0].image.shape == (360, 640, 3) and frames[0].camera == "bottom"
    assert frames[0].received_s == 5.1


def test_video_on_another_clock_is_mapped_onto_the_navdata_clock():
    decoder = ArDroneDecoder()
    decoder.navdata(_navdata(1, t_s=100.0), received_s=1000.0)  # navdata clock = receive − 900
    frames = [f for p in _video(2, t0_s=500.0) for f in decoder.video(p, 1000.0)]  # PaVE = receive − 500
    assert frames and frames[0].t_s == pytest.approx(100.0, abs=1e-3)


def test_garbage_and_cut_video_is_counted_and_the_stream_recovers():
    decoder = ArDroneDecoder()
    decoder.navdata(_navdata(1, t_s=10.0), 0.0)
    packets = _video(3, t0_s=10.0)
    assert decoder.video(b"\xde\xad" * 5000 + packets[0][:100], 0.0) == []
    decoder.new_video_stream()  # the connection was cut mid-packet
    frames = [f for p in packets for f in decoder.video(p, 0.1)]
    assert len(frames) == 3
    huge = bytearray(packets[1])
    huge[8:12] = (1 << 30).to_bytes(4, "little")  # payload_size of a gigabyte
    assert decoder.video(bytes(huge), 0.2) == []
    assert decoder.video_health(0.2).drops >= 1


# --------------------------------------------------------------------------------------------
# Commands


def _commands(datagrams: list[bytes]) -> list:
    return [c.command for d in datagrams for c in at.decode_datagram(d).commands]


def test_every_tick_repeats_ref_and_the_sticks():
    commander = ArDroneCommander([])
    commander.send(TakeOff(), None)
    commander.send(Move(pitch=0.5), None)
    for _ in range(2):
        ref, pcmd = _commands(commander.tick(0.0, DroneFlags(0), listening=True))
        assert ref.takeoff and not ref.emergency
        assert pcmd.flag & at.PCMD_PROGRESSIVE and pcmd.pitch == pytest.approx(-0.5)
    commander.send(Hover(), None)
    _, pcmd = _commands(commander.tick(0.0, DroneFlags(0), listening=True))
    assert pcmd.flag == 0


def test_emergency_and_land_are_urgent_and_the_toggle_stops_once_seen():
    commander = ArDroneCommander([])
    commander.send(TakeOff(), None)
    assert commander.send(Land(), None) and commander.send(Emergency(), None)
    assert not commander.send(Move(), None) and not commander.send(FlatTrim(), None)
    urgent = _commands(commander.tick(0.0, DroneFlags(0), listening=True, urgent=True))
    assert len(urgent) == 2 and urgent[0].emergency and not urgent[0].takeoff
    (ref, _) = _commands(commander.tick(0.0, DroneFlags.EMERGENCY, listening=True))[:2]
    assert not ref.emergency  # the drone shows it: a repeated toggle would undo it
    commander.send(TakeOff(), DroneFlags.EMERGENCY)  # take off again: first leave the emergency
    ref = _commands(commander.tick(0.0, DroneFlags.EMERGENCY, listening=True))[0]
    assert ref.emergency and not ref.takeoff
    ref = _commands(commander.tick(0.0, DroneFlags(0), listening=True))[0]
    assert ref.takeoff and not ref.emergency


def test_configs_wait_for_the_ack_and_its_clearing():
    commander = ArDroneCommander(session_configs(full_navdata=True, sim_truth=True))
    first = _commands(commander.tick(0.0, DroneFlags(0), listening=True))
    assert first[2] == at.Config("general:navdata_demo", "FALSE")
    assert len(_commands(commander.tick(0.1, DroneFlags(0), listening=True))) == 2  # waiting for the ack
    assert _commands(commander.tick(0.2, DroneFlags.COMMAND_ACK, listening=True))[2] == at.Ctrl(at.CTRL_ACK)
    assert len(_commands(commander.tick(0.3, DroneFlags.COMMAND_ACK, listening=True))) == 2  # not cleared yet
    second = _commands(commander.tick(0.4, DroneFlags(0), listening=True))
    assert second[2] == at.Config(SIM_TRUTH_CONFIG_KEY, "TRUE")


def test_a_config_nobody_acknowledges_is_given_up_and_nothing_goes_to_a_silent_drone():
    commander = ArDroneCommander([])
    commander.send(SelectCamera("bottom"), None)
    assert len(_commands(commander.tick(0.0, None, listening=False))) == 2  # nobody listening
    assert _commands(commander.tick(0.0, DroneFlags(0), listening=True))[2] == at.Config("video:video_channel", "1")
    late = _commands(commander.tick(CONFIG_ACK_TIMEOUT_S + 0.1, DroneFlags(0), listening=True))
    assert late[2] == at.Ctrl(at.CTRL_ACK)
    assert commander.camera == "bottom"


def test_reconfigure_queues_the_session_again_once():
    commander = ArDroneCommander(session_configs(full_navdata=True, sim_truth=False))
    commander.reconfigure()
    commander.reconfigure()
    sent = []
    flags = [DroneFlags(0), DroneFlags.COMMAND_ACK, DroneFlags(0)] * 3
    for k, f in enumerate(flags):
        sent += [c for c in _commands(commander.tick(0.1 * k, f, listening=True)) if isinstance(c, at.Config)]
    assert sent == [at.Config("general:navdata_demo", "FALSE")]  # queued once: it was already waiting


def test_the_watchdog_bit_is_answered_and_bad_commands_raise():
    commander = ArDroneCommander([])
    assert isinstance(_commands(commander.tick(0.0, DroneFlags.COM_WATCHDOG, listening=True))[-1], at.Comwdg)
    with pytest.raises(TypeError):
        commander.send("take off", None)
    with pytest.raises(at.AtArgumentError):
        commander.send(Move(roll=float("nan")), None)


def _drone_stream(frames: int, t0_s: float = 10.0) -> list[bytes]:
    """PaVE packets as the simulated drone sends them (with its stream byte count), an IDR every
    15 frames, of a picture that changes from frame to frame."""
    encoder = VideoEncoder(Config())
    ramp = np.tile(np.arange(640, dtype=np.uint8), (360, 1))
    packets = []
    for k in range(frames):
        image = np.dstack([np.roll(ramp, 3 * k, axis=1)] * 3)
        packets += [data for data, _ in encoder.encode(t0_s + k / 30, k, image)]
    return packets


def _decoded_numbers(packets: list[bytes]) -> tuple[list[int], ArDroneDecoder]:
    decoder = ArDroneDecoder()
    decoder.navdata(_navdata(1, t_s=10.0), 0.0)
    return [f.frame_number for p in packets for f in decoder.video(p, 0.0)], decoder


def test_a_frame_lost_before_the_station_breaks_the_stream_until_the_next_idr():
    """The drone's byte count says a frame never came: the P-frames after it are predicted from a
    picture the station never had, so they are skipped and counted up to the next IDR (FFmpeg
    would hand them on smeared, without an error); from the IDR on, every frame comes."""
    packets = _drone_stream(32)
    numbers, _ = _decoded_numbers(packets)
    assert numbers == list(range(32))
    del packets[5]
    numbers, decoder = _decoded_numbers(packets)
    assert numbers == [0, 1, 2, 3, 4, *range(15, 32)]
    assert decoder.video_health(0.0).drops == 9  # frames 6–14


def _with_position(packet: bytes, position: int) -> bytes:
    forged = bytearray(packet)
    forged[32:36] = (position & 0xFFFFFFFF).to_bytes(4, "little")
    forged[36:40] = (position >> 32).to_bytes(4, "little")
    return bytes(forged)


def test_a_stream_count_that_starts_again_is_no_loss_and_one_that_jumps_is_one():
    """A byte count that starts again from 0 (a drone that restarted its stream) loses nothing; a
    packet whose count jumps far ahead is one loss, and the stream is back at the next IDR."""
    packets = _drone_stream(32)
    start = decode_pave_header(packets[20]).stream_position
    restarted = packets[:20] + [_with_position(p, decode_pave_header(p).stream_position - start) for p in packets[20:]]
    assert _decoded_numbers(restarted)[0] == list(range(32))
    jumped = packets[:20] + [_with_position(packets[20], (1 << 64) - 1)] + packets[21:]
    numbers, decoder = _decoded_numbers(jumped)
    assert numbers == [*range(20), 30, 31]
    assert decoder.video_health(0.0).drops == 10


def test_a_stream_counted_by_whole_payloads_loses_nothing_until_a_frame_is_lost():
    """Recordings of gcs's simulated drone from before it counted as the drone does count the
    parameter sets too: that count is no loss, and a frame missing from it still is one."""
    packets, position = [], 0
    for packet in _drone_stream(32):
        packets.append(_with_position(packet, position))
        position += decode_pave_header(packet).payload_size
    assert _decoded_numbers(packets)[0] == list(range(32))
    del packets[5]
    numbers, decoder = _decoded_numbers(packets)
    assert numbers == [0, 1, 2, 3, 4, *range(15, 32)]
    assert decoder.video_health(0.0).drops == 9
