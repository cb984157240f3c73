// Camera: the camera's view at the rig's current pose, a few frames a second, to place and
// frame the object before a scan (hostd refuses while a scan holds the camera).
import { $ } from "./core.js";

let visible = false;
let timer = null;
const times = [];

async function tick() {
  timer = null;
  if (!visible || !$("camera-live").checked) return;
  const started = performance.now();
  try {
    const res = await fetch(`/api/camera.jpg?t=${Date.now()}`, { credentials: "same-origin" });
    if (res.ok) {
      const img = $("camera-img");
      const old = img.src;
      img.src = URL.createObjectURL(await res.blob());
      if (old.startsWith("blob:")) URL.revokeObjectURL(old);
      const now = performance.now();
      times.push(now);
      while (times.length && now - times[0] > 3000) times.shift();
      const fps = times.length > 1 ? (times.length - 1) / ((now - times[0]) / 1000) : 0;
      $("camera-fps").textContent = `${fps.toFixed(1)} fps`;
      img.dataset.frames = String(Number(img.dataset.frames || 0) + 1);
    } else {
      const out = await res.json().catch(() => ({ err: res.status, msg: res.statusText }));
      $("camera-fps").textContent = `${out.err}: ${out.msg}`;
    }
  } catch (err) {
    $("camera-fps").textContent = `hostd did not answer: ${err}`;
  }
  // A few frames a second at most, never more than one request at a time.
  const wait = Math.max(0, 250 - (performance.now() - started));
  if (visible) timer = setTimeout(tick, wait);
}

$("camera-live").addEventListener("change", () => { if (!timer) tick(); });

export function show() {
  visible = true;
  if (!timer) tick();
}

export function hide() { visible = false; }
