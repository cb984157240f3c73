"""Flat tops: a box whose top is wavy and lumpy comes out with its top on one plane (the walls and
the bottom as they were), a ball has no flat top, the cameras' depth says how far a surface lies
from where rendering puts it, and bad options are refused by name."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from radiance.errors import RadianceError
from radiance.mesh import Grid, MeshOptions, mesh_from_field
from radiance.mesh_carve import depth_maps
from radiance.mesh_flat import flatten_tops, view_offsets

from test_mesh import SCENE, BallField  # noqa: E402  (the sibling test modules' analytic fields)
from test_mesh_carve import _carved_radius, ring_cameras  # noqa: E402

TOP = 0.2
VOXEL = 1 / 64


def _surface(level) -> trimesh.Trimesh:
    """Marching cubes of level(x, y, z) > 0 on a 1/64 grid over [-0.5, 0.5]^2 x [-0.4, 0.4]."""
    from skimage.measure import marching_cubes

    axes = [np.arange(-0.5, 0.5 + 1e-9, VOXEL), np.arange(-0.5, 0.5 + 1e-9, VOXEL), np.arange(-0.4, 0.4 + 1e-9, VOXEL)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    v, f, _, _ = marching_cubes(level(x, y, z), 0.0, spacing=(VOXEL,) * 3)
    v = v + np.array([-0.5, -0.5, -0.4])
    tm = trimesh.Trimesh(v, f[:, ::-1], process=False)  # skimage's faces point into the positive side
    assert tm.is_watertight and tm.volume > 0
    return tm


def _wavy_box(x, y, z):
    """A box 0.6 wide from z -0.3 to a top at TOP with waves of +-0.012 and a lump 0.03 high."""
    top = TOP + 0.012 * np.sin(9 * x) * np.cos(7 * y) + 0.03 * np.exp(-((x - 0.1) ** 2 + (y + 0.1) ** 2) / 0.002)
    return np.minimum.reduce([0.3 - np.abs(x), 0.3 - np.abs(y), top - z, z + 0.3])


def test_a_wavy_lumpy_top_goes_onto_one_plane_and_the_walls_stay():
    tm = _surface(_wavy_box)
    v, f, n = np.asarray(tm.vertices), np.asarray(tm.faces), np.asarray(tm.vertex_normals)
    assert v[:, 2].max() > TOP + 0.025  # the lump is there before
    flat, planes = flatten_tops(v, f, n, band=4 * VOXEL)
    assert len(planes) == 1
    plane = planes[0]
    assert abs(plane.height - TOP) < 0.004
    assert plane.highest > 0.025  # the lump was on it
    assert flat[:, 2].max() == pytest.approx(plane.height, abs=1e-12)  # nothing above the plane is left
    # Only z moves, only near the top: the walls below it and the bottom are as they were.
    assert np.array_equal(flat[:, :2], v[:, :2])
    below = v[:, 2] < TOP - 4 * VOXEL
    assert np.array_equal(flat[below], v[below])
    moved = flat[:, 2] != v[:, 2]
    assert np.all(np.abs(v[moved, 2] - plane.height) < 4 * VOXEL)
    out = trimesh.Trimesh(flat, f, process=False)
    assert out.is_watertight and out.volume == pytest.approx(tm.volume, rel=0.02)
    # The walls' columns of vertices come down onto the plane apart: an STL, whose reader merges
    # equal positions, reads the same closed surface back.
    assert len(np.unique(flat, axis=0)) == len(flat)
    back = trimesh.load(trimesh.util.wrap_as_stream(out.export(file_type="stl")), file_type="stl")
    assert back.is_watertight and len(back.vertices) == len(flat)


def test_a_post_rising_from_a_plate_keeps_its_base():
    def plate_and_post(x, y, z):
        plate = np.minimum.reduce([0.4 - np.abs(x), 0.4 - np.abs(y), 0.0 + 0.008 * np.sin(11 * x) - z, z + 0.2])
        post = np.minimum(0.06 - np.sqrt((x - 0.15) ** 2 + y ** 2), 0.25 - z) * (z > -0.1)
        return np.maximum(plate, np.where(z > -0.1, post, -1.0))

    tm = _surface(plate_and_post)
    v, f, n = np.asarray(tm.vertices), np.asarray(tm.faces), np.asarray(tm.vertex_normals)
    flat, planes = flatten_tops(v, f, n, band=4 * VOXEL)
    assert [round(p.height, 2) for p in planes] == [0.0]
    # The post's wall, its foot included, is where it was; the plate's waves are gone.
    wall = (np.abs(np.hypot(v[:, 0] - 0.15, v[:, 1]) - 0.06) < VOXEL) & (v[:, 2] > planes[0].height + VOXEL)
    assert wall.sum() > 50 and np.array_equal(flat[wall], v[wall])
    plate_top = (n[:, 2] > 0.9) & (np.abs(v[:, 2]) < 0.02) & (np.abs(v[:, :2]).max(1) < 0.37)
    assert np.ptp(flat[plate_top, 2]) < 1e-12


def test_vertices_brought_onto_the_plane_together_are_kept_apart_for_stl():
    from radiance.mesh_flat import _keep_apart

    # A column of a wall's vertices, all brought down to z = 0.1, two of them a hair apart in x.
    v = np.array([[0.3, 0.0, 0.1], [0.3, 0.0, 0.1], [0.3 + 1e-12, 0.0, 0.1], [0.3, 0.0, 0.1], [0.0, 0.0, 0.1]])
    moved = np.array([False, True, True, True, True])
    _keep_apart(v, moved, 1e-5)
    assert v[0, 2] == 0.1 and v[4, 2] == 0.1  # the one that was there and a lone one stay
    gaps = np.linalg.norm(v[:4, None] - v[None, :4], axis=2) + np.eye(4)
    assert gaps.min() >= 1e-5 and np.all(v[:, 2] <= 0.1)


def test_the_planes_height_comes_from_the_heights_given():
    tm = _surface(_wavy_box)
    v, f, n = np.asarray(tm.vertices), np.asarray(tm.faces), np.asarray(tm.vertex_normals)
    flat, planes = flatten_tops(v, f, n, band=4 * VOXEL, heights=v[:, 2] - 0.01)
    assert len(planes) == 1 and planes[0].height == pytest.approx(np.median(v[n[:, 2] > 0.94, 2]) - 0.01, abs=0.003)
    assert flat[:, 2].max() == pytest.approx(planes[0].height, abs=1e-12)


def test_a_ball_and_a_dome_have_no_flat_top():
    for level in (lambda x, y, z: 0.35 - np.sqrt(x * x + y * y + z * z),
                  lambda x, y, z: np.minimum(0.35 - np.sqrt(x * x + y * y), 0.1 - 0.8 * (x * x + y * y) - z) * (z > -0.3)
                  - 1e-3 * (z <= -0.3)):
        tm = _surface(level)
        v = np.asarray(tm.vertices)
        flat, planes = flatten_tops(v, np.asarray(tm.faces), np.asarray(tm.vertex_normals), band=4 * VOXEL)
        assert planes == [] and np.array_equal(flat, v)


def test_view_offsets_move_a_surface_to_where_the_cameras_meet_the_optical_depth():
    ball = BallField()
    grid = Grid.around(np.array(SCENE.aabb_min, float), np.array(SCENE.aabb_max, float), 64)
    nx, ny, nz = grid.shape
    log_sigma = torch.log(ball.density(torch.from_numpy(grid.points(0, nz)).float()).clamp(min=1e-30)).numpy()
    log_sigma = log_sigma.reshape(nx, ny, nz).astype(np.float32)
    cams = ring_cameras()
    od = 0.25
    maps = [depth_maps(log_sigma, grid.origin, grid.voxel, cams, c, (0.15, od)) for c in range(len(cams.c2w))]
    # Points on a sphere 0.02 outside the ball's edge, their normals outward, on the upper half.
    rng = np.random.default_rng(0)
    d = rng.normal(size=(400, 3))
    d[:, 2] = np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r0 = _carved_radius(0.15)
    offset, views = view_offsets(r0 * d, d, [m[1] for m in maps], [m[0] for m in maps], cams, grid.cell)
    seen = views > 0
    assert seen.mean() > 0.9
    # Where a head-on ray meets 0.25: inward of 0.15's surface, as the integral says.
    want = _carved_radius(od) - r0
    assert want < 0
    assert np.median(offset[seen]) == pytest.approx(want, abs=0.25 * grid.cell)
    assert np.all(offset[~seen] == 0)


def test_bad_flat_top_options_are_refused_by_name():
    tm = _surface(_wavy_box)
    v, f, n = np.asarray(tm.vertices), np.asarray(tm.faces), np.asarray(tm.vertex_normals)
    with pytest.raises(RadianceError, match="band"):
        flatten_tops(v, f, n, band=0.0)
    with pytest.raises(RadianceError, match="minimum area"):
        flatten_tops(v, f, n, band=0.05, min_area=1.5)
    with pytest.raises(RadianceError, match="tilt"):
        flatten_tops(v, f, n, band=0.05, tilt_deg=95)
    base = MeshOptions(resolution=16, threshold=100.0, hidden=1e6, flat_tops=True)
    for kw, name in (({"flat_depth": -1.0}, "--flat-depth"), ({"flat_band": math.nan}, "--flat-band"),
                     ({"flat_area": 0.0}, "--flat-area")):
        with pytest.raises(RadianceError, match=name):
            mesh_from_field(BallField(), SCENE, replace(base, **kw), name="ball")


class LumpyBox(torch.nn.Module):
    """Density 200 in a box 1.0 wide from z -0.3 to a top at TOP (a logistic edge 1/60 wide), a
    dense lump 0.06 high on the top; red everywhere."""

    def density(self, points: torch.Tensor) -> torch.Tensor:
        x, y, z = points.unbind(-1)
        lump = 0.06 * torch.exp(-((x - 0.15) ** 2 + (y + 0.1) ** 2) / 0.004)
        d = torch.minimum(torch.minimum(0.5 - x.abs(), 0.5 - y.abs()), torch.minimum(TOP + lump - z, z + 0.3))
        return 200.0 * torch.sigmoid(d * 60.0)

    def query(self, points: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.density(points), torch.tensor([0.8, 0.1, 0.2]).expand(points.shape[0], 3)


def test_flat_tops_in_an_extraction_put_a_lumpy_top_on_the_plane_the_cameras_see():
    opts = MeshOptions(resolution=48, threshold=100.0, hidden=1e6, carve_views=13)
    cams = ring_cameras()
    plain = mesh_from_field(LumpyBox(), SCENE, replace(opts, flat_tops=False), name="box", cameras=cams)
    flat = mesh_from_field(LumpyBox(), SCENE, replace(opts, flat_tops=True), name="box", cameras=cams)
    voxel = flat.info["voxel"]
    assert plain.info["flat_tops"] is None and plain.vertices[:, 2].max() > TOP + 0.04
    info = flat.info["flat_tops"]
    assert info["source"].startswith("the training cameras' depth") and len(info["planes"]) == 1
    height = info["planes"][0]["height"]
    # Where a ray from above meets optical depth 0.25 in the box's edge (the ball's edge is the same
    # logistic): above the density's midpoint, at TOP.
    want = TOP + _carved_radius(0.25) - 0.5
    assert abs(height - want) < 0.25 * voxel and flat.vertices[:, 2].max() == pytest.approx(height, abs=1e-6)
    assert flat.info["watertight"] and "flat_tops" in flat.info["timing_s"]
