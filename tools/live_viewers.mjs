// N WebSocket viewers of a live page for a while: counts frames and bytes, and measures
// the latency from a row's arrival at the live view to its frame reaching the viewer
// (same machine, same clock). Prints one JSON line.
//
// node --experimental-websocket tools/live_viewers.mjs --url ws://127.0.0.1:8787/ws --viewers 4 --seconds 600
const args = Object.fromEntries(
  process.argv.slice(2).reduce((acc, a, i, all) => (a.startsWith("--") ? [...acc, [a.slice(2), all[i + 1]]] : acc), []),
);
const url = args.url, n = Number(args.viewers ?? 4), seconds = Number(args.seconds ?? 60);
const lat = [];
let frames = 0, bytes = 0, snapshots = 0, closed = 0;
const sockets = [];
for (let i = 0; i < n; i++) {
  const ws = new WebSocket(url);
  ws.onmessage = (ev) => {
    const now = Date.now();
    frames++;
    bytes += ev.data.length;
    const m = JSON.parse(ev.data);
    if (m.type === "snapshot") snapshots++;
    if (m.type === "points" && i === 0) {
      for (const a of m.arrived_ms) if (lat.length < 2_000_000) lat.push(now - a);
    }
  };
  ws.onclose = () => { closed++; };
  sockets.push(ws);
}
setTimeout(() => {
  for (const s of sockets) s.close();
  lat.sort((a, b) => a - b);
  const q = (p) => (lat.length ? lat[Math.min(lat.length - 1, Math.floor(p * lat.length))] : null);
  console.log(JSON.stringify({
    viewers: n, seconds, frames, bytes, snapshots, closed_early: closed,
    latency_ms: { p50: q(0.5), p99: q(0.99), max: q(1), samples: lat.length },
  }));
  process.exit(0);
}, seconds * 1000);
