"""``gcs bench vision``'s plain-tracker baseline and ``--video`` (no absolute timing is asserted)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from gcs.bench.vision import PlainTracker
from gcs.cli import main
from gcs.config import FlowConfig
from gcs.link.ardrone.pave import PaveSplitter
from tests.vision.conftest import make_texture, shifted


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    return make_texture(600, 900)


def test_the_tracker_follows_a_translation_with_the_flow_steps_cap(texture):
    tracker = PlainTracker(FlowConfig())
    old, new = tracker.step(shifted(texture, 0.0, 0.0))
    assert len(old) == len(new) == 0  # first frame: detection only
    for k in range(1, 6):
        old, new = tracker.step(shifted(texture, 2.5 * k, -1.25 * k))
        np.testing.assert_allclose(np.median(new - old, axis=0), [2.5, -1.25], atol=0.05)
        tracks = tracker.tracks
        left = int((tracks[:, 0] < 320).sum())
        assert 150 <= left <= 200 and 150 <= len(tracks) - left <= 200


def test_the_tracker_drops_tracks_that_do_not_come_back(texture):
    first, second = shifted(texture, 0.0, 0.0), shifted(texture, 2.0, 0.0)
    rng = np.random.default_rng(5)
    second[100:260, 150:500] = rng.integers(0, 256, (160, 350, 3), dtype=np.uint8)  # an occlusion
    tracker = PlainTracker(FlowConfig())
    tracker.step(first)
    started = len(tracker.tracks)
    old, new = tracker.step(second)
    assert len(new) < 0.8 * started
    assert np.mean(np.linalg.norm(new - old - [2.0, 0.0], axis=1) > 1.0) < 0.05


def test_the_tracker_redetects_like_the_flow_step(texture):
    """At most every ``reseed_interval_frames`` frames, and only in a hemifield that lost enough."""
    config = dataclasses.replace(FlowConfig(), max_features_per_side=50, reseed_interval_frames=3)
    tracker = PlainTracker(config)
    tracker.step(shifted(texture, 0.0, 0.0))
    assert len(tracker.tracks) == 100
    blank = np.zeros((360, 640, 3), np.uint8)
    counts = [len(tracker.step(blank)[1]) for _ in range(2)]  # every track lost: nothing to detect either
    assert counts == [0, 0] and len(tracker.tracks) == 0
    tracker.step(shifted(texture, 0.0, 0.0))  # only 2 frames have gone without detection: not due...
    assert len(tracker.tracks) == 0
    tracker.step(shifted(texture, 0.0, 0.0))  # ...due now
    assert len(tracker.tracks) == 100


def test_bench_vision_runs_on_the_real_capture(ardrone_captures, capsys):
    path = ardrone_captures["pave.bin"]
    assert main(["bench", "vision", "--video", str(path), "--runs", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 17 and result["image_size"] == [640, 360]
    assert "PaVE" in result["source"] and "not de-rotated" in result["source"]
    assert result["derotated_fraction"] == 0.0 and result["laser_valid_fraction"] == 0.0
    assert result["features_median"] > 200 and result["tracker_features_median"] > 200
    for key in ("flow_ms_median", "tracker_ms_median", "lk_ms_median", "flow_to_tracker_ratio", "vision_to_lk_ratio"):
        assert result[key] > 0, key
    # the same relations as on the simulated frames (test_bench_vision.py), on 16 frame pairs
    assert result["flow_to_tracker_ratio"] == pytest.approx(result["flow_ms_median"] / result["tracker_ms_median"])
    assert result["vision_to_lk_ratio"] == pytest.approx(result["vision_ms_median"] / result["lk_ms_median"])
    assert 1.0 < result["vision_to_lk_ratio"] < 20.0 and 0.25 < result["flow_to_tracker_ratio"] < 4.0, result
    assert main(["bench", "vision", "--video", str(path), "--runs", "1"]) == 0
    text = capsys.readouterr().out
    assert "not de-rotated" in text and "plain tracker" in text and "flow / plain tracker" in text
    assert len(text.splitlines()) <= 10


def test_bench_vision_runs_on_raw_h264(ardrone_captures, tmp_path, capsys):
    packets = PaveSplitter().feed(ardrone_captures["pave.bin"].read_bytes())
    raw = tmp_path / "drone.h264"
    raw.write_bytes(b"".join(packet.payload for packet in packets))  # the PaVE payloads are Annex-B
    assert main(["bench", "vision", "--video", str(raw), "--runs", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert "raw H.264" in result["source"] and result["frames"] >= 10


@pytest.mark.parametrize("case", ["missing", "directory", "empty", "text", "noise", "truncated"])
def test_bench_vision_rejects_what_is_not_a_video_in_one_line(case, ardrone_captures, tmp_path, capsys):
    path = tmp_path / "capture.bin"
    if case == "directory":
        path = tmp_path
    elif case == "empty":
        path.write_bytes(b"")
    elif case == "text":
        path.write_text("[flow]\nmax_features_per_side = 200\n")
    elif case == "noise":
        path.write_bytes(np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    elif case == "truncated":
        path.write_bytes(ardrone_captures["pave.bin"].read_bytes()[:3000])  # inside the first packet
    assert main(["bench", "vision", "--video", str(path), "--runs", "1"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("gcs: error: ") and str(path) in lines[0], captured.err
    if case == "truncated":
        assert "truncated" in lines[0]
