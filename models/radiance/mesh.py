"""The scanned object as a triangle mesh: density on a grid through a trained field, carved where
the training cameras see through it (radiance.mesh_carve), marching cubes, the pieces large enough
to be the object's (keep_pieces), vertex colours from the field, written as STL/PLY (mm) or glTF
(m).

Reads a run and its dataset's recorded object box; it must never train or change the run, and it
never imports hostd (the turntable is known only through the box the dataset records).
"""

from __future__ import annotations

import json
import logging
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from torch import Tensor

from radiance.atomic import atomic_write_bytes
from radiance.errors import RadianceError
from radiance.mesh_flat import face_areas

log = logging.getLogger(__name__)

FORMATS = {".stl": "stl", ".ply": "ply", ".glb": "glb"}
# STL and PLY carry no unit; CAD tools and slicers read them as millimetres. glTF is metres by its
# specification, so a .glb keeps the dataset's world units.
UNIT_SCALE = {"stl": 1000.0, "ply": 1000.0, "glb": 1.0}
UNIT_NAME = {"stl": "mm", "ply": "mm", "glb": "m"}

# The level set is taken on log density: the fast field's density is exp() of an MLP output, so
# the logarithm is what varies smoothly between grid points and what marching cubes interpolates
# linearly. Carved (empty) space gets this floor rather than -inf.
_LOG_FLOOR = -30.0


# Optical depth from outside past which a point counts as inside whatever its density (e^-0.3:
# 74 % of the light still arrives). The field is free to leave any density deep inside an opaque
# object (no ray sees it), and its surface is soft: the light is absorbed over a few millimetres
# of density that never reaches a threshold a fog would stay under. Chosen on the demo's field
# (README, Meshes): 0.3 and 0.5 are within 0.03 mm of Chamfer distance, 1.0 is 0.28 mm worse.
DEFAULT_HIDDEN = 0.3

# Surface density, 1 / world unit (metres for a scan). The fast field renders through its
# occupancy grid and leaves low density elsewhere in its box; on the demo's field the density at
# the gear's true surface has a median of 160 / m, ~10 / m 3 mm outside and ~750 / m 3 mm inside
# (README, Meshes). 150 / m gave the lowest Chamfer distance of 100, 150 and 300.
DEFAULT_THRESHOLD = 150.0

# Carving from the training cameras (radiance.mesh_carve): a point is outside where a training ray
# reaches it before an optical depth of DEFAULT_CARVE (e^-0.15: 86 % of its light left), as the
# second camera that sees it furthest says; 32 of the training views. Chosen on the demo's field
# and checked on four other objects' fields (README, Meshes).
DEFAULT_CARVE = 0.15
DEFAULT_CARVE_VIEWS = 32
DEFAULT_CARVE_AGREE = 2

# Training views whose object masks carve (radiance.mesh_masks), where the scan has masks.
DEFAULT_SILHOUETTES = 0

# Pieces kept besides the largest: those with at least this fraction of its surface area.
DEFAULT_MIN_PIECE = 0.02

# Flat tops (radiance.mesh_flat): a horizontal face goes onto one plane, at the height where the
# training cameras that see it most head-on meet this optical depth (e^-0.25: 78 % of the light
# left), within DEFAULT_FLAT_BAND voxels of it, when it has DEFAULT_FLAT_AREA of the surface.
# Chosen on the demo gear's field (README, Meshes).
DEFAULT_FLAT_DEPTH = 0.25
DEFAULT_FLAT_BAND = 4.0
DEFAULT_FLAT_AREA = 0.01


@dataclass(frozen=True)
class MeshOptions:
    """How to extract a mesh.

    resolution: grid points along the longest side of the extraction box (voxels are cubes).
    threshold: density (1 / world unit) of the surface; None = DEFAULT_THRESHOLD.
    box: (min, max) world corners to extract within; None = the dataset's recorded object box
    (its bottom is the turntable's top plane), else the run's scene box.
    margin: how far beyond the recorded object box (world units) the grid reaches, except below
    it, where the turntable is cut.
    carve: optical depth from a training camera short of which a point is outside (None: no
    carving); carve_views: how many training views carve; carve_agree: how many of them must see
    a point as outside.
    silhouettes: how many training views' object masks (when the scan records them) carve away
    what projects outside the object (0 = none); silhouette_agree: in how many of them.
    min_piece: keep every connected piece with at least this fraction of the largest piece's
    surface area (1 = the largest only).
    flat_tops: put each horizontal face on one plane (radiance.mesh_flat) at the height where the
    training cameras meet flat_depth; flat_band (voxels): how far from the plane a vertex may lie
    and be moved onto it; flat_area: the least fraction of the surface a face needs.
    smooth: Taubin smoothing iterations (0 = none). faces: decimate to about this many triangles.
    chunk: points per field evaluation; bounds the memory a grid of any size needs (the fast
    field's hash grid holds ~2.5 kB of temporaries per point: 1<<16 points ~160 MiB).
    """

    resolution: int = 256
    threshold: float | None = None
    box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    margin: float = 0.005
    hidden: float = DEFAULT_HIDDEN
    carve: float | None = DEFAULT_CARVE
    carve_views: int = DEFAULT_CARVE_VIEWS
    carve_agree: int = DEFAULT_CARVE_AGREE
    silhouettes: int = DEFAULT_SILHOUETTES
    silhouette_agree: int = DEFAULT_CARVE_AGREE
    min_piece: float = DEFAULT_MIN_PIECE
    flat_tops: bool = True
    flat_depth: float = DEFAULT_FLAT_DEPTH
    flat_band: float = DEFAULT_FLAT_BAND
    flat_area: float = DEFAULT_FLAT_AREA
    smooth: int = 0
    faces: int | None = None
    chunk: int = 1 << 16



@dataclass
class Mesh:
    """A mesh in the dataset's world frame (metres): vertices (V, 3) float64, faces (F, 3) int64,
    colours (V, 3) uint8 (or None), and what was done to make it."""

    vertices: np.ndarray
    faces: np.ndarray
    colours: np.ndarray | None
    info: dict[str, Any] = field(default_factory=dict)

    def trimesh(self) -> Any:
        import trimesh

        colours = None if self.colours is None else np.concatenate(
            [self.colours, np.full((len(self.colours), 1), 255, np.uint8)], axis=1)
        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=colours, process=False)


# -- the extraction box ---------------------------------------------------------------------------


def recorded_object_box(data: Path | str) -> tuple[np.ndarray, np.ndarray] | None:
    """The object's box an ArcScan scan records (`arcscan.scene_aabb` in transforms.json, world
    units, its bottom on the turntable's top plane), or None when the dataset has none."""
    path = Path(data)
    if path.is_dir():
        path = path / "transforms.json"
    if path.suffix != ".json" or not path.is_file():
        return None
    try:
        block = json.loads(path.read_text()).get("arcscan")
    except (OSError, ValueError):
        return None
    if not isinstance(block, dict) or "scene_aabb" not in block:
        return None
    try:
        lo, hi = (np.asarray(c, dtype=np.float64) for c in block["scene_aabb"])
    except (TypeError, ValueError):
        lo = hi = np.zeros(0)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(hi > lo):
        raise RadianceError(f"{path}: arcscan.scene_aabb must be [[x, y, z], [x, y, z]] with min < max, "
                            f"got {block['scene_aabb']!r}")
    return lo, hi


def parse_box(text: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """'x0,y0,z0,x1,y1,z1' (world units) -> (min, max); a clear error for anything else."""
    try:
        v = [float(s) for s in text.replace(" ", "").split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not all(math.isfinite(x) for x in v):
        raise RadianceError(f"--box must be six numbers x0,y0,z0,x1,y1,z1 (world units), got {text!r}")
    lo, hi = tuple(v[:3]), tuple(v[3:])
    if not all(b > a for a, b in zip(lo, hi)):
        raise RadianceError(f"--box {text!r}: each max must exceed its min")
    return lo, hi  # type: ignore[return-value]


def extraction_box(scene_min: np.ndarray, scene_max: np.ndarray, options: MeshOptions,
                   recorded: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray, str]:
    """(min, max, where it came from): the explicit box, else the recorded object box grown by the
    margin on every side but the bottom (the turntable's top plane), else the scene box; always
    clipped to the scene box, outside which the field was never trained."""
    if options.box is not None:
        lo, hi, source = np.asarray(options.box[0], float), np.asarray(options.box[1], float), "--box"
    elif recorded is not None:
        lo, hi = recorded[0].copy(), recorded[1] + options.margin
        lo[:2] -= options.margin
        source = "the dataset's object box, cut at the turntable's top plane"
    else:
        lo, hi, source = scene_min.astype(float), scene_max.astype(float), "the scene box (no object box recorded)"
    lo, hi = np.maximum(lo, scene_min), np.minimum(hi, scene_max)
    if not np.all(hi > lo):
        raise RadianceError(f"the extraction box ({source}) does not overlap the run's scene box "
                            f"{scene_min.round(4).tolist()} .. {scene_max.round(4).tolist()}")
    return lo, hi, source


# -- the grid -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Grid:
    """Cell-centred grid points: n[a] cells across the box on axis a, each voxel[a] wide, their
    centres origin + index * voxel, plus one layer of points half a voxel outside every face.
    The box's faces lie exactly halfway between two grid points (see close_box)."""

    origin: np.ndarray
    voxel: np.ndarray
    shape: tuple[int, int, int]
    box_min: np.ndarray
    box_max: np.ndarray

    @classmethod
    def around(cls, lo: np.ndarray, hi: np.ndarray, resolution: int) -> "Grid":
        if not 8 <= resolution <= 1024:
            raise RadianceError(f"--resolution must be in 8..1024, got {resolution}")
        extent = hi - lo
        n = np.maximum(1, np.round(extent / (float(extent.max()) / resolution))).astype(int)
        # Per axis, so the cells fit the box exactly; they differ from cubes by under 1 / n.
        voxel = extent / n
        return cls(lo - 0.5 * voxel, voxel, tuple(int(v) + 2 for v in n), lo, hi)  # type: ignore[arg-type]

    @property
    def cell(self) -> float:
        """The largest side of a voxel (what tolerances are stated in)."""
        return float(self.voxel.max())

    def points(self, k0: int, k1: int) -> np.ndarray:
        """World points of z-layers k0..k1-1, flattened (N, 3) in (nx, ny, k) order."""
        nx, ny, _ = self.shape
        i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(k0, k1), indexing="ij")
        return self.origin + self.voxel * np.stack([i, j, k], -1).reshape(-1, 3).astype(np.float64)


def _point_field(model: Any, run_dir: Path) -> Any:
    """density(points) and query(points, directions) of the run's field, carved by its occupancy
    grid (the fog it leaves in empty cells is never rendered, so it is not the object either)."""
    from radiance.distill import as_point_field

    try:
        return as_point_field(model)
    except RadianceError:
        raise RadianceError(f"{run_dir}: its model ({type(model).__name__}) has no density field to mesh") from None


@torch.no_grad()
def log_density_grid(density: Callable[[Tensor], Tensor], grid: Grid, chunk: int,
                     skip: Callable[[Tensor], Tensor] | None = None) -> tuple[np.ndarray, float, float]:
    """float32 (nx, ny, nz) log density at the grid points inside the box, _LOG_FLOOR on the layer
    outside it. Evaluated in z-slabs of about `chunk` points (at least one layer), at most `chunk`
    points a field evaluation; `skip(points) -> bool` marks points known empty (an occupancy
    grid), which are not evaluated at all. Also returns the highest and the lowest density met
    (skipped points: 0)."""
    nx, ny, nz = grid.shape
    out = np.full((nx, ny, nz), _LOG_FLOOR, dtype=np.float32)
    inner = np.zeros((nx, ny), dtype=bool)
    inner[1:-1, 1:-1] = True
    inner = inner.reshape(-1)
    per_slab = max(1, chunk // (nx * ny))
    top, low = _LOG_FLOOR, -_LOG_FLOOR
    for k0 in range(1, nz - 1, per_slab):
        k1 = min(nz - 1, k0 + per_slab)
        pts = grid.points(k0, k1)
        live = np.tile(inner.reshape(nx, ny, 1), (1, 1, k1 - k0)).reshape(-1)
        if skip is not None:
            idx = np.flatnonzero(live)
            empty = skip(torch.from_numpy(pts[idx]).float()).numpy()
            if empty.any():
                low = _LOG_FLOOR
            live[idx[empty]] = False
        if live.any():
            # A slab of a fine grid holds more points than one evaluation may take.
            todo = torch.from_numpy(pts[live]).float()
            got = np.concatenate([torch.log(density(todo[s:s + chunk]).float().clamp(min=1e-30)).numpy()
                                  for s in range(0, len(todo), chunk)])
            flat = np.full(len(pts), _LOG_FLOOR, dtype=np.float32)
            flat[live] = got
            out[:, :, k0:k1] = flat.reshape(nx, ny, k1 - k0)
            top, low = max(top, float(got.max())), min(low, float(got.min()))
    return out, (math.exp(top) if top > _LOG_FLOOR else 0.0), (math.exp(low) if low > _LOG_FLOOR else 0.0)


def hidden_depth(log_sigma: np.ndarray, grid: Grid) -> np.ndarray:
    """float32 (nx, ny, nz): the optical depth between each grid point and the outside, along the
    least obstructed of five axis directions: from above, and from either side along x and y
    (from below is the turntable). Small outside the object, large deep inside it. Only the box
    absorbs (its outer layer holds _LOG_FLOOR): what lies outside it is cut away.

    Every density counts, the soft edge below the threshold included: the fast field makes its
    surface opaque with a few millimetres of such density (README, Meshes)."""
    nx, ny, nz = log_sigma.shape
    vx, vy, vz = (float(v) for v in grid.voxel)
    best = np.empty_like(log_sigma)
    def inward(t: np.ndarray, axis: int, forward: bool) -> np.ndarray:
        # Midpoint rule: a point's own cell counts half, so the depth is not biased by a voxel.
        c = np.cumsum(t, axis) if forward else np.flip(np.cumsum(np.flip(t, axis), axis), axis)
        return c - 0.5 * t

    # Per z-slab for x and y (independent rows), per y-slab for z, so the temporaries stay small.
    for k in range(nz):
        sigma = np.exp(log_sigma[:, :, k])
        tx, ty = sigma * vx, sigma * vy
        d = np.minimum(inward(tx, 0, True), inward(tx, 0, False))
        best[:, :, k] = np.minimum(d, np.minimum(inward(ty, 1, True), inward(ty, 1, False)))
    for j in range(ny):
        tz = np.exp(log_sigma[:, j, :]) * vz
        np.minimum(best[:, j, :], inward(tz, 1, False), out=best[:, j, :])
    return best


def inside_levels(log_sigma: np.ndarray, grid: Grid, threshold: float, hidden: float) -> np.ndarray:
    """In place, float32: positive inside the object, zero on its surface. Inside is where the
    density is above `threshold`, or where less than e^-hidden of the light from outside arrives
    (see hidden_depth): pockets of low density behind the surface, and a soft surface whose
    light is absorbed before its density reaches the threshold."""
    od = hidden_depth(log_sigma, grid)
    log_t, log_h = math.log(threshold), math.log(hidden)
    for k in range(log_sigma.shape[2]):
        hid = np.log(np.maximum(od[:, :, k], 1e-30)) - log_h
        np.maximum(log_sigma[:, :, k] - log_t, hid, out=log_sigma[:, :, k])
    return log_sigma


def settle_base(levels: np.ndarray, grid: Grid, recorded: tuple[np.ndarray, np.ndarray]) -> int:
    """Remove the turntable's blur above its top plane: in place, the lowest layers take the
    cross-section of the first layer above the blur (min with it). Returns how many layers.

    The field's turntable is soft too, so a thin skirt of it rises above the plane, and it joins
    the object all round. Its height is read off the margin around the recorded object box
    (nothing but turntable lies there): the most layers that are inside in any of those columns."""
    nx, ny, nz = levels.shape
    axes = [grid.origin[a] + grid.voxel[a] * np.arange(n) for a, n in enumerate(levels.shape)]
    beyond = [(x < recorded[0][a] - grid.voxel[a]) | (x > recorded[1][a] + grid.voxel[a])
              for a, x in enumerate(axes[:2])]
    strip = beyond[0][:, None] | beyond[1][None, :]
    strip[[0, -1], :] = strip[:, [0, -1]] = False
    if not strip.any():
        return 0
    inside = levels[strip][:, 1:-1] > 0  # (columns, inner layers), from the plane up
    skirt = np.argmin(np.concatenate([inside, np.zeros((len(inside), 1), bool)], 1), axis=1)
    layers = int(skirt.max())
    if layers == 0 or layers + 1 >= nz - 1:
        return 0
    np.minimum(levels[:, :, 1:layers + 1], levels[:, :, layers + 1:layers + 2], out=levels[:, :, 1:layers + 1])
    return layers


def close_box(levels: np.ndarray) -> np.ndarray:
    """In place: the layer outside the box gets minus the magnitude of its inner neighbour. Where
    the object reaches a face the two values are opposite, and marching cubes puts the cut exactly
    on the face, halfway between them (the turntable's top plane among them); elsewhere both are
    negative, and the surface is closed."""
    for axis in range(3):
        for outer, inner in ((0, 1), (-1, -2)):
            index = [slice(None)] * 3
            index[axis] = outer
            levels[tuple(index)] = -np.maximum(np.abs(np.take(levels, inner, axis=axis)), 1e-6)
    return levels


class Phases:
    """Wall and CPU seconds (time.process_time: every thread of the process) per named phase,
    summed over each time the phase runs; in the order the phases first ran."""

    def __init__(self) -> None:
        self._wall: dict[str, float] = {}
        self._cpu: dict[str, float] = {}
        self._open: dict[str, tuple[float, float]] = {}

    def start(self, name: str) -> None:
        self._open[name] = (time.perf_counter(), time.process_time())

    def stop(self, name: str) -> None:
        w, c = self._open.pop(name)
        self._wall[name] = self._wall.get(name, 0.0) + time.perf_counter() - w
        self._cpu[name] = self._cpu.get(name, 0.0) + time.process_time() - c

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        self.start(name)
        try:
            yield
        finally:
            self.stop(name)

    def wall_s(self) -> dict[str, float]:
        return {**{k: round(v, 3) for k, v in self._wall.items()}, "total": round(sum(self._wall.values()), 3)}

    def cpu_s(self) -> dict[str, float]:
        return {**{k: round(v, 3) for k, v in self._cpu.items()}, "total": round(sum(self._cpu.values()), 3)}


# -- the surface ----------------------------------------------------------------------------------


def keep_pieces(vertices: np.ndarray, faces: np.ndarray, min_piece: float
                ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The connected pieces whose surface area is at least `min_piece` times the largest piece's
    (the largest always), vertices renumbered; and how many pieces there were and were kept.

    Area rather than volume or face count: a chair's leg or a wheel's spoke that the field joins to
    the rest only through a neck too thin for the grid is a long piece with little volume but a
    large surface; fog left floating in the box is small on every count."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    count, label = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    face_label = label[faces[:, 0]]
    area = np.bincount(face_label, weights=face_areas(vertices, faces), minlength=count)
    chosen = area >= min_piece * area.max()
    chosen[int(area.argmax())] = True
    faces = faces[chosen[face_label]]
    used = np.unique(faces)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces], int(count), int(chosen.sum())


def _simplify(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (Open3D's, installed already for the simulated world)."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces.astype(np.int32)))
    m = m.simplify_quadric_decimation(int(target))
    m.remove_unreferenced_vertices()
    return np.asarray(m.vertices), np.asarray(m.triangles).astype(np.int64)


@torch.no_grad()
def vertex_colours(query: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]], vertices: np.ndarray,
                   normals: np.ndarray, voxel: float, chunk: int) -> np.ndarray:
    """uint8 (V, 3): the field's colour half a voxel inside each vertex, seen head-on (looking
    along -normal). The level set sits where density starts; the colour that rendering shows
    comes from just behind it."""
    out = []
    for s in range(0, len(vertices), chunk):
        n = torch.from_numpy(normals[s:s + chunk]).float()
        p = torch.from_numpy(vertices[s:s + chunk]).float() - 0.5 * voxel * n
        _, rgb = query(p, -n)
        out.append(rgb.float().clamp(0, 1).numpy())
    rgb = np.concatenate(out) if out else np.zeros((0, 3))
    return np.round(rgb * 255).astype(np.uint8)


def fill_cavities(levels: np.ndarray) -> int:
    """Raise every below-threshold region that the outside cannot reach to just above the level,
    in place; returns how many grid points that changed. The field is free to leave any density
    deep inside an opaque object (no ray ever sees it), and such pockets would otherwise come out
    as inner shells: surface that is not there, and volume that is missing."""
    from scipy import ndimage

    # Labelled within the inside's bounding box grown by one layer, not the whole grid (whose
    # int32 labels alone are half a gigabyte at 512^3). That box's outer layer holds no inside
    # point, so it is one connected region joined to the outside, and any way out from a point
    # within it crosses that layer: a region the outside cannot reach there is a pocket
    # everywhere. The grid's outermost layer is never inside (close_box), so the box fits.
    columns = np.zeros(levels.shape[:2], dtype=bool)
    layers = np.zeros(levels.shape[2], dtype=bool)
    for k in range(levels.shape[2]):
        inside = levels[:, :, k] > 0
        columns |= inside
        layers[k] = inside.any()
    if not layers.any():
        return 0
    box = tuple(slice(int(i[0]) - 1, int(i[-1]) + 2) for i in
                (np.flatnonzero(columns.any(1)), np.flatnonzero(columns.any(0)), np.flatnonzero(layers)))
    near = levels[box]  # a view: filled in place
    outside = near <= 0
    labels, _ = ndimage.label(outside)
    pocket = outside & (labels != labels[0, 0, 0])
    del labels, outside
    count = int(pocket.sum())
    if count:
        near[pocket] = np.float32(0.5)
    return count


def surface_from_levels(levels: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes on the zero level, in world coordinates, faces oriented outward."""
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(levels, level=0.0, spacing=tuple(float(v) for v in grid.voxel), allow_degenerate=False)
    verts = verts.astype(np.float64) + grid.origin
    faces = faces.astype(np.int64)
    tri = verts[faces]
    if np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces


def extract_mesh(run_dir: Path | str, options: MeshOptions | None = None, checkpoint: Path | None = None) -> Mesh:
    """The run's object as a mesh (see the module docstring); RadianceError naming the run and the
    value when there is no surface to take."""
    from radiance.evaluation import load_run
    from radiance.training import read_config

    options = options or MeshOptions()
    run_dir = Path(run_dir)
    _check(options)
    t0, c0 = time.perf_counter(), time.process_time()
    cfg = read_config(run_dir)
    model, dataset, ckpt = load_run(run_dir, checkpoint)
    load_s, load_cpu = time.perf_counter() - t0, time.process_time() - c0
    model.eval()
    points = _point_field(model, run_dir)
    occupancy = getattr(model, "grid", None)
    skip = None if occupancy is None else (lambda p: ~occupancy.is_occupied(p))
    recorded = recorded_object_box(cfg.data) if options.box is None else None
    from radiance.mesh_carve import Cameras

    train = np.asarray(dataset.train_indices)
    cameras = Cameras(dataset.c2w[train], dataset.intrinsics[train], dataset.width, dataset.height)
    silhouettes = None
    if options.silhouettes:
        from radiance.mesh_masks import load_silhouettes

        silhouettes = load_silhouettes(cfg.data, options.silhouettes)
    mesh = mesh_from_field(points, dataset.scene, options, recorded, skip, name=str(run_dir), cameras=cameras,
                           silhouettes=silhouettes)
    mesh.info = {"run": str(run_dir), "model": cfg.model, "step": int(ckpt.get("step", 0)), **mesh.info}
    mesh.info["timing_s"] = {"load": round(load_s, 3), **mesh.info["timing_s"]}
    mesh.info["timing_s"]["total"] = round(time.perf_counter() - t0, 3)
    mesh.info["cpu_s"] = {"load": round(load_cpu, 3), **mesh.info["cpu_s"]}
    mesh.info["cpu_s"]["total"] = round(time.process_time() - c0, 3)
    log.info("mesh of %s: %d faces, %d of %d pieces in %.1f s", run_dir, len(mesh.faces), mesh.info["pieces_kept"],
             mesh.info["pieces"], mesh.info["timing_s"]["total"])
    return mesh


def _check(options: MeshOptions) -> None:
    t = options.threshold
    if t is not None and not (math.isfinite(t) and t > 0):
        raise RadianceError(f"--threshold must be a positive density (1 / world unit), got {t}")
    if not (math.isfinite(options.hidden) and options.hidden > 0):
        raise RadianceError(f"--hidden must be a positive optical depth, got {options.hidden}")
    if options.faces is not None and options.faces < 4:
        raise RadianceError(f"--faces must be at least 4, got {options.faces}")
    if options.smooth < 0:
        raise RadianceError(f"--smooth must be 0 or more, got {options.smooth}")
    if options.carve is not None and not (math.isfinite(options.carve) and options.carve > 0):
        raise RadianceError(f"--carve must be a positive optical depth (or off), got {options.carve}")
    if not (math.isfinite(options.min_piece) and 0 < options.min_piece <= 1):
        raise RadianceError(f"--min-piece must be a fraction of the largest piece's area in (0, 1], "
                            f"got {options.min_piece}")
    if options.silhouettes < 0:
        raise RadianceError(f"--silhouettes must be 0 (off) or a number of views, got {options.silhouettes}")
    if options.silhouettes and not 1 <= options.silhouette_agree <= options.silhouettes:
        raise RadianceError(f"--silhouette-agree must be in 1..{options.silhouettes} (--silhouettes), "
                            f"got {options.silhouette_agree}")
    if not (math.isfinite(options.flat_depth) and options.flat_depth > 0):
        raise RadianceError(f"--flat-depth must be a positive optical depth, got {options.flat_depth}")
    if not (math.isfinite(options.flat_band) and options.flat_band > 0):
        raise RadianceError(f"--flat-band must be a positive number of voxels, got {options.flat_band}")
    if not (math.isfinite(options.flat_area) and 0 < options.flat_area <= 1):
        raise RadianceError(f"--flat-area must be a fraction of the surface in (0, 1], got {options.flat_area}")
    if options.carve_views < 1:
        raise RadianceError(f"--carve-views must be at least 1, got {options.carve_views}")
    if not 1 <= options.carve_agree <= options.carve_views:
        raise RadianceError(f"--carve-agree must be in 1..{options.carve_views} (--carve-views), "
                            f"got {options.carve_agree}")


def mesh_from_field(field_: Any, scene: Any, options: MeshOptions,
                    recorded: tuple[np.ndarray, np.ndarray] | None = None,
                    skip: Callable[[Tensor], Tensor] | None = None, name: str = "field",
                    cameras: Any = None, silhouettes: Any = None) -> Mesh:
    """The mesh of any point field (density(points), query(points, directions)) inside `scene`'s
    box: the work of extract_mesh once a run is loaded. `name` heads the errors. `cameras`
    (radiance.mesh_carve.Cameras, the training views) carve the surface where rendering puts it
    when options.carve is set; without them nothing is carved. `silhouettes`
    (radiance.mesh_masks.Silhouettes) carve what projects outside the object's masks."""
    _check(options)
    clock = Phases()
    threshold = DEFAULT_THRESHOLD if options.threshold is None else float(options.threshold)
    lo, hi, source = extraction_box(np.asarray(scene.aabb_min), np.asarray(scene.aabb_max), options, recorded)
    grid = Grid.around(lo, hi, options.resolution)
    with clock("grid"):
        levels, top, low = log_density_grid(field_.density, grid, options.chunk, skip)
    name = f"{name} at threshold {threshold:g}"
    if low > threshold:
        raise RadianceError(f"{name}: no surface, the density is above the threshold all over the box "
                            f"(lowest {low:.3g}); pass a higher --threshold")
    carving = None
    flat_maps = None
    if cameras is not None and (options.carve is not None or options.flat_tops):
        from radiance import mesh_carve

        t_c = time.perf_counter()
        views = mesh_carve.pick_views(len(cameras.c2w), options.carve_views)
        cameras = mesh_carve.Cameras(cameras.c2w[views], cameras.intrinsics[views], cameras.width, cameras.height)
        # Before inside_levels, which overwrites the log densities the rays are marched through.
        # Flat tops need the depth at their own optical depth too: the same march.
        ods = (options.carve or DEFAULT_CARVE,) + ((options.flat_depth,) if options.flat_tops else ())
        with clock("carving"):
            maps = [mesh_carve.depth_maps(levels, grid.origin, grid.voxel, cameras, v, ods) for v in range(len(views))]
        depths = [m[0] for m in maps]
        if options.flat_tops:
            flat_maps = ([m[1] for m in maps], depths)
        del maps
        if options.carve is not None:
            carving = {"views": len(views), "agree": min(options.carve_agree, len(views)),
                       "depth_s": round(time.perf_counter() - t_c, 3)}
    with clock("levels"):
        levels = inside_levels(levels, grid, threshold, options.hidden)
    if carving is not None:
        from scipy import ndimage

        t_c = time.perf_counter()
        clock.start("carving")
        # Only what is inside or near it can change sign; well outside (e^-3 of the threshold's
        # density and of the hidden depth) stays outside.
        near = ndimage.binary_dilation(levels > -3.0, iterations=2)
        kept = levels[near]
        carving["points"] = mesh_carve.carve(levels, depths, cameras, grid.origin, grid.voxel, near,
                                             agree=carving["agree"])
        if (kept > 0).any() and not (levels > 0).any():
            # A barely trained field is nearly transparent: every view sees through it. What the
            # density alone says is then all there is to mesh.
            levels[near] = kept
            carving["undone"] = "the training cameras see through all of it"
            log.warning("%s: not carved, the training cameras see through all of it (carve %g)", name,
                        options.carve)
        del kept
        carving["project_s"] = round(time.perf_counter() - t_c, 3)
        clock.stop("carving")
        del near, depths
    masked = None
    if silhouettes is not None:
        from scipy import ndimage

        from radiance import mesh_masks

        with clock("silhouettes"):
            near = ndimage.binary_dilation(levels > -3.0, iterations=2)
            agree = min(options.silhouette_agree, len(silhouettes.outside))
            masked = {"views": len(silhouettes.outside), "agree": agree,
                      "points": mesh_masks.silhouette_carve(levels, silhouettes, grid.origin, grid.voxel, near,
                                                            agree=agree)}
            del near
    clock.start("levels")
    base = settle_base(levels, grid, recorded) if options.box is None and recorded is not None else 0
    levels = close_box(levels)
    if float(levels.max()) <= 0:
        raise RadianceError(f"{name}: no surface, nothing in the box is above the threshold or hidden from "
                            f"outside (highest density {top:.3g}); pass a lower --threshold")
    filled = fill_cavities(levels)
    clock.stop("levels")
    with clock("marching_cubes"):
        verts, faces = surface_from_levels(levels, grid)
    del levels
    if len(faces) == 0:
        raise RadianceError(f"{name}: the level set is empty")
    clock.start("cleanup")
    verts, faces, pieces, kept = keep_pieces(verts, faces, options.min_piece)
    import trimesh

    # No vertex merging: marching cubes already shares vertices, and merging two that lie closer
    # than trimesh's tolerance makes edges with four faces.
    mesh = trimesh.Trimesh(verts, faces, process=False)
    clock.stop("cleanup")
    flat = None
    if options.flat_tops:
        with clock("flat_tops"):
            mesh, flat = _flat_tops(mesh, options, grid, cameras if flat_maps is not None else None, flat_maps)
    clock.start("cleanup")
    if options.smooth:
        trimesh.smoothing.filter_taubin(mesh, iterations=options.smooth)
    if options.faces is not None and len(mesh.faces) > options.faces:
        v, f = _simplify(np.asarray(mesh.vertices), np.asarray(mesh.faces), options.faces)
        mesh = trimesh.Trimesh(v, f, process=False)
    watertight = bool(mesh.is_watertight)
    clock.stop("cleanup")
    with clock("colours"):
        colours = vertex_colours(field_.query, np.array(mesh.vertices), np.array(mesh.vertex_normals), grid.cell,
                                 options.chunk)
    info = {
        "threshold": threshold,
        "hidden": options.hidden,
        "carve": options.carve if carving is not None else None,
        "carving": carving,
        "silhouettes": masked,
        "resolution": options.resolution,
        "grid_shape": list(grid.shape),
        "voxel": grid.cell,
        "box": [lo.tolist(), hi.tolist()],
        "box_source": source,
        "pieces": pieces,
        "pieces_kept": kept,
        "min_piece": options.min_piece,
        "flat_tops": flat,
        "cavity_points_filled": filled,
        "base_layers_settled": base,
        "smooth": options.smooth,
        "watertight": watertight,
        "timing_s": clock.wall_s(),
        "cpu_s": clock.cpu_s(),
    }
    return Mesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64), colours, info)


def _flat_tops(mesh: Any, options: MeshOptions, grid: Grid, cameras: Any, maps: Any) -> tuple[Any, dict[str, Any]]:
    """The mesh with its flat tops on their planes (radiance.mesh_flat), and what was done: the
    planes' heights from the cameras' depth at options.flat_depth (moves bounded to 2 voxels),
    or from the faces' own median height without cameras."""
    import trimesh

    from radiance.mesh_flat import flatten_tops, view_offsets

    v = np.asarray(mesh.vertices, dtype=np.float64)
    n = np.asarray(mesh.vertex_normals, dtype=np.float64)
    heights = v[:, 2].copy()
    source = "the faces' own median height"
    if cameras is not None:
        # Only the vertices that can belong to a flat top need the cameras' word.
        up = np.flatnonzero(n[:, 2] > math.cos(math.radians(20.0)))
        off, _ = view_offsets(v[up], n[up], maps[0], maps[1], cameras, grid.cell)
        heights[up] += np.clip(off, -2 * grid.cell, 2 * grid.cell) * n[up, 2]
        source = f"the training cameras' depth at optical depth {options.flat_depth:g}"
    flat_v, planes = flatten_tops(v, np.asarray(mesh.faces), n, band=options.flat_band * grid.cell,
                                  min_area=options.flat_area, heights=heights)
    info = {"source": source, "planes": [{"height": round(p.height, 6), "area": round(p.area, 8), "vertices": p.vertices,
                                          "spread": round(p.spread, 6), "highest": round(p.highest, 6)} for p in planes]}
    return trimesh.Trimesh(flat_v, np.asarray(mesh.faces), process=False), info


def write_mesh(mesh: Mesh, path: Path | str) -> str:
    """Write `mesh` to `path` (.stl, .ply or .glb) atomically; returns the unit written ('mm' or 'm')."""
    path = Path(path)
    kind = FORMATS.get(path.suffix.lower())
    if kind is None:
        raise RadianceError(f"{path}: unknown mesh format {path.suffix!r}; use one of {', '.join(FORMATS)}")
    tm = mesh.trimesh()
    tm.apply_scale(UNIT_SCALE[kind])
    if kind == "stl":
        tm.visual = type(tm.visual)()  # STL holds no colour
    data = tm.export(file_type=kind)
    atomic_write_bytes(path, data if isinstance(data, bytes) else data.encode())
    return UNIT_NAME[kind]
