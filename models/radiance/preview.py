"""Render previews (a view, an orbit, a contact sheet, a side-by-side comparison) from a run's
exported ONNX graphs with onnxruntime and numpy alone.

This path must never import torch (it has to start fast and run where torch is absent); it returns
arrays and encoded bytes, and leaves writing files to the caller.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from radiance.errors import RadianceError
from radiance.rundir import RunDir

log = logging.getLogger(__name__)

RENDERERS = ("volume", "raymarcher", "avr")
FORMAT_VERSION = 1
METADATA_KEY = "arcscan"
# Points evaluated per session call: bounds the graph's intermediate tensors (~100 floats a point)
# to a few hundred MB whatever the image size.
POINTS_PER_TILE = 1 << 20


def session_options(threads: int | None = None) -> Any:
    """CPU-tuned options: all graph optimisations, `threads` intra-op threads, no inter-op pool
    (the graphs are one chain, so a second pool only adds contention on a 2-core machine)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.intra_op_num_threads = int(threads or os.cpu_count() or 1)
    opts.inter_op_num_threads = 1
    opts.enable_cpu_mem_arena = True
    opts.log_severity_level = 3
    return opts


@dataclass
class Camera:
    """Pinhole camera: c2w (3, 4) OpenGL (x right, y up, looking down -z), focal lengths in pixels."""

    c2w: np.ndarray
    width: int
    height: int
    fx: float
    fy: float

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions (H * W, 3) float32 through pixel centres, row-major."""
        ys, xs = np.meshgrid(np.arange(self.height, dtype=np.float32), np.arange(self.width, dtype=np.float32),
                             indexing="ij")
        d_cam = np.stack([(xs + 0.5 - 0.5 * self.width) / self.fx, -(ys + 0.5 - 0.5 * self.height) / self.fy,
                          -np.ones_like(xs)], axis=-1).reshape(-1, 3)
        d = d_cam @ self.c2w[:3, :3].T.astype(np.float32)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(self.c2w[:3, 3].astype(np.float32), d.shape)
        return np.ascontiguousarray(o, dtype=np.float32), np.ascontiguousarray(d, dtype=np.float32)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """c2w (3, 4) of a camera at `eye` looking at `target`, OpenGL convention."""
    fwd = target - eye
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight along up: any right vector will do
        right = np.cross(fwd, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    return np.stack([right, true_up, -fwd, eye], axis=1).astype(np.float32)


def orbit_cameras(camera: dict[str, Any], n: int, width: int, height: int) -> list[Camera]:
    """`n` cameras evenly spaced in azimuth around the scene at the training cameras' median radius
    and elevation (from the graph metadata's `camera`)."""
    centre = np.asarray(camera["centre"], dtype=np.float64)
    up = np.asarray(camera.get("up", [0.0, 0.0, 1.0]), dtype=np.float64)
    radius, el = float(camera["radius"]), math.radians(float(camera["elevation_deg"]))
    fx = 0.5 * width / math.tan(0.5 * math.radians(float(camera["fov_x_deg"])))
    out = []
    for k in range(n):
        az = 2.0 * math.pi * k / n
        eye = centre + radius * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        out.append(Camera(look_at(eye, centre, up), width, height, fx, fx))
    return out


def _read_metadata(path: Path, props: dict[str, str]) -> dict[str, Any]:
    raw = props.get(METADATA_KEY)
    if raw is None:
        raise RadianceError(f"{path}: ONNX file has no '{METADATA_KEY}' metadata; it was not written by "
                            "`python -m radiance export`, export the run again")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError:
        raise RadianceError(f"{path}: '{METADATA_KEY}' metadata is not valid JSON; export the run again") from None
    if meta.get("format") != FORMAT_VERSION:
        raise RadianceError(f"{path}: preview format {meta.get('format')!r}, this version reads {FORMAT_VERSION}; "
                            "export the run again")
    return meta


class PreviewModel:
    """One exported graph in an onnxruntime session, checked against what the previews expect."""

    def __init__(self, path: Path | str, renderer: str | None = None, threads: int | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise RadianceError(f"{self.path}: no such ONNX file; run `python -m radiance export RUN` first")
        try:
            self.session = ort.InferenceSession(str(self.path), session_options(threads),
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own unrelated types for every kind of bad file
            first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
            raise RadianceError(f"{self.path}: not a loadable ONNX model ({first}); export the run again") from None
        self.meta = _read_metadata(self.path, self.session.get_modelmeta().custom_metadata_map)
        self.renderer = str(self.meta.get("renderer"))
        if renderer is not None and self.renderer != renderer:
            raise RadianceError(f"{self.path}: holds the {self.renderer!r} renderer, expected {renderer!r}")
        self._check_signature()
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.background = np.asarray(self.meta.get("background", [1.0, 1.0, 1.0]), dtype=np.float32)
        lo, hi = self.meta["scene_box"]["aabb_min"], self.meta["scene_box"]["aabb_max"]
        self.aabb_min, self.aabb_max = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        self.near, self.far = float(self.meta["near"]), float(self.meta["far"])
        per_ray = int(self.meta.get("samples") or self.meta.get("avr", {}).get("samples") or 1)
        per_ray += int(self.meta.get("raymarcher", {}).get("steps", 0))
        self.tile = max(1024, POINTS_PER_TILE // per_ray)

    def _check_signature(self) -> None:
        inputs = {i.name: i for i in self.session.get_inputs()}
        if set(inputs) != {"origins", "directions"}:
            raise RadianceError(f"{self.path}: graph inputs are {sorted(inputs)}, expected origins and directions")
        for i in inputs.values():
            if i.type != "tensor(float)" or len(i.shape) != 2 or i.shape[1] != 3:
                raise RadianceError(f"{self.path}: input {i.name} is {i.type} {i.shape}, expected float32 (N, 3)")
        outputs = [o.name for o in self.session.get_outputs()]
        if not outputs or outputs[0] != "rgb" or "depth" not in outputs:
            raise RadianceError(f"{self.path}: graph outputs are {outputs}, expected rgb first, then depth")

    def render_rays(self, origins: np.ndarray, directions: np.ndarray, skip_misses: bool = True) -> dict[str, np.ndarray]:
        """rgb (N, 3), depth (N,) (and opacity for volume) for N rays, in tiles. Rays that miss the
        scene box are not sent to the graph at all: they get the background and depth `far`."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
            raise RadianceError(f"rays must be two (N, 3) arrays, got {o.shape} and {d.shape}")
        n = o.shape[0]
        idx = np.flatnonzero(self.box_hits(o, d)) if skip_misses else np.arange(n)
        out = {"rgb": np.tile(self.background, (n, 1)), "depth": np.full(n, self.far, np.float32)}
        if "opacity" in self.output_names:
            out["opacity"] = np.zeros(n, np.float32)
        for s in range(0, len(idx), self.tile):
            sel = idx[s:s + self.tile]
            res = self.session.run(self.output_names, {"origins": o[sel], "directions": d[sel]})
            for name, value in zip(self.output_names, res):
                if name in out:
                    out[name][sel] = value
        return out

    def box_hits(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Slab test against the scene box within [near, far] (the graphs do the same per ray)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) < 1e-9, 1e-9, d)
            ta, tb = (self.aabb_min - o) * inv, (self.aabb_max - o) * inv
        t0 = np.maximum(np.minimum(ta, tb).max(-1), self.near)
        t1 = np.minimum(np.maximum(ta, tb).min(-1), self.far)
        return t1 > t0

    def render(self, camera: Camera) -> dict[str, Any]:
        """Render one camera: rgb (H, W, 3) float32 in [0, 1], depth (H, W), seconds."""
        o, d = camera.rays()
        t = time.perf_counter()
        out = self.render_rays(o, d)
        seconds = time.perf_counter() - t
        h, w = camera.height, camera.width
        return {"rgb": np.clip(out["rgb"], 0.0, 1.0).reshape(h, w, 3), "depth": out["depth"].reshape(h, w),
                "seconds": seconds}


def load_previews(run_dir: Path | str, renderers: Sequence[str] = RENDERERS, threads: int | None = None) -> dict[str, PreviewModel]:
    """Open RUN/onnx/<renderer>.onnx for each renderer asked for."""
    run_dir = Path(run_dir)
    out = {}
    for r in renderers:
        if r not in RENDERERS:
            raise RadianceError(f"unknown renderer {r!r}; choose one of: {', '.join(RENDERERS)}")
        out[r] = PreviewModel(RunDir(run_dir).onnx(r), renderer=r, threads=threads)
    return out


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def label(img: np.ndarray, text: str) -> np.ndarray:
    """Write `text` in the top-left corner, dark on a light box so it reads on any background."""
    import cv2

    out = img.copy()
    scale = max(0.35, img.shape[1] / 640.0)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (tw + 6, th + base + 6), (255, 255, 255), -1)
    cv2.putText(out, text, (3, th + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def contact_sheet(frames: Sequence[np.ndarray], columns: int | None = None) -> np.ndarray:
    """Tile equally sized uint8 frames in a grid (blank cells white)."""
    n = len(frames)
    cols = columns or int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    h, w = frames[0].shape[:2]
    sheet = np.full((rows * h, cols * w, 3), 255, np.uint8)
    for k, f in enumerate(frames):
        r, c = divmod(k, cols)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = f
    return sheet


def encode(frames: Sequence[np.ndarray], suffix: str, fps: float = 12.0) -> bytes:
    """Encode uint8 frames as .png (first frame), .gif or .mp4 and return the file's bytes."""
    import imageio.v2 as imageio

    suffix = suffix.lower()
    if suffix in (".png", ".jpg", ".jpeg"):
        import cv2

        ok, buf = cv2.imencode(suffix, np.ascontiguousarray(frames[0][..., ::-1]))
        if not ok:
            raise RadianceError(f"could not encode a {suffix} image")
        return buf.tobytes()
    if suffix not in (".gif", ".mp4"):
        raise RadianceError(f"unsupported output type {suffix!r}; use .png, .gif or .mp4")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"out{suffix}"
        if suffix == ".gif":
            imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)
        else:
            # H.264 in yuv420p needs even sizes; macro_block_size=1 keeps odd-sized previews exact.
            frames = [f[: f.shape[0] // 2 * 2, : f.shape[1] // 2 * 2] for f in frames]
            with imageio.get_writer(path, fps=fps, codec="libx264", quality=8, macro_block_size=1,
                                    ffmpeg_log_level="error") as w:
                for f in frames:
                    w.append_data(f)
        return path.read_bytes()
