"""Carving a mesh from the training cameras: median depths through an analytic density grid
match the integral, fog the cameras see through is removed, a surface where rendering puts it,
pockets no camera sees stay filled, and bad carving options are refused by name."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import Tensor

from radiance.errors import RadianceError
from radiance.mesh import Grid, MeshOptions, mesh_from_field
from radiance.mesh_carve import Cameras, carve_distance, median_depths, pick_views

from test_mesh import RED, SCENE, BallField  # noqa: E402  (the sibling test module's analytic fields)


def _look_at(eye: np.ndarray) -> np.ndarray:
    """OpenGL camera-to-world (3, 4) at `eye` looking at the origin, z up."""
    forward = -eye / np.linalg.norm(eye)
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    return np.stack([right, true_up, -forward, eye], 1).astype(np.float32)


def ring_cameras(distance: float = 3.0, width: int = 64, height: int = 48, focal: float = 60.0) -> Cameras:
    """Twelve cameras round the origin at two elevations, and one from straight above."""
    eyes = [distance * np.array([math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), math.sin(e)])
            for e in (0.2, 0.8) for a in np.linspace(0, 2 * math.pi, 6, endpoint=False)]
    eyes.append(np.array([0.0, 0.0, distance]))
    c2w = np.stack([_look_at(e) for e in eyes])
    intr = np.tile(np.array([focal, focal, width / 2, height / 2], np.float32), (len(eyes), 1))
    return Cameras(c2w, intr, width, height)


class BallWithFog(BallField):
    """The ball, and above it a faint blob of fog (density 0.5, radius 0.12 at z = 0.75): above a
    low threshold, but nearly transparent (optical depth ~0.1 across it)."""

    def density(self, points: Tensor) -> Tensor:
        blob = torch.linalg.norm(points - torch.tensor([0.0, 0.0, 0.75]), dim=-1) < 0.12
        return torch.where(blob, torch.full_like(points[:, 0], 0.5), super().density(points))


def _carved_radius(od: float, inside: float = 200.0, edge: float = 1 / 60) -> float:
    """Where a head-on ray into BallField's logistic edge has met optical depth `od`: the edge's
    integral is inside * edge * softplus((0.5 - r) / edge)."""
    x = math.log(math.expm1(od / (inside * edge)))
    return 0.5 - edge * x


def test_median_depth_through_a_grid_is_where_the_integral_reaches_the_optical_depth():
    ball = BallField()
    grid = Grid.around(np.array(SCENE.aabb_min, float), np.array(SCENE.aabb_max, float), 96)
    nx, ny, nz = grid.shape
    pts = torch.from_numpy(grid.points(0, nz)).float()
    log_sigma = torch.log(ball.density(pts).clamp(min=1e-30)).numpy().reshape(nx, ny, nz)
    cams = ring_cameras()
    for view in (0, 7, 12):
        depth = median_depths(log_sigma, grid.origin, grid.voxel, cams, view, 0.15)
        centre = depth[cams.height // 2 - 1:cams.height // 2 + 1, cams.width // 2 - 1:cams.width // 2 + 1]
        # The four pixels round the image centre look 0.6 pixel off the ball's centre: their rays
        # meet its edge within 1e-3 of head-on.
        assert np.all(np.abs(centre - (3.0 - _carved_radius(0.15))) < 0.2 * grid.cell)
        assert np.isinf(depth[0, 0])  # a corner ray passes the ball by


def test_median_depth_reads_each_axis_of_a_grid_that_is_not_a_cube():
    # A ball moved along one axis at a time, seen head-on from that axis, in a box whose sides
    # differ: the depth moves by the shift only when x, y and z are read as x, y and z.
    grid = Grid.around(np.array([-0.9, -1.0, -0.8]), np.array([1.0, 0.8, 0.9]), 80)
    assert len(set(grid.shape)) == 3
    nx, ny, nz = grid.shape
    pts = torch.from_numpy(grid.points(0, nz)).float()
    for axis, shift in enumerate((0.2, -0.15, 0.1)):
        centre = torch.zeros(3)
        centre[axis] = shift
        log_sigma = torch.log(BallField().density(pts - centre).clamp(min=1e-30)).numpy().reshape(nx, ny, nz)
        eye = np.zeros(3)
        eye[axis] = 3.0
        cams = Cameras(_look_at(eye)[None], np.array([[60.0, 60.0, 32.0, 24.0]], np.float32), 64, 48)
        depth = median_depths(log_sigma, grid.origin, grid.voxel, cams, 0, 0.15)
        middle = depth[23:25, 31:33]
        assert np.all(np.abs(middle - (3.0 - shift - _carved_radius(0.15))) < 0.2 * grid.cell), (axis, middle)


def test_carve_distance_is_signed_along_the_ray_and_never_blends_across_an_edge():
    cams = ring_cameras(width=4, height=4, focal=4.0)
    depth = torch.full((4, 4), 2.5)
    depth[:, :2] = math.inf  # the left half sees nothing
    c2w, intr = cams.c2w[12], cams.intrinsics[12]  # from above, looking down
    eye = c2w[:3, 3]
    # Points on the ray through the image centre (on the edge between the halves), in front of
    # and behind the surface: the nearer side's depth counts, not a blend toward inf.
    along = np.array([0.0, 0.0, -1.0])
    pts = torch.from_numpy(np.stack([eye + t * along for t in (2.0, 2.5, 3.0)]).astype(np.float32))
    d = carve_distance(pts, depth, c2w, intr, edge=0.1).numpy()
    assert d == pytest.approx([-0.5, 0.0, 0.5], abs=1e-4)
    outside = torch.tensor([[5.0, 0.0, 0.0]])  # far out of the view
    assert torch.isinf(carve_distance(outside, depth, c2w, intr, edge=0.1)).all()


def _mesh(field, cameras, **kw):
    opts = replace(MeshOptions(resolution=48, threshold=0.3, hidden=1e6, carve=0.15, carve_agree=1), **kw)
    return mesh_from_field(field, SCENE, opts, None, name="ball", cameras=cameras)


def test_fog_the_cameras_see_through_is_carved_and_the_surface_is_where_its_light_is_absorbed():
    field = BallWithFog()
    plain = _mesh(field, None)
    # The density rule alone keeps the blob and puts the ball out where its density reaches 0.3.
    assert plain.vertices[:, 2].max() > 0.8
    carved = _mesh(field, ring_cameras())
    voxel = carved.info["voxel"]
    assert carved.info["carving"]["views"] == 13 and carved.info["watertight"]
    assert carved.vertices[:, 2].max() < _carved_radius(0.15) + voxel
    r = np.linalg.norm(carved.vertices, axis=1)
    assert abs(np.median(r) - _carved_radius(0.15)) < 0.3 * voxel
    assert np.all(np.abs(carved.colours.astype(int) - np.round(np.array(RED) * 255)) <= 1)


def test_a_pocket_no_camera_sees_stays_filled_and_agreement_keeps_a_lone_view_from_carving():
    full = 4 / 3 * math.pi * 0.5**3
    m = _mesh(BallField(inside=2000.0, core=1.0), ring_cameras(), threshold=1000.0)
    assert m.trimesh().volume == pytest.approx(full, rel=0.03) and m.info["watertight"]
    # Only the camera from straight above sees through the blob to the ball: with two views
    # needed to agree, the blob above the ball is carved no deeper than the ring's views say.
    field = BallWithFog()
    one = _mesh(field, ring_cameras(), carve_views=13, carve_agree=1)
    two = _mesh(field, ring_cameras(), carve_views=13, carve_agree=2)
    assert two.info["carving"]["agree"] == 2
    assert two.trimesh().volume >= one.trimesh().volume - 1e-9


def test_views_are_picked_evenly_and_bad_carving_options_are_refused_by_name():
    assert pick_views(96, 4).tolist() == [0, 32, 63, 95] and pick_views(3, 32).tolist() == [0, 1, 2]
    cams = ring_cameras()
    for kw, text in (({"carve": 0.0}, "--carve must be a positive optical depth"),
                     ({"carve": math.nan}, "--carve must be a positive optical depth"),
                     ({"carve_views": 0}, "--carve-views must be at least 1"),
                     ({"carve_agree": 40, "carve_views": 32}, "--carve-agree must be in 1..32")):
        with pytest.raises(RadianceError, match=text):
            _mesh(BallField(), cams, **kw)


def test_a_field_the_cameras_see_through_everywhere_is_meshed_by_its_density_alone():
    # Fog of density 0.1 all through a ball: above the threshold, and transparent to every view
    # (optical depth 0.1 across it), as a barely trained field is.
    class Fog(BallField):
        def density(self, points: Tensor) -> Tensor:
            return torch.where(torch.linalg.norm(points, dim=-1) < 0.5, 0.1, 0.0)

    m = _mesh(Fog(), ring_cameras(), threshold=0.05)
    assert m.info["carving"]["undone"] == "the training cameras see through all of it"
    plain = _mesh(Fog(), None, threshold=0.05)
    assert m.info["watertight"] and len(m.faces) == len(plain.faces)
    assert "undone" not in _mesh(BallWithFog(), ring_cameras()).info["carving"]
