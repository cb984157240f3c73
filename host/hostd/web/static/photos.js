// Photos: a scan's frames as they are captured (thumbnails; click for full size), held-out
// views marked. Refetched when the job's progress or record says a frame was written.
import { $, fillJobPicker, getJson, jobs, onJob, onProgress } from "./core.js";

let visible = false;
let shownJob = null;
let busy = false, again = false;
const tiles = new Map();  // frame index -> <li>

function picker() {
  return fillJobPicker($("photos-job"), (j) => j.kind === "scan");
}

function url(job, file, width) {
  const q = width ? `?w=${width}` : "";
  return `/api/jobs/${encodeURIComponent(job)}/image/scan/${file.split("/").map(encodeURIComponent).join("/")}${q}`;
}

function open(job, f) {
  const img = $("photo-full");
  img.src = url(job, f.file);
  img.alt = `frame ${f.index}${f.holdout ? " (held out)" : ""}`;
  $("photo-caption").textContent = `frame ${f.index}: arc ${f.arc.toFixed(1)}°, table ${f.table.toFixed(1)}°${f.holdout ? ", held out" : ""}`;
  $("photo-dialog").showModal();
}

async function load() {
  if (busy) { again = true; return; }
  busy = true;
  try {
    do {
      again = false;
      const job = $("photos-job").value;
      if (job !== shownJob) {
        tiles.clear();
        $("gallery").replaceChildren();
        shownJob = job;
      }
      if (!job) { $("photos-count").textContent = "no scans yet"; return; }
      const out = await getJson(`/api/jobs/${encodeURIComponent(job)}/frames`, true);
      if (!out || job !== $("photos-job").value) continue;
      let written = 0;
      for (const f of out.frames) {
        if (!f.file) continue;
        written++;
        if (tiles.has(f.index)) continue;
        const li = document.createElement("li");
        li.className = f.holdout ? "holdout" : "";
        li.dataset.index = f.index;
        const b = document.createElement("button");
        b.type = "button";
        b.setAttribute("aria-label", `frame ${f.index}${f.holdout ? ", held out" : ""}: full size`);
        const img = document.createElement("img");
        img.src = url(job, f.file, 160);
        img.alt = "";
        img.loading = "lazy";
        b.append(img);
        b.addEventListener("click", () => open(job, f));
        const cap = document.createElement("span");
        cap.textContent = `${f.index}${f.holdout ? " held out" : ""}`;
        li.append(b, cap);
        // In frame order, whatever order they arrive in.
        const after = [...tiles.keys()].filter((k) => k > f.index).sort((a, b2) => a - b2)[0];
        $("gallery").insertBefore(li, after === undefined ? null : tiles.get(after));
        tiles.set(f.index, li);
      }
      $("photos-count").textContent = `${written} of ${out.total} frames`;
    } while (again);
  } finally {
    busy = false;
  }
}

onJob((job) => {
  if (!visible) return;
  picker();
  if (job.job === $("photos-job").value) load();
});
onProgress((info) => {
  if (visible && info.stage === "capture" && info.job === $("photos-job").value) load();
});
$("photos-job").addEventListener("change", load);

export function show(job) {
  visible = true;
  picker();
  if (job && jobs.has(job)) $("photos-job").value = job;
  load();
}

export function hide() { visible = false; }
