"""The web page's mesh encoding (hostd.web.mesh) on real STL, PLY and glTF files written by
trimesh as radiance's mesh stage writes them: millimetres whatever the file's unit, vertex
colours where the file has them, decimation of a large mesh, and a damaged file named.
(The viewer itself is tested in a browser in test_web_training.py.)"""

from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh

from hostd.web.mesh import MAGIC, MeshCache, MeshFileError, decode_header, encode_mesh


def _arrays(data: bytes) -> dict:
    head = decode_header(data)
    (n,) = struct.unpack_from("<I", data, 8)
    off = 12 + n
    out = {"head": head}
    for name, dtype, count in (("positions", "<f4", head["vertices"] * 3), ("normals", "<f4", head["vertices"] * 3),
                               ("indices", "<u4", head["faces"] * 3)):
        out[name] = np.frombuffer(data, dtype, count, off)
        off += out[name].nbytes
    if head["colours"]:
        out["colours"] = np.frombuffer(data, np.uint8, head["vertices"] * 4, off)
        off += out["colours"].nbytes
    assert off == len(data)
    return out


def _part(scale: float, colours: bool = True) -> trimesh.Trimesh:
    """A 40 x 20 x 10 mm box (in `scale` units per mm), red on top, blue below."""
    mesh = trimesh.creation.box(extents=(40 * scale, 20 * scale, 10 * scale))
    mesh.apply_translation((0, 0, 5 * scale))
    if colours:
        top = mesh.vertices[:, 2] > 5 * scale
        mesh.visual.vertex_colors = np.where(top[:, None], [200, 30, 30, 255], [30, 30, 200, 255]).astype(np.uint8)
    return mesh


@pytest.mark.parametrize("fmt, unit, scale, coloured", [("ply", "mm", 1.0, True), ("stl", "mm", 1.0, False),
                                                        ("glb", "m", 0.001, True)])
def test_a_mesh_file_is_sent_in_millimetres_with_its_colours(tmp_path, fmt, unit, scale, coloured):
    path = tmp_path / f"part.{fmt}"
    path.write_bytes(_part(scale, colours=coloured).export(file_type=fmt))
    data = encode_mesh(path, unit)
    assert data[:8] == MAGIC
    out = _arrays(data)
    head = out["head"]
    assert head["faces"] == head["source_faces"] == 12 and not head["decimated"]
    assert np.allclose(head["bbox_mm"], [[-20, -10, 0], [20, 10, 10]], atol=1e-3)
    assert head["colours"] is coloured and head["unit"] == "mm"
    assert np.allclose(np.linalg.norm(out["normals"].reshape(-1, 3), axis=1), 1, atol=1e-4)
    assert out["indices"].max() < head["vertices"]
    if coloured:
        rgba = out["colours"].reshape(-1, 4)
        z = out["positions"].reshape(-1, 3)[:, 2]
        assert (rgba[z > 5][:, 0] == 200).all() and (rgba[z < 5][:, 2] == 200).all()


def test_a_large_mesh_is_decimated_keeping_its_size_and_colours(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=30.0)  # 20480 faces
    sphere.visual.vertex_colors = np.tile([[10, 180, 40, 255]], (len(sphere.vertices), 1)).astype(np.uint8)
    path = tmp_path / "part.ply"
    path.write_bytes(sphere.export(file_type="ply"))
    out = _arrays(encode_mesh(path, "mm", max_faces=2000))
    head = out["head"]
    assert head["decimated"] and head["source_faces"] == 20480 and head["faces"] <= 2000
    assert np.allclose(head["bbox_mm"], [[-30] * 3, [30] * 3], atol=3.0)  # within a cell
    assert np.abs(out["colours"].reshape(-1, 4)[:, 1].astype(int) - 180).max() <= 2


def test_a_damaged_or_unknown_mesh_is_named_and_the_cache_follows_the_file(tmp_path):
    bad = tmp_path / "part.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nend_header\n\x00")
    with pytest.raises(MeshFileError, match="part.ply"):
        encode_mesh(bad, "mm")
    good = tmp_path / "good.stl"
    good.write_bytes(_part(1.0, colours=False).export(file_type="stl"))
    with pytest.raises(MeshFileError, match="unknown unit 'in'"):
        encode_mesh(good, "in")
    cache = MeshCache()
    first = cache.get(good, "mm")
    assert cache.get(good, "mm") is first
    good.write_bytes(_part(2.0, colours=False).export(file_type="stl"))
    assert decode_header(cache.get(good, "mm"))["bbox_mm"][1][0] == pytest.approx(40.0)
