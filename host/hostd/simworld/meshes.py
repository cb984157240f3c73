"""Closed triangle-mesh primitives the simulated objects are built from: boxes, round bars between
two points, tubes swept along a path and solids of revolution, in millimetres.

Pure numpy: every primitive is a closed, outward-facing surface (so the ray caster's first hit
is always a real surface), and it never renders or keeps state.
"""

from __future__ import annotations

import math

import numpy as np

from hostd.simworld.gear import _ring_mesh

Mesh = tuple[np.ndarray, np.ndarray]  # (N, 3) float64 vertices, (M, 3) int32 triangles


def _outward(verts: np.ndarray, faces: np.ndarray) -> Mesh:
    """Flip every face if the signed volume is negative (the divergence theorem's sign)."""
    tri = verts[faces]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if volume < 0:
        faces = faces[:, ::-1]
    return verts.astype(np.float64), np.ascontiguousarray(faces, dtype=np.int32)


def box(lo, hi) -> Mesh:
    """An axis-aligned box from corner `lo` to corner `hi`."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if np.any(hi <= lo):
        raise ValueError(f"box corners must satisfy lo < hi, got {lo} and {hi}")
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    verts = lo + corners * (hi - lo)
    # Vertex index = 4x + 2y + z; two triangles per face.
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return _outward(verts, faces)


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to `axis` and to each other."""
    a = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def tube(path, radius: float, sections: int = 10, closed: bool = False) -> Mesh:
    """A round bar of `radius` swept along the polyline `path` (K, 3), capped at both ends
    unless `closed` (then the path is a loop). The cross-section turns with the path by
    parallel transport, so gentle bends do not twist it; sample a curve finely (sharp corners
    pinch the section: build those from separate bars)."""
    p = np.asarray(path, float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
        raise ValueError(f"tube path must be (K >= 2, 3) points, got shape {p.shape}")
    k = len(p)
    seg = np.diff(np.vstack([p, p[:1]]) if closed else p, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    if closed:
        tangents = seg + np.roll(seg, 1, axis=0)
    else:
        tangents = np.vstack([seg[:1], seg[:-1] + seg[1:], seg[-1:]])
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    u, _ = _frame(tangents[0])
    theta = np.linspace(0.0, 2 * math.pi, sections, endpoint=False)
    rings = []
    for t, centre in zip(tangents, p):
        u = u - t * (u @ t)  # parallel transport: keep u perpendicular with the least turn
        u /= np.linalg.norm(u)
        v = np.cross(t, u)
        rings.append(centre + radius * (np.outer(np.cos(theta), u) + np.outer(np.sin(theta), v)))
    verts = np.concatenate(rings)
    n = sections
    j = np.arange(n)
    j1 = (j + 1) % n
    faces = []
    for i in range(k if closed else k - 1):
        a, b = i * n, ((i + 1) % k) * n
        faces.append(np.stack([a + j, b + j1, b + j], 1))  # wound outward, as the caps are
        faces.append(np.stack([a + j, a + j1, b + j1], 1))
    if not closed:
        start, end = len(verts), len(verts) + 1
        verts = np.vstack([verts, p[0], p[-1]])
        faces.append(np.stack([np.full(n, start), j1, j], 1))
        last = (k - 1) * n
        faces.append(np.stack([np.full(n, end), last + j, last + j1], 1))
    return _outward(verts, np.concatenate(faces))


def bar(p0, p1, radius: float, sections: int = 10) -> Mesh:
    """A straight round bar (a capped cylinder) from `p0` to `p1`."""
    return tube([p0, p1], radius, sections)


def lathe(profile, sections: int = 64) -> Mesh:
    """A solid of revolution about z: `profile` is the closed cross-section loop as (r, z)
    pairs (r > 0; use a tiny r where the solid reaches the axis)."""
    prof = np.asarray(profile, float)
    if prof.ndim != 2 or prof.shape[1] != 2 or len(prof) < 3 or np.any(prof[:, 0] <= 0):
        raise ValueError("lathe profile must be >= 3 (r, z) pairs with r > 0")
    theta = np.linspace(0.0, 2 * math.pi, sections, endpoint=False)
    rings = [(np.full(sections, r), z) for r, z in prof]
    return _ring_mesh(theta, rings)


def transform(mesh: Mesh, rotation=None, translation=(0.0, 0.0, 0.0)) -> Mesh:
    """The mesh rotated by the 3x3 `rotation` (about the origin), then moved by `translation`."""
    verts, faces = mesh
    r = np.eye(3) if rotation is None else np.asarray(rotation, float)
    out = verts @ r.T + np.asarray(translation, float)
    if np.linalg.det(r) < 0:  # a reflection turns the faces inside out
        faces = faces[:, ::-1]
    return out, np.ascontiguousarray(faces, dtype=np.int32)


def rotation_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def merge(meshes) -> Mesh:
    """One mesh of several (each stays a closed surface; overlaps are fine for a ray caster)."""
    verts, faces, base = [], [], 0
    for v, f in meshes:
        verts.append(v)
        faces.append(f + base)
        base += len(v)
    return np.concatenate(verts), np.concatenate(faces).astype(np.int32)


def vertex_normals(mesh: Mesh) -> np.ndarray:
    """Area-weighted unit normals per vertex, for smooth (interpolated) shading."""
    verts, faces = mesh
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / (np.linalg.norm(vn, axis=1, keepdims=True) + 1e-12)
