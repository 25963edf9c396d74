// The Epersist remote: one page for the simulator (WebSocket) and the robot (Web Bluetooth,
// Nordic UART Service). Both are a transport of protocol lines; everything else is shared.
"use strict";

const NUS = "6e400001-b5a3-f393-e0a9-e50e24dcca9e";
const NUS_RX = "6e400002-b5a3-f393-e0a9-e50e24dcca9e"; // we write
const NUS_TX = "6e400003-b5a3-f393-e0a9-e50e24dcca9e"; // it notifies
const PLOT_SECONDS = 10;

const $ = (id) => document.getElementById(id);
// The link's limits, from the firmware's own table (`limits.json`, written by the server).
let limits = null;
let transport = null;
let sim = null;
// The right to drive the simulator: the key in the address the server printed (`/?key=…`).
// Without it the page watches and may STOP.
const key = new URLSearchParams(location.search).get("key");

// --- transports: { send(line), close() }, calling onLine(line) and onClose(why) ---

/** Splits a byte stream into lines at LF, CR or CRLF, as the firmware does. */
function lineSplitter(onLine) {
  let buf = "";
  return (chunk) => {
    buf += chunk;
    let m;
    while ((m = buf.match(/\r\n|\r|\n/))) {
      const line = buf.slice(0, m.index);
      buf = buf.slice(m.index + m[0].length);
      if (line.length) onLine(line);
    }
  };
}

function wsUrl(path) {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  return `${proto}//${location.host}${path}`;
}

function webSocketTransport(session, onLine, onClose) {
  const query = new URLSearchParams({ session });
  if (key) query.set("key", key);
  const ws = new WebSocket(wsUrl(`/link?${query}`));
  const split = lineSplitter(onLine);
  ws.onmessage = (e) => split(e.data);
  ws.onclose = (e) => onClose(e.reason || `closed (${e.code})`);
  return new Promise((resolve, reject) => {
    ws.onopen = () => resolve({
      name: "simulator",
      send: (line) => ws.send(line + "\n"),
      close: () => ws.close(),
    });
    ws.onerror = () => reject(new Error("cannot reach the simulator"));
  });
}

async function bluetoothTransport(onLine, onClose) {
  if (!navigator.bluetooth) {
    throw new Error("this browser has no Web Bluetooth (use Chrome on Android or desktop, over HTTPS)");
  }
  const device = await navigator.bluetooth.requestDevice({ filters: [{ services: [NUS] }] });
  device.addEventListener("gattserverdisconnected", () => onClose("Bluetooth disconnected"));
  const server = await device.gatt.connect();
  const service = await server.getPrimaryService(NUS);
  const rx = await service.getCharacteristic(NUS_RX);
  const tx = await service.getCharacteristic(NUS_TX);
  const split = lineSplitter(onLine);
  const decoder = new TextDecoder();
  tx.addEventListener("characteristicvaluechanged", (e) => split(decoder.decode(e.target.value)));
  await tx.startNotifications();
  const encoder = new TextEncoder();
  let queue = Promise.resolve();
  return {
    name: device.name || "robot",
    // Writes one at a time (GATT allows one outstanding write); the passkey dialog appears
    // on the first command that needs pairing.
    send: (line) => { queue = queue.then(() => rx.writeValueWithResponse(encoder.encode(line + "\n"))).catch((e) => log(`write failed: ${e.message}`, true)); },
    close: () => device.gatt.disconnect(),
  };
}

// --- the protocol ---

function send(line, quiet = false) {
  if (!transport) { log("not connected", true); return; }
  if (!quiet) log(`> ${line}`);
  transport.send(line);
}

function onLine(line) {
  if (line.startsWith("T ")) { telemetry(line); return; }
  if (pathReply(line)) return;
  log(line, line.startsWith("ERR"));
  const g = line.match(/^OK GAINS (\S+) (\S+) (\S+) (\S+) (\S+)/);
  if (g) ["kp", "ki", "kd", "kspeed", "kpos"].forEach((id, i) => { $(id).value = g[i + 1]; });
}

/** `T <ms> <pitch°> <rate°/s> <duty L> <duty R> <mode> <state> <battery V|->
 * <x m> <y m> <heading°> <idle|running|done> <along m>` */
function telemetry(line) {
  const f = line.split(/\s+/);
  if (f.length < 8) return;
  if (f.length >= 14) estimated(Number(f[9]), Number(f[10]), f[12], Number(f[13]));
  const t = Number(f[1]) / 1000;
  push(t, Number(f[2]), Number(f[3]), Number(f[4]), Number(f[5]));
  $("status").textContent = f[7];
  $("battery").textContent = f[8] && f[8] !== "-" ? `${Number(f[8]).toFixed(2)} V` : "–";
  $("mode-pid").classList.toggle("on", f[6] === "PID");
  $("mode-rl").classList.toggle("on", f[6] === "RL");
  robotPitch = Number(f[2]);
  draw();
}

function log(text, error = false) {
  const el = document.createElement("div");
  el.textContent = text;
  if (error) el.className = "err";
  const box = $("log");
  box.appendChild(el);
  while (box.childNodes.length > 200) box.removeChild(box.firstChild);
  box.scrollTop = box.scrollHeight;
}

// --- connection ---

async function connect(kind) {
  if (transport) transport.close();
  if (sim) { sim.close(); sim = null; }
  try {
    const closed = (why) => { $("link").textContent = `disconnected: ${why}`; transport = null; };
    if (kind === "sim") {
      // The simulator channel first: the server names its session, which ties this page's
      // link to it (so its pushes and pauses carry the link's rights).
      const session = await openSim();
      transport = await webSocketTransport(session, onLine, closed);
    } else {
      transport = await bluetoothTransport(onLine, closed);
    }
    $("link").textContent = `connected: ${transport.name}`;
    document.querySelectorAll(".sim-only").forEach((e) => { e.hidden = kind !== "sim"; });
    if (kind === "sim" && !key) log("watching: open the address the server printed (with its key) to drive");
    send(`TELEM ${$("telem").value}`);
    send("GAINS?");
  } catch (e) {
    log(e.message, true);
  }
}

/** The simulator's own channel: pushes, reset, control; the true state for the drawing. Resolves
 * to the session the server gives it. */
function openSim() {
  sim = new WebSocket(wsUrl("/sim"));
  return new Promise((resolve, reject) => {
    sim.onerror = () => reject(new Error("cannot reach the simulator"));
    sim.onmessage = (e) => {
      const s = JSON.parse(e.data);
      if (s.session) { resolve(s.session); return; }
      if (s.error) { log(`simulator: ${s.error}`, true); return; }
      truePosition = s.position_m;
      truePose = { x: s.x_m, y: s.y_m, yaw: s.heading_deg * Math.PI / 180 };
      trueOnPath();
      const driving = s.driving ? "you drive" : (s.has_driver ? "someone else drives" : "nobody drives");
      $("sim-info").textContent = `${s.t.toFixed(1)} s, ${s.speed_mps.toFixed(2)} m/s, ${s.clients} client(s), ${driving}${s.paused ? ", paused" : ""}${s.stalls ? `, ${s.stalls} stall(s)` : ""}`;
      $("sim-info").dataset.speed = s.speed_mps;
      $("sim-info").dataset.driving = s.driving;
      draw();
    };
  });
}

function simCommand(cmd) {
  if (sim && sim.readyState === WebSocket.OPEN) sim.send(JSON.stringify(cmd));
}

// --- plot: pitch, rate, duties over the last 10 s ---

const series = [[], [], [], [], []];
/** The plot fills its panel, on a phone too (no sideways scrolling). */
function plotWidth() {
  return Math.max(200, Math.min(880, $("plot").clientWidth - 16));
}
let lastPlot = 0;
const plot = new uPlot({
  width: plotWidth(),
  height: 220,
  scales: { x: { time: false }, deg: {}, duty: { range: [-1, 1] } },
  axes: [{ label: "s" }, { scale: "deg", label: "° / °/s" }, { scale: "duty", side: 1, label: "duty" }],
  series: [
    {},
    { label: "pitch °", stroke: "#d33", scale: "deg" },
    { label: "rate °/s", stroke: "#36c", scale: "deg" },
    { label: "duty L", stroke: "#2a6", scale: "duty" },
    { label: "duty R", stroke: "#a60", scale: "duty" },
  ],
}, series, $("plot"));

window.addEventListener("resize", () => plot.setSize({ width: plotWidth(), height: 220 }));

function push(t, pitch, rate, left, right) {
  if (series[0].length && t < series[0][series[0].length - 1]) series.forEach((s) => { s.length = 0; });
  [t, pitch, rate, left, right].forEach((v, i) => series[i].push(v));
  while (series[0].length && series[0][0] < t - PLOT_SECONDS) series.forEach((s) => s.shift());
  const now = performance.now();
  if (now - lastPlot > 50) { plot.setData(series); lastPlot = now; }
}

// --- side view ---

let robotPitch = 0;
let truePosition = null;

function draw() {
  const c = $("side");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const ground = c.height - 20;
  g.strokeStyle = "#888";
  g.beginPath(); g.moveTo(0, ground); g.lineTo(c.width, ground); g.stroke();
  // In the simulator the robot moves along the ground (wrapping every 2 m).
  const x = truePosition === null ? c.width / 2 : ((truePosition % 2 + 3) % 2) / 2 * c.width;
  const r = 14, h = 95, a = robotPitch * Math.PI / 180;
  g.save();
  g.translate(x, ground - r);
  g.rotate(a);
  g.fillStyle = "#36c";
  g.fillRect(-12, -h, 24, h);
  g.restore();
  g.fillStyle = "#333";
  g.beginPath(); g.arc(x, ground - r, r, 0, 2 * Math.PI); g.fill();
  g.fillStyle = getComputedStyle(document.body).color;
  g.fillText(`${robotPitch.toFixed(1)}°`, 8, 16);
}

// --- top view: a path drawn with a finger or the mouse, sent as WP lines and PATH START; the
// loop's estimated pose (telemetry) and, in the simulator, the true one drawn over it ---

/** Metres across the view; the robot starts at its centre, facing up (x ahead, y left). */
const TOP_METRES = 3;
/** Waypoints closer than this to the line through their neighbours are dropped, m. */
const PATH_TOLERANCE = 0.02;
let stroke = [];
let drawingPath = false;
let estTrail = [];
let trueTrail = [];
let truePose = null;
let pathOrigin = null;
let pathStatus = "idle";

function topScale() { return $("top").width / TOP_METRES; }
function topToMetres(e) {
  const c = $("top"), b = c.getBoundingClientRect(), s = topScale();
  const px = (e.clientX - b.left) * c.width / b.width, py = (e.clientY - b.top) * c.height / b.height;
  return [(c.height / 2 - py) / s, (c.width / 2 - px) / s];
}
function topToPixels(p) {
  const c = $("top"), s = topScale();
  return [c.width / 2 - p[1] * s, c.height / 2 - p[0] * s];
}

/** Ramer–Douglas–Peucker: the points that keep the line within `tol` m. */
function simplify(pts, tol) {
  if (pts.length < 3) return pts.slice();
  const [a, b] = [pts[0], pts[pts.length - 1]];
  const dx = b[0] - a[0], dy = b[1] - a[1], n = Math.hypot(dx, dy);
  let worst = 0, at = 0;
  for (let i = 1; i < pts.length - 1; i++) {
    const p = pts[i];
    const d = n > 1e-9 ? Math.abs(dx * (a[1] - p[1]) - dy * (a[0] - p[0])) / n : Math.hypot(p[0] - a[0], p[1] - a[1]);
    if (d > worst) { worst = d; at = i; }
  }
  if (worst <= tol) return [a, b];
  return simplify(pts.slice(0, at + 1), tol).slice(0, -1).concat(simplify(pts.slice(at), tol));
}

/** The drawn stroke as waypoints from the robot's start, within the firmware's count and bound. */
function waypoints() {
  if (stroke.length === 0) return [];
  const bound = limits?.waypoint ?? 100;
  let pts = stroke.map(([x, y]) => [Math.max(-bound, Math.min(bound, x)), Math.max(-bound, Math.min(bound, y))]);
  if (Math.hypot(pts[0][0], pts[0][1]) > 0.05) pts.unshift([0, 0]); else pts[0] = [0, 0];
  const most = limits?.waypoints ?? 32;
  let tol = PATH_TOLERANCE, w = simplify(pts, tol);
  while (w.length > most) { tol *= 1.5; w = simplify(pts, tol); }
  return w;
}

function sendPath() {
  const w = waypoints();
  if (w.length < 2) { log("draw a path first", true); return; }
  send("PATH CLEAR");
  w.forEach(([x, y]) => send(`WP ${x.toFixed(3)} ${y.toFixed(3)}`));
  send("PATH START");
}

/** Replies about the path: `OK PATH START` begins the trails (and is logged), `OK PATH <state>
 * …` is the progress the page polls for (shown, not logged). Whether the reply was progress. */
function pathReply(line) {
  if (line === "OK PATH START") {
    pathOrigin = truePose;
    estTrail = []; trueTrail = []; pathLength = null;
    setPathStatus("running", 0);
    return false;
  }
  const m = line.match(/^OK PATH (idle|running|done) (\d+) (\S+) (\S+)/);
  if (m) setPathStatus(m[1], Number(m[3]), Number(m[4]));
  return m !== null;
}

let pathLength = null;
function setPathStatus(state, along, length) {
  pathStatus = state;
  if (length !== undefined) pathLength = length;
  const info = $("path-info");
  info.dataset.state = state;
  const total = pathLength === null ? "" : ` of ${pathLength.toFixed(2)} m`;
  info.textContent = `path ${state}: ${along.toFixed(2)} m${total}`;
}

function estimated(x, y, state, along) {
  if (state === "running") estTrail.push([x, y]);
  if (estTrail.length > 4000) estTrail.shift();
  if (state !== pathStatus || state === "running") setPathStatus(state, along);
  drawTop();
}

/** The simulator's true pose, in the frame the robot had at `PATH START`. */
function trueOnPath() {
  if (!pathOrigin || !truePose || pathStatus !== "running") return;
  const dx = truePose.x - pathOrigin.x, dy = truePose.y - pathOrigin.y;
  const c = Math.cos(pathOrigin.yaw), s = Math.sin(pathOrigin.yaw);
  trueTrail.push([c * dx + s * dy, -s * dx + c * dy]);
  if (trueTrail.length > 4000) trueTrail.shift();
}

function drawTop() {
  const c = $("top"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = "#8884";
  for (let m = -TOP_METRES / 2; m <= TOP_METRES / 2; m += 0.5) {
    const [px] = topToPixels([0, m]), [, py] = topToPixels([m, 0]);
    g.beginPath(); g.moveTo(px, 0); g.lineTo(px, c.height); g.stroke();
    g.beginPath(); g.moveTo(0, py); g.lineTo(c.width, py); g.stroke();
  }
  const line = (pts, colour, width) => {
    if (pts.length < 2) return;
    g.strokeStyle = colour; g.lineWidth = width;
    g.beginPath();
    pts.forEach((p, i) => { const [x, y] = topToPixels(p); if (i) g.lineTo(x, y); else g.moveTo(x, y); });
    g.stroke();
    g.lineWidth = 1;
  };
  line(drawingPath ? stroke : waypoints(), "#888", 3);
  line(trueTrail, "#2a6", 2);
  line(estTrail, "#36c", 2);
  // The robot's start: a triangle pointing ahead (up).
  const [ox, oy] = topToPixels([0, 0]);
  g.fillStyle = "#d33";
  g.beginPath(); g.moveTo(ox, oy - 10); g.lineTo(ox - 6, oy + 6); g.lineTo(ox + 6, oy + 6); g.fill();
  g.fillStyle = getComputedStyle(document.body).color;
  g.fillText("path grey, true (simulator) green, estimated blue", 6, c.height - 6);
}

const topView = $("top");
topView.addEventListener("pointerdown", (e) => {
  topView.setPointerCapture(e.pointerId);
  drawingPath = true;
  stroke = [topToMetres(e)];
  drawTop();
});
topView.addEventListener("pointermove", (e) => {
  if (!drawingPath) return;
  const p = topToMetres(e), q = stroke[stroke.length - 1];
  if (Math.hypot(p[0] - q[0], p[1] - q[1]) >= 0.01) stroke.push(p);
  drawTop();
});
const endStroke = () => { drawingPath = false; drawTop(); };
topView.addEventListener("pointerup", endStroke);
topView.addEventListener("pointercancel", endStroke);

// While a path runs the page asks for its progress twice a second: that keeps the link alive
// (the robot stops a path on a link silent for 1 s, as it stops `SPEED`).
setInterval(() => { if (pathStatus === "running" && transport) send("PATH?", true); }, 500);

// --- joystick (touch, mouse) and arrow keys: SPEED and TURN at 10 Hz while held ---

let stick = { x: 0, y: 0, held: false };
const keys = new Set();

function stickCommand() {
  if (!limits) return;
  const speed = (-stick.y * limits.speed).toFixed(3);
  // TURN is a yaw rate, counterclockwise positive: the stick to the right turns clockwise.
  const turn = (-stick.x * limits.turn).toFixed(3);
  send(`SPEED ${speed}`);
  send(`TURN ${turn}`);
}

function drawStick() {
  const c = $("joystick"), g = c.getContext("2d"), m = c.width / 2;
  g.clearRect(0, 0, c.width, c.height);
  g.fillStyle = "#3a7";
  g.beginPath(); g.arc(m + stick.x * (m - 30), m + stick.y * (m - 30), 28, 0, 2 * Math.PI); g.fill();
}

function stickFrom(e) {
  const c = $("joystick"), b = c.getBoundingClientRect();
  const p = e.touches ? e.touches[0] : e;
  let x = ((p.clientX - b.left) / b.width) * 2 - 1, y = ((p.clientY - b.top) / b.height) * 2 - 1;
  const n = Math.hypot(x, y);
  if (n > 1) { x /= n; y /= n; }
  stick = { x, y, held: true };
  drawStick();
}

function release() {
  if (!stick.held) return;
  stick = { x: 0, y: 0, held: false };
  drawStick();
  stickCommand();
}

const js = $("joystick");
js.addEventListener("pointerdown", (e) => { js.setPointerCapture(e.pointerId); stickFrom(e); stickCommand(); });
js.addEventListener("pointermove", (e) => { if (stick.held) stickFrom(e); });
js.addEventListener("pointerup", release);
js.addEventListener("pointercancel", release);

window.addEventListener("keydown", (e) => {
  if (!e.key.startsWith("Arrow") || e.target.tagName === "INPUT") return;
  e.preventDefault();
  keys.add(e.key);
  stick = {
    x: (keys.has("ArrowRight") ? 1 : 0) - (keys.has("ArrowLeft") ? 1 : 0),
    y: (keys.has("ArrowDown") ? 1 : 0) - (keys.has("ArrowUp") ? 1 : 0),
    held: true,
  };
  drawStick();
});
window.addEventListener("keyup", (e) => {
  keys.delete(e.key);
  if (keys.size === 0) release();
});

setInterval(() => { if (stick.held && transport) stickCommand(); }, 100);

// --- buttons ---

$("connect-sim").onclick = () => connect("sim");
$("connect-ble").onclick = () => connect("ble");
$("start").onclick = () => send("START");
$("stop").onclick = () => { release(); send("STOP"); };
$("mode-pid").onclick = () => send("MODE PID");
$("mode-rl").onclick = () => send("MODE RL");
$("gains-read").onclick = () => send("GAINS?");
$("gains-set").onclick = () => send(`GAINS ${["kp", "ki", "kd", "kspeed", "kpos"].map((id) => $(id).value).join(" ")}`);
$("telem").onchange = () => send(`TELEM ${$("telem").value}`);
$("push-back").onclick = () => simCommand({ cmd: "push", impulse: -0.15 });
$("push-fwd").onclick = () => simCommand({ cmd: "push", impulse: 0.15 });
$("reset").onclick = () => simCommand({ cmd: "reset" });
$("take").onclick = () => simCommand({ cmd: "take" });
$("path-send").onclick = sendPath;
$("path-clear").onclick = () => { stroke = []; estTrail = []; trueTrail = []; send("PATH CLEAR"); setPathStatus("idle", 0); drawTop(); };

drawStick();
draw();
drawTop();
// Served by epersist-serve (its limits.json says so), the simulator is there: connect to it
// straight away.
fetch("limits.json").then((r) => r.json()).then((l) => {
  limits = l;
  if (l.simulator) connect("sim");
}).catch(() => log("limits.json is missing: the joystick is off", true));
