"""The MCAP writer and the salvaging reader: round trips, other readers, and every kind of damage."""

from __future__ import annotations

import io
import random
import struct

import pytest
from mcap.reader import NonSeekingReader, make_reader

from gcs.errors import RecordingError
from gcs.record.mcapfile import MAGIC, MAX_RECORD_BYTES, McapContents, McapWriter, read_mcap

MESSAGES = 6000


def _write(path, flush_every: int = 500, finish: bool = True, messages: int = MESSAGES) -> None:
    with open(path, "wb") as file:
        writer = McapWriter(file, profile="test")
        schema = writer.add_schema("test.Counter", "jsonschema", b'{"type": "object"}')
        counter = writer.add_channel("/counter", "json", schema)
        noise = writer.add_channel("/noise", "application/octet-stream")
        writer.add_metadata("about", {"what": "a test"})
        rng = random.Random(0)
        for k in range(messages):
            if k % 2:
                writer.add_message(counter, 1_000_000 * k, b'{"k": %d}' % k)
            else:
                writer.add_message(noise, 1_000_000 * k, rng.randbytes(64))
            if k % flush_every == flush_every - 1:
                writer.flush()
        if finish:
            writer.finish()
        else:
            writer.flush()


@pytest.fixture
def complete(tmp_path):
    path = tmp_path / "complete.mcap"
    _write(path)
    return path


def _salvage(path) -> tuple[list, McapContents]:
    contents = McapContents()
    return list(read_mcap(path, contents)), contents


def test_round_trip_in_order_with_the_metadata(complete):
    messages, contents = _salvage(complete)
    assert len(messages) == MESSAGES
    assert [m.log_time_ns for m in messages] == [1_000_000 * k for k in range(MESSAGES)]
    assert {m.channel.topic for m in messages} == {"/counter", "/noise"}
    assert messages[1].schema.name == "test.Counter" and messages[1].data == b'{"k": 1}'
    assert messages[0].schema is None
    assert contents.metadata == {"about": {"what": "a test"}}
    assert contents.stats.complete and not contents.stats.damaged and contents.stats.chunks >= 12


def test_the_mcap_librarys_readers_read_it(complete):
    with open(complete, "rb") as file:
        reader = make_reader(file)
        summary = reader.get_summary()
        assert summary.statistics.message_count == MESSAGES
        assert sorted(c.topic for c in summary.channels.values()) == ["/counter", "/noise"]
        assert sum(1 for _ in reader.iter_messages(topics=["/counter"])) == MESSAGES // 2
        assert [m.metadata for m in reader.iter_metadata()] == [{"what": "a test"}]
    with open(complete, "rb") as file:
        assert sum(1 for _ in NonSeekingReader(file).iter_messages()) == MESSAGES


def test_every_chunk_reads_without_the_others(complete):
    """The chunks carry their own schemas and channels: cut every chunk but one out of the data
    section, and its messages are still read."""
    data = complete.read_bytes()
    with open(complete, "rb") as file:
        indices = make_reader(file).get_summary().chunk_indexes
    last = indices[-1]
    alone = MAGIC + data[last.chunk_start_offset:last.chunk_start_offset + last.chunk_length]
    path = complete.with_name("alone.mcap")
    path.write_bytes(alone)
    messages, contents = _salvage(path)
    assert len(messages) > 0 and contents.stats.unknown_channels == 0
    assert {m.channel.topic for m in messages} == {"/counter", "/noise"}


def test_a_file_cut_anywhere_gives_what_it_holds(tmp_path):
    path = tmp_path / "unfinished.mcap"
    # as a killed station leaves it: no summary, no footer; the usual 12 chunks, of 50 messages
    # each (not 500: each of the ~125 cuts is read whole)
    messages_written = MESSAGES // 10
    _write(path, flush_every=50, finish=False, messages=messages_written)
    data = path.read_bytes()
    previous = 0
    cut = tmp_path / "cut.mcap"
    for length in list(range(8, 200, 7)) + list(range(200, len(data) + 1, len(data) // 97)) + [len(data)]:
        cut.write_bytes(data[:length])
        messages, contents = _salvage(cut)
        assert len(messages) >= previous  # more file, never fewer messages
        assert [m.log_time_ns for m in messages] == sorted(m.log_time_ns for m in messages)
        previous = len(messages)
        assert not contents.stats.complete
    assert previous == messages_written  # all of it, though the file was never finished


def test_flipped_bytes_lose_their_chunks_only(complete):
    data = bytearray(complete.read_bytes())
    rng = random.Random(7)
    damaged = complete.with_name("flipped.mcap")
    for trial in range(20):
        copy = bytearray(data)
        for position in rng.sample(range(len(MAGIC), len(copy)), 3):
            copy[position] ^= 1 << rng.randrange(8)
        damaged.write_bytes(bytes(copy))
        messages, contents = _salvage(damaged)
        assert len(messages) >= MESSAGES * 0.5, (trial, contents.stats)
        assert len(messages) == MESSAGES or contents.stats.damaged


def test_a_corrupt_chunk_is_skipped_and_counted(complete):
    data = bytearray(complete.read_bytes())
    with open(complete, "rb") as file:
        second = make_reader(file).get_summary().chunk_indexes[1]
    data[second.chunk_start_offset + second.chunk_length - 10] ^= 0xFF  # inside its compressed records
    path = complete.with_name("corrupt.mcap")
    path.write_bytes(bytes(data))
    messages, contents = _salvage(path)
    assert contents.stats.bad_chunks == 1 and contents.stats.chunks >= 11
    assert MESSAGES - 1000 <= len(messages) < MESSAGES


def test_a_huge_bogus_length_is_passed_over_not_allocated(complete):
    data = bytearray(complete.read_bytes())
    with open(complete, "rb") as file:
        third = make_reader(file).get_summary().chunk_indexes[2]
    struct.pack_into("<Q", data, third.chunk_start_offset + 1, 2**63)  # the chunk's record length
    path = complete.with_name("bogus.mcap")
    path.write_bytes(bytes(data))
    messages, contents = _salvage(path)
    assert contents.stats.skipped_bytes > 0 and MESSAGES - 1000 <= len(messages) < MESSAGES
    assert MAX_RECORD_BYTES < 2**63


def test_unknown_records_and_channels_are_passed_over(tmp_path):
    path = tmp_path / "odd.mcap"
    buffer = io.BytesIO()
    writer = McapWriter(buffer, compression="")
    channel = writer.add_channel("/x", "json")
    writer.add_message(channel, 1, b"{}")
    writer.flush()
    buffer.write(struct.pack("<BQ", 0x80, 3) + b"abc")  # a record type of the future
    buffer.write(struct.pack("<BQHQQI", 0x05, 22, 99, 5, 5, 0))  # a message of a channel never defined
    writer.add_message(channel, 2, b"{}")
    writer.finish()
    path.write_bytes(buffer.getvalue())
    messages, contents = _salvage(path)
    assert [m.log_time_ns for m in messages] == [1, 2]
    assert contents.stats.unknown_channels == 1


@pytest.mark.parametrize(("content", "message"), [
    (b"", "empty"),
    (b"\x89MCA", "4 bytes"),
    (b"PaVE" + bytes(100), "not an MCAP file"),
    (b"%PDF-1.4 not a recording", "not an MCAP file"),
])
def test_what_is_not_an_mcap_file_says_so(tmp_path, content, message):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=message):
        list(read_mcap(path))


def test_missing_files_and_folders_say_so(tmp_path):
    with pytest.raises(RecordingError, match="No such file"):
        list(read_mcap(tmp_path / "nothing.mcap"))
    with pytest.raises(RecordingError, match="directory"):
        list(read_mcap(tmp_path))


def test_writer_refuses_what_it_cannot_write():
    writer = McapWriter(io.BytesIO())
    with pytest.raises(ValueError, match="channel"):
        writer.add_message(3, 0, b"")
    with pytest.raises(ValueError, match="schema"):
        writer.add_channel("/x", "json", schema_id=5)
    with pytest.raises(ValueError, match="compression"):
        McapWriter(io.BytesIO(), compression="brotli")
