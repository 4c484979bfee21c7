// Decode every message of a bag with the JavaScript stack Foxglove uses:
// @mcap/core (indexed reader) + @foxglove/rosmsg (parses the ros2msg schema text)
// + @foxglove/rosmsg2-serialization (CDR). Prints one JSON line: the header, schemas,
// channels and summary statistics, counts per topic, and the first message of each topic
// (bigints as strings).
// Usage: NODE_PATH=<dir>/node_modules node tools/decode_bag_js.mjs BAG.mcap
import { createRequire } from 'node:module';
import { open } from 'node:fs/promises';
import path from 'node:path';

const require = createRequire(path.join(process.env.NODE_PATH || process.cwd(), 'x.js'));
const { McapIndexedReader } = require('@mcap/core');
const fzstd = require('fzstd');
const { parse } = require('@foxglove/rosmsg');
const { MessageReader } = require('@foxglove/rosmsg2-serialization');

const file = await open(process.argv[2], 'r');
const readable = {
  size: async () => BigInt((await file.stat()).size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await file.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, size) => fzstd.decompress(data, new Uint8Array(Number(size))) },
});
const decoders = new Map();
const counts = {};
const first = {};
for await (const msg of reader.readMessages()) {
  const channel = reader.channelsById.get(msg.channelId);
  const schema = reader.schemasById.get(channel.schemaId);
  if (!decoders.has(schema.id)) {
    decoders.set(schema.id, new MessageReader(parse(new TextDecoder().decode(schema.data), { ros2: true })));
  }
  const decoded = decoders.get(schema.id).readMessage(msg.data);
  counts[channel.topic] = (counts[channel.topic] || 0) + 1;
  if (!(channel.topic in first)) first[channel.topic] = decoded;
}
await file.close();
console.log(JSON.stringify({
  profile: reader.header.profile,
  library: reader.header.library,
  schemas: [...reader.schemasById.values()].map((s) => [s.name, s.encoding, s.data.length]),
  channels: [...reader.channelsById.values()].map((c) => [c.topic, c.messageEncoding,
    Object.fromEntries(c.metadata)['topic_type_hash'] !== undefined]),
  statistics_message_count: Number(reader.statistics.messageCount),
  counts,
  first,
},
  (k, v) => (typeof v === 'bigint' ? v.toString() : ArrayBuffer.isView(v) ? Array.from(v) : v)));
