"""A job's mesh (RUN/mesh/part.<stl|ply|glb>, what its mesh stage wrote) as the page's 3D viewer
reads it: one compact binary of millimetres, normals and vertex colours, decimated if huge.

The layout (little-endian): the 8 bytes ``ASMESH1\\0``, a uint32 N, N bytes of JSON (``vertices``,
``faces``, ``colours``, ``unit``, ``bbox_mm``, ``source_faces``, ``decimated``) padded with
spaces to a multiple of 4, then float32 positions (vertices x 3, mm), float32 normals
(vertices x 3), uint32 indices (faces x 3) and, when the file has vertex colours, uint8 RGBA
(vertices x 4). It reads the files only (trimesh, Open3D to decimate); never radiance.
"""

from __future__ import annotations

import json
import math
import struct
import threading
from pathlib import Path
from typing import Any

import numpy as np

from hostd.errors import HostdError

MAGIC = b"ASMESH1\0"
MAX_FACES = 200_000  # more than a browser's viewer needs for a part; larger meshes are decimated
TO_MM = {"mm": 1.0, "m": 1000.0}


class MeshFileError(HostdError):
    """A mesh file that cannot be read as a triangle mesh."""


def _load(path: Path) -> Any:
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds on a damaged file
        raise MeshFileError(f"{path.name}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshFileError(f"{path.name}: holds no triangles")
    return mesh


def _colours(mesh: Any) -> np.ndarray | None:
    visual = mesh.visual
    if getattr(visual, "kind", None) != "vertex":
        return None
    colours = np.asarray(visual.vertex_colors, dtype=np.uint8)
    if colours.shape != (len(mesh.vertices), 4):
        return None
    return colours


def _decimate(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray | None,
              target: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """At most `target` faces by Open3D's vertex clustering (positions and colours averaged
    per cell), the cell sized from the mean edge: about a second for 350k faces, where quadric
    decimation took 38 s on the same mesh (a loaded 2-core machine), too long for a page."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices.astype(np.float64)),
                                  o3d.utility.Vector3iVector(faces.astype(np.int32)))
    if colours is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(colours[:, :3].astype(np.float64) / 255.0)
    edge = float(np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 1]], axis=1).mean())
    cell = edge * math.sqrt(len(faces) / target)
    for _ in range(8):
        out = m.simplify_vertex_clustering(cell, o3d.geometry.SimplificationContraction.Average)
        if len(out.triangles) <= target:
            break
        cell *= math.sqrt(len(out.triangles) / target) * 1.05
    v, f = np.asarray(out.vertices), np.asarray(out.triangles)
    c = None
    if colours is not None and out.has_vertex_colors():
        rgb = np.clip(np.rint(np.asarray(out.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
        c = np.concatenate([rgb, np.full((len(v), 1), 255, np.uint8)], axis=1)
    return v, f, c


def encode_mesh(path: Path, unit: str | None, max_faces: int = MAX_FACES) -> bytes:
    """The viewer's binary of the mesh file at `path`, written in `unit` ("mm" or "m")."""
    import trimesh

    scale = TO_MM.get(unit or "mm")
    if scale is None:
        raise MeshFileError(f"{path.name}: unknown unit {unit!r} (mm or m)")
    mesh = _load(path)
    vertices = np.asarray(mesh.vertices, dtype=np.float64) * scale
    faces = np.asarray(mesh.faces, dtype=np.int64)
    colours = _colours(mesh)
    source_faces = len(faces)
    if source_faces > max_faces:
        vertices, faces, colours = _decimate(vertices, faces, colours, max_faces)
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    head = {"vertices": int(len(vertices)), "faces": int(len(faces)), "colours": colours is not None,
            "unit": "mm", "bbox_mm": [[round(float(x), 3) for x in lo], [round(float(x), 3) for x in hi]],
            "source_faces": int(source_faces), "decimated": bool(source_faces > max_faces)}
    text = json.dumps(head).encode()
    text += b" " * (-len(text) % 4)
    parts = [MAGIC, struct.pack("<I", len(text)), text,
             vertices.astype("<f4").tobytes(), np.asarray(normals, dtype="<f4").tobytes(),
             faces.astype("<u4").tobytes()]
    if colours is not None:
        parts.append(colours.astype(np.uint8).tobytes())
    return b"".join(parts)


def decode_header(data: bytes) -> dict[str, Any]:
    """The JSON head of an encoded mesh (for tests and tools)."""
    if data[:8] != MAGIC:
        raise MeshFileError("not an encoded mesh")
    (n,) = struct.unpack_from("<I", data, 8)
    return json.loads(data[12:12 + n])


class MeshCache:
    """Encoded meshes by file, kept while the file's size and mtime stay the same."""

    def __init__(self, keep: int = 4) -> None:
        self.keep = keep
        self._lock = threading.Lock()
        self._items: dict[str, tuple[tuple[int, int], bytes]] = {}

    def get(self, path: Path, unit: str | None) -> bytes:
        st = path.stat()
        key, stamp = f"{path}:{unit}", (st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._items.get(key)
            if hit and hit[0] == stamp:
                return hit[1]
        data = encode_mesh(path, unit)
        with self._lock:
            self._items[key] = (stamp, data)
            while len(self._items) > self.keep:
                self._items.pop(next(iter(self._items)))
        return data
