"""Fit the Raymarcher (and so the AVR, which rides on its depth) to a trained, frozen radiance field.

The field is frozen: it is the quality baseline all three exported graphs share, so the volume graph
keeps the field's reported PSNR and the comparison is like for like. This module must never update
the field's parameters, and never reads the held-out views (bench/previews.py scores on those).
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from radiance.atomic import atomic_torch_save
from radiance.errors import RadianceError
from radiance.renderers.volume import depths_at_opacities_packed, weights_dense, weights_packed
from radiance.renderers.raymarcher import (
    FeatureVolume,
    PointField,
    Raymarcher,
    RaymarcherConfig,
    blend_points,
    ray_box,
    mix_weight,
    rays_to_blend,
    rays_to_mix,
    rays_to_render,
    render_raymarcher,
    scene_tensors,
)
from radiance.scene import SceneBox

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class FitConfig:
    """iterations x batch rays from a pool of `pool` distinct training rays (all of them on most
    scans) whose teacher depth/opacity come from the field's own renderer (else the uniform one
    with `teacher_samples`). Loss = image MSE + depth_weight * |t -
    teacher depth| (normalised units, foreground rays) + opacity_weight * BCE(opacity) +
    range_weight * (distance outside [near, far])^2 + window_weight * |window - the stretch that
    holds the teacher's light, padded by window_pad| (a pinball loss at window_reach: normalised
    units, weighted by the teacher's opacity; when the Raymarcher has a window head) + blend_weight *
    (the blend head's cross-entropy to the teacher's split of the light + 10 |its reach - where
    the split's parts lie|, when it has one). Gradients are clipped to clip_norm.

    surface: "carved" (the feature volume's distance is to the surface the teacher rays carve) or
    "density" (to where the density crosses a threshold). colour: "copy" gives the Raymarcher its own
    copy of the field, fine-tuned (tables and layers) at colour_lr on the image loss at the march's
    final points, while the original stays frozen for the volume and AVR graphs; "shared" reads the
    frozen field. A copy because one point of a volume-rendered field is not its rendered colour:
    with the field's own colour at its expected depth a synth scan scores 5.6 dB under its volume
    rendering, with the fine-tuned and polished copy's 0.45 dB over it. After the march is fitted,
    polish_colour trains the copy alone for colour_iterations x colour_batch rays at the march's
    final points, which no longer move: a step there costs one field evaluation instead of a whole
    march. colour_in_fit: the copy trains during the march's fit too (False: only in the polish,
    and the fit's steps skip its backward pass). Each point is
    jittered along its ray by colour_jitter box sides (Gaussian sigma), as the march's depth varies
    on new views; without it the copy learns the training views' exact points (synth scan, 3
    held-out views: Raymarcher -1.49 dB at 1200 steps unjittered, -0.54 at 0.005, +0.08 dB at 2000
    steps and 0.005).

    teacher_rays: how many of the pool's rays (a random subset; 0 = all) the field renders for
    the teacher: the march fits on those, the feature volume is carved by them, while the colour
    polish reads every ray of the pool. The teacher is a rendering of the field, the export's
    costliest single step after the fit, and the march's 1000 x 1024 draws touch ~63 % of a
    million rays anyway.

    mine_share: the share of each march batch drawn from the teacher rays that cross an outline
    (hard_rays: some light, spread over more than mine_spread box sides) instead of uniformly. On
    the demo gear's fresh field (3 held-out views at 160x120) the Raymarcher's loss sat on the
    outline rays (7 % of the pixels: the teeth over the table, the table's rim over the backdrop),
    where the march lands a little short or long; the rays spread wider than 0.06 are ~8 % of
    the pixels and carry more than the whole net loss (README, Previews). 0.25 took the gear's
    Raymarcher from -0.78/-0.56/-0.69 dB (seeds 0-2) to -0.50/-0.58/-0.61, but the glossy object's
    (seed 0) from -0.93 to -1.26, so it is off by default.

    mine_by: which teacher rays count as crossing an outline. "spread": by the light's spread
    along the ray (hard_rays, mine_spread), which the glossy object defeats: the field spreads
    its light deep along every ray on the vase. "jump": in image space, a ray whose median depth
    differs from a 4-neighbour's in its own training view by more than mine_jump box sides
    (outline_rays; a ray with less than half its light counts as at far): the near and the far
    side of each outline, whatever the light does along the ray. Needs the pool's pixels. On
    the glossy object (seed 0, mine_share 0.25, mine_jump 0.03: 4.2 % of the teacher rays) it
    took the Raymarcher from -0.93 / -1.31 dB (160x120 / 320x240) to -0.71 / -1.15, but AVR
    from -0.34 / -0.47 to -0.62 / -0.77, outside its bound; with the window head fitted on the
    batch's uniform rows only, the Raymarcher fell to -1.92 / -2.14 and AVR stayed at -0.63 /
    -0.81 (README, Previews). Off, as the spread's mining.

    subpixel: the export draws each pool ray up to +/- subpixel / 2 pixels off its pixel's
    centre, with the image read there bilinearly (subpixel_colour "bilinear") or the pixel's own
    colour ("pixel"; export.jittered_rays); 0: pixel centres. Off: on the glossy object (seed 0)
    1.0 bilinear took the Raymarcher from -1.31 to -0.93 dB at 320x240, whose truth is the scan's
    image resized, but from -0.93 to -1.56 at 160x120; "pixel" gave -3.16 / -3.10 (README,
    Previews)."""

    iterations: int = 1000
    batch: int = 1024
    pool: int = 2_000_000
    teacher_rays: int = 1_000_000
    lr: float = 5e-3
    teacher_samples: int = 128
    depth_weight: float = 4.0
    opacity_weight: float = 0.5
    range_weight: float = 1.0
    window_weight: float = 4.0
    window_pad: float = 0.01
    window_reach: float = 0.9
    blend_weight: float = 1.0
    clip_norm: float = 1.0
    surface: str = "carved"
    colour: str = "copy"
    colour_lr: float = 1e-2
    colour_iterations: int = 2000
    colour_batch: int = 8192
    colour_jitter: float = 0.005
    colour_in_fit: bool = True
    mine_share: float = 0.0
    mine_spread: float = 0.06
    mine_by: str = "spread"
    mine_jump: float = 0.03
    subpixel: float = 0.0
    subpixel_colour: str = "bilinear"
    seed: int = 0
    log_every: int = 50

    def __post_init__(self) -> None:
        if self.surface not in ("carved", "density"):
            raise RadianceError(f"fit surface must be carved or density, got {self.surface!r}")
        if self.colour not in ("copy", "shared"):
            raise RadianceError(f"fit colour must be copy or shared, got {self.colour!r}")
        if not 0.0 <= self.mine_share < 1.0:
            raise RadianceError(f"fit mine_share must be in [0, 1), got {self.mine_share!r}")
        if self.mine_by not in ("spread", "jump"):
            raise RadianceError(f"fit mine_by must be spread or jump, got {self.mine_by!r}")
        if self.subpixel_colour not in ("bilinear", "pixel"):
            raise RadianceError(f"fit subpixel_colour must be bilinear or pixel, got {self.subpixel_colour!r}")
        if not 0.0 <= self.subpixel <= 1.0:
            raise RadianceError(f"fit subpixel must be in [0, 1] pixels, got {self.subpixel!r}")
        if not self.mine_jump > 0:
            raise RadianceError(f"fit mine_jump must be positive, got {self.mine_jump!r}")


class _FastFieldPoints(nn.Module):
    """Point queries on the fast field (density() returns sigma and geometry features; color()
    turns those into RGB), composed from its own modules so its file stays untouched."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def _carve(self, points: Tensor, sigma: Tensor) -> Tensor:
        # The field leaves low density all over the box and relies on its occupancy grid to skip
        # it; without the grid, uniform sampling renders that fog (5 dB worse on a synth scan).
        grid = getattr(self.model, "grid", None)
        return sigma if grid is None else sigma * grid.is_occupied(points).to(sigma.dtype)

    def density(self, points: Tensor) -> Tensor:
        return self._carve(points, self.model.density(points)[0])

    def query(self, points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        sigma, geo = self.model.density(points)
        return self._carve(points, sigma), self.model.color(geo, directions)

    def render(self, origins: Tensor, directions: Tensor, scene: SceneBox, background: Tensor) -> dict[str, Tensor]:
        """The field's own occupancy-grid renderer (what its reported PSNR comes from)."""
        n = origins.shape[0]
        near, far = torch.full((n,), scene.near), torch.full((n,), scene.far)
        return self.model.render_rays(origins, directions, near, far, background, training=False)

    def render_weights(self, origins: Tensor, directions: Tensor, scene: SceneBox) -> PackedWeights:
        """The compositing weights of the field's own renderer, without its colour: the samples'
        densities were probed while marching (early ray termination), so no field evaluation is
        repeated here."""
        n = origins.shape[0]
        near, far = torch.full((n,), scene.near), torch.full((n,), scene.far)
        s = self.model.sample(origins, directions, near, far, training=False)
        weights, _, _ = weights_packed(s.sigmas, s.t_starts, s.t_ends, s.ray_indices, n)
        return PackedWeights(weights, s.t_starts, s.t_ends, s.ray_indices, n)


class _MLPFieldPoints(nn.Module):
    """Point queries on TinyNeRF-style models whose field(points) returns (rgb, sigma)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def density(self, points: Tensor) -> Tensor:
        return self.model.field(points)[1]

    def query(self, points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        rgb, sigma = self.model.field(points)
        return sigma, rgb


def as_point_field(model: Any) -> PointField:
    """The object that answers density(points) -> sigma and query(points, directions) -> (sigma,
    rgb) for `model`: itself if it already does, else an adapter for the registry's fields."""
    if callable(getattr(model, "query", None)) and callable(getattr(model, "density", None)):
        return model
    if callable(getattr(model, "color", None)) and callable(getattr(model, "density", None)):
        return _FastFieldPoints(model)
    if callable(getattr(model, "field", None)):
        return _MLPFieldPoints(model)
    raise RadianceError(
        f"model {type(model).__name__} offers no point queries; the previews need density(points) and "
        "query(points, directions) -> (sigma, rgb), or the fast field's density()/color()"
    )


def _chunked(fn, n: int, chunk: int):
    for s in range(0, n, chunk):
        yield fn(slice(s, min(s + chunk, n)))


@torch.no_grad()
def carved_free_space(
    scene: SceneBox, resolution: int, origins: Tensor, directions: Tensor, teacher: "Teacher", chunk: int = 2048,
) -> Tensor:
    """(R^3,) bool, vertex order z * R^2 + y * R + x: vertices some teacher ray crossed before it
    met matter. Each ray frees its box span up to one voxel in front of teacher.front (the whole
    span where it never loses FRONT_OPACITY of its light). Space carving from the field's own
    renderings: it finds the surfaces the field renders, whatever low density it leaves
    elsewhere, and a ray that grazes a thin part stops at it rather than carving through it."""
    r = resolution
    lo, hi, _ = scene_tensors(scene)
    voxel = (hi - lo) / (r - 1)
    step = 0.5 * float(voxel.min())
    t0, t1, hit = ray_box(origins, directions, lo, hi, scene.near, scene.far)
    end = torch.where(hit, torch.minimum(teacher.front - 2.0 * step, t1), t0)
    free = torch.zeros(r**3, dtype=torch.bool)
    for s in range(0, origins.shape[0], chunk):
        a, b = t0[s:s + chunk], end[s:s + chunk]
        n_steps = int(torch.ceil((b - a).clamp(min=0.0).max() / step).item()) + 1
        ts = a.unsqueeze(-1) + step * torch.arange(n_steps, dtype=a.dtype)
        keep = ts <= b.unsqueeze(-1)
        pts = origins[s:s + chunk].unsqueeze(1) + ts.unsqueeze(-1) * directions[s:s + chunk].unsqueeze(1)
        ijk = torch.round((pts[keep] - lo) / voxel).long().clamp(0, r - 1)
        free[ijk[:, 0] + ijk[:, 1] * r + ijk[:, 2] * (r * r)] = True
    return free


@torch.no_grad()
def build_feature_volume(
    field: PointField, scene: SceneBox, config: RaymarcherConfig, jitter: int = 4, chunk: int = 65536, seed: int = 0,
    teacher: tuple[Tensor, Tensor, "Teacher"] | None = None,
) -> FeatureVolume:
    """Distil the field into the cheap grid: per vertex the max density over `jitter` points of its
    cell (so thin parts are not missed), its log, and a signed distance to the surface.

    Without `teacher` the surface is where the density absorbs config.occupancy_alpha of the light
    within a voxel. With `teacher` = (origins, directions, Teacher) of rays the field has
    rendered, it is the boundary of the space those rays carved (carved_free_space), and the
    distance is to the nearest of their surface points (origin + median depth * direction), so it is
    finer than a voxel; the sign is + in carved space, - elsewhere. A field that leaves low density
    all over the box defeats any density threshold, but not its own depth maps."""
    from scipy.ndimage import distance_transform_edt

    r = config.grid
    lo = torch.tensor(scene.aabb_min, dtype=torch.float32)
    size = torch.tensor(scene.size, dtype=torch.float32)
    voxel = size / (r - 1)
    zz, yy, xx = torch.meshgrid(torch.arange(r), torch.arange(r), torch.arange(r), indexing="ij")
    ijk = torch.stack([xx, yy, zz], dim=-1).reshape(-1, 3).float()  # flat order z * R^2 + y * R + x
    gen = torch.Generator().manual_seed(seed)
    sigma = torch.zeros(r**3)
    for k in range(jitter):
        off = torch.zeros(r**3, 3) if k == 0 else torch.rand(r**3, 3, generator=gen) - 0.5
        pts = lo + (ijk + off) * voxel
        vals = torch.cat(list(_chunked(lambda s: field.density(pts[s]).reshape(-1), pts.shape[0], chunk)))
        sigma = torch.maximum(sigma, vals.float())
    spacing = (float(voxel[2]), float(voxel[1]), float(voxel[0]))  # array axes are z, y, x
    surface = None
    if teacher is not None:
        origins, directions, seen = teacher
        occ = (~carved_free_space(scene, r, origins, directions, seen)).reshape(r, r, r).numpy()
        opaque = seen.opacity >= 0.5
        surface = (origins[opaque] + seen.depth[opaque].unsqueeze(-1) * directions[opaque]).numpy()
        what = f"not carved by {int(origins.shape[0])} teacher rays"
    else:
        sigma_threshold = -math.log(1.0 - config.occupancy_alpha) / float(voxel.min())
        occ = (sigma >= sigma_threshold).reshape(r, r, r).numpy()
        what = f"sigma >= {sigma_threshold:.3g}"
    if not occ.any():
        log.warning("feature volume: no occupied vertex (%s); the march will cross to the box exit", what)
        sdf = np.full(occ.shape, float(size.max()), dtype=np.float32)
    elif occ.all():
        sdf = np.full(occ.shape, -float(voxel.min()), dtype=np.float32)
    elif surface is not None and len(surface):
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(surface).query((lo + ijk * voxel).numpy(), workers=-1)
        sdf = np.where(occ.reshape(-1), -dist, dist).reshape(r, r, r)
    else:
        sdf = distance_transform_edt(~occ, sampling=spacing) - distance_transform_edt(occ, sampling=spacing)
    log.info("feature volume %d^3: %.1f%% occupied (%s)", r, 100.0 * occ.mean(), what)
    clearance = None
    if config.bounded:
        clearance = torch.from_numpy(np.ascontiguousarray(occupied_clearance(occ, spacing), dtype=np.float32)).reshape(-1)
    return FeatureVolume(
        scene, r, torch.log1p(sigma), torch.from_numpy(np.ascontiguousarray(sdf, dtype=np.float32)).reshape(-1),
        learned=config.learned, clearance=clearance,
    )


def occupied_clearance(occ: np.ndarray, spacing: tuple[float, float, float]) -> np.ndarray:
    """Per vertex, a lower bound on the distance to the nearest occupied vertex, valid anywhere
    the trilinear interpolation reads it: the exact distance less half a cell diagonal (how much
    interpolating a 1-Lipschitz distance can overstate it), 0 in and next to occupied space."""
    from scipy.ndimage import distance_transform_edt

    if not occ.any():
        return np.full(occ.shape, float(np.linalg.norm(np.array(spacing) * np.array(occ.shape))), dtype=np.float32)
    dist = distance_transform_edt(~occ, sampling=spacing)
    return np.maximum(dist - 0.5 * float(np.linalg.norm(spacing)), 0.0).astype(np.float32)


@dataclass
class PackedWeights:
    """Compositing weights of packed samples along n_rays rays (sorted by ray, increasing t)."""

    weights: Tensor
    t_starts: Tensor
    t_ends: Tensor
    ray_indices: Tensor
    n_rays: int


@dataclass
class Teacher:
    """What the frozen field renders along each fit ray, all (M,).

    depth: the median depth, where the ray's accumulated opacity reaches half of its own; it lies
    on a surface the ray renders. The expected depth does not: behind a thin part it falls in the
    empty space between the part and the wall behind it, and inside a cup between rim and floor;
    a march trained to it, and space carved up to it, pass through the thin part.
    front: where the accumulated opacity first reaches FRONT_OPACITY (far where it never does):
    space in front of it is free. opacity: the ray's total. near, back: where the ray has lost
    WINDOW_QUANTILE and 1 - WINDOW_QUANTILE of its own light (far where it loses none): the stretch
    that holds the light, what AVR's learned window is fitted to. front_share, back_share: the
    share of the ray's light more than the split band in front of / behind the median depth;
    front_at, back_at: where the light of each part lies on average (the median depth where a part
    holds none): the split the Raymarcher's blend head is fitted to (teacher_from_weights)."""

    depth: Tensor
    front: Tensor
    opacity: Tensor
    near: Tensor
    back: Tensor
    front_share: Tensor
    back_share: Tensor
    front_at: Tensor
    back_at: Tensor

    FIELDS = ("depth", "front", "opacity", "near", "back", "front_share", "back_share", "front_at", "back_at")

    def __getitem__(self, index: Tensor) -> "Teacher":
        return Teacher(*(getattr(self, k)[index] for k in self.FIELDS))

    @staticmethod
    def cat(parts: list["Teacher"]) -> "Teacher":
        """The Teachers of consecutive chunks of rays, as one."""
        return Teacher(*(torch.cat([getattr(p, k) for p in parts]) for k in Teacher.FIELDS))


# Light a ray may lose before it counts as having met matter (carving stops there): low enough that
# a thin part the ray grazes stops it, high enough that the fog a field leaves does not.
FRONT_OPACITY = 0.05
# The share of a ray's light left outside the stretch AVR's learned window is fitted to, on each
# side. A window over the baseline's own [2 %, 98 %] stretch of each held-out ray, 16 samples,
# scored +0.16 dB on the glossy object and the gear where +/-0.08 around the march scored -1.27
# and +0.10: the field spreads a glossy surface's light deep along the ray, a matte one's narrowly.
WINDOW_QUANTILE = 0.02
# The teacher's split of the light (Teacher.front_share ...): light within this many box sides of
# the median depth is the march's point's; the rest is in front of it or behind it.
BLEND_BAND = 0.02


def uniform_weights(field: PointField, scene: SceneBox, origins: Tensor, directions: Tensor, samples: int) -> PackedWeights:
    """The uniform baseline's compositing weights, as packed samples."""
    lo, hi, _ = scene_tensors(scene)
    t0, t1, _ = ray_box(origins, directions, lo, hi, scene.near, scene.far)
    n = origins.shape[0]
    edges = torch.linspace(0.0, 1.0, samples + 1, dtype=origins.dtype)
    t_edges = t0.unsqueeze(-1) + (t1 - t0).clamp(min=0.0).unsqueeze(-1) * edges
    t_starts, t_ends = t_edges[:, :-1], t_edges[:, 1:]
    mid = 0.5 * (t_starts + t_ends)
    points = origins.unsqueeze(1) + mid.unsqueeze(-1) * directions.unsqueeze(1)
    sigma = field.density(points.reshape(-1, 3)).reshape(n, samples)
    weights, _, _ = weights_dense(sigma, t_starts, t_ends)
    rays = torch.arange(n).repeat_interleave(samples)
    return PackedWeights(weights.reshape(-1), t_starts.reshape(-1), t_ends.reshape(-1), rays, n)


def teacher_from_weights(w: PackedWeights, far: float, band: float | None = None) -> Teacher:
    """Median depth, front and opacity of each ray from its compositing weights, and with `band`
    (world units) the split of its light around the median depth: what lies more than band in
    front of it and behind it (Teacher.front_share ...; without band, no light on either side).
    The split costs ~8 s of CPU per million rays of 40 samples, so only a fit that uses it asks."""
    opacity = torch.zeros(w.n_rays, dtype=w.weights.dtype).index_add(0, w.ray_indices, w.weights)
    far_t = torch.full((w.n_rays,), float(far), dtype=w.weights.dtype)
    args = (w.weights, w.t_starts, w.t_ends, w.ray_indices, w.n_rays)
    levels = (0.5 * opacity, torch.full_like(opacity, FRONT_OPACITY), WINDOW_QUANTILE * opacity,
              (1.0 - WINDOW_QUANTILE) * opacity)
    depth, front, near, back = depths_at_opacities_packed(*args, levels=levels, default=far_t)
    lit = opacity > 0
    depth, near, back = (torch.where(lit, x, far_t) for x in (depth, near, back))
    if band is None:
        none = torch.zeros_like(opacity)
        return Teacher(depth, front, opacity, near, back, none, none, depth, depth)
    mid = 0.5 * (w.t_starts + w.t_ends)
    rel = mid - depth.index_select(0, w.ray_indices)
    split = []
    for part in (rel < -band, rel > band):
        wp = torch.where(part, w.weights, torch.zeros_like(w.weights))
        total = torch.zeros_like(opacity).index_add(0, w.ray_indices, wp)
        at = torch.zeros_like(opacity).index_add(0, w.ray_indices, wp * mid)
        split.append((total / torch.clamp(opacity, min=1e-10), torch.where(total > 1e-10, at / total.clamp(min=1e-10), depth)))
    (front_share, front_at), (back_share, back_at) = split
    return Teacher(depth, front, opacity, near, back, front_share, back_share, front_at, back_at)


@torch.no_grad()
def teacher_targets(
    field: PointField, scene: SceneBox, origins: Tensor, directions: Tensor, samples: int, background: Tensor,
    chunk: int = 8192, split: bool = False,
) -> Teacher:
    """The Teacher of each ray: what the march is supervised with and the feature volume is carved
    by. From the field's own renderer when it has one (`render_weights`: the same weights as the
    uniform baseline's at a fraction of the cost, so the fit can afford every training ray), else
    from the uniform baseline with `samples`. `split`: with the split of the light around the
    depth that a blend head is fitted to (teacher_from_weights)."""
    own = getattr(field, "render_weights", None)
    own = own if callable(own) else None
    t_start = time.monotonic()
    parts = []
    for s in range(0, origins.shape[0], chunk):
        o, d = origins[s : s + chunk], directions[s : s + chunk]
        w = own(o, d, scene) if own else uniform_weights(field, scene, o, d, samples)
        parts.append(teacher_from_weights(w, scene.far, band=BLEND_BAND * float(max(scene.size)) if split else None))
    source = "the field's own renderer" if own else f"{samples} uniform samples"
    log.info("teacher depth/opacity for %d rays (%s) in %.1fs", origins.shape[0], source, time.monotonic() - t_start)
    return Teacher.cat(parts)


def preview_loss(
    out: dict[str, Tensor], rgb: Tensor, teacher: Teacher, scene: SceneBox, unit: float, cfg: FitConfig
) -> tuple[Tensor, dict[str, float]]:
    """The fit objective (see FitConfig); returns the total and its parts for the log."""
    img = torch.mean((out["rgb"] - rgb) ** 2)
    fg = (teacher.opacity > 0.5).to(rgb.dtype)
    depth = torch.sum(fg * (out["t"] - teacher.depth).abs()) / (fg.sum() + 1.0) / unit
    op = out["opacity"].clamp(1e-5, 1.0 - 1e-5)
    target = teacher.opacity.clamp(0.0, 1.0)
    bce = -torch.mean(target * torch.log(op) + (1.0 - target) * torch.log(1.0 - op))
    t_raw = out["t_raw"]
    outside = torch.relu(scene.near - t_raw) + torch.relu(t_raw - scene.far)
    rng = torch.mean(out["hit"].to(rgb.dtype) * (outside / unit) ** 2)
    total = img + cfg.depth_weight * depth + cfg.opacity_weight * bce + cfg.range_weight * rng
    parts = {"mse": img.item(), "depth": depth.item(), "bce": bce.item(), "range": rng.item()}
    if "window" in out:
        # How far the light reaches in front of and behind the march's own depth (which the
        # window is centred on at render time), padded by window_pad; weighted by the ray's light.
        t = out["t"].detach()
        pad = cfg.window_pad * unit
        want = torch.stack([t - (teacher.near - pad), (teacher.back + pad) - t], dim=-1)
        want = torch.maximum(want, torch.zeros_like(want))
        lit = target * out["hit"].to(rgb.dtype)
        # Pinball loss: a window too short by x costs window_reach * x, one too long (1 -
        # window_reach) * x, so each end lands at that quantile of where the light may reach. Too
        # short loses light to the Raymarcher's blend; too long only spaces the samples wider.
        err = out["window"] - want
        miss = torch.where(err < 0, -cfg.window_reach * err, (1.0 - cfg.window_reach) * err)
        window = torch.sum(lit.unsqueeze(-1) * miss) / (lit.sum() + 1.0) / unit
        total = total + cfg.window_weight * window
        parts["window"] = window.item()
    if "blend_logits" in out:
        # The share of the light in front of / at / behind the point (soft cross-entropy) and
        # where the two side parts lie (L1, weighted by each part's share), on lit rays.
        lit = target * out["hit"].to(rgb.dtype)
        side = torch.stack([teacher.front_share, teacher.back_share], dim=-1).clamp(0.0, 1.0)
        want = torch.cat([side[:, :1], (1.0 - side.sum(-1, keepdim=True)).clamp(min=0.0), side[:, 1:]], dim=-1)
        ce = -(want * torch.log_softmax(out["blend_logits"], dim=-1)).sum(-1)
        at = torch.stack([teacher.depth - teacher.front_at, teacher.back_at - teacher.depth], dim=-1).clamp(min=0.0)
        reach = (side * (out["blend_reach"] - at).abs()).sum(-1) / unit
        blend = torch.sum(lit * (ce + 10.0 * reach)) / (lit.sum() + 1.0)
        total = total + cfg.blend_weight * blend
        parts["blend"] = blend.item()
    return total, parts


@contextlib.contextmanager
def denormals_flushed():
    """Compute with denormal floats flushed to zero for the duration (process-wide; off again
    after). Adam's first moments of the table rows a batch does not touch decay by 0.9 a step and
    reach denormal floats within a few hundred steps; x86 computes on those many times slower.
    The colour polish's step took 35-50 ms of one core with them flushed, 63-67 ms without. Only
    the calling thread is flushed: torch's worker threads copy the setting when they start, so a
    process that fits (`radiance export`) flushes before its first parallel op too."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


@denormals_flushed()
def fit_raymarcher(
    field: PointField,
    scene: SceneBox,
    origins: Tensor,
    directions: Tensor,
    rgb: Tensor,
    background: Tensor,
    marcher_config: RaymarcherConfig = RaymarcherConfig(),
    fit: FitConfig = FitConfig(),
    progress: Any = None,
    seen: "Teacher | None" = None,
    pixels: "tuple[Tensor, int, int] | None" = None,
) -> tuple[Raymarcher, dict[str, float]]:
    """Fit a Raymarcher on training rays (origins, directions, rgb: (M, 3)). The field's parameters
    are frozen for the duration (gradients still flow through its inputs, so the image loss moves
    the final point). `progress(step, total, parts)` is called every log_every steps. `seen`: the
    rays' Teacher when the caller has it already (teacher_targets on the same rays). `pixels`:
    (flat index view * h * w + row * w + column of each ray, h, w), where each ray comes from in
    the training views (fit.mine_by "jump" needs it). The returned
    parts are the last losses and `timings` (seconds of each phase: teacher_s, volume_s, march_s,
    polish_s)."""
    torch.manual_seed(fit.seed)
    params = list(field.parameters()) if isinstance(field, nn.Module) else []
    was = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        gen = torch.Generator().manual_seed(fit.seed)
        m = origins.shape[0]
        if m > fit.pool:
            keep = torch.randperm(m, generator=gen)[: fit.pool]
            origins, directions, rgb = origins[keep], directions[keep], rgb[keep]
            seen = seen[keep] if seen is not None else None
            pixels = (pixels[0][keep], *pixels[1:]) if pixels is not None else None
            m = fit.pool
        clock = time.monotonic()
        timings: dict[str, float] = {}

        def lap(name: str) -> None:
            nonlocal clock
            now = time.monotonic()
            timings[name] = round(now - clock, 1)
            clock = now

        k = m if fit.teacher_rays <= 0 else min(m, fit.teacher_rays)  # the pool is in random order
        if seen is None:
            seen = teacher_targets(field, scene, origins[:k], directions[:k], fit.teacher_samples, background,
                                   split=marcher_config.blend_head)
        else:
            seen = seen[:k]
        lap("teacher_s")
        teacher = (origins[:k], directions[:k], seen) if fit.surface == "carved" else None
        volume = build_feature_volume(field, scene, marcher_config, seed=fit.seed, teacher=teacher)
        lap("volume_s")
        colour = None
        if fit.colour == "copy":
            if not isinstance(field, nn.Module):
                raise RadianceError(f"{type(field).__name__} cannot be copied for the Raymarcher's colour; fit with colour=shared")
            colour = copy.deepcopy(field)
            # The copy's feature tables adapt as well as its layers: a colour read at one point
            # needs sharper features than a volume rendering does. That takes (nearly) every
            # training ray in the pool; on a seventh of them the tables memorised it.
            for p in colour.parameters():
                p.requires_grad_(fit.colour_in_fit)
        marcher = Raymarcher(scene, volume, marcher_config, colour=colour)
        # The mix head trains in the colour polish only (on the image at the march's points).
        march_params = [p for n, p in marcher.named_parameters() if not n.startswith(("volume.", "colour.", "mix_head."))]
        groups = [{"params": [volume.learned], "lr": fit.lr * 2.0}, {"params": march_params, "lr": fit.lr}]
        if colour is not None and fit.colour_in_fit:
            groups.append({"params": list(colour.parameters()), "lr": fit.colour_lr})
        opt = torch.optim.Adam(groups, fused=True)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, fit.iterations, eta_min=fit.lr * 0.05)
        hard = None
        if fit.mine_share > 0 and fit.mine_by == "jump":
            if pixels is None:
                raise RadianceError("fit mine_by jump needs the pool's pixels (fit_raymarcher's pixels)")
            hard = outline_rays(seen, pixels[0][:k], pixels[1], pixels[2], scene, fit.mine_jump)
        draw = batch_draw(seen, k, scene, fit, gen, hard=hard)
        parts: dict[str, float] = {}
        t_start = time.monotonic()
        for step in range(1, fit.iterations + 1):
            idx = draw(min(fit.batch, k))
            out = render_raymarcher(field, marcher, origins[idx], directions[idx], background,
                                    detach_point=colour is not None, blend=False)
            loss, parts = preview_loss(out, rgb[idx], seen[idx], scene, marcher.unit, fit)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            # The march's own parameters; the colour copy is not clipped.
            torch.nn.utils.clip_grad_norm_([volume.learned, *march_params], fit.clip_norm)
            opt.step()
            sched.step()
            if step % fit.log_every == 0 or step == fit.iterations:
                elapsed = time.monotonic() - t_start
                eta = elapsed / step * (fit.iterations - step)
                log.info(
                    "fit %d/%d  mse %.5f  depth %.4f  bce %.3f  range %.2g  eta %.0fs",
                    step, fit.iterations, parts["mse"], parts["depth"], parts["bce"], parts["range"], eta,
                )
                if progress is not None:
                    progress(step, fit.iterations, parts)
        lap("march_s")
        polished = polish_colour(marcher, origins, directions, rgb, background, fit)
        lap("polish_s")
        if polished:
            parts = {**parts, "polish_mse": polished["mse"]}
        return marcher, {**parts, "timings": timings}
    finally:
        for p, w in zip(params, was):
            p.requires_grad_(w)


def hard_rays(seen: "Teacher", scene: SceneBox, spread: float) -> Tensor:
    """Indices of the teacher rays that lose some light (FRONT_OPACITY) and spread it over more
    than `spread` box sides ([near, back], the window's stretch): the rays that cross an outline
    (a tooth's edge over the table behind it, the table's rim over the backdrop), where the field
    renders two surfaces or a soft one and a march that lands a little short or long reads
    another colour."""
    unit = float(max(scene.size))
    wide = (seen.opacity > FRONT_OPACITY) & ((seen.back - seen.near) > spread * unit)
    return torch.nonzero(wide).reshape(-1)


def outline_rays(seen: "Teacher", pixels: Tensor, h: int, w: int, scene: SceneBox, jump: float) -> Tensor:
    """Indices of the teacher rays whose median depth differs from a 4-neighbour's by more than
    `jump` box sides: the near and the far side of each outline in the training views' own
    image space. pixels (M,): each ray's flat index view * h * w + row * w + column. A ray with
    less than half its light is at far; a neighbour the teacher did not render is not compared."""
    unit = float(max(scene.size))
    depth = torch.where(seen.opacity > 0.5, seen.depth, torch.full_like(seen.depth, float(scene.far))) / unit
    views = int(pixels.max().item()) // (h * w) + 1 if pixels.numel() else 0
    img = torch.full((views * h * w,), float("nan"))
    img[pixels] = depth.to(img.dtype)
    img = torch.nn.functional.pad(img.reshape(views, 1, h, w), (1, 1, 1, 1), value=float("nan"))[:, 0]
    centre = img[:, 1:-1, 1:-1]
    wide = torch.zeros_like(centre, dtype=torch.bool)
    for nb in (img[:, :-2, 1:-1], img[:, 2:, 1:-1], img[:, 1:-1, :-2], img[:, 1:-1, 2:]):
        wide |= (nb - centre).abs() > jump  # NaN (no teacher) compares False
    return torch.nonzero(wide.reshape(-1)[pixels]).reshape(-1)


def batch_draw(seen: "Teacher", k: int, scene: SceneBox, fit: FitConfig, gen: torch.Generator,
               hard: Tensor | None = None):
    """The march fit's batch sampler over the k teacher rays: uniform, with fit.mine_share of
    each batch drawn from the hard rays instead (`hard`, else hard_rays; none when there are none
    or mine_share is 0)."""
    if fit.mine_share <= 0:
        hard = torch.zeros(0, dtype=torch.int64)
    elif hard is None:
        hard = hard_rays(seen, scene, fit.mine_spread)
    if hard.shape[0]:
        log.info("march fit: %d of %d teacher rays cross an outline; %.0f%% of each batch drawn from them",
                 hard.shape[0], k, 100.0 * fit.mine_share)

    def draw(n: int) -> Tensor:
        n_hard = int(round(fit.mine_share * n)) if hard.shape[0] else 0
        idx = torch.randint(0, k, (n - n_hard,), generator=gen)
        if n_hard:
            idx = torch.cat([idx, hard[torch.randint(0, hard.shape[0], (n_hard,), generator=gen)]])
        return idx

    return draw


def polish_colour(
    marcher: Raymarcher, origins: Tensor, directions: Tensor, rgb: Tensor, background: Tensor, fit: FitConfig,
    chunk: int = 65536,
) -> dict[str, float]:
    """Train the Raymarcher's colour copy alone on the image loss at the fitted march's final
    points and opacities (both fixed, computed once for the pool). Rays the exported graph skips
    (rays_to_render) are left out: their colour is never read. Returns {"mse": last batch's}."""
    if marcher.colour is None or fit.colour_iterations < 1:
        return {}

    blending = marcher.blend_head is not None
    mixing = marcher.mix_head is not None
    n_mix = marcher.mix_head[0].in_features - 6 if mixing else 0

    def reached(s: slice) -> tuple[Tensor, ...]:
        o, d = origins[s], directions[s]
        march = marcher.march(o, d)
        keep, index = rays_to_render(march, marcher.config.skip_below)
        points = o + march["t"].unsqueeze(-1) * d
        # The rays that read three colours (rays_to_blend): their shares and side points, by
        # ray in this chunk's kept list.
        shares = torch.zeros(index.shape[0], 3)
        sides = torch.zeros(index.shape[0], 2, 3)
        blended = torch.zeros(index.shape[0], dtype=torch.bool)
        if blending:
            all_shares, b_index = rays_to_blend(march, keep, marcher.config.blend_min)
            pos = torch.full((o.shape[0],), -1, dtype=torch.int64)
            pos[index] = torch.arange(index.shape[0])
            at = pos[b_index]
            shares[at] = all_shares[b_index]
            sides[at] = blend_points(march, o, d, b_index)
            blended[at] = True
        # The grazing rays (rays_to_mix): their second point and the mix head's inputs.
        mixed = torch.zeros(index.shape[0], dtype=torch.bool)
        mix_at = torch.zeros(index.shape[0], 3)
        mix_feats = torch.zeros(index.shape[0], n_mix)
        if mixing:
            pos = torch.full((o.shape[0],), -1, dtype=torch.int64)
            pos[index] = torch.arange(index.shape[0])
            m_index = rays_to_mix(march, keep)
            at = pos[m_index]
            mixed[at] = True
            mix_at[at] = o[m_index] + march["t_mix"][m_index].unsqueeze(-1) * d[m_index]
            mix_feats[at] = march["mix_feats"][m_index]
        return (points[index], march["opacity"][index], d[index], rgb[s][index], shares, sides, blended,
                mixed, mix_at, mix_feats)

    t_start = time.monotonic()
    with torch.no_grad():
        parts = list(_chunked(reached, origins.shape[0], chunk))
    points, opacity, dirs, target, shares, sides, blended, mixed, mix_at, mix_feats = (torch.cat(x) for x in zip(*parts))
    m = points.shape[0]
    # Each kept ray's row among the blended ones (-1: one colour).
    b_rows = torch.nonzero(blended).reshape(-1)
    b_pos = torch.full((m,), -1, dtype=torch.int64)
    b_pos[b_rows] = torch.arange(b_rows.shape[0])
    shares, sides = shares[b_rows], sides[b_rows]
    m_rows = torch.nonzero(mixed).reshape(-1)
    m_pos = torch.full((points.shape[0],), -1, dtype=torch.int64)
    m_pos[m_rows] = torch.arange(m_rows.shape[0])
    mix_at, mix_feats = mix_at[m_rows], mix_feats[m_rows]
    if m == 0:
        log.warning("colour polish: the march finds nothing on any fit ray; skipped")
        return {}
    log.info("colour polish: %d of %d fit rays reach the field, %d of them blend three colours, %d graze (%.1fs)", m,
             origins.shape[0], b_rows.shape[0], m_rows.shape[0], time.monotonic() - t_start)
    colour = marcher.colour
    for p in colour.parameters():  # the copy is the Raymarcher's own: all of it trains
        p.requires_grad_(True)
    train = list(colour.parameters()) + (list(marcher.mix_head.parameters()) if mixing else [])
    opt = torch.optim.Adam(train, lr=fit.colour_lr, fused=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, fit.colour_iterations, eta_min=fit.colour_lr * 0.05)
    gen = torch.Generator().manual_seed(fit.seed + 1)
    bg = torch.as_tensor(background, dtype=points.dtype)
    mse = float("nan")
    for step in range(1, fit.colour_iterations + 1):
        idx = torch.randint(0, m, (min(fit.colour_batch, m),), generator=gen)
        at = points[idx]
        shift = None
        if fit.colour_jitter > 0:  # along the ray, as the march's depth varies between views
            shift = fit.colour_jitter * marcher.unit * torch.randn(at.shape[0], 1, generator=gen)
            at = at + shift * dirs[idx]
        _, c = colour.query(at, dirs[idx])
        rows = torch.nonzero(b_pos[idx] >= 0).reshape(-1)
        if rows.shape[0]:  # the blended rays of the batch: their two side colours too
            bi = b_pos[idx[rows]]
            side_at = sides[bi]
            d_rows = dirs[idx[rows]]
            if shift is not None:
                side_at = side_at + (shift[rows] * d_rows).unsqueeze(1)
            nb = rows.shape[0]
            _, cs = colour.query(side_at.reshape(2 * nb, 3), d_rows.unsqueeze(1).expand(nb, 2, 3).reshape(2 * nb, 3))
            cs = cs.reshape(nb, 2, 3)
            w = shares[bi]
            c = c.index_copy(0, rows, w[:, 0:1] * cs[:, 0] + w[:, 1:2] * c[rows] + w[:, 2:3] * cs[:, 1])
        grazing = torch.nonzero(m_pos[idx] >= 0).reshape(-1)
        if grazing.shape[0]:  # the grazing rays of the batch: the colour behind the edge, mixed in
            mi = m_pos[idx[grazing]]
            behind_at = mix_at[mi]
            if shift is not None:
                behind_at = behind_at + shift[grazing] * dirs[idx[grazing]]
            with torch.no_grad():  # a read the copy learns where the rays that end there read it
                _, behind = colour.query(behind_at, dirs[idx[grazing]])
            a = mix_weight(marcher, mix_feats[mi], c[grazing], behind)
            c = c.index_copy(0, grazing, (1.0 - a) * c[grazing] + a * behind)
        op = opacity[idx].unsqueeze(-1)
        loss = torch.mean((op * c + (1.0 - op) * bg - target[idx]) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % (fit.log_every * 4) == 0 or step == fit.colour_iterations:
            mse = loss.item()
            elapsed = time.monotonic() - t_start
            log.info("colour polish %d/%d  mse %.5f  eta %.0fs", step, fit.colour_iterations, mse,
                     elapsed / step * (fit.colour_iterations - step))
    return {"mse": mse}


def save_raymarcher(path: Path, marcher: Raymarcher, stats: dict[str, Any]) -> None:
    atomic_torch_save(
        path,
        {
            "config": marcher.config.to_dict(),
            "scene": marcher.scene.to_dict(),
            "state_dict": marcher.state_dict(),
            "colour_copy": marcher.colour is not None,
            "stats": stats,
        },
    )


def load_raymarcher(path: Path, field: PointField | None = None) -> tuple[Raymarcher, dict[str, Any]]:
    """Read a fitted Raymarcher; a file from another version or a damaged one is a RadianceError.
    A Raymarcher with its own colour copy of the field needs `field` (the run's, as a point field)
    to give that copy its shape."""
    path = Path(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        # A fit from before the window (mix) head had none, and one from before mix_reach read
        # its second colour at the window's back end: it loads as it was fitted.
        config = RaymarcherConfig(**{"window_head": False, "blend_head": False, "mix_head": False, "mix_reach": 0.0,
                                     **ckpt["config"]})
        scene = SceneBox.from_dict(ckpt["scene"])
        r = config.grid
        volume = FeatureVolume(scene, r, torch.zeros(r**3), torch.zeros(r**3), learned=config.learned,
                               clearance=torch.zeros(r**3) if config.bounded else None)
        colour = None
        if ckpt.get("colour_copy"):
            if field is None:
                raise RadianceError(f"{path}: this Raymarcher reads colour from its own copy of the field; "
                                    "load it with the run's field")
            colour = copy.deepcopy(field)
        marcher = Raymarcher(scene, volume, config, colour=colour)
        marcher.load_state_dict(ckpt["state_dict"])
    except FileNotFoundError:
        raise RadianceError(f"{path}: no fitted Raymarcher; run `python -m radiance export RUN` to fit one") from None
    except (pickle.UnpicklingError, RuntimeError, KeyError, TypeError, ValueError, EOFError, AttributeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise RadianceError(f"{path}: not a usable Raymarcher checkpoint ({first}); export again with --refit") from None
    return marcher, dict(ckpt.get("stats", {}))


def fit_config_dict(cfg: FitConfig) -> dict[str, Any]:
    return asdict(cfg)
