"""The research table, ours: PSNR / SSIM / fps of volume, Raymarcher and AVR through onnxruntime on a
run's held-out views, at 160x120 and 320x240, with speed-ups; plus the field's own occupancy-grid
renderer (torch) for reference.

Usage: .venv/bin/python bench/previews.py RUN [--sizes 160x120,320x240] [--repeats 3] [--threads 2]
Needs RUN/onnx from `python -m radiance export RUN`. Writes RUN/bench/previews.json and
RUN/bench/previews_<WxH>.png (ground truth and every renderer side by side for the first view).
fps is 1 / the median over --repeats renders of each view; quality is the mean over held-out views.
Ground truth at a size other than the training's is the scan's own image loaded as the training
loads it (undistorted, then INTER_AREA) at the whole downscale of the source that gives that size:
for a 640x480 scan trained at 160x120, 320x240 is the source halved, not the 160x120 image blown
up (which the renderers, fitted to those pixels, were scored against before: -0.24 dB on the
glossy object's Raymarcher). Only where no whole downscale gives the size is the training image
resized (INTER_AREA down, INTER_CUBIC up); the table says which.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from radiance.atomic import atomic_write_bytes, atomic_write_json
from radiance.errors import RadianceError
from radiance.data.loader import load_dataset
from radiance.evaluation import load_run
from radiance.metrics import psnr, ssim
from radiance.preview import Camera, label, load_previews, to_uint8
from radiance.training import load_options, read_config

log = logging.getLogger("bench.previews")
ONNX_RENDERERS = ("volume", "raymarcher", "avr")


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def cameras_for(dataset, views: list[int], width: int, height: int) -> list[Camera]:
    """The held-out cameras with intrinsics scaled to width x height."""
    sx, sy = width / dataset.width, height / dataset.height
    out = []
    for i in views:
        fx, fy, _, _ = dataset.intrinsics[i]
        out.append(Camera(dataset.c2w[i].astype(np.float32), width, height, float(fx * sx), float(fy * sy)))
    return out


def ground_truth(dataset, i: int, width: int, height: int) -> np.ndarray:
    img = dataset.images[i]
    if (img.shape[1], img.shape[0]) != (width, height):
        interp = cv2.INTER_AREA if width < img.shape[1] else cv2.INTER_CUBIC
        img = cv2.resize(img, (width, height), interpolation=interp)
    return img.astype(np.float64) / 255.0


def truth_at(run: Path, dataset, width: int, height: int):
    """The dataset whose held-out images are the truth at width x height, and where they come
    from: the training's own at its size; else the scan loaded again at the whole downscale of its
    source images that gives that size (the same views, as the training loads them); else the
    training's, to be resized by ground_truth."""
    if (dataset.width, dataset.height) == (width, height):
        return dataset, "the training's images"
    cfg = read_config(run)
    options = load_options(cfg)
    source_w, source_h = dataset.width * options.downscale, dataset.height * options.downscale
    factor = source_w // width if width and source_w % width == 0 else 0
    if factor >= 1 and max(1, round(source_h / factor)) == height:
        again = load_dataset(cfg.data, replace(options, downscale=factor))
        if (again.width, again.height) == (width, height) and len(again) == len(dataset):
            return again, f"the scan's images at downscale {factor}"
    return dataset, "the training's images resized"


def time_renders(render, cams: list[Camera], repeats: int) -> tuple[list[np.ndarray], float]:
    """Render every camera `repeats` times (after one warm-up); images and median seconds a frame."""
    render(cams[0])
    times, images = [], []
    for cam in cams:
        for r in range(repeats):
            t = time.perf_counter()
            img = render(cam)
            times.append(time.perf_counter() - t)
        images.append(img)
    return images, statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--sizes", default="160x120,320x240")
    ap.add_argument("--repeats", type=int, default=3, help="timed renders of each view (default 3)")
    ap.add_argument("--ref-repeats", type=int, default=1, help="the same for the slow torch reference (default 1)")
    ap.add_argument("--views", type=int, default=3, help="held-out views to score (default 3)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-reference", action="store_true", help="skip the torch occupancy-grid renderer")
    ap.add_argument("--volume-from", type=Path,
                    help="an earlier previews.json of the same field (a refit's run copied before it): its volume "
                         "rows are reused instead of rendering the baseline again (the same samples a ray and views "
                         "are checked); the volume's fps and the speed-ups are then that run's")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    torch.set_num_threads(args.threads)

    try:
        model, dataset, _ = load_run(args.run)
        previews = load_previews(args.run, ONNX_RENDERERS, threads=args.threads)
    except RadianceError as exc:
        print(f"bench/previews.py: error: {exc}", file=sys.stderr)
        return 2
    model.eval()
    views = [int(i) for i in dataset.test_indices][: args.views]
    if not views:
        print("bench/previews.py: error: the run's dataset has no held-out views", file=sys.stderr)
        return 2
    meta = previews["volume"].meta
    bg = torch.tensor(dataset.background, dtype=torch.float32)

    def torch_reference(cam: Camera) -> np.ndarray:
        o, d = cam.rays()
        o, d = torch.from_numpy(o), torch.from_numpy(d)
        n = o.shape[0]
        with torch.no_grad():
            rgb = torch.cat([
                model.render_rays(o[s:s + 8192], d[s:s + 8192], torch.full((min(8192, n - s),), dataset.scene.near),
                                  torch.full((min(8192, n - s),), dataset.scene.far), bg, training=False)["rgb"]
                for s in range(0, n, 8192)])
        return rgb.clamp(0, 1).numpy().reshape(cam.height, cam.width, 3)

    renderers = {name: (lambda cam, m=previews[name]: m.render(cam)["rgb"]) for name in ONNX_RENDERERS}
    reused: dict[str, dict] = {}
    if args.volume_from is not None:
        try:
            earlier = json.loads(args.volume_from.read_text())
        except (OSError, ValueError) as exc:
            print(f"bench/previews.py: error: --volume-from {args.volume_from}: {exc}", file=sys.stderr)
            return 2
        if earlier.get("views") != views or earlier.get("baseline", {}).get("samples") != meta.get("samples"):
            print(f"bench/previews.py: error: --volume-from {args.volume_from}: another baseline (views "
                  f"{earlier.get('views')}, {earlier.get('baseline', {}).get('samples')} samples a ray; this run: "
                  f"{views}, {meta.get('samples')})", file=sys.stderr)
            return 2
        reused = {r["size"]: r for r in earlier.get("results", []) if r["renderer"] == "volume"}
        del renderers["volume"]
    if not args.no_reference:
        renderers["occupancy (torch)"] = torch_reference

    sizes = [_size(s) for s in args.sizes.split(",")]
    results = []
    truth_from: dict[str, str] = {}
    t_start, total, done = time.monotonic(), len(sizes) * len(renderers), 0
    for width, height in sizes:
        if reused and f"{width}x{height}" not in reused:
            print(f"bench/previews.py: error: --volume-from {args.volume_from} has no volume row at {width}x{height}",
                  file=sys.stderr)
            return 2
        size = f"{width}x{height}"
        truths, truth_from[size] = truth_at(args.run, dataset, width, height)
        if reused:
            # Its volume rows were scored against its truth: the same one, or none of them is comparable.
            theirs = earlier.get("truth", {}).get(size, "the training's images" if (width, height) == (
                dataset.width, dataset.height) else "the training's images resized")
            if theirs != truth_from[size]:
                print(f"bench/previews.py: error: --volume-from {args.volume_from} scored {size} against "
                      f"{theirs}, this run against {truth_from[size]}", file=sys.stderr)
                return 2
            results.append(dict(reused[size], reused=str(args.volume_from)))
        cams = cameras_for(dataset, views, width, height)
        truth = [ground_truth(truths, i, width, height) for i in views]
        panels = [label(to_uint8(truth[0]), "ground truth")]
        for name, render in renderers.items():
            images, sec = time_renders(render, cams, args.ref_repeats if name.endswith("(torch)") else args.repeats)
            rec = {"size": f"{width}x{height}", "renderer": name, "fps": 1.0 / sec, "ms": 1000.0 * sec,
                   "psnr": float(np.mean([psnr(im, gt) for im, gt in zip(images, truth)])),
                   "ssim": float(np.mean([ssim(im, gt) for im, gt in zip(images, truth)]))}
            results.append(rec)
            panels.append(label(to_uint8(images[0]), f"{name} {rec['psnr']:.2f} dB {rec['fps']:.1f} fps"))
            done += 1
            eta = (time.monotonic() - t_start) / done * (total - done)
            log.info("%s %s: %.2f dB, %.1f fps (%d/%d, eta %.0f s)", rec["size"], name, rec["psnr"], rec["fps"],
                     done, total, eta)
        atomic_write_bytes(args.run / "bench" / f"previews_{width}x{height}.png",
                           cv2.imencode(".png", np.concatenate(panels, axis=1)[..., ::-1])[1].tobytes())

    base = {r["size"]: r for r in results if r["renderer"] == "volume"}
    for r in results:
        r["speedup"] = r["fps"] / base[r["size"]]["fps"]
        r["dpsnr"] = r["psnr"] - base[r["size"]]["psnr"]

    baseline = meta.get("baseline", {})
    print(f"run {args.run}  field {meta.get('model')}  held-out views {len(views)}  threads {args.threads}  "
          f"median of {args.repeats} renders a view")
    print(f"volume baseline: {meta.get('samples')} uniform samples/ray ({baseline.get('rule', '')}; field's own "
          f"renderer {baseline.get('own_psnr', float('nan')):.2f} dB on the export's check rays)")
    print("ground truth: " + ", ".join(f"{size} {src}" for size, src in truth_from.items()))
    print(f"{'size':>8} {'renderer':<18} {'PSNR dB':>8} {'dPSNR':>7} {'SSIM':>6} {'ms/frame':>9} {'fps':>7} {'speed-up':>9}")
    for r in results:
        print(f"{r['size']:>8} {r['renderer']:<18} {r['psnr']:8.2f} {r['dpsnr']:+7.2f} {r['ssim']:6.3f} "
              f"{r['ms']:9.1f} {r['fps']:7.1f} {r['speedup']:8.1f}x")
    atomic_write_json(args.run / "bench" / "previews.json",
                      {"run": str(args.run), "threads": args.threads, "repeats": args.repeats, "views": views,
                       "baseline": baseline, "truth": truth_from, "results": results})
    print(f"wrote {args.run / 'bench' / 'previews.json'} and previews_<size>.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
