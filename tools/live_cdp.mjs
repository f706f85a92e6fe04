// Drives headless Chromium over the DevTools protocol against a `pumpbench run --sim --live`
// page: checks through the DOM that the plots received data and the figures changed, that
// a control request without the token is refused and one with it works, that a page on
// another origin can neither read nor steer the run, measures the page's latency and
// render time, and saves a screenshot. With --mode replay (a `replay --live` page) it only
// checks that a page on another origin can neither read nor steer the replay.
//
// node --experimental-websocket tools/live_cdp.mjs --cdp-port P --url URL --token T \
//      --screenshot docs/live.png [--report report.json] [--settle-s 12] [--mode run|replay] \
//      [--title NAME]   (the header's recording name the screenshot must show)
// Needs Node 20.10+ (the WebSocket global) and nothing from npm.
import { writeFileSync } from "node:fs";
import { createServer } from "node:http";

const args = Object.fromEntries(
  process.argv.slice(2).reduce((acc, a, i, all) => (a.startsWith("--") ? [...acc, [a.slice(2), all[i + 1]]] : acc), []),
);
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const results = [];
function check(name, ok, detail = "") {
  results.push({ name, ok: !!ok, detail });
  console.log(`${ok ? "ok  " : "FAIL"} ${name}${detail ? ` — ${detail}` : ""}`);
}

async function target(port) {
  for (let i = 0; i < 50; i++) {
    try {
      const list = await (await fetch(`http://127.0.0.1:${port}/json/list`)).json();
      const page = list.find((t) => t.type === "page");
      if (page) return page.webSocketDebuggerUrl;
    } catch (e) { /* not up yet */ }
    await sleep(200);
  }
  throw new Error("no page target on the DevTools port");
}

// A page on another origin (another port of 127.0.0.1: the same machine, so the browser's
// Private Network Access rules do not help) that tries what a hostile site would: read
// the WebSocket, read /api/state, and steer with the requests a page may send without
// asking first (a text/plain fetch, a form) and with one that asks (JSON with the token).
function attackPage(live, token) {
  const host = new URL(live).host;
  return `<!doctype html><html><body><iframe name="sink"></iframe><script>
  const R = { wsOpen: false, wsFrames: 0, stateRead: false, preflighted: "not tried", done: false };
  const ws = new WebSocket("ws://${host}/ws");
  ws.onopen = () => { R.wsOpen = true; };
  ws.onmessage = () => { R.wsFrames++; };
  fetch("http://${host}/api/state").then((r) => r.text()).then(() => { R.stateRead = true; }).catch(() => {});
  const steer = (path, body) => {
    fetch("http://${host}" + path, { method: "POST", mode: "no-cors", headers: { "content-type": "text/plain" }, body }).catch(() => {});
    const f = document.createElement("form");
    f.method = "POST"; f.action = "http://${host}" + path; f.enctype = "text/plain"; f.target = "sink";
    const i = document.createElement("input"); i.name = body.slice(0, -2); i.value = body.slice(-2); f.appendChild(i);
    document.body.appendChild(f); f.submit();
  };
  steer("/api/control", JSON.stringify({ action: "stop" }));
  steer("/api/replay", JSON.stringify({ action: "pause" }));
  fetch("http://${host}/api/control", { method: "POST", headers: { "content-type": "application/json", "x-pumpbench-token": ${JSON.stringify(token)} },
    body: JSON.stringify({ action: "stop" }) }).then((r) => { R.preflighted = "sent: HTTP " + r.status; }).catch(() => { R.preflighted = "blocked"; });
  fetch("http://${host}/api/replay", { method: "POST", headers: { "content-type": "application/json", "x-pumpbench-token": ${JSON.stringify(token)} },
    body: JSON.stringify({ action: "seek", value: 0 }) }).catch(() => {});
  setTimeout(() => { R.done = true; }, 3000);
  window.R = R;
  </script></body></html>`;
}

async function serveAttack(live, token) {
  const server = createServer((req, res) => {
    res.writeHead(200, { "content-type": "text/html; charset=utf-8" });
    res.end(attackPage(live, token));
  });
  await new Promise((ok) => server.listen(0, "127.0.0.1", ok));
  return { server, url: `http://127.0.0.1:${server.address().port}/` };
}

/// The live server's state, read as a script (no Origin: not a browser page).
async function liveState(live) {
  return (await fetch(new URL("/api/state", live))).json();
}

async function main() {
  const ws = new WebSocket(await target(args["cdp-port"]));
  await new Promise((ok, err) => { ws.onopen = ok; ws.onerror = err; });
  let id = 0;
  const waiting = new Map();
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.id && waiting.has(m.id)) { waiting.get(m.id)(m); waiting.delete(m.id); }
  };
  const send = (method, params = {}) => new Promise((resolve, reject) => {
    const n = ++id;
    waiting.set(n, (m) => (m.error ? reject(new Error(`${method}: ${m.error.message}`)) : resolve(m.result)));
    ws.send(JSON.stringify({ id: n, method, params }));
  });
  const evaluate = async (expr) => {
    const r = await send("Runtime.evaluate", { expression: expr, awaitPromise: true, returnByValue: true });
    if (r.exceptionDetails) throw new Error(`${expr}: ${r.exceptionDetails.text}`);
    return r.result.value;
  };
  const dom = () => evaluate(`(() => {
    if (!document.body || !document.getElementById("plot-time")) return { loading: true };
    const d = Object.assign({}, document.body.dataset);
    d.plotTime = Number(document.getElementById("plot-time").dataset.points);
    d.plotLines = Number(document.getElementById("plot-lines").dataset.points);
    d.plotCycle = Number(document.getElementById("plot-cycle").dataset.points);
    d.samplesText = document.getElementById("f-samples").textContent;
    d.qavText = document.getElementById("f-qav-balance").textContent;
    d.logText = document.getElementById("log").textContent;
    d.canvases = document.querySelectorAll("canvas").length;
    return d;
  })()`);
  const waitFor = async (what, pred, seconds = 40) => {
    let d;
    for (let i = 0; i < seconds * 4; i++) {
      d = await dom();
      if (pred(d)) return d;
      await sleep(250);
    }
    check(what, false, JSON.stringify(d).slice(0, 400));
    return d;
  };

  await send("Page.enable");
  await send("Runtime.enable");
  await send("Performance.enable");
  await send("Emulation.setDeviceMetricsOverride", { width: 1400, height: 1000, deviceScaleFactor: 1, mobile: false });

  // A page on another origin first: it must get nothing and change nothing.
  if (args.mode === "replay") {
    // Slow, so that it is still playing (not at the end) when the other page is done.
    const r = await fetch(new URL("/api/replay", args.url), { method: "POST",
      headers: { "content-type": "application/json", "x-pumpbench-token": args.token },
      body: JSON.stringify({ action: "speed", value: 0.1 }) });
    check("the lab's script sets the replay's speed with the token", r.status === 200, `HTTP ${r.status}`);
    await sleep(500);
  }
  const before = await liveState(args.url);
  const attack = await serveAttack(args.url, args.token);
  await send("Page.navigate", { url: attack.url });
  let r = {};
  for (let i = 0; i < 40 && !r.done; i++) {
    await sleep(250);
    try { r = await evaluate("window.R ? Object.assign({}, window.R) : {}"); } catch (e) { r = {}; }
  }
  attack.server.close();
  check("another origin's page cannot open the live WebSocket", r.done && !r.wsOpen && r.wsFrames === 0, JSON.stringify(r));
  check("another origin's page cannot read /api/state", r.done && !r.stateRead);
  check("another origin's JSON request with the token is blocked (no preflight answer)", r.preflighted === "blocked", r.preflighted);
  await sleep(1000);
  const after = await liveState(args.url);
  if (args.mode === "replay") {
    check("the replay was not paused or moved back by the other page",
      after.replay && !after.replay.paused && after.replay.t_s > before.replay.t_s,
      `t ${before.replay && before.replay.t_s} → ${after.replay && after.replay.t_s}, paused ${after.replay && after.replay.paused}`);
  } else {
    const logs = JSON.stringify(after.logs || []);
    check("the run was not stopped by the other page", !/stop requested/.test(logs) && after.status.phase !== "done",
      `phase ${after.status && after.status.phase}`);
  }
  if (args.mode === "replay") {
    ws.close();
    const failed = results.filter((r) => !r.ok).length;
    console.log(`live browser (replay): ${results.length - failed} passed, ${failed} failed`);
    process.exit(failed ? 1 : 0);
  }

  await send("Page.navigate", { url: args.url });

  let d = await waitFor("the page connects", (d) => d.connected === "true", 30);
  check("the page connects over the WebSocket", d.connected === "true");
  check("uPlot drew its canvases", d.canvases >= 3, `${d.canvases} canvases`);
  d = await waitFor("data arrive", (d) => d.plotTime > 20 && Number(d.statusUpdates) >= 2, 40);
  check("ΔP / Q plot received data", d.plotTime > 20, `data-points=${d.plotTime}`);
  check("line-pressure plot received data", d.plotLines > 20, `data-points=${d.plotLines}`);
  const first = d;
  await sleep(2500);
  d = await dom();
  check("the figures changed", d.samplesText !== first.samplesText && Number(d.statusUpdates) > Number(first.statusUpdates),
    `samples ${first.samplesText} → ${d.samplesText}`);
  check("the plots moved", Number(d.points) > Number(first.points), `rows ${first.points} → ${d.points}`);
  d = await waitFor("a cycle overlay", (d) => d.plotCycle > 0 && Number(d.cyclesOverlay) >= 1, 40);
  check("cycle plot: mean ± spread of steady cycles", d.plotCycle > 0, `bins=${d.plotCycle}, cycles=${d.cyclesOverlay}`);
  check("the log shows the run's lines", /running/.test(d.logText));

  const noToken = await evaluate(`fetch("/api/control", {method: "POST", headers: {"content-type": "application/json"},
    body: JSON.stringify({action: "stop"})}).then((r) => r.status)`);
  check("a control request without the token is refused", noToken === 401, `HTTP ${noToken}`);
  const wrong = await evaluate(`fetch("/api/control", {method: "POST", headers: {"content-type": "application/json",
    "x-pumpbench-token": "00000000000000000000000000000000"}, body: JSON.stringify({action: "stop"})}).then((r) => r.status)`);
  check("a control request with a wrong token is refused", wrong === 401, `HTTP ${wrong}`);
  await evaluate(`(() => {
    document.getElementById("token").value = ${JSON.stringify(args.token)};
    document.getElementById("note").value = "checked in headless Chromium";
    document.getElementById("btn-note").click();
    return true;
  })()`);
  d = await waitFor("the note comes back", (d) => /checked in headless Chromium/.test(d.logText), 20);
  check("a note with the token reaches the run's /log", /checked in headless Chromium/.test(d.logText),
    `HTTP ${d.controlLastStatus}`);

  // Let the figures settle for the measurements and the screenshot.
  const settle = Number(args["settle-s"] ?? 12);
  const m0 = await send("Performance.getMetrics");
  await sleep(settle * 1000);
  const m1 = await send("Performance.getMetrics");
  d = await dom();
  const metric = (m, name) => (m.metrics.find((x) => x.name === name) || { value: NaN }).value;
  const busy = ["TaskDuration", "ScriptDuration", "LayoutDuration", "RecalcStyleDuration"]
    .map((k) => [k, (metric(m1, k) - metric(m0, k)) / settle]);
  const frameMs = await evaluate(`new Promise((done) => {
    const t = []; let last = performance.now();
    function f(now) { t.push(now - last); last = now; if (t.length < 120) requestAnimationFrame(f); else done(t); }
    requestAnimationFrame(f);
  })`);
  frameMs.sort((a, b) => a - b);
  const q = (a, p) => a[Math.min(a.length - 1, Math.floor(p * a.length))];
  const report = {
    latency_ms: { p50: Number(d.latencyP50Ms), p99: Number(d.latencyP99Ms), samples: Number(d.latencySamples) },
    render_ms: { p50: Number(d.renderP50Ms), p99: Number(d.renderP99Ms), renders: Number(d.renders) },
    raf_interval_ms: { p50: q(frameMs, 0.5), p99: q(frameMs, 0.99) },
    main_thread_busy_s_per_s: Object.fromEntries(busy),
    rows_received: Number(d.points),
    frames_received: Number(d.frames),
  };
  console.log(`measured: ${JSON.stringify(report)}`);
  check("latency measured", report.latency_ms.samples > 0, `p50 ${report.latency_ms.p50} ms, p99 ${report.latency_ms.p99} ms`);

  if (args.title !== undefined) {
    const title = await evaluate(`document.getElementById("title").textContent`);
    check("the header names the recording as given", title === args.title, JSON.stringify(title));
  }
  const shot = await send("Page.captureScreenshot", { format: "png" });
  writeFileSync(args.screenshot, Buffer.from(shot.data, "base64"));
  check("screenshot saved", true, args.screenshot);

  // Stop from the page, with the token: the run ends (Stop → Vent → finish the file). The
  // button asks first: declined, nothing is sent; accepted, the stop goes out.
  const declined = await evaluate(`(() => { const before = document.body.dataset.controlLastStatus ?? "";
    window.__asked = []; window.confirm = (m) => (window.__asked.push(m), false);
    document.getElementById("btn-stop").click();
    return window.__asked.length === 1 && /ends? the run|recording is finished/.test(window.__asked[0])
      && (document.body.dataset.controlLastStatus ?? "") === before; })()`);
  check("Stop asks for confirmation, and a declined Stop sends nothing", declined === true);
  await evaluate(`(window.confirm = (m) => (window.__asked.push(m), true), document.getElementById("btn-stop").click(), true)`);
  d = await waitFor("stop accepted", (d) => d.controlLastStatus === "200" && /stop requested/.test(d.logText), 20);
  check("Stop with the token is accepted", d.controlLastStatus === "200");

  if (args.report) writeFileSync(args.report, JSON.stringify({ results, report }, null, 2));
  ws.close();
  const failed = results.filter((r) => !r.ok).length;
  console.log(`live browser: ${results.length - failed} passed, ${failed} failed`);
  process.exit(failed ? 1 : 0);
}

main().catch((e) => {
  console.error(`live_cdp: ${e.stack || e}`);
  console.log(`live browser: ${results.filter((r) => r.ok).length} passed, ${results.filter((r) => !r.ok).length + 1} failed`);
  process.exit(1);
});
