"""Rays from cameras: per pixel centre, OpenGL convention, unit directions; random training batches.

Rays are made per batch from the cached uint8 images, never stored for a whole dataset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from radiance.data.dataset import Dataset


def pixel_rays(c2w: Tensor, intrinsics: Tensor, px: Tensor, py: Tensor) -> tuple[Tensor, Tensor]:
    """Rays through pixel centres.

    c2w (B, 3, 4) camera-to-world; intrinsics (B, 4) = fx, fy, cx, cy; px, py (B,) integer pixel
    column / row (row 0 at the top). The camera looks down -z with y up, so row v maps to
    y = -(v + 0.5 - cy) / fy. Returns origins (B, 3) and unit directions (B, 3).
    """
    fx, fy, cx, cy = intrinsics.unbind(-1)
    d_cam = torch.stack(
        [(px.to(c2w.dtype) + 0.5 - cx) / fx, -(py.to(c2w.dtype) + 0.5 - cy) / fy, -torch.ones_like(fx)], dim=-1
    )
    dirs = torch.einsum("bij,bj->bi", c2w[:, :3, :3], d_cam)
    dirs = dirs / torch.linalg.norm(dirs, dim=-1, keepdim=True)
    return c2w[:, :3, 3].expand_as(dirs).contiguous(), dirs


def image_rays(dataset: Dataset, index: int) -> tuple[Tensor, Tensor]:
    """All rays of view `index`, row-major: origins and directions (H * W, 3)."""
    h, w = dataset.height, dataset.width
    py, px = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    n = h * w
    c2w = torch.from_numpy(dataset.c2w[index]).expand(n, 3, 4)
    intr = torch.from_numpy(dataset.intrinsics[index]).expand(n, 4)
    return pixel_rays(c2w, intr, px.reshape(-1), py.reshape(-1))


@dataclass
class RayBatch:
    origins: Tensor  # (B, 3)
    directions: Tensor  # (B, 3)
    rgb: Tensor  # (B, 3) float in [0, 1]


class RayBatcher:
    """Random pixels from the training views, drawn with an explicit torch.Generator so a resumed
    run continues the same sequence (save `generator.get_state()` with the checkpoint)."""

    def __init__(self, dataset: Dataset, indices: np.ndarray | None = None) -> None:
        idx = dataset.train_indices if indices is None else indices
        self.images = torch.from_numpy(np.ascontiguousarray(dataset.images[idx]))  # (N, H, W, 3) uint8
        self.c2w = torch.from_numpy(dataset.c2w[idx])
        self.intrinsics = torch.from_numpy(dataset.intrinsics[idx])
        self.n, self.h, self.w = self.images.shape[:3]

    def sample(self, batch_size: int, generator: torch.Generator) -> RayBatch:
        """`batch_size` rays drawn with replacement."""
        return self.rays_at(torch.randint(0, self.n * self.h * self.w, (batch_size,), generator=generator))

    def distinct(self, count: int, generator: torch.Generator) -> RayBatch:
        """`count` different rays in random order; every training ray when there are no more."""
        return self.rays_at(self.distinct_pixels(count, generator))

    def distinct_pixels(self, count: int, generator: torch.Generator) -> Tensor:
        """The flat indices (view * h * w + row * w + column) of the pixels `distinct` draws."""
        return torch.randperm(self.n * self.h * self.w, generator=generator)[:count]

    def rays_at(self, flat: Tensor) -> RayBatch:
        """The rays through the training pixels at the flat indices `flat`, with their colours."""
        img = flat // (self.h * self.w)
        pix = flat % (self.h * self.w)
        py, px = pix // self.w, pix % self.w
        origins, dirs = pixel_rays(self.c2w[img], self.intrinsics[img], px, py)
        rgb = self.images[img, py, px].to(torch.float32) / 255.0
        return RayBatch(origins, dirs, rgb)
