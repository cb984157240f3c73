"""Frames of a trained object for the web page's preview: a run's exported ONNX graphs rendered
with onnxruntime inside hostd, at the orbit angle the page asks for.

The contract is the exported file alone (RUN/onnx/<renderer>.onnx: inputs origins and
directions (N, 3) float32, outputs rgb first and depth, the `arcscan` metadata with the scene
box, near/far, background and the training cameras' orbit), so this never imports radiance.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from hostd.errors import HostdError

RENDERERS = ("raymarcher", "avr", "volume")
FORMAT_VERSION = 1
METADATA_KEY = "arcscan"
SIZE_RANGE = (16, 640)
SIZES_KEPT = 4  # frame sizes whose camera-frame directions a renderer keeps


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
        self._dirs: dict[tuple[int, int], np.ndarray] = {}

    def pose(self, az_deg: float, el_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """The eye and the camera-to-world rotation (columns right, up, back) of a camera on the
        training cameras' orbit (radius, centre from the metadata) at azimuth/elevation, looking
        at the centre (OpenGL camera)."""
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
        return eye.astype(np.float32), np.stack([right, true_up, -fwd], axis=1).astype(np.float32)

    def directions(self, width: int, height: int) -> np.ndarray:
        """Unit pixel-centre directions in the camera's frame, (height * width, 3) float32,
        made once per size (read-only: every pose only rotates them)."""
        key = (width, height)
        dirs = self._dirs.get(key)
        if dirs is None:
            focal = 0.5 * width / math.tan(0.5 * math.radians(float(self.camera["fov_x_deg"])))
            ys, xs = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                                 indexing="ij")
            d = np.stack([(xs + 0.5 - 0.5 * width) / focal, -(ys + 0.5 - 0.5 * height) / focal,
                          -np.ones_like(xs)], -1).reshape(-1, 3)
            dirs = (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)
            dirs.flags.writeable = False
            while len(self._dirs) >= SIZES_KEPT:
                self._dirs.pop(next(iter(self._dirs)))
            self._dirs[key] = dirs
        return dirs

    def rays(self, az_deg: float, el_deg: float, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre rays (origins, unit directions), (height * width, 3) float32 each, of
        the orbit camera at azimuth/elevation (see `pose`)."""
        eye, rot = self.pose(az_deg, el_deg)
        d = self.directions(width, height) @ rot.T
        return np.ascontiguousarray(np.broadcast_to(eye, d.shape)), d

    def _hits(self, eye: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Rays from `eye` along `d` that cross the scene box within [near, far]; the rest are
        background. One axis at a time on columns (numpy's reductions over a last axis of 3
        cost ~30x more); a ray parallel to a slab that starts on its plane gets NaN there, and
        fmin/fmax leave it to the other axes."""
        t0 = np.full(len(d), self.near, np.float32)
        t1 = np.full(len(d), self.far, np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            for k in range(3):
                inv = 1.0 / d[:, k]
                ta, tb = (self.lo[k] - eye[k]) * inv, (self.hi[k] - eye[k]) * inv
                np.fmax(t0, np.fmin(ta, tb), out=t0)
                np.fmin(t1, np.fmax(ta, tb), out=t1)
        return np.flatnonzero(t1 > t0)

    def frame(self, az_deg: float, el_deg: float, width: int, height: int,
              stages: Stages | None = None) -> tuple[np.ndarray, float]:
        """RGB uint8 (height, width, 3) and the seconds the graph took; `stages` (if given)
        gets each step's wall and CPU time."""
        stages = stages if stages is not None else Stages()
        with stages("rays"):
            eye, rot = self.pose(az_deg, el_deg)
            d = self.directions(width, height) @ rot.T
        with stages("cull"):
            hit = self._hits(eye, d)
            everything = len(hit) == len(d)
            if not everything:
                d = d[hit]
            o = np.ascontiguousarray(np.broadcast_to(eye, d.shape))
        with self.lock:
            t = time.perf_counter()
            with stages("graph", process=True):
                out = self.session.run(["rgb"], {"origins": o, "directions": d})[0] if len(d) else None
            seconds = time.perf_counter() - t
        with stages("compose"):
            if everything:
                rgb = out
            else:
                rgb = np.empty((width * height, 3), np.float32)
                rgb[:] = self.background
                if out is not None:
                    rgb[hit] = out
            img = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8).reshape(height, width, 3)
        return img, seconds


class Stages:
    """Wall and CPU milliseconds of a frame's named steps, in the order they ran. A step's CPU
    is its thread's (`time.thread_time`), or with `process=True` the whole process's, for a
    step that runs on other threads too (onnxruntime's pool)."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str, process: bool = False) -> Iterator[None]:
        clock = time.process_time if process else time.thread_time
        w, c = time.perf_counter(), clock()
        try:
            yield
        finally:
            self.wall[name] = self.wall.get(name, 0.0) + 1000.0 * (time.perf_counter() - w)
            self.cpu[name] = self.cpu.get(name, 0.0) + 1000.0 * (clock() - c)

    def as_dict(self) -> dict[str, list[float]]:
        """{step: [wall ms, cpu ms]}, rounded to 0.01 ms (what a frame's metadata carries)."""
        return {k: [round(self.wall[k], 2), round(self.cpu[k], 2)] for k in self.wall}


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


class Worker:
    """One thread that renders every preview frame hostd makes (the cores are the renderer's:
    two frames at once only slow both). Each client (`owner`) has at most one frame waiting:
    a newer `submit` replaces the one not yet started, whose future is cancelled, so a drag
    never queues stale views. Waiting owners take turns in the order they asked."""

    def __init__(self, name: str = "preview") -> None:
        self._cond = threading.Condition()
        self._waiting: OrderedDict[Any, tuple[Callable[[], Any], Future]] = OrderedDict()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, owner: Any, fn: Callable[[], Any]) -> Future:
        future: Future = Future()
        with self._cond:
            if self._closed:
                raise PreviewError("the preview worker has stopped")
            stale = self._waiting.pop(owner, None)
            self._waiting[owner] = (fn, future)
            self._cond.notify()
        if stale is not None:
            stale[1].cancel()
        return future

    def drop(self, owner: Any) -> None:
        """Forget `owner`'s waiting frame (its client went away)."""
        with self._cond:
            stale = self._waiting.pop(owner, None)
        if stale is not None:
            stale[1].cancel()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            waiting, self._waiting = list(self._waiting.values()), OrderedDict()
            self._cond.notify()
        for _, future in waiting:
            future.cancel()
        self._thread.join(timeout=5)  # a daemon: a long frame (the volume renderer) is left to end alone

    def _run(self) -> None:
        claimed = None
        while True:
            job, claimed = claimed or self._take(wait=True), None
            if job is None:
                return
            fn, future = job
            if self._closed:
                future.set_exception(PreviewError("the preview worker has stopped"))
                continue
            try:
                result, error = fn(), None
            except BaseException as exc:  # the client gets it; the worker goes on
                result, error = None, exc
            # Take the next waiting view before this one's client hears of it: its answer
            # brings a newer view, which would otherwise replace the one that is next.
            claimed = self._take(wait=False)
            if error is None:
                future.set_result(result)
            else:
                future.set_exception(error)

    def _take(self, wait: bool) -> tuple[Callable[[], Any], Future] | None:
        """The next waiting frame, marked running (None: none waits and `wait` is False, or closed)."""
        with self._cond:
            while True:
                while wait and not self._waiting and not self._closed:
                    self._cond.wait()
                if self._closed or not self._waiting:
                    return None
                _, job = self._waiting.popitem(last=False)
                if job[1].set_running_or_notify_cancel():
                    return job


def encode_jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise PreviewError("could not encode a JPEG frame")
    return buf.tobytes()
