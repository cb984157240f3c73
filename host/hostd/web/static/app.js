// The rig's web page: state from the WebSocket, every action a POST to hostd's own checks.
import { $, fillJobPicker, fmtSeconds, jobs, onJob, post, progress, routeJob, setJob, showError, stage }
  from "./core.js";
import * as camera from "./camera.js";
import * as newScan from "./newscan.js";
import * as photos from "./photos.js";
import * as training from "./training.js";
import * as preview from "./preview.js";
import * as mesh from "./mesh.js";

const VIEWS = ["rig", "camera", "new", "scans", "photos", "training", "preview"];
const views = { camera, new: newScan, photos, training, preview };
let current = null;

const rig = (op, body) => post(`/api/rig/${op}`, body);
const jobOp = (body) => post("/api/jobs", body);

function fmt(v) { return typeof v === "number" ? v.toFixed(2) : "–"; }

function showRig(r) {
  const st = r.state;
  const status = $("rig-status");
  status.textContent = r.online ? "online" : (r.status || "unknown");
  status.className = r.online ? "online" : "offline";
  $("rig-mode").textContent = st ? st.mode : "–";
  $("rig-homed").textContent = st ? (st.homed ? "yes" : "no") : "–";
  $("rig-arc").textContent = st ? fmt(st.arc) : "–";
  $("rig-table").textContent = st ? fmt(st.table) : "–";
  $("rig-fw").textContent = st ? st.fw : "–";
  $("rig-rssi").textContent = st && st.rssi != null ? `${st.rssi} dBm` : "–";
}

function showLimits(l) {
  $("lim-arc").textContent = `[${l.arc_min}, ${l.arc_max}]`;
  $("lim-table").textContent = `[${l.table_min}, ${l.table_max}]`;
  newScan.setLimits(l);
}

const jobRows = new Map();

function jobActions(job) {
  const acts = [];
  if (["queued", "running"].includes(job.state)) acts.push("pause");
  if (["paused", "stopped", "failed"].includes(job.state)) acts.push("resume");
  if (!["done", "cancelled"].includes(job.state)) acts.push("cancel");
  return acts;
}

function figures(job) {
  if (typeof job.psnr !== "number") return typeof job.train_psnr === "number" ? `train ${job.train_psnr.toFixed(2)} dB` : "";
  return `${job.psnr.toFixed(2)} dB / ${typeof job.ssim === "number" ? job.ssim.toFixed(3) : "–"}`;
}

function showJob(job) {
  let row = jobRows.get(job.job);
  if (!row) {
    row = document.createElement("tr");
    row.dataset.job = job.job;
    for (let i = 0; i < 7; i++) row.append(document.createElement("td"));
    row.children[1].className = "state";
    row.children[3].className = "stages";
    row.children[6].className = "folder";
    $("jobs").tBodies[0].prepend(row);
    jobRows.set(job.job, row);
  }
  const stages = (job.stages || []).filter((s) => s.state !== "skipped")
    .map((s) => `${s.name} ${s.state}`).join(", ");
  const folder = job.run_dir ? `${job.scan_dir}\n${job.run_dir}` : job.scan_dir;
  const eta = job.state === "running" && typeof job.eta_s === "number" ? `, about ${fmtSeconds(job.eta_s)} left` : "";
  // A job stopped by an error says which and what to do (a camera: check the cable, resume).
  const why = job.error && !["done", "cancelled"].includes(job.state) ? `\n${job.error}` : "";
  const cells = [job.job, job.state, `${job.done ?? 0}/${job.total ?? 0}${eta}`, stages + why];
  // Only what changed: a button being clicked must not be replaced under the pointer.
  cells.forEach((text, i) => { if (row.children[i].textContent !== text) row.children[i].textContent = text; });
  for (const [i, text] of [[5, figures(job)], [6, folder]]) {
    if (row.children[i].textContent !== text) row.children[i].textContent = text;
  }
  const acts = jobActions(job).join(" ");
  const td = row.children[4];
  if (td.dataset.acts !== acts) {
    td.dataset.acts = acts;
    td.replaceChildren();
    for (const op of jobActions(job)) {
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = op;
      b.setAttribute("aria-label", `${op} ${job.job}`);
      b.addEventListener("click", () => jobOp({ op, job: job.job }));
      td.append(b);
    }
  }
}

// The contact sheet of the chosen scan, once its capture has written the dataset.
let sheetShown = null;
function showSheet(force = false) {
  const id = $("sheet-job").value;
  const job = jobs.get(id);
  const img = $("sheet");
  if (!job) { img.hidden = true; $("sheet-note").textContent = "no scans yet"; return; }
  const capture = stage(job, "capture");
  const ready = capture && capture.state === "done";
  const key = `${id}:${ready}`;
  if (!force && key === sheetShown) return;
  sheetShown = key;
  if (!ready) {
    img.hidden = true;
    $("sheet-note").textContent = `${id}: the contact sheet comes when the capture is done (${capture ? capture.state : "no capture"})`;
    return;
  }
  $("sheet-note").textContent = "";
  img.src = `/api/jobs/${encodeURIComponent(id)}/contact.png?t=${job.updated}`;
  img.hidden = false;
}

onJob((job) => {
  showJob(job);
  fillJobPicker($("sheet-job"), (j) => j.kind === "scan");
  if (current === "scans") showSheet();
});
$("sheet-job").addEventListener("change", () => showSheet(true));

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/ws${location.search}`);
  ws.onopen = () => { $("link").textContent = "live"; };
  ws.onclose = () => { $("link").textContent = "reconnecting…"; setTimeout(connect, 1000); };
  ws.onmessage = (msg) => {
    const m = JSON.parse(msg.data);
    if (m.type === "state") {
      showRig(m.rig);
      showLimits(m.limits);
      m.jobs.slice().reverse().forEach(setJob);
    } else if (m.type === "rig") showRig(m);
    else if (m.type === "job") setJob(m.job);
    else if (m.type === "progress") progress(m.progress);
  };
}

function route() {
  const name = location.hash.slice(1).split("/")[0];
  const view = VIEWS.includes(name) ? name : "rig";
  for (const v of VIEWS) {
    $(`view-${v}`).hidden = v !== view;
    const link = $(`nav-${v}`);
    if (v === view) link.setAttribute("aria-current", "page");
    else link.removeAttribute("aria-current");
  }
  if (current !== view && current && views[current] && views[current].hide) views[current].hide();
  if (current === "scans" && view !== "scans") mesh.hide();
  current = view;
  if (views[view] && views[view].show) views[view].show(routeJob());
  if (view === "scans") { showSheet(); mesh.show(routeJob()); }
}

function step() { return Number($("step").value); }

$("estop").addEventListener("click", () => rig("estop"));
$("home").addEventListener("click", () => rig("home"));
$("stop").addEventListener("click", () => rig("stop"));
$("reset").addEventListener("click", () => rig("reset"));
for (const axis of ["arc", "table"]) {
  $(`${axis}-plus`).addEventListener("click", () => rig("jog", { axis, step: step() }));
  $(`${axis}-minus`).addEventListener("click", () => rig("jog", { axis, step: -step() }));
}
$("goto").addEventListener("submit", (e) => {
  e.preventDefault();
  const body = {};
  for (const axis of ["arc", "table"]) {
    const v = $(`goto-${axis}`).value;
    if (v !== "") body[axis] = Number(v);
  }
  rig("move", body);
});
$("new-scan").addEventListener("submit", async (e) => {
  e.preventDefault();
  const out = await jobOp({ op: "start", views: Number($("views").value),
                            holdout: Number($("holdout").value), train: $("train").checked });
  if (out) showError("");
});
window.addEventListener("hashchange", route);
newScan.init();
route();
connect();
