"""The uniform baseline and the Adaptive Volume Renderer on the sphere, whose answers are known."""

from __future__ import annotations

import math

import torch

from preview_fixtures import RADIUS, SCENE, fitted, orbit_rays, sphere_field  # noqa: F401
from radiance.renderers.avr import AVRConfig, render_avr, render_volume_uniform, render_window


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return -10.0 * math.log10(float(torch.mean((a - b) ** 2)))


def test_uniform_baseline_finds_the_sphere_surface_and_misses_give_background(sphere_field):
    o = torch.tensor([[3.0, 0.0, 0.0], [0.0, 3.0, 0.0], [3.0, 3.0, 3.0]])
    d = torch.tensor([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    bg = torch.tensor([0.1, 0.2, 0.3])
    with torch.no_grad():
        out = render_volume_uniform(sphere_field, SCENE, o, d, 256, bg)
    assert torch.all(out["opacity"][:2] > 0.99)
    assert torch.allclose(out["depth"][:2], torch.full((2,), 3.0 - RADIUS), atol=0.04)  # soft edge
    assert torch.allclose(out["rgb"][2], bg) and out["opacity"][2] == 0 and out["depth"][2] == SCENE.far


def test_a_window_around_the_true_surface_matches_dense_sampling_with_ten_samples(sphere_field):
    o, d, _ = orbit_rays(1, 24, 18)
    bg = torch.ones(3)
    with torch.no_grad():
        ref = render_volume_uniform(sphere_field, SCENE, o, d, 512, bg)
        fg = ref["opacity"] > 0.5
        t = ref["depth"]
        win = render_window(sphere_field, o[fg], d[fg], t[fg] - 0.1, t[fg] + 0.1, 10, bg)
    assert _psnr(win["rgb"], ref["rgb"][fg]) > 35.0


def test_avr_is_within_a_db_of_the_dense_baseline_and_beats_the_raymarcher(sphere_field, fitted):
    from radiance.renderers.raymarcher import render_raymarcher

    marcher, _ = fitted
    o, d, _ = orbit_rays(2, 32, 24, seed=11)
    bg = torch.ones(3)
    with torch.no_grad():
        ref = render_volume_uniform(sphere_field, SCENE, o, d, 256, bg)["rgb"]
        avr = render_avr(sphere_field, marcher, o, d, bg, AVRConfig(samples=10, delta=0.05))
        rm = render_raymarcher(sphere_field, marcher, o, d, bg)
    assert _psnr(avr["rgb"], ref) > 30.0
    assert _psnr(avr["rgb"], ref) > _psnr(rm["rgb"], ref)
    assert torch.all(avr["depth"] >= SCENE.near) and torch.all(avr["depth"] <= SCENE.far)


def test_a_zero_width_window_renders_the_background(sphere_field):
    o = torch.tensor([[3.0, 0.0, 0.0]])
    d = torch.tensor([[-1.0, 0.0, 0.0]])
    t = torch.tensor([2.5])
    out = render_window(sphere_field, o, d, t, t, 10, torch.tensor([0.5, 0.5, 0.5]))
    assert torch.allclose(out["rgb"], torch.full((1, 3), 0.5)) and float(out["opacity"]) == 0.0


def test_avr_skipping_empty_rays_renders_them_as_background_and_the_rest_unchanged(sphere_field, fitted):
    from radiance.renderers.raymarcher import rays_to_render

    marcher, _ = fitted
    o, d, _ = orbit_rays(2, 32, 24, seed=13)
    bg = torch.tensor([0.2, 0.4, 0.6])
    with torch.no_grad():
        full = render_avr(sphere_field, marcher, o, d, bg)
        skipped = render_avr(sphere_field, marcher, o, d, bg, skip_empty=True)
        keep, _ = rays_to_render(marcher.march(o, d), marcher.config.skip_below)
    assert 0 < int(keep.sum()) < o.shape[0]
    for k in ("rgb", "depth", "opacity"):
        assert torch.allclose(skipped[k][keep], full[k][keep], atol=1e-5), k
    assert torch.allclose(skipped["rgb"][~keep], bg.expand(int((~keep).sum()), 3))
    assert torch.all(skipped["opacity"][~keep] == 0) and torch.all(skipped["depth"][~keep] == SCENE.far)
    # The march's opacity on the skipped rays was right: the window finds (almost) nothing there.
    assert float(full["opacity"][~keep].max()) < 0.05


def test_a_filled_window_that_misses_the_surface_takes_the_raymarchers_colour(sphere_field, fitted):
    """A window far too narrow to reach the sphere's weight: unfilled, the rays come out nearly the
    background; filled, the light the march says is lost takes the Raymarcher's colour, so the
    image is close to the Raymarcher's own."""
    from radiance.renderers.raymarcher import render_raymarcher

    marcher, _ = fitted
    o, d, _ = orbit_rays(2, 32, 24, seed=11)
    bg = torch.ones(3)
    with torch.no_grad():
        rm = render_raymarcher(sphere_field, marcher, o, d, bg)
        fg = rm["opacity"] > 0.5
        narrow = dict(samples=2, delta=1e-4, window="fixed")
        plain = render_avr(sphere_field, marcher, o, d, bg, AVRConfig(**narrow, fill=False))
        filled = render_avr(sphere_field, marcher, o, d, bg, AVRConfig(**narrow, fill=True))
    assert float(plain["opacity"][fg].mean()) < 0.2  # the window holds little of the surface
    assert _psnr(filled["rgb"][fg], rm["rgb"][fg]) > _psnr(plain["rgb"][fg], rm["rgb"][fg]) + 10.0
    assert torch.all(filled["opacity"] >= plain["opacity"])


def test_the_fill_blends_in_the_raymarcher_by_the_share_of_light_the_window_misses(sphere_field, fitted):
    """Per ray, filled = (1 - share) window + share Raymarcher, share = the part of the march's
    opacity the window does not hold: zero where the window holds it all, so those rays are the
    window's own render; rays whose window holds nothing are the Raymarcher's."""
    from radiance.renderers.raymarcher import render_raymarcher

    marcher, _ = fitted
    o, d, _ = orbit_rays(2, 32, 24, seed=12)
    bg = torch.ones(3)
    with torch.no_grad():
        plain = render_avr(sphere_field, marcher, o, d, bg, AVRConfig(fill=False))
        filled = render_avr(sphere_field, marcher, o, d, bg, AVRConfig(fill=True))
        rm = render_raymarcher(sphere_field, marcher, o, d, bg)
    expected = rm["opacity"]
    share = torch.clamp((expected - plain["opacity"]) / torch.clamp(expected, min=1e-3), 0.0, 1.0)
    want = (1 - share).unsqueeze(-1) * plain["rgb"] + share.unsqueeze(-1) * rm["rgb"]
    assert torch.allclose(filled["rgb"], want, atol=1e-5)
    held = plain["opacity"] >= expected
    assert int(held.sum()) > 0 and torch.allclose(filled["rgb"][held], plain["rgb"][held], atol=1e-6)


def test_the_learned_window_holds_the_light_where_the_field_puts_it(sphere_field, fitted):
    """The march's window head is fitted to the stretch of each ray that holds the teacher's light:
    on held-out rays AVR over it keeps the dense baseline's light and renders closer to it than
    the fixed +/-delta window the head starts from."""
    marcher, _ = fitted
    o, d, _ = orbit_rays(2, 32, 24, seed=13)
    bg = torch.ones(3)
    with torch.no_grad():
        m = marcher.march(o, d)
        dense = render_volume_uniform(sphere_field, SCENE, o, d, 128, bg)
        learned = render_avr(sphere_field, marcher, o, d, bg, AVRConfig(fill=False))
        fixed = render_avr(sphere_field, marcher, o, d, bg, AVRConfig(fill=False, window="fixed"))
    assert "window" in m and torch.all(m["window"] > 0)
    opaque = dense["opacity"] > 0.5
    assert not torch.allclose(m["window"][opaque], torch.full_like(m["window"][opaque], 0.08 * marcher.unit))
    lost = float((dense["opacity"] - learned["opacity"])[opaque].mean())
    assert lost < 0.02, lost
    assert _psnr(learned["rgb"], dense["rgb"]) > _psnr(fixed["rgb"], dense["rgb"]) + 1.0



def test_the_fill_takes_the_raymarchers_blended_colour_where_its_rays_blend(sphere_field):
    """A march whose blend head blends every ray: a window that holds nothing is filled with the
    Raymarcher's three-read colour (fill_blend), or its one read at the point without it."""
    from radiance.distill import build_feature_volume
    from radiance.renderers.raymarcher import Raymarcher, RaymarcherConfig, render_raymarcher

    cfg = RaymarcherConfig(hidden=8, steps=6, grid=24, blend_head=True, mix_head=False)
    marcher = Raymarcher(SCENE, build_feature_volume(sphere_field, SCENE, cfg), cfg).eval()
    with torch.no_grad():  # a third of the light in front, at the point and behind, 0.2 box sides off
        last = marcher.blend_head[2]
        last.weight.zero_()
        last.bias[:3].zero_()
        last.bias[3:].fill_(math.log(math.expm1(2.0)))
    o, d, _ = orbit_rays(1, 32, 24, seed=13)
    bg = torch.ones(3)
    narrow = dict(samples=2, delta=1e-6, window="fixed")
    with torch.no_grad():
        blended = render_raymarcher(sphere_field, marcher, o, d, bg)
        single = render_raymarcher(sphere_field, marcher, o, d, bg, blend=False)
        fill_b = render_avr(sphere_field, marcher, o, d, bg, AVRConfig(**narrow))
        fill_1 = render_avr(sphere_field, marcher, o, d, bg, AVRConfig(**narrow, fill_blend=False))
    fg = blended["opacity"] > 0.05  # rays the march finds something on (an untrained opacity: ~0.5)
    assert int(fg.sum()) > 20
    assert (blended["rgb"][fg] - single["rgb"][fg]).abs().max() > 0.05
    assert torch.allclose(fill_b["rgb"][fg], blended["rgb"][fg], atol=2e-3)
    assert torch.allclose(fill_1["rgb"][fg], single["rgb"][fg], atol=2e-3)
