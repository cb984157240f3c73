// What every view shares: element lookup, POSTs that show hostd's error, the job list as the
// WebSocket keeps it, and job pickers that follow it.
export const $ = (id) => document.getElementById(id);

export function showError(msg) {
  const box = $("error");
  box.textContent = msg || "";
  box.hidden = !msg;
}

export async function post(path, body) {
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

// GET JSON; null (and the error shown) when hostd refuses.
export async function getJson(path, quiet = false) {
  try {
    const res = await fetch(path, { credentials: "same-origin" });
    const out = await res.json();
    if (!res.ok) {
      if (!quiet) showError(`${out.err}: ${out.msg}`);
      return null;
    }
    return out;
  } catch (err) {
    if (!quiet) showError(`hostd did not answer: ${err}`);
    return null;
  }
}

export const jobs = new Map();  // job id -> latest record
const jobListeners = [];
const progressListeners = [];

export function onJob(fn) { jobListeners.push(fn); }
export function onProgress(fn) { progressListeners.push(fn); }

export function setJob(record) {
  jobs.set(record.job, record);
  for (const fn of jobListeners) fn(record);
}

export function progress(info) {
  for (const fn of progressListeners) fn(info);
}

export function fmtSeconds(s) {
  if (typeof s !== "number" || !isFinite(s)) return "–";
  s = Math.round(s);
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), sec = s % 60;
  return h ? `${h} h ${m} min` : m ? `${m} min ${sec} s` : `${sec} s`;
}

export function stage(job, name) {
  return (job.stages || []).find((s) => s.name === name);
}

// Keep a <select> of jobs that pass `keep`, newest first; a chosen job stays chosen, else the
// newest is. Returns whether the choice changed.
export function fillJobPicker(select, keep) {
  const before = select.value;
  const ids = [...jobs.values()].filter(keep).sort((a, b) => b.created - a.created).map((j) => j.job);
  const have = [...select.options].map((o) => o.value);
  if (have.join() !== ids.join()) {
    select.replaceChildren(...ids.map((id) => {
      const o = document.createElement("option");
      o.value = id;
      o.textContent = id;
      return o;
    }));
    select.value = ids.includes(before) ? before : (ids[0] || "");
  }
  return select.value !== before;
}

// The job named in the address (#view/JOB), if any.
export function routeJob() {
  const parts = location.hash.slice(1).split("/");
  return parts[1] ? decodeURIComponent(parts[1]) : null;
}
