"""Frames of a trained object for the web page's preview: a run's exported ONNX graphs rendered
with onnxruntime inside hostd, at the orbit angle the page asks for.

The contract is the exported file alone (RUN/onnx/<renderer>.onnx: inputs origins and
directions (N, 3) float32, outputs rgb first and depth, the `arcscan` metadata with the scene
box, near/far, background and the training cameras' orbit), so this never imports radiance.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from hostd.config import PREVIEW_THREADS
from hostd.dataset import sha256_file
from hostd.errors import HostdError

RENDERERS = ("raymarcher", "avr", "volume")
FORMAT_VERSION = 1
METADATA_KEY = "arcscan"
SIZE_RANGE = (16, 640)
SIZES_KEPT = 4  # frame sizes whose camera-frame directions a renderer keeps


class PreviewError(HostdError):
    """A run whose previews cannot be shown; the message says which file and why."""


# The first pass of a frame renders every COARSE-th pixel of every COARSE-th row; the rest are
# rendered only near a first-pass pixel that is not background (see Renderer.frame).
COARSE = 4
CACHE_FORMAT = 1  # of the optimised graphs kept in a cache folder (see open_session)
_log = logging.getLogger(__name__)


def session_options(threads: int, optimized: Path | None = None, optimize: bool = True) -> Any:
    """onnxruntime's settings for a preview session: `threads` intra-op threads, one inter-op
    thread, nodes in sequence, no busy-waiting. `optimize` False: the graph is already
    optimised (a cached one), take it as it is; `optimized`: write the optimised graph there."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimize
                                     else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    # No busy-waiting between nodes and frames: hostd shares the cores with the rig link, the
    # broker and a training child, and spinning threads lose more than they win there
    # (measured: CPU a Raymarcher frame at 160x120 doubles, its wall time with it).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if optimized is not None:
        opts.optimized_model_filepath = str(optimized)
    return opts


def check_threads(threads: Any, what: str = "preview threads") -> int:
    lo, hi = PREVIEW_THREADS
    if isinstance(threads, bool) or not isinstance(threads, int) or not lo <= threads <= hi:
        raise PreviewError(f"{what} must be a whole number {lo}-{hi}, got {threads!r}")
    return threads


def open_session(path: Path, threads: int, cache_dir: Path | None = None) -> tuple[Any, str]:
    """An onnxruntime session of the graph at `path`, and how it was opened ("optimised",
    "cached" or "optimised, cached"). With `cache_dir`, the graph as onnxruntime optimised it is
    kept there (one file per source path, beside a .json naming the source's sha256, the
    onnxruntime version and CACHE_FORMAT) and the next open loads it without optimising again
    (about half the open's CPU) while all three still match; a changed source replaces it. A
    cache that cannot be read or written is passed over (logged): the session is made from the
    source."""
    import onnxruntime as ort

    providers = ["CPUExecutionProvider"]
    if cache_dir is None:
        return ort.InferenceSession(str(path), session_options(threads), providers=providers), "optimised"
    stem = f"{path.stem}-{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:16]}"
    cached, note = cache_dir / f"{stem}.onnx", cache_dir / f"{stem}.json"
    want = {"format": CACHE_FORMAT, "onnxruntime": ort.__version__, "sha256": sha256_file(path)}
    try:
        have = json.loads(note.read_text())
    except (OSError, ValueError):
        have = None
    if have == want and cached.is_file():
        try:
            return ort.InferenceSession(str(cached), session_options(threads, optimize=False),
                                        providers=providers), "cached"
        except Exception as exc:  # onnxruntime's errors have no common type
            _log.warning("preview cache %s: not loadable (%s); optimising %s again", cached,
                         str(exc)[:120], path)
    tmp = cache_dir / f".{stem}.{os.getpid()}.{threading.get_ident()}.onnx"
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _log.warning("preview cache %s: %s; not caching", cache_dir, exc.strerror)
        return ort.InferenceSession(str(path), session_options(threads), providers=providers), "optimised"
    try:
        session = ort.InferenceSession(str(path), session_options(threads, tmp), providers=providers)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:
        note.unlink(missing_ok=True)  # the note last: a half-written pair is never taken
        os.replace(tmp, cached)
        tmp_note = note.with_name(f".{note.name}.{os.getpid()}")
        tmp_note.write_text(json.dumps(want))
        os.replace(tmp_note, note)
    except OSError as exc:
        _log.warning("preview cache %s: %s; not caching", cache_dir, exc.strerror)
        tmp.unlink(missing_ok=True)
        return session, "optimised"
    return session, "optimised, cached"


class Renderer:
    """One exported graph in an onnxruntime session; `frame(az, el, w, h)` renders an orbit view."""

    def __init__(self, path: Path, threads: int = 1, cache_dir: Path | None = None,
                 coarse: int = COARSE) -> None:
        self.path = Path(path)
        check_threads(threads)
        if isinstance(coarse, bool) or not isinstance(coarse, int) or coarse < 1:
            raise PreviewError(f"coarse stride must be a whole number >= 1 (1: none), got {coarse!r}")
        self.coarse = coarse
        if not self.path.is_file():
            raise PreviewError(f"{self.path.name} is not in {self.path.parent}: the run's export "
                               "has not written it")
        try:
            self.session, self.opened = open_session(self.path, threads, cache_dir)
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
        self._grids: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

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

    def grid(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """The first pass's pixels (flat indices of every `coarse`-th pixel of every
        `coarse`-th row, (rows, columns)) and each pixel's block (the flat index in that grid of
        the first-pass pixel at its block's top-left corner), made once per size."""
        key = (width, height)
        got = self._grids.get(key)
        if got is None:
            s = self.coarse
            first = np.arange(height * width).reshape(height, width)[::s, ::s]
            block = ((np.arange(height) // s)[:, None] * first.shape[1]
                     + (np.arange(width) // s)[None, :]).ravel()
            while len(self._grids) >= SIZES_KEPT:
                self._grids.pop(next(iter(self._grids)))
            got = self._grids[key] = (first, block)
        return got

    def frame(self, az_deg: float, el_deg: float, width: int, height: int,
              stages: Stages | None = None) -> tuple[np.ndarray, float]:
        """RGB uint8 (height, width, 3) and the seconds the graph took; `stages` (if given)
        gets each step's wall and CPU time and the number of rays the graph ran on.

        Only rays that cross the scene box go to the graph. With `coarse` > 1 it runs twice:
        first on every coarse-th pixel of every coarse-th row inside the box, then only on the
        pixels of the blocks next to a first-pass pixel that is not the background (a block
        and its 8 neighbours); the rest draw as background. The object covers a quarter to a
        half of an orbit view, and a ray through empty space still costs the graph ~1/3 of one
        that hits, so this feeds it ~half the rays (Raymarcher at 160x120: 53 % of them, 55-67 %
        of the CPU; AVR 89-97 %, its misses being cheap; volume 46 %). A feature smaller than the
        stride that falls between first-pass pixels would be lost; none was in 40 views of the
        gear at strides 2-6 (every pixel within float rounding of the one-pass frame)."""
        stages = stages if stages is not None else Stages()
        with stages("rays"):
            eye, rot = self.pose(az_deg, el_deg)
            d = self.directions(width, height) @ rot.T
        n = width * height
        rgb = np.empty((n, 3), np.float32)
        rgb[:] = self.background
        with stages("cull"):
            hit = self._hits(eye, d)
            two = self.coarse > 1 and len(hit) > 0
            if two:
                inside = np.zeros(n, bool)
                inside[hit] = True
                first, block = self.grid(width, height)
                first_in = inside[first]
                hit = first[first_in]
        with self.lock:
            seconds = self._run(eye, d, hit, rgb, stages)
            if two:
                with stages("cull"):
                    rest = self._second_pass(rgb, first, first_in, block, inside)
                seconds += self._run(eye, d, rest, rgb, stages)
        with stages("compose"):
            img = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8).reshape(height, width, 3)
        return img, seconds

    def _run(self, eye: np.ndarray, d: np.ndarray, idx: np.ndarray, rgb: np.ndarray, stages: Stages) -> float:
        """The graph on the rays of pixels `idx` (from `eye` along `d[idx]`), written into `rgb`;
        the seconds it took."""
        if not len(idx):
            return 0.0
        d = d if len(idx) == len(d) else d[idx]  # C-contiguous float32 either way
        o = np.empty_like(d)
        o[:] = eye
        t = time.perf_counter()
        with stages("graph", process=True):
            rgb[idx] = self.session.run(["rgb"], {"origins": o, "directions": d})[0]
        stages.rays += len(idx)
        return time.perf_counter() - t

    def _second_pass(self, rgb: np.ndarray, first: np.ndarray, first_in: np.ndarray,
                     block: np.ndarray, inside: np.ndarray) -> np.ndarray:
        """Pixels left to render after the first pass: inside the box, not first-pass pixels,
        in a block next to (or at) a first-pass pixel that is not exactly the background (a
        renderer's miss; a faint pixel that rounds to it is kept: skipping its neighbours lost
        up to 7 levels of 255 on ~0.1 % of the pixels)."""
        shown = np.zeros(first.shape, bool)
        shown[first_in] = (rgb[first[first_in]] != self.background).any(axis=1)
        rows, cols = shown.shape
        padded = np.pad(shown, 1)
        near = np.zeros_like(shown)
        for dy in range(3):
            for dx in range(3):
                near |= padded[dy:dy + rows, dx:dx + cols]
        todo = near.ravel()[block] & inside
        todo[first.ravel()] = False
        return np.flatnonzero(todo)


class Stages:
    """Wall and CPU milliseconds of a frame's named steps, in the order they ran. A step's CPU
    is its thread's (`time.thread_time`), or with `process=True` the whole process's, for a
    step that runs on other threads too (onnxruntime's pool)."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.rays = 0  # rays the graph ran on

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
    """The renderers of the runs the page has opened, loaded once each (a session costs
    0.1-0.8 s, about half that with its optimised graph in `cache_dir`); the `keep` most
    recently used stay open."""

    def __init__(self, threads: int = 2, keep: int = 6, cache_dir: Path | None = None) -> None:
        self.threads, self.keep, self.cache_dir = check_threads(threads), keep, cache_dir
        self._lock = threading.Lock()
        self._loaded: OrderedDict[tuple[str, str], Renderer] = OrderedDict()

    def get(self, run_dir: Path, renderer: str) -> Renderer:
        if renderer not in RENDERERS:
            raise PreviewError(f"renderer {renderer!r} is not one of {', '.join(RENDERERS)}")
        key = (str(run_dir), renderer)
        with self._lock:
            if key not in self._loaded:
                self._loaded[key] = Renderer(Path(run_dir) / "onnx" / f"{renderer}.onnx", self.threads,
                                                  self.cache_dir)
                while len(self._loaded) > self.keep:
                    self._loaded.popitem(last=False)
            self._loaded.move_to_end(key)
            return self._loaded[key]


class Worker:
    """One thread that renders every preview frame hostd makes (the cores are the renderer's:
    two frames at once only slow both). Each client (`owner`) has at most one frame waiting:
    a newer `submit` replaces the one not yet started, whose future is cancelled, so a drag
    never queues stale views. Waiting owners take turns in the order they asked. A view that
    comes while the worker is idle is its next at once (not replaceable)."""

    def __init__(self, name: str = "preview") -> None:
        self._cond = threading.Condition()
        self._waiting: OrderedDict[Any, tuple[Callable[[], Any], Future]] = OrderedDict()
        self._next: tuple[Callable[[], Any], Future] | None = None  # handed to an idle worker
        self._busy = False  # rendering, or holding its next frame
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, owner: Any, fn: Callable[[], Any]) -> Future:
        future: Future = Future()
        with self._cond:
            if self._closed:
                raise PreviewError("the preview worker has stopped")
            if not self._busy:
                # An idle worker takes this view now, whether or not its thread has woken yet:
                # the page's second view in flight comes right after and would replace it.
                future.set_running_or_notify_cancel()
                self._next, self._busy = (fn, future), True
                self._cond.notify()
                return future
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
                if self._next is not None:
                    job, self._next = self._next, None
                    return job
                if self._closed or not self._waiting:
                    self._busy = False
                    if not wait or self._closed:
                        return None
                    self._cond.wait()
                    continue
                _, job = self._waiting.popitem(last=False)
                if job[1].set_running_or_notify_cancel():
                    self._busy = True
                    return job


def encode_jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise PreviewError("could not encode a JPEG frame")
    return buf.tobytes()
