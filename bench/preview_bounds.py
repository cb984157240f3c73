"""How good can the previews get on this field? Held-out PSNR of the volume baseline, of the two
renderers fed the baseline's own depth instead of the march's (their bounds), of the fitted ones
(torch, the same graphs as the ONNX files), and the march's depth error on opaque rays.

Usage: .venv/bin/python bench/preview_bounds.py RUN [--views 2] [--samples 96] [--threads 2]
Needs RUN/previews/raymarcher.pt from `python -m radiance export RUN`. Prints a table; writes nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from radiance.data.rays import image_rays
from radiance.distill import as_point_field, load_raymarcher
from radiance.errors import RadianceError
from radiance.evaluation import load_run
from radiance.metrics import psnr
from radiance.preview_depth import baseline_teacher, depth_agreement
from radiance.renderers.avr import AVRConfig, render_avr, render_volume_uniform, render_window
from radiance.renderers.raymarcher import render_raymarcher


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--views", type=int, default=2, help="held-out views to score (default 2)")
    ap.add_argument("--samples", type=int, default=96, help="uniform samples of the baseline (default 96)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        model, dataset, _ = load_run(args.run)
        field = as_point_field(model.eval())
        marcher, _ = load_raymarcher(args.run / "previews" / "raymarcher.pt", field)
    except RadianceError as exc:
        print(f"bench/preview_bounds.py: error: {exc}", file=sys.stderr)
        return 2
    marcher.eval()
    scene, unit = dataset.scene, float(max(dataset.scene.size))
    bg = torch.tensor(dataset.background, dtype=torch.float32)
    views = [int(i) for i in dataset.test_indices][: args.views]
    if not views:
        print("bench/preview_bounds.py: error: the run's dataset has no held-out views", file=sys.stderr)
        return 2
    rays = [image_rays(dataset, i) for i in views]
    o = torch.cat([r[0] for r in rays])
    d = torch.cat([r[1] for r in rays])
    gt = torch.cat([torch.from_numpy(dataset.images[i].reshape(-1, 3)).float() / 255.0 for i in views])
    half = AVRConfig().delta * unit
    colour = marcher.colour if marcher.colour is not None else field

    def run(fn, chunk: int = 4096) -> dict[str, torch.Tensor]:
        with torch.no_grad():
            parts = [fn(slice(s, s + chunk)) for s in range(0, o.shape[0], chunk)]
        return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}

    base = run(lambda s: render_volume_uniform(field, scene, o[s], d[s], args.samples, bg))
    # Its median depth: on a surface the ray renders, where the expected depth can fall between two.
    seen = baseline_teacher(field, scene, o, d, args.samples)
    depth, opacity = seen.depth, seen.opacity

    def point_at_depth(s: slice, source) -> dict[str, torch.Tensor]:
        _, rgb = source.query(o[s] + depth[s, None] * d[s], d[s])
        op = opacity[s, None]
        return {"rgb": op * rgb + (1.0 - op) * bg}

    def avr_at_depth(s: slice) -> dict[str, torch.Tensor]:
        hi = torch.where(opacity[s] > 1e-3, depth[s] + half, depth[s] - half)
        return render_window(field, o[s], d[s], depth[s] - half, hi, AVRConfig().samples, bg)

    rows = {
        f"volume ({args.samples} samples)": base,
        "one point at its depth, field's colour": run(lambda s: point_at_depth(s, field)),
        "one point at its depth, Raymarcher's colour": run(lambda s: point_at_depth(s, colour)),
        "AVR window at its depth": run(avr_at_depth),
        "Raymarcher (fitted)": run(lambda s: render_raymarcher(field, marcher, o[s], d[s], bg, skip_empty=True)),
        "AVR (fitted)": run(lambda s: render_avr(field, marcher, o[s], d[s], bg, skip_empty=True)),
    }
    ref = float(psnr(base["rgb"].clamp(0, 1), gt))
    print(f"run {args.run}  held-out views {views}  ('its depth' = the baseline's median depth)")
    print(f"{'renderer':<46} {'PSNR dB':>8} {'dPSNR':>7}")
    for name, out in rows.items():
        p = float(psnr(out["rgb"].clamp(0, 1), gt))
        print(f"{name:<46} {p:8.2f} {p - ref:+7.2f}")
    agree = depth_agreement(field, marcher, o, d, args.samples, AVRConfig().delta, base=seen)
    if agree.opaque_rays == 0:
        print("march depth error: no opaque held-out rays to measure it on")
        return 0
    print(f"march depth error on {agree.opaque_rays} opaque rays (box sides, against the baseline's median "
          f"depth): median {agree.median:.4f}  p90 {agree.p90:.4f}  p99 {agree.p99:.4f}; first surface outside "
          f"the AVR window {agree.first_surface_outside_window:.2%}, march behind it {agree.behind_first_surface:.2%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
