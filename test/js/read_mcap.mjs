// Read ROS 2 MCAP files with Foxglove's own readers and print what they saw, as JSON.
//
//   node read_mcap.mjs FILE.mcap [FILE.mcap ...]
//
// The readers are the packages Foxglove's app decodes ROS 2 recordings with: @mcap/core
// (McapIndexedReader for a file with a summary, McapStreamReader for a linear read),
// @mcap/support (its zstd/lz4/bz2 decompressors), @foxglove/rosmsg (the `ros2msg` schema
// parser, in its ros2 mode) and @foxglove/rosmsg2-serialization (the CDR MessageReader),
// both through ros2msg.mjs.
// Every message of every channel is decoded; the output lists, per file, the header, the
// summary statistics, the `rosbag2` metadata records and, per channel, its schema,
// encodings, metadata, the number of messages decoded, the decoding errors and the first
// and last decoded messages. test/test_foreign_readers.py makes the assertions.
import { readFileSync } from 'node:fs';

import { McapIndexedReader, McapStreamReader } from '@mcap/core';
import { loadDecompressHandlers } from '@mcap/support';

import { ros2MessageReader } from './ros2msg.mjs';

const MAX_ERRORS = 5;

// JSON-safe copy of a decoded message: bigint -> number (string beyond 2^53), typed
// arrays -> arrays, non-finite floats -> strings (JSON has no NaN or Infinity).
function plain(value) {
  if (typeof value === 'bigint') {
    return Number.isSafeInteger(Number(value)) ? Number(value) : value.toString();
  }
  if (typeof value === 'number') return Number.isFinite(value) ? value : String(value);
  if (ArrayBuffer.isView(value)) return Array.from(value, plain);
  if (Array.isArray(value)) return value.map(plain);
  if (value !== null && typeof value === 'object') {
    const out = {};
    for (const [k, v] of Object.entries(value)) out[k] = plain(v);
    return out;
  }
  return value;
}

function channelDecoder(channel, schemasById) {
  const schema = schemasById.get(channel.schemaId);
  if (schema === undefined) throw new Error(`channel ${channel.topic}: no schema ${channel.schemaId}`);
  if (channel.messageEncoding !== 'cdr') {
    throw new Error(`channel ${channel.topic}: message encoding ${channel.messageEncoding}`);
  }
  if (schema.encoding !== 'ros2msg') {
    throw new Error(`channel ${channel.topic}: schema encoding ${schema.encoding}`);
  }
  const reader = ros2MessageReader(new TextDecoder().decode(schema.data));
  return { schema, reader };
}

function newEntry(channel, schema) {
  return {
    topic: channel.topic,
    schema_name: schema?.name ?? null,
    schema_encoding: schema?.encoding ?? null,
    message_encoding: channel.messageEncoding,
    metadata: Object.fromEntries(channel.metadata),
    count: 0,
    errors: [],
    error_count: 0,
    first: null,
    last: null,
    first_log_time: null,
    last_log_time: null,
    stamp_equals_log_time: 0,
  };
}

function decodeInto(entry, decoder, message) {
  try {
    const msg = decoder.reader.readMessage(message.data);
    if (entry.count === 0) {
      entry.first = plain(msg);
      entry.first_log_time = message.logTime.toString();
    }
    entry.last = msg;
    entry.last_log_time = message.logTime.toString();
    entry.count += 1;
    const stamp = msg?.header?.stamp;
    if (stamp !== undefined) {
      const ns = BigInt(stamp.sec) * 1000000000n + BigInt(stamp.nanosec);
      if (ns === message.logTime) entry.stamp_equals_log_time += 1;
    }
  } catch (err) {
    entry.error_count += 1;
    if (entry.errors.length < MAX_ERRORS) entry.errors.push(String(err));
  }
}

function finishEntries(entries) {
  return [...entries.values()].map((e) => ({ ...e, last: plain(e.last) }));
}

async function readIndexed(bytes, decompressHandlers) {
  const readable = {
    size: async () => BigInt(bytes.byteLength),
    read: async (offset, size) => bytes.subarray(Number(offset), Number(offset + size)),
  };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  const decoders = new Map();
  const entries = new Map();
  const problems = [];
  for (const channel of reader.channelsById.values()) {
    try {
      const decoder = channelDecoder(channel, reader.schemasById);
      decoders.set(channel.id, decoder);
      entries.set(channel.id, newEntry(channel, decoder.schema));
    } catch (err) {
      problems.push(String(err));
      entries.set(channel.id, newEntry(channel, reader.schemasById.get(channel.schemaId)));
    }
  }
  for await (const message of reader.readMessages()) {
    const decoder = decoders.get(message.channelId);
    if (decoder !== undefined) decodeInto(entries.get(message.channelId), decoder, message);
  }
  const rosbag2 = [];
  for await (const record of reader.readMetadata({ name: 'rosbag2' })) {
    rosbag2.push(Object.fromEntries(record.metadata));
  }
  const stats = reader.statistics;
  return {
    header: { profile: reader.header.profile, library: reader.header.library },
    statistics: stats === undefined ? null : {
      message_count: stats.messageCount.toString(),
      channel_message_counts: Object.fromEntries(
        [...stats.channelMessageCounts].map(([id, n]) => [String(id), n.toString()])),
    },
    chunk_count: reader.chunkIndexes.length,
    compression: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
    rosbag2_metadata: rosbag2,
    problems,
    channels: finishEntries(entries),
  };
}

function readStream(bytes, decompressHandlers) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(bytes);
  const schemas = new Map();
  const decoders = new Map();
  const entries = new Map();
  const problems = [];
  let header = null;
  let footer = false;
  for (let record; (record = reader.nextRecord()) !== undefined;) {
    if (record.type === 'Header') header = { profile: record.profile, library: record.library };
    else if (record.type === 'Schema') schemas.set(record.id, record);
    else if (record.type === 'Channel' && !entries.has(record.id)) {
      try {
        const decoder = channelDecoder(record, schemas);
        decoders.set(record.id, decoder);
        entries.set(record.id, newEntry(record, decoder.schema));
      } catch (err) {
        problems.push(String(err));
        entries.set(record.id, newEntry(record, schemas.get(record.schemaId)));
      }
    } else if (record.type === 'Message') {
      const decoder = decoders.get(record.channelId);
      if (decoder !== undefined) decodeInto(entries.get(record.channelId), decoder, record);
    } else if (record.type === 'Footer') footer = true;
  }
  return {
    header, footer, done: reader.done(), bytes_left: reader.bytesRemaining(), problems,
    channels: finishEntries(entries),
  };
}

async function main() {
  const files = process.argv.slice(2);
  if (files.length === 0) {
    console.error('usage: node read_mcap.mjs FILE.mcap [FILE.mcap ...]');
    process.exit(2);
  }
  const decompressHandlers = await loadDecompressHandlers();
  const out = {};
  for (const file of files) {
    const bytes = new Uint8Array(readFileSync(file));
    out[file] = {
      indexed: await readIndexed(bytes, decompressHandlers),
      stream: readStream(bytes, decompressHandlers),
    };
  }
  process.stdout.write(JSON.stringify(out));
}

main().catch((err) => {
  console.error(err?.stack ?? String(err));
  process.exit(1);
});
