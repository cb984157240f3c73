// Preview: drag (or arrow keys) to orbit a trained object; each view is rendered on the host by
// onnxruntime from the run's exported graphs and streamed back over a WebSocket.
import { $, fillJobPicker, jobs, onJob, stage } from "./core.js";

let visible = false;
let ws = null, wsJob = null;
let view = { az: 0, el: 30 };
let inFlight = false, dirty = false;
let meta = null;
const trips = [];  // ms from asking for a view to drawing it, the last few: the fps a drag gets
let sentAt = 0;

function picker() {
  return fillJobPicker($("preview-job"), (j) => {
    const e = stage(j, "export");
    return !!(e && e.state === "done");
  });
}

function size() {
  const [w, h] = $("preview-size").value.split("x").map(Number);
  return { w, h };
}

function send() {
  if (!ws || ws.readyState !== WebSocket.OPEN) return;
  if (inFlight) { dirty = true; return; }
  inFlight = true;
  dirty = false;
  sentAt = performance.now();
  ws.send(JSON.stringify({ az: view.az, el: view.el, renderer: $("preview-renderer").value, ...size() }));
}

function connect() {
  const job = $("preview-job").value;
  if (ws && wsJob === job) return;
  if (ws) ws.close();
  ws = null;
  wsJob = job;
  inFlight = false;
  if (!job) { $("preview-note").textContent = "no job has exported previews yet"; return; }
  $("preview-note").textContent = "";
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const q = new URLSearchParams(location.search);
  q.set("job", job);
  const sock = new WebSocket(`${proto}://${location.host}/ws/preview?${q}`);
  sock.binaryType = "blob";
  ws = sock;
  sock.onopen = () => send();
  sock.onclose = () => { if (ws === sock) { ws = null; wsJob = null; } };
  sock.onmessage = async (msg) => {
    if (typeof msg.data === "string") {
      const m = JSON.parse(msg.data);
      if (m.type === "error") {
        $("preview-note").textContent = `${m.err}: ${m.msg}`;
        inFlight = false;
      } else meta = m;
      return;
    }
    const bitmap = await createImageBitmap(msg.data);
    const canvas = $("preview");
    const ctx = canvas.getContext("2d");
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(bitmap, 0, 0, canvas.width, canvas.height);
    trips.push(performance.now() - sentAt);
    if (trips.length > 10) trips.shift();
    const trip = [...trips].sort((a, b) => a - b)[Math.floor(trips.length / 2)];
    const fps = 1000 / Math.max(trip, 1);
    if (meta) {
      $("preview-fps").textContent = `${meta.renderer} ${meta.w}×${meta.h}: ${meta.render_ms.toFixed(0)} ms a frame` +
        ` (${(1000 / Math.max(meta.frame_ms, 1)).toFixed(1)} fps on the host), ${fps.toFixed(1)} fps here`;
      canvas.dataset.az = String(meta.az);
      canvas.dataset.el = String(meta.el);
      canvas.dataset.renderer = meta.renderer;
    }
    canvas.dataset.frames = String(Number(canvas.dataset.frames || 0) + 1);
    inFlight = false;
    if (dirty) send();
  };
}

function turn(daz, del) {
  view.az = (view.az + daz) % 360;
  view.el = Math.max(-85, Math.min(85, view.el + del));
  send();
}

function dragToOrbit(canvas) {
  let last = null;
  canvas.addEventListener("pointerdown", (e) => { last = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointermove", (e) => {
    if (!last) return;
    const dx = e.clientX - last[0], dy = e.clientY - last[1];
    last = [e.clientX, e.clientY];
    turn(-dx * 0.5, dy * 0.5);
  });
  canvas.addEventListener("pointerup", () => { last = null; });
  canvas.addEventListener("keydown", (e) => {
    const d = { ArrowLeft: [10, 0], ArrowRight: [-10, 0], ArrowUp: [0, 5], ArrowDown: [0, -5] }[e.key];
    if (!d) return;
    e.preventDefault();
    turn(d[0], d[1]);
  });
}

onJob(() => {
  if (!visible) return;
  if (picker() || !ws) connect();
});
$("preview-job").addEventListener("change", connect);
$("preview-renderer").addEventListener("change", send);
$("preview-size").addEventListener("change", send);
dragToOrbit($("preview"));

export function show(job) {
  visible = true;
  picker();
  if (job && jobs.has(job)) $("preview-job").value = job;
  connect();
}

export function hide() {
  visible = false;
  if (ws) ws.close();
  ws = null;
  wsJob = null;
}
