"""``gcs bench link``: it runs, reports every figure, and its figures agree with each other (no
absolute timing is asserted: the machine is shared)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from gcs.bench.link import VIDEO_FRAMES, full_navdata_packet, pave_test_stream
from gcs.link.ardrone.navdata import decode_navdata
from gcs.link.ardrone.pave import PAVE_HEADER_SIZE, PaveSplitter
from gcs.link.video import H264Decoder


@pytest.mark.slow  # a process that encodes, then decodes twice, 240 frames
def test_bench_link_json():
    result = subprocess.run([sys.executable, "-m", "gcs.cli", "bench", "link", "--runs", "1", "--json"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for key in ("navdata_packets_per_s", "video_decode_fps", "pyav_decode_fps", "video_decode_ratio"):
        assert figures[key] > 0, key
    assert figures["runs"] == 1
    assert figures["navdata_packet_bytes"] == 2120
    assert figures["video_frames"] == VIDEO_FRAMES == 240
    assert figures["video_stream_bytes"] > PAVE_HEADER_SIZE * figures["video_frames"]  # a header and a payload each
    # one run: the median of the run's ratios is the ratio of its two rates (each rounded)
    assert figures["video_decode_ratio"] == pytest.approx(figures["video_decode_fps"] / figures["pyav_decode_fps"],
                                                          rel=2e-3)
    # gcs decodes with PyAV and does a little more (splitting, cropping, Frames), back to back with
    # it on the same access units: near 1 (goal ≥ 0.9), give or take a shared machine's noise, and
    # not off by a factor of 3 either way (frames skipped, or decoded over again)
    assert 1 / 3 < figures["video_decode_ratio"] < 3, figures


def test_bench_inputs_are_what_they_claim():
    navdata = decode_navdata(full_navdata_packet())
    assert navdata.checksum_ok
    assert len(navdata.options) == 28  # tags 0–27, like the real full-mode capture
    assert navdata.demo.battery_percent == 50
    stream, payloads = pave_test_stream(20)
    packets = PaveSplitter().feed(stream)
    assert [p.payload for p in packets] == payloads
    assert len(stream) == sum(len(p) for p in payloads) + PAVE_HEADER_SIZE * len(payloads)  # nothing else in it
    decoder = H264Decoder()
    images = [img for p in packets for img in decoder.decode(p.payload, p.header.display_size)]
    assert len(images) == 20 and images[0].shape == (360, 640, 3)
    assert images[0].std() > 10  # textured, not flat
    assert abs(images[10].astype(int) - images[11]).mean() > 1  # and moving
