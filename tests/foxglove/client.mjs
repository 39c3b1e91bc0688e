// A real Foxglove client (@foxglove/ws-protocol) on a bridge: subscribes to every advertised channel whose topic
// matches --topics (a regular expression, default all) and prints, after --seconds of receiving, one JSON line:
// {"channels": {topic: {"schema": name, "encoding": enc, "count": n, "hz": rate, "first": payload-for-json}}}.
// Rates count from each channel's first message, by this process's clock. Exit 2 when the connection fails.
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const args = Object.fromEntries(process.argv.slice(2).reduce((acc, a, i, all) => {
  if (a.startsWith("--")) acc.push([a.slice(2), all[i + 1]]);
  return acc;
}, []));
const url = args.url ?? "ws://127.0.0.1:8765";
const seconds = Number(args.seconds ?? 3);
const pattern = new RegExp(args.topics ?? ".*");

// foxglove-sdk's server (0.30) negotiates "foxglove.sdk.v1", the ws-protocol's messages under the SDK's name; the
// library's own "foxglove.websocket.v1" is offered too, for a server of the older name.
const subprotocols = ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL];
const client = new FoxgloveClient({ ws: new WebSocket(url, subprotocols) });
const channels = new Map(); // subscription id -> stats
let started = null;

client.on("error", (err) => { console.error(`client: ${err?.message ?? err}`); process.exit(2); });
client.on("advertise", (advertised) => {
  for (const ch of advertised) {
    if (!pattern.test(ch.topic)) continue;
    const id = client.subscribe(ch.id);
    channels.set(id, { topic: ch.topic, schema: ch.schemaName, encoding: ch.encoding, count: 0, t0: null, t1: null,
                       first: null });
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const s = channels.get(subscriptionId);
  if (!s) return;
  const now = performance.now();
  if (started === null) {
    started = now;
    setTimeout(report, seconds * 1000);
  }
  s.t0 ??= now;
  s.t1 = now;
  s.count += 1;
  if (s.first === null && s.encoding === "json") {
    s.first = JSON.parse(new TextDecoder().decode(data));
  }
});

function report() {
  const out = {};
  for (const s of channels.values()) {
    const span = (s.t1 - s.t0) / 1000;
    out[s.topic] = { schema: s.schema, encoding: s.encoding, count: s.count,
                     hz: s.count > 1 && span > 0 ? (s.count - 1) / span : 0, first: s.first };
  }
  console.log(JSON.stringify({ channels: out }));
  client.close();
  process.exit(0);
}
