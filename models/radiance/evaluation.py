"""Score a trained run on its held-out views: PSNR and SSIM, eval.json and side-by-side PNGs.

Reads the run's config and checkpoint and the dataset it names; it must never train, and never
score a view that was used for training.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from radiance.atomic import atomic_write_bytes, atomic_write_json
from radiance.data import load_dataset
from radiance.data.dataset import Dataset
from radiance.errors import RadianceError
from radiance.metrics import SSIM_MIN_SIDE, SSIM_SKIMAGE_KWARGS, psnr, ssim
from radiance.model import RadianceModel
from radiance.plots import png_bytes, side_by_side
from radiance.rundir import EVAL_FILE, RunDir
from radiance.training import build_for_run, load_checkpoint, load_options, read_config
from radiance.views import render_view

log = logging.getLogger(__name__)

__all__ = ["EVAL_FILE", "evaluate", "load_run", "render_view"]


def load_run(run_dir: Path, checkpoint: Path | None = None) -> tuple[RadianceModel, Dataset, dict[str, Any]]:
    """The run's model (weights from `checkpoint`, default the run's latest) and its dataset."""
    run_dir = Path(run_dir)
    cfg = read_config(run_dir)
    ckpt_path = Path(checkpoint) if checkpoint else RunDir(run_dir).checkpoint
    if not ckpt_path.is_file():
        raise RadianceError(f"{ckpt_path}: no checkpoint; train the run first (radiance train ... --out {run_dir})")
    dataset = load_dataset(cfg.data, load_options(cfg))
    model = build_for_run(cfg, dataset)
    ckpt = load_checkpoint(ckpt_path)
    model.load_state_dict(ckpt["model"])
    return model, dataset, ckpt


def evaluate(run_dir: Path, checkpoint: Path | None = None, write_renders: bool = True,
             out_name: str = EVAL_FILE, threads: int | None = None, max_views: int | None = None) -> dict[str, Any]:
    """Score the held-out views; write RUN/<out_name> and (optionally) RUN/renders/*.png."""
    if threads:
        torch.set_num_threads(threads)
    run_dir = Path(run_dir)
    model, dataset, ckpt = load_run(run_dir, checkpoint)
    bf16 = bool(ckpt["config"].get("bf16", False))
    views = [int(i) for i in dataset.test_indices]
    if max_views is not None:
        views = views[:max_views]
    if not views:
        raise RadianceError(f"{dataset.root}: no held-out views to evaluate (set --holdout-every when training)")
    if min(dataset.width, dataset.height) < SSIM_MIN_SIDE:
        raise RadianceError(f"held-out views are {dataset.width}x{dataset.height}, smaller than SSIM's "
                            f"{SSIM_MIN_SIDE}x{SSIM_MIN_SIDE} window; train with a smaller --downscale")
    per_view = []
    t0 = time.perf_counter()
    for n, i in enumerate(views):
        out = render_view(model, dataset, i, bf16=bf16)
        pred = out["rgb"].numpy().astype(np.float64)
        truth = dataset.images[i].astype(np.float64) / 255.0
        rec = {"index": i, "name": dataset.names[i], "psnr": psnr(pred, truth), "ssim": ssim(pred, truth)}
        per_view.append(rec)
        if write_renders:
            strip = side_by_side(pred, truth, out["depth"].numpy(), out["opacity"].numpy())
            stem = Path(dataset.names[i]).stem.replace("[", "_").replace("]", "")
            atomic_write_bytes(RunDir(run_dir).renders / f"{n:03d}_{stem}.png", png_bytes(strip))
        log.info("view %d/%d %s: psnr %.2f ssim %.4f", n + 1, len(views), dataset.names[i], rec["psnr"], rec["ssim"])
    result = {
        "psnr": float(np.mean([r["psnr"] for r in per_view])),
        "ssim": float(np.mean([r["ssim"] for r in per_view])),
        "n_views": len(per_view),
        "step": int(ckpt["step"]),
        "train_s": float(ckpt["train_s"]),
        "model": ckpt["config"]["model"],
        "bf16": bf16,
        "checkpoint": str(checkpoint or RunDir(run_dir).checkpoint),
        "ssim_settings": {"data_range": 1.0, "channel_axis": -1, **SSIM_SKIMAGE_KWARGS},
        "lpips": None,  # no LPIPS network weights are available offline from a package
        "render_s": round(time.perf_counter() - t0, 2),
        "views": per_view,
    }
    atomic_write_json(RunDir(run_dir).eval(out_name), result)
    return result
