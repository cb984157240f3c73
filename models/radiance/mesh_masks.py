"""Carving by the scan's silhouettes: a scan whose frames carry an object mask (ArcScan's
`arcscan.alpha_path`, as the simulated camera writes it) says, in every view, where the object is
not. A grid point that projects outside the object in enough views is outside it, however dense
the field left it (fog floating in the box, a skirt round a thin part).

Pure functions of masks, cameras and a level grid; it never evaluates the field.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from radiance.errors import RadianceError


@dataclass(frozen=True)
class Silhouettes:
    """Views with masks: c2w (N, 3, 4) OpenGL camera-to-world, intrinsics (N, 4) fx, fy, cx, cy
    in pixels of the masks, and per view a float32 (H, W) signed distance in pixels to the
    silhouette's edge (positive outside the object), its edge between pixels."""

    c2w: np.ndarray
    intrinsics: np.ndarray
    outside: list[np.ndarray]
    files: list[str]


def signed_outside(mask: np.ndarray) -> np.ndarray:
    """float32: how many pixels each pixel lies outside the object in a boolean mask (True: the
    object), negative inside; the edge lies halfway between an object pixel and its neighbour."""
    import cv2

    obj = mask.astype(np.uint8)
    out = cv2.distanceTransform(1 - obj, cv2.DIST_L2, 5)  # background: distance to the object
    inside = cv2.distanceTransform(obj, cv2.DIST_L2, 5)  # object: distance to the background
    return np.where(mask, 0.5 - inside, out - 0.5).astype(np.float32)


def load_silhouettes(data: Path | str, views: int) -> Silhouettes | None:
    """`views` of the scan's training frames that carry a mask (evenly spaced through them), or
    None when the scan records no masks. A mask that is named but missing or unreadable is an
    error naming the file."""
    import cv2

    from radiance.mesh_carve import pick_views

    path = Path(data)
    if path.is_dir():
        path = path / "transforms.json"
    if path.suffix != ".json" or not path.is_file():
        return None
    meta = json.loads(path.read_text())
    train = set(meta.get("train_filenames") or [])
    frames = [f for f in meta.get("frames", [])
              if isinstance(f.get("arcscan"), dict) and f["arcscan"].get("alpha_path")
              and not f["arcscan"].get("holdout") and (not train or f.get("file_path") in train)]
    if not frames:
        return None
    frames = [frames[i] for i in pick_views(len(frames), views)]
    c2w, intr, outside, files = [], [], [], []
    for f in frames:
        file = path.parent / f["arcscan"]["alpha_path"]
        mask = cv2.imread(str(file), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise RadianceError(f"{file}: the scan names this mask and it cannot be read")
        k = [float(f.get(key, meta.get(key, math.nan))) for key in ("fl_x", "fl_y", "cx", "cy")]
        if not all(math.isfinite(v) for v in k):
            raise RadianceError(f"{path}: frame {f.get('file_path')!r} has no fl_x, fl_y, cx, cy for its mask")
        c2w.append(np.asarray(f["transform_matrix"], dtype=np.float64)[:3, :4])
        intr.append(k)
        outside.append(signed_outside(mask > 127))
        files.append(str(file))
    return Silhouettes(np.stack(c2w), np.asarray(intr, dtype=np.float64), outside, files)


@torch.no_grad()
def outside_distance(points: Tensor, outside: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray) -> Tensor:
    """float32 (P,): how far (world units, at the point's depth) each point projects outside the
    view's silhouette; -inf where it projects inside it or off the image (no evidence)."""
    h, w = outside.shape
    rot = torch.from_numpy(c2w[:3, :3].astype(np.float32))
    eye = torch.from_numpy(c2w[:3, 3].astype(np.float32))
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    cam = (points - eye) @ rot
    z = -cam[:, 2]
    u = cam[:, 0] / z * fx + cx - 0.5
    v = -cam[:, 1] / z * fy + cy - 0.5
    seen = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    g = torch.stack([u / max(w - 1, 1) * 2 - 1, v / max(h - 1, 1) * 2 - 1], -1).reshape(1, 1, -1, 2)
    px = F.grid_sample(torch.from_numpy(outside)[None, None], g, mode="bilinear", align_corners=True).reshape(-1)
    dist = px * z / fx
    return torch.where(seen & (px > 0), dist, torch.full_like(dist, -math.inf))


def _project(points: Tensor, c2w: np.ndarray, intrinsics: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel coordinates (u, v, pixel centres at integers) and depth of each point in a view."""
    rot = torch.from_numpy(c2w[:3, :3].astype(np.float32))
    eye = torch.from_numpy(c2w[:3, 3].astype(np.float32))
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    cam = (points - eye) @ rot
    z = -cam[:, 2]
    return cam[:, 0] / z * fx + cx - 0.5, -cam[:, 1] / z * fy + cy - 0.5, z


def _sample(outside: np.ndarray, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """The signed distance (pixels) at (u, v), bilinear, and whether (u, v) is on the image."""
    h, w = outside.shape
    seen = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    g = torch.stack([u / max(w - 1, 1) * 2 - 1, v / max(h - 1, 1) * 2 - 1], -1).reshape(1, 1, -1, 2)
    px = F.grid_sample(torch.from_numpy(outside)[None, None], g, mode="bilinear", align_corners=True).reshape(-1)
    return px, seen


@torch.no_grad()
def outside_distance(points: Tensor, outside: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray) -> Tensor:
    """float32 (P,): how far (world units, at the point's depth) each point projects outside the
    view's silhouette; -inf where it projects inside it or off the image (no evidence)."""
    u, v, z = _project(points, c2w, intrinsics)
    px, seen = _sample(outside, u, v)
    dist = px * z / float(intrinsics[0])
    return torch.where(seen & (z > 0) & (px > 0), dist, torch.full_like(dist, -math.inf))


# Blocks of BLOCK^3 grid points are first tested at their centre: a block that projects well
# inside the silhouette (by more than its own radius in pixels, times LIPSCHITZ for the bilinear
# distance and the perspective across the block, plus a pixel) in all but agree - 1 views cannot be carved, and its points are skipped.
BLOCK = 4
LIPSCHITZ = 2.0


@torch.no_grad()
def _skippable(points: Tensor, silhouettes: Silhouettes, radius: float, agree: int) -> Tensor:
    """bool (P,): block centres `points` whose every point within `radius` (world) projects inside
    the silhouettes of all but at most agree - 1 views."""
    doubt = torch.zeros(len(points), dtype=torch.int32)
    for view in range(len(silhouettes.outside)):
        u, v, z = _project(points, silhouettes.c2w[view], silhouettes.intrinsics[view])
        px, seen = _sample(silhouettes.outside[view], u, v)
        h, w = silhouettes.outside[view].shape
        reach = LIPSCHITZ * radius * float(silhouettes.intrinsics[view][0]) / (z - radius).clamp(min=1e-9) + 1.0
        # Wholly off the image is no evidence either way; a block across the camera's plane or the
        # image's edge stays in doubt.
        off = (u < -reach) | (u > w - 1 + reach) | (v < -reach) | (v > h - 1 + reach)
        sure = (z > radius) & ((seen & (px < -reach)) | off)
        doubt += (~sure).to(torch.int32)
    return doubt < agree


@torch.no_grad()
def silhouette_carve(levels: np.ndarray, silhouettes: Silhouettes, origin: np.ndarray, voxel: np.ndarray,
                     candidates: np.ndarray, agree: int = 2, slack: float = 1.0, clip: float = 4.0,
                     chunk: int = 1 << 16, skip_blocks: bool = True) -> int:
    """In place: lower `levels` (positive inside, in voxels) at the candidate points to minus how
    far outside the silhouettes they project, as the `agree`-th furthest view says, less `slack`
    pixels; clipped to -clip. Points inside the silhouettes of all but agree - 1 views keep their
    level. `skip_blocks`: first rule out whole blocks of points well inside (the same result,
    fewer projections). Returns how many points were lowered."""
    nx, ny, nz = levels.shape
    cell = float(voxel.max())
    flat_idx = np.flatnonzero(candidates.reshape(-1))
    if skip_blocks and len(flat_idx):
        ijk = np.stack([flat_idx // (ny * nz), (flat_idx // nz) % ny, flat_idx % nz], 1)
        block = ijk // BLOCK
        keys, inverse = np.unique(block, axis=0, return_inverse=True)
        centres = origin + voxel * (keys * BLOCK + 0.5 * (BLOCK - 1))
        radius = 0.5 * (BLOCK - 1) * float(np.linalg.norm(voxel))
        skip = _skippable(torch.from_numpy(centres.astype(np.float32)), silhouettes, radius, agree).numpy()
        flat_idx = flat_idx[~skip[inverse.reshape(-1)]]
    idx = torch.from_numpy(flat_idx)
    ijk = torch.stack([idx // (ny * nz), (idx // nz) % ny, idx % nz], 1).float()
    pts_all = torch.from_numpy(origin.astype(np.float32)) + torch.from_numpy(voxel.astype(np.float32)) * ijk
    # The `agree` largest distances so far, descending.
    best = torch.full((agree, len(idx)), -math.inf)
    for view in range(len(silhouettes.outside)):
        fx = float(silhouettes.intrinsics[view][0])
        for s in range(0, len(idx), chunk):
            pts = pts_all[s:s + chunk]
            part = outside_distance(pts, silhouettes.outside[view], silhouettes.c2w[view], silhouettes.intrinsics[view])
            z = -((pts - torch.from_numpy(silhouettes.c2w[view][:3, 3].astype(np.float32)))
                  @ torch.from_numpy(silhouettes.c2w[view][:3, :3].astype(np.float32)))[:, 2]
            part = part - slack * z / fx
            rows = best[:, s:s + chunk]
            for r in range(agree):
                high = torch.maximum(rows[r], part)
                part = torch.minimum(rows[r], part)
                rows[r] = high
            best[:, s:s + chunk] = rows
    got = best[-1].numpy()
    out = got > 0
    flat = levels.reshape(-1)
    where = idx.numpy()[out]
    flat[where] = np.minimum(flat[where], -np.minimum(got[out] / cell, clip)).astype(flat.dtype)
    return int(out.sum())
