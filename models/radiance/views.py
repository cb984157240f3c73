"""Rendering one dataset view with a trained model, in chunks of rays: what training's probes and
evaluation share. Pure functions of a model and a dataset; it never writes files.
"""

from __future__ import annotations

import torch

from radiance.data import image_rays
from radiance.data.dataset import Dataset
from radiance.model import RadianceModel

_OUTPUT_KEYS = ("rgb", "depth", "opacity")


def ray_bounds(n: int, dataset: Dataset) -> tuple[torch.Tensor, torch.Tensor]:
    """near/far (n,) for every ray: the scene's range (fields clip to the box themselves if they want)."""
    return torch.full((n,), dataset.scene.near), torch.full((n,), dataset.scene.far)


@torch.no_grad()
def render_view(model: RadianceModel, dataset: Dataset, index: int, chunk: int = 8192,
                bf16: bool = False) -> dict[str, torch.Tensor]:
    """Render view `index` in chunks of rays: rgb (H, W, 3), depth (H, W), opacity (H, W).

    `bf16` renders under bfloat16 autocast, as a run trained with --bf16 was trained.
    """
    was_training = model.training
    model.eval()
    origins, dirs = image_rays(dataset, index)
    background = torch.tensor(dataset.background, dtype=torch.float32)
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in _OUTPUT_KEYS}
    for start in range(0, origins.shape[0], chunk):
        o, d = origins[start:start + chunk], dirs[start:start + chunk]
        near, far = ray_bounds(o.shape[0], dataset)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model.render_rays(o, d, near, far, background, training=False)
        for k in _OUTPUT_KEYS:
            parts[k].append(out[k].float())
    model.train(was_training)
    h, w = dataset.height, dataset.width
    return {
        "rgb": torch.cat(parts["rgb"]).reshape(h, w, 3).clamp(0, 1),
        "depth": torch.cat(parts["depth"]).reshape(h, w),
        "opacity": torch.cat(parts["opacity"]).reshape(h, w),
    }
