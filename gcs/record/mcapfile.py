"""MCAP files that survive a crash: a writer of self-contained chunks and a reader that salvages.

The format is MCAP (https://mcap.dev), which Foxglove and the ROS 2 tools open; the records are
the ``mcap`` package's. Two things are ours, both for flights that end badly:

- **Writing** (:class:`McapWriter`): every chunk starts with the schemas and channels of the
  messages it holds, so that any chunk can be read without the others (a chunk lost to a crash or
  a flipped byte takes only its own messages with it), and :meth:`McapWriter.flush` closes the
  chunk in progress and hands it to the OS, so that a process killed at any moment loses only
  what came after the last flush. :meth:`McapWriter.finish` writes the summary and footer that
  indexed readers use.
- **Reading** (:func:`read_mcap`): record by record from the start, with no need for a summary or
  footer (the normal state after a crash), every chunk's CRC checked. A damaged chunk is skipped
  and counted; a record whose length cannot be right (a cut file, a corrupt length) makes the
  reader look for the next chunk that parses and checks out, and count the bytes it skipped. It
  never reads a record larger than ``MAX_RECORD_BYTES`` and never raises for damage: only for a
  file that is not an MCAP at all.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import mmap
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import breakup_chunk

from gcs.errors import RecordingError

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
MAX_RECORD_BYTES = 256 << 20  # no record of ours comes near this; a bigger length is damage
CHUNK_BYTES = 512 << 10  # a chunk is closed at this size (or at the writer's flush)
_RECORD_HEAD = struct.Struct("<BQ")


# ------------------------------------------------------------------------------------------------
# Writing


class McapWriter:
    """Writes an MCAP file of self-contained, compressed chunks (module docstring).

    Not thread-safe: one thread writes (the recorder's).

    Args:
        stream: a binary file open for writing (positioned at its start).
        profile: the Header's profile.
        library: the Header's library (who wrote the file).
        chunk_bytes: uncompressed size at which a chunk is closed.
        compression: ``"zstd"`` or ``""``.
    """

    def __init__(self, stream: BinaryIO, *, profile: str = "", library: str = "gcs",
                 chunk_bytes: int = CHUNK_BYTES, compression: str = "zstd") -> None:
        if compression not in ("zstd", ""):
            raise ValueError(f"compression must be 'zstd' or '', got {compression!r}")
        self._stream = stream
        self._chunk_bytes = chunk_bytes
        self._compression = compression
        self._compressor = zstandard.ZstdCompressor(level=3) if compression else None
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk = RecordBuilder()
        self._chunk_channels: set[int] = set()
        self._chunk_indices: dict[int, list[tuple[int, int]]] = {}
        self._chunk_start = self._chunk_end = 0
        self._chunk_messages = 0
        self._chunk_index_records: list[ChunkIndex] = []
        self._metadata_index: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}
        self._start_time: int | None = None
        self._end_time = 0
        self._metadata_count = 0
        self._finished = False
        stream.write(MAGIC)
        builder = RecordBuilder()
        Header(profile=profile, library=library).write(builder)
        stream.write(builder.end())

    @property
    def position(self) -> int:
        """Bytes written to the stream so far (the chunk in progress not included)."""
        return self._stream.tell()

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        self._schemas[schema_id] = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        return schema_id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int = 0,
                    metadata: dict[str, str] | None = None) -> int:
        if schema_id and schema_id not in self._schemas:
            raise ValueError(f"unknown schema id {schema_id}")
        channel_id = len(self._channels) + 1
        self._channels[channel_id] = Channel(id=channel_id, topic=topic, message_encoding=message_encoding,
                                             schema_id=schema_id, metadata=dict(metadata or {}))
        return channel_id

    def add_message(self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None,
                    sequence: int = 0) -> None:
        """Add one message to the chunk in progress (closed once it is ``chunk_bytes`` long)."""
        if channel_id not in self._channels:
            raise ValueError(f"unknown channel id {channel_id}")
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time_ns
        self._chunk_start = min(self._chunk_start, log_time_ns)
        self._chunk_end = max(self._chunk_end, log_time_ns)
        self._chunk_indices.setdefault(channel_id, []).append((log_time_ns, self._chunk.count))
        self._chunk_channels.add(channel_id)
        Message(channel_id=channel_id, sequence=sequence, log_time=log_time_ns,
                publish_time=log_time_ns if publish_time_ns is None else publish_time_ns, data=data).write(self._chunk)
        self._chunk_messages += 1
        self._message_counts[channel_id] = self._message_counts.get(channel_id, 0) + 1
        self._start_time = log_time_ns if self._start_time is None else min(self._start_time, log_time_ns)
        self._end_time = max(self._end_time, log_time_ns)
        if self._chunk.count >= self._chunk_bytes:
            self._close_chunk()

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A Metadata record (between chunks, as the format wants it)."""
        self._close_chunk()
        builder = RecordBuilder()
        Metadata(name=name, metadata=dict(values)).write(builder)
        data = builder.end()
        self._metadata_index.append(MetadataIndex(offset=self._stream.tell(), length=len(data), name=name))
        self._stream.write(data)
        self._metadata_count += 1

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS: a process killed after this
        loses nothing written before it (an OS crash may: this does not fsync)."""
        self._close_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The data end, the summary (schemas, channels, statistics, indices) and the footer."""
        if self._finished:
            return
        self._close_chunk()
        builder = RecordBuilder()
        DataEnd(data_section_crc=0).write(builder)
        self._stream.write(builder.end())
        summary_start = self._stream.tell()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records) -> None:
            records = list(records)
            if not records:
                return
            start = summary_start + builder.count
            for record in records:
                record.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=start,
                                         group_length=summary_start + builder.count - start))

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [Statistics(
            message_count=sum(self._message_counts.values()), schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0, metadata_count=self._metadata_count,
            chunk_count=len(self._chunk_index_records), message_start_time=self._start_time or 0,
            message_end_time=self._end_time, channel_message_counts=dict(self._message_counts))])
        group(Opcode.CHUNK_INDEX, self._chunk_index_records)
        group(Opcode.METADATA_INDEX, self._metadata_index)
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._stream.write(summary)
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(builder)
        self._stream.write(builder.end())
        self._stream.write(MAGIC)
        self._stream.flush()
        self._finished = True

    def _close_chunk(self) -> None:
        if self._chunk_messages == 0:
            return
        # The chunk's own copy of the schemas and channels it uses, ahead of its messages.
        head = RecordBuilder()
        schema_ids = sorted({self._channels[c].schema_id for c in self._chunk_channels} - {0})
        for schema_id in schema_ids:
            self._schemas[schema_id].write(head)
        for channel_id in sorted(self._chunk_channels):
            self._channels[channel_id].write(head)
        prefix = head.end()
        body = prefix + self._chunk.end()
        data = self._compressor.compress(body) if self._compressor else body
        chunk = Chunk(compression=self._compression, data=data, message_start_time=self._chunk_start,
                      message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(body),
                      uncompressed_size=len(body))
        builder = RecordBuilder()
        chunk.write(builder)
        chunk_offset = self._stream.tell()
        chunk_length = builder.count
        index_offsets: dict[int, int] = {}
        for channel_id, records in sorted(self._chunk_indices.items()):
            index_offsets[channel_id] = chunk_offset + builder.count
            MessageIndex(channel_id=channel_id, records=[(t, o + len(prefix)) for t, o in records]).write(builder)
        self._stream.write(builder.end())
        self._chunk_index_records.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end, chunk_start_offset=chunk_offset,
            chunk_length=chunk_length, message_index_offsets=index_offsets,
            message_index_length=self._stream.tell() - chunk_offset - chunk_length, compression=self._compression,
            compressed_size=len(data), uncompressed_size=len(body)))
        self._chunk_channels.clear()
        self._chunk_indices = {}
        self._chunk_messages = 0


# ------------------------------------------------------------------------------------------------
# Reading what is there


@dataclasses.dataclass
class ReadStats:
    """What reading a file found.

    Attributes:
        chunks: chunks read.
        bad_chunks: chunks skipped (CRC mismatch, undecodable, cut short).
        skipped_bytes: bytes passed over to find the next good record after damage.
        truncated: the file ended inside a record (a cut file, or a crash while writing).
        complete: the file has its footer and closing magic (it was finished).
        unknown_channels: messages whose channel was never defined (their chunk's copy was lost).
    """

    chunks: int = 0
    bad_chunks: int = 0
    skipped_bytes: int = 0
    truncated: bool = False
    complete: bool = False
    unknown_channels: int = 0

    @property
    def damaged(self) -> bool:
        return bool(self.bad_chunks or self.skipped_bytes or self.truncated or self.unknown_channels)

    def describe(self) -> str:
        parts = []
        if self.bad_chunks:
            parts.append(f"{self.bad_chunks} damaged chunk(s) skipped")
        if self.skipped_bytes:
            parts.append(f"{self.skipped_bytes} bytes passed over")
        if self.truncated:
            parts.append("cut short")
        elif not self.complete:
            parts.append("no footer")
        if self.unknown_channels:
            parts.append(f"{self.unknown_channels} message(s) of unknown channels")
        return ", ".join(parts) or "intact"


@dataclasses.dataclass(frozen=True)
class McapMessage:
    """One message as read: its channel (with its schema), times [ns] and bytes."""

    channel: Channel
    schema: Schema | None
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


@dataclasses.dataclass
class McapContents:
    """Everything :func:`read_mcap` yields besides the messages, filled in as it reads.

    Attributes:
        header: the file's Header, if it was readable.
        channels: channel id → Channel, as defined so far.
        schemas: schema id → Schema, as defined so far.
        metadata: name → values of the Metadata records read so far.
        stats: the damage found.
    """

    header: Header | None = None
    channels: dict[int, Channel] = dataclasses.field(default_factory=dict)
    schemas: dict[int, Schema] = dataclasses.field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    stats: ReadStats = dataclasses.field(default_factory=ReadStats)


def read_mcap(path: str | os.PathLike, contents: McapContents | None = None) -> Iterator[McapMessage]:
    """The messages of an MCAP file in file order (for our writer: log-time order), salvaging
    what damage allows (module docstring); ``contents`` collects the rest as the reading goes.

    Raises:
        RecordingError: the file does not exist, is empty, or is not an MCAP file.
    """
    contents = McapContents() if contents is None else contents
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise RecordingError(f"{path}: {exc.strerror or exc}") from None
    if path.is_dir():
        raise RecordingError(f"{path}: a directory, not an MCAP file")
    if size < len(MAGIC):
        raise RecordingError(f"{path}: {'empty' if size == 0 else f'{size} bytes'}, not an MCAP file")
    with open(path, "rb") as file, mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as data:
        if data[:len(MAGIC)] != MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
        yield from _walk(data, contents)


def _walk(data: mmap.mmap, contents: McapContents) -> Iterator[McapMessage]:
    """Record by record; slices of the map are copies, so nothing holds the map open."""
    stats, pos, end = contents.stats, len(MAGIC), len(data)
    while pos < end:
        if end - pos < _RECORD_HEAD.size:
            stats.truncated = True  # a record's head cut off
            break
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        body_start = pos + _RECORD_HEAD.size
        if length > min(end - body_start, MAX_RECORD_BYTES):
            # A cut file, or a corrupt length: carry on at the next chunk that checks out, if any.
            pos = _resync(data, pos + 1, contents)
            if pos >= end:
                stats.truncated = True
            continue
        body = data[body_start:body_start + length]
        pos = body_start + length
        if opcode == Opcode.FOOTER:
            stats.complete = data[pos:pos + len(MAGIC)] == MAGIC
            break
        if opcode == Opcode.CHUNK:
            yield from _read_chunk(body, contents)
        else:
            yield from _read_record(opcode, body, contents)


def _read_chunk(body: bytes, contents: McapContents) -> list[McapMessage]:
    """The messages of one chunk; none (and the chunk counted as damaged) when it does not check out."""
    try:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        if chunk.compression not in ("", "zstd", "lz4") or chunk.uncompressed_size > MAX_RECORD_BYTES:
            raise McapError(f"chunk with compression {chunk.compression!r}, {chunk.uncompressed_size} bytes")
        records = breakup_chunk(chunk, validate_crc=True)
    except Exception as exc:  # CRC, decompression, or a record cut inside: the chunk is lost, the file is not
        contents.stats.bad_chunks += 1
        log.debug("damaged chunk skipped: %s", exc)
        return []
    contents.stats.chunks += 1
    messages = []
    for record in records:
        messages += _read_record_object(record, contents)
    return messages


def _read_record(opcode: int, body: bytes, contents: McapContents) -> list[McapMessage]:
    stream = ReadDataStream(io.BytesIO(body))
    try:
        if opcode == Opcode.HEADER:
            contents.header = Header.read(stream)
            return []
        if opcode == Opcode.METADATA:
            metadata = Metadata.read(stream)
            contents.metadata[metadata.name] = dict(metadata.metadata)
            return []
        if opcode == Opcode.SCHEMA:
            return _read_record_object(Schema.read(stream), contents)
        if opcode == Opcode.CHANNEL:
            return _read_record_object(Channel.read(stream), contents)
        if opcode == Opcode.MESSAGE:
            return _read_record_object(Message.read(stream, len(body)), contents)
    except Exception as exc:  # a record cut inside or garbled: skip it
        contents.stats.skipped_bytes += len(body)
        log.debug("record %#x skipped: %s", opcode, exc)
    return []  # indices, statistics, attachments, unknown opcodes: nothing a reader of the data needs


def _read_record_object(record, contents: McapContents) -> list[McapMessage]:
    if isinstance(record, Schema):
        contents.schemas[record.id] = record
    elif isinstance(record, Channel):
        contents.channels[record.id] = record
    elif isinstance(record, Message):
        channel = contents.channels.get(record.channel_id)
        if channel is None:
            contents.stats.unknown_channels += 1
            return []
        return [McapMessage(channel, contents.schemas.get(channel.schema_id), record.log_time, record.publish_time,
                            record.sequence, bytes(record.data))]
    return []


def _resync(data: mmap.mmap, start: int, contents: McapContents) -> int:
    """The offset of the next chunk record that parses and checks out, from ``start`` on (the end
    of the data when there is none); the bytes passed over are counted."""
    end, pos = len(data), start
    while True:
        pos = data.find(b"\x06", pos, end)  # the chunk opcode
        if pos < 0 or end - pos < _RECORD_HEAD.size:
            contents.stats.skipped_bytes += end - start
            return end
        _, length = _RECORD_HEAD.unpack_from(data, pos)
        body_start = pos + _RECORD_HEAD.size
        if length <= min(end - body_start, MAX_RECORD_BYTES) and _chunk_checks_out(data[body_start:body_start + length]):
            contents.stats.skipped_bytes += pos - start
            return pos
        pos += 1


def _chunk_checks_out(body: bytes) -> bool:
    try:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        if chunk.compression not in ("", "zstd", "lz4") or chunk.uncompressed_size > MAX_RECORD_BYTES:
            return False
        breakup_chunk(chunk, validate_crc=True)
        return True
    except Exception:
        return False
