"""`radiance train`: options -> TrainConfig -> radiance.training.train.

Parses and checks options only; the training itself is in radiance.training.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from pathlib import Path
from typing import Any

from radiance.errors import RadianceError
from radiance.model import model_names
from radiance.training import PROGRESS_MODES, TrainConfig, train

# Exit status of a run stopped by SIGTERM after its checkpoint (EX_TEMPFAIL): `--resume` goes on.
EXIT_STOPPED = 75


class _StoppedBeforeAStep(BaseException):
    """SIGTERM while the run was still starting (a BaseException: no `except Exception` on the
    way takes it)."""


def parse_value(text: str) -> Any:
    """`--set key=value` values: JSON when they parse as JSON (numbers, true, lists), else strings."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_background(text: str) -> tuple[float, float, float]:
    named = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}
    if text in named:
        return named[text]
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(0.0 <= v <= 1.0 for v in vals):
        raise argparse.ArgumentTypeError(f"background must be white, black or R,G,B in [0, 1], got {text!r}")
    return vals  # type: ignore[return-value]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, help="transforms.json, its folder, a Blender scene folder or a .npz")
    p.add_argument("--model", default="fast", help=f"one of {', '.join(model_names())} (default fast)")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--minutes", type=float, help="training-time budget")
    budget.add_argument("--steps", type=int, help="number of optimiser steps")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--downscale", type=int, default=1, help="integer image downscale factor")
    p.add_argument("--holdout-every", type=int, default=0,
                   help="hold out every k-th view (default: the dataset's own split, else every 8th)")
    p.add_argument("--background", type=parse_background, default=None,
                   help="white, black or R,G,B: what RGBA images are blended on and rays composite over "
                        "(default: the scan's recorded backdrop, else white)")
    p.add_argument("--lr", type=float, help="learning rate (default: the model's)")
    p.add_argument("--batch-rays", type=int, help="rays per step (default: the model's)")
    p.add_argument("--threads", type=int, help="torch threads (default: all cores)")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the field (CPU AMX)")
    p.add_argument("--set", dest="model_options", action="append", default=[], metavar="KEY=VALUE",
                   help="model config option, e.g. --set n_samples=32 (repeatable)")
    p.add_argument("--checkpoint-every", type=float, default=60.0, metavar="SECONDS")
    p.add_argument("--checkpoint-every-steps", type=int, default=0)
    p.add_argument("--probe-every", type=float, default=0.0, metavar="SECONDS",
                   help="held-out PSNR of one view every so often, off the training clock (0 = off)")
    p.add_argument("--snapshot-at", default="", metavar="S1,S2,..",
                   help="keep checkpoint copies at these training times in seconds (for benchmarks)")
    p.add_argument("--progress", choices=PROGRESS_MODES, default="auto",
                   help="bar (terminal), log (lines with ETA), json (lines on stdout) or none")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    options: dict[str, Any] = {}
    for item in args.model_options:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise RadianceError(f"--set expects KEY=VALUE, got {item!r}")
        options[key.strip()] = parse_value(value)
    try:
        snapshots = [float(s) for s in args.snapshot_at.split(",") if s.strip()]
    except ValueError:
        raise RadianceError(f"--snapshot-at expects seconds separated by commas, got {args.snapshot_at!r}") from None
    return TrainConfig(
        data=str(args.data.resolve()) if args.data else "",
        model=args.model, model_options=options, steps=args.steps, minutes=args.minutes, seed=args.seed,
        lr=args.lr, batch_rays=args.batch_rays, downscale=args.downscale, holdout_every=args.holdout_every,
        background=args.background, threads=args.threads, bf16=args.bf16,
        checkpoint_every_s=args.checkpoint_every, checkpoint_every_steps=args.checkpoint_every_steps,
        probe_every_s=args.probe_every, snapshot_at_s=snapshots,
    )


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if not args.resume and not cfg.data:
        raise RadianceError("--data is required (a dataset folder, transforms.json or .npz)")
    if not args.resume or not (args.out / "config.json").is_file():
        from radiance.model import make_config

        make_config(cfg.model, cfg.model_options)  # unknown model/options fail before data loads
    # SIGTERM (a service pausing or shutting down) ends the run at the next step, after a
    # checkpoint, so `--resume` loses nothing; SIGKILL loses what came after the last checkpoint.
    # Before the loop first asks (data loading, the model built, the first step: seconds on a
    # busy host) nothing was trained since the last checkpoint: it ends at once.
    stopped = threading.Event()
    stepping = threading.Event()

    def on_sigterm(signum: int, frame: Any) -> None:
        stopped.set()
        if not stepping.is_set():
            raise _StoppedBeforeAStep

    def stop() -> bool:
        stepping.set()
        return stopped.is_set()

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        result = train(cfg, args.out, resume=args.resume, progress=args.progress, stop=stop)
    except _StoppedBeforeAStep:
        if args.progress == "json":
            print(json.dumps({"event": "stopped", "step": None, "before_first_step": True}), flush=True)
        else:
            print(f"stopped before its first step: nothing to checkpoint; run it again (with --resume "
                  f"if {args.out} holds a checkpoint)")
        return EXIT_STOPPED
    finally:
        signal.signal(signal.SIGTERM, previous)
    if stopped.is_set():
        if args.progress == "json":
            print(json.dumps({"event": "stopped", "step": result.step, "train_s": round(result.train_s, 2)}),
                  flush=True)
        else:
            print(f"stopped at step {result.step} after a checkpoint; continue with --resume -> {result.run_dir}")
        return EXIT_STOPPED
    print(json.dumps({"run": str(result.run_dir), "step": result.step, "train_s": round(result.train_s, 2),
                      "train_psnr": round(result.psnr, 3)}) if args.progress == "json" else
          f"trained {result.step} steps in {result.train_s:.1f} s, train PSNR {result.psnr:.2f} dB -> {result.run_dir}")
    return 0
