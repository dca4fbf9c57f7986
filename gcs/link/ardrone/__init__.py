"""The Parrot AR.Drone 2.0 link (protocols/ardrone2.md): navdata, PaVE video, AT commands."""

from gcs.link.ardrone.pave import (
    MAX_PAYLOAD_SIZE,
    PAVE_HEADER_SIZE,
    PaveFrameType,
    PaveHeader,
    PavePacket,
    PaveSplitter,
    PaveSplitterStats,
    decode_pave_frames,
    decode_pave_header,
    encode_pave,
    encode_pave_header,
    h264_pave_header,
)

__all__ = [
    "MAX_PAYLOAD_SIZE",
    "PAVE_HEADER_SIZE",
    "PaveFrameType",
    "PaveHeader",
    "PavePacket",
    "PaveSplitter",
    "PaveSplitterStats",
    "decode_pave_frames",
    "decode_pave_header",
    "encode_pave",
    "encode_pave_header",
    "h264_pave_header",
]
