"""The fast field, ArcScan's default: hash-grid features, a small MLP, SH view colour, occupancy grid.

Built so a 2-core CPU trains a scan in minutes: samples only where the grid says there is matter,
stops rays once they are opaque. It must never sample densely (rays x steps) or import hostd.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from radiance.field_components.grid_encoding import HashGridEncoding
from radiance.field_components.occupancy import OccupancyGrid
from radiance.field_components.ray_marching import PackedSamples, march_rays, ray_points
from radiance.field_components.spherical_harmonics import sh_encode
from radiance.errors import RadianceError
from radiance.model import RadianceModel
from radiance.renderers.volume import composite_packed, distortion_packed
from radiance.scene import SceneBox

log = logging.getLogger(__name__)

# exp() of the density logit is clamped: beyond e^15 a sample is opaque anyway, and the clamp keeps
# one bad step from producing inf.
_MAX_LOG_DENSITY = 15.0


@dataclass
class FastConfig:
    """Defaults tuned on a 2-core CPU at 160x120 (see bench/train.py)."""

    levels: int = 8
    features_per_level: int = 2
    log2_table_size: int = 17
    base_resolution: int = 16
    max_resolution: int = 256
    hidden: int = 64
    geo_features: int = 15
    sh_levels: int = 4
    # Marching step: the box diagonal divided into this many steps.
    steps_per_diagonal: int = 128
    occupancy_resolution: int = 64
    occupancy_every: int = 16
    occupancy_threshold: float = 0.002
    occupancy_dilate: bool = True
    occupancy_recheck_fraction: float = 0.03
    # Density-based pruning waits this many steps, until the field means something; carving by
    # background pixels (below) works from step 1.
    occupancy_warmup_steps: int = 300
    # Training rays whose pixel matches the background colour (every channel within the
    # tolerance) carve the cells they cross out of the occupancy grid.
    carve_background: bool = True
    background_tolerance: float = 0.025
    early_stop_eps: float = 1e-4
    steps_per_round: int = 8
    alpha_threshold: float = 0.0
    # Added to the density logit. The field has only a few hundred steps to become opaque; a
    # start at alpha ~ 0.03 per step gets there in time, and background carving clears the
    # space a too-opaque start would otherwise fill with background-coloured fog.
    density_bias: float = 2.0
    # Weight of mip-NeRF 360's distortion loss (per ray, in box sides): pulls each ray's rendering
    # weight into one short stretch, a sharper surface for the previews' single point and narrow
    # window. Off by default: at 0.01 on the synth scan (1694 steps) it cost the field 0.44 dB
    # held out and left the previews' own PSNR where it was (README, Previews).
    distortion_weight: float = 0.0
    mlp_bf16: bool = False
    lr_scale: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("levels", "features_per_level", "base_resolution", "max_resolution", "hidden",
                    "geo_features", "steps_per_diagonal", "occupancy_resolution", "occupancy_every",
                    "steps_per_round")
        bad = [f"{k}={getattr(self, k)}" for k in positive if getattr(self, k) < 1]
        if bad:
            raise RadianceError(f"fast model options must be >= 1: {', '.join(bad)}")
        if self.max_resolution < self.base_resolution:
            raise RadianceError(f"fast model: max_resolution ({self.max_resolution}) is below "
                                f"base_resolution ({self.base_resolution})")
        if not 10 <= self.log2_table_size <= 24:
            raise RadianceError(f"fast model: log2_table_size must be in 10..24, got {self.log2_table_size}")
        if not 1 <= self.sh_levels <= 4:
            raise RadianceError(f"fast model: sh_levels must be in 1..4, got {self.sh_levels}")
        if not 0 < self.early_stop_eps < 1:
            raise RadianceError(f"fast model: early_stop_eps must be in (0, 1), got {self.early_stop_eps}")


def _mlp(n_in: int, hidden: int, n_out: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    width = n_in
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    mods.append(nn.Linear(width, n_out))
    return nn.Sequential(*mods)


class FastModel(RadianceModel):
    """Hash grid -> density MLP (1 hidden layer) -> density + geometry features; colour MLP (2 hidden
    layers) on geometry features and SH-encoded view direction."""

    default_lr: float = 1e-2
    default_batch_rays: int = 1024
    default_lr_final: float = 0.1

    def __init__(self, config: FastConfig, scene: SceneBox) -> None:
        super().__init__()
        self.config = config
        self.scene = scene
        lo = torch.tensor(scene.aabb_min, dtype=torch.float32)
        hi = torch.tensor(scene.aabb_max, dtype=torch.float32)
        if not bool(torch.all(hi > lo)):
            raise RadianceError(f"fast model: the scene box is empty ({scene.aabb_min} .. {scene.aabb_max})")
        self.register_buffer("aabb_min", lo, persistent=False)
        self.register_buffer("aabb_size", hi - lo, persistent=False)
        self.step_size = float(torch.linalg.norm(hi - lo)) / config.steps_per_diagonal
        gen = torch.Generator().manual_seed(config.seed)
        with torch.random.fork_rng():
            torch.manual_seed(config.seed)
            self.encoding = HashGridEncoding(
                config.levels, config.features_per_level, config.log2_table_size,
                config.base_resolution, config.max_resolution,
            )
            self.density_net = _mlp(self.encoding.n_output_dims, config.hidden, 1 + config.geo_features, 1)
            self.color_net = _mlp(config.geo_features + config.sh_levels**2, config.hidden, 3, 2)
        self.grid = OccupancyGrid(scene.aabb_min, scene.aabb_max, config.occupancy_resolution,
                                  threshold=config.occupancy_threshold, dilate=config.occupancy_dilate)
        self._generator = gen
        self._last_rays: tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None = None

    def get_extra_state(self) -> dict[str, Any]:
        # The sampler's jitter stream, so a resumed run draws the same numbers.
        return {"generator": self._generator.get_state()}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self._generator.set_state(state["generator"])

    # -- field -----------------------------------------------------------------------------------

    def _autocast(self) -> Any:
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.config.mlp_bf16)

    def density(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """World points (N, 3) -> density sigma (N,) and geometry features (N, geo_features)."""
        u = (points - self.aabb_min) / self.aabb_size
        feats = self.encoding(u)
        with self._autocast():
            h = self.density_net(feats)
        h = h.float()
        sigma = torch.exp((h[:, 0] + self.config.density_bias).clamp(max=_MAX_LOG_DENSITY))
        return sigma, h[:, 1:]

    def color(self, geo: Tensor, directions: Tensor) -> Tensor:
        """Geometry features and unit view directions -> RGB in [0, 1]."""
        x = torch.cat([geo, sh_encode(directions, self.config.sh_levels)], -1)
        with self._autocast():
            c = self.color_net(x)
        return torch.sigmoid(c.float())

    def opacity_per_step(self, points: Tensor) -> Tensor:
        """sigma * step_size: what the occupancy grid thresholds."""
        return self.density(points)[0] * self.step_size

    # -- rendering -------------------------------------------------------------------------------

    def _sigma(self, points: Tensor) -> Tensor:
        return self.density(points)[0]

    def sample(self, origins: Tensor, directions: Tensor, near: Tensor, far: Tensor, training: bool) -> PackedSamples:
        """Occupied samples in front of the point where each ray turns opaque, with probed sigmas."""
        return march_rays(
            origins, directions, near, far, self.grid, self.step_size, jitter=training,
            generator=self._generator if training else None, sigma_fn=self._sigma,
            early_stop_eps=self.config.early_stop_eps, steps_per_round=self.config.steps_per_round,
        )

    def render_rays(
        self,
        origins: Tensor,
        directions: Tensor,
        near: Tensor,
        far: Tensor,
        background: Tensor,
        training: bool,
    ) -> dict[str, Tensor]:
        n_rays = origins.shape[0]
        near = torch.as_tensor(near, dtype=origins.dtype).expand(n_rays)
        far = torch.as_tensor(far, dtype=origins.dtype).expand(n_rays)
        # Probing densities without gradients finds where each ray is opaque; only the samples in
        # front of that get the full evaluation (early ray termination, two passes as nerfacc does).
        samples = self.sample(origins, directions, near, far, training)
        points = samples.midpoints(origins, directions)
        if training:
            self.grid.observe(points, samples.sigmas * self.step_size)
            self._last_rays = (origins.detach(), directions.detach(), near, far,
                               torch.as_tensor(background, dtype=origins.dtype))
        if self.config.alpha_threshold > 0 and len(samples):
            alphas = 1.0 - torch.exp(-samples.sigmas * (samples.t_ends - samples.t_starts))
            keep = alphas >= self.config.alpha_threshold
            samples, points = samples.select(keep), points[keep]
        sigma, geo = self.density(points)
        rgbs = self.color(geo, directions[samples.ray_indices])
        out = composite_packed(rgbs, sigma, samples.t_starts, samples.t_ends, samples.ray_indices, n_rays, background)
        out["n_samples"] = torch.tensor(len(samples))
        if training and self.config.distortion_weight > 0:
            unit = float(self.aabb_size.max())
            out["distortion"] = distortion_packed(out["weights"], samples.t_starts / unit, samples.t_ends / unit,
                                                  samples.ray_indices, n_rays).mean()
        return out

    # -- training hooks --------------------------------------------------------------------------

    def loss(self, outputs: dict[str, Tensor], target_rgb: Tensor) -> Tensor:
        """MSE on rgb; also carves the grid with the batch's background-only rays (see FastConfig)."""
        rays, self._last_rays = self._last_rays, None
        if self.config.carve_background and rays is not None and rays[0].shape[0] == target_rgb.shape[0]:
            self._carve(rays, target_rgb.detach())
        loss = super().loss(outputs, target_rgb)
        if "distortion" in outputs:
            loss = loss + self.config.distortion_weight * outputs["distortion"]
        return loss

    def _carve(self, rays: tuple[Tensor, Tensor, Tensor, Tensor, Tensor], target_rgb: Tensor) -> None:
        origins, directions, near, far, background = rays
        bg = torch.as_tensor(background, dtype=target_rgb.dtype).expand_as(target_rgb)
        empty = torch.all((target_rgb - bg).abs() <= self.config.background_tolerance, dim=-1)
        if not bool(empty.any()):
            return
        grid = self.grid
        cell = float((grid.aabb_max - grid.aabb_min).min()) / grid.resolution
        pts = ray_points(origins[empty], directions[empty], near[empty], far[empty], grid.aabb_min, grid.aabb_max, cell)
        grid.carve(pts)

    def on_train_step(self, step: int) -> None:
        cfg = self.config
        if step < cfg.occupancy_warmup_steps:
            self.grid.refresh(use_density=False)
        elif step % cfg.occupancy_every == 0:
            # Cells no ray probes lately (e.g. pruned too early) get rechecked at random points.
            self.grid.update(self.opacity_per_step, fraction=cfg.occupancy_recheck_fraction,
                             generator=self._generator)
            log.debug("occupancy grid at step %d: %.1f%% occupied", step, 100 * self.grid.occupancy_fraction())
        else:
            self.grid.refresh()

    def param_groups(self, lr: float) -> list[dict[str, Any]]:
        lr = lr * self.config.lr_scale
        # Hash-table entries get gradient only when a sample touches them; Adam's tiny eps keeps
        # those rare updates full-sized, as instant-ngp does.
        return [
            {"params": [self.encoding.table], "lr": lr, "eps": 1e-15},
            {"params": list(self.density_net.parameters()) + list(self.color_net.parameters()),
             "lr": lr, "eps": 1e-15, "weight_decay": 1e-6},
        ]
