"""``gcs bench link``: how fast the link decodes navdata and video, on generated data (no network).

- Navdata: full-mode packets (demo off: every option of the real capture's firmware, tags 0–27 with
  the SDK's option sizes, 2120 bytes like ``navdata.bin``) built with the gcs
  encoder and decoded with :func:`gcs.link.ardrone.navdata.decode_navdata`. The packet is always
  generated, so the bench needs neither the npm capture nor a network.
- Video: a moving textured scene encoded once with libx264 as the drone streams it (640×360
  baseline, IDR every 15 frames) and wrapped in PaVE; then per run, gcs's path (split the byte
  stream, decode from the first IDR, BGR images cropped to the display size, ``Frame`` s) beside
  PyAV's bare decode of the same access units into BGR arrays (``CodecContext.decode`` +
  ``to_ndarray("bgr24")``, the least that gives an image). The goal is a ratio ≥ 0.9.

Every figure is the median over ``--runs``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import av
import numpy as np

from gcs.link.ardrone import navdata as nd
from gcs.link.ardrone.pave import PaveSplitter, decode_pave_frames, encode_pave, h264_pave_header
from gcs.link.video import H264Decoder, H264Encoder

VIDEO_FRAMES = 240  # 8 s at 30 fps, 16 GOPs
VIDEO_SIZE = (640, 360)
NAVDATA_DECODES = 4000  # per run


def main(args: argparse.Namespace) -> int:
    """Run the bench and print its figures (one JSON object with ``--json``)."""
    results = bench_link(max(1, args.runs))
    if args.json:
        print(json.dumps(results))
    else:
        print(
            f"navdata decode: {results['navdata_packets_per_s']:,.0f} packets/s "
            f"({results['navdata_packet_bytes']} B full packets; goal ≥ 20,000/s)\n"
            f"video decode:   {results['video_decode_fps']:.1f} fps gcs, "
            f"{results['pyav_decode_fps']:.1f} fps bare PyAV, ratio {results['video_decode_ratio']:.3f} "
            f"(goal ≥ 0.9; {results['video_frames']} frames of {VIDEO_SIZE[0]}×{VIDEO_SIZE[1]})\n"
            f"median of {results['runs']} runs"
        )
    return 0


def bench_link(runs: int) -> dict[str, float | int]:
    """Measure, ``runs`` times each, and return the medians.

    Returns:
        ``navdata_packets_per_s``, ``video_decode_fps``, ``pyav_decode_fps``,
        ``video_decode_ratio`` (median of the runs' gcs / PyAV ratios), and what was measured: ``runs``,
        ``navdata_packet_bytes``, ``video_frames``, ``video_stream_bytes``.
    """
    packet = full_navdata_packet()
    stream, payloads = pave_test_stream(VIDEO_FRAMES)
    navdata_rates, gcs_fps, pyav_fps = [], [], []
    for run in range(runs):
        navdata_rates.append(_navdata_rate(packet))
        # alternate the order so that neither side always runs on a warm cache
        if run % 2:
            pyav_fps.append(_pyav_fps(payloads))
            gcs_fps.append(_gcs_fps(stream))
        else:
            gcs_fps.append(_gcs_fps(stream))
            pyav_fps.append(_pyav_fps(payloads))
    # the ratio of each run's back-to-back pair: load from other processes hits both sides alike
    ratio = statistics.median(g / p for g, p in zip(gcs_fps, pyav_fps))
    return {
        "navdata_packets_per_s": round(statistics.median(navdata_rates), 1),
        "video_decode_fps": round(statistics.median(gcs_fps), 2),
        "pyav_decode_fps": round(statistics.median(pyav_fps), 2),
        "video_decode_ratio": round(ratio, 4),
        "runs": runs,
        "navdata_packet_bytes": len(packet),
        "video_frames": len(payloads),
        "video_stream_bytes": len(stream),
    }


# Option sizes of the real capture's firmware, tag 27 as 2.4.1's gps.
_FULL_OPTION_SIZES = (148, 8, 52, 46, 16, 12, 88, 16, 24, 76, 56, 16, 44, 92, 108, 364, 328, 8, 40,
                      65, 12, 18, 75, 56, 72, 32, 8, 216)


def full_navdata_packet() -> bytes:
    """A full-mode packet laid out like the real capture (2120 bytes, tags 0–27 + checksum).

    Demo and time carry the capture's values; every other option is built opaque with a ramp of
    small byte values of its real size, so the decoder still meets (and decodes as typed) the
    raw_measures, phys_measures, euler_angles and altitude options.
    """
    demo = nd.DemoOption(ctrl_state=2 << 16, battery_percent=50, pitch_rad=0.0519, roll_rad=0.0096,
                         yaw_rad=0.0337, altitude_m=0.0, velocity_mps=(0.0001, -0.0009, 0.0))
    options = [demo, nd.TimeOption(t_s=362.979125)] + [
        nd.OpaqueOption(tag, bytes(i % 7 for i in range(size - 4)))
        for tag, size in enumerate(_FULL_OPTION_SIZES) if tag > 1
    ]
    return nd.encode_navdata(nd.Navdata(state=0x4F8000D0, sequence=300711, vision_flag=1,
                                        options=tuple(options)))


def pave_test_stream(frames: int) -> tuple[bytes, list[bytes]]:
    """A PaVE byte stream of a camera panning over a textured scene, and its H.264 payloads.

    Returns:
        ``(stream, payloads)``: the TCP byte stream and the access units in it.
    """
    width, height = VIDEO_SIZE
    rng = np.random.default_rng(0)
    scene_h, scene_w = height + frames + 1, width + 2 * frames + 1
    noise = rng.integers(0, 256, (scene_h // 8 + 1, scene_w // 8 + 1, 3), dtype=np.uint8)
    # blocky noise smoothed by a 2-pass box filter: texture at several scales, like a room
    scene = np.kron(noise, np.ones((8, 8, 1), np.uint8))[:scene_h, :scene_w].astype(np.float32)
    for axis in (0, 1):
        scene = (scene + np.roll(scene, 3, axis) + np.roll(scene, -3, axis)) / 3
    scene = scene.astype(np.uint8)
    encoder = H264Encoder(width, height)
    payloads = [
        unit
        for i in range(frames)
        for unit in encoder.encode(np.ascontiguousarray(scene[i:i + height, 2 * i:2 * i + width]))
    ]
    stream = b"".join(
        encode_pave(h264_pave_header(p, frame_number=i, timestamp_ms=i * 1000 // 30), p)
        for i, p in enumerate(payloads)
    )
    return stream, payloads


def _navdata_rate(packet: bytes) -> float:
    start = time.perf_counter()
    for _ in range(NAVDATA_DECODES):
        nd.decode_navdata(packet)
    return NAVDATA_DECODES / (time.perf_counter() - start)


def _gcs_fps(stream: bytes) -> float:
    start = time.perf_counter()
    decoder = H264Decoder()
    count = 0
    for packet in PaveSplitter().feed(stream):
        count += len(decode_pave_frames(decoder, packet))  # frames dropped at once, as PyAV's
    return count / (time.perf_counter() - start)


def _pyav_fps(payloads: list[bytes]) -> float:
    start = time.perf_counter()
    codec = av.CodecContext.create("h264", "r")
    count = 0
    for payload in payloads:
        for frame in codec.decode(av.Packet(payload)):
            frame.to_ndarray(format="bgr24")
            count += 1
    return count / (time.perf_counter() - start)
