"""``gcs inspect video``, run as a user would: a subprocess on real and hostile files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs.link.ardrone.pave import PaveHeader, PaveSplitter, encode_pave, encode_pave_header
from gcs.link.video import H264Encoder


def _inspect(path: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs.cli", "inspect", "video", str(path), *extra],
                          capture_output=True, text=True, timeout=60)


def _summary(path: Path) -> dict:
    result = _inspect(path, "--json")
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


@pytest.fixture(scope="module")
def capture(ardrone_captures) -> bytes:
    return ardrone_captures["pave.bin"].read_bytes()


def test_real_capture(ardrone_captures):
    summary = _summary(ardrone_captures["pave.bin"])
    assert summary["format"] == "pave"
    assert summary["packets"] == 20
    assert summary["frames_decoded"] == 17
    assert summary["skipped_before_keyframe"] == 3
    assert summary["errors"] == 0
    assert (summary["width"], summary["height"]) == (640, 360)
    assert summary["fps"] == pytest.approx(30, abs=1.5)
    assert summary["pave"]["garbage_bytes"] == 0


def test_real_capture_text(ardrone_captures):
    result = _inspect(ardrone_captures["pave.bin"])
    assert result.returncode == 0, result.stderr
    assert "PaVE capture, 20 packets" in result.stdout
    assert "decoded 17 frames of 640×360" in result.stdout
    assert "3 packets before the first keyframe" in result.stdout


def test_garbage_laced_capture(capture, tmp_path):
    packets = PaveSplitter().feed(capture)
    garbage = b"\xde\xad PaV junk" * 7
    oversized = encode_pave_header(PaveHeader(payload_size=3 * 2**30))
    parts = []
    for i, packet in enumerate(packets):
        parts.append(encode_pave(packet.header, packet.payload))
        parts.append(garbage if i % 2 else oversized)
    laced = b"".join(parts) + encode_pave(packets[-1].header, packets[-1].payload)[:-100]
    path = tmp_path / "laced.pave"
    path.write_bytes(laced)
    summary = _summary(path)
    assert (summary["packets"], summary["frames_decoded"], summary["skipped_before_keyframe"]) == (20, 17, 3)
    assert summary["errors"] == 0
    assert (summary["width"], summary["height"]) == (640, 360)
    stats = summary["pave"]
    assert stats["oversized"] == 10
    assert stats["garbage_bytes"] == 10 * len(garbage) + 10 * len(oversized)
    assert stats["resyncs"] == 19
    assert stats["truncated_bytes"] == len(parts[-2]) - 100
    assert stats["bytes"] == len(laced)


def test_raw_annexb_from_the_capture(capture, tmp_path):
    path = tmp_path / "capture.h264"
    path.write_bytes(b"".join(p.payload for p in PaveSplitter().feed(capture)))
    summary = _summary(path)
    assert summary["format"] == "h264"
    assert (summary["packets"], summary["frames_decoded"], summary["skipped_before_keyframe"]) == (20, 17, 3)
    assert (summary["width"], summary["height"]) == (640, 360)
    assert summary["fps"] is None  # the drone's SPS has no timing info
    assert summary["pave"] is None


def test_raw_annexb_with_sps_timing(tmp_path):
    encoder = H264Encoder(320, 240, fps=25.0)
    image = np.zeros((240, 320, 3), np.uint8)
    path = tmp_path / "gen.h264"
    path.write_bytes(b"".join(u for i in range(10) for u in encoder.encode(image + i)))
    summary = _summary(path)
    assert (summary["format"], summary["frames_decoded"], summary["width"]) == ("h264", 10, 320)
    assert summary["fps"] == pytest.approx(25.0)


def test_no_video_exits_1(tmp_path):
    path = tmp_path / "junk.bin"
    path.write_bytes(bytes(range(256)) * 100)
    result = _inspect(path, "--json")
    assert result.returncode == 1
    summary = json.loads(result.stdout)
    assert summary["frames_decoded"] == 0 and summary["width"] is None


def test_missing_file_is_a_clear_error(tmp_path):
    result = _inspect(tmp_path / "absent.pave")
    assert result.returncode == 2
    assert "cannot read" in result.stderr and "absent.pave" in result.stderr
