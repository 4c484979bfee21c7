// Read a bag with the JS reader Foxglove uses (@mcap/core), print a JSON summary.
// Usage (from a directory where `npm install @mcap/core fzstd` was run):
//   NODE_PATH=.../node_modules node tools/check_bag_js.mjs BAG.mcap
import { createRequire } from 'node:module';
import { open } from 'node:fs/promises';
import path from 'node:path';

const require = createRequire(path.join(process.env.NODE_PATH || process.cwd(), 'x.js'));
const { McapIndexedReader } = require('@mcap/core');
const fzstd = require('fzstd');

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
const counts = {};
let n = 0;
for await (const msg of reader.readMessages()) {
  const topic = reader.channelsById.get(msg.channelId).topic;
  counts[topic] = (counts[topic] || 0) + 1;
  n += 1;
}
console.log(JSON.stringify({
  profile: reader.header.profile,
  library: reader.header.library,
  schemas: [...reader.schemasById.values()].map((s) => [s.name, s.encoding, s.data.length]),
  channels: [...reader.channelsById.values()].map((c) => [c.topic, c.messageEncoding,
    Object.fromEntries(c.metadata)['topic_type_hash'] !== undefined]),
  statistics_message_count: Number(reader.statistics.messageCount),
  messages_read: n,
  counts,
}));
await file.close();
