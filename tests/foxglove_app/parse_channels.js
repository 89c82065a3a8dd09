// Runs the Foxglove app's own channel parser on the channels of a recording, given as JSON.
//
// usage: node parse_channels.js CHUNK CHANNELS.json
//   CHUNK: the webpack chunk of the npm package @foxglove/studio-base (the open-source Foxglove
//   Studio's build) that holds packages/mcap-support (parseJsonSchema, parseChannel); fetched
//   from the registry by tests/test_foxglove_app.py, not kept here.
//   CHANNELS.json: [{topic, messageEncoding, schema: {name, encoding, data (base64)} | null,
//   message: first message (base64) | null}]
// prints [{topic, ok, datatypes, decoded} | {topic, ok: false, error}] as JSON.
//
// The parser's module is cut out of the chunk between its CONCATENATED MODULE markers and run
// with stand-ins for the modules webpack would link in (protobuf, flatbuffers, ros): json and
// msgpack channels never reach them; base64 is the real @protobufjs/base64.
const fs = require("node:fs");
const vm = require("node:vm");
const [chunkPath, channelsPath] = process.argv.slice(2);
const lines = fs.readFileSync(chunkPath, "utf8").split("\n");
const start = lines.findIndex((l) => l.includes("CONCATENATED MODULE: ../mcap-support/src/parseJsonSchema.ts"));
const end = lines.findIndex((l) => l.includes("CONCATENATED MODULE: ../mcap-support/src/index.ts"));
if (start < 0 || end < start) throw new Error("parser not found in the chunk");
const body = lines.slice(start, end).join("\n");
const stub = new Proxy(function () {}, { get: (_t, p) => (p === Symbol.toPrimitive ? () => "" : stub), apply: () => stub, construct: () => stub });
const req = () => stub;
req.n = (m) => () => m;
req.e = () => Promise.resolve();
req.t = () => stub;
const make = vm.runInThisContext(`(function (__webpack_require__, base64, log_src) { ${body}\n; return { parseChannel, parseJsonSchema }; })`);
const { parseChannel } = make(req, require("@protobufjs/base64"), stub);  // NODE_PATH: where it is installed
const channels = JSON.parse(fs.readFileSync(channelsPath, "utf8"));
const out = [];
for (const ch of channels) {
  const schema = ch.schema && { name: ch.schema.name, encoding: ch.schema.encoding, data: Buffer.from(ch.schema.data, "base64") };
  try {
    const parsed = parseChannel({ messageEncoding: ch.messageEncoding, schema });
    let decoded = null;
    if (ch.message) decoded = parsed.deserialize(Buffer.from(ch.message, "base64"));
    out.push({ topic: ch.topic, ok: true, datatypes: parsed.datatypes.size, decoded: decoded != null });
  } catch (err) {
    out.push({ topic: ch.topic, ok: false, error: String(err.message || err) });
  }
}
console.log(JSON.stringify(out));
