// The rig's web page: state from the WebSocket, every action a POST to hostd's own checks.
const $ = (id) => document.getElementById(id);
let rigState = null;

function showError(msg) {
  const box = $("error");
  box.textContent = msg || "";
  box.hidden = !msg;
}

async function post(path, body) {
  let res;
  try {
    res = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" },
                              body: JSON.stringify(body || {}), credentials: "same-origin" });
  } catch (err) {
    showError(`hostd did not answer: ${err}`);
    return null;
  }
  const out = await res.json().catch(() => ({ ok: false, err: "E_PARSE", msg: res.statusText }));
  showError(out.ok ? "" : `${out.err}: ${out.msg}`);
  return out.ok ? out : null;
}

const rig = (op, body) => post(`/api/rig/${op}`, body);
const jobs = (body) => post("/api/jobs", body);

function fmt(v) { return typeof v === "number" ? v.toFixed(2) : "–"; }

function showRig(r) {
  const st = r.state;
  rigState = st;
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
}

const jobRows = new Map();

function jobActions(job) {
  const acts = [];
  if (["queued", "running"].includes(job.state)) acts.push("pause");
  if (["paused", "stopped", "failed"].includes(job.state)) acts.push("resume");
  if (!["done", "cancelled"].includes(job.state)) acts.push("cancel");
  return acts;
}

function showJob(job) {
  let row = jobRows.get(job.job);
  if (!row) {
    row = document.createElement("tr");
    row.dataset.job = job.job;
    for (let i = 0; i < 5; i++) row.append(document.createElement("td"));
    row.children[1].className = "state";
    $("jobs").tBodies[0].prepend(row);
    jobRows.set(job.job, row);
  }
  const stages = (job.stages || []).filter((s) => s.state !== "skipped")
    .map((s) => `${s.name} ${s.state}`).join(", ");
  const cells = [job.job, job.state, `${job.done ?? 0}/${job.total ?? 0}`, stages];
  // Only what changed: a button being clicked must not be replaced under the pointer.
  cells.forEach((text, i) => { if (row.children[i].textContent !== text) row.children[i].textContent = text; });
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
      b.addEventListener("click", () => jobs({ op, job: job.job }));
      td.append(b);
    }
  }
}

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
      m.jobs.slice().reverse().forEach(showJob);
    } else if (m.type === "rig") showRig(m);
    else if (m.type === "job") showJob(m.job);
  };
}

function route() {
  const view = location.hash === "#scans" ? "scans" : "rig";
  for (const v of ["rig", "scans"]) {
    $(`view-${v}`).hidden = v !== view;
    $(`nav-${v}`).toggleAttribute("aria-current", v === view);
    if (v === view) $(`nav-${v}`).setAttribute("aria-current", "page");
  }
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
  const out = await jobs({ op: "start", views: Number($("views").value),
                           holdout: Number($("holdout").value), train: $("train").checked });
  if (out) showError("");
});
window.addEventListener("hashchange", route);
route();
connect();
