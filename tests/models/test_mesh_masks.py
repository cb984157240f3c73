"""`radiance mesh --silhouettes`: the scan's object masks carve away what projects outside the
object (fog the field left dense), the object itself stays; masks read from real files as a scan
records them; bad input refused by name."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch
from torch import Tensor, nn

from radiance.errors import RadianceError
from radiance.mesh import MeshOptions, mesh_from_field
from radiance.mesh_masks import load_silhouettes, signed_outside, silhouette_carve
from radiance.scene import SceneBox

SCENE = SceneBox(aabb_min=(-1.0, -1.0, -1.0), aabb_max=(1.0, 1.0, 1.0), near=1.0, far=5.0)
FOG = (0.75, 0.7, 0.0)  # a dense blob of radius 0.12 that the masks do not show
W = H = 64
FX = 70.0


class BallAndFog(nn.Module):
    def density(self, points: Tensor) -> Tensor:
        ball = 200.0 * torch.sigmoid((0.5 - torch.linalg.norm(points, dim=-1)) * 60)
        fog = 200.0 * torch.sigmoid((0.12 - torch.linalg.norm(points - torch.tensor(FOG), dim=-1)) * 60)
        return torch.maximum(ball, fog)

    def query(self, points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        return self.density(points), torch.full((len(points), 3), 0.5)


def _look_at(eye: np.ndarray) -> np.ndarray:
    f = -eye / np.linalg.norm(eye)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, -f, eye
    return m


def _ball_mask(c2w: np.ndarray) -> np.ndarray:
    """uint8 (H, W): 255 where the pixel's ray meets the ball of radius 0.5 at the origin."""
    v, u = np.mgrid[0:H, 0:W] + 0.5
    d = np.stack([(u - W / 2) / FX, -(v - H / 2) / FX, -np.ones_like(u)], -1) @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = c2w[:3, 3]
    b = d @ o
    return np.where(b * b - (o @ o - 0.25) > 0, 255, 0).astype(np.uint8)


def _scan(tmp_path, views: int = 8):
    (tmp_path / "masks").mkdir()
    frames = []
    for i in range(views):
        a, e = 2 * np.pi * i / views, (0.2 if i % 2 else 0.6)
        eye = 3.0 * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
        c2w = _look_at(eye)
        cv2.imwrite(str(tmp_path / "masks" / f"m{i}.png"), _ball_mask(c2w))
        frames.append({"file_path": f"images/f{i}.png", "transform_matrix": c2w.tolist(),
                       "arcscan": {"alpha_path": f"masks/m{i}.png", "holdout": False}})
    frames.append({"file_path": "images/held.png", "transform_matrix": np.eye(4).tolist(),
                   "arcscan": {"alpha_path": "masks/missing.png", "holdout": True}})
    meta = {"fl_x": FX, "fl_y": FX, "cx": W / 2, "cy": H / 2, "w": W, "h": H, "frames": frames}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    return tmp_path


def _mesh(masks=None, **kw):
    opts = replace(MeshOptions(resolution=40, threshold=100.0, hidden=1e6, min_piece=0.01), **kw)
    return mesh_from_field(BallAndFog(), SCENE, opts, name="ball", silhouettes=masks)


def test_the_masks_carve_away_dense_fog_and_keep_the_object(tmp_path):
    sil = load_silhouettes(_scan(tmp_path), 8)
    assert sil is not None and len(sil.outside) == 8 and all("missing" not in f for f in sil.files)
    plain = _mesh()
    near_fog = np.linalg.norm(plain.vertices - np.array(FOG), axis=1) < 0.2
    assert plain.info["pieces_kept"] == 2 and near_fog.sum() > 50  # the fog is big enough to be kept
    carved = _mesh(sil, silhouettes=8)
    assert carved.info["silhouettes"]["views"] == 8 and carved.info["silhouettes"]["points"] > 0
    assert (np.linalg.norm(carved.vertices - np.array(FOG), axis=1) < 0.2).sum() == 0
    r = np.linalg.norm(carved.vertices, axis=1)
    voxel = carved.info["voxel"]
    # The ball's own surface is where it was: the masks' one pixel of slack keeps them off it.
    assert abs(np.median(r) - 0.5) < 0.3 * voxel and r.max() < 0.5 + voxel
    assert carved.info["watertight"]


def test_skipping_blocks_well_inside_changes_nothing_and_tests_fewer_points(tmp_path, monkeypatch):
    from radiance import mesh_masks

    sil = load_silhouettes(_scan(tmp_path), 8)
    n = 48
    axis = np.linspace(-1.0, 1.0, n)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    levels = (0.6 - np.sqrt(x**2 + y**2 + z**2)).astype(np.float32) * 20  # a ball a little larger
    voxel = np.full(3, axis[1] - axis[0])
    origin = np.full(3, -1.0)
    candidates = levels > -3
    tested = []
    real = mesh_masks.outside_distance
    monkeypatch.setattr(mesh_masks, "outside_distance", lambda p, *a: tested.append(len(p)) or real(p, *a))
    fast, slow = levels.copy(), levels.copy()
    got_fast = silhouette_carve(fast, sil, origin, voxel, candidates)
    n_fast, tested[:] = sum(tested), []
    got_slow = silhouette_carve(slow, sil, origin, voxel, candidates, skip_blocks=False)
    assert got_fast == got_slow > 0 and np.array_equal(fast, slow)
    assert n_fast < sum(tested)


def test_signed_distance_to_the_silhouette_puts_the_edge_between_pixels():
    mask = np.zeros((5, 9), bool)
    mask[:, :4] = True
    d = signed_outside(mask)
    assert d[2, 3] == pytest.approx(-0.5) and d[2, 4] == pytest.approx(0.5) and d[2, 8] == pytest.approx(4.5)


def test_a_scan_without_masks_has_no_silhouettes_and_a_named_mask_that_is_gone_is_an_error(tmp_path):
    scan = _scan(tmp_path, views=4)
    meta = json.loads((scan / "transforms.json").read_text())
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "transforms.json").write_text(json.dumps({**meta, "frames": [
        {k: v for k, v in f.items() if k != "arcscan"} for f in meta["frames"]]}))
    assert load_silhouettes(plain, 8) is None
    (scan / "masks" / "m2.png").unlink()
    with pytest.raises(RadianceError, match=r"m2\.png: the scan names this mask and it cannot be read"):
        load_silhouettes(scan, 8)


@pytest.mark.parametrize("kw, message", [({"silhouettes": -1}, "--silhouettes must be 0"),
                                         ({"silhouettes": 4, "silhouette_agree": 5}, r"--silhouette-agree must be in 1\.\.4")])
def test_bad_silhouette_options_are_refused_by_name(kw, message):
    with pytest.raises(RadianceError, match=message):
        _mesh(**kw)
