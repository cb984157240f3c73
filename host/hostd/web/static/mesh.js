// Mesh: a job's mesh (its mesh stage's file, sent by hostd as positions in mm, normals, indices
// and vertex colours: hostd/web/mesh.py) in plain WebGL. Drag (or the arrow keys) to orbit,
// the wheel (or + and -) to zoom; vertex colours where the file has them, else a plain grey.
import { $, fillJobPicker, jobs, onJob } from "./core.js";

const MAGIC = "ASMESH1\0";
const BACKGROUND = [0.97, 0.97, 0.97];

const VERTEX = `#version 300 es
in vec3 position;
in vec3 normal;
in vec4 colour;
uniform mat4 mvp;
uniform mat3 rot;
out vec3 vNormal;
out vec4 vColour;
void main() {
  vNormal = rot * normal;
  vColour = colour;
  gl_Position = mvp * vec4(position, 1.0);
}`;

const FRAGMENT = `#version 300 es
precision mediump float;
in vec3 vNormal;
in vec4 vColour;
out vec4 outColour;
void main() {
  vec3 n = normalize(vNormal);
  if (!gl_FrontFacing) n = -n;
  // A key light over the viewer's shoulder and a weaker fill from the other side.
  float light = 0.35 + 0.55 * max(dot(n, normalize(vec3(0.4, 0.5, 1.0))), 0.0)
              + 0.2 * max(dot(n, normalize(vec3(-0.6, -0.2, 0.5))), 0.0);
  outColour = vec4(vColour.rgb * light, 1.0);
}`;

let gl = null, program = null, loc = {};
let mesh = null;  // {head, count, centre, radius}
let view = { az: 30, el: 25, zoom: 1 };
let shownJob = null;
let visible = false;

function parse(buffer) {
  const bytes = new Uint8Array(buffer);
  const magic = String.fromCharCode(...bytes.subarray(0, 8));
  if (magic !== MAGIC) throw new Error("hostd sent something that is not a mesh");
  const n = new DataView(buffer).getUint32(8, true);
  const head = JSON.parse(new TextDecoder().decode(bytes.subarray(12, 12 + n)));
  let off = 12 + n;
  const take = (Type, count) => {
    const arr = new Type(buffer, off, count);
    off += count * Type.BYTES_PER_ELEMENT;
    return arr;
  };
  const positions = take(Float32Array, head.vertices * 3);
  const normals = take(Float32Array, head.vertices * 3);
  const indices = take(Uint32Array, head.faces * 3);
  const colours = head.colours ? take(Uint8Array, head.vertices * 4) : null;
  return { head, positions, normals, indices, colours };
}

function shader(type, text) {
  const s = gl.createShader(type);
  gl.shaderSource(s, text);
  gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
  return s;
}

function setup() {
  if (gl) return true;
  const canvas = $("mesh");
  gl = canvas.getContext("webgl2", { antialias: true, preserveDrawingBuffer: true });
  if (!gl) {
    $("mesh-note").textContent = "this browser has no WebGL 2: the mesh cannot be shown here (arcscan job mesh JOB --out FILE fetches it)";
    return false;
  }
  program = gl.createProgram();
  gl.attachShader(program, shader(gl.VERTEX_SHADER, VERTEX));
  gl.attachShader(program, shader(gl.FRAGMENT_SHADER, FRAGMENT));
  gl.linkProgram(program);
  if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
  for (const name of ["position", "normal", "colour"]) loc[name] = gl.getAttribLocation(program, name);
  for (const name of ["mvp", "rot"]) loc[name] = gl.getUniformLocation(program, name);
  gl.enable(gl.DEPTH_TEST);
  return true;
}

function buffer(target, data) {
  const b = gl.createBuffer();
  gl.bindBuffer(target, b);
  gl.bufferData(target, data, gl.STATIC_DRAW);
  return b;
}

function upload(m) {
  if (mesh) for (const b of mesh.buffers) gl.deleteBuffer(b);
  const vao = gl.createVertexArray();
  gl.bindVertexArray(vao);
  const attrib = (name, data, size, type, normalised) => {
    const b = buffer(gl.ARRAY_BUFFER, data);
    gl.enableVertexAttribArray(loc[name]);
    gl.vertexAttribPointer(loc[name], size, type, normalised, 0, 0);
    return b;
  };
  const buffers = [attrib("position", m.positions, 3, gl.FLOAT, false),
                   attrib("normal", m.normals, 3, gl.FLOAT, false)];
  if (m.colours) buffers.push(attrib("colour", m.colours, 4, gl.UNSIGNED_BYTE, true));
  else {
    gl.disableVertexAttribArray(loc.colour);
    gl.vertexAttrib4f(loc.colour, 0.72, 0.74, 0.78, 1.0);
  }
  buffers.push(buffer(gl.ELEMENT_ARRAY_BUFFER, m.indices));
  gl.bindVertexArray(null);
  const [lo, hi] = m.head.bbox_mm;
  const centre = lo.map((v, i) => (v + hi[i]) / 2);
  const radius = Math.max(1e-6, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2);
  mesh = { head: m.head, vao, buffers, count: m.indices.length, centre, radius };
}

// Column-major 4x4 helpers (WebGL's order).
function multiply(a, b) {
  const out = new Float32Array(16);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
    let s = 0;
    for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
    out[c * 4 + r] = s;
  }
  return out;
}

function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
  return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
}

// The world is z up (the turntable's axis); the eye orbits the mesh's centre at azimuth az and
// elevation el. Returns the camera's right, up and back axes in world coordinates.
function rotation(az, el) {
  const a = az * Math.PI / 180, e = el * Math.PI / 180;
  const ca = Math.cos(a), sa = Math.sin(a), ce = Math.cos(e), se = Math.sin(e);
  return [[-sa, ca, 0], [-se * ca, -se * sa, ce], [ce * ca, ce * sa, se]];
}

export function draw() {
  if (!gl || !mesh) return;
  const canvas = $("mesh");
  gl.viewport(0, 0, canvas.width, canvas.height);
  gl.clearColor(...BACKGROUND, 1);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  const [right, up, back] = rotation(view.az, view.el);
  const dist = mesh.radius * 2.8 / view.zoom;
  const c = mesh.centre;
  const t = (axis) => -(axis[0] * c[0] + axis[1] * c[1] + axis[2] * c[2]);
  const viewM = new Float32Array([
    right[0], up[0], back[0], 0,
    right[1], up[1], back[1], 0,
    right[2], up[2], back[2], 0,
    t(right), t(up), t(back) - dist, 1]);
  const proj = perspective(35 * Math.PI / 180, canvas.width / canvas.height,
                           Math.max(dist - mesh.radius * 2, dist * 0.01), dist + mesh.radius * 2);
  gl.useProgram(program);
  gl.uniformMatrix4fv(loc.mvp, false, multiply(proj, viewM));
  gl.uniformMatrix3fv(loc.rot, false, new Float32Array([right[0], up[0], back[0], right[1], up[1], back[1],
                                                        right[2], up[2], back[2]]));
  gl.bindVertexArray(mesh.vao);
  gl.drawElements(gl.TRIANGLES, mesh.count, gl.UNSIGNED_INT, 0);
  gl.bindVertexArray(null);
  canvas.dataset.az = String(view.az);
  canvas.dataset.el = String(view.el);
  canvas.dataset.zoom = String(view.zoom);
  canvas.dataset.draws = String(Number(canvas.dataset.draws || 0) + 1);
}

function describe(head, job) {
  const [lo, hi] = head.bbox_mm;
  const size = lo.map((v, i) => (hi[i] - v).toFixed(1)).join(" × ");
  const rec = jobs.get(job);
  const tight = rec && rec.mesh ? (rec.mesh.watertight ? "watertight" : "not watertight") : "";
  const shown = head.decimated ? ` (${head.faces} shown)` : "";
  return `${head.source_faces} faces${shown}, ${tight}${tight ? ", " : ""}${size} mm` +
         `${head.colours ? ", vertex colours" : ""}`;
}

async function load(job) {
  const note = $("mesh-note");
  shownJob = job;
  if (!job) { note.textContent = "no job has a mesh yet (start a scan with mesh checked)"; return; }
  if (!setup()) return;
  note.textContent = `loading ${job}'s mesh…`;
  const res = await fetch(`/api/jobs/${encodeURIComponent(job)}/mesh.bin`, { credentials: "same-origin" });
  if (shownJob !== job) return;
  if (!res.ok) {
    const out = await res.json().catch(() => ({ err: res.status, msg: res.statusText }));
    note.textContent = `${out.err}: ${out.msg}`;
    return;
  }
  const m = parse(await res.arrayBuffer());
  upload(m);
  view = { az: 30, el: 25, zoom: 1 };
  $("mesh").dataset.job = job;
  $("mesh").dataset.colours = String(m.head.colours);
  note.textContent = describe(m.head, job);
  const rec = jobs.get(job);
  const link = $("mesh-file");
  if (rec && rec.mesh) link.textContent = rec.mesh.path;
  draw();
}

function picker() {
  const changed = fillJobPicker($("mesh-job"), (j) => !!j.mesh);
  const job = $("mesh-job").value;
  if (visible && (changed || job !== shownJob)) load(job);
}

onJob(() => picker());
$("mesh-job").addEventListener("change", () => load($("mesh-job").value));

// Orbit and zoom.
const canvas = $("mesh");
let drag = null;
canvas.addEventListener("pointerdown", (e) => {
  drag = { x: e.clientX, y: e.clientY };
  canvas.setPointerCapture(e.pointerId);
});
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  view.az -= (e.clientX - drag.x) * 0.5;
  view.el = Math.max(-89, Math.min(89, view.el + (e.clientY - drag.y) * 0.5));
  drag = { x: e.clientX, y: e.clientY };
  requestAnimationFrame(draw);
});
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("pointercancel", () => { drag = null; });
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  view.zoom = Math.max(0.3, Math.min(8, view.zoom * Math.exp(-e.deltaY * 0.001)));
  requestAnimationFrame(draw);
}, { passive: false });
canvas.addEventListener("keydown", (e) => {
  const moves = { ArrowLeft: [-10, 0], ArrowRight: [10, 0], ArrowUp: [0, 10], ArrowDown: [0, -10] };
  if (moves[e.key]) {
    view.az += moves[e.key][0];
    view.el = Math.max(-89, Math.min(89, view.el + moves[e.key][1]));
  } else if (e.key === "+" || e.key === "=") view.zoom = Math.min(8, view.zoom * 1.2);
  else if (e.key === "-") view.zoom = Math.max(0.3, view.zoom / 1.2);
  else return;
  e.preventDefault();
  draw();
});

export function show(job) {
  visible = true;
  picker();
  const rec = job && jobs.get(job);
  if (rec && rec.mesh) $("mesh-job").value = job;
  if ($("mesh-job").value && $("mesh-job").value !== shownJob) load($("mesh-job").value);
}

export function hide() { visible = false; }
