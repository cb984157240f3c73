"""Tests of the fast field and its parts: grid encoding, occupancy grid, packed marching, training.

Small analytic scenes built here; every component is the real one (no stand-ins).
"""

from __future__ import annotations

import math

import pytest
import torch

from radiance.errors import RadianceError
from radiance.field_components.grid_encoding import HashGridEncoding, plan_levels
from radiance.field_components.occupancy import OccupancyGrid
from radiance.field_components.ray_marching import march_rays, ray_aabb
from radiance.field_components.spherical_harmonics import sh_encode
from radiance.model import build_model, make_config
from radiance.renderers.volume import composite_dense, composite_packed
from radiance.scene import SceneBox

BOX = SceneBox(aabb_min=(-1.0, -1.0, -1.0), aabb_max=(1.0, 1.0, 1.0), near=0.5, far=6.0)
RADIUS = 0.5


def _naive_encoding(enc: HashGridEncoding, x: torch.Tensor) -> torch.Tensor:
    """Per-level trilinear interpolation written out directly from the level plan."""
    primes = (1, 2654435761, 805459861)
    mask = enc.mask
    outs = []
    for lv in enc.levels:
        pos = x.clamp(0, 1 - 1e-6) * lv.resolution
        c = torch.floor(pos).long()
        f = pos - c
        acc = 0.0
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    v = c + torch.tensor([dx, dy, dz])
                    if lv.dense:
                        r = lv.resolution + 1
                        row = v[:, 0] + r * v[:, 1] + r * r * v[:, 2]
                    else:
                        row = (v[:, 0] * primes[0] + v[:, 1] * primes[1] + v[:, 2] * primes[2]) & mask
                    w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                         * (f[:, 2] if dz else 1 - f[:, 2]))
                    acc = acc + w.unsqueeze(-1) * enc.table[lv.offset + row]
        outs.append(acc)
    return torch.cat(outs, -1)


def test_dense_level_interpolation_matches_hand_computed_trilinear() -> None:
    enc = HashGridEncoding(levels=1, features_per_level=1, log2_table_size=10, base_resolution=2, max_resolution=2)
    assert enc.levels[0].dense and enc.levels[0].resolution == 2
    with torch.no_grad():
        # value at vertex (i, j, k) of the 3x3x3 lattice = 100 i + 10 j + k: row i + 3 j + 9 k
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    enc.table[i + 3 * j + 9 * k, 0] = 100 * i + 10 * j + k
        # point (0.3, 0.8, 0.1) in the unit cube -> lattice (0.6, 1.6, 0.2): cell (0, 1, 0)
        out = enc(torch.tensor([[0.3, 0.8, 0.1]]))
    fx, fy, fz = 0.6, 0.6, 0.2
    corners = {(i, j, k): 100 * i + 10 * j + k for i in (0, 1) for j in (1, 2) for k in (0, 1)}
    expected = sum(v * (fx if i else 1 - fx) * (fy if j == 2 else 1 - fy) * (fz if k else 1 - fz)
                   for (i, j, k), v in corners.items())
    assert expected == pytest.approx(100 * 0.6 + 10 * 1.6 + 0.2)  # trilinear reproduces a linear field
    assert float(out[0, 0]) == pytest.approx(expected, abs=1e-4)


def test_hashed_and_dense_levels_match_the_naive_formula() -> None:
    torch.manual_seed(0)
    enc = HashGridEncoding(levels=5, features_per_level=2, log2_table_size=10, base_resolution=4, max_resolution=64,
                           init_scale=1.0)
    assert any(lv.dense for lv in enc.levels) and any(not lv.dense for lv in enc.levels)
    x = torch.rand(300, 3)
    with torch.no_grad():
        assert torch.allclose(enc(x), _naive_encoding(enc, x), atol=1e-5)


def test_a_shared_vertex_reads_the_same_row_from_both_cells() -> None:
    # The hash wraps the corner offsets modulo the table size; a vertex must map to one row
    # whichever cell it is reached from, or the field would be discontinuous at cell faces.
    enc = HashGridEncoding(levels=1, features_per_level=1, log2_table_size=10, base_resolution=200, max_resolution=200)
    assert not enc.levels[0].dense
    res = enc.levels[0].resolution
    cells = torch.randint(0, res - 1, (500, 3))
    left = (cells.float() + 0.5) / res
    right = (cells.float() + torch.tensor([1.5, 0.5, 0.5])) / res
    idx_l, _ = enc.corner_indices_and_weights(left)
    idx_r, _ = enc.corner_indices_and_weights(right)
    # corner (dx=1, *) of the left cell is corner (dx=0, *) of the right cell: orders 4..7 vs 0..3
    assert torch.equal(idx_l[:, 0, 4:], idx_r[:, 0, :4])
    assert int(idx_l.min()) >= 0 and int(idx_l.max()) < enc.table.shape[0]


def test_gradients_reach_exactly_the_eight_corners_with_trilinear_weights() -> None:
    torch.manual_seed(1)
    enc = HashGridEncoding(levels=3, features_per_level=2, log2_table_size=10, base_resolution=4, max_resolution=40)
    x = torch.rand(1, 3)
    enc(x).sum().backward()
    grad = enc.table.grad
    idx, w = enc.corner_indices_and_weights(x)
    expected = torch.zeros_like(grad)
    expected.index_add_(0, idx.reshape(-1).long(), w.reshape(-1, 1).expand(-1, 2).contiguous())
    assert torch.allclose(grad, expected, atol=1e-6)
    assert int((grad.abs().sum(-1) > 0).sum()) <= 24 and float(grad.sum()) == pytest.approx(3 * 2, abs=1e-5)

    # and the custom backward agrees with autograd through the naive formula on a batch
    enc.table.grad = None
    xs = torch.rand(64, 3)
    g = torch.randn(64, enc.n_output_dims)
    (enc(xs) * g).sum().backward()
    fast_grad = enc.table.grad.clone()
    enc.table.grad = None
    (_naive_encoding(enc, xs) * g).sum().backward()
    assert torch.allclose(fast_grad, enc.table.grad, atol=1e-5)


def test_encoding_rejects_points_of_the_wrong_shape() -> None:
    enc = HashGridEncoding(levels=2, log2_table_size=10, base_resolution=4, max_resolution=8)
    with pytest.raises(ValueError, match=r"\(N, 3\).*\(5, 2\)"):
        enc(torch.rand(5, 2))
    with pytest.raises(ValueError, match="base_resolution"):
        plan_levels(4, 16, 8, 12)


def test_spherical_harmonics_are_orthonormal_on_the_sphere() -> None:
    torch.manual_seed(2)
    d = torch.nn.functional.normalize(torch.randn(200_000, 3), dim=-1)
    y = sh_encode(d, 4)
    gram = 4 * math.pi * (y.T @ y) / d.shape[0]
    assert torch.allclose(gram, torch.eye(16), atol=0.03)
    with pytest.raises(ValueError, match="1..4"):
        sh_encode(d[:2], 5)


def _sphere_sigma(points: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.linalg.norm(points, dim=-1) < RADIUS, 50.0, 0.0)


def test_occupancy_grid_marks_empty_space_empty_and_keeps_the_object() -> None:
    grid = OccupancyGrid(BOX.aabb_min, BOX.aabb_max, resolution=16)
    assert grid.occupancy_fraction() == 1.0  # before any update, the whole box is a candidate
    step = 0.02
    gen = torch.Generator().manual_seed(0)
    grid.update(lambda p: _sphere_sigma(p) * step, all_cells=True, generator=gen)
    for _ in range(40):
        grid.update(lambda p: _sphere_sigma(p) * step, fraction=0.25, generator=gen)
    res = grid.resolution
    c = (torch.arange(res, dtype=torch.float32) + 0.5) / res * 2 - 1
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")
    centres = torch.stack([x, y, z], -1).reshape(-1, 3)
    dist = torch.linalg.norm(centres, dim=-1)
    half_diag = math.sqrt(3) / res
    occupied = grid.occupied
    # every cell that holds part of the sphere stays occupied ...
    assert bool(occupied[dist < RADIUS - half_diag].all())
    # ... and cells clear of it (beyond the one-cell safety margin) are marked empty
    assert not bool(occupied[dist > RADIUS + 3 * half_diag].any())
    assert grid.occupancy_fraction() < 0.25
    assert grid.is_occupied(torch.tensor([[0.0, 0.0, 0.0], [0.9, 0.9, 0.9], [3.0, 0.0, 0.0]])).tolist() == [True, False, False]


def test_observed_samples_prune_cells_and_a_reappearing_object_is_found_again() -> None:
    grid = OccupancyGrid(BOX.aabb_min, BOX.aabb_max, resolution=8)
    pts = grid.cell_points(torch.arange(grid.n_cells))
    grid.observe(pts, torch.zeros(pts.shape[0]))
    grid.refresh()
    assert grid.occupancy_fraction() == 0.0
    gen = torch.Generator().manual_seed(3)
    # matter appears where everything was pruned: random rechecks must find it
    for _ in range(30):
        grid.update(lambda p: _sphere_sigma(p) * 0.05, fraction=0.3, generator=gen)
    assert bool(grid.is_occupied(torch.tensor([[0.1, 0.1, 0.1]])).item())


def test_occupancy_grid_rejects_an_empty_box() -> None:
    with pytest.raises(ValueError, match="aabb_min < aabb_max"):
        OccupancyGrid((0.0, 0.0, 0.0), (1.0, 0.0, 1.0))


def _rays(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    origins = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) * 3.0
    target = (torch.rand(n, 3, generator=g) - 0.5) * 1.2
    dirs = torch.nn.functional.normalize(target - origins, dim=-1)
    return origins, dirs


def _soft_sphere(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r = torch.linalg.norm(points, dim=-1)
    sigma = 30.0 * torch.sigmoid((RADIUS - r) * 120.0)
    rgb = torch.sigmoid(torch.stack([3 * points[:, 0], 3 * points[:, 1], 3 * points[:, 2]], -1))
    return sigma, rgb


def test_packed_marching_with_early_termination_matches_a_dense_render() -> None:
    origins, dirs = _rays(256)
    n = origins.shape[0]
    near, far = torch.full((n,), BOX.near), torch.full((n,), BOX.far)
    step = 0.004
    # dense reference: every step from near to far, no grid, no early stop
    t = torch.arange(BOX.near, BOX.far, step)
    ts, te = t[:-1].expand(n, -1), t[1:].expand(n, -1)
    pts = origins[:, None] + dirs[:, None] * (0.5 * (ts + te))[..., None]
    sig, rgb = _soft_sphere(pts.reshape(-1, 3))
    ref = composite_dense(rgb.view(n, -1, 3), sig.view(n, -1), ts, te, background=1.0)

    grid = OccupancyGrid(BOX.aabb_min, BOX.aabb_max, resolution=32)
    grid.update(lambda p: _soft_sphere(p)[0] * step, all_cells=True)
    assert grid.occupancy_fraction() < 0.2
    samples = march_rays(origins, dirs, near, far, grid, step, jitter=False,
                         sigma_fn=lambda p: _soft_sphere(p)[0], early_stop_eps=1e-4)
    all_samples = march_rays(origins, dirs, near, far, grid, step, jitter=False)
    assert len(samples) < 0.7 * len(all_samples)  # termination dropped the samples behind surfaces
    assert bool(torch.all(samples.ray_indices[1:] >= samples.ray_indices[:-1]))
    sig_p, rgb_p = _soft_sphere(samples.midpoints(origins, dirs))
    assert torch.allclose(sig_p, samples.sigmas)
    out = composite_packed(rgb_p, sig_p, samples.t_starts, samples.t_ends, samples.ray_indices, n, background=1.0)
    assert torch.allclose(out["rgb"], ref["rgb"], atol=5e-3)
    assert torch.allclose(out["opacity"], ref["opacity"], atol=5e-3)
    hit = ref["opacity"] > 0.5
    assert hit.sum() > 20 and torch.allclose(out["depth"][hit], ref["depth"][hit], atol=1e-2)


def test_ray_box_intersection_and_misses() -> None:
    lo, hi = torch.tensor(BOX.aabb_min), torch.tensor(BOX.aabb_max)
    o = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0], [5.0, 5.0, 5.0]])
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    t0, t1 = ray_aabb(o, d, lo, hi)
    assert t0[0].item() == pytest.approx(2.0) and t1[0].item() == pytest.approx(4.0)
    assert bool(t1[1] <= t0[1]) and bool(t1[2] <= t0[2])
    grid = OccupancyGrid(BOX.aabb_min, BOX.aabb_max, resolution=4)
    s = march_rays(o, d, torch.full((3,), 0.1), torch.full((3,), 10.0), grid, 0.1, jitter=True)
    assert set(s.ray_indices.tolist()) == {0}
    assert float(s.t_starts.min()) == pytest.approx(2.0) and float(s.t_ends.max()) == pytest.approx(4.0)
    # the whole segment is covered without gaps
    assert float((s.t_ends - s.t_starts).sum()) == pytest.approx(2.0, abs=1e-4)


def _small_config(**kw):
    base = dict(levels=4, log2_table_size=12, base_resolution=4, max_resolution=32, hidden=16,
                occupancy_resolution=16, steps_per_diagonal=64, occupancy_every=4)
    base.update(kw)
    return make_config("fast", base)


def test_fast_model_renders_the_interface_outputs_and_is_deterministic_in_eval() -> None:
    model = build_model("fast", BOX, _small_config())
    origins, dirs = _rays(64)
    n = origins.shape[0]
    with torch.no_grad():
        a = model.render_rays(origins, dirs, torch.full((n,), BOX.near), torch.full((n,), BOX.far),
                              torch.tensor([0.2, 0.4, 0.6]), training=False)
        b = model.render_rays(origins, dirs, torch.full((n,), BOX.near), torch.full((n,), BOX.far),
                              torch.tensor([0.2, 0.4, 0.6]), training=False)
    assert a["rgb"].shape == (n, 3) and a["depth"].shape == (n,) and a["opacity"].shape == (n,)
    assert torch.equal(a["rgb"], b["rgb"])
    assert bool(((a["rgb"] >= 0) & (a["rgb"] <= 1)).all())
    # a ray that misses the scene box shows the background
    miss = model.render_rays(torch.tensor([[5.0, 5.0, 5.0]]), torch.tensor([[1.0, 0.0, 0.0]]),
                             torch.tensor([0.5]), torch.tensor([6.0]), torch.tensor([0.2, 0.4, 0.6]), training=False)
    assert torch.allclose(miss["rgb"], torch.tensor([[0.2, 0.4, 0.6]]))


def test_tiny_training_run_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = build_model("fast", BOX, _small_config())
    opt = torch.optim.Adam(model.param_groups(model.default_lr))
    origins, dirs = _rays(1024, seed=5)
    n = origins.shape[0]
    near, far = torch.full((n,), BOX.near), torch.full((n,), BOX.far)
    step = 0.004
    t = torch.arange(BOX.near, BOX.far, step)
    ts, te = t[:-1].expand(n, -1), t[1:].expand(n, -1)
    sig, rgb = _soft_sphere((origins[:, None] + dirs[:, None] * (0.5 * (ts + te))[..., None]).reshape(-1, 3))
    target = composite_dense(rgb.view(n, -1, 3), sig.view(n, -1), ts, te, background=1.0)["rgb"]
    bg = torch.ones(3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for it in range(1, 61):
        idx = torch.randint(0, n, (128,), generator=g)
        out = model.render_rays(origins[idx], dirs[idx], near[idx], far[idx], bg, training=True)
        loss = model.loss(out, target[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        model.on_train_step(it)
        losses.append(float(loss.detach()))
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.4 * first


def test_state_dict_round_trip_restores_the_grid_and_the_sampler_stream() -> None:
    model = build_model("fast", BOX, _small_config())
    model.grid.update(lambda p: _sphere_sigma(p) * 0.05, all_cells=True)
    torch.rand(5, generator=model._generator)
    other = build_model("fast", BOX, _small_config(seed=7))
    other.load_state_dict(model.state_dict())
    assert torch.equal(other.grid.occupied, model.grid.occupied)
    assert torch.equal(other.encoding.table, model.encoding.table)
    assert torch.equal(torch.rand(3, generator=other._generator), torch.rand(3, generator=model._generator))


@pytest.mark.parametrize("option, value, message", [
    ("levels", 0, "levels=0"),
    ("sh_levels", 6, "sh_levels"),
    ("max_resolution", 2, "max_resolution"),
    ("log2_table_size", 40, "log2_table_size"),
])
def test_bad_options_are_refused_with_the_option_named(option: str, value: object, message: str) -> None:
    with pytest.raises(RadianceError, match=message):
        make_config("fast", {option: value})


def test_an_empty_scene_box_is_refused() -> None:
    with pytest.raises(RadianceError, match="scene box is empty"):
        build_model("fast", SceneBox((0.0, 0.0, 0.0), (1.0, 1.0, 0.0), 0.1, 2.0))


def test_background_rays_carve_the_cells_they_cross_and_spare_the_object() -> None:
    model = build_model("fast", BOX, _small_config())
    origins, dirs = _rays(512, seed=9)
    n = origins.shape[0]
    near, far = torch.full((n,), BOX.near), torch.full((n,), BOX.far)
    # rays that pass the sphere by see the background; the others see the sphere's colour
    closest = torch.linalg.norm(torch.cross(dirs, -origins, dim=-1), dim=-1)
    misses = closest > RADIUS
    bg = torch.tensor([0.9, 0.9, 0.9])
    target = torch.where(misses.unsqueeze(-1), bg, torch.tensor([0.2, 0.3, 0.4]))
    out = model.render_rays(origins, dirs, near, far, bg, training=True)
    model.loss(out, target).backward()
    model.on_train_step(1)
    grid = model.grid
    assert bool((grid.background_hits > 0).any())
    # the sphere's cells are never crossed by a background ray
    inside = grid.cell_points(torch.arange(grid.n_cells))
    in_sphere = torch.linalg.norm(inside, dim=-1) < RADIUS - math.sqrt(3) * 2 / grid.resolution
    assert int(grid.background_hits[in_sphere].sum()) == 0
    assert bool(grid.occupied[in_sphere].all())
    assert grid.occupancy_fraction() < 0.9
    # a missing ray now gets no samples at all
    with torch.no_grad():
        again = model.sample(origins[misses][:50], dirs[misses][:50], near[:50], far[:50], training=False)
    assert len(again) < 0.2 * 50 * model.config.steps_per_diagonal


def test_carving_can_be_switched_off() -> None:
    model = build_model("fast", BOX, _small_config(carve_background=False))
    origins, dirs = _rays(64)
    n = origins.shape[0]
    out = model.render_rays(origins, dirs, torch.full((n,), BOX.near), torch.full((n,), BOX.far),
                            torch.ones(3), training=True)
    model.loss(out, torch.ones(n, 3))
    assert int(model.grid.background_hits.sum()) == 0


def test_grid_encoding_exports_to_onnx_and_matches_torch(tmp_path) -> None:
    import warnings

    import numpy as np
    import onnxruntime as ort

    torch.manual_seed(4)
    enc = HashGridEncoding(levels=4, log2_table_size=12, base_resolution=4, max_resolution=64, init_scale=1.0).eval()
    assert any(not lv.dense for lv in enc.levels)  # the hashed path (int32 wrap, bitwise and) is exported too
    path = tmp_path / "enc.onnx"
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(enc, (torch.rand(16, 3),), str(path), input_names=["x"], output_names=["f"],
                          dynamic_axes={"x": {0: "n"}}, opset_version=18, dynamo=False)
    x = torch.rand(37, 3)
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x.numpy()})[0]
    with torch.no_grad():
        assert np.abs(got - enc(x).numpy()).max() < 1e-5


def test_distortion_loss_is_added_only_when_asked_for_and_only_in_training() -> None:
    origins, dirs = _rays(64)
    n = origins.shape[0]
    near, far, bg = torch.full((n,), BOX.near), torch.full((n,), BOX.far), torch.ones(3)
    plain = build_model("fast", BOX, _small_config())
    out = plain.render_rays(origins, dirs, near, far, bg, training=True)
    assert "distortion" not in out
    model = build_model("fast", BOX, _small_config(distortion_weight=0.5))
    out = model.render_rays(origins, dirs, near, far, bg, training=True)
    target = torch.rand(n, 3)
    mse = torch.mean((out["rgb"] - target) ** 2)
    assert float(out["distortion"].detach()) > 0
    assert torch.allclose(model.loss(out, target), mse + 0.5 * out["distortion"])
    with torch.no_grad():
        assert "distortion" not in model.render_rays(origins, dirs, near, far, bg, training=False)
