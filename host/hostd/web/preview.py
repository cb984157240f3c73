"""Frames of a trained object for the web page's preview: a run's exported ONNX graphs rendered
with onnxruntime inside hostd, at the orbit angle the page asks for.

The contract is the exported file alone (RUN/onnx/<renderer>.onnx: inputs origins and
directions (N, 3) float32, outputs rgb first and depth, the `arcscan` metadata with the scene
box, near/far, background and the training cameras' orbit), so this never imports radiance.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from hostd.errors import HostdError

RENDERERS = ("raymarcher", "avr", "volume")
FORMAT_VERSION = 1
METADATA_KEY = "arcscan"
SIZE_RANGE = (16, 640)


class PreviewError(HostdError):
    """A run whose previews cannot be shown; the message says which file and why."""


def session_options(threads: int | None) -> Any:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.intra_op_num_threads = int(threads or os.cpu_count() or 1)
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    # No busy-waiting between frames: hostd shares the cores with the rig link and a training
    # child, and spinning threads lose more than they win there (measured: 649 -> 444 ms a
    # Raymarcher frame at 160x120 on a loaded 2-core machine).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return opts


class Renderer:
    """One exported graph in an onnxruntime session; `frame(az, el, w, h)` renders an orbit view."""

    def __init__(self, path: Path, threads: int | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise PreviewError(f"{self.path.name} is not in {self.path.parent}: the run's export "
                               "has not written it")
        try:
            self.session = ort.InferenceSession(str(self.path), session_options(threads),
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime's errors have no common type
            raise PreviewError(f"{self.path}: not a loadable ONNX graph ({str(exc)[:160]})") from None
        raw = self.session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        try:
            meta = json.loads(raw) if raw else None
        except ValueError:
            meta = None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
            raise PreviewError(f"{self.path}: no preview metadata of format {FORMAT_VERSION}; "
                               "export the run again")
        inputs = {i.name for i in self.session.get_inputs()}
        self.outputs = [o.name for o in self.session.get_outputs()]
        if inputs != {"origins", "directions"} or not self.outputs or self.outputs[0] != "rgb":
            raise PreviewError(f"{self.path}: graph takes {sorted(inputs)} and gives {self.outputs}, "
                               "not origins/directions to rgb")
        self.meta = meta
        self.camera = meta["camera"]
        self.background = np.asarray(meta.get("background", [1.0, 1.0, 1.0]), np.float32)
        self.lo = np.asarray(meta["scene_box"]["aabb_min"], np.float32)
        self.hi = np.asarray(meta["scene_box"]["aabb_max"], np.float32)
        self.near, self.far = float(meta["near"]), float(meta["far"])
        self.lock = threading.Lock()  # one frame at a time: the session's threads are the CPU

    def rays(self, az_deg: float, el_deg: float, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre rays of a camera on the training cameras' orbit (radius, centre, field of
        view from the metadata) at azimuth/elevation, looking at the centre (OpenGL camera)."""
        cam = self.camera
        centre = np.asarray(cam["centre"], np.float64)
        up = np.asarray(cam.get("up", [0.0, 0.0, 1.0]), np.float64)
        az, el = math.radians(az_deg), math.radians(el_deg)
        eye = centre + float(cam["radius"]) * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        fwd = (centre - eye) / np.linalg.norm(centre - eye)
        right = np.cross(fwd, up)
        if np.linalg.norm(right) < 1e-6:
            right = np.cross(fwd, np.array([1.0, 0.0, 0.0]))
        right /= np.linalg.norm(right)
        true_up = np.cross(right, fwd)
        focal = 0.5 * width / math.tan(0.5 * math.radians(float(cam["fov_x_deg"])))
        ys, xs = np.meshgrid(np.arange(height, dtype=np.float32), np.arange(width, dtype=np.float32),
                             indexing="ij")
        d_cam = np.stack([(xs + 0.5 - 0.5 * width) / focal, -(ys + 0.5 - 0.5 * height) / focal,
                          -np.ones_like(xs)], -1).reshape(-1, 3)
        rot = np.stack([right, true_up, -fwd], axis=1).astype(np.float32)
        d = d_cam @ rot.T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(eye.astype(np.float32), d.shape)
        return np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)

    def _hits(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Rays that cross the scene box within [near, far]; the rest are background."""
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) < 1e-9, 1e-9, d)
            ta, tb = (self.lo - o) * inv, (self.hi - o) * inv
        t0 = np.maximum(np.minimum(ta, tb).max(-1), self.near)
        t1 = np.minimum(np.maximum(ta, tb).min(-1), self.far)
        return np.flatnonzero(t1 > t0)

    def frame(self, az_deg: float, el_deg: float, width: int, height: int) -> tuple[np.ndarray, float]:
        """RGB uint8 (height, width, 3) and the seconds the graph took."""
        o, d = self.rays(az_deg, el_deg, width, height)
        rgb = np.tile(self.background, (o.shape[0], 1))
        hit = self._hits(o, d)
        with self.lock:
            t = time.perf_counter()
            if len(hit):
                rgb[hit] = self.session.run(["rgb"], {"origins": o[hit], "directions": d[hit]})[0]
            seconds = time.perf_counter() - t
        img = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8).reshape(height, width, 3)
        return img, seconds


class Previews:
    """The renderers of the runs the page has opened, loaded once each (a session costs ~1 s);
    the `keep` most recently used stay open."""

    def __init__(self, threads: int | None = None, keep: int = 6) -> None:
        self.threads, self.keep = threads, keep
        self._lock = threading.Lock()
        self._loaded: OrderedDict[tuple[str, str], Renderer] = OrderedDict()

    def get(self, run_dir: Path, renderer: str) -> Renderer:
        if renderer not in RENDERERS:
            raise PreviewError(f"renderer {renderer!r} is not one of {', '.join(RENDERERS)}")
        key = (str(run_dir), renderer)
        with self._lock:
            if key not in self._loaded:
                self._loaded[key] = Renderer(Path(run_dir) / "onnx" / f"{renderer}.onnx", self.threads)
                while len(self._loaded) > self.keep:
                    self._loaded.popitem(last=False)
            self._loaded.move_to_end(key)
            return self._loaded[key]


def encode_jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise PreviewError("could not encode a JPEG frame")
    return buf.tobytes()
