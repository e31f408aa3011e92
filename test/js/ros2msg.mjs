// The ROS 2 message decoding Foxglove's app uses, shared by decode_cdr.mjs and
// read_mcap.mjs: @foxglove/rosmsg parses the `ros2msg` schema text (in its ros2 mode),
// @foxglove/rosmsg2-serialization's MessageReader decodes CDR payloads against it.
import { createRequire } from 'node:module';

const require = createRequire(import.meta.url);
const { parse: parseMessageDefinition } = require('@foxglove/rosmsg');
const { MessageReader } = require('@foxglove/rosmsg2-serialization');

// A MessageReader for the schema text of a `ros2msg` schema (its readMessage(bytes)
// returns the decoded message).
export function ros2MessageReader(schemaText) {
  return new MessageReader(parseMessageDefinition(schemaText, { ros2: true }));
}
