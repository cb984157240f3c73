// Training: the train-PSNR curve while it runs (the run's metrics, then each progress message),
// the held-out PSNR/SSIM and the evaluation's renders after.
import { $, fillJobPicker, getJson, jobs, onJob, onProgress, stage } from "./core.js";

let visible = false;
let curve = [];
let shownJob = null;
let lastKey = null;

function picker() {
  return fillJobPicker($("training-job"), (j) => !!j.run_dir);
}

function draw() {
  const canvas = $("curve");
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  const pad = { l: 52, r: 16, t: 10, b: 34 };
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, w, h);
  ctx.strokeStyle = "#999";
  ctx.strokeRect(pad.l, pad.t, w - pad.l - pad.r, h - pad.t - pad.b);
  ctx.fillStyle = "#333";
  ctx.font = "12px system-ui, sans-serif";
  if (!curve.length) {
    ctx.fillText("no training steps yet", pad.l + 10, pad.t + 20);
    canvas.dataset.points = "0";
    return;
  }
  const xs = curve.map((p) => p.step), ys = curve.map((p) => p.psnr);
  const x0 = 0, x1 = Math.max(...xs, 1);
  const y0 = Math.floor(Math.min(...ys) - 1), y1 = Math.ceil(Math.max(...ys) + 1);
  const X = (v) => pad.l + (v - x0) / (x1 - x0) * (w - pad.l - pad.r);
  const Y = (v) => h - pad.b - (v - y0) / (y1 - y0) * (h - pad.t - pad.b);
  for (let k = 0; k <= 4; k++) {
    const v = y0 + (y1 - y0) * k / 4;
    ctx.fillText(v.toFixed(0), 24, Y(v) + 4);
    ctx.textAlign = k === 4 ? "right" : k === 0 ? "left" : "center";
    ctx.fillText(Math.round(x0 + (x1 - x0) * k / 4), X(x0 + (x1 - x0) * k / 4), h - 18);
    ctx.textAlign = "left";
  }
  ctx.save();
  ctx.translate(12, pad.t + (h - pad.t - pad.b) / 2);
  ctx.rotate(-Math.PI / 2);
  ctx.fillText("train PSNR (dB)", -40, 0);
  ctx.restore();
  ctx.fillText("step", pad.l + (w - pad.l - pad.r) / 2 - 12, h - 1);
  ctx.strokeStyle = "#1f5fd0";
  ctx.lineWidth = 2;
  ctx.beginPath();
  curve.forEach((p, i) => (i ? ctx.lineTo(X(p.step), Y(p.psnr)) : ctx.moveTo(X(p.step), Y(p.psnr))));
  ctx.stroke();
  canvas.dataset.points = String(curve.length);
}

function fmt(v, digits, unit = "") {
  return typeof v === "number" ? `${v.toFixed(digits)}${unit}` : "–";
}

async function load() {
  const job = $("training-job").value;
  if (job !== shownJob) {
    shownJob = job;
    curve = [];
    $("renders").replaceChildren();
    lastKey = null;
  }
  if (!job) { $("training-state").textContent = "no trainings yet"; draw(); return; }
  const out = await getJson(`/api/jobs/${encodeURIComponent(job)}/training`, true);
  if (!out || job !== $("training-job").value) return;
  // The run's own log is the truth; live points after its last step stay.
  const last = out.curve.length ? out.curve[out.curve.length - 1].step : -1;
  curve = out.curve.concat(curve.filter((p) => p.step > last));
  draw();
  showFigures(jobs.get(job), out.eval);
  const names = out.renders.join();
  if ($("renders").dataset.names !== names) {
    $("renders").dataset.names = names;
    $("renders").replaceChildren(...out.renders.map((name, i) => {
      const li = document.createElement("li");
      const img = document.createElement("img");
      img.src = `/api/jobs/${encodeURIComponent(job)}/image/run/renders/${encodeURIComponent(name)}`;
      const v = out.eval && out.eval.views ? out.eval.views[i] : null;
      img.alt = `evaluation render ${name}`;
      const cap = document.createElement("span");
      cap.textContent = v ? `${v.name}: ${fmt(v.psnr, 2, " dB")}, SSIM ${fmt(v.ssim, 3)}` : name;
      li.append(img, cap);
      return li;
    }));
  }
}

function showFigures(job, evaluation) {
  const ev = job ? stage(job, "evaluate") : null;
  $("training-state").textContent = job ? (job.stages || []).filter((s) => s.state !== "skipped" && s.name !== "capture")
    .map((s) => `${s.name} ${s.state}`).join(", ") : "";
  const lastPsnr = curve.length ? curve[curve.length - 1].psnr : null;
  $("train-psnr").textContent = fmt(job && job.train_psnr != null ? job.train_psnr : lastPsnr, 2, " dB");
  const psnr = evaluation ? evaluation.psnr : job && job.psnr;
  const ssim = evaluation ? evaluation.ssim : job && job.ssim;
  $("eval-psnr").textContent = ev && ev.state === "done" ? fmt(psnr, 2, " dB") : (ev ? ev.state : "–");
  $("eval-ssim").textContent = ev && ev.state === "done" ? fmt(ssim, 3) : (ev ? ev.state : "–");
}

onProgress((info) => {
  if (!visible || info.job !== $("training-job").value || info.stage !== "train") return;
  if (typeof info.psnr === "number" && typeof info.step === "number") {
    if (!curve.length || info.step > curve[curve.length - 1].step) {
      curve.push({ step: info.step, psnr: info.psnr });
      draw();
      $("train-psnr").textContent = `${info.psnr.toFixed(2)} dB`;
    }
  }
});

onJob((job) => {
  if (!visible) return;
  const changed = picker();
  if (changed) { load(); return; }
  if (job.job !== $("training-job").value) return;
  const key = (job.stages || []).map((s) => s.state).join();
  if (key !== lastKey) { lastKey = key; load(); } else showFigures(job, null);
});
$("training-job").addEventListener("change", load);

export function show(job) {
  visible = true;
  picker();
  if (job && jobs.has(job)) $("training-job").value = job;
  load();
}

export function hide() { visible = false; }
