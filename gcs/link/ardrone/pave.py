"""PaVE, the AR.Drone 2.0's video framing on TCP 5555, both directions.

The drone writes ``[PaVE header][payload]`` back to back; each payload is one H.264 access unit in
Annex-B form. :func:`encode_pave` and :func:`decode_pave_header` convert one header;
:class:`PaveSplitter` cuts a TCP byte stream into :class:`PavePacket` s, honouring each header's own
``header_size`` and ``payload_size`` and resynchronising on the "PaVE" signature after garbage;
:func:`decode_pave_frames` turns a packet into :class:`gcs.messages.Frame` s.
"""

from __future__ import annotations

import enum
import logging
import struct
from dataclasses import dataclass

from gcs.errors import ProtocolError
from gcs.link.video import H264Decoder, NalType, annexb_nal_units
from gcs.messages import Camera, Frame

logger = logging.getLogger(__name__)

PAVE_SIGNATURE = b"PaVE"
PAVE_HEADER_SIZE = 64  # what the firmware sends; pyardrone assumes it, so the simulator uses it
PAVE_CODEC_H264 = 4

# Caps beyond which a header is taken for corruption, not honoured (counted, then resync). The
# largest AR.Drone 2.0 mode is 1280×720; one H.264 frame of it cannot usefully exceed its raw 4:2:0
# size (1.4 MB), so 2 MiB bounds what the splitter ever buffers. Known headers are 64 bytes (the
# SDK's layout is 64); 1 KiB leaves room for a later firmware's extensions.
MAX_PAYLOAD_SIZE = 2 * 1024 * 1024
MAX_HEADER_SIZE = 1024

# The header, little-endian, 64 bytes: signature, version, codec, header_size, payload_size,
# encoded w/h, display w/h, frame_number, timestamp, total_chunks, chunk_index, frame_type,
# control, stream position low/high, stream_id, total_slices, slice_index, header1/2 sizes,
# 2 reserved, advertised_size, 12 reserved.
_HEADER = struct.Struct("<4sBBHIHHHHIIBBBBIIHBBBB2xI12x")
assert _HEADER.size == PAVE_HEADER_SIZE

# Bytes appended to the buffer per parsing step, so a huge ``feed`` never sits in it whole.
_FEED_STEP = 64 * 1024


class PaveFrameType(enum.IntEnum):
    """PaVE ``frame_type`` (byte 30)."""

    UNKNOWN = 0
    IDR = 1
    I = 2  # noqa: E741 - the protocol's name
    P = 3
    HEADERS = 4


@dataclass(frozen=True, slots=True)
class PaveHeader:
    """One PaVE header; every field of the 64-byte layout (reserved bytes aside).

    Attributes:
        version: header version (2 on the AR.Drone 2.0).
        codec: 1 VLIB, 2 P264, 3 MPEG4, 4 H.264 (:data:`PAVE_CODEC_H264`).
        header_size: bytes from the signature to the payload [B]; ≥ 64.
        payload_size: bytes of payload after the header [B].
        encoded_width, encoded_height: coded picture size [px] (640×368 for 360p).
        display_width, display_height: visible picture size [px] (640×360 for 360p).
        frame_number: the drone's frame counter.
        timestamp_ms: capture time on the drone's clock [ms].
        total_chunks, chunk_index: chunking of one frame over several packets (1, 0 in practice).
        frame_type: IDR, I, P or parameter sets only.
        control: 0 data, 1 advertised (no payload), 2 last in stream.
        stream_position: byte position of this frame in the video stream (u64 of two u32 words).
        stream_id: the stream's id (5 in the real 360p H.264 capture).
        total_slices, slice_index: slicing of the frame.
        header1_size: bytes of SPS (with its start code) at the payload's start [B].
        header2_size: bytes of PPS (with its start code) after the SPS [B].
        advertised_size: payload size announced for the frame [B].
    """

    version: int = 2
    codec: int = PAVE_CODEC_H264
    header_size: int = PAVE_HEADER_SIZE
    payload_size: int = 0
    encoded_width: int = 640
    encoded_height: int = 368
    display_width: int = 640
    display_height: int = 360
    frame_number: int = 0
    timestamp_ms: int = 0
    total_chunks: int = 1
    chunk_index: int = 0
    frame_type: PaveFrameType = PaveFrameType.P
    control: int = 0
    stream_position: int = 0
    stream_id: int = 5
    total_slices: int = 1
    slice_index: int = 0
    header1_size: int = 0
    header2_size: int = 0
    advertised_size: int = 0

    @property
    def t_s(self) -> float:
        """Capture time on the drone's clock [s]."""
        return self.timestamp_ms / 1000.0

    @property
    def display_size(self) -> tuple[int, int]:
        """``(width, height)`` of the visible picture [px]."""
        return self.display_width, self.display_height


@dataclass(frozen=True, slots=True)
class PavePacket:
    """One PaVE header and its payload (one H.264 access unit, Annex-B)."""

    header: PaveHeader
    payload: bytes


@dataclass(frozen=True, slots=True)
class PaveSplitterStats:
    """What a :class:`PaveSplitter` has seen so far.

    Attributes:
        packets: packets returned.
        bytes: bytes fed.
        garbage_bytes: bytes skipped while looking for a signature (including rejected headers
            and what followed them).
        resyncs: times a signature was found again after skipping garbage.
        oversized: headers dropped for a payload_size above the splitter's cap.
        bad_headers: headers dropped for any other reason (header_size < 64 or above the cap,
            unknown frame type).
        truncated_bytes: bytes of an incomplete packet left when the stream ended.
    """

    packets: int = 0
    bytes: int = 0
    garbage_bytes: int = 0
    resyncs: int = 0
    oversized: int = 0
    bad_headers: int = 0
    truncated_bytes: int = 0


def encode_pave(header: PaveHeader, payload: bytes) -> bytes:
    """Encode one PaVE packet: the header (padded with zeros to ``header_size``) and the payload.

    Raises:
        ProtocolError: ``header.payload_size`` is not ``len(payload)``, ``header_size`` is below
            64, or a field does not fit its wire type.
    """
    if header.payload_size != len(payload):
        raise ProtocolError(
            f"PaVE payload_size {header.payload_size} does not match the {len(payload)}-byte payload"
        )
    return encode_pave_header(header) + payload


def encode_pave_header(header: PaveHeader) -> bytes:
    """Encode one PaVE header as given (``header_size`` bytes), without checking it against a payload.

    Raises:
        ProtocolError: ``header_size`` is below 64 or a field does not fit its wire type.
    """
    if header.header_size < PAVE_HEADER_SIZE:
        raise ProtocolError(f"PaVE header_size must be ≥ {PAVE_HEADER_SIZE}, got {header.header_size}")
    if not 0 <= header.stream_position < 1 << 64:
        raise ProtocolError(f"PaVE stream_position {header.stream_position} does not fit a u64")
    try:
        fixed = _HEADER.pack(
            PAVE_SIGNATURE, header.version, header.codec, header.header_size, header.payload_size,
            header.encoded_width, header.encoded_height, header.display_width, header.display_height,
            header.frame_number, header.timestamp_ms, header.total_chunks, header.chunk_index,
            int(header.frame_type), header.control,
            header.stream_position & 0xFFFFFFFF, header.stream_position >> 32,
            header.stream_id, header.total_slices, header.slice_index,
            header.header1_size, header.header2_size, header.advertised_size,
        )
    except struct.error as exc:
        raise ProtocolError(f"PaVE header field out of range: {exc} in {header}") from exc
    return fixed + bytes(header.header_size - PAVE_HEADER_SIZE)


def decode_pave_header(data: bytes | bytearray | memoryview, offset: int = 0) -> PaveHeader:
    """Decode the PaVE header that starts at ``data[offset]``.

    Bytes 64 to ``header_size`` (unknown extensions) are not read; the caller skips them.

    Raises:
        ProtocolError: fewer than 64 bytes, no "PaVE" signature, ``header_size`` below 64, or an
            unknown frame type.
    """
    if len(data) - offset < PAVE_HEADER_SIZE:
        raise ProtocolError(
            f"PaVE header needs {PAVE_HEADER_SIZE} bytes, got {max(len(data) - offset, 0)}"
        )
    (signature, version, codec, header_size, payload_size, encoded_width, encoded_height,
     display_width, display_height, frame_number, timestamp_ms, total_chunks, chunk_index,
     frame_type, control, position_low, position_high, stream_id, total_slices, slice_index,
     header1_size, header2_size, advertised_size) = _HEADER.unpack_from(data, offset)
    if signature != PAVE_SIGNATURE:
        raise ProtocolError(f"PaVE signature expected, got {bytes(signature)!r}")
    if header_size < PAVE_HEADER_SIZE:
        raise ProtocolError(f"PaVE header_size must be ≥ {PAVE_HEADER_SIZE}, got {header_size}")
    try:
        kind = PaveFrameType(frame_type)
    except ValueError:
        raise ProtocolError(f"PaVE frame_type must be 0–4, got {frame_type}") from None
    return PaveHeader(
        version=version, codec=codec, header_size=header_size, payload_size=payload_size,
        encoded_width=encoded_width, encoded_height=encoded_height,
        display_width=display_width, display_height=display_height,
        frame_number=frame_number, timestamp_ms=timestamp_ms,
        total_chunks=total_chunks, chunk_index=chunk_index, frame_type=kind, control=control,
        stream_position=position_low | position_high << 32, stream_id=stream_id,
        total_slices=total_slices, slice_index=slice_index,
        header1_size=header1_size, header2_size=header2_size, advertised_size=advertised_size,
    )


def h264_pave_header(
    payload: bytes,
    *,
    frame_number: int,
    timestamp_ms: int,
    stream_position: int = 0,
    encoded_size: tuple[int, int] = (640, 368),
    display_size: tuple[int, int] = (640, 360),
) -> PaveHeader:
    """The header the drone would send with one H.264 access unit (for the simulator and tests).

    Frame type, SPS/PPS sizes and payload sizes come from the payload's NAL units.

    Args:
        payload: one Annex-B access unit.
        frame_number: the frame counter.
        timestamp_ms: capture time [ms], u32 (wrap it yourself).
        stream_position: the stream byte position of this frame.
        encoded_size, display_size: ``(width, height)`` [px].
    """
    units = annexb_nal_units(payload)
    types = [nal_type for nal_type, _, _ in units]
    if NalType.IDR in types:
        frame_type = PaveFrameType.IDR
    elif NalType.SLICE in types:
        frame_type = PaveFrameType.P
    else:
        frame_type = PaveFrameType.HEADERS
    sizes = {nal_type: end - start for nal_type, start, end in units}
    return PaveHeader(
        payload_size=len(payload),
        encoded_width=encoded_size[0], encoded_height=encoded_size[1],
        display_width=display_size[0], display_height=display_size[1],
        frame_number=frame_number, timestamp_ms=timestamp_ms, frame_type=frame_type,
        stream_position=stream_position,
        header1_size=sizes.get(NalType.SPS, 0), header2_size=sizes.get(NalType.PPS, 0),
        advertised_size=len(payload),
    )


def decode_pave_frames(
    decoder: H264Decoder, packet: PavePacket, received_s: float = 0.0, camera: Camera = "front"
) -> list[Frame]:
    """Decode one packet into frames cropped to its display size, timed by its PaVE timestamp.

    Args:
        decoder: the stream's decoder (one per TCP connection).
        packet: the packet.
        received_s: ``time.monotonic()`` when the packet's last byte arrived.
        camera: the camera the stream comes from (``video:video_channel``).
    """
    header = packet.header
    return [
        Frame(t_s=header.t_s, image=image, frame_number=header.frame_number, camera=camera,
              received_s=received_s)
        for image in decoder.decode(packet.payload, display_size=header.display_size)
    ]


class PaveSplitter:
    """Incremental PaVE parser for a TCP byte stream.

    Feed it bytes as they arrive; it returns every packet completed so far. Bytes that do not start
    a packet are skipped up to the next "PaVE" signature and counted; a header claiming more than
    ``max_payload_size`` or ``max_header_size`` bytes, a ``header_size`` below 64 or an unknown frame
    type is counted and skipped the same way, so the buffer never holds more than
    ``max_header_size + max_payload_size`` plus one feed step (64 KiB). Use one splitter per TCP
    connection: after a reconnect, start a new one.
    """

    def __init__(
        self, max_payload_size: int = MAX_PAYLOAD_SIZE, max_header_size: int = MAX_HEADER_SIZE
    ) -> None:
        self._max_payload_size = max_payload_size
        self._max_header_size = max_header_size
        self._buffer = bytearray()
        self._packets = 0
        self._bytes = 0
        self._garbage_bytes = 0
        self._resyncs = 0
        self._oversized = 0
        self._bad_headers = 0
        self._truncated_bytes = 0
        self._in_garbage = False

    @property
    def stats(self) -> PaveSplitterStats:
        """The counters so far."""
        return PaveSplitterStats(
            packets=self._packets, bytes=self._bytes, garbage_bytes=self._garbage_bytes,
            resyncs=self._resyncs, oversized=self._oversized, bad_headers=self._bad_headers,
            truncated_bytes=self._truncated_bytes,
        )

    @property
    def buffered_bytes(self) -> int:
        """Bytes held while waiting for the rest of a packet."""
        return len(self._buffer)

    def feed(self, data: bytes | bytearray | memoryview) -> list[PavePacket]:
        """Add bytes from the stream; return the packets they complete, in order."""
        view = memoryview(data).cast("B")
        self._bytes += len(view)
        packets: list[PavePacket] = []
        for start in range(0, len(view), _FEED_STEP):
            self._buffer += view[start:start + _FEED_STEP]
            self._split(packets)
        return packets

    def finish(self) -> int:
        """End of stream: count what is left as truncated (or garbage) and empty the buffer.

        Returns:
            The number of bytes dropped.
        """
        left = len(self._buffer)
        if self._buffer.startswith(PAVE_SIGNATURE):
            self._truncated_bytes += left
            logger.debug("PaVE stream ended inside a packet: %d bytes dropped", left)
        else:
            self._garbage_bytes += left
        self._buffer.clear()
        return left

    def _split(self, packets: list[PavePacket]) -> None:
        buffer = self._buffer
        pos = 0
        while True:
            if len(buffer) - pos < len(PAVE_SIGNATURE):
                break
            if buffer[pos:pos + 4] != PAVE_SIGNATURE:
                found = buffer.find(PAVE_SIGNATURE, pos + 1)
                # Keep a tail that may be the start of a signature split across feeds.
                end = found if found >= 0 else max(pos, len(buffer) - len(PAVE_SIGNATURE) + 1)
                self._skip_garbage(end - pos)
                pos = end
                if found < 0:
                    break
                continue
            if len(buffer) - pos < PAVE_HEADER_SIZE:
                break
            try:
                header = decode_pave_header(buffer, pos)
            except ProtocolError as exc:
                self._bad_headers += 1
                logger.debug("PaVE header dropped: %s", exc)
                header = None
            if header is None or not self._within_limits(header):
                self._skip_garbage(1)
                pos += 1
                continue
            end = pos + header.header_size + header.payload_size
            if len(buffer) < end:
                break
            if self._in_garbage:
                self._resyncs += 1
                self._in_garbage = False
            packets.append(PavePacket(header, bytes(buffer[pos + header.header_size:end])))
            self._packets += 1
            pos = end
        del buffer[:pos]

    def _within_limits(self, header: PaveHeader) -> bool:
        if header.payload_size > self._max_payload_size:
            self._oversized += 1
            logger.debug("PaVE payload_size %d above the cap %d: header dropped",
                         header.payload_size, self._max_payload_size)
            return False
        if header.header_size > self._max_header_size:
            self._bad_headers += 1
            logger.debug("PaVE header_size %d above the cap %d: header dropped",
                         header.header_size, self._max_header_size)
            return False
        return True

    def _skip_garbage(self, count: int) -> None:
        if count:
            self._garbage_bytes += count
            self._in_garbage = True
