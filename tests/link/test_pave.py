"""PaVE framing: the real capture, round trips, hostile streams and a fuzz run."""

from __future__ import annotations

import dataclasses
import random
import struct
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.errors import ProtocolError
from gcs.link.ardrone.pave import (
    MAX_HEADER_SIZE,
    MAX_PAYLOAD_SIZE,
    PAVE_HEADER_SIZE,
    PaveFrameType,
    PaveHeader,
    PavePacket,
    PaveSplitter,
    decode_pave_header,
    encode_pave,
    encode_pave_header,
    h264_pave_header,
)

SPS = bytes.fromhex("000000016742801e8b680a02f795")  # the real drone's, from pave.bin


@pytest.fixture(scope="module")
def capture(ardrone_captures) -> bytes:
    return ardrone_captures["pave.bin"].read_bytes()


def _packet(frame_number: int, payload: bytes, **fields) -> bytes:
    header = PaveHeader(payload_size=len(payload), frame_number=frame_number,
                        timestamp_ms=33 * frame_number, advertised_size=len(payload), **fields)
    return encode_pave(header, payload)


def _stream(count: int = 3, size: int = 40) -> tuple[bytes, list[bytes]]:
    payloads = [b"\x00\x00\x00\x01\x41" + bytes([i]) * size for i in range(count)]
    return b"".join(_packet(i, p) for i, p in enumerate(payloads)), payloads


def _split_all(data: bytes, splitter: PaveSplitter | None = None) -> list[PavePacket]:
    splitter = splitter or PaveSplitter()
    packets = splitter.feed(data)
    splitter.finish()
    return packets


def _assert_accounted(splitter: PaveSplitter, packets: list[PavePacket], total: int) -> None:
    """Every byte fed is in a packet, or counted as garbage or truncated."""
    stats = splitter.stats
    in_packets = sum(p.header.header_size + p.header.payload_size for p in packets)
    assert in_packets + stats.garbage_bytes + stats.truncated_bytes == total == stats.bytes
    assert stats.packets == len(packets)


# --------------------------------------------------------------------------------------------
# The real capture


def test_real_capture_first_header(capture):
    header = decode_pave_header(capture)
    assert header.version == 2
    assert header.codec == 4
    assert header.header_size == 64
    assert header.payload_size == 2632
    assert (header.encoded_width, header.encoded_height) == (640, 368)
    assert header.display_size == (640, 360)
    assert header.frame_number == 17368
    assert header.timestamp_ms == 1792570814
    assert header.t_s == pytest.approx(1792570.814)
    assert header.frame_type is PaveFrameType.P
    assert header.stream_id == 5
    assert (header.total_chunks, header.chunk_index, header.total_slices) == (1, 0, 1)
    assert header.advertised_size == 2632


def test_real_capture_splits_into_20_packets(capture):
    splitter = PaveSplitter()
    packets = splitter.feed(capture)
    assert splitter.finish() == 0
    P, IDR = PaveFrameType.P, PaveFrameType.IDR
    assert [p.header.frame_type for p in packets] == [P, P, P, IDR] + [P] * 14 + [IDR, P]
    assert [p.header.frame_number for p in packets[:3]] == [17368, 17563, 17564]
    assert all(len(p.payload) == p.header.payload_size for p in packets)
    idr = packets[3]
    assert (idr.header.header1_size, idr.header.header2_size) == (14, 10)
    assert idr.payload.startswith(SPS)
    stats = splitter.stats
    assert (stats.packets, stats.bytes, stats.garbage_bytes, stats.resyncs) == (20, len(capture), 0, 0)
    # byte position advances by the slice bytes (payload minus SPS and PPS)
    for a, b in zip(packets, packets[1:]):
        if b.header.frame_number == a.header.frame_number + 1:
            step = a.header.payload_size - a.header.header1_size - a.header.header2_size
            assert b.header.stream_position == a.header.stream_position + step


def test_real_capture_reencodes_byte_identically(capture):
    packets = PaveSplitter().feed(capture)
    assert b"".join(encode_pave(p.header, p.payload) for p in packets) == capture


def test_h264_pave_header_matches_the_drone(capture):
    packets = PaveSplitter().feed(capture)
    for packet in packets[3:5]:
        real = packet.header
        made = h264_pave_header(packet.payload, frame_number=real.frame_number,
                                timestamp_ms=real.timestamp_ms, stream_position=real.stream_position)
        assert made == real


# --------------------------------------------------------------------------------------------
# Round trips

headers = st.builds(
    PaveHeader,
    version=st.integers(0, 255),
    codec=st.integers(0, 255),
    header_size=st.integers(PAVE_HEADER_SIZE, 300),
    payload_size=st.integers(0, 2**32 - 1),
    encoded_width=st.integers(0, 2**16 - 1),
    encoded_height=st.integers(0, 2**16 - 1),
    display_width=st.integers(0, 2**16 - 1),
    display_height=st.integers(0, 2**16 - 1),
    frame_number=st.integers(0, 2**32 - 1),
    timestamp_ms=st.integers(0, 2**32 - 1),
    total_chunks=st.integers(0, 255),
    chunk_index=st.integers(0, 255),
    frame_type=st.sampled_from(PaveFrameType),
    control=st.integers(0, 255),
    stream_position=st.integers(0, 2**64 - 1),
    stream_id=st.integers(0, 2**16 - 1),
    total_slices=st.integers(0, 255),
    slice_index=st.integers(0, 255),
    header1_size=st.integers(0, 255),
    header2_size=st.integers(0, 255),
    advertised_size=st.integers(0, 2**32 - 1),
)


@given(headers)
def test_header_round_trip(header):
    data = encode_pave_header(header)
    assert len(data) == header.header_size
    assert decode_pave_header(data) == header


@settings(max_examples=60)
@given(
    payloads=st.lists(st.binary(max_size=300), min_size=1, max_size=6),
    header_sizes=st.lists(st.sampled_from([64, 64, 68, 128]), min_size=6, max_size=6),
    cuts=st.lists(st.integers(1, 400), max_size=30),
)
def test_split_is_independent_of_chunking(payloads, header_sizes, cuts):
    data = b"".join(_packet(i, p, header_size=h) for i, (p, h) in enumerate(zip(payloads, header_sizes)))
    whole = _split_all(data)
    assert [p.payload for p in whole] == payloads
    splitter = PaveSplitter()
    pieces, pos = [], 0
    for cut in cuts:
        pieces += splitter.feed(data[pos:pos + cut])
        pos += cut
    pieces += splitter.feed(data[pos:])
    assert pieces == whole
    assert splitter.finish() == 0


def test_byte_by_byte_feed(capture):
    splitter = PaveSplitter()
    data = capture[:30000]
    packets = [p for i in range(len(data)) for p in splitter.feed(data[i:i + 1])]
    assert packets == PaveSplitter().feed(data)


def test_encode_rejects_inconsistent_headers():
    with pytest.raises(ProtocolError, match="payload_size"):
        encode_pave(PaveHeader(payload_size=5), b"abc")
    with pytest.raises(ProtocolError, match="header_size"):
        encode_pave_header(PaveHeader(header_size=63))
    with pytest.raises(ProtocolError, match="out of range"):
        encode_pave_header(PaveHeader(display_width=70000))
    with pytest.raises(ProtocolError, match="u64"):
        encode_pave_header(PaveHeader(stream_position=-1))


def test_decode_rejects_bad_headers():
    good = encode_pave_header(PaveHeader())
    with pytest.raises(ProtocolError, match="64 bytes, got 10"):
        decode_pave_header(good[:10])
    with pytest.raises(ProtocolError, match="signature"):
        decode_pave_header(b"PaVF" + good[4:])
    with pytest.raises(ProtocolError, match="header_size"):
        decode_pave_header(good[:6] + struct.pack("<H", 20) + good[8:])
    with pytest.raises(ProtocolError, match="frame_type"):
        decode_pave_header(good[:30] + b"\x09" + good[31:])


# --------------------------------------------------------------------------------------------
# Hostile streams


def test_garbage_between_packets_is_counted_and_skipped():
    data, payloads = _stream(3)
    one = len(data) // 3
    garbage = b"\x00PaV" + b"xyz" * 30 + b"Pa"
    laced = garbage + data[:one] + garbage + data[one:2 * one] + b"PaVE" + garbage + data[2 * one:]
    splitter = PaveSplitter()
    packets = _split_all(laced, splitter)
    assert [p.payload for p in packets] == payloads
    assert splitter.stats.garbage_bytes == 3 * len(garbage) + 4
    assert splitter.stats.resyncs == 3
    assert splitter.stats.bad_headers == 1  # the stray "PaVE" + garbage, taken for a header
    _assert_accounted(splitter, packets, len(laced))


def test_truncated_header_waits_then_completes():
    data, payloads = _stream(2)
    splitter = PaveSplitter()
    first = len(data) // 2
    assert splitter.feed(data[:first + 30]) == [PavePacket(decode_pave_header(data), payloads[0])]
    assert splitter.buffered_bytes == 30
    assert [p.payload for p in splitter.feed(data[first + 30:])] == [payloads[1]]
    # a header cut short by the end of the stream is reported as truncated
    assert splitter.feed(data[:30]) == []
    assert splitter.finish() == 30
    assert splitter.stats.truncated_bytes == 30


def test_truncated_payload_waits_and_is_reported_at_end_of_stream():
    data, _ = _stream(2)
    splitter = PaveSplitter()
    packets = splitter.feed(data[:-10])
    assert len(packets) == 1
    assert splitter.buffered_bytes == len(data) // 2 - 10
    assert splitter.finish() == len(data) // 2 - 10
    assert splitter.stats.truncated_bytes == len(data) // 2 - 10
    assert splitter.buffered_bytes == 0
    _assert_accounted(splitter, packets, len(data) - 10)


@pytest.mark.parametrize("claimed", [2**32 - 1, 3 * 2**30, MAX_PAYLOAD_SIZE + 1])
def test_gigabyte_payload_is_dropped_without_allocating(claimed):
    data, payloads = _stream(2)
    bogus = encode_pave_header(PaveHeader(payload_size=claimed, frame_type=PaveFrameType.IDR))
    splitter = PaveSplitter()
    packets = splitter.feed(bogus + b"\x55" * 5000)
    assert packets == []
    assert splitter.buffered_bytes < 4
    for _ in range(200):  # 10 MB more garbage: the buffer stays small
        assert splitter.feed(b"\xaa" * 50_000) == []
        assert splitter.buffered_bytes < 4
    packets = splitter.feed(data)
    assert [p.payload for p in packets] == payloads
    assert splitter.stats.oversized == 1
    assert splitter.stats.resyncs == 1


def test_payload_under_the_cap_is_buffered_but_bounded():
    claimed = MAX_PAYLOAD_SIZE - 100
    splitter = PaveSplitter()
    splitter.feed(encode_pave_header(PaveHeader(payload_size=claimed)))
    for _ in range(100):
        splitter.feed(bytes(30_000))
        assert splitter.buffered_bytes <= PAVE_HEADER_SIZE + claimed
    assert splitter.stats.packets == 1
    assert splitter.feed(bytes(10**7)) == []  # one huge feed is parsed in steps, not held whole
    assert splitter.buffered_bytes < 4


def test_zero_size_payload_is_a_packet():
    data, payloads = _stream(1)
    empty = encode_pave(PaveHeader(control=1), b"")
    packets = _split_all(empty + data + empty)
    assert [p.payload for p in packets] == [b"", payloads[0], b""]
    assert packets[0].header.control == 1


@pytest.mark.parametrize("header_size", [0, 1, 4, 63, MAX_HEADER_SIZE + 1, 65535])
def test_bogus_header_size_is_dropped_and_resynced(header_size):
    data, payloads = _stream(2)
    bogus = bytearray(encode_pave_header(PaveHeader(payload_size=10)))
    bogus[6:8] = struct.pack("<H", header_size)
    splitter = PaveSplitter()
    packets = _split_all(bytes(bogus) + bytes(10) + data, splitter)
    assert [p.payload for p in packets] == payloads
    assert splitter.stats.bad_headers == 1
    assert splitter.stats.garbage_bytes == len(bogus) + 10
    _assert_accounted(splitter, packets, len(bogus) + 10 + len(data))


def test_larger_header_size_is_honoured():
    payload = b"\x00\x00\x00\x01\x41payload"
    header = PaveHeader(header_size=76, payload_size=len(payload))
    data = encode_pave_header(header)[:64] + b"EXTENSION!!!" + payload
    (packet,) = _split_all(data)
    assert packet.header == header
    assert packet.payload == payload


def test_signature_split_across_feeds_after_garbage():
    data, payloads = _stream(1)
    splitter = PaveSplitter()
    assert splitter.feed(b"junk junk PaV") == []
    assert [p.payload for p in splitter.feed(b"E" + data[4:])] == payloads
    assert splitter.stats.garbage_bytes == 10


# --------------------------------------------------------------------------------------------
# Fuzz


def _mutate(rng: random.Random, data: bytes) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randint(1, 6)):
        kind = rng.randrange(6)
        at = rng.randrange(len(out) + 1)
        if kind == 0 and out:  # flip a byte
            out[at % len(out)] ^= 1 << rng.randrange(8)
        elif kind == 1:  # insert random bytes
            out[at:at] = rng.randbytes(rng.randint(1, 40))
        elif kind == 2:  # delete a run
            del out[at:at + rng.randint(1, 40)]
        elif kind == 3:  # insert a stray signature
            out[at:at] = b"PaVE"
        elif kind == 4 and len(out) >= 12:  # a hostile payload_size
            start = out.find(b"PaVE", rng.randrange(len(out)))
            if 0 <= start <= len(out) - 12:
                out[start + 8:start + 12] = struct.pack("<I", rng.choice([0, 1, 2**31, 2**32 - 1,
                                                                          rng.getrandbits(32)]))
        elif kind == 5 and len(out) >= 8:  # a hostile header_size
            start = out.find(b"PaVE", rng.randrange(len(out)))
            if 0 <= start <= len(out) - 8:
                out[start + 6:start + 8] = struct.pack("<H", rng.choice([0, 63, 64, 65, 65535,
                                                                         rng.getrandbits(16)]))
    return bytes(out)


def test_fuzz_splitter_with_mutated_streams():
    rng = random.Random(20240602)
    base, _ = _stream(4, size=30)
    limit = MAX_HEADER_SIZE + MAX_PAYLOAD_SIZE
    seen = Counter()
    for _ in range(10_000):
        data = _mutate(rng, base)
        splitter = PaveSplitter()
        packets, pos = [], 0
        while pos < len(data):
            step = rng.randint(1, 200)
            packets += splitter.feed(data[pos:pos + step])
            pos += step
            assert splitter.buffered_bytes <= limit
        splitter.finish()
        _assert_accounted(splitter, packets, len(data))
        seen.update({k: v for k, v in dataclasses.asdict(splitter.stats).items() if v})
        for packet in packets:
            assert len(packet.payload) == packet.header.payload_size <= MAX_PAYLOAD_SIZE
            assert PAVE_HEADER_SIZE <= packet.header.header_size <= MAX_HEADER_SIZE
    # the mutations reach every kind of drop
    assert {"garbage_bytes", "resyncs", "oversized", "bad_headers", "truncated_bytes"} <= set(seen)
