// Decode CDR payloads with Foxglove's own ROS 2 readers, as its app decodes a live
// `ros2msg` / `cdr` channel, and print the messages as JSON.
//
//   node decode_cdr.mjs < [{"schema": "<ros2msg text>", "payloads": ["<base64>", ...]}, ...]
//
// ros2msg.mjs: @foxglove/rosmsg parses the schema text (ros2 mode),
// @foxglove/rosmsg2-serialization's MessageReader decodes each payload.
// test/test_foxglove.py makes the assertions.
import { readFileSync } from 'node:fs';

import { ros2MessageReader } from './ros2msg.mjs';

function plain(value) {
  if (typeof value === 'bigint') return Number(value);
  if (ArrayBuffer.isView(value)) return Array.from(value, plain);
  if (Array.isArray(value)) return value.map(plain);
  if (value !== null && typeof value === 'object') {
    const out = {};
    for (const [k, v] of Object.entries(value)) out[k] = plain(v);
    return out;
  }
  return value;
}

const channels = JSON.parse(readFileSync(0, 'utf8'));
const out = channels.map(({ schema, payloads }) => {
  const reader = ros2MessageReader(schema);
  return payloads.map((b64) => plain(reader.readMessage(Buffer.from(b64, 'base64'))));
});
process.stdout.write(JSON.stringify(out));
