"""``gcs bench link``: it runs, and reports every figure (the numbers are not asserted on)."""

from __future__ import annotations

import json
import subprocess
import sys

from gcs.bench.link import full_navdata_packet, pave_test_stream
from gcs.link.ardrone.navdata import decode_navdata
from gcs.link.ardrone.pave import PaveSplitter
from gcs.link.video import H264Decoder


def test_bench_link_json():
    result = subprocess.run([sys.executable, "-m", "gcs.cli", "bench", "link", "--runs", "1", "--json"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for key in ("navdata_packets_per_s", "video_decode_fps", "pyav_decode_fps", "video_decode_ratio"):
        assert figures[key] > 0, key
    assert figures["runs"] == 1
    assert figures["navdata_packet_bytes"] == 2120
    assert figures["video_frames"] == 240


def test_bench_inputs_are_what_they_claim():
    navdata = decode_navdata(full_navdata_packet())
    assert navdata.checksum_ok
    assert len(navdata.options) == 28  # tags 0–27, like the real full-mode capture
    assert navdata.demo.battery_percent == 50
    stream, payloads = pave_test_stream(20)
    packets = PaveSplitter().feed(stream)
    assert [p.payload for p in packets] == payloads
    decoder = H264Decoder()
    images = [img for p in packets for img in decoder.decode(p.payload, p.header.display_size)]
    assert len(images) == 20 and images[0].shape == (360, 640, 3)
    assert images[0].std() > 10  # textured, not flat
    assert abs(images[10].astype(int) - images[11]).mean() > 1  # and moving
