"""bench/previews.py's ground truth at a size other than the training's: the scan's own images
loaded at the whole downscale that gives that size (as the training loads them), not the
training's images blown up; a size no whole downscale gives falls back to resizing, and says so."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from radiance.data.dataset import LoadOptions
from radiance.data.loader import load_dataset
from radiance.training import TrainConfig, train

from radiance_scenes import write_transforms

PREVIEWS = Path(__file__).resolve().parents[2] / "bench" / "previews.py"


def _bench():
    spec = importlib.util.spec_from_file_location("previews_bench", PREVIEWS)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_the_truth_at_twice_the_training_size_is_the_scan_halved_not_the_training_image_blown_up(tmp_path):
    scan = write_transforms(tmp_path / "scan", n=8, size=(48, 36), holdout_every=4).parent
    run = tmp_path / "run"
    train(TrainConfig(data=str(scan), model="tinynerf", model_options={"width": 16, "depth": 1, "bottleneck": 8,
                      "n_samples": 8, "n_freqs": 2}, steps=1, batch_rays=64, threads=1, downscale=2,
                      checkpoint_every_s=1e9), run, progress="none")
    bench = _bench()
    trained = load_dataset(scan, LoadOptions(downscale=2))
    assert (trained.width, trained.height) == (24, 18)

    same, why = bench.truth_at(run, trained, 24, 18)
    assert same is trained and why == "the training's images"

    full, why = bench.truth_at(run, trained, 48, 36)
    assert why == "the scan's images at downscale 1"
    view = int(trained.test_indices[0])
    truth = bench.ground_truth(full, view, 48, 36)
    source = load_dataset(scan, LoadOptions(downscale=1)).images[view].astype(np.float64) / 255.0
    np.testing.assert_array_equal(truth, source)
    blown_up = bench.ground_truth(trained, view, 48, 36)
    assert np.abs(truth - blown_up).max() > 0.05  # the old truth: the sphere's edge smeared

    odd, why = bench.truth_at(run, trained, 30, 20)
    assert odd is trained and why == "the training's images resized"
    assert bench.ground_truth(odd, view, 30, 20).shape == (20, 30, 3)
