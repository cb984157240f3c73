"""Window volume rendering: the uniform baseline over the ray's box span, and the Adaptive Volume
Renderer (a few samples in a narrow window around the Raymarcher's depth).

Fixed sample counts and primitive ops only, so both export to static ONNX graphs; this module must
never sample the field outside the window it was given.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from radiance.renderers.raymarcher import (
    PointField,
    Raymarcher,
    blend_colours,
    mix_colours,
    ray_box,
    rays_to_render,
    scatter_rays,
    scene_tensors,
)
from radiance.renderers.volume import composite_dense
from radiance.scene import SceneBox


@dataclass(frozen=True)
class AVRConfig:
    """samples: field evaluations per ray. delta: half-width of the window around the Raymarcher's
    depth, in normalised units (the scene box's longest side = 1).

    The research used 10 samples within +/-0.05. The fast field spreads its rendering weight wider
    than that around its expected depth, so 10 samples at +/-0.05 lose 0.45 dB (synth scan) to
    1.25 dB (demo scan) against the baseline. 16 samples at +/-0.08 keep the baseline's spacing
    (~0.01 box sides) over a window that holds the weight: +0.02 and -0.17 dB on the same two runs
    (README, Previews).

    fill: where the window holds less light than the march says the ray loses, that share of the
    pixel comes from the Raymarcher's own render (its colour copy at the march's point, its
    opacity): lambda = (march opacity - window opacity) / march opacity, clamped to [0, 1], and
    rgb = (1 - lambda) window + lambda Raymarcher. A surface the field renders as low density
    spread along the ray (a pale turntable, a fog the window sees only a slice of) then no longer
    turns to background, and where the window holds what the march expects it is the window alone.
    Torch, 3 held-out views at 160x120, dPSNR against the 96-sample baseline: cup -3.88 -> -0.13,
    spokes -0.67 -> -0.02, gear +0.04 -> +0.10; adding the whole gap in the Raymarcher's colour
    instead (no blend) gave -0.77, -0.29, -0.73 (README, Previews). One more field evaluation per
    ray (the colour copy's). fill_blend: the fill's colour is the Raymarcher's as it renders it,
    three reads blended on the rays its blend head blends (RaymarcherConfig.blend_head), two
    mixed on the rays that graze (RaymarcherConfig.mix_head: the colour copy is polished for that
    mix there; the glossy object's AVR read -0.69 dB at 160x120 with one read, -0.32 with the
    mix), one read elsewhere.

    window: "learned" renders the stretch the march says holds the light (its window head: how
    far in front of and behind its depth), "fixed" +/-delta. A Raymarcher without a window head
    (fitted before it existed) gets +/-delta either way. The field spreads a glossy surface's
    light deep along the ray and a matte one's narrowly: over the baseline's own [2 %, 98 %]
    stretch of each ray, 16 samples scored +0.16 dB on the glossy object and on the gear, where
    +/-0.08 scored -1.27 and +0.10, and +/-0.16 -6.97 and -5.15 (README, Previews).

    reach: the learned window goes at most this far (normalised units) each way. Where the field
    spreads a ray's light over more than 16 samples can hold (the cup's pale turntable, rendered
    as fog along the whole ray), a shorter window and the fill do better than a window over all
    of it. Torch, 3 held-out views at 160x120, on the same fits: glossy -0.66 dB unlimited, -0.44
    at 0.12, -0.58 at 0.10, -1.16 fixed +/-0.08; cup -0.88, -0.14, -0.14, -0.23. On the
    family's later fits, 0.16 against 0.12 (torch, same views): glossy -0.46 -> -0.37 dB at
    160x120 and -0.68 -> -0.48 at 320x240, where the field spreads the sphere's light behind its
    surface; cup -0.18 -> -0.20 and -0.13 -> -0.14; gear +0.08 -> +0.04 and -0.03 -> -0.05;
    assembly -0.22 -> -0.19 at 160x120 (README, Previews).

    Evenly spaced over the window, not finest at the depth: with half the samples on each side,
    spaced as |u|^1.5 toward the ends, the glossy object went from -0.90 to -0.33 dB, but the
    cup from -0.55 to -1.64 (an earlier fit; README, Previews)."""

    samples: int = 16
    delta: float = 0.08
    fill: bool = True
    window: str = "learned"
    reach: float = 0.16
    fill_blend: bool = True

    def __post_init__(self) -> None:
        if self.window not in ("learned", "fixed"):
            raise ValueError(f"AVR window must be learned or fixed, got {self.window!r}")
        if self.samples < 1:
            raise ValueError(f"AVR samples must be at least 1, got {self.samples}")
        if not self.delta > 0:
            raise ValueError(f"AVR delta must be positive, got {self.delta}")
        if not self.reach > 0:
            raise ValueError(f"AVR reach must be positive, got {self.reach}")

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def render_window(
    field: PointField,
    origins: Tensor,
    directions: Tensor,
    t_lo: Tensor,
    t_hi: Tensor,
    samples: int,
    background: Tensor,
) -> dict[str, Tensor]:
    """Volume-render `samples` evenly spaced intervals between t_lo and t_hi (N,) per ray. Rays with
    t_hi <= t_lo get zero-length intervals and so the background."""
    n = origins.shape[0]
    span = torch.clamp(t_hi - t_lo, min=0.0)
    edges = torch.linspace(0.0, 1.0, samples + 1, dtype=origins.dtype, device=origins.device)
    t_edges = t_lo.unsqueeze(-1) + span.unsqueeze(-1) * edges  # (N, S + 1)
    t_starts, t_ends = t_edges[:, :-1], t_edges[:, 1:]
    t_mid = 0.5 * (t_starts + t_ends)
    points = origins.unsqueeze(1) + t_mid.unsqueeze(-1) * directions.unsqueeze(1)
    dirs = directions.unsqueeze(1).expand(n, samples, 3)
    # Explicit sizes, not -1: with skip_empty, n is data-dependent and may be 0, which torch.export
    # cannot infer a -1 from.
    sigma, rgb = field.query(points.reshape(n * samples, 3), dirs.reshape(n * samples, 3))
    return composite_dense(rgb.reshape(n, samples, 3), sigma.reshape(n, samples), t_starts, t_ends, background)


def render_volume_uniform(
    field: PointField, scene: SceneBox, origins: Tensor, directions: Tensor, samples: int, background: Tensor
) -> dict[str, Tensor]:
    """The baseline: `samples` uniform samples over each ray's span inside the scene box (within
    [near, far]). Returns rgb, depth, opacity (depth is far where the ray misses the box)."""
    lo, hi, _ = scene_tensors(scene)
    t0, t1, hit = ray_box(origins, directions, lo.to(origins), hi.to(origins), scene.near, scene.far)
    out = render_window(field, origins, directions, t0, t1, samples, background)
    depth = torch.where(hit & (out["opacity"] > 1e-4), out["depth"], torch.full_like(out["depth"], scene.far))
    return {"rgb": out["rgb"], "depth": depth, "opacity": out["opacity"]}


def render_avr(
    field: PointField,
    marcher: Raymarcher,
    origins: Tensor,
    directions: Tensor,
    background: Tensor,
    config: AVRConfig = AVRConfig(),
    skip_empty: bool = False,
) -> dict[str, Tensor]:
    """AVR: march to a depth, then volume-render config.samples points in the window around it (the
    march's own, or depth +/- delta; see AVRConfig.window), clipped to the box span. Returns rgb, depth (the window's expected depth; far where nothing is hit),
    opacity. `skip_empty` renders only the rays the march finds something on (rays_to_render,
    the Raymarcher's skip_below); the rest are background."""
    m = marcher.march(origins, directions)
    if config.window == "learned" and "window" in m:
        most = config.reach * marcher.unit
        ahead, behind = m["window"][:, 0].clamp(max=most), m["window"][:, 1].clamp(max=most)
    else:
        ahead = behind = torch.full_like(m["t"], config.delta * marcher.unit)
    t_lo = torch.maximum(m["t"] - ahead, m["t0"])
    t_hi = torch.minimum(m["t"] + behind, m["t1"])
    t_hi = torch.where(m["hit"], t_hi, t_lo)
    far = torch.full_like(m["t"], marcher.scene.far)
    def window(index: Tensor | None) -> dict[str, Tensor]:
        pick = (lambda x: x) if index is None else (lambda x: x.index_select(0, index))
        o, d = pick(origins), pick(directions)
        out = render_window(field, o, d, pick(t_lo), pick(t_hi), config.samples, background)
        if config.fill:
            colour = marcher.colour if marcher.colour is not None else field
            _, c_march = colour.query(o + pick(m["t"]).unsqueeze(-1) * d, d)
            if config.fill_blend and "blend_logits" in m:
                # The Raymarcher's colour as it renders it: three reads on the rays that blend,
                # so the light the window misses behind an edge is what lies behind it.
                sub = {k: pick(m[k]) for k in ("t", "t0", "t1", "blend_logits", "blend_reach")}
                c_march = blend_colours(colour, sub, o, d, c_march, torch.ones_like(sub["t"], dtype=torch.bool),
                                        marcher.config.blend_min)
            if config.fill_blend and "mix_gate" in m:
                # The same for the grazing rays: their colour with what lies behind the edge mixed
                # in (the colour copy is polished for that mix, not for a single read there).
                sub = {k: pick(m[k]) for k in ("t_mix", "mix_gate", "mix_feats")}
                c_march = mix_colours(colour, marcher, sub, o, d, c_march, torch.ones_like(sub["mix_gate"]))
            expected = pick(m["opacity"])
            share = torch.clamp((expected - out["opacity"]) / torch.clamp(expected, min=1e-3), 0.0, 1.0)
            keep = (1.0 - share).unsqueeze(-1)
            bg = torch.as_tensor(background, dtype=o.dtype)
            march_rgb = expected.unsqueeze(-1) * c_march + (1.0 - expected.unsqueeze(-1)) * bg
            opacity = (1.0 - share) * out["opacity"] + share * expected
            # Depth blends the same way, weighted by each part's light, so it stays defined where
            # the window holds nothing.
            depth = ((1.0 - share) * out["opacity"] * out["depth"] + share * expected * pick(m["t"])) \
                / torch.clamp(opacity, min=1e-10)
            out = {**out, "rgb": keep * out["rgb"] + (1.0 - keep) * march_rgb, "opacity": opacity, "depth": depth}
        return out

    if skip_empty:
        _, index = rays_to_render(m, marcher.config.skip_below)
        kept = window(index)
        bg = torch.as_tensor(background, dtype=origins.dtype).expand_as(origins)
        out = {"rgb": scatter_rays(kept["rgb"], index, bg.clone()),
               "depth": scatter_rays(kept["depth"], index, far.clone()),
               "opacity": scatter_rays(kept["opacity"], index, torch.zeros_like(far))}
    else:
        out = window(None)
    depth = torch.where(m["hit"] & (out["opacity"] > 1e-4), out["depth"], far)
    return {"rgb": out["rgb"], "depth": depth, "opacity": out["opacity"]}
