"""Flight recordings: what a recorded flight holds, and that it gives back what was flown."""

from __future__ import annotations

import json
import time
import tomllib

import av
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from gcs.config import Config
from gcs.eval.offline import evaluate_recording
from gcs.eval.run import fly
from gcs.eval.scoring import report
from gcs.link.video import NalType, annexb_nal_units
from gcs.messages import DroneState, Frame, ImuSample, TakeOff
from gcs.record.flight import FLUSH_S, FlightRecorder
from gcs.record.mcapfile import McapContents, read_mcap
from gcs.record.recording import RecordedDrone, inspect_recording, raw_events
from gcs.sim.firmware import Lockstep, SimDrone

pytestmark = pytest.mark.slow
SECONDS = 5.0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A lock-step evaluation flight and its recording."""
    path = tmp_path_factory.mktemp("flight") / "corridor-1.mcap"
    run = fly(Config(), "corridor", 1, SECONDS, record=path)
    return run, path


def test_the_channels_have_foxgloves_schemas_and_the_expected_counts(recorded):
    run, path = recorded
    with open(path, "rb") as file:
        summary = make_reader(file).get_summary()
    counts = {c.topic: (summary.schemas[c.schema_id].name if c.schema_id else None,
                        summary.statistics.channel_message_counts.get(i, 0)) for i, c in summary.channels.items()}
    frames = run.frames_in
    assert counts["/camera/front"] == ("foxglove.CompressedVideo", frames)
    for topic in ("/ekf/pose", "/sim/truth"):
        assert counts[topic][0] == "foxglove.PoseInFrame" and counts[topic][1] >= frames - 15
    assert counts["/tf"][0] == "foxglove.FrameTransform" and counts["/ekf/map"][0] == "foxglove.SceneUpdate"
    assert counts["/ardrone/navdata"] == (None, round(SECONDS / 0.005))  # every datagram, 200 Hz
    assert counts["/ardrone/video"][1] == frames
    assert counts["/vision/flow"] == ("gcs.Flow", frames) and counts["/gcs/state"][0] == "gcs.State"
    assert counts["/gcs/commands"][1] > 0


def test_the_metadata_keep_the_config_the_target_and_the_start(recorded):
    _, path = recorded
    contents = McapContents()
    for _ in read_mcap(path, contents):
        pass
    meta = contents.metadata
    assert meta["gcs"]["source"] == "sim" and meta["gcs"]["format"] == "1"
    assert tomllib.loads(meta["config"]["toml"])["camera"]["width_px"] == 640
    assert np.array(json.loads(meta["target"]["corners_W_m"])).shape == (35, 3)
    assert np.array(json.loads(meta["truth"]["R_W_sim"])).shape == (3, 3)
    info = inspect_recording(path)
    assert info.simulated and info.config == Config() and info.duration_s == pytest.approx(SECONDS, abs=0.05)


def test_the_video_is_one_h264_frame_per_message_with_parameter_sets_before_every_idr(recorded):
    _, path = recorded
    codec = av.CodecContext.create("h264", "r")
    decoded = idr = 0
    with open(path, "rb") as file:
        reader = make_reader(file, decoder_factories=[DecoderFactory()])
        for k, (_, _, _, video) in enumerate(reader.iter_decoded_messages(topics=["/camera/front"])):
            types = [nal for nal, _, _ in annexb_nal_units(video.data)]
            assert video.format == "h264" and video.frame_id == "camera_front"
            assert b"PaVE" not in video.data
            if k == 0:
                assert NalType.IDR in types  # a viewer starts on a keyframe
            if NalType.IDR in types:
                idr += 1
                assert types.index(NalType.SPS) < types.index(NalType.PPS) < types.index(NalType.IDR)
            decoded += len(codec.decode(av.Packet(video.data)))
    assert idr >= SECONDS * 30 / 15 - 1 and decoded == k + 1


def test_commands_are_recorded_with_their_source(recorded):
    _, path = recorded
    commands = [e.data for e in raw_events(path) if e.topic == "/gcs/commands"]
    assert commands[0] == {"command": "TakeOff", "args": {}, "source": "autopilot"}
    assert {c["command"] for c in commands} <= {"TakeOff", "Move", "Hover"}


def test_the_recording_evaluates_to_the_lock_step_run_bit_for_bit(recorded):
    run, path = recorded
    replayed, figures, _ = evaluate_recording(path)
    again, _, _ = evaluate_recording(path)
    np.testing.assert_array_equal(replayed.ekf.p_B_in_W_m, again.ekf.p_B_in_W_m)  # deterministic
    np.testing.assert_array_equal(replayed.t_s, run.t_s)
    np.testing.assert_array_equal(replayed.ekf.p_B_in_W_m, run.ekf.p_B_in_W_m)
    np.testing.assert_array_equal(replayed.truth.p_B_in_W_m, run.truth.p_B_in_W_m)
    a, b = report(run)["ekf"], report(replayed)["ekf"]
    assert {k: a[k] for k in ("ate_rmse_m", "drift_percent", "nees_mean")} == {
        k: b[k] for k in ("ate_rmse_m", "drift_percent", "nees_mean")}
    assert figures["frames"] == run.frames_in and figures["damage"] == "intact"


def test_decoding_the_recording_gives_what_was_flown(tmp_path):
    """The states, IMU samples and frames the lock-step link decoded in flight, again from the file."""
    config = Config()
    drone = SimDrone(config, "office", 2)
    path = tmp_path / "office.mcap"
    recorder = FlightRecorder(path, source="sim", config=config, target_corners_W=None, clock=lambda: drone.t_s)
    recorder.start()
    lockstep = Lockstep(drone, tap=recorder)
    lockstep.send(TakeOff())
    flown = []
    for step in lockstep.run(1.5):
        flown += [x for x in (step.state, step.imu, step.frame) if x is not None]
    recorder.stop()
    again = RecordedDrone()
    replayed = [item for event in raw_events(path) for item in again.feed(event)]
    assert len(replayed) == len(flown) and sum(isinstance(x, Frame) for x in flown) >= 40
    for a, b in zip(flown, replayed, strict=True):
        assert type(a) is type(b) and a.t_s == b.t_s
        if isinstance(a, Frame):
            np.testing.assert_array_equal(a.image, b.image)
            assert a.frame_number == b.frame_number
        elif isinstance(a, ImuSample):
            np.testing.assert_array_equal(a.accel_mps2, b.accel_mps2)
            np.testing.assert_array_equal(a.gyro_rad_s, b.gyro_rad_s)
        elif isinstance(a, DroneState):
            assert (a.flight_state, a.flags) == (b.flight_state, b.flags)
            if a.truth is not None:
                np.testing.assert_array_equal(a.truth.p_B_in_W_m, b.truth.p_B_in_W_m)


def test_a_recording_in_progress_is_on_disk_within_a_flush(tmp_path):
    path = tmp_path / "live.mcap"
    recorder = FlightRecorder(path, source="ardrone://192.168.1.1", config=Config(), target_corners_W=None)
    recorder.start()
    try:
        started = time.monotonic()
        while time.monotonic() - started < 2.0:
            recorder.navdata(b"\x88\x77\x66\x55" + bytes(60), time.monotonic())
            time.sleep(0.01)
        time.sleep(FLUSH_S + 0.3)
        now_ns = time.time_ns()
        on_disk = [m.log_time_ns for m in read_mcap(path)]  # while it is still being written
    finally:
        recorder.stop()
    assert len(on_disk) > 150
    assert now_ns - max(on_disk) < 1.2e9  # at most a flush and the wait behind
