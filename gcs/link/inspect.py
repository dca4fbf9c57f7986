"""``gcs inspect navdata|video FILE``: decode a capture file and report what is in it."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
from pathlib import Path
from typing import Any, BinaryIO

from gcs.errors import ProtocolError, VideoError
from gcs.link.ardrone.navdata import (
    DemoOption,
    Navdata,
    OpaqueOption,
    decode_navdata,
    option_name,
    split_navdata,
    state_dict,
)
from gcs.link.ardrone.pave import PAVE_SIGNATURE, PaveSplitter, decode_pave_header
from gcs.link.video import H264Decoder

# --------------------------------------------------------------------------------------------
# gcs inspect video

_VIDEO_CHUNK = 1 << 20  # bytes read at a time: a capture need not fit in memory


def inspect_video(args: argparse.Namespace) -> int:
    """Summarise a PaVE capture or a raw Annex-B H.264 file (detected from its first MiB).

    Prints one JSON object with ``--json`` (``format``, ``packets``, ``frames_decoded``,
    ``skipped_before_keyframe``, ``skipped_after_error``, ``errors``, ``width``, ``height``,
    ``fps``, and ``pave``: the splitter's drop counters, ``null`` for raw H.264), else a few lines.

    Returns:
        0, or 1 when no frame could be decoded.
    """
    path = Path(args.file)
    try:
        with path.open("rb") as file:
            summary = video_summary(file)
    except OSError as exc:
        raise VideoError(f"cannot read {path}: {exc.strerror}") from exc
    if args.json:
        print(json.dumps(summary))
    else:
        print(_video_text(path, summary))
    return 0 if summary["frames_decoded"] else 1


def video_summary(file: BinaryIO) -> dict[str, Any]:
    """Decode a whole PaVE or raw H.264 stream and count what happened (see :func:`inspect_video`).

    ``width`` and ``height`` are the display size of the decoded frames; ``fps`` comes from the PaVE
    timestamps (the median interval per frame number), or for raw H.264 from the SPS timing info,
    and is ``None`` when neither says.
    """
    head = file.read(_VIDEO_CHUNK)
    decoder = H264Decoder()
    shape: tuple[int, ...] | None = None

    def note(images: list) -> None:
        nonlocal shape
        if shape is None and images:
            shape = images[0].shape

    if _looks_like_pave(head):
        splitter = PaveSplitter()
        stamps: list[tuple[int, int]] = []  # (frame_number, timestamp_ms)
        packets = 0
        chunk = head
        while chunk:
            for packet in splitter.feed(chunk):
                packets += 1
                stamps.append((packet.header.frame_number, packet.header.timestamp_ms))
                note(decoder.decode(packet.payload, display_size=packet.header.display_size))
            chunk = file.read(_VIDEO_CHUNK)
        splitter.finish()
        pave: dict[str, int] | None = {
            name: getattr(splitter.stats, name)
            for name in ("bytes", "garbage_bytes", "resyncs", "oversized", "bad_headers", "truncated_bytes")
        }
        fps = _pave_fps(stamps)
    else:
        chunk = head
        while chunk:
            note(decoder.decode_annexb(chunk))
            chunk = file.read(_VIDEO_CHUNK)
        note(decoder.flush())
        packets = decoder.stats.packets
        pave = None
        fps = decoder.framerate
    stats = decoder.stats
    return {
        "format": "h264" if pave is None else "pave",
        "packets": packets,
        "frames_decoded": stats.frames,
        "skipped_before_keyframe": stats.skipped_before_keyframe,
        "skipped_after_error": stats.skipped_after_error,
        "errors": stats.errors,
        "width": shape[1] if shape else None,
        "height": shape[0] if shape else None,
        "fps": fps,
        "pave": pave,
    }


def _looks_like_pave(head: bytes) -> bool:
    at = head.find(PAVE_SIGNATURE)
    while at >= 0:
        try:
            decode_pave_header(head, at)
            return True
        except ProtocolError:
            at = head.find(PAVE_SIGNATURE, at + 1)
    return False


def _pave_fps(stamps: list[tuple[int, int]]) -> float | None:
    """Frames per second from the median timestamp step per frame number (gaps and wraps ignored)."""
    per_frame_ms = [
        (t1 - t0) / (n1 - n0) for (n0, t0), (n1, t1) in zip(stamps, stamps[1:]) if n1 > n0 and t1 > t0
    ]
    return round(1000.0 / statistics.median(per_frame_ms), 3) if per_frame_ms else None


def _video_text(path: Path, s: dict[str, Any]) -> str:
    kind = "PaVE capture" if s["format"] == "pave" else "raw H.264 (Annex-B)"
    size = f"{s['width']}×{s['height']}" if s["width"] else "no"
    fps = f"{s['fps']:.1f} fps" if s["fps"] else "unknown fps"
    lines = [
        f"{path}: {kind}, {s['packets']} packets",
        f"  decoded {s['frames_decoded']} frames of {size} pixels at {fps}",
        f"  skipped {s['skipped_before_keyframe']} packets before the first keyframe and "
        f"{s['skipped_after_error']} after decoder errors; {s['errors']} decoder errors",
    ]
    if s["pave"]:
        p = s["pave"]
        lines.append(
            f"  stream: {p['bytes']} bytes, {p['garbage_bytes']} garbage bytes, {p['resyncs']} resyncs, "
            f"{p['oversized']} oversized and {p['bad_headers']} bad headers dropped, "
            f"{p['truncated_bytes']} bytes truncated at the end"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# gcs inspect navdata


def inspect_navdata(args: argparse.Namespace) -> int:
    """Decode AR.Drone navdata packets stored back to back in a file.

    Packets are split by walking their option sizes to the checksum option; a piece that cannot
    be framed is reported and skipped up to the next magic. With ``--json`` each packet is one
    line (:func:`navdata_record`) and each skipped piece a line with ``offset``, ``error``,
    ``error_type`` and ``skipped_bytes``; else a short summary per packet and a total.

    Returns:
        0, or 1 when the file holds no packet at all.
    """
    path = Path(args.file)
    try:
        stream = path.read_bytes()
    except OSError as exc:
        raise ProtocolError(f"cannot read {path}: {exc.strerror}") from exc
    packets = bad_checksums = corrupt = skipped = 0
    for chunk in split_navdata(stream):
        if chunk.error is not None:
            corrupt += 1
            skipped += len(chunk.data)
            record: dict[str, Any] = {
                "offset": chunk.offset,
                "error": str(chunk.error),
                "error_type": type(chunk.error).__name__,
                "skipped_bytes": len(chunk.data),
            }
            print(json.dumps(record) if args.json else _corrupt_text(record))
            continue
        navdata = decode_navdata(chunk.data)
        packets += 1
        bad_checksums += not navdata.checksum_ok
        if args.json:
            print(json.dumps(navdata_record(navdata, chunk.offset)))
        else:
            print(_navdata_text(navdata, chunk.offset))
    if not args.json:
        print(
            f"{path}: {packets} packets ({bad_checksums} with a bad checksum), "
            f"{corrupt} corrupt pieces skipped ({skipped} bytes)"
        )
    return 0 if packets else 1


def navdata_record(navdata: Navdata, offset: int | None = None) -> dict[str, Any]:
    """One packet as JSON-ready data.

    Keys: ``offset`` (when given), ``sequence``, ``vision_flag``, ``checksum_ok``, ``checksum``,
    ``state`` (flag name → bool), ``options`` (names in order, ``"tag_<n>"`` when unknown) and
    each option under its name: decoded fields in SI units and the drone's axes (bytes fields
    left out; non-finite floats as ``null``), or ``{"tag", "size"}`` for an opaque option.
    """
    record: dict[str, Any] = {} if offset is None else {"offset": offset}
    record.update(
        sequence=navdata.sequence,
        vision_flag=navdata.vision_flag,
        checksum_ok=navdata.checksum_ok,
        checksum=navdata.checksum,
        state=state_dict(navdata.state),
        options=navdata.option_names,
    )
    for option in navdata.options:
        if isinstance(option, OpaqueOption):
            record[option.name] = {"tag": option.tag, "size": 4 + len(option.payload)}
            continue
        fields = {
            f.name: _jsonable(getattr(option, f.name))
            for f in dataclasses.fields(option)
            if not isinstance(getattr(option, f.name), bytes)
        }
        if isinstance(option, DemoOption):
            fields.update(
                ctrl_major=option.ctrl_major, ctrl_minor=option.ctrl_minor, ctrl_name=option.ctrl_name
            )
        record[option_name(option.TAG)] = fields
    return record


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _navdata_text(navdata: Navdata, offset: int) -> str:
    on = [name for name, value in state_dict(navdata.state).items() if value]
    checksum = "ok" if navdata.checksum_ok else f"BAD ({navdata.checksum})"
    lines = [
        f"@{offset}: sequence {navdata.sequence}, vision flag {navdata.vision_flag}, "
        f"checksum {checksum}, state {navdata.state:#010x} ({', '.join(on) or 'none'})",
        f"  options: {', '.join(navdata.option_names) or 'none'}",
    ]
    demo = navdata.demo
    if demo is not None:
        lines.append(
            f"  demo: {demo.ctrl_name}, battery {demo.battery_percent} %, "
            f"pitch {math.degrees(demo.pitch_rad):.3f}°, roll {math.degrees(demo.roll_rad):.3f}°, "
            f"yaw {math.degrees(demo.yaw_rad):.3f}°, altitude {demo.altitude_m:.3f} m"
        )
    return "\n".join(lines)


def _corrupt_text(record: dict[str, Any]) -> str:
    offset, skipped = record["offset"], record["skipped_bytes"]
    return f"@{offset}: corrupt, skipped {skipped} bytes: {record['error']}"
