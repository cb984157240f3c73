// New scan: the planner's options and the pipeline's training settings, the planned poses on a
// sphere with the ETA (POST /api/plan: the job API's own checks, nothing queued), and start.
import { $, fmtSeconds, getJson, post, showError } from "./core.js";

let plan = null;
let limits = null;
let yaw = -0.6, pitch = 0.45;
let timer = null;
let seq = 0;

export function setLimits(l) {
  limits = l;
}

function num(id) {
  const v = $(id).value;
  return v === "" ? null : Number(v);
}

// The start request the form describes (the same body /api/plan and /api/jobs take).
export function request() {
  const body = { holdout: num("plan-holdout") };
  if ($("plan-kind").value === "grid") {
    body.arc = [num("grid-arc-min"), num("grid-arc-max"), num("grid-arc-step")];
    body.table = [num("grid-table-min"), num("grid-table-max"), num("grid-table-step")];
  } else {
    body.views = num("plan-views");
  }
  const name = $("plan-name").value.trim();
  if (name) body.name = name;
  if (!$("plan-train").checked) {
    body.train = false;
  } else {
    const train = { model: $("plan-model").value, downscale: num("plan-downscale"),
                    evaluate: $("plan-evaluate").checked, export: $("plan-export").checked,
                    mesh: $("plan-mesh").checked };
    train[$("plan-budget").value] = num("plan-amount");
    body.train = train;
  }
  return body;
}

function showTrainOpts() {
  $("train-opts").hidden = !$("plan-train").checked;
  const grid = $("plan-kind").value === "grid";
  for (const el of document.querySelectorAll("#plan-form .grid-only")) el.hidden = !grid;
  for (const el of document.querySelectorAll("#plan-form .even")) el.hidden = grid;
}

async function refresh() {
  const mine = ++seq;
  const res = await fetch("/api/plan", { method: "POST", credentials: "same-origin",
                                         headers: { "Content-Type": "application/json" },
                                         body: JSON.stringify(request()) }).catch(() => null);
  if (mine !== seq) return;  // a newer edit is on its way
  const out = res ? await res.json().catch(() => null) : null;
  if (!out || !out.ok) {
    plan = null;
    $("plan-total").textContent = "–";
    $("plan-held").textContent = "–";
    $("plan-eta").textContent = out ? `${out.err}: ${out.msg}` : "hostd did not answer";
    $("plan-eta").className = "bad";
    $("plan-train-eta").textContent = "–";
    $("plan-start").disabled = true;
    draw();
    return;
  }
  plan = out;
  $("plan-start").disabled = false;
  $("plan-total").textContent = `${out.total}`;
  $("plan-held").textContent = `${out.holdout}`;
  $("plan-eta").textContent = `about ${fmtSeconds(out.estimate_s)}`;
  $("plan-eta").className = "";
  const t = out.train;
  $("plan-train-eta").textContent = !t ? "none"
    : "minutes" in t ? `${t.model}, ${fmtSeconds(t.minutes * 60)}${t.evaluate || t.export ? " + evaluate/export" : ""}`
    : `${t.model}, ${t.steps} steps`;
  draw();
}

function schedule() {
  clearTimeout(timer);
  timer = setTimeout(refresh, 150);
}

// Orthographic view of the unit sphere from the front, turned by yaw (about z) and tilted by
// pitch; z is up, the turntable the equator's plane.
function project(p) {
  const [x, y, z] = p;
  const xr = x * Math.cos(yaw) - y * Math.sin(yaw);
  const yr = x * Math.sin(yaw) + y * Math.cos(yaw);
  return { x: xr, y: yr * Math.sin(pitch) + z * Math.cos(pitch), depth: -yr * Math.cos(pitch) + z * Math.sin(pitch) };
}

function draw() {
  const canvas = $("sphere");
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height, r = Math.min(w, h) * 0.42;
  const cx = w / 2, cy = h / 2;
  const at = (q) => [cx + q.x * r, cy - q.y * r];
  ctx.clearRect(0, 0, w, h);
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, w, h);
  ctx.strokeStyle = "#bbb";
  ctx.lineWidth = 1;
  ctx.beginPath();
  ctx.arc(cx, cy, r, 0, 2 * Math.PI);
  ctx.stroke();
  // Parallels every 30 degrees and meridians every 30: the front half solid, the back dotted.
  const line = (fn) => {
    for (const front of [false, true]) {
      ctx.setLineDash(front ? [] : [2, 3]);
      ctx.strokeStyle = front ? "#ccc" : "#e4e4e4";
      ctx.beginPath();
      let pen = false;
      for (let k = 0; k <= 72; k++) {
        const q = project(fn(k / 72 * 2 * Math.PI));
        if ((q.depth >= 0) !== front) { pen = false; continue; }
        const [px, py] = at(q);
        if (pen) ctx.lineTo(px, py); else ctx.moveTo(px, py);
        pen = true;
      }
      ctx.stroke();
    }
    ctx.setLineDash([]);
  };
  for (let lat = -60; lat <= 60; lat += 30) {
    const phi = lat * Math.PI / 180;
    line((t) => [Math.cos(phi) * Math.cos(t), Math.cos(phi) * Math.sin(t), Math.sin(phi)]);
  }
  for (let lon = 0; lon < 180; lon += 30) {
    const l = lon * Math.PI / 180;
    line((t) => [Math.cos(t) * Math.cos(l), Math.cos(t) * Math.sin(l), Math.sin(t)]);
  }
  // The turntable.
  ctx.fillStyle = "rgba(120, 120, 120, 0.25)";
  ctx.beginPath();
  for (let k = 0; k <= 48; k++) {
    const t = k / 48 * 2 * Math.PI;
    const [px, py] = at(project([0.35 * Math.cos(t), 0.35 * Math.sin(t), 0]));
    if (k) ctx.lineTo(px, py); else ctx.moveTo(px, py);
  }
  ctx.fill();
  if (!plan) return;
  // The capture order as a faint path, then the poses, far ones first.
  ctx.strokeStyle = "rgba(40, 90, 200, 0.25)";
  ctx.beginPath();
  plan.poses.forEach((p, i) => {
    const [px, py] = at(project(p.xyz));
    if (i) ctx.lineTo(px, py); else ctx.moveTo(px, py);
  });
  ctx.stroke();
  const pts = plan.poses.map((p) => ({ p, q: project(p.xyz) })).sort((a, b) => a.q.depth - b.q.depth);
  for (const { p, q } of pts) {
    const [px, py] = at(q);
    const front = q.depth >= 0;
    ctx.fillStyle = p.holdout ? (front ? "#d01010" : "#f0a0a0") : (front ? "#1f5fd0" : "#a8c0ec");
    ctx.beginPath();
    ctx.arc(px, py, p.holdout ? 5 : 4, 0, 2 * Math.PI);
    ctx.fill();
  }
}

function dragToTurn(canvas) {
  let last = null;
  canvas.addEventListener("pointerdown", (e) => { last = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointermove", (e) => {
    if (!last) return;
    yaw += (e.clientX - last[0]) * 0.01;
    pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - last[1]) * 0.01));
    last = [e.clientX, e.clientY];
    draw();
  });
  canvas.addEventListener("pointerup", () => { last = null; });
  canvas.addEventListener("keydown", (e) => {
    const turn = { ArrowLeft: [-0.1, 0], ArrowRight: [0.1, 0], ArrowUp: [0, -0.1], ArrowDown: [0, 0.1] }[e.key];
    if (!turn) return;
    e.preventDefault();
    yaw += turn[0];
    pitch = Math.max(-1.5, Math.min(1.5, pitch + turn[1]));
    draw();
  });
}

let loaded = false, loading = false;
async function loadOptions() {
  loading = true;
  const out = await getJson("/api/new-scan", true);
  if (!out) {
    setTimeout(loadOptions, 2000);  // radiance's model list is not ready yet
    return;
  }
  loading = false;
  loaded = true;
  const d = out.defaults;
  $("plan-model").replaceChildren(...Object.entries(out.models).map(([name, m]) => {
    const o = document.createElement("option");
    o.value = name;
    o.textContent = name;
    o.title = m.description || "";
    return o;
  }));
  $("plan-model").value = d.model;
  $("plan-train").checked = d.train;
  $("plan-amount").value = d.minutes;
  $("plan-downscale").value = d.downscale;
  $("plan-evaluate").checked = d.evaluate;
  $("plan-export").checked = d.export;
  $("plan-mesh").checked = d.mesh;
  if (limits) {
    $("grid-arc-min").value = Math.max(-60, limits.arc_min);
    $("grid-arc-max").value = Math.min(60, limits.arc_max);
    $("grid-table-min").value = limits.table_min;
    $("grid-table-max").value = limits.table_max;
  }
  $("train-fields").disabled = false;
  $("plan-form").dataset.ready = "1";  // the training settings are radiance's own now
  showTrainOpts();
  schedule();
}

export function init() {
  const form = $("plan-form");
  form.addEventListener("input", () => { showTrainOpts(); schedule(); });
  form.addEventListener("change", () => { showTrainOpts(); schedule(); });
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    const out = await post("/api/jobs", { op: "start", ...request() });
    if (out) {
      showError("");
      location.hash = `#photos/${encodeURIComponent(out.job)}`;
    }
  });
  dragToTurn($("sphere"));
  showTrainOpts();
  draw();
}

export function show() {
  if (!loaded && !loading) loadOptions();
  else schedule();
}
