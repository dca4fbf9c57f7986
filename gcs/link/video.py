"""H.264 video with PyAV: decoding into BGR images cropped to the display size, and encoding.

Protocol-agnostic: the AR.Drone's PaVE framing (:mod:`gcs.link.ardrone.pave`) hands
:meth:`H264Decoder.decode` one access unit per packet; a raw Annex-B byte stream (a file, or a
drone that sends no framing) goes through :meth:`H264Decoder.decode_annexb`, which lets FFmpeg's
parser find the access units.

A live stream joins mid-GOP: until the first IDR the decoder has no SPS/PPS and no reference, so
packets before it are skipped (and counted) rather than fed to FFmpeg; parameter sets sent on
their own (SPS/PPS without a slice) are fed, since the IDR needs them. Decoder errors are counted
and logged at debug level, never raised; after one, packets are skipped until the next IDR, so that
the vision pipeline never sees a picture predicted from a broken reference.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass
from fractions import Fraction

import av
import numpy as np

logger = logging.getLogger(__name__)

_START_CODE = b"\x00\x00\x01"
DEFAULT_BIT_RATE = 1_500_000  # [bit/s] what the encoder aims at unless told
_SLICE_TYPES = frozenset(range(1, 6))  # NAL types that carry picture data


class NalType(enum.IntEnum):
    """H.264 NAL unit types used here (ITU-T H.264 Table 7-1)."""

    SLICE = 1  # coded slice of a non-IDR picture (types 2–4: data partitions)
    IDR = 5  # coded slice of an IDR picture
    SEI = 6
    SPS = 7
    PPS = 8
    AUD = 9


def annexb_nal_units(data: bytes) -> list[tuple[int, int, int]]:
    """The NAL units of an Annex-B byte string.

    Args:
        data: bytes with 3- or 4-byte start codes.

    Returns:
        ``(nal_type, start, end)`` per unit, in order; ``data[start:end]`` is the unit with its
        start code (4 bytes when a zero byte precedes ``00 00 01``), ``end`` is the next unit's start.
    """
    headers = []  # (start of the start code, index of the NAL header byte)
    i = data.find(_START_CODE)
    while 0 <= i < len(data) - len(_START_CODE):
        headers.append((i - 1 if i > 0 and data[i - 1] == 0 else i, i + len(_START_CODE)))
        i = data.find(_START_CODE, i + len(_START_CODE))
    ends = [start for start, _ in headers[1:]] + [len(data)]
    return [(data[nal] & 0x1F, start, end) for (start, nal), end in zip(headers, ends)]


@dataclass(frozen=True, slots=True)
class DecoderStats:
    """What an :class:`H264Decoder` has done so far.

    Attributes:
        packets: access units given to it (empty ones included).
        frames: images returned.
        skipped_before_keyframe: packets skipped before the stream's first IDR.
        skipped_after_error: packets skipped after a decoder error, waiting for the next IDR.
        skipped_after_loss: packets skipped after frames lost before them (:meth:`H264Decoder.lost`),
            waiting for the next IDR.
        errors: packets FFmpeg rejected.
    """

    packets: int = 0
    frames: int = 0
    skipped_before_keyframe: int = 0
    skipped_after_error: int = 0
    skipped_after_loss: int = 0
    errors: int = 0


class H264Decoder:
    """Decodes one H.264 stream into BGR images; one instance per stream (per TCP connection)."""

    def __init__(self) -> None:
        self._codec = av.CodecContext.create("h264", "r")
        self._started = False  # an IDR has been seen
        self._waiting = True  # skip until the next IDR
        self._packets = 0
        self._frames = 0
        self._skipped_before_keyframe = 0
        self._skipped_after_error = 0
        self._skipped_after_loss = 0
        self._lost = False  # the wait for an IDR is a loss's, not an error's
        self._errors = 0

    @property
    def stats(self) -> DecoderStats:
        """The counters so far."""
        return DecoderStats(
            packets=self._packets, frames=self._frames,
            skipped_before_keyframe=self._skipped_before_keyframe,
            skipped_after_error=self._skipped_after_error, skipped_after_loss=self._skipped_after_loss,
            errors=self._errors,
        )

    def lost(self) -> None:
        """Frames of the stream were lost before the next access unit: skip until the next IDR,
        since what follows is predicted from a picture this decoder never had (FFmpeg would
        conceal the hole and hand on a smeared picture without an error)."""
        if self._started and not self._waiting:
            self._waiting, self._lost = True, True

    @property
    def framerate(self) -> float | None:
        """Frame rate from the SPS timing info [Hz]; ``None`` when the stream has none (the drone's)."""
        rate = self._codec.framerate
        return float(rate) if isinstance(rate, Fraction) and rate > 0 else None

    def decode(self, payload: bytes, display_size: tuple[int, int] | None = None) -> list[np.ndarray]:
        """Decode one access unit (Annex-B).

        Args:
            payload: one access unit, e.g. a PaVE payload.
            display_size: ``(width, height)`` to crop to [px], e.g. 640×360 from a 640×368 coded
                picture; ``None`` keeps what FFmpeg outputs (it applies the SPS cropping).

        Returns:
            (H, W, 3) uint8 BGR images, usually one; none while waiting for an IDR or on error.
        """
        self._packets += 1
        if not payload:
            return []
        first = payload.find(_START_CODE, 0, 8)
        leading = payload[first + 3] & 0x1F if 0 <= first < len(payload) - 3 else None
        if not self._waiting and leading in _SLICE_TYPES:
            # fast path, most packets: a picture, nothing to wait for
            return self._decode_packet(av.Packet(payload), display_size)
        types = {nal_type for nal_type, _, _ in annexb_nal_units(payload)}
        if types and types.isdisjoint(_SLICE_TYPES):
            self._feed_parameter_sets(payload)
            return []
        if self._waiting:
            if NalType.IDR not in types:
                if not self._started:
                    self._skipped_before_keyframe += 1
                elif self._lost:
                    self._skipped_after_loss += 1
                else:
                    self._skipped_after_error += 1
                return []
            self._started = True
            self._waiting = self._lost = False
        return self._decode_packet(av.Packet(payload), display_size)

    def decode_annexb(self, data: bytes) -> list[np.ndarray]:
        """Decode a chunk of a raw Annex-B byte stream; chunks need not align with access units.

        FFmpeg's parser holds the last access unit until the next one begins: call :meth:`flush`
        at the end of the stream.
        """
        return self._decode_parsed(self._codec.parse(data))

    def flush(self) -> list[np.ndarray]:
        """End of stream: decode what the parser and the decoder still hold. Decode nothing after."""
        images = self._decode_parsed(self._codec.parse(None))
        if self._started:
            images += self._decode_packet(None, None)
        return images

    def _feed_parameter_sets(self, payload: bytes) -> None:
        """SPS/PPS/SEI without a slice: FFmpeg stores them, then calls the picture-less packet
        invalid; that is not a stream error."""
        try:
            self._codec.decode(av.Packet(payload))
        except av.FFmpegError as exc:
            logger.debug("H.264 parameter sets stored; FFmpeg says: %s", exc)

    def _decode_parsed(self, packets: list[av.Packet]) -> list[np.ndarray]:
        images = []
        for packet in packets:
            images += self.decode(bytes(packet))
        return images

    def _decode_packet(
        self, packet: av.Packet | None, display_size: tuple[int, int] | None
    ) -> list[np.ndarray]:
        try:
            images = [_to_bgr(frame, display_size) for frame in self._codec.decode(packet)]
        except (av.FFmpegError, ValueError) as exc:
            self._errors += 1
            self._waiting, self._lost = True, False
            logger.debug("H.264 packet rejected (%s); waiting for the next IDR", exc)
            return []
        self._frames += len(images)
        return images


def _to_bgr(frame: av.VideoFrame, display_size: tuple[int, int] | None) -> np.ndarray:
    image = frame.to_ndarray(format="bgr24")
    if display_size is None:
        return image
    width, height = display_size
    if image.shape[1] <= width and image.shape[0] <= height:
        return image
    return np.ascontiguousarray(image[:height, :width])


class H264Encoder:
    """Encodes BGR images with libx264 the way the AR.Drone 2.0 streams them.

    Baseline profile, zero latency (one access unit out per image in, no B-frames), one slice per
    picture, an IDR with in-band SPS/PPS every ``gop`` frames. A 640×360 input is coded as 640×368
    with SPS cropping, as on the drone.
    """

    def __init__(
        self, width: int = 640, height: int = 360, fps: float = 30.0, gop: int = 15,
        bit_rate: int = DEFAULT_BIT_RATE, preset: str = "ultrafast",
    ) -> None:
        """Args:
            width, height: image size [px].
            fps: nominal frame rate [Hz], written into the SPS timing info.
            gop: frames from one IDR to the next.
            bit_rate: target [bit/s] (the drone's 360p stream runs at about 1 Mbit/s).
            preset: x264 speed preset.
        """
        codec = av.CodecContext.create("libx264", "w")
        codec.width = width
        codec.height = height
        codec.pix_fmt = "yuv420p"
        rate = Fraction(fps).limit_denominator(1001)
        codec.framerate = rate
        codec.time_base = 1 / rate
        codec.bit_rate = bit_rate
        codec.gop_size = gop
        codec.thread_count = 1  # one slice per picture, like the drone
        codec.options = {
            "preset": preset,
            "tune": "zerolatency",
            "profile": "baseline",
            "x264-params": f"keyint={gop}:min-keyint={gop}:scenecut=0:repeat-headers=1",
        }
        self._codec = codec
        self._pts = 0

    def encode(self, image_bgr: np.ndarray, keyframe: bool = False) -> list[bytes]:
        """Encode one image.

        Args:
            image_bgr: (H, W, 3) uint8 BGR image of the encoder's size.
            keyframe: force an IDR (e.g. for a client that just connected).

        Returns:
            Annex-B access units, one per image with zero latency.
        """
        frame = av.VideoFrame.from_ndarray(image_bgr, format="bgr24")
        frame.pts = self._pts
        if keyframe:
            frame.pict_type = av.video.frame.PictureType.I
        self._pts += 1
        return [bytes(packet) for packet in self._codec.encode(frame)]

    def flush(self) -> list[bytes]:
        """End of stream: the access units still held (none with zero latency)."""
        return [bytes(packet) for packet in self._codec.encode(None)]
