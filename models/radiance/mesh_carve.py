"""Space carving from the training cameras: where each training ray's light is half absorbed (its
rendered median depth, marched through the mesh's density grid), and everything in front of it
is outside the object. The surface comes out where rendering puts it.

Pure functions of a density grid and cameras; it never evaluates the field or reads a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

# Depths of neighbouring pixels more than this many voxels apart lie across an edge: a voxel that
# projects between them takes the nearer one (carves less), never a blend that would carve into
# the nearer surface's object.
EDGE_VOXELS = 4.0


@dataclass(frozen=True)
class Cameras:
    """Pinhole cameras as a dataset holds them: c2w (N, 3, 4) OpenGL camera-to-world (looking
    down -z, y up), intrinsics (N, 4) fx, fy, cx, cy in pixels of a width x height image."""

    c2w: np.ndarray
    intrinsics: np.ndarray
    width: int
    height: int

    def scaled(self, scale: float) -> "Cameras":
        """The same cameras with images `scale` times as wide (intrinsics scaled with them)."""
        w, h = max(1, round(self.width * scale)), max(1, round(self.height * scale))
        k = self.intrinsics.astype(np.float64) * np.array([w / self.width, h / self.height] * 2)
        return Cameras(self.c2w, k.astype(np.float32), w, h)


def _grid_tensor(log_sigma: np.ndarray) -> Tensor:
    """(1, 1, nx, ny, nz) for grid_sample: the array itself, not a copy (a transposed copy of a
    512^3 grid is half a gigabyte, made again for every view). grid_sample's coordinates index
    (W, H, D), so points go to it as (z, y, x)."""
    return torch.from_numpy(np.ascontiguousarray(log_sigma))[None, None]


def median_depths(log_sigma: np.ndarray, origin: np.ndarray, voxel: np.ndarray, cameras: Cameras, view: int,
                  hidden: float, step: float = 0.5, rays_per_chunk: int = 4096, segment: int = 48) -> np.ndarray:
    """float32 (height, width): how far along each pixel's ray of camera `view` its optical depth
    through the grid (trilinear in log density) first reaches `hidden` (ln 2: half the light);
    inf where it never does inside the grid. Marched in steps of `step` voxels, in segments so
    rays stop once they are done."""
    return depth_maps(log_sigma, origin, voxel, cameras, view, (hidden,), step, rays_per_chunk, segment)[0]


@torch.no_grad()
def depth_maps(log_sigma: np.ndarray, origin: np.ndarray, voxel: np.ndarray, cameras: Cameras, view: int,
               levels: tuple[float, ...], step: float = 0.5, rays_per_chunk: int = 4096,
               segment: int = 48) -> np.ndarray:
    """float32 (len(levels), height, width): median_depths for several optical depths in one march
    (each ray runs until it has met the largest)."""
    from radiance.data.rays import pixel_rays

    h, w = cameras.height, cameras.width
    py, px = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    n = h * w
    o, d = pixel_rays(torch.from_numpy(cameras.c2w[view]).double().expand(n, 3, 4),
                      torch.from_numpy(cameras.intrinsics[view]).double().expand(n, 4), px.reshape(-1), py.reshape(-1))
    shape = np.array(log_sigma.shape, dtype=np.float64)
    lo = torch.from_numpy(origin.astype(np.float64))
    hi = torch.from_numpy((origin + voxel * (shape - 1)).astype(np.float64))
    # Slab test against the grid's box.
    inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t_a, t_b = (lo - o) * inv, (hi - o) * inv
    t0 = torch.minimum(t_a, t_b).amax(1).clamp(min=0.0)
    t1 = torch.maximum(t_a, t_b).amin(1)
    if not levels or not all(math.isfinite(x) and x > 0 for x in levels):
        raise ValueError(f"optical depths must be positive, got {levels!r}")
    out = torch.full((len(levels), n), math.inf, dtype=torch.float64)
    hits = torch.nonzero(t1 > t0).squeeze(1)
    if len(hits) == 0:
        return out.reshape(len(levels), h, w).float().numpy()
    deepest = max(levels)
    grid = _grid_tensor(log_sigma)
    dt = step * float(voxel.min())
    scale = torch.from_numpy(2.0 / (voxel * (shape - 1)))  # world -> [-1, 1] per axis
    offsets = (torch.arange(segment, dtype=torch.float64) + 0.5) * dt
    for c0 in range(0, len(hits), rays_per_chunk):
        idx = hits[c0:c0 + rays_per_chunk]
        ro, rd, start, stop = o[idx], d[idx], t0[idx], t1[idx]
        od = torch.zeros(len(idx), dtype=torch.float64)
        live = torch.arange(len(idx))
        base = start.clone()
        while len(live):
            t = base[live, None] + offsets[None, :]  # (L, S) sample midpoints
            p = ro[live, None, :] + t[..., None] * rd[live, None, :]
            g = ((p - lo) * scale - 1.0).flip(-1).float().reshape(1, 1, 1, -1, 3)  # (z, y, x): _grid_tensor
            sig = torch.exp(F.grid_sample(grid, g, mode="bilinear", padding_mode="border", align_corners=True))
            sig = sig.reshape(len(live), segment).double()
            sig = torch.where(t < stop[live, None], sig, torch.zeros_like(sig))
            cum = od[live, None] + torch.cumsum(sig * dt, 1)
            for li, hidden in enumerate(levels):
                # Rays that meet this optical depth within this segment (not before it).
                rows = torch.nonzero((cum[:, -1] >= hidden) & (od[live] < hidden)).squeeze(1)
                if len(rows) == 0:
                    continue
                first = torch.argmax((cum[rows] >= hidden).to(torch.int8), 1)
                before = torch.where(first > 0, cum[rows, (first - 1).clamp(min=0)], od[live[rows]])
                after = cum[rows, first]
                # Linear within the sample's own interval, which starts half a step before its midpoint.
                frac = (hidden - before) / (after - before).clamp(min=1e-30)
                out[li, idx[live[rows]]] = t[rows, first] - 0.5 * dt + frac * dt
            done = cum[:, -1] >= deepest
            od[live] = cum[:, -1]
            base[live] = base[live] + segment * dt
            keep = ~done & (base[live] < stop[live])
            live = live[keep]
    return out.reshape(len(levels), h, w).float().numpy()


@torch.no_grad()
def carve_distance(points: Tensor, depths: Tensor, c2w: np.ndarray, intrinsics: np.ndarray,
                   edge: float) -> Tensor:
    """float32 (P,): for each point (P, 3), how far behind the camera's median-depth surface it
    lies along the camera's ray (negative: in front of it, so outside); +inf where the camera does
    not see the point (outside its image). `depths` (H, W) from median_depths; `edge`:
    neighbouring depths further apart than this are not blended (the nearer one counts)."""
    h, w = depths.shape
    rot = torch.from_numpy(c2w[:3, :3].astype(np.float32))
    eye = torch.from_numpy(c2w[:3, 3].astype(np.float32))
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    rel = points - eye
    cam = rel @ rot  # camera coordinates (x right, y up, looking down -z)
    z = cam[:, 2].neg_()
    u = (cam[:, 0] / z).mul_(fx).add_(cx - 0.5)
    v = (cam[:, 1] / z).mul_(-fy).add_(cy - 0.5)
    out = torch.full((len(points),), math.inf, dtype=torch.float32)
    seen = torch.nonzero((z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)).squeeze(1)
    if len(seen) == 0:
        return out
    u, v = u[seen], v[seen]
    i0 = u.long().clamp_(max=max(w - 2, 0))
    j0 = v.long().clamp_(max=max(h - 2, 0))
    fu, fv = (u - i0).clamp_(0, 1), (v - j0).clamp_(0, 1)
    flat = depths.reshape(-1)
    k = j0 * w + i0
    step_u, step_w = (1 if w > 1 else 0), (w if h > 1 else 0)
    d00, d10 = flat[k], flat[k + step_u]
    d01, d11 = flat[k + step_w], flat[k + step_w + step_u]
    near = torch.minimum(torch.minimum(d00, d10), torch.minimum(d01, d11))
    far = torch.maximum(torch.maximum(d00, d10), torch.maximum(d01, d11))
    top = d00 + fu * (d10 - d00)
    bottom = d01 + fu * (d11 - d01)
    blend = top + fv * (bottom - top)
    surface = torch.where(far - near <= edge, blend, near)  # inf - x is inf: never blended
    out[seen] = torch.linalg.norm(rel[seen], dim=1) - surface
    return out


def pick_views(count: int, views: int) -> np.ndarray:
    """`views` of `count` cameras, evenly spaced through their order (all when views >= count)."""
    if views >= count:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, views).round().astype(np.int64))


@torch.no_grad()
def carve(levels: np.ndarray, depths: list[np.ndarray], cameras: Cameras, origin: np.ndarray, voxel: np.ndarray,
          candidates: np.ndarray, agree: int = 1, clip: float = 4.0, chunk: int = 1 << 16) -> int:
    """In place: lower `levels` at the candidate points (bool, same shape) to the carve level, in
    voxels, positive inside: how far the point lies behind the median-depth surface of the
    `agree`-th nearest camera (depths[c] from median_depths for cameras c), clipped to +-clip.
    A point no camera sees keeps its level. Returns how many points were tested."""
    nx, ny, nz = levels.shape
    cell = float(voxel.max())
    # int32 flat indices and positions where the grid allows (514^3 is ~2^27 points): at 512^3
    # there are tens of millions of candidates, and each 8-byte array of them is ~150 MB.
    small = torch.int32 if levels.size < 2**31 else torch.int64
    idx = torch.from_numpy(np.flatnonzero(candidates.reshape(-1))).to(small)
    origin_t = torch.from_numpy(origin.astype(np.float32))
    voxel_t = torch.from_numpy(voxel.astype(np.float32))

    def points(sel: Tensor) -> Tensor:
        flat = idx[sel]
        ijk = torch.stack([flat // (ny * nz), (flat // nz) % ny, flat % nz], 1)
        return origin_t + voxel_t * ijk.float()

    # The `agree` smallest distances so far, ascending: a point is carved only as far as the
    # agree-th camera says, so one camera that sees through a gap in the field's fog does not
    # drill a tunnel on its own.
    best = torch.full((agree, len(idx)), math.inf, dtype=torch.float32)
    # Carving only lowers a level: a point carved past -clip is done, and later views skip it.
    live = torch.arange(len(idx), dtype=small)
    floor = -clip * cell
    for view, depth in enumerate(depths):
        d = torch.from_numpy(depth)
        for s in range(0, len(live), chunk):
            sel = live[s:s + chunk]
            part = carve_distance(points(sel), d, cameras.c2w[view], cameras.intrinsics[view], EDGE_VOXELS * cell)
            rows = best[:, sel]
            for r in range(agree):
                low = torch.minimum(rows[r], part)
                part = torch.maximum(rows[r], part)
                rows[r] = low
            best[:, sel] = rows
        live = live[best[-1, live] > floor]
    del live
    flat = levels.reshape(-1)
    got = best[-1].numpy()  # in place from here: best is done with
    got /= cell
    np.clip(got, -clip, clip, out=got)
    where = idx.numpy()
    np.minimum(flat[where], got, out=got)  # inf (unseen) is clipped to +clip: no change
    flat[where] = got
    return int(len(where))
