"""The Raymarcher's parts (trilinear lookup, LSTM cell, march) against torch references and geometry,
and its fit on a frozen field."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from preview_fixtures import RADIUS, SCENE, SphereField, fitted, orbit_rays, small_marcher_config, sphere_field  # noqa: F401
from radiance.distill import as_point_field, build_feature_volume, load_raymarcher, save_raymarcher
from radiance.errors import RadianceError
from radiance.renderers.avr import render_volume_uniform
from radiance.renderers.raymarcher import LSTMCell, Raymarcher, render_raymarcher, trilinear


def test_trilinear_matches_grid_sample_with_aligned_corners():
    torch.manual_seed(0)
    r, c = 7, 3
    grid = torch.randn(c, r, r, r)  # (C, z, y, x)
    table = grid.permute(1, 2, 3, 0).reshape(-1, c)  # flat index z * R^2 + y * R + x
    x = torch.rand(500, 3)
    x[:5] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.0, 0.5], [0.999999, 0.5, 0.0], [0.5, 1.0, 1.0]])
    ours = trilinear(table, r, x)
    ref = F.grid_sample(grid[None], (x * 2 - 1).view(1, -1, 1, 1, 3), align_corners=True, mode="bilinear")
    assert torch.allclose(ours, ref.view(c, -1).T, atol=1e-5)


def test_lstm_cell_matches_torch_lstm_cell():
    torch.manual_seed(0)
    ours = LSTMCell(5, 8)
    ref = torch.nn.LSTMCell(5, 8)
    with torch.no_grad():
        ref.weight_ih.copy_(ours.x2g.weight)
        ref.bias_ih.copy_(ours.x2g.bias)
        ref.weight_hh.copy_(ours.h2g.weight)
        ref.bias_hh.zero_()
    x, h, c = torch.randn(4, 5), torch.randn(4, 8), torch.randn(4, 8)
    h1, c1 = ours(x, h, c)
    h2, c2 = ref(x, (h, c))
    assert torch.allclose(h1, h2, atol=1e-6) and torch.allclose(c1, c2, atol=1e-6)


def test_untrained_march_lands_on_the_occupancy_boundary(sphere_field):
    cfg = small_marcher_config()
    marcher = Raymarcher(SCENE, build_feature_volume(sphere_field, SCENE, cfg), cfg)
    o = torch.tensor([[3.0, 0.0, 0.0], [0.0, -2.5, 0.3], [1.5, 1.5, 1.5]])
    d = -o / torch.linalg.norm(o, dim=-1, keepdim=True)
    with torch.no_grad():
        m = marcher.march(o, d)
    # Rays toward the centre meet the occupied region |o| - r_occ away, where r_occ is the radius at
    # which the sphere's soft edge reaches the occupancy threshold (what the grid distils).
    voxel = 2.0 / (cfg.grid - 1)
    thr = -math.log(1.0 - cfg.occupancy_alpha) / voxel
    r_occ = RADIUS - math.log(thr / (200.0 - thr)) / 60.0
    true_t = torch.linalg.norm(o, dim=-1) - r_occ
    # Within a voxel, plus half a voxel for the jittered max that dilates the occupied region.
    assert torch.all((m["t"] - true_t).abs() < 1.5 * voxel), (m["t"], true_t)


def test_rays_that_miss_the_box_get_the_background_and_far_depth(sphere_field):
    cfg = small_marcher_config()
    marcher = Raymarcher(SCENE, build_feature_volume(sphere_field, SCENE, cfg), cfg)
    o = torch.tensor([[3.0, 3.0, 0.0], [0.0, 0.0, 4.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # pointing away from the box
    bg = torch.tensor([0.2, 0.4, 0.6])
    with torch.no_grad():
        out = render_raymarcher(sphere_field, marcher, o, d, bg)
    assert torch.allclose(out["rgb"], bg.expand(2, 3))
    assert torch.all(out["opacity"] == 0) and torch.all(out["depth"] == SCENE.far)


def test_fit_brings_depth_and_colour_close_to_the_frozen_field(sphere_field, fitted):
    marcher, parts = fitted
    assert all(p.requires_grad for p in sphere_field.parameters()), "fit must restore requires_grad"
    o, d, _ = orbit_rays(2, 32, 24, seed=7)  # views not fitted on
    bg = torch.ones(3)
    with torch.no_grad():
        ref = render_volume_uniform(sphere_field, SCENE, o, d, 256, bg)
        out = render_raymarcher(sphere_field, marcher, o, d, bg)
    fg = ref["opacity"] > 0.5
    depth_err = (out["depth"][fg] - ref["depth"][fg]).abs().mean()
    mse = torch.mean((out["rgb"] - ref["rgb"]) ** 2)
    assert depth_err < 0.04, depth_err  # under half a feature-volume voxel (0.087)
    assert -10 * math.log10(float(mse)) > 25.0
    assert torch.all(out["depth"] >= SCENE.near) and torch.all(out["depth"] <= SCENE.far)


def test_fit_leaves_the_field_parameters_unchanged():
    from radiance.distill import FitConfig, fit_raymarcher

    field = SphereField(seed=3)
    before = {k: v.clone() for k, v in field.state_dict().items()}
    o, d, _ = orbit_rays(2, 16, 12)
    fit_raymarcher(field, SCENE, o, d, torch.rand(o.shape[0], 3), torch.ones(3), small_marcher_config(),
                   FitConfig(iterations=5, batch=64, pool=384, teacher_samples=16, colour_iterations=5, colour_batch=64))
    for k, v in field.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_saved_raymarcher_round_trips_and_a_damaged_file_is_a_clear_error(sphere_field, fitted, tmp_path):
    marcher, _ = fitted
    assert marcher.colour is not None  # the default fit gives the Raymarcher its own colour copy
    path = tmp_path / "previews" / "raymarcher.pt"
    save_raymarcher(path, marcher, {"fit_s": 1.0})
    loaded, stats = load_raymarcher(path, sphere_field)
    o, d, _ = orbit_rays(1, 8, 6)
    bg = torch.ones(3)
    with torch.no_grad():
        assert torch.equal(loaded.march(o, d)["t"], marcher.march(o, d)["t"])
        assert torch.equal(render_raymarcher(sphere_field, loaded, o, d, bg)["rgb"],
                           render_raymarcher(sphere_field, marcher, o, d, bg)["rgb"])
    assert stats == {"fit_s": 1.0}
    assert loaded.config.mix_reach == marcher.config.mix_reach
    # A fit saved before mix_reach existed read its second colour at the window's back end: so it loads.
    old = torch.load(path, weights_only=True)
    del old["config"]["mix_reach"]
    torch.save(old, tmp_path / "old.pt")
    assert load_raymarcher(tmp_path / "old.pt", sphere_field)[0].config.mix_reach == 0.0
    with pytest.raises(RadianceError, match="load it with the run's field"):
        load_raymarcher(path)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(RadianceError, match="not a usable Raymarcher checkpoint"):
        load_raymarcher(path, sphere_field)
    with pytest.raises(RadianceError, match="no fitted Raymarcher"):
        load_raymarcher(tmp_path / "missing.pt")


def test_colour_copy_tunes_its_tables_and_layers_and_leaves_the_field_alone(sphere_field, fitted):
    marcher, _ = fitted
    copy = dict(marcher.colour.named_parameters())
    original = dict(sphere_field.named_parameters())
    assert not torch.equal(copy["encoding.table"], original["encoding.table"])  # the features adapted
    assert not torch.equal(copy["head.weight"], original["head.weight"])  # and the decoder
    assert copy["encoding.table"].data_ptr() != original["encoding.table"].data_ptr()


def test_carved_free_space_clears_what_rays_cross_and_keeps_the_sphere(sphere_field):
    from radiance.distill import carved_free_space, teacher_targets

    r = 24
    o, d, _ = orbit_rays(8, 24, 18)
    bg = torch.ones(3)
    free = carved_free_space(SCENE, r, o, d, teacher_targets(sphere_field, SCENE, o, d, 128, bg))
    grid = torch.linspace(-1.0, 1.0, r)
    zz, yy, xx = torch.meshgrid(grid, grid, grid, indexing="ij")
    radius = torch.sqrt(xx**2 + yy**2 + zz**2).reshape(-1)
    assert not bool(free[radius < RADIUS - 0.05].any())  # nothing inside the sphere is carved
    shell = (radius > RADIUS + 0.15) & (radius < RADIUS + 0.35)
    assert float(free[shell].float().mean()) > 0.6, float(free[shell].float().mean())


def test_carved_distance_is_finer_than_a_voxel(sphere_field):
    """The feature volume's distance channel, built from the teacher's surface points, is the
    distance to the sphere to well under a voxel near the surface."""
    from radiance.distill import teacher_targets

    cfg = small_marcher_config()
    o, d, _ = orbit_rays(12, 64, 48)  # dense enough that the surface points are closer than a voxel
    seen = teacher_targets(sphere_field, SCENE, o, d, 128, torch.ones(3))
    depth, opacity = seen.depth, seen.opacity
    vol = build_feature_volume(sphere_field, SCENE, cfg, teacher=(o, d, seen))
    r = cfg.grid
    grid = torch.linspace(-1.0, 1.0, r)
    zz, yy, xx = torch.meshgrid(grid, grid, grid, indexing="ij")
    radius = torch.sqrt(xx**2 + yy**2 + zz**2).reshape(-1)
    sdf = vol.fixed[:, 1]
    # The surface the teacher renders: its median depth lies where the soft edge turns opaque,
    # a little outside RADIUS.
    opaque = opacity > 0.5
    surface_r = float(torch.linalg.norm(o[opaque] + depth[opaque, None] * d[opaque], dim=-1).median())
    assert RADIUS < surface_r < RADIUS + 0.05
    near_surface = (radius - surface_r).abs() < 0.15
    voxel = 2.0 / (r - 1)
    # Outside, distance to the surface the teacher saw (its upper half is what the ring of cameras sees).
    seen = near_surface & (sdf > 0) & (zz.reshape(-1) > 0.1)
    assert seen.sum() > 20
    err = (sdf[seen] - (radius[seen] - surface_r)).abs()
    assert float(err.median()) < 0.25 * voxel, float(err.median())


def test_point_field_adapter_rejects_a_model_without_point_queries():
    with pytest.raises(RadianceError, match="offers no point queries"):
        as_point_field(torch.nn.Linear(3, 3))


class _CountingField(torch.nn.Module):
    """The sphere field, counting the points its colour is asked for."""

    def __init__(self, field: torch.nn.Module) -> None:
        super().__init__()
        self.field, self.points = field, 0

    def density(self, points):
        return self.field.density(points)

    def query(self, points, directions):
        self.points += points.shape[0]
        return self.field.query(points, directions)


def test_skipping_empty_rays_asks_the_field_only_about_the_rest_and_changes_almost_nothing(sphere_field, fitted):
    from radiance.renderers.raymarcher import rays_to_mix, rays_to_render

    marcher, _ = fitted
    o, d, _ = orbit_rays(2, 32, 24, seed=5)
    bg = torch.tensor([0.2, 0.4, 0.6])
    colour = marcher.colour  # the fit gave the Raymarcher its own copy of the field to read colour from
    assert colour is not None
    counting = _CountingField(colour)
    with torch.no_grad():
        full = render_raymarcher(sphere_field, marcher, o, d, bg)
        marcher.colour = counting
        try:
            skipped = render_raymarcher(sphere_field, marcher, o, d, bg, skip_empty=True)
        finally:
            marcher.colour = colour
        m = marcher.march(o, d)
        keep, index = rays_to_render(m, marcher.config.skip_below)
        grazing = rays_to_mix(m, keep)
    assert 0 < int(keep.sum()) < o.shape[0]  # the sphere fills part of each view
    # One read per kept ray, and a second on the kept rays that graze (mix_colours).
    assert counting.points == int(keep.sum()) + grazing.shape[0] and torch.equal(index, torch.nonzero(keep)[:, 0])
    # Kept rays render as before; a skipped one is the background, which its opacity under
    # skip_below kept within skip_below of the full render.
    assert torch.allclose(skipped["rgb"][keep], full["rgb"][keep], atol=1e-6)
    assert torch.allclose(skipped["rgb"][~keep], bg.expand(int((~keep).sum()), 3))
    assert float((skipped["rgb"] - full["rgb"]).abs().max()) <= marcher.config.skip_below + 1e-6
    assert torch.all(skipped["depth"][~keep] == SCENE.far) and torch.all(skipped["opacity"][~keep] == 0)


def test_colour_polish_lowers_the_image_loss_and_moves_only_the_colour_copy(sphere_field, fitted):
    import copy

    from radiance.distill import FitConfig, polish_colour

    marcher = copy.deepcopy(fitted[0])  # the session's fitted marcher stays as it is
    # The mix head trains with the copy (on the image at the march's points); the march stays.
    march_before = {k: v.clone() for k, v in marcher.state_dict().items() if not k.startswith(("colour.", "mix_head."))}
    field_before = {k: v.clone() for k, v in sphere_field.state_dict().items()}
    o, d, _ = orbit_rays(3, 32, 24, seed=9)
    bg = torch.ones(3)
    with torch.no_grad():
        target = render_volume_uniform(sphere_field, SCENE, o, d, 256, bg)["rgb"]

    def image_mse() -> float:
        with torch.no_grad():
            out = render_raymarcher(sphere_field, marcher, o, d, bg, skip_empty=True)
        return float(torch.mean((out["rgb"] - target) ** 2))

    before = image_mse()
    parts = polish_colour(marcher, o, d, target, bg, FitConfig(colour_iterations=150, colour_batch=1024, log_every=10))
    after = image_mse()
    assert after < 0.7 * before, (before, after)
    assert parts["mse"] < before
    for k, v in marcher.state_dict().items():
        if not k.startswith(("colour.", "mix_head.")):
            assert torch.equal(v, march_before[k]), k  # the march (depth, opacity) is left alone
    for k, v in sphere_field.state_dict().items():
        assert torch.equal(v, field_before[k]), k
    # Nothing to polish without a copy, or with no steps.
    assert polish_colour(marcher, o, d, target, bg, FitConfig(colour_iterations=0)) == {}


class _PlateBeforeWall(torch.nn.Module):
    """A half-transparent plate (x in [0.27, 0.33], about half the light) in front of an opaque wall
    (x < -0.4): what a thin part in front of a surface, or a cup's rim before its floor, is to a ray."""

    def density(self, points: torch.Tensor) -> torch.Tensor:
        x = points[:, 0]
        plate = ((x - 0.3).abs() < 0.03).float() * 12.0
        wall = (x < -0.4).float() * 200.0
        return plate + wall

    def query(self, points: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.density(points), torch.full_like(points, 0.5)


def _rays_along_minus_x(n: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    yz = (torch.rand(n, 2, generator=g) - 0.5) * 1.2
    o = torch.cat([torch.full((n, 1), 3.0), yz], dim=-1)
    d = torch.tensor([[-1.0, 0.0, 0.0]]).expand(n, 3).contiguous()
    return o, d


def test_teacher_depth_lies_on_a_surface_where_the_expected_depth_falls_between_two():
    from radiance.distill import teacher_targets

    field, (o, d) = _PlateBeforeWall(), _rays_along_minus_x()
    seen = teacher_targets(field, SCENE, o, d, 512, torch.ones(3))
    x_depth = o[:, 0] - seen.depth
    x_front = o[:, 0] - seen.front
    x_expected = o[:, 0] - render_volume_uniform(field, SCENE, o, d, 512, torch.ones(3))["depth"]
    assert bool(((x_expected > -0.35) & (x_expected < 0.2)).all())  # the expected depth: empty space
    on_plate = (x_depth - 0.3).abs() < 0.04
    on_wall = (x_depth < -0.39) & (x_depth > -0.45)
    assert bool((on_plate | on_wall).all()), x_depth
    assert bool(((x_front - 0.33).abs() < 0.02).all())  # the first matter the ray meets
    assert bool((seen.opacity > 0.99).all())


def test_carving_stops_at_a_thin_part_instead_of_clearing_it():
    from radiance.distill import carved_free_space, teacher_targets

    r = 24
    field = _PlateBeforeWall()
    o, d = _rays_along_minus_x(4096)
    free = carved_free_space(SCENE, r, o, d, teacher_targets(field, SCENE, o, d, 512, torch.ones(3)))
    grid = torch.linspace(-1.0, 1.0, r)
    zz, yy, xx = torch.meshgrid(grid, grid, grid, indexing="ij")
    x, inside = xx.reshape(-1), ((yy.abs() < 0.5) & (zz.abs() < 0.5)).reshape(-1)
    assert float(free[inside & (x > 0.5)].float().mean()) > 0.9  # in front of the plate: carved
    assert not bool(free[inside & ((x - 0.3).abs() < 0.03)].any())  # the plate itself: kept
    assert not bool(free[inside & (x < 0.2)].any())  # nothing behind it is cleared by these rays


def test_a_bounded_march_cannot_step_past_a_thin_part_however_hard_it_is_pushed():
    """Sphere tracing over-relaxed by a gain of 2 leaps past the plate on its first step (and on
    into the wall, from where it bounces back to the box entry); bounded, the same march stops
    at the plate."""
    from dataclasses import replace

    from radiance.distill import teacher_targets

    field = _PlateBeforeWall()
    o, d = _rays_along_minus_x(4096)
    seen = teacher_targets(field, SCENE, o, d, 512, torch.ones(3))
    centre = (o[:, 1:].abs() < 0.4).all(dim=-1)  # rays well inside the carved column
    probe_o, probe_d = o[centre][:256], d[centre][:256]
    ends = {}
    for bounded in (False, True):
        cfg = replace(small_marcher_config(), bounded=bounded)
        marcher = Raymarcher(SCENE, build_feature_volume(field, SCENE, cfg, teacher=(o, d, seen)), cfg)
        with torch.no_grad():
            marcher.gain.fill_(2.0)
            ends[bounded] = probe_o[:, 0] - marcher.march(probe_o, probe_d)["t"]  # x where the march ends
    at_plate = {k: (v - 0.3).abs() < 0.12 for k, v in ends.items()}
    assert float(at_plate[False].float().mean()) < 0.5, ends[False]
    assert bool(at_plate[True].all()), ends[True]


def test_a_training_march_reads_the_volume_in_two_parts_with_the_same_values_and_gradients(sphere_field):
    """While the learned channels train, the march reads fixed and learned channels apart (a
    cheaper backward); it must give what one concatenated table gives, gradients included."""
    volume = build_feature_volume(sphere_field, SCENE, small_marcher_config())
    with torch.no_grad():
        volume.learned.normal_()
    points = torch.rand(300, 3) * (torch.tensor(SCENE.aabb_max) - torch.tensor(SCENE.aabb_min)) + torch.tensor(SCENE.aabb_min)
    parts = volume.table()
    assert isinstance(parts, tuple)  # grad is on and the learned channels train
    split = volume.lookup(parts, points)
    (split ** 2).sum().backward()
    grad_split = volume.learned.grad.clone()
    volume.learned.grad = None
    whole = volume.lookup(torch.cat([volume.fixed, volume.learned], dim=-1), points)
    (whole ** 2).sum().backward()
    assert torch.allclose(split, whole) and torch.allclose(grad_split, volume.learned.grad)
    with torch.no_grad():
        assert torch.is_tensor(volume.table())  # what an exported graph reads: one table


def test_the_teacher_renders_only_teacher_rays_of_the_pool(monkeypatch):
    """FitConfig.teacher_rays: the field renders that many of the pool's rays for the march's
    targets and the carving; the polish still sees the whole pool."""
    import radiance.distill as distill

    seen_counts = []
    real = distill.teacher_targets

    def counting(field, scene, origins, *args, **kwargs):
        seen_counts.append(origins.shape[0])
        return real(field, scene, origins, *args, **kwargs)

    monkeypatch.setattr(distill, "teacher_targets", counting)
    polished = []
    real_polish = distill.polish_colour
    monkeypatch.setattr(distill, "polish_colour", lambda m, o, *a, **k: polished.append(o.shape[0]) or real_polish(m, o, *a, **k))
    field = SphereField(seed=3)
    o, d, _ = orbit_rays(2, 16, 12)
    fit = distill.FitConfig(iterations=3, batch=64, pool=384, teacher_rays=100, teacher_samples=16,
                            colour_iterations=2, colour_batch=64)
    distill.fit_raymarcher(field, SCENE, o, d, torch.rand(o.shape[0], 3), torch.ones(3), small_marcher_config(), fit)
    assert seen_counts == [100] and polished == [384]


class _RedPlateBeforeBlueWall(_PlateBeforeWall):
    """The plate before the wall, each with its own colour (a ray's colour blends the two), the
    plate's density `plate` (12: about half the light)."""

    def __init__(self, plate: float = 12.0) -> None:
        super().__init__()
        self.plate = plate

    def density(self, points: torch.Tensor) -> torch.Tensor:
        x = points[:, 0]
        return ((x - 0.3).abs() < 0.03).float() * self.plate + (x < -0.4).float() * 200.0

    def query(self, points: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = points[:, 0:1]
        red, blue = torch.tensor([0.9, 0.1, 0.1]), torch.tensor([0.1, 0.1, 0.9])
        return self.density(points), torch.where(x > 0.0, red, blue)


@pytest.mark.parametrize("plate", (8.0, 20.0))
def test_the_teacher_splits_each_rays_light_around_its_median_depth(plate):
    from radiance.distill import teacher_targets

    field, (o, d) = _RedPlateBeforeBlueWall(plate), _rays_along_minus_x()
    seen = teacher_targets(field, SCENE, o, d, 512, torch.ones(3), split=True)
    plate_light = 1.0 - math.exp(-plate * 0.06)
    x_depth = o[:, 0] - seen.depth
    if plate_light < 0.5:  # the median on the wall: the plate's light lies in front, on the plate
        assert bool((x_depth < -0.39).all()), x_depth
        assert bool(((seen.front_share - plate_light).abs() < 0.03).all()), seen.front_share
        assert bool(((o[:, 0] - seen.front_at - 0.3).abs() < 0.02).all())
        assert bool((seen.back_share < 0.01).all())
    else:  # the median on the plate: the wall's light lies behind it, at the wall's face
        assert bool(((x_depth - 0.3).abs() < 0.04).all()), x_depth
        assert bool(((seen.back_share - (1.0 - plate_light)).abs() < 0.05).all()), seen.back_share
        assert bool(((o[:, 0] - seen.back_at + 0.41).abs() < 0.03).all())
    assert bool((seen.front_share + seen.back_share <= 1.0 + 1e-5).all())
    plain = teacher_targets(field, SCENE, o, d, 512, torch.ones(3))  # no split asked: none computed
    assert torch.equal(plain.depth, seen.depth) and not bool(plain.front_share.any() or plain.back_share.any())


def _blending_marcher(field, cfg=None):
    from radiance.renderers.raymarcher import RaymarcherConfig

    cfg = cfg or RaymarcherConfig(hidden=8, steps=6, grid=24, blend_head=True, mix_head=False)
    marcher = Raymarcher(SCENE, build_feature_volume(field, SCENE, cfg), cfg).eval()
    with torch.no_grad():  # a third of the light in front, at the point and behind, 0.2 box sides off
        last = marcher.blend_head[2]
        last.weight.zero_()
        last.bias[:3].zero_()
        last.bias[3:].fill_(math.log(math.expm1(0.2 / 0.1)))
    return marcher


def test_an_untrained_blend_head_reads_one_colour_and_a_blending_one_mixes_three_reads(sphere_field):
    from radiance.renderers.raymarcher import RaymarcherConfig

    cfg = RaymarcherConfig(hidden=8, steps=6, grid=24, blend_head=True, mix_head=False)
    assert not RaymarcherConfig().blend_head  # opt-in
    o, d, _ = orbit_rays(1, 24, 16, seed=3)
    bg = torch.ones(3)
    fresh = Raymarcher(SCENE, build_feature_volume(sphere_field, SCENE, cfg), cfg).eval()
    with torch.no_grad():
        one = render_raymarcher(sphere_field, fresh, o, d, bg, blend=False)
        assert torch.equal(render_raymarcher(sphere_field, fresh, o, d, bg)["rgb"], one["rgb"])
        marcher = _blending_marcher(sphere_field, cfg)
        out = render_raymarcher(sphere_field, marcher, o, d, bg)
        m = marcher.march(o, d)
        reach = m["blend_reach"]
        assert torch.allclose(reach, torch.full_like(reach, 0.2 * marcher.unit), rtol=1e-4)
        t_f = torch.maximum(m["t"] - reach[:, 0], m["t0"])
        t_b = torch.minimum(m["t"] + reach[:, 1], m["t1"])
        cols = [sphere_field.query(o + t.unsqueeze(-1) * d, d)[1] for t in (t_f, m["t"], t_b)]
        op = m["opacity"].unsqueeze(-1)
        want = torch.where(m["hit"].unsqueeze(-1), op * sum(cols) / 3.0 + (1.0 - op) * bg, bg)
        assert torch.allclose(out["rgb"], want, atol=1e-6)
        assert (out["rgb"] - one["rgb"]).abs().max() > 0.05  # the blend changed something
        skipped = render_raymarcher(sphere_field, marcher, o, d, bg, skip_empty=True)
        kept = skipped["opacity"] > 0
        assert torch.allclose(skipped["rgb"][kept], out["rgb"][kept], atol=1e-6)


def test_the_blend_head_learns_the_teachers_split_and_the_polish_blends_the_colours():
    """A plate before a wall of another colour: the fitted head says how the light is shared and
    where; the colour polish then fits the copy's three reads, and the render lands near the truth."""
    from radiance.distill import FitConfig, fit_raymarcher, teacher_targets
    from radiance.renderers.raymarcher import RaymarcherConfig

    torch.manual_seed(0)
    field = _RedPlateBeforeBlueWall(8.0)
    o, d = _rays_along_minus_x(1024)
    bg = torch.ones(3)
    with torch.no_grad():
        rgb = render_volume_uniform(field, SCENE, o, d, 256, bg)["rgb"]
    cfg = RaymarcherConfig(hidden=8, steps=4, grid=16, blend_head=True, mix_head=False)
    marcher, parts = fit_raymarcher(field, SCENE, o, d, rgb, bg, cfg,
                                    FitConfig(iterations=120, batch=256, pool=1024, teacher_samples=256,
                                              colour="shared", colour_iterations=0, lr=2e-2))
    assert "blend" in parts
    seen = teacher_targets(field, SCENE, o, d, 256, bg, split=True)
    with torch.no_grad():
        m = marcher.march(o, d)
        shares = torch.softmax(m["blend_logits"], dim=-1)
    side = shares[:, 0] + shares[:, 2]
    want = seen.front_share + seen.back_share
    assert float((side - want).abs().mean()) < 0.15, (side.mean(), want.mean())
    assert bool((side > cfg.blend_min).float().mean() > 0.8)  # nearly every ray here blends
    with torch.no_grad():
        blended = render_raymarcher(field, marcher, o, d, bg)["rgb"]
        single = render_raymarcher(field, marcher, o, d, bg, blend=False)["rgb"]
    err_b, err_s = ((blended - rgb) ** 2).mean(), ((single - rgb) ** 2).mean()
    assert err_b < 0.5 * err_s, (err_b, err_s)


def _mixing_marcher(field, cfg=None, weight_std: float = 0.0):
    """A fresh marcher whose mix head gives half the colour behind (weight_std 0), or a share that
    varies with the ray."""
    from radiance.renderers.raymarcher import RaymarcherConfig

    cfg = cfg or RaymarcherConfig(hidden=8, steps=6, grid=24)
    marcher = Raymarcher(SCENE, build_feature_volume(field, SCENE, cfg), cfg).eval()
    with torch.no_grad():
        last = marcher.mix_head[2]
        last.weight.normal_(0.0, weight_std) if weight_std > 0 else last.weight.zero_()
        last.bias.zero_()
    return marcher


def test_only_rays_that_graze_read_a_second_colour_and_mix_it_in(sphere_field):
    """mix_colours: a ray whose feature-volume distance is positive mix_probe behind its point
    (it leaves the surface there: the sphere's outline) mixes the colour at the window's back end
    into its own; every other ray reads one colour, as without the head."""
    from radiance.renderers.raymarcher import RaymarcherConfig, rays_to_mix

    assert RaymarcherConfig().mix_head  # on by default
    with pytest.raises(ValueError, match="window_head"):
        cfg = RaymarcherConfig(hidden=8, steps=6, grid=24, window_head=False)
        Raymarcher(SCENE, build_feature_volume(sphere_field, SCENE, cfg), cfg)
    o, d, _ = orbit_rays(1, 64, 48, seed=3)
    bg = torch.ones(3)
    marcher = _mixing_marcher(sphere_field)
    with torch.no_grad():
        one = render_raymarcher(sphere_field, marcher, o, d, bg, blend=False)
        out = render_raymarcher(sphere_field, marcher, o, d, bg)
        m = marcher.march(o, d)
        keep = m["hit"]
        grazing = rays_to_mix(m, keep)
        c_point = sphere_field.query(o + m["t"].unsqueeze(-1) * d, d)[1]
        c_behind = sphere_field.query(o + m["t_mix"].unsqueeze(-1) * d, d)[1]
    # Of the rays that meet the grid's occupied sphere (its 24^3 occupancy reaches ~0.6 from the
    # centre), those near its outline graze, none across the sphere's disc.
    centre_dist = torch.linalg.norm(torch.cross(o, d, dim=-1), dim=-1)
    near = centre_dist < 0.65
    mixed = torch.zeros(o.shape[0], dtype=torch.bool)
    mixed[grazing] = True
    n_near, n_mixed = int(near.sum()), int((mixed & near).sum())
    assert 0 < n_mixed < 0.5 * n_near, (n_mixed, n_near)
    assert float(centre_dist[mixed & near].min()) > RADIUS, centre_dist[mixed & near].min()
    assert bool((m["t_mix"] >= m["t"]).all() and (m["t_mix"] <= m["t1"] + 1e-6).all())
    op = m["opacity"].unsqueeze(-1)
    want = op * torch.where(mixed.unsqueeze(-1), 0.5 * (c_point + c_behind), c_point) + (1.0 - op) * bg
    assert torch.allclose(out["rgb"], want, atol=1e-6)
    assert torch.equal(out["rgb"][~mixed], one["rgb"][~mixed])
    assert float((out["rgb"][mixed] - one["rgb"][mixed]).abs().max()) > 0.02  # the mix changed something


def test_mix_reach_caps_how_far_behind_the_point_a_grazing_ray_reads_its_second_colour(sphere_field):
    """mix_reach: t_mix at most that far behind t (and within the box); where the window's back
    end is nearer, and with mix_reach 0, t_mix is the window's back end as before."""
    from dataclasses import replace

    from radiance.renderers.raymarcher import RaymarcherConfig

    assert RaymarcherConfig().mix_reach == 0.05  # the default
    o, d, _ = orbit_rays(1, 32, 24, seed=5)
    marcher = _mixing_marcher(sphere_field, RaymarcherConfig(hidden=8, steps=6, grid=24, mix_reach=0.0))
    with torch.no_grad():
        marcher.window_head.bias.fill_(1.0)  # windows of ~0.13 box sides behind the point
        free = marcher.march(o, d)
        marcher.config = replace(marcher.config, mix_reach=0.05)
        capped = marcher.march(o, d)
    unit = marcher.unit
    behind = free["window"][:, 1]
    assert torch.equal(capped["t"], free["t"]) and torch.equal(capped["mix_gate"], free["mix_gate"])
    want = torch.minimum(free["t"] + torch.clamp(behind, max=0.05 * unit), free["t1"])
    assert torch.allclose(capped["t_mix"], want)
    assert float((capped["t_mix"] - capped["t"]).max()) <= 0.05 * unit + 1e-6
    assert bool((behind > 0.05 * unit).any()) and bool((capped["t_mix"] < free["t_mix"] - 1e-4).any())
    assert torch.equal(free["t_mix"], torch.minimum(free["t"] + behind, free["t1"]))


def test_the_polish_learns_how_much_of_the_colour_behind_an_edge_to_mix_in():
    """A half-transparent red plate before a blue wall, with rays across the gap between them (as
    other views see past an edge): the march stops on the plate, behind which the carved volume is
    free (the ray grazes); one colour read there is red, the truth purple. The polish fits the mix
    head on the image, and the render lands near the truth where one read cannot."""
    import copy

    from radiance.distill import FitConfig, fit_raymarcher, polish_colour
    from radiance.renderers.raymarcher import RaymarcherConfig, rays_to_mix

    torch.manual_seed(0)
    field = _RedPlateBeforeBlueWall(20.0)
    o_plate, d_plate = _rays_along_minus_x(1024)
    g = torch.Generator().manual_seed(1)
    n_gap = 512  # along -y, between the plate (x > 0.27) and the wall (x < -0.4): they meet nothing
    o_gap = torch.stack([torch.rand(n_gap, generator=g) * 0.55 - 0.35, torch.full((n_gap,), 3.0),
                         (torch.rand(n_gap, generator=g) - 0.5) * 1.2], dim=-1)
    d_gap = torch.tensor([[0.0, -1.0, 0.0]]).expand(n_gap, 3).contiguous()
    o, d = torch.cat([o_plate, o_gap]), torch.cat([d_plate, d_gap])
    bg = torch.ones(3)
    with torch.no_grad():
        rgb = render_volume_uniform(field, SCENE, o, d, 256, bg)["rgb"]
    # The wall lies far behind the plate: the second colour read at the window's back end (mix_reach
    # 0), not capped near the plate, where it would read the plate's own colour again.
    cfg = RaymarcherConfig(hidden=8, steps=4, grid=16, mix_reach=0.0)
    marcher, _ = fit_raymarcher(field, SCENE, o, d, rgb, bg, cfg,
                                FitConfig(iterations=120, batch=256, pool=o.shape[0], teacher_samples=256,
                                          colour_iterations=0, lr=2e-2, window_reach=0.99))
    assert marcher.colour is not None
    plate = slice(0, o_plate.shape[0])
    with torch.no_grad():
        m = marcher.march(o_plate, d_plate)
        grazing = rays_to_mix(m, m["hit"] & (m["opacity"] >= cfg.skip_below))
        single = render_raymarcher(field, marcher, o_plate, d_plate, bg, blend=False)["rgb"]
    assert grazing.shape[0] > 0.8 * o_plate.shape[0]  # the plate's rays leave it behind their point
    head_before = copy.deepcopy(marcher.mix_head.state_dict())
    polish_colour(marcher, o, d, rgb, bg, FitConfig(colour_iterations=200, colour_batch=512, colour_jitter=0.0))
    assert any(not torch.equal(v, marcher.mix_head.state_dict()[k]) for k, v in head_before.items())
    with torch.no_grad():
        mixed = render_raymarcher(field, marcher, o_plate, d_plate, bg)["rgb"]
    err_m, err_s = ((mixed - rgb[plate]) ** 2).mean(), ((single - rgb[plate]) ** 2).mean()
    assert err_m < 0.3 * err_s, (err_m, err_s)


def test_a_raymarcher_whose_rays_mix_two_colours_exports_a_graph_that_matches_torch(sphere_field, tmp_path):
    """The grazing rays (rays_to_mix) are a data-dependent subset inside the skip's, each with its
    own share of the second colour: the graph against torch."""
    import numpy as np
    import onnxruntime as ort

    from radiance.export import PreviewSpec, RaymarcherGraph, export_previews
    from radiance.renderers.raymarcher import rays_to_mix

    torch.manual_seed(0)
    marcher = _mixing_marcher(sphere_field, weight_std=1.0)
    spec = PreviewSpec(sphere_field, marcher, SCENE, (1.0, 1.0, 1.0), volume_samples=16,
                       info={"camera": {"centre": [0.0, 0.0, 0.0], "radius": 3.0, "elevation_deg": 25.0,
                                        "fov_x_deg": 55.0, "width": 40, "height": 30, "up": [0.0, 0.0, 1.0]}})
    path = export_previews(spec, tmp_path / "onnx", renderers=("raymarcher",))["raymarcher"]
    graph = RaymarcherGraph(sphere_field, marcher, torch.ones(3)).eval()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    o, d, _ = orbit_rays(2, 40, 30, seed=11)
    with torch.no_grad():
        m = marcher.march(o, d)
        grazing = rays_to_mix(m, m["hit"] & (m["opacity"] >= marcher.config.skip_below))
        want = graph(o, d)
        plain = render_raymarcher(sphere_field, marcher, o, d, torch.ones(3), skip_empty=True, blend=False)["rgb"]
    assert grazing.shape[0] > 20
    assert float((want[0] - plain).abs().max()) > 0.02  # the graph's colour has the mix in it
    got = sess.run(None, {"origins": o.numpy(), "directions": d.numpy()})
    np.testing.assert_allclose(got[0], want[0].numpy(), rtol=0, atol=1e-4)
    np.testing.assert_allclose(got[1] / SCENE.far, want[1].numpy() / SCENE.far, rtol=0, atol=1e-4)
