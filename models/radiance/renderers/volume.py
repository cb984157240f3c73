"""Volume rendering shared by every field: alpha compositing, transmittance, accumulation, depth.

Works on dense samples (R, S) and on packed samples (flat, sorted by ray) as nerfacc does; it must
never sample points or call a field itself, so any sampler can feed it.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Summing optical depth over ~1e6 packed samples in float32 drifts; float64 keeps every ray's
# prefix exact enough at a negligible cost next to the field's MLP.
_CUMSUM_DTYPE = torch.float64


def _as_background(background: Tensor | float | None, n_rays: int, like: Tensor) -> Tensor:
    if background is None:
        return torch.zeros(n_rays, 3, dtype=like.dtype, device=like.device)
    bg = torch.as_tensor(background, dtype=like.dtype, device=like.device)
    if bg.ndim == 0:
        bg = bg.expand(3)
    return bg.expand(n_rays, 3)


def weights_dense(sigmas: Tensor, t_starts: Tensor, t_ends: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Compositing weights for dense samples.

    sigmas, t_starts, t_ends: (R, S). Returns (weights, transmittance, alphas), each (R, S), where
    transmittance is the light that reaches the start of each interval (exclusive product).
    """
    sigma_delta = sigmas * (t_ends - t_starts)
    alphas = 1.0 - torch.exp(-sigma_delta)
    inclusive = torch.cumsum(sigma_delta.to(_CUMSUM_DTYPE), dim=-1)
    exclusive = (inclusive - sigma_delta.to(_CUMSUM_DTYPE)).to(sigmas.dtype)
    transmittance = torch.exp(-exclusive)
    return transmittance * alphas, transmittance, alphas


def _exclusive_sum_per_ray(values: Tensor, ray_indices: Tensor, n_rays: int) -> Tensor:
    """For each packed sample, the sum of `values` over the earlier samples of its own ray."""
    v64 = values.to(_CUMSUM_DTYPE)
    exclusive_global = torch.cumsum(v64, 0) - v64
    counts = torch.bincount(ray_indices, minlength=n_rays)
    starts = torch.cumsum(counts, 0) - counts
    return exclusive_global - exclusive_global[starts[ray_indices]]


def weights_packed(
    sigmas: Tensor, t_starts: Tensor, t_ends: Tensor, ray_indices: Tensor, n_rays: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Compositing weights for packed samples.

    All inputs are flat (N,); `ray_indices` (int64) says which ray each sample belongs to and must
    be sorted (samples of one ray contiguous, in increasing t), as nerfacc's samplers emit them.
    Returns (weights, transmittance, alphas), each (N,).
    """
    if sigmas.numel() == 0:
        empty = sigmas.new_zeros(0)
        return empty, empty, empty
    sigma_delta = sigmas * (t_ends - t_starts)
    alphas = 1.0 - torch.exp(-sigma_delta)
    exclusive = _exclusive_sum_per_ray(sigma_delta, ray_indices, n_rays)
    transmittance = torch.exp(-exclusive.to(sigmas.dtype))
    return transmittance * alphas, transmittance, alphas


def depth_at_opacity_packed(
    weights: Tensor, t_starts: Tensor, t_ends: Tensor, ray_indices: Tensor, n_rays: int, level: Tensor,
    default: Tensor,
) -> Tensor:
    """Per ray, the distance at which its accumulated opacity first reaches `level` (N_rays,),
    interpolated within the sample that crosses it; `default` (N_rays,) where it never does.

    A level of half the ray's opacity gives the median depth; a small absolute level, where the
    ray first meets matter. Unlike the expected depth, either lies on a surface the ray renders,
    never in the empty space between two (a thin part in front of a wall, a cup's rim and floor).
    """
    return depths_at_opacities_packed(weights, t_starts, t_ends, ray_indices, n_rays, (level,), default)[0]


def depths_at_opacities_packed(
    weights: Tensor, t_starts: Tensor, t_ends: Tensor, ray_indices: Tensor, n_rays: int,
    levels: tuple[Tensor, ...], default: Tensor,
) -> list[Tensor]:
    """depth_at_opacity_packed at several levels (each (N_rays,)) with one accumulation of the
    weights, which is most of the cost on a million rays."""
    if weights.numel() == 0:
        return [default.clone() for _ in levels]
    before = _exclusive_sum_per_ray(weights, ray_indices, n_rays).to(weights.dtype)
    after = before + weights
    safe = weights.clamp(min=1e-12)
    span = t_ends - t_starts
    out = []
    for level in levels:
        target = level[ray_indices]
        crossing = (before < target) & (after >= target)
        frac = ((target - before) / safe).clamp(0.0, 1.0)
        depth = default.clone()
        # At most one sample per ray crosses its level (the accumulation only grows).
        depth[ray_indices[crossing]] = (t_starts + frac * span)[crossing]
        out.append(depth)
    return out


def distortion_packed(
    weights: Tensor, t_starts: Tensor, t_ends: Tensor, ray_indices: Tensor, n_rays: int
) -> Tensor:
    """Mip-NeRF 360's distortion loss per ray (n_rays,), for packed samples sorted by ray:
    sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 (t_end_i - t_start_i), m the interval midpoints.
    It is small when each ray's weight sits in one short stretch, i.e. when the field is a surface.
    O(N) with per-ray prefix sums: the pair term is 2 sum_i w_i (m_i W_<i - (wm)_<i)."""
    if weights.numel() == 0:
        return weights.new_zeros(n_rays)
    mid = 0.5 * (t_starts + t_ends)
    w_before = _exclusive_sum_per_ray(weights, ray_indices, n_rays).to(weights.dtype)
    wm_before = _exclusive_sum_per_ray(weights * mid, ray_indices, n_rays).to(weights.dtype)
    per_sample = 2.0 * weights * (mid * w_before - wm_before) + weights**2 * (t_ends - t_starts) / 3.0
    return weights.new_zeros(n_rays).index_add(0, ray_indices, per_sample)


@torch.no_grad()
def visibility_packed(
    alphas: Tensor, ray_indices: Tensor, n_rays: int, early_stop_eps: float = 1e-4, alpha_thre: float = 0.0
) -> Tensor:
    """Mask of packed samples worth evaluating with gradients (early ray termination).

    A sample is dropped when the light reaching it is below `early_stop_eps` or its own alpha is
    below `alpha_thre`. Use it on alphas from a cheap no-grad pass, then re-run the kept samples.
    """
    if alphas.numel() == 0:
        return torch.zeros(0, dtype=torch.bool, device=alphas.device)
    sigma_delta = -torch.log1p(-alphas.clamp(max=1.0 - 1e-7))
    transmittance = torch.exp(-_exclusive_sum_per_ray(sigma_delta, ray_indices, n_rays))
    mask = transmittance >= early_stop_eps
    if alpha_thre > 0.0:
        mask &= alphas >= alpha_thre
    return mask


def composite_dense(
    rgbs: Tensor,
    sigmas: Tensor,
    t_starts: Tensor,
    t_ends: Tensor,
    background: Tensor | float | None = None,
) -> dict[str, Tensor]:
    """Render dense samples: rgbs (R, S, 3), sigmas/t_starts/t_ends (R, S).

    Returns rgb (R, 3) composited over `background` ((3,), (R, 3), a float or None = black),
    opacity (R,), depth (R,) = expected distance of the visible surface (normalised by opacity and
    clamped to the ray's sampled range), and weights (R, S).
    """
    weights, _, _ = weights_dense(sigmas, t_starts, t_ends)
    opacity = weights.sum(-1)
    rgb = (weights.unsqueeze(-1) * rgbs).sum(-2)
    rgb = rgb + (1.0 - opacity).unsqueeze(-1) * _as_background(background, rgb.shape[0], rgb)
    t_mid = 0.5 * (t_starts + t_ends)
    depth = (weights * t_mid).sum(-1) / (opacity + 1e-10)
    if t_mid.shape[-1]:  # each ray's own sampled range; no branch on the ray count, which may be 0
        depth = torch.minimum(torch.maximum(depth, t_starts[..., 0]), t_ends[..., -1])
    return {"rgb": rgb, "opacity": opacity, "depth": depth, "weights": weights}


def composite_packed(
    rgbs: Tensor,
    sigmas: Tensor,
    t_starts: Tensor,
    t_ends: Tensor,
    ray_indices: Tensor,
    n_rays: int,
    background: Tensor | float | None = None,
) -> dict[str, Tensor]:
    """Render packed samples: rgbs (N, 3), sigmas/t_starts/t_ends/ray_indices (N,), sorted by ray.

    Same outputs and conventions as `composite_dense`; rays with no samples get the background,
    opacity 0 and depth 0. `weights` is (N,).
    """
    weights, _, _ = weights_packed(sigmas, t_starts, t_ends, ray_indices, n_rays)
    dtype = rgbs.dtype
    opacity = torch.zeros(n_rays, dtype=dtype, device=rgbs.device).index_add(0, ray_indices, weights)
    rgb = torch.zeros(n_rays, 3, dtype=dtype, device=rgbs.device).index_add(
        0, ray_indices, weights.unsqueeze(-1) * rgbs
    )
    rgb = rgb + (1.0 - opacity).unsqueeze(-1) * _as_background(background, n_rays, rgb)
    t_mid = 0.5 * (t_starts + t_ends)
    depth_sum = torch.zeros(n_rays, dtype=dtype, device=rgbs.device).index_add(0, ray_indices, weights * t_mid)
    depth = depth_sum / (opacity + 1e-10)
    if t_mid.numel():
        depth = torch.clamp(depth, t_starts.min(), t_ends.max())
        depth = torch.where(opacity > 0, depth, torch.zeros_like(depth))
    return {"rgb": rgb, "opacity": opacity, "depth": depth, "weights": weights}
