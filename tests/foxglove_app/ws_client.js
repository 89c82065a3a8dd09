// A Foxglove WebSocket client for the tests: the official @foxglove/ws-protocol client (npm) over the
// `ws` package, subscribing to every channel the server advertises.
//
//   node ws_client.js URL PLAN.json OUT.json   ->  what it received, one JSON object in OUT.json
//
// PLAN: {"duration_ms": N, "max_per_channel": M, "actions": [{"at_ms": T, "command": "play"|"pause",
//        "speed": 1.0, "seek_ns": "<decimal ns>"}]}. The 0.8.0 client has no playback control, so the
// PlaybackControlRequest (client binary opcode 3) and PlaybackState (server binary opcode 5) are
// written and read here as foxglove-sdk's protocol code lays them out (rust/foxglove/src/protocol/
// common/{client/playback_control_request,server/playback_state}.rs).
"use strict";

const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");
const fs = require("fs");

const [url, planPath, outPath] = process.argv.slice(2);
const plan = JSON.parse(fs.readFileSync(planPath, "utf8"));
const maxPerChannel = plan.max_per_channel ?? 100000;
const t0 = Date.now();
const out = { serverInfo: null, channels: {}, messages: [], playback: [], times: 0, errors: [], statuses: [] };
const counts = {};
const bySub = new Map();

// foxglove-sdk's server speaks the same protocol under the name foxglove.sdk.v1 and accepts only that
// name; the apps offer both (Lichtblick since its pull request 819), and so does this client.
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });

// Playback state (opcode 5) is not known to the 0.8.0 client: read it before the client sees the message.
const clientOnMessage = ws.onmessage;
ws.onmessage = (event) => {
  const d = event.data;
  if (d instanceof ArrayBuffer && d.byteLength > 0 && new Uint8Array(d)[0] === 5) {
    const v = new DataView(d);
    const idLen = v.getUint32(15, true);
    out.playback.push({
      t_ms: Date.now() - t0, status: v.getUint8(1), current_time: v.getBigUint64(2, true).toString(),
      speed: v.getFloat32(10, true), did_seek: v.getUint8(14) !== 0,
      request_id: Buffer.from(d, 19, idLen).toString("utf8"),
    });
    return;
  }
  clientOnMessage.call(ws, event);
};

client.on("serverInfo", (info) => { out.serverInfo = info; });
client.on("status", (s) => { out.statuses.push(s); });
client.on("error", (err) => { out.errors.push(String(err && err.message ? err.message : err)); });
client.on("time", () => { out.times += 1; });
client.on("advertise", (channels) => {
  for (const ch of channels) {
    out.channels[ch.topic] = { id: ch.id, encoding: ch.encoding, schemaName: ch.schemaName,
                               schemaEncoding: ch.schemaEncoding, schema: ch.schema };
    bySub.set(client.subscribe(ch.id), ch.topic);
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const topic = bySub.get(subscriptionId);
  counts[topic] = (counts[topic] ?? 0) + 1;
  if (counts[topic] > maxPerChannel) return;
  const bytes = Buffer.from(data.buffer, data.byteOffset, data.byteLength);
  out.messages.push({ t_ms: Date.now() - t0, topic, timestamp: timestamp.toString(), data: bytes.toString("utf8") });
});

function playback(action, k) {
  const id = `req-${k}`;
  const buf = Buffer.alloc(1 + 1 + 4 + 1 + 8 + 4 + id.length);
  let o = 0;
  buf.writeUInt8(3, o); o += 1;                                      // opcode: playback control request
  buf.writeUInt8(action.command === "pause" ? 1 : 0, o); o += 1;     // Play 0, Pause 1
  buf.writeFloatLE(action.speed ?? 1.0, o); o += 4;
  buf.writeUInt8(action.seek_ns !== undefined ? 1 : 0, o); o += 1;
  buf.writeBigUInt64LE(BigInt(action.seek_ns ?? 0), o); o += 8;
  buf.writeUInt32LE(id.length, o); o += 4;
  buf.write(id, o, "utf8");
  ws.send(buf);
}

client.on("open", () => {
  (plan.actions ?? []).forEach((action, k) => setTimeout(() => playback(action, k), action.at_ms));
  setTimeout(() => {
    out.counts = counts;
    fs.writeFileSync(outPath, JSON.stringify(out));
    ws.close();
    process.exit(0);
  }, plan.duration_ms);
});
ws.on("error", (err) => {
  process.stderr.write(`cannot connect to ${url}: ${err.message}\n`);
  process.exit(2);
});
