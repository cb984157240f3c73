"""Flat tops: the horizontal faces of a scanned part, put back in one plane each.

The fast field's top faces are wavy: on the demo gear (trained at 160x120, 2 mm per pixel) the
top face's vertices spread over 23.5-25.8 mm around the true 24.0, crests 1-1.5 mm high and a few
millimetres wide that the photos cannot tell from a flat face (README, Meshes). The bounding box
takes the highest crest. A horizontal face large enough to find in the mesh (a plate, a seat, a
gear's face) is taken for a plane: its vertices, and those of the crests' flanks and the rounded
rim round it, are moved in z onto one height, where the training cameras that see the face most
head-on render it (view_offsets), or the face's own median height without cameras.

Pure functions of a mesh (and depth maps); it never evaluates the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from radiance.errors import RadianceError


@dataclass(frozen=True)
class Plane:
    """One flattened face: its height (world units), surface area, how many vertices moved and
    how far the highest of them was above the plane before."""

    height: float
    area: float
    vertices: int
    spread: float
    highest: float


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,): each triangle's area."""
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """float64 (V,): a third of the area of every triangle each vertex is a corner of."""
    area = face_areas(vertices, faces)
    out = np.zeros(len(vertices))
    np.add.at(out, faces.reshape(-1), np.repeat(area / 3.0, 3))
    return out


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order][min(len(order) - 1, int(np.searchsorted(cum, 0.5 * cum[-1])))])


def _footprint(xy: np.ndarray, cell: float):
    """inside(points (P, 2)) -> bool: whether each point lies over the region these points cover,
    rasterised at `cell`, holes filled (a lump's foot, a gear's bore)."""
    from scipy import ndimage

    lo = xy.min(0) - 2 * cell
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    img = np.zeros(tuple(ij.max(0) + 3), bool)
    img[ij[:, 0], ij[:, 1]] = True
    img = ndimage.binary_fill_holes(ndimage.binary_dilation(img))

    def inside(points: np.ndarray) -> np.ndarray:
        k = np.floor((points - lo) / cell).astype(np.int64)
        ok = np.all((k >= 0) & (k < np.array(img.shape)), axis=1)
        out = np.zeros(len(points), bool)
        out[ok] = img[k[ok, 0], k[ok, 1]]
        return out

    return inside


def _curvature_drop(points: np.ndarray, weights: np.ndarray) -> float:
    """How far a patch's heights fall across it by its own trend: the range over the patch of
    the weighted least-squares fit z = a + b x + c y + d (x^2 + y^2). Waves on a flat face leave
    the fit level (near 0); a dome, a bowl's floor or a sloped face do not."""
    xy = points[:, :2] - np.average(points[:, :2], axis=0, weights=weights)
    a = np.column_stack([np.ones(len(xy)), xy, (xy * xy).sum(1)])
    sw = np.sqrt(weights)
    coef, *_ = np.linalg.lstsq(a * sw[:, None], points[:, 2] * sw, rcond=None)
    trend = a[:, 1:] @ coef[1:]
    return float(trend.max() - trend.min())


def _adjacency(n: int, faces: np.ndarray):
    from scipy.sparse import coo_matrix

    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    a = coo_matrix((np.ones(len(rows), bool), (rows, cols)), shape=(n, n)).tocsr()
    return (a + a.T).tocsr()


@torch.no_grad()
def view_offsets(vertices: np.ndarray, normals: np.ndarray, surface: list[np.ndarray], visible: list[np.ndarray],
                 cameras, cell: float, min_cos: float = 0.5, chunk: int = 1 << 16) -> tuple[np.ndarray, np.ndarray]:
    """(offset (V,), views (V,)): how far along its normal (world units, negative: inward) each
    vertex would move to where the training cameras render the surface, and how many views say
    so. surface[c] / visible[c] are camera c's depth maps (radiance.mesh_carve.depth_maps) at the
    optical depth taken for the surface and at the carving's; a view counts for a vertex when the
    vertex lies within 2 cells of its visible depth (nothing in front of it) and the view looks at
    it within acos(min_cos) of head-on. The offset is the median over those views, weighted by
    cos^2 (views that see the face aslant put it outside); 0 where no view counts."""
    from radiance.mesh_carve import EDGE_VOXELS, carve_distance

    if not 0 < min_cos < 1:
        raise RadianceError(f"min_cos must be in (0, 1), got {min_cos}")
    if len(surface) != len(visible) or len(surface) != len(cameras.c2w):
        raise RadianceError(f"{len(cameras.c2w)} cameras need as many surface and visible depth maps, got "
                            f"{len(surface)} and {len(visible)}")
    offset = np.zeros(len(vertices))
    count = np.zeros(len(vertices), dtype=np.int64)
    for s in range(0, len(vertices), chunk):
        v = vertices[s:s + chunk]
        n = normals[s:s + chunk]
        pts = torch.from_numpy(v).float()
        moves, weights = [], []
        for c in range(len(surface)):
            c2w, k = cameras.c2w[c], cameras.intrinsics[c]
            behind = carve_distance(pts, torch.from_numpy(surface[c]), c2w, k, EDGE_VOXELS * cell).numpy()
            seen = carve_distance(pts, torch.from_numpy(visible[c]), c2w, k, EDGE_VOXELS * cell).numpy()
            ray = v - c2w[:3, 3]
            ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-30)
            cos = -(ray * n).sum(1)
            ok = np.isfinite(behind) & np.isfinite(seen) & (np.abs(seen) < 2 * cell) & (cos > min_cos)
            # The rendered surface lies -behind along the ray; along the normal that is behind * cos.
            moves.append(np.where(ok, behind * cos, np.inf))
            weights.append(np.where(ok, cos * cos, 0.0))
        m, w = np.array(moves), np.array(weights)
        order = np.argsort(m, axis=0)
        m, w = np.take_along_axis(m, order, 0), np.take_along_axis(w, order, 0)
        cum = np.cumsum(w, 0)
        total = cum[-1]
        pick = np.argmax(cum >= 0.5 * total[None], axis=0)
        med = np.take_along_axis(m, pick[None], 0)[0]
        offset[s:s + chunk] = np.where(total > 0, med, 0.0)
        count[s:s + chunk] = (w > 0).sum(0)
    return offset, count


def flatten_tops(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, band: float,
                 min_area: float = 0.01, heights: np.ndarray | None = None, tilt_deg: float = 20.0,
                 max_spread: float | None = None, max_planes: int = 8) -> tuple[np.ndarray, list[Plane]]:
    """(vertices with every flat top moved onto its plane, the planes).

    A flat top: a connected patch of vertices facing up (normal within tilt_deg of +z) within
    `band` (world units) of one height, with at least `min_area` of the mesh's surface area, whose
    heights' trend across it (a tilt and a curvature, least squares) falls by less than
    max_spread (default band / 4): a dome, a bowl's floor or a sloped face is not one. Its
    plane's height is the area-weighted median of `heights` (per vertex, where the surface is in
    z: view_offsets' estimate; default the vertices' own z).

    Onto the plane go the patch's vertices below it, and every vertex above it by less than
    `band` joined to the patch through such vertices: the crests and their flanks, the rim's
    rounding, the top of the walls round the face where the plane is lower than the mesh's face.
    A wall that rises from the face (a post on a plate: its normal faces back over the patch) and
    everything below the plane stay."""
    from scipy.sparse.csgraph import connected_components

    if not (math.isfinite(band) and band > 0):
        raise RadianceError(f"the flat-top band must be a positive distance, got {band}")
    if not 0 < min_area <= 1:
        raise RadianceError(f"the flat-top minimum area must be a fraction in (0, 1], got {min_area}")
    if not 0 < tilt_deg < 90:
        raise RadianceError(f"the flat-top tilt must be in (0, 90) degrees, got {tilt_deg}")
    spread_max = 0.25 * band if max_spread is None else max_spread
    z = vertices[:, 2]
    h_est = z if heights is None else heights
    area = vertex_areas(vertices, faces)
    total = float(area.sum())
    up = normals[:, 2] > math.cos(math.radians(tilt_deg))
    adj = _adjacency(len(vertices), faces)
    left = up.copy()
    out = vertices.copy()
    planes: list[Plane] = []
    step = band / 8
    for _ in range(4 * max_planes):
        if len(planes) >= max_planes or not left.any():
            break
        zs = z[left]
        bins = np.arange(zs.min() - band, zs.max() + band + step, step)
        hist, edges = np.histogram(zs, bins=bins, weights=area[left])
        window = np.convolve(hist, np.ones(9), "same")  # band wide
        k = int(window.argmax())
        if window[k] < min_area * total:
            break
        z0 = 0.5 * (edges[k] + edges[k + 1])
        near = left & (np.abs(z - z0) < band)
        left &= ~near
        idx = np.flatnonzero(near)
        count, label = connected_components(adj[idx][:, idx], directed=False)
        patch_area = np.bincount(label, weights=area[idx], minlength=count)
        for p in np.flatnonzero(patch_area >= min_area * total):
            mine = idx[label == p]
            q1, q3 = (np.percentile(z[mine], q) for q in (25, 75))
            if _curvature_drop(vertices[mine], area[mine]) > spread_max:
                continue  # a dome, a bowl's floor or a slope: not a plane however wavy
            height = _weighted_median(h_est[mine], area[mine])
            # Above the plane within the band and joined to the patch through such vertices: the
            # crests and their flanks, and the rim's rounding and the top of the walls where the
            # plane is lower than the mesh's face. A wall that rises from the face (a post on a
            # plate) faces back over it and stays.
            sub = np.flatnonzero((z > height) & (z < height + band))
            _, sub_label = connected_components(adj[sub][:, sub], directed=False)
            pos = np.full(len(vertices), -1)
            pos[sub] = np.arange(len(sub))
            linked = np.unique(sub_label[pos[mine][pos[mine] >= 0]])
            near_patch = np.zeros(len(vertices), bool)
            near_patch[mine] = True
            near_patch |= (adj @ near_patch.astype(np.int8)) > 0
            inside = _footprint(vertices[mine, :2], 0.25 * band)
            # Islands above the plane over the face (a lump whose foot lies below the plane) go too.
            outside = ~inside(vertices[sub, :2])
            island = np.bincount(sub_label, weights=outside.astype(float), minlength=len(sub) and int(sub_label.max()) + 1) == 0
            seeds = np.unique(np.concatenate([linked, sub_label[pos[near_patch & (pos >= 0)]], np.flatnonzero(island)]))
            flank = np.zeros(len(vertices), bool)
            flank[sub[np.isin(sub_label, seeds)]] = True
            steep = flank & (normals[:, 2] <= 0.5)
            if steep.any():
                nxy = normals[steep, :2]
                probe = vertices[steep, :2] + 0.5 * band * nxy / np.maximum(np.linalg.norm(nxy, axis=1, keepdims=True), 1e-12)
                over = inside(probe)
                # Rising: surface stands above the band within a band's width of it. A lump that
                # stays within the band goes down whole.
                tall = vertices[z >= height + band, :2]
                if len(tall) and over.any():
                    from scipy.spatial import cKDTree

                    near_tall = np.isfinite(cKDTree(tall).query(vertices[steep, :2][over], distance_upper_bound=band)[0])
                    over[np.flatnonzero(over)[~near_tall]] = False
                else:
                    over[:] = False
                flank[np.flatnonzero(steep)[over]] = False
            low = np.zeros(len(vertices), bool)
            low[mine] = True
            low &= z < height
            moved = flank | low
            planes.append(Plane(height=height, area=float(patch_area[p]), vertices=int(moved.sum()),
                                spread=float(q3 - q1), highest=float(z[flank].max() - height) if flank.any() else 0.0))
            out[moved, 2] = height
            _keep_apart(out, moved, 1e-4 * band)
            if len(planes) >= max_planes:
                break
    return out, planes


def _keep_apart(vertices: np.ndarray, moved: np.ndarray, step: float) -> None:
    """In place: a moved vertex that landed within `step` of another vertex (a wall's column of
    them brought down onto the plane) goes 2 * step lower, until none is that close, so that a
    format without shared vertices (STL, single precision), whose reader merges equal positions,
    reads the same closed surface back."""
    from scipy.spatial import cKDTree

    for _ in range(8):
        idx = np.flatnonzero(moved)
        if len(idx) == 0:
            return
        near = cKDTree(vertices).query_ball_point(vertices[idx], r=step)
        # Of each close pair the moved vertex with the higher index goes down.
        crowded = [i for i, others in zip(idx, near) if any(j != i and (j < i or not moved[j]) for j in others)]
        if not crowded:
            return
        vertices[crowded, 2] -= 2 * step
