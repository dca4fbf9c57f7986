// Reads an MCAP file with Foxglove's own reader (npm @mcap/core, with @mcap/support's zstd) and
// prints, as JSON, what each of its two readers found: topic -> {schema, messages}.
//   node read_mcap.mjs FILE
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import { open, readFile } from "node:fs/promises";

const path = process.argv[2];
const decompressHandlers = await loadDecompressHandlers();

function count(found, channel, schemas) {
  const entry = (found[channel.topic] ??= { schema: schemas.get(channel.schemaId)?.name ?? null, messages: 0 });
  entry.messages += 1;
}

// Streaming: record by record from the start, every CRC checked, as after a crash.
const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
stream.append(await readFile(path));
const streamed = {};
const channels = new Map();
const schemas = new Map();
let record;
while ((record = stream.nextRecord()) !== undefined) {
  if (record.type === "Schema") schemas.set(record.id, record);
  else if (record.type === "Channel") channels.set(record.id, record);
  else if (record.type === "Message") count(streamed, channels.get(record.channelId), schemas);
}

// Indexed: the summary, the chunk indexes, messages in log-time order.
const handle = await open(path, "r");
const indexed = {};
let metadata = [];
try {
  const reader = await McapIndexedReader.Initialize({ readable: new FileHandleReadable(handle), decompressHandlers });
  let last = -1n;
  for await (const message of reader.readMessages()) {
    if (message.logTime < last) throw new Error("messages out of log-time order");
    last = message.logTime;
    count(indexed, reader.channelsById.get(message.channelId), reader.schemasById);
  }
  for await (const m of reader.readMetadata()) metadata.push(m.name);
  var statistics = Number(reader.statistics?.messageCount ?? -1);
} finally {
  await handle.close();
}
console.log(JSON.stringify({ streamed, indexed, metadata, statistics, done: stream.done() }));
