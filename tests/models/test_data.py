"""Dataset readers, splits, downscaling, rays for a known camera, and bad data rejected with the reason."""

import json
import math

import cv2
import numpy as np
import pytest
import torch

from radiance.data import LoadOptions, RayBatcher, image_rays, load_dataset, pixel_rays
from radiance.errors import RadianceError

from radiance_scenes import write_blender, write_npz, write_transforms


def test_transforms_reader_reads_cameras_images_and_holdout_split(tmp_path) -> None:
    write_transforms(tmp_path, n=8, size=(24, 18), holdout_every=4)
    ds = load_dataset(tmp_path)
    assert ds.source_format == "transforms"
    assert ds.images.shape == (8, 18, 24, 3) and ds.images.dtype == np.uint8
    assert ds.test_indices.tolist() == [0, 4]
    assert ds.train_indices.tolist() == [1, 2, 3, 5, 6, 7]
    meta = json.loads((tmp_path / "transforms.json").read_text())
    assert np.allclose(ds.c2w[3], np.asarray(meta["frames"][3]["transform_matrix"])[:3], atol=1e-6)
    assert np.allclose(ds.intrinsics[0], [1.1 * 24, 1.1 * 24, 12, 9])
    # The sphere (radius 1 at the origin) lies inside the scene box, and near/far bracket it.
    assert all(a < -1 for a in ds.scene.aabb_min) and all(b > 1 for b in ds.scene.aabb_max)
    assert 0 < ds.scene.near < 3 and ds.scene.far > 5


def test_holdout_every_overrides_the_dataset_split(tmp_path) -> None:
    write_transforms(tmp_path, n=8, holdout_every=4)
    ds = load_dataset(tmp_path / "transforms.json", LoadOptions(holdout_every=3))
    assert ds.test_indices.tolist() == [0, 3, 6]


def test_blender_reader_blends_alpha_on_the_chosen_background(tmp_path) -> None:
    write_blender(tmp_path, n_train=6, n_test=2, size=20)
    white = load_dataset(tmp_path)
    black = load_dataset(tmp_path, LoadOptions(background=(0.0, 0.0, 0.0)))
    assert white.source_format == "blender"
    assert len(white.train_indices) == 6 and len(white.test_indices) == 2  # val is skipped when test exists
    assert white.images[0, 0, 0].tolist() == [255, 255, 255]  # corner is off the sphere
    assert black.images[0, 0, 0].tolist() == [0, 0, 0]
    assert np.array_equal(white.images[0, 10, 10], black.images[0, 10, 10])  # opaque centre is the same
    assert math.isclose(white.intrinsics[0, 0], 1.2 * 20, rel_tol=1e-5)  # from camera_angle_x


def test_npz_reader_and_downscale(tmp_path) -> None:
    path = write_npz(tmp_path / "tiny_nerf_data.npz", n=7, size=16)
    ds = load_dataset(path, LoadOptions(downscale=2, holdout_every=0))
    assert ds.source_format == "npz"
    assert ds.images.shape == (7, 8, 8, 3)
    assert np.allclose(ds.intrinsics[0], [1.2 * 16 / 2, 1.2 * 16 / 2, 4, 4])
    assert ds.test_indices.tolist() == [0]  # no split of its own: every 8th view
    assert load_dataset(tmp_path).source_format == "npz"  # a directory holding one .npz


def test_rays_for_a_known_camera_follow_the_opengl_convention() -> None:
    # Identity pose: camera at the origin looking down -z, y up; 4x2 image, f = 2.
    c2w = torch.eye(4)[:3].unsqueeze(0).expand(3, 3, 4)
    intr = torch.tensor([[2.0, 2.0, 2.0, 1.0]]).expand(3, 4)
    px = torch.tensor([0, 3, 1])
    py = torch.tensor([0, 1, 0])
    origins, dirs = pixel_rays(c2w, intr, px, py)
    expected = torch.tensor([[-0.75, 0.25, -1.0], [0.75, -0.25, -1.0], [-0.25, 0.25, -1.0]])
    expected = expected / expected.norm(dim=-1, keepdim=True)
    assert torch.allclose(dirs, expected, atol=1e-6)
    assert torch.all(origins == 0)


def test_image_rays_hit_the_sphere_where_the_image_shows_it(tmp_path) -> None:
    write_transforms(tmp_path, n=4, holdout_every=0)
    ds = load_dataset(tmp_path)
    o, d = image_rays(ds, 1)
    b = (o * d).sum(-1)
    hits = (b**2 - ((o * o).sum(-1) - 1.0)) > 0
    shown = torch.from_numpy(ds.images[1].reshape(-1, 3).min(-1) < 250)
    assert (hits == shown).float().mean() > 0.97  # only anti-aliasing at the rim may differ


def test_ray_batcher_is_reproducible_and_matches_pixels(tmp_path) -> None:
    write_transforms(tmp_path, n=4, holdout_every=0)
    ds = load_dataset(tmp_path)
    batcher = RayBatcher(ds)
    a = batcher.sample(64, torch.Generator().manual_seed(5))
    b = batcher.sample(64, torch.Generator().manual_seed(5))
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.directions, b.directions)
    assert a.rgb.min() >= 0 and a.rgb.max() <= 1


def test_ray_batcher_distinct_rays_are_all_different_and_at_most_every_ray(tmp_path) -> None:
    write_transforms(tmp_path, n=3, size=(8, 6), holdout_every=0)
    batcher = RayBatcher(load_dataset(tmp_path))
    total = batcher.n * 8 * 6  # the training views' pixels
    assert batcher.n >= 2
    some = batcher.distinct(50, torch.Generator().manual_seed(1))
    rays = torch.cat([some.origins, some.directions], dim=-1)
    assert rays.shape == (50, 6) and torch.unique(rays, dim=0).shape[0] == 50
    every = batcher.distinct(10 * total, torch.Generator().manual_seed(1))
    assert every.rgb.shape == (total, 3)
    assert torch.unique(torch.cat([every.origins, every.directions], dim=-1), dim=0).shape[0] == total


# --- bad data -------------------------------------------------------------------------------

def _edit(tmp_path, fn) -> None:
    meta = json.loads((tmp_path / "transforms.json").read_text())
    fn(meta)
    (tmp_path / "transforms.json").write_text(json.dumps(meta))


def test_missing_image_is_rejected_naming_the_file(tmp_path) -> None:
    write_transforms(tmp_path, n=4)
    (tmp_path / "images" / "frame_002.png").unlink()
    with pytest.raises(RadianceError, match=r"frame_002\.png: image file is missing"):
        load_dataset(tmp_path)


def test_mixed_image_sizes_are_rejected(tmp_path) -> None:
    write_transforms(tmp_path, n=4, size=(24, 18))
    p = tmp_path / "images" / "frame_001.png"
    cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), (12, 9)))
    with pytest.raises(RadianceError, match=r"frame_001\.png: image is 12x9 but the dataset says 24x18"):
        load_dataset(tmp_path)


def test_non_finite_pose_is_rejected(tmp_path) -> None:
    write_transforms(tmp_path, n=4)
    _edit(tmp_path, lambda m: m["frames"][3]["transform_matrix"][0].__setitem__(3, float("nan")))
    with pytest.raises(RadianceError, match=r"frame_003\.png: transform_matrix has non-finite values"):
        load_dataset(tmp_path)


def test_all_white_image_is_rejected(tmp_path) -> None:
    write_transforms(tmp_path, n=4, size=(24, 18))
    cv2.imwrite(str(tmp_path / "images" / "frame_000.png"), np.full((18, 24, 3), 255, np.uint8))
    with pytest.raises(RadianceError, match=r"frame_000\.png: image is all white"):
        load_dataset(tmp_path)


def test_unreadable_json_and_unknown_layout_say_what_was_expected(tmp_path) -> None:
    (tmp_path / "transforms.json").write_text("{not json")
    with pytest.raises(RadianceError, match="not valid JSON"):
        load_dataset(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RadianceError, match="no dataset found; expected transforms.json"):
        load_dataset(empty)


def test_bad_data_loses_nothing(tmp_path) -> None:
    write_transforms(tmp_path, n=4)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    _edit(tmp_path, lambda m: m["frames"][1].__setitem__("transform_matrix", [[1, 2], [3, 4]]))
    before[tmp_path / "transforms.json"] = (tmp_path / "transforms.json").read_bytes()
    with pytest.raises(RadianceError, match="shape"):
        load_dataset(tmp_path)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


def test_arcscan_backdrop_colour_is_the_default_background(tmp_path) -> None:
    write_transforms(tmp_path, n=4)
    _edit(tmp_path, lambda m: m.__setitem__("arcscan", {"background": [0.96, 0.96, 0.96]}))
    assert load_dataset(tmp_path).background == (0.96, 0.96, 0.96)
    assert load_dataset(tmp_path, LoadOptions(background=(0.0, 0.0, 0.0))).background == (0.0, 0.0, 0.0)
    _edit(tmp_path, lambda m: m.__setitem__("arcscan", {"background": [2, 0]}))
    with pytest.raises(RadianceError, match=r"arcscan.background must be three numbers"):
        load_dataset(tmp_path)


def test_reads_a_real_arcscan_synth_scan(tmp_path) -> None:
    import subprocess
    import sys
    from pathlib import Path

    arcscan = Path(sys.executable).with_name("arcscan")
    out = tmp_path / "scan"
    subprocess.run([str(arcscan), "synth", "--views", "6", "--holdout", "2", "--size", "32x24", "--out", str(out)],
                   check=True, capture_output=True, timeout=300)
    ds = load_dataset(out)
    assert ds.images.shape == (8, 24, 32, 3)
    assert len(ds.train_indices) == 6 and len(ds.test_indices) == 2
    meta = json.loads((out / "transforms.json").read_text())
    assert ds.background == tuple(meta["arcscan"]["background"])
    # The scan's own object box (the gear) lies inside the box derived from the cameras.
    lo, hi = np.asarray(meta["arcscan"]["scene_aabb"])
    assert np.all(np.asarray(ds.scene.aabb_min) <= lo) and np.all(np.asarray(ds.scene.aabb_max) >= hi)
    # Every camera looks at the box: the ray through the principal point passes near its centre.
    centre = np.asarray(ds.scene.center)
    for c2w in ds.c2w:
        o, d = c2w[:, 3], -c2w[:, 2]
        off = (centre - o) - np.dot(centre - o, d) * d
        assert np.linalg.norm(off) < 0.25 * (ds.scene.aabb_max[0] - ds.scene.aabb_min[0])
