"""``gcs record repair FILE``: a complete, indexed copy of what a damaged recording still holds."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from gcs import __version__
from gcs.errors import RecordingError
from gcs.record.mcapfile import McapContents, McapWriter, read_mcap


def repaired_path(path: Path) -> Path:
    """``flight.mcap`` → ``flight.repaired.mcap``."""
    return path.with_name(path.stem + ".repaired" + path.suffix)


def repair(path: str | Path, output: str | Path | None = None) -> dict:
    """Copy every message :func:`~gcs.record.mcapfile.read_mcap` salvages, with the metadata, into
    a new complete file (summary, indices, footer). The copy is written beside, then renamed into
    place, so that a failure leaves no half-written file.

    Returns:
        ``input``, ``output``, ``messages`` copied, ``channels``, and the damage found.

    Raises:
        RecordingError: the input is not an MCAP file, or the output cannot be written.
    """
    path = Path(path)
    output = repaired_path(path) if output is None else Path(output)
    if output.resolve() == path.resolve():
        raise RecordingError(f"{output}: the copy must not overwrite the recording it repairs")
    contents = McapContents()
    partial = output.with_name(output.name + ".partial")
    messages = 0
    try:
        with open(partial, "wb") as file:
            writer = McapWriter(file, library=f"gcs {__version__} (repair)")
            channel_ids: dict[int, int] = {}
            schema_ids: dict[int, int] = {}
            for message in read_mcap(path, contents):
                old = message.channel.id
                if old not in channel_ids:
                    schema = message.schema
                    if schema is not None and schema.id not in schema_ids:
                        schema_ids[schema.id] = writer.add_schema(schema.name, schema.encoding, schema.data)
                    channel_ids[old] = writer.add_channel(message.channel.topic, message.channel.message_encoding,
                                                          0 if schema is None else schema_ids[schema.id],
                                                          message.channel.metadata)
                writer.add_message(channel_ids[old], message.log_time_ns, message.data, message.publish_time_ns,
                                   message.sequence)
                messages += 1
            for name, values in contents.metadata.items():
                writer.add_metadata(name, values)
            writer.finish()
        os.replace(partial, output)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise RecordingError(f"cannot write {output}: {exc.strerror or exc}") from None
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return {"input": str(path), "output": str(output), "messages": messages, "channels": len(channel_ids),
            "damage": contents.stats.describe(), "bad_chunks": contents.stats.bad_chunks,
            "skipped_bytes": contents.stats.skipped_bytes, "truncated": contents.stats.truncated,
            "complete": contents.stats.complete}


def main(args: argparse.Namespace) -> int:
    result = repair(args.file, args.output)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['input']}: {result['damage']}; {result['messages']} messages on {result['channels']} "
              f"channels written to {result['output']}")
    return 0
