"""H.264 decoding: the real capture, PaVE round trips, raw Annex-B, corrupt input and a fuzz run."""

from __future__ import annotations

import random

import cv2
import numpy as np
import pytest

from gcs.link.ardrone.pave import PaveSplitter, decode_pave_frames, encode_pave, h264_pave_header
from gcs.link.video import H264Decoder, H264Encoder, NalType, annexb_nal_units


def _is_idr(unit: bytes) -> bool:
    return NalType.IDR in {nal_type for nal_type, _, _ in annexb_nal_units(unit)}


def _pattern(i: int, width: int = 640, height: int = 360) -> np.ndarray:
    """A textured BGR picture drifting right and down with ``i``."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    gray = np.sin((x - 4 * i) / 23.0) * np.cos((y - 2 * i) / 17.0) * 90 + 128
    return np.dstack([gray, 255 - gray, np.full_like(gray, 40 + 3 * i)]).astype(np.uint8)


def _encode(count: int, width: int = 640, height: int = 360, gop: int = 15) -> tuple[list[np.ndarray], list[bytes]]:
    encoder = H264Encoder(width, height, gop=gop, bit_rate=4_000_000)
    images = [_pattern(i, width, height) for i in range(count)]
    units = [unit for image in images for unit in encoder.encode(image)]
    assert len(units) == count  # zero latency: one access unit per image
    return images, units


@pytest.fixture(scope="module")
def capture_packets(ardrone_captures):
    return PaveSplitter().feed(ardrone_captures["pave.bin"].read_bytes())


@pytest.fixture(scope="module")
def small_stream():
    return _encode(20, 160, 96, gop=5)


# --------------------------------------------------------------------------------------------
# The real capture


def test_real_capture_decodes_from_the_first_keyframe(capture_packets):
    decoder = H264Decoder()
    per_packet = [decode_pave_frames(decoder, p, received_s=1.5) for p in capture_packets]
    assert [len(frames) for frames in per_packet] == [0, 0, 0] + [1] * 17
    stats = decoder.stats
    assert (stats.packets, stats.frames, stats.skipped_before_keyframe, stats.errors) == (20, 17, 3, 0)
    for packet, (frame,) in zip(capture_packets[3:], per_packet[3:]):
        assert frame.image.shape == (360, 640, 3)
        assert frame.image.dtype == np.uint8
        assert frame.image.flags.c_contiguous
        assert frame.frame_number == packet.header.frame_number
        assert frame.t_s == packet.header.timestamp_ms / 1000
        assert frame.received_s == 1.5
    # a real picture, not a flat decoder fill
    assert per_packet[3][0].image.std() > 10


# --------------------------------------------------------------------------------------------
# Round trips


def test_pave_round_trip_with_libx264():
    images, units = _encode(31)
    assert [_is_idr(u) for u in units] == [i % 15 == 0 for i in range(31)]
    stream = b"".join(
        encode_pave(h264_pave_header(u, frame_number=100 + i, timestamp_ms=33 * i), u)
        for i, u in enumerate(units)
    )
    splitter, decoder = PaveSplitter(), H264Decoder()
    rng = random.Random(3)
    frames, pos = [], 0
    while pos < len(stream):  # arbitrary TCP segment sizes
        step = rng.randint(1, 9000)
        for packet in splitter.feed(stream[pos:pos + step]):
            frames += decode_pave_frames(decoder, packet)
        pos += step
    assert [f.frame_number for f in frames] == list(range(100, 131))
    for frame, image in zip(frames, images):
        assert frame.image.shape == (360, 640, 3)
        assert cv2.PSNR(frame.image, image) > 30
    assert decoder.stats.errors == 0


def test_coded_size_is_cropped_to_the_display_size():
    # A 640×368 stream without SPS cropping, as a drone might send with a 640×360 display size.
    images, units = _encode(3, 640, 368)
    full = [img for u in units for img in H264Decoder().decode(u)][:1]
    decoder = H264Decoder()
    cropped = [img for u in units for img in decoder.decode(u, display_size=(640, 360))]
    assert full[0].shape == (368, 640, 3)
    assert [c.shape for c in cropped] == [(360, 640, 3)] * 3
    assert cropped[0].flags.c_contiguous
    np.testing.assert_array_equal(cropped[0], full[0][:360])
    assert cv2.PSNR(cropped[2], images[2][:360]) > 30


def test_raw_annexb_in_arbitrary_chunks():
    images, units = _encode(20, 320, 240, gop=10)
    raw = b"".join(units)
    decoder = H264Decoder()
    frames = []
    for start in range(0, len(raw), 777):
        frames += decoder.decode_annexb(raw[start:start + 777])
    frames += decoder.flush()
    assert len(frames) == 20
    assert all(cv2.PSNR(f, i) > 30 for f, i in zip(frames, images))
    assert decoder.framerate == pytest.approx(30.0)  # libx264 writes SPS timing info


def test_raw_annexb_starting_mid_gop_skips_to_the_keyframe():
    _, units = _encode(20, 320, 240, gop=10)
    decoder = H264Decoder()
    frames = decoder.decode_annexb(b"".join(units[4:])) + decoder.flush()
    assert len(frames) == 10
    assert decoder.stats.skipped_before_keyframe == 6
    assert decoder.stats.errors == 0


def test_parameter_sets_in_their_own_packet_are_kept_for_the_idr(small_stream):
    _, units = small_stream
    (sps, _, _), (pps, _, _), *rest = annexb_nal_units(units[0])
    idr_start = next(start for nal_type, start, _ in rest if nal_type == NalType.IDR)
    decoder = H264Decoder()
    headers, idr = units[0][:idr_start], units[0][idr_start:]
    out = [decoder.decode(unit) for unit in (units[1], headers, idr, units[1], headers, units[2])]
    assert [len(images) for images in out] == [0, 0, 1, 1, 0, 1]  # also mid-stream, as PaVE "headers"
    stats = decoder.stats
    assert (stats.skipped_before_keyframe, stats.errors, stats.frames) == (1, 0, 3)


def test_forced_keyframe():
    encoder = H264Encoder(160, 96, gop=100)
    units = [u for i in range(6) for u in encoder.encode(_pattern(i, 160, 96), keyframe=i == 4)]
    assert [_is_idr(u) for u in units] == [True, False, False, False, True, False]


# --------------------------------------------------------------------------------------------
# Bad input


def test_corrupt_packet_is_counted_and_decoding_resumes_at_the_next_idr(small_stream):
    _, units = small_stream
    decoder = H264Decoder()
    out = [len(decoder.decode(u)) for u in units[:2]]
    out.append(len(decoder.decode(b"\x00\x00\x00\x01\x41" + random.Random(0).randbytes(300))))
    out += [len(decoder.decode(u)) for u in units[3:11]]
    assert out == [1, 1, 0, 0, 0, 1, 1, 1, 1, 1, 1]  # units 3, 4 wait for the IDR at 5
    stats = decoder.stats
    assert (stats.errors, stats.skipped_after_error, stats.skipped_before_keyframe) == (1, 2, 0)


def test_empty_and_junk_payloads_do_not_raise(small_stream):
    _, units = small_stream
    decoder = H264Decoder()
    assert decoder.decode(b"") == []
    assert decoder.decode(b"\x00\x00\x00\x01\x65") == []  # an IDR NAL header with nothing after
    assert decoder.decode(bytes(1000)) == []  # no start code: waiting for an IDR
    assert len(decoder.decode(units[0])) == 1
    assert decoder.stats.packets == 4


def test_fuzz_decoder_with_mutated_payloads(small_stream):
    _, units = small_stream
    rng = random.Random(77)
    decoder = H264Decoder()
    count = 400
    for i in range(count):
        unit = bytearray(units[i % len(units)])
        for _ in range(rng.randint(1, 8)):
            at = rng.randrange(len(unit))
            match rng.randrange(4):
                case 0:
                    unit[at] ^= 1 << rng.randrange(8)
                case 1:
                    del unit[at:at + rng.randint(1, 50)]
                case 2:
                    unit[at:at] = rng.randbytes(rng.randint(1, 50))
                case 3:
                    unit[at:at] = b"\x00\x00\x01" + bytes([rng.choice([1, 5, 7, 8, rng.randrange(256)])])
        for image in decoder.decode(bytes(unit)):
            assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    stats = decoder.stats
    assert stats.packets == count
    assert stats.errors > 0
    # and the stream still recovers on a clean IDR
    assert [len(decoder.decode(u)) for u in units[:3]] == [1, 1, 1]


# --------------------------------------------------------------------------------------------
# NAL units


def test_annexb_nal_units_with_3_and_4_byte_start_codes():
    data = b"\x00\x00\x00\x01\x67SPS\x00\x00\x01\x68PP\x00\x00\x00\x01\x65slice"
    assert annexb_nal_units(data) == [(NalType.SPS, 0, 8), (NalType.PPS, 8, 14), (NalType.IDR, 14, 24)]
    assert annexb_nal_units(b"no start code") == []
    assert annexb_nal_units(b"\x00\x00\x01") == []  # a start code with no NAL header
