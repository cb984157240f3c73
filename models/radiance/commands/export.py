"""`radiance export RUN`: fit the Raymarcher on the run's frozen field if it has none, then write
RUN/onnx/{volume,raymarcher,avr}.onnx. Parses options only; the work is in radiance.export.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch

from radiance.distill import FitConfig
from radiance.errors import RadianceError
from radiance.export import EXPORTERS, MARCH_THREADS, RENDERERS, export_run
from radiance.renderers.avr import AVRConfig
from radiance.renderers.raymarcher import RaymarcherConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="run directory written by `radiance train`")
    p.add_argument("--refit", action="store_true", help="fit the Raymarcher again even if the run has one")
    p.add_argument("--fit-iterations", type=int, help=f"Raymarcher fit iterations (default {FitConfig.iterations})")
    p.add_argument("--fit-seed", type=int,
                   help=f"seed of the fit's ray pool, draws and starting weights (default {FitConfig.seed})")
    p.add_argument("--mine-share", type=float,
                   help="share of each march batch drawn from the teacher rays that cross an outline "
                        f"(default {FitConfig.mine_share}; 0: uniform draws)")
    p.add_argument("--mine-by", choices=("spread", "jump"),
                   help="which rays cross an outline: the light's spread along the ray, or the depth jump to a "
                        f"neighbouring pixel of the training view (default {FitConfig.mine_by})")
    p.add_argument("--fit-subpixel", type=float,
                   help="fit rays drawn up to +/- half this many pixels off the training pixels' centres "
                        f"(default {FitConfig.subpixel}; 0: the centres)")
    p.add_argument("--fit-subpixel-colour", choices=("bilinear", "pixel"),
                   help="a moved fit ray's colour: the image read bilinearly there, or its pixel's own "
                        f"(default {FitConfig.subpixel_colour})")
    p.add_argument("--colour-iterations", type=int,
                   help=f"steps of the colour copy's polish after the fit (default {FitConfig.colour_iterations}; 0: none)")
    p.add_argument("--fit-pool", type=int,
                   help=f"training rays the fit reads; the colour polish uses all of them (default {FitConfig.pool})")
    p.add_argument("--teacher-rays", type=int,
                   help="of the pool, the rays the field renders for the march's targets and the feature volume's "
                        f"carving (default {FitConfig.teacher_rays}; 0: all)")
    p.add_argument("--colour", choices=("copy", "shared"),
                   help="where the Raymarcher reads colour: its own fine-tuned copy of the field (default) or the field")
    p.add_argument("--hidden", type=int, help=f"LSTM hidden size (default {RaymarcherConfig.hidden})")
    p.add_argument("--steps", type=int, help=f"marching steps (default {RaymarcherConfig.steps})")
    p.add_argument("--volume-samples", type=int,
                   help="baseline sample count (default: the fewest that match the field's own PSNR)")
    p.add_argument("--avr-samples", type=int, default=AVRConfig.samples, help="AVR samples per ray")
    p.add_argument("--avr-delta", type=float, default=AVRConfig.delta,
                   help="AVR half-window in normalised units (the scene box's longest side = 1)")
    p.add_argument("--avr-window", choices=("learned", "fixed"), default=AVRConfig.window,
                   help="AVR renders the stretch the march says holds the light (learned, default) or "
                        "its depth +/- --avr-delta (fixed)")
    p.add_argument("--avr-reach", type=float, default=AVRConfig.reach,
                   help=f"the learned window's longest reach each way, normalised units (default {AVRConfig.reach})")
    p.add_argument("--avr-fill", action=argparse.BooleanOptionalAction, default=AVRConfig.fill,
                   help="AVR gives the light its window misses the Raymarcher's colour (default "
                        f"{'on' if AVRConfig.fill else 'off'})")
    p.add_argument("--mix-reach", type=float,
                   help="grazing rays read their second colour at most this far behind the point, normalised units "
                        f"(default {RaymarcherConfig.mix_reach}; 0: at the window's back end)")
    p.add_argument("--grid", type=int, help=f"feature-volume resolution (default {RaymarcherConfig.grid})")
    p.add_argument("--bounded", action=argparse.BooleanOptionalAction, default=None,
                   help="march steps never pass an occupied cell of the feature volume "
                        f"(default {'on' if RaymarcherConfig.bounded else 'off'})")
    p.add_argument("--only", default=",".join(RENDERERS), help="comma-separated renderers to export (default all)")
    p.add_argument("--onnx-exporter", choices=EXPORTERS, default="trace",
                   help="how the graphs are captured: traced (default, about a second a graph) or by "
                        "torch.export (dynamo, ~10x slower, same renders)")
    p.add_argument("--threads", type=int, help="torch threads (default: all cores)")
    p.add_argument("--march-threads", type=int, default=MARCH_THREADS,
                   help="torch threads while the march is fitted (default %(default)s: its small ops run "
                        "slower on more; 0: the same as --threads)")
    p.add_argument("--json", action="store_true", help="print {renderer: path} as one JSON line (for services)")


def avr_config(args: argparse.Namespace) -> AVRConfig:
    try:
        return AVRConfig(args.avr_samples, args.avr_delta, args.avr_fill, args.avr_window, args.avr_reach)
    except ValueError as exc:
        raise RadianceError(f"--avr-*: {exc}") from None


def run(args: argparse.Namespace) -> int:
    avr = avr_config(args)  # refused before the minutes of the fit, not after
    # Denormals flushed before torch starts its worker threads, which inherit the setting (the
    # fit's own denormals_flushed reaches only the thread that calls it): the colour polish's
    # step took 27 ms on 2 threads so, 42 ms with only the calling thread flushed, 66 ms with none.
    torch.set_flush_denormal(True)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.march_threads < 0:
        raise RadianceError(f"--march-threads must be 0 or more, got {args.march_threads}")
    fit = FitConfig() if args.fit_iterations is None else replace(FitConfig(), iterations=args.fit_iterations)
    if args.fit_pool is not None:
        if args.fit_pool < 1:
            raise RadianceError(f"--fit-pool must be at least 1, got {args.fit_pool}")
        fit = replace(fit, pool=args.fit_pool)
    if args.fit_seed is not None:
        if args.fit_seed < 0:
            raise RadianceError(f"--fit-seed must be 0 or more, got {args.fit_seed}")
        fit = replace(fit, seed=args.fit_seed)
    if args.mine_share is not None or args.mine_by is not None:
        try:
            fit = replace(fit, mine_share=fit.mine_share if args.mine_share is None else args.mine_share,
                          mine_by=args.mine_by or fit.mine_by)
        except RadianceError as exc:
            raise RadianceError(f"--mine-share: {exc}") from None
    if args.fit_subpixel is not None or args.fit_subpixel_colour is not None:
        try:
            fit = replace(fit, subpixel=fit.subpixel if args.fit_subpixel is None else args.fit_subpixel,
                          subpixel_colour=args.fit_subpixel_colour or fit.subpixel_colour)
        except RadianceError as exc:
            raise RadianceError(f"--fit-subpixel: {exc}") from None
    if args.teacher_rays is not None:
        if args.teacher_rays < 0:
            raise RadianceError(f"--teacher-rays must be 0 or more, got {args.teacher_rays}")
        fit = replace(fit, teacher_rays=args.teacher_rays)
    if args.colour is not None:
        fit = replace(fit, colour=args.colour)
    if args.colour_iterations is not None:
        if args.colour_iterations < 0:
            raise RadianceError(f"--colour-iterations must be 0 or more, got {args.colour_iterations}")
        fit = replace(fit, colour_iterations=args.colour_iterations)
    marcher = RaymarcherConfig()
    if args.hidden is not None:
        marcher = replace(marcher, hidden=args.hidden)
    if args.steps is not None:
        marcher = replace(marcher, steps=args.steps)
    if args.grid is not None:
        marcher = replace(marcher, grid=args.grid)
    if args.mix_reach is not None:
        if args.mix_reach < 0:
            raise RadianceError(f"--mix-reach must be 0 or more, got {args.mix_reach}")
        marcher = replace(marcher, mix_reach=args.mix_reach)
    if args.bounded is not None:
        marcher = replace(marcher, bounded=args.bounded)
    timings: dict[str, float] = {}
    paths = export_run(args.run, refit=args.refit, fit=fit, marcher_config=marcher,
                       avr=avr, volume_samples=args.volume_samples,
                       renderers=tuple(r.strip() for r in args.only.split(",") if r.strip()), timings_out=timings,
                       exporter=args.onnx_exporter, march_threads=args.march_threads or None)
    if args.json:
        print(json.dumps({"onnx": {name: str(path) for name, path in paths.items()}, "timings": timings}))
        return 0
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0
