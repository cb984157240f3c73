"""The simulated world: the gear mesh is a sound solid, the renderer is a deterministic camera in
the rig's conventions, its options change pixels, and the synth poses cover the sphere."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from hostd.geometry import RigGeometry, camera_to_world, view_direction
from hostd.simworld import GearParams, RenderOptions, SimWorld, WorldError, camera_rays, gear_mesh, table_mesh
from hostd.planner import PlanError, min_angle_between_views, ring_holdouts, ring_poses
from hostd.simworld.texture import LATTICE, SolidNoise

G = RigGeometry()
SMALL = G.camera.scaled(160, 120)


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld()


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 17])
def test_every_gear_of_the_family_is_a_closed_outward_facing_solid(seed):
    p = GearParams.from_seed(seed)
    verts, faces = gear_mesh(p)
    mesh = trimesh.Trimesh(verts, faces, process=True)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    # Between the solid ring at the root radius and the one at the tip radius, minus the bore.
    t = p.thickness_mm / 1000
    ring = lambda r_out: math.pi * (r_out ** 2 - (p.bore_radius_mm / 1000) ** 2) * t  # noqa: E731
    assert 0.9 * ring(p.root_radius_mm / 1000) < mesh.volume < ring(p.tip_radius_mm / 1000)
    lo, hi = mesh.bounds
    np.testing.assert_allclose([lo[2], hi[2]], [0, t], atol=1e-9)
    assert hi[0] == pytest.approx(p.tip_radius_mm / 1000, rel=0.02)
    table = trimesh.Trimesh(*table_mesh(p))
    assert table.is_watertight and table.volume > 0 and table.bounds[1][2] == pytest.approx(0.0)


def test_seeds_draw_different_gears_and_seed_0_is_the_reference():
    assert GearParams.from_seed(0) == GearParams()
    drawn = [GearParams.from_seed(s) for s in range(1, 9)]
    assert len({p.teeth for p in drawn}) > 3
    assert len({p.colour_a for p in drawn}) == len(drawn)
    assert GearParams.from_seed(5) == GearParams.from_seed(5)


def test_impossible_gear_parameters_are_refused_with_the_reason():
    with pytest.raises(WorldError, match="teeth"):
        GearParams(teeth=3)
    with pytest.raises(WorldError, match="bore"):
        GearParams(bore_radius_mm=58.0)
    with pytest.raises(WorldError, match="chamfer"):
        GearParams(chamfer_mm=6.0)


def test_render_is_deterministic_per_seed(world):
    c2w = camera_to_world(50, 30)
    noisy = RenderOptions(noise_sigma=3.0, exposure_jitter_stops=0.3)
    a = world.render(c2w, SMALL, noisy, seed=4)
    b = world.render(c2w, SMALL, noisy, seed=4)
    c = world.render(c2w, SMALL, noisy, seed=5)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.alpha, b.alpha)
    assert not np.array_equal(a.rgb, c.rgb)
    other = SimWorld.from_seed(3).render(c2w, SMALL)
    assert not np.array_equal(world.render(c2w, SMALL).rgb, other.rgb)


def test_top_view_shows_the_gear_centred_with_a_bore_and_a_sensible_coverage(world):
    f = world.render(camera_to_world(0, 0), SMALL)
    assert f.rgb.shape == (120, 160, 3) and f.rgb.dtype == np.uint8
    assert f.alpha.shape == (120, 160) and set(np.unique(f.alpha)) <= {0, 255}
    cover = (f.alpha > 0).mean()
    assert 0.10 < cover < 0.40
    ys, xs = np.nonzero(f.alpha)
    assert xs.mean() == pytest.approx(79.5, abs=1.5) and ys.mean() == pytest.approx(59.5, abs=1.5)
    assert f.alpha[60, 80] == 0  # the bore: looking through it at the turntable
    # The gear's depth is the camera height above its top face (600 mm above the arc centre).
    assert f.depth[ys, xs].min() == pytest.approx(0.615 - 0.024, abs=2e-3)
    assert np.isinf(f.depth[0, 0])  # the corner sees the room


def test_front_view_is_upright_with_the_turntable_below_the_gear(world):
    f = world.render(camera_to_world(85, 0), SMALL)
    gear_rows = np.nonzero(f.alpha.any(axis=1))[0]
    assert 0.02 < (f.alpha > 0).mean() < 0.25
    table = (f.depth < 1.0) & (f.alpha == 0)  # hits that are not the gear: the turntable
    table_rows = np.nonzero(table.any(axis=1))[0]
    assert table_rows.max() > gear_rows.max()  # the table reaches below the gear in the image


def test_gear_pixels_are_textured_and_the_room_is_white(world):
    f = world.render(camera_to_world(30, 10), SMALL)
    gear = f.rgb[f.alpha > 0].astype(float)
    assert gear.mean(axis=1).std() > 12  # texture contrast for feature matching
    background = f.rgb[np.isinf(f.depth)]
    assert np.all(background == round(world.background[0] * 255))


def test_noise_and_exposure_options_change_pixels(world):
    c2w = camera_to_world(40, 60)
    clean = world.render(c2w, SMALL).rgb.astype(int)
    noisy = world.render(c2w, SMALL, RenderOptions(noise_sigma=4.0), seed=1).rgb.astype(int)
    diff = noisy - clean
    assert 2.5 < diff.std() < 5.0 and abs(diff.mean()) < 0.5
    dark = world.render(c2w, SMALL, RenderOptions(exposure=0.5)).rgb.astype(int)
    assert dark.mean() == pytest.approx(0.5 * clean.mean(), rel=0.03)
    jitter = [world.render(c2w, SMALL, RenderOptions(exposure_jitter_stops=0.5), seed=s).exposure for s in range(6)]
    assert len(set(jitter)) == 6 and all(0.1 < e < 10 for e in jitter)


def test_supersampling_gives_soft_alpha_edges(world):
    f = world.render(camera_to_world(20, 0), SMALL, RenderOptions(supersample=2))
    partial = ((f.alpha > 0) & (f.alpha < 255)).sum()
    assert partial > 50


def test_rays_follow_the_pixel_centre_convention_and_distortion():
    rays = camera_rays(SMALL).reshape(120, 160, 3)
    # The principal point (80, 60) is the corner between four pixels: rays there straddle -z.
    centre = rays[59:61, 79:81].reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(centre / np.linalg.norm(centre), [0, 0, -1], atol=1e-6)
    assert rays[0, -1, 0] > 0 and rays[0, -1, 1] > 0  # top-right pixel: +x right, +y up
    half_fov = math.degrees(math.atan2(-rays[60, -1, 0] / rays[60, -1, 2], 1.0))
    assert half_fov == pytest.approx(15.0 - 0.5 * 30 / 160, abs=0.05)
    from dataclasses import replace

    barrel = camera_rays(replace(SMALL, k1=-0.3)).reshape(120, 160, 3)
    # Barrel distortion squeezes the edges, so the undistorted corner ray points further out.
    assert abs(barrel[0, 0, 0] / barrel[0, 0, 2]) > abs(rays[0, 0, 0] / rays[0, 0, 2])
    np.testing.assert_allclose(barrel[59:61, 79:81], rays[59:61, 79:81], atol=1e-4)


def test_a_bad_pose_is_refused(world):
    bad = camera_to_world(0, 0)
    bad[0, 3] = np.nan
    with pytest.raises(WorldError, match="finite 4x4"):
        world.render(bad, SMALL)
    with pytest.raises(WorldError, match="supersample"):
        RenderOptions(supersample=9)


def test_solid_noise_does_not_repeat_at_its_lattice_period():
    noise = SolidNoise(0)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-80, 80, size=(4000, 3))
    v = noise(pts)
    assert 0.0 <= v.min() and v.max() <= 1.0 and v.std() > 0.05
    for k, cell in enumerate(noise.cells_mm):
        # One octave alone repeats along its own (rotated) lattice axis; the sum does not.
        period = LATTICE * noise.rotations[k][0] * cell * cell  # rotations hold R / cell
        np.testing.assert_allclose(noise.octave(k, pts + period), noise.octave(k, pts), atol=2e-3)
        assert np.corrcoef(noise(pts + period), v)[0, 1] < 0.6
    assert np.array_equal(SolidNoise(0)(pts), v) and not np.array_equal(SolidNoise(1)(pts), v)


@pytest.mark.parametrize("n", [3, 8, 24, 61])
def test_ring_poses_give_n_views_inside_the_limits_around_the_whole_object(n):
    poses = ring_poses(n, G)
    assert len(poses) == n and len(set(poses)) == n
    for arc, table in poses:
        G.limits.check(arc, table)
    az = sorted(math.degrees(math.atan2(*camera_to_world(a, t)[1::-1, 3])) % 360 for a, t in poses)
    gaps = np.diff(az + [az[0] + 360])
    assert gaps.max() <= 360 / max(3, n // 4) + 1e-6


@pytest.mark.parametrize("n", [6, 24, 100])
def test_holdout_views_are_away_from_every_grid_view(n):
    grid = ring_poses(n, G)
    held = ring_holdouts(5, G, n_grid=n)
    assert len(held) == 5
    for arc, table in held:
        G.limits.check(arc, table)
    assert min_angle_between_views(held, grid, G) > 5.0
    d = np.array([view_direction(camera_to_world(a, t)) for a, t in held])
    assert (d @ d.T - np.eye(5)).max() < 0.999  # distinct from each other too
    with pytest.raises(PlanError):
        ring_poses(2, G)


def test_colmap_registers_every_view_of_a_ring_and_agrees_with_the_poses(tmp_path):
    """An independent oracle: structure from motion on the rendered images finds the rotations
    the kinematics claim (and a wrong turntable sign disagrees by tens of degrees)."""
    from hostd.dataset import DatasetWriter, colmap_rotations, load_dataset, rotation_disagreement_deg
    from hostd.geometry import rig_angles_for_view

    cam = G.camera.scaled(320, 240)
    world = SimWorld()
    writer = DatasetWriter.open(tmp_path / "ring", cam)
    for i in range(36):  # 10 degrees apart at 60 degrees from vertical, both sides of the arc
        arc, table = rig_angles_for_view(10.0 * i, 60.0, G)
        c2w = camera_to_world(arc, table, G)
        writer.add_frame(world.render(c2w, cam, RenderOptions(noise_sigma=1.0), seed=i).rgb, c2w, arc=arc, table=table,
                         flush=False)
    writer.finish()
    ds = load_dataset(tmp_path / "ring")
    rotations = colmap_rotations(ds, tmp_path / "colmap")
    assert len(rotations) >= 34
    poses = {f.file_path: f.transform_matrix for f in ds.frames}
    assert rotation_disagreement_deg(poses, rotations) < 4.0
    wrong = {f.file_path: camera_to_world(f.arcscan["arc"], -f.arcscan["table"], G, check_limits=False)
             for f in ds.frames}
    assert rotation_disagreement_deg(wrong, rotations) > 20.0
