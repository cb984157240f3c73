"""The registered models as plain data: name -> description and options (each config key with
its default), for `radiance models` and the services that ask it before a training.

It must never import torch or a field (hostd asks at every start, as a child process, and the
fields cost seconds of CPU to import); tests/models/test_model_catalog.py checks that it says
what the model registry and the fields' config dataclasses say, so the two cannot drift.
"""

from __future__ import annotations

from typing import Any

MODELS: dict[str, dict[str, Any]] = {
    "fast": {
        "description": "hash-grid features + small MLP + occupancy grid; the CPU default",
        "options": {
            "levels": 8, "features_per_level": 2, "log2_table_size": 17, "base_resolution": 16,
            "max_resolution": 256, "hidden": 64, "geo_features": 15, "sh_levels": 4,
            "steps_per_diagonal": 128, "occupancy_resolution": 64, "occupancy_every": 16,
            "occupancy_threshold": 0.002, "occupancy_dilate": True,
            "occupancy_recheck_fraction": 0.03, "occupancy_warmup_steps": 300,
            "carve_background": True, "background_tolerance": 0.025, "early_stop_eps": 0.0001,
            "steps_per_round": 8, "alpha_threshold": 0.0, "density_bias": 2.0,
            "distortion_weight": 0.0, "mlp_bf16": False, "lr_scale": 1.0, "seed": 0,
        },
    },
    "tinynerf": {
        "description": "the research rig's TinyNeRF: 6x256 + 64, uniform samples",
        "options": {"n_samples": 64, "n_freqs": 6, "width": 256, "depth": 6, "bottleneck": 64,
                    "stratified": True},
    },
    "nerf": {
        "description": "NeRF: 8x256 with skip, view directions, coarse + fine sampling",
        "options": {"n_coarse": 64, "n_fine": 128, "width": 256, "depth": 8, "skip": 4,
                    "xyz_freqs": 10, "dir_freqs": 4, "stratified": True, "coarse_loss_weight": 1.0},
    },
}


def catalogue() -> dict[str, dict[str, Any]]:
    """A copy of MODELS (callers may change theirs)."""
    return {name: {"description": info["description"], "options": dict(info["options"])}
            for name, info in MODELS.items()}
