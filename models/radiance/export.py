"""Export a trained run's three preview renderers (volume, Raymarcher, AVR) to ONNX with metadata.

Graphs take origins and directions (N, 3) float32 in the dataset's world frame, N dynamic, and
return rgb first, then depth (and opacity for volume). This module must never change a trained
field; it fits the Raymarcher on the frozen field first when the run has none yet.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from radiance.atomic import atomic_write_bytes
from radiance.errors import RadianceError
from radiance.renderers.avr import AVRConfig, render_avr, render_volume_uniform
from radiance.renderers.raymarcher import PointField, Raymarcher, render_raymarcher
from radiance.rundir import RunDir
from radiance.scene import SceneBox

log = logging.getLogger(__name__)

RENDERERS = ("volume", "raymarcher", "avr")
OUTPUTS = {"volume": ("rgb", "depth", "opacity"), "raymarcher": ("rgb", "depth"), "avr": ("rgb", "depth")}
METADATA_KEY = "arcscan"
FORMAT_VERSION = 1
OPSET = 18
# How the graphs are captured. "trace" (torch's TorchScript-based exporter) writes each of the three
# graphs in about a second; "dynamo" (torch.export) took ~10 s for each, with outputs equal to 1e-5
# and the same onnxruntime speed (gear run, 19200 rays: Raymarcher 92.0 vs 92.3 ms, AVR 508 vs
# 536 ms). The graphs have no data-dependent control flow, so a trace captures them whole; the ray
# count stays dynamic either way. "dynamo" is kept for the day torch drops the TorchScript exporter.
EXPORTERS = ("trace", "dynamo")


class VolumeGraph(nn.Module):
    """The baseline: uniform samples over each ray's box span."""

    def __init__(self, field: PointField, scene: SceneBox, samples: int, background: Tensor) -> None:
        super().__init__()
        self.field, self.scene, self.samples = field, scene, samples
        self.register_buffer("background", background.float().clone())

    def forward(self, origins: Tensor, directions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        out = render_volume_uniform(self.field, self.scene, origins, directions, self.samples, self.background)
        return out["rgb"], out["depth"], out["opacity"]


class RaymarcherGraph(nn.Module):
    """March, colour at the final point; rays the march finds empty skip the field (skip_below)."""

    def __init__(self, field: PointField, marcher: Raymarcher, background: Tensor) -> None:
        super().__init__()
        self.field, self.marcher = field, marcher
        self.register_buffer("background", background.float().clone())

    def forward(self, origins: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        out = render_raymarcher(self.field, self.marcher, origins, directions, self.background, skip_empty=True)
        return out["rgb"], out["depth"]


class AVRGraph(nn.Module):
    """March, then the window around its depth; rays the march finds empty skip the field."""

    def __init__(self, field: PointField, marcher: Raymarcher, background: Tensor, config: AVRConfig) -> None:
        super().__init__()
        self.field, self.marcher, self.config = field, marcher, config
        self.register_buffer("background", background.float().clone())

    def forward(self, origins: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        out = render_avr(self.field, self.marcher, origins, directions, self.background, self.config,
                         skip_empty=True)
        return out["rgb"], out["depth"]


@dataclass
class PreviewSpec:
    """What the three graphs are built from and what their metadata says."""

    field: PointField
    marcher: Raymarcher
    scene: SceneBox
    background: tuple[float, float, float]
    volume_samples: int = 128
    avr: AVRConfig = AVRConfig()
    info: dict[str, Any] = field(default_factory=dict)  # training_psnr, eval_psnr, camera, run ...


def build_graphs(spec: PreviewSpec) -> dict[str, nn.Module]:
    bg = torch.tensor(spec.background, dtype=torch.float32)
    graphs: dict[str, nn.Module] = {
        "volume": VolumeGraph(spec.field, spec.scene, spec.volume_samples, bg),
        "raymarcher": RaymarcherGraph(spec.field, spec.marcher, bg),
        "avr": AVRGraph(spec.field, spec.marcher, bg, spec.avr),
    }
    for g in graphs.values():
        g.eval()
    return graphs


def example_rays(scene: SceneBox, n: int = 64, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Rays from a shell around the box toward points inside it. Origins and directions are drawn
    separately: torch.export merges inputs that are the same tensor, which silently breaks a graph."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor(scene.aabb_min)
    hi = torch.tensor(scene.aabb_max)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    radius = float(torch.linalg.norm(half)) * 1.5
    eye = torch.randn(n, 3, generator=g)
    origins = centre + radius * eye / torch.linalg.norm(eye, dim=-1, keepdim=True)
    target = centre + half * (2.0 * torch.rand(n, 3, generator=g) - 1.0) * 0.8
    d = target - origins
    return origins.float().contiguous(), (d / torch.linalg.norm(d, dim=-1, keepdim=True)).float().contiguous()


def metadata(spec: PreviewSpec, renderer: str) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "format": FORMAT_VERSION,
        "renderer": renderer,
        "inputs": ["origins", "directions"],
        "outputs": list(OUTPUTS[renderer]),
        "scene_box": {"aabb_min": list(spec.scene.aabb_min), "aabb_max": list(spec.scene.aabb_max)},
        "near": spec.scene.near,
        "far": spec.scene.far,
        "background": list(spec.background),
        "normalised_unit": float(max(spec.scene.size)),
    }
    if renderer == "volume":
        meta["samples"] = spec.volume_samples
    else:
        meta["raymarcher"] = spec.marcher.config.to_dict()
    if renderer == "avr":
        meta["avr"] = spec.avr.to_dict()
    meta.update(spec.info)
    return meta


def _without_extra_state(module: nn.Module, state: dict, prefix: str, local_metadata: dict) -> None:
    """State-dict hook: the trace reads the graph's state dict as tensors, and a field's extra state
    (its sampling generator, saved for resuming) is a dict."""
    for key in [k for k in state if k.endswith("_extra_state")]:
        del state[key]


def capture_graph(graph: nn.Module, renderer: str, scene: SceneBox, exporter: str = "trace") -> Any:
    """The ONNX ModelProto of one graph with a dynamic ray count (`exporter`: see EXPORTERS)."""
    import io

    import onnx

    if exporter not in EXPORTERS:
        raise RadianceError(f"unknown ONNX exporter {exporter!r}; choose from {', '.join(EXPORTERS)}")
    origins, directions = example_rays(scene)
    names = {"input_names": ["origins", "directions"], "output_names": list(OUTPUTS[renderer]),
             "opset_version": OPSET, "verbose": False}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if exporter == "trace":
            hook = graph.register_state_dict_post_hook(_without_extra_state)
            try:
                buffer = io.BytesIO()
                torch.onnx.export(graph, (origins, directions), buffer, dynamo=False,
                                  dynamic_axes={"origins": {0: "n_rays"}, "directions": {0: "n_rays"}}, **names)
            finally:
                hook.remove()
            return onnx.load_from_string(buffer.getvalue())
        # The exporter's passes log every folded initializer at INFO; keep the run's log readable.
        logging.getLogger("onnx_ir").setLevel(logging.WARNING)
        logging.getLogger("onnxscript").setLevel(logging.WARNING)
        n = torch.export.Dim("n_rays", min=1)
        program = torch.onnx.export(
            graph,
            (origins, directions),
            dynamo=True,
            dynamic_shapes={"origins": {0: n}, "directions": {0: n}},
            # The exporter's own optimiser took 3x as long to write these graphs and they then
            # rendered ~30 % slower in onnxruntime (which folds and fuses at load anyway), with
            # identical outputs (Raymarcher and AVR of a spokes scan: 90/131 s vs 33/36 s to export,
            # 474/2735 ms vs 329/2015 ms a 160x120 frame).
            optimize=False,
            **names,
        )
        return program.model_proto


def export_graph(graph: nn.Module, renderer: str, meta: dict[str, Any], path: Path, scene: SceneBox,
                 exporter: str = "trace") -> Path:
    """Export one graph with a dynamic ray count and write it (metadata included) atomically."""
    import onnx

    t = time.monotonic()
    model = capture_graph(graph, renderer, scene, exporter)
    props = {METADATA_KEY: json.dumps(meta)}
    # Flat keys too, so a tool that only lists metadata strings sees the essentials.
    props.update({
        "scene_box": json.dumps(meta["scene_box"]),
        "near": repr(meta["near"]),
        "far": repr(meta["far"]),
        "training_psnr": repr(meta.get("training_psnr")),
    })
    del model.metadata_props[:]
    for k, v in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(model)
    atomic_write_bytes(path, model.SerializeToString())
    log.info("exported %s -> %s (%.1f MB, %.1fs)", renderer, path, path.stat().st_size / 1e6, time.monotonic() - t)
    return path


def export_previews(spec: PreviewSpec, out_dir: Path, renderers: tuple[str, ...] = RENDERERS,
                    exporter: str = "trace") -> dict[str, Path]:
    """Write out_dir/{volume,raymarcher,avr}.onnx (or the `renderers` named); returns the paths."""
    unknown = sorted(set(renderers) - set(RENDERERS))
    if unknown:
        raise RadianceError(f"unknown renderer(s) {', '.join(unknown)}; choose from {', '.join(RENDERERS)}")
    out_dir = Path(out_dir)
    graphs = build_graphs(spec)
    return {r: export_graph(graphs[r], r, metadata(spec, r), out_dir / f"{r}.onnx", spec.scene, exporter)
            for r in renderers}


# -- work beside the fit ---------------------------------------------------------------------

class _Beside(threading.Thread):
    """fn(*args) in a thread of its own, with the caller's torch thread count and denormal floats
    flushed (as the fit computes), so it works out exactly what the caller would have; result()
    waits for it and returns its value or raises its exception."""

    def __init__(self, fn: Any, *args: Any) -> None:
        super().__init__(name=f"export-{getattr(fn, '__name__', 'work')}", daemon=True)
        self._fn, self._args, self._threads = fn, args, torch.get_num_threads()
        self._value: Any = None
        self._error: BaseException | None = None

    def run(self) -> None:
        # A new thread has neither: torch's thread count and the flush are per thread.
        torch.set_num_threads(self._threads)
        torch.set_flush_denormal(True)
        try:
            self._value = self._fn(*self._args)
        except BaseException as exc:  # handed to the caller by result()
            self._error = exc

    def result(self) -> Any:
        self.join()
        if self._error is not None:
            raise self._error
        return self._value


TEACHER_CHUNK = 8192
# The march's fit steps on one thread (export_run's march_threads). Its step (1024 rays through
# ten LSTM steps and the colour copy) took 47.7 ms of CPU on one thread and 71.5 on two (gear,
# bench/field_step.py, medians of 30 under load), and 64 ms of wall on two idle.
MARCH_THREADS = 1


def teacher_in_parts(field: PointField, scene: SceneBox, origins: Tensor, directions: Tensor, samples: int,
                     background: Tensor, split: bool = False, parts: int | None = None,
                     chunk: int = TEACHER_CHUNK) -> Any:
    """distill.teacher_targets of the rays in `parts` runs of whole chunks (of `chunk` rays, the
    fit's) at once, one thread each, joined: the same Teacher bit for bit (each chunk of rays is
    rendered on its own either way). One run of the field's own renderer keeps under one core
    busy (its rounds of small ops: 14 s of CPU for the gear's million rays on 2 threads, 18 s of
    wall idle), so two runs side by side can fill the second core. `parts`: default 2 where
    torch has two threads or more, else 1 (one run, in this thread)."""
    from radiance.distill import Teacher, teacher_targets

    n = origins.shape[0]
    parts = (2 if torch.get_num_threads() >= 2 else 1) if parts is None else parts
    if parts < 1:
        raise RadianceError(f"teacher parts must be at least 1, got {parts}")
    per = -(-max(n, 1) // parts)
    per = -(-per // chunk) * chunk
    if parts == 1 or per >= n:
        return teacher_targets(field, scene, origins, directions, samples, background, chunk, split)
    runs = [_Beside(teacher_targets, field, scene, origins[a:a + per], directions[a:a + per], samples, background,
                    chunk, split) for a in range(0, n, per)]
    for r in runs:
        r.start()
    return Teacher.cat([r.result() for r in runs])


# -- run directories ---------------------------------------------------------------------------

BASELINE_CANDIDATES = (32, 64, 96, 128, 192, 256)
# The baseline is the cheapest uniform sample count whose held-out PSNR is within this of the
# field's own (occupancy-grid) renderer, i.e. of the PSNR the run reports.
BASELINE_TOLERANCE_DB = 0.1


def jittered_rays(batcher: Any, flat: Tensor, jitter: float, generator: torch.Generator,
                  colour: str = "bilinear") -> Any:
    """The rays of the training pixels `flat` (RayBatcher's flat index), each moved within its
    pixel by up to +/- jitter / 2 pixels on both axes: the fit then sees rays between the
    training views' pixel centres, as a preview at a size other than the scan's does. colour:
    "bilinear" reads the image there bilinearly, "pixel" keeps the pixel's own colour (the
    average over its footprint, which any ray through it samples)."""
    from radiance.data.rays import RayBatch, pixel_rays

    h, w = batcher.h, batcher.w
    img = flat // (h * w)
    pix = flat % (h * w)
    py, px = (pix // w).to(torch.float32), (pix % w).to(torch.float32)
    u = (torch.rand(flat.shape[0], generator=generator) - 0.5) * jitter
    v = (torch.rand(flat.shape[0], generator=generator) - 0.5) * jitter
    x, y = px + u, py + v
    origins, dirs = pixel_rays(batcher.c2w[img], batcher.intrinsics[img], x, y)
    if colour == "pixel":
        return RayBatch(origins, dirs, batcher.images[img, py.long(), px.long()].to(torch.float32) / 255.0)
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0).unsqueeze(-1), (y - y0).unsqueeze(-1)
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    x0, y0 = x0.clamp(min=0), y0.clamp(min=0)

    def at(yy: Tensor, xx: Tensor) -> Tensor:
        return batcher.images[img, yy, xx].to(torch.float32) / 255.0

    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bottom = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    return RayBatch(origins, dirs, top * (1 - fy) + bottom * fy)


def _last_train_psnr(run_dir: Path) -> float | None:
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return None
    psnr = None
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a killed trainer; the ones before it still count
        if "psnr" in rec:
            psnr = float(rec["psnr"])
    return psnr


@torch.no_grad()
def choose_baseline_samples(model: nn.Module, field: PointField, dataset: Any, max_rays: int = 8192) -> dict[str, Any]:
    """Held-out PSNR of the field's own renderer and of uniform sampling at each candidate count,
    and the count chosen as the volume baseline (see BASELINE_TOLERANCE_DB)."""
    from radiance.data.rays import image_rays
    from radiance.metrics import psnr

    views = [int(i) for i in dataset.test_indices][:2] or [int(dataset.train_indices[0])]
    bg = torch.tensor(dataset.background, dtype=torch.float32)
    o_all, d_all, gt_all = [], [], []
    for i in views:
        o, d = image_rays(dataset, i)
        o_all.append(o)
        d_all.append(d)
        gt_all.append(torch.from_numpy(dataset.images[i].reshape(-1, 3)).float() / 255.0)
    o, d, gt = torch.cat(o_all), torch.cat(d_all), torch.cat(gt_all)
    keep = torch.linspace(0, o.shape[0] - 1, min(max_rays, o.shape[0])).long()
    o, d, gt = o[keep], d[keep], gt[keep]
    model.eval()
    n = o.shape[0]
    near, far = torch.full((n,), dataset.scene.near), torch.full((n,), dataset.scene.far)
    own = float(psnr(model.render_rays(o, d, near, far, bg, training=False)["rgb"].clamp(0, 1), gt))
    sweep = {}
    # In increasing order, stopping at the first count within tolerance: that is the fewest, and
    # the larger counts (most of the sweep's cost) need not be rendered.
    for s in BASELINE_CANDIDATES:
        rgb = torch.cat([render_volume_uniform(field, dataset.scene, o[a:a + 2048], d[a:a + 2048], s, bg)["rgb"]
                         for a in range(0, n, 2048)])
        sweep[s] = float(psnr(rgb.clamp(0, 1), gt))
        if sweep[s] >= own - BASELINE_TOLERANCE_DB:
            break
    ok = [s for s in sweep if sweep[s] >= own - BASELINE_TOLERANCE_DB]
    chosen = ok[0] if ok else max(sweep, key=lambda s: sweep[s])
    log.info("baseline: field's own renderer %.2f dB; uniform %s; chosen %d samples", own,
             ", ".join(f"{s}: {p:.2f}" for s, p in sweep.items()), chosen)
    return {"samples": chosen, "own_psnr": own, "sweep_psnr": {str(k): v for k, v in sweep.items()},
            "rule": f"fewest uniform samples within {BASELINE_TOLERANCE_DB} dB of the field's own renderer"}


def orbit_camera(dataset: Any) -> dict[str, Any]:
    """A camera description the preview renderer can orbit with: centre, radius, elevation and
    field of view taken from the training cameras (world z up)."""
    import numpy as np

    c2w = dataset.c2w[dataset.train_indices]
    centre = np.asarray(dataset.scene.center)
    rel = c2w[:, :3, 3] - centre
    radius = float(np.median(np.linalg.norm(rel, axis=-1)))
    elev = float(np.degrees(np.median(np.arcsin(np.clip(rel[:, 2] / np.linalg.norm(rel, axis=-1), -1, 1)))))
    fx = float(np.median(dataset.intrinsics[:, 0]))
    return {"centre": centre.tolist(), "radius": radius, "elevation_deg": elev,
            "fov_x_deg": float(np.degrees(2 * np.arctan(0.5 * dataset.width / fx))),
            "width": dataset.width, "height": dataset.height, "up": [0.0, 0.0, 1.0]}


def export_run(
    run_dir: Path,
    refit: bool = False,
    fit: Any = None,
    marcher_config: Any = None,
    avr: AVRConfig = AVRConfig(),
    volume_samples: int | None = None,
    renderers: tuple[str, ...] = RENDERERS,
    timings_out: dict[str, float] | None = None,
    exporter: str = "trace",
    side_by_side: bool = True,
    march_threads: int | None = MARCH_THREADS,
) -> dict[str, Path]:
    """Fit the previews on RUN's trained field if needed (RUN/previews/raymarcher.pt), then write
    RUN/onnx/{volume,raymarcher,avr}.onnx. `timings_out`, if given, receives the seconds of each
    phase (teacher_s, volume_s, march_s, polish_s when it fits; baseline_s, graphs_s, total_s).
    `side_by_side`: the fit's teacher in two runs at once (teacher_in_parts) and the baseline
    beside the march's fit (baseline_s is then the wait for it after the fit); False: one after
    the other, as the same results took before. `march_threads`: torch's thread count for the
    march's fit from its first progress report to its last (None: the caller's)."""
    from radiance.data.rays import RayBatcher
    from radiance.distill import (
        FitConfig, as_point_field, fit_config_dict, fit_raymarcher, load_raymarcher,
        save_raymarcher,
    )
    from radiance.evaluation import load_run
    from radiance.renderers.raymarcher import RaymarcherConfig

    run_dir = Path(run_dir)
    layout = RunDir(run_dir)
    model, dataset, ckpt = load_run(run_dir)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    point_field = as_point_field(model)
    bg = torch.tensor(dataset.background, dtype=torch.float32)
    fit = fit or FitConfig()
    marcher_path = layout.raymarcher_fit
    t_export = time.monotonic()
    timings: dict[str, float] = {}
    beside: list[_Beside] = []  # the baseline's thread, when it runs beside the fit
    if marcher_path.is_file() and not refit:
        marcher, stats = load_raymarcher(marcher_path, point_field)
        log.info("using the fitted Raymarcher in %s", marcher_path)
    else:
        # The pool in random order, as RayBatcher.distinct draws it, with each ray's pixel kept
        # (outline mining compares a ray with its neighbours in its training view).
        batcher = RayBatcher(dataset)
        flat = batcher.distinct_pixels(fit.pool, torch.Generator().manual_seed(fit.seed))
        if fit.subpixel > 0:
            batch = jittered_rays(batcher, flat, fit.subpixel, torch.Generator().manual_seed(fit.seed + 2),
                                  fit.subpixel_colour)
        else:
            batch = batcher.rays_at(flat)
        marcher_config = marcher_config or RaymarcherConfig()
        t = time.monotonic()
        # The fit's teacher, rendered here in two runs side by side (teacher_in_parts): the rays
        # the fit would render, the pool's first teacher_rays (a pool larger than fit.pool the fit
        # draws from first; it renders that itself).
        seen = None
        m = batch.origins.shape[0]
        if side_by_side and m <= fit.pool:
            k = m if fit.teacher_rays <= 0 else min(m, fit.teacher_rays)
            seen = teacher_in_parts(point_field, dataset.scene, batch.origins[:k], batch.directions[:k],
                                    fit.teacher_samples, bg, split=marcher_config.blend_head)
        teacher_s = round(time.monotonic() - t, 1)
        # From the march's first progress report to its last, torch computes on march_threads:
        # its steps are rounds of small ops, which a second thread only slows (a parallel region
        # wakes the other thread and waits for it). The baseline reads only the frozen field: it
        # runs beside the march from that report on, with the same thread count.
        threads = torch.get_num_threads()
        marching = {"started": False}

        def during_march(step: int, total: int, losses: dict[str, float]) -> None:
            if not marching["started"]:
                marching["started"] = True
                if march_threads:
                    torch.set_num_threads(march_threads)
                if side_by_side and not volume_samples:
                    beside.append(_Beside(choose_baseline_samples, model, point_field, dataset))
                    beside[0].start()
            if step >= total and torch.get_num_threads() != threads:
                for b in beside:  # it finishes on the thread count it started on
                    b.join()
                torch.set_num_threads(threads)

        try:
            marcher, parts = fit_raymarcher(point_field, dataset.scene, batch.origins, batch.directions, batch.rgb,
                                            bg, marcher_config, fit, progress=during_march, seen=seen,
                                            pixels=(flat, batcher.h, batcher.w))
        finally:
            torch.set_num_threads(threads)
        timings = parts.pop("timings", {})
        if seen is not None:
            timings["teacher_s"] = teacher_s
        stats = {"fit_s": round(time.monotonic() - t, 1), "final_losses": parts, "fit": fit_config_dict(fit),
                 "timings": timings, "field": "frozen",
                 "colour": "fine-tuned copy" if marcher.colour is not None else "shared field"}
        save_raymarcher(marcher_path, marcher, stats)
    marcher.eval()
    t = time.monotonic()
    if volume_samples:
        baseline = {"samples": volume_samples, "rule": "given on the command line"}
    elif beside:
        baseline = beside[0].result()
    else:
        baseline = choose_baseline_samples(model, point_field, dataset)
    timings = {**timings, "baseline_s": round(time.monotonic() - t, 1)}
    eval_path = run_dir / "eval.json"
    eval_psnr = json.loads(eval_path.read_text()).get("psnr") if eval_path.is_file() else None
    info = {
        "run": str(run_dir),
        "model": ckpt.get("config", {}).get("model"),
        "step": ckpt.get("step"),
        "training_psnr": _last_train_psnr(run_dir),
        "eval_psnr": eval_psnr,
        "baseline": baseline,
        "camera": orbit_camera(dataset),
        "raymarcher_fit": stats,
    }
    spec = PreviewSpec(point_field, marcher, dataset.scene, tuple(dataset.background), int(baseline["samples"]), avr, info)
    t = time.monotonic()
    paths = export_previews(spec, layout.onnx_dir, renderers, exporter)
    timings = {**timings, "graphs_s": round(time.monotonic() - t, 1), "total_s": round(time.monotonic() - t_export, 1)}
    log.info("export of %s: %s", run_dir, ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in timings.items()))
    if timings_out is not None:
        timings_out.update(timings)
    return paths
