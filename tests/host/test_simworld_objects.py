"""The family of simulated objects: every member is a set of sound solids standing on the
turntable inside its recorded box, renders deterministically per seed, and each object carries
the property it is named for (thin parts, concavity, occlusion, fine print, gloss)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from hostd.cameras import make_camera
from hostd.config import CameraConfig, ConfigError, load
from hostd.geometry import RigGeometry, camera_to_world
from hostd.simworld import OBJECT_NAMES, RenderOptions, SimWorld, WorldError, make_object
from hostd.simworld.meshes import bar, box, lathe, tube
from hostd.simworld.scene import camera_rays
from hostd.simworld.surface import Albedo

G = RigGeometry()
TINY = G.camera.scaled(40, 30)
SMALL = G.camera.scaled(160, 120)
POSES = [(35.0, 20.0), (75.0, 130.0)]
HARD = [n for n in OBJECT_NAMES if n != "gear"]


@pytest.fixture(scope="module")
def worlds() -> dict[str, SimWorld]:
    return {name: SimWorld(make_object(name, 0)) for name in OBJECT_NAMES}


def test_the_family_has_the_gear_first_and_every_kind_of_hard_object():
    assert OBJECT_NAMES[0] == "gear"
    assert {"spokes", "lattice", "chair", "cup", "bowl", "assembly", "texture", "glossy"} <= set(OBJECT_NAMES)


def test_mesh_primitives_are_closed_outward_solids_of_the_right_volume():
    cases = [(box([0, 0, 0], [1, 2, 3]), 6.0), (bar([0, 0, 0], [0, 0, 10], 2.0, 64), math.pi * 4 * 10),
             (lathe([(1e-3, 0), (10, 0), (10, 5), (1e-3, 5)], 128), math.pi * 100 * 5)]
    s = np.linspace(0, math.pi, 30)
    cases.append((tube(np.stack([20 * np.cos(s), 20 * np.sin(s), 0 * s], 1), 1.0, 48), math.pi * 20 * math.pi))
    for (verts, faces), volume in cases:
        mesh = trimesh.Trimesh(verts, faces, process=True)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume == pytest.approx(volume, rel=0.02)
    with pytest.raises(ValueError, match="lo < hi"):
        box([0, 0, 0], [1, -1, 1])


@pytest.mark.parametrize("name", OBJECT_NAMES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_member_is_sound_solids_standing_on_the_turntable_inside_its_box(name, seed):
    obj = make_object(name, seed)
    assert obj.name == name and obj.seed == seed and obj.parts
    lo, hi = np.array(obj.bounds_m())
    for part in obj.parts:
        # Unmerged vertices: each primitive is checked as the closed surface it was built as
        # (merging would join the lattice's bars where their corners touch).
        mesh = trimesh.Trimesh(part.vertices, part.faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, part.name
        assert np.all(part.vertices >= lo - 1e-9) and np.all(part.vertices <= hi + 1e-9), part.name
    verts = np.concatenate([p.vertices for p in obj.parts])
    assert verts[:, 2].min() == pytest.approx(0.0, abs=1e-6)  # it stands on the table top
    assert np.hypot(verts[:, 0], verts[:, 1]).max() < obj.table_radius_mm / 1000
    assert np.abs(lo).max() < 0.1 and 0.02 < hi[2] < 0.13  # the gear's scale: within ~0.1 m


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_every_object_renders_with_a_mask_and_finite_depth_inside_its_box(worlds, name):
    world = worlds[name]
    lo, hi = (np.array(b) for b in world.object.bounds_m())
    for arc, table in POSES:
        c2w = camera_to_world(arc, table, G)
        f = world.render(c2w, TINY)
        on = f.alpha > 0
        assert 0.01 < on.mean() < 0.6, name
        assert np.isfinite(f.depth[on]).all()
        dirs = camera_rays(TINY).reshape(30, 40, 3)[on] @ c2w[:3, :3].T
        points = c2w[:3, 3] + dirs * f.depth[on][:, None]
        assert np.all(points >= lo - 1e-3) and np.all(points <= hi + 1e-3), name


@pytest.mark.parametrize("name", HARD)
def test_the_same_seed_gives_the_same_image_and_another_seed_another(name):
    c2w = camera_to_world(*POSES[0], G)
    opts = RenderOptions(noise_sigma=2.0)
    a = SimWorld(make_object(name, 3)).render(c2w, TINY, opts, seed=1)
    b = SimWorld(make_object(name, 3)).render(c2w, TINY, opts, seed=1)
    c = SimWorld(make_object(name, 4)).render(c2w, TINY, opts, seed=1)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.alpha, b.alpha)
    assert make_object(name, 3).params == make_object(name, 3).params != make_object(name, 4).params
    assert not np.array_equal(a.rgb, c.rgb)


def test_different_objects_give_different_images(worlds):
    c2w = camera_to_world(*POSES[0], G)
    masks = {name: w.render(c2w, TINY).alpha > 0 for name, w in worlds.items()}
    for i, a in enumerate(OBJECT_NAMES):
        for b in OBJECT_NAMES[i + 1:]:
            assert (masks[a] != masks[b]).mean() > 0.01, (a, b)


def test_an_unknown_object_or_a_bad_seed_is_refused_naming_the_choices():
    with pytest.raises(WorldError, match="unknown simulated object 'teapot'; choose one of: gear, spokes"):
        make_object("teapot")
    with pytest.raises(WorldError, match="non-negative integer"):
        make_object("cup", -1)


def test_the_gear_object_is_the_reference_gear_and_datasets_record_name_and_seed():
    from hostd.simworld import GearParams

    info = SimWorld.dataset_info(make_object("gear", 5))
    assert info["scene_aabb"] == [list(b) for b in GearParams.from_seed(5).bounds_m()]
    assert info["object"] == {"name": "gear", "seed": 5}
    assert SimWorld.dataset_info(GearParams())["object"] == {"name": "gear", "seed": 0}
    cup = SimWorld.dataset_info(make_object("cup", 2))
    assert cup["object"] == {"name": "cup", "seed": 2} and cup["scene_aabb"] == [list(b) for b in make_object("cup", 2).bounds_m()]


@pytest.mark.parametrize("name", ["spokes", "lattice", "chair"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_thin_parts_are_2_to_5_mm_and_show_at_160x120(name, seed):
    p = make_object(name, seed).params
    thin = {"spokes": "spoke_diameter_mm", "lattice": "bar_mm", "chair": "leg_mm"}[name]
    assert 2.0 <= p[thin] <= 5.0
    if seed == 0:  # a side view of the reference member: the thin parts leave holes in the mask
        f = SimWorld(make_object(name)).render(camera_to_world(80, 0 if name != "chair" else 60, G), SMALL)
        rows = f.alpha[f.alpha.any(axis=1)]
        gaps = [np.diff(np.flatnonzero(np.diff(r.astype(int)))) for r in rows]
        assert max(len(g) for g in gaps) >= 5  # many mask edges along some row: separate thin parts


def test_the_cup_and_bowl_show_their_inside_bottom_from_above(worlds):
    for name in ("cup", "bowl"):
        world = worlds[name]
        top = world.render(camera_to_world(0, 0, G), SMALL)
        # Straight down the axis the first hit is the inside bottom, far below the rim.
        centre = top.depth[58:62, 78:82]
        rim_depth = 0.615 - world.object.bounds_m()[1][2]  # the camera is 615 mm above the table
        assert (top.alpha[58:62, 78:82] == 255).all() and centre.min() > rim_depth + 0.03, name


def test_the_assembly_has_parts_in_front_of_parts():
    world = SimWorld(make_object("assembly"))
    c2w = camera_to_world(80, 0, G)  # the front: posts before the gear before the wall
    f = world.render(c2w, SMALL)
    on = f.alpha > 0
    # Along a row through the posts and the gear, depth jumps by more than 1 cm several times.
    row = 60
    d = f.depth[row][on[row]]
    assert (np.abs(np.diff(d)) > 0.01).sum() >= 4


def test_the_print_texture_changes_every_millimetre():
    obj = make_object("texture")
    albedo = Albedo(obj.parts[0].material)
    for z in (0.003, 0.015, 0.027):  # one line in each band (checker, stripes, dots) on the front
        x = np.arange(-0.04, 0.01, 0.0002)
        pts = np.stack([x, np.full_like(x, -0.025), np.full_like(x, z)], 1)
        lum = albedo(pts).mean(axis=1)
        flips = np.count_nonzero(np.abs(np.diff(lum)) > 0.1)
        assert flips / 50.0 > 0.3, z  # more than one ink edge per 3 mm along 50 mm


def test_gloss_is_a_per_material_property_with_a_highlight_that_moves_with_the_view():
    obj = make_object("glossy")
    matte = replace(obj, parts=tuple(replace(p, material=replace(p.material, specular=0.0)) for p in obj.parts))
    shiny, dull = SimWorld(obj), SimWorld(matte)
    assert obj.parts[0].material.specular > 0.5 and obj.parts[0].material.shininess > 60
    peaks = []
    for arc, table in [(30.0, 0.0), (30.0, 90.0), (70.0, 45.0)]:
        c2w = camera_to_world(arc, table, G)
        a, b = shiny.render(c2w, SMALL), dull.render(c2w, SMALL)
        # The darkest channel: white only where the highlight adds to the red paint.
        white_a, white_b = a.rgb.min(axis=2), b.rgb.min(axis=2)
        assert white_a[a.alpha > 0].max() > 200 and white_b[b.alpha > 0].max() < 80
        ys, xs = np.nonzero((white_a > 200) & (a.alpha > 0))
        peaks.append(view_point(c2w, a, ys, xs))
    # The highlight sits on different parts of the vase from different views.
    assert max(np.linalg.norm(p - q) for p in peaks for q in peaks) > 0.01


def view_point(c2w: np.ndarray, frame, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Mean world point of the given pixels of a SMALL render."""
    dirs = camera_rays(SMALL).reshape(120, 160, 3)[ys, xs] @ c2w[:3, :3].T
    return (c2w[:3, 3] + dirs * frame.depth[ys, xs][:, None]).mean(axis=0)


def test_smooth_parts_are_shaded_without_facets():
    # The vase's 128 facets would show as steps across a row; interpolated normals do not.
    world = SimWorld(make_object("glossy"))
    flat = SimWorld(replace(world.object, parts=tuple(replace(p, smooth=False) for p in world.object.parts)))
    c2w = camera_to_world(85.0, 0.0, G)
    big = G.camera.scaled(320, 240)
    a, b = world.render(c2w, big).rgb.astype(float), flat.render(c2w, big).rgb.astype(float)
    row_a, row_b = a[100, :, 0], b[100, :, 0]
    on = world.render(c2w, big).alpha[100] > 0
    assert np.abs(np.diff(np.diff(row_a[on]))).mean() < np.abs(np.diff(np.diff(row_b[on]))).mean()


def test_the_sim_camera_config_picks_the_object(tmp_path):
    path = tmp_path / "hostd.toml"
    path.write_text('[camera]\nobject = "cup"\nseed = 2\nwidth = 40\nheight = 30\n')
    cfg = load(path, tmp_path / "data")
    assert cfg.camera.object == "cup"
    cam = make_camera(cfg.camera, G)
    assert cam.scene_info()["object"] == {"name": "cup", "seed": 2}
    shot = cam.open().capture(*POSES[0])
    assert shot.alpha.any()
    assert make_camera(CameraConfig(kind="sim", width=40, height=30), G).scene_info()["object"]["name"] == "gear"
    path.write_text('[camera]\nobject = "teapot"\n')
    with pytest.raises(ConfigError, match="camera.object 'teapot' is not a simulated object; choose one of: gear"):
        load(path, tmp_path / "data")
