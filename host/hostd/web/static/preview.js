// Preview: drag (or arrow keys) to orbit a trained object; each view is rendered on the host by
// onnxruntime from the run's exported graphs and streamed back over a WebSocket.
import { $, fillJobPicker, jobs, onJob, stage } from "./core.js";

let visible = false;
let ws = null, wsJob = null;
let view = { az: 0, el: 30 };
// Two views in flight: hostd renders the next while it sends this one. A view hostd drops for
// a newer one gets no answer; a frame's seq says which request it answers.
const IN_FLIGHT = 2;
let seq = 0, answered = 0, dirty = false;
let meta = null;
const sentAt = new Map();  // seq -> when it was asked for
const gaps = [];  // ms a frame took since it was asked for or the last was drawn (the later): the fps a drag gets
let lastDrawn = 0, drawnSeq = 0;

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
  if (seq - answered >= IN_FLIGHT) { dirty = true; return; }
  dirty = false;
  seq += 1;
  sentAt.set(seq, performance.now());
  ws.send(JSON.stringify({ seq, az: view.az, el: view.el, renderer: $("preview-renderer").value, ...size() }));
}

function answer(n) {
  // Everything up to n is answered (or was dropped for a newer view).
  answered = Math.max(answered, n);
  for (const k of sentAt.keys()) if (k <= answered) sentAt.delete(k);
}

function connect() {
  const job = $("preview-job").value;
  if (ws && wsJob === job) return;
  if (ws) ws.close();
  ws = null;
  wsJob = job;
  seq = 0; answered = 0; sentAt.clear(); lastDrawn = 0; drawnSeq = 0; meta = null;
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
        answer(seq);
        if (dirty) send();
      } else meta = m;
      return;
    }
    const m = meta;  // the next frame's metadata may come while this one decodes
    meta = null;
    if (!m) return;
    const asked = sentAt.get(m.seq);
    answer(m.seq);
    if (dirty) send();
    const bitmap = await createImageBitmap(msg.data);
    if (m.seq < drawnSeq || sock !== ws) return;  // a later view is already drawn
    drawnSeq = m.seq;
    const canvas = $("preview");
    const ctx = canvas.getContext("2d");
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(bitmap, 0, 0, canvas.width, canvas.height);
    const now = performance.now();
    gaps.push(now - Math.max(lastDrawn, asked ?? now));
    lastDrawn = now;
    if (gaps.length > 10) gaps.shift();
    const gap = [...gaps].sort((a, b) => a - b)[Math.floor(gaps.length / 2)];
    $("preview-fps").textContent = `${m.renderer} ${m.w}×${m.h}: ${m.render_ms.toFixed(0)} ms a frame` +
      ` (${(1000 / Math.max(m.frame_ms, 1)).toFixed(1)} fps on the host), ${(1000 / Math.max(gap, 1)).toFixed(1)} fps here`;
    canvas.dataset.az = String(m.az);
    canvas.dataset.el = String(m.el);
    canvas.dataset.renderer = m.renderer;
    canvas.dataset.frames = String(Number(canvas.dataset.frames || 0) + 1);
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
