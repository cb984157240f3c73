// Camera: the camera's view at the rig's current pose, a few frames a second, to place and
// frame the object before a scan, and the camera's settings (exposure, focus... where it has
// them). While a scan captures the camera is the scan's: the view shows the scan's last frame
// and says so, and the settings wait.
import { $, getJson, post } from "./core.js";

let visible = false;
let timer = null;
const times = [];

// Decoded before it is shown: the view never blanks between frames (an <img> given a new src
// drops its old picture until the new one loads), and a frame counts once it is on screen. An
// image this document has decoded is shown at once when its URL is set.
async function showBlob(blob) {
  const url = URL.createObjectURL(blob);
  const next = new Image();
  next.src = url;
  try {
    await next.decode();
  } catch (err) {
    URL.revokeObjectURL(url);
    throw new Error(`the camera sent a frame that does not decode (${err})`);
  }
  const img = $("camera-img");
  const old = img.src;
  img.src = url;
  if (old.startsWith("blob:")) URL.revokeObjectURL(old);
}

async function showScanFrame(out) {
  const note = $("camera-note");
  note.hidden = false;
  const last = out.last;
  note.textContent = last
    ? `Job ${out.job} is capturing: this is its last frame (frame ${last.index}, ${last.done} taken); the live view goes on when the capture ends.`
    : `Job ${out.job} is capturing: the live view goes on when the capture ends.`;
  const img = $("camera-img");
  img.dataset.live = "false";
  if (last && img.dataset.scanFrame !== last.url) {
    img.dataset.scanFrame = last.url;
    const res = await fetch(last.url, { credentials: "same-origin" });
    if (res.ok) await showBlob(await res.blob());
  }
  $("camera-fps").textContent = "paused (scan)";
  settingsBusy(out.job);
}

async function tick() {
  timer = null;
  if (!visible || !$("camera-live").checked) return;
  const started = performance.now();
  try {
    const res = await fetch(`/api/camera.jpg?t=${Date.now()}`, { credentials: "same-origin" });
    if (res.ok) {
      await showBlob(await res.blob());
      const img = $("camera-img");
      img.dataset.live = "true";
      delete img.dataset.scanFrame;
      if (!$("camera-note").hidden) { $("camera-note").hidden = true; settingsBusy(null); }
      const now = performance.now();
      times.push(now);
      while (times.length && now - times[0] > 3000) times.shift();
      const fps = times.length > 1 ? (times.length - 1) / ((now - times[0]) / 1000) : 0;
      $("camera-fps").textContent = `${fps.toFixed(1)} fps`;
      img.dataset.frames = String(Number(img.dataset.frames || 0) + 1);
    } else {
      const out = await res.json().catch(() => ({ err: res.status, msg: res.statusText }));
      if (out.err === "E_BUSY" && out.job) await showScanFrame(out);
      else $("camera-fps").textContent = `${out.err}: ${out.msg}`;
    }
  } catch (err) {
    // fetch fails with a TypeError when hostd is gone; anything else says what it is.
    $("camera-fps").textContent = err instanceof TypeError ? `hostd did not answer: ${err}` : String(err.message || err);
  }
  // A few frames a second at most, never more than one request at a time.
  const wait = Math.max(0, 250 - (performance.now() - started));
  if (visible) timer = setTimeout(tick, wait);
}

// ------------------------------------------------------------ settings

let settings = [];

function settingsBusy(job) {
  const fs = $("camera-settings");
  fs.disabled = !!job || !settings.length;
  $("camera-settings-note").textContent = job
    ? `job ${job} is capturing: its frames are taken with one setting; change it when the capture ends`
    : settings.length ? "" : "this camera has no settings";
}

function fmt(v) { return typeof v === "number" ? String(Math.round(v * 1000) / 1000) : ""; }

function renderSettings(out) {
  settings = out.settings || [];
  const box = $("camera-controls");
  box.replaceChildren();
  for (const s of settings) {
    const label = document.createElement("label");
    const input = document.createElement("input");
    input.id = `cam-${s.name}`;
    input.name = s.name;
    if (s.kind === "bool") {
      input.type = "checkbox";
      input.checked = !!s.value;
      label.append(input, ` ${s.label}`);
    } else {
      input.type = "number";
      input.min = s.min; input.max = s.max; input.step = s.step;
      input.value = fmt(s.value);
      label.append(`${s.label}${s.unit ? ` (${s.unit})` : ""} `, input);
      const range = document.createElement("small");
      range.textContent = ` ${s.min} to ${s.max}`;
      label.append(range);
    }
    box.append(label);
  }
  settingsBusy(out.capturing);
}

async function loadSettings() {
  const out = await getJson("/api/camera", true);
  if (out) renderSettings(out);
}

$("camera-settings-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const body = {};
  for (const s of settings) {
    const input = $(`cam-${s.name}`);
    const value = s.kind === "bool" ? input.checked : (input.value === "" ? null : Number(input.value));
    if (value !== s.value && value !== null) body[s.name] = value;
  }
  if (!Object.keys(body).length) return;
  const out = await post("/api/camera", body);
  if (out) renderSettings(out);
  else loadSettings();  // what the camera has now (nothing was changed)
});

$("camera-live").addEventListener("change", () => { if (!timer) tick(); });

export function show() {
  visible = true;
  loadSettings();
  if (!timer) tick();
}

export function hide() { visible = false; }
