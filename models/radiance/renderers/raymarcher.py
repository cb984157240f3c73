"""The LSTM Raymarcher: a few learned steps over a cheap feature volume, one full-field lookup at the end.

Everything here is written from primitive ops (matmul, gather, min/max, sigmoid, tanh) with a fixed,
unrolled step count so it exports to a static ONNX graph; it must never use grid_sample or nn.LSTM.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Protocol

import torch
from torch import Tensor, nn

from radiance.samplers import ray_aabb
from radiance.scene import SceneBox

class PointField(Protocol):
    """What the previews need from a trained field: density, and density + colour, at world points."""

    def density(self, points: Tensor) -> Tensor:
        """points (N, 3) world frame -> sigma (N,) >= 0."""
        ...

    def query(self, points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        """points, unit directions (N, 3) -> (sigma (N,), rgb (N, 3) in [0, 1])."""
        ...


def scene_tensors(scene: SceneBox) -> tuple[Tensor, Tensor, float]:
    """(aabb_min (3,), aabb_max (3,), longest side): the box and the length of one normalised unit."""
    lo = torch.tensor(scene.aabb_min, dtype=torch.float32)
    hi = torch.tensor(scene.aabb_max, dtype=torch.float32)
    return lo, hi, float(max(scene.size))


def ray_box(
    origins: Tensor, directions: Tensor, aabb_min: Tensor, aabb_max: Tensor, near: float, far: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Entry t0 (N,) and exit t1 (N,) of the scene box clipped to [near, far], and hit (N,) = t1 > t0."""
    t0, t1, _ = ray_aabb(origins, directions, aabb_min, aabb_max)
    t0 = torch.clamp(t0, min=near)
    t1 = torch.clamp(t1, max=far)
    return t0, t1, t1 > t0


def trilinear(table: Tensor | tuple[Tensor, ...], resolution: int, x01: Tensor) -> Tensor:
    """Interpolate a dense vertex grid stored flat as table (R^3, C), index z * R^2 + y * R + x,
    or as a tuple of such tables whose channels are read side by side.

    x01: (N, 3) in the unit cube (clamped). Uses index_select (exports to Gather, which accepts
    int64 and int32 alike) instead of grid_sample, which ONNX only has as a 5-D op.
    """
    r = resolution
    pos = torch.clamp(x01, 0.0, 1.0) * float(r - 1)
    cell = torch.minimum(torch.floor(pos), torch.full_like(pos, float(r - 2)))
    frac = pos - cell
    ci = cell.to(torch.int64)
    base = ci[:, 0] + ci[:, 1] * r + ci[:, 2] * (r * r)
    # All eight corners in one gather (corner order dz, dy, dx with dx fastest): one large node
    # runs faster in onnxruntime than eight small ones.
    corner = torch.tensor([dx + dy * r + dz * r * r for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)],
                          dtype=torch.int64, device=pos.device)
    idx = (base.unsqueeze(-1) + corner).reshape(-1)
    if isinstance(table, tuple):
        rows = torch.cat([t.index_select(0, idx) for t in table], dim=-1)
    else:
        rows = table.index_select(0, idx)
    vals = rows.reshape(pos.shape[0], 2, 2, 2, rows.shape[1])  # (N, dz, dy, dx, C)
    # Three lerps, x then y then z: a few small elementwise nodes. Weighting all eight corners and
    # summing them (a ReduceSum over a middle axis) cost onnxruntime five times as much.
    fx = frac[:, 0].reshape(-1, 1, 1, 1)
    v = vals[:, :, :, 0] + (vals[:, :, :, 1] - vals[:, :, :, 0]) * fx  # (N, dz, dy, C)
    fy = frac[:, 1].reshape(-1, 1, 1)
    v = v[:, :, 0] + (v[:, :, 1] - v[:, :, 0]) * fy  # (N, dz, C)
    fz = frac[:, 2].reshape(-1, 1)
    return v[:, 0] + (v[:, 1] - v[:, 0]) * fz


class FeatureVolume(nn.Module):
    """The cheap representation the march reads: a dense R^3 grid over the scene box with channels
    (log density, signed distance to the surface in world units, [clearance], `learned` trainable
    channels). `clearance`, when given, is a lower bound on the distance to occupied space (world
    units, 0 inside it): how far a step may go without passing anything the field holds."""

    def __init__(self, scene: SceneBox, resolution: int, log_density: Tensor, sdf: Tensor, learned: int = 2,
                 clearance: Tensor | None = None) -> None:
        super().__init__()
        fixed = [log_density, sdf] + ([] if clearance is None else [clearance])
        if any(c.shape != (resolution**3,) for c in fixed):
            raise ValueError(f"feature volume channels must be flat ({resolution}^3,), got {[tuple(c.shape) for c in fixed]}")
        lo, hi, _ = scene_tensors(scene)
        self.resolution = resolution
        self.has_clearance = clearance is not None
        self.register_buffer("aabb_min", lo)
        self.register_buffer("inv_size", 1.0 / (hi - lo))
        self.register_buffer("fixed", torch.stack(fixed, dim=-1).float())
        self.learned = nn.Parameter(torch.zeros(resolution**3, learned))

    @property
    def channels(self) -> int:
        return self.fixed.shape[1] + self.learned.shape[1]

    def table(self) -> Tensor | tuple[Tensor, Tensor]:
        """What `lookup` reads: (R^3, channels), every channel side by side, built once per march
        (a copy of the whole grid per read cost the fit a quarter of its time, and the exported
        graph one Concat per step). While the learned channels train, the two parts stay apart:
        each read's gradient is then a dense grid of the learned channels alone, not of all of
        them, which halves what the fit's backward pass fills and adds per read."""
        if torch.is_grad_enabled() and self.learned.requires_grad:
            return self.fixed, self.learned
        return torch.cat([self.fixed, self.learned], dim=-1)

    def lookup(self, table: Tensor | tuple[Tensor, Tensor], points: Tensor) -> Tensor:
        """points (N, 3) world -> (N, channels) from `table()`; channel 1 is the signed distance,
        channel 2 the clearance when the volume has one (world units)."""
        return trilinear(table, self.resolution, (points - self.aabb_min) * self.inv_size)

    def forward(self, points: Tensor) -> Tensor:
        return self.lookup(self.table(), points)


class LSTMCell(nn.Module):
    """A standard LSTM cell from two Linear layers, sigmoid and tanh (nn.LSTMCell exports as a
    recurrent op with its own state handling; this stays four plain matmul-and-activation nodes)."""

    def __init__(self, inputs: int, hidden: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.x2g = nn.Linear(inputs, 4 * hidden)
        self.h2g = nn.Linear(hidden, 4 * hidden, bias=False)
        with torch.no_grad():  # forget-gate bias 1: the usual start that keeps early memory
            self.x2g.bias[hidden : 2 * hidden].fill_(1.0)

    def forward(self, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        return self.update(self.x2g(x), h, c)

    def update(self, x_gates: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        """One step from the input's gate pre-activations x2g(x), computed by the caller (which can
        hoist the parts of x that do not change between steps out of the loop)."""
        g = x_gates + self.h2g(h)
        i, f, gg, o = torch.split(g, self.hidden, dim=-1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, c


@dataclass(frozen=True)
class RaymarcherConfig:
    """hidden: LSTM width (SRN used 16, the research 512; on the synth scan 8 fits as well as 16 and
    the march costs less).
    steps: fixed number of marching steps. grid: feature-volume resolution per axis.
    learned: trainable feature channels. step_scale: largest learned correction per step, in
    normalised units (the box's longest side = 1). occupancy_alpha: a vertex is occupied when one
    voxel length of its density would absorb this fraction of the light. skip_below: when rendering
    with skip_empty, rays whose march opacity is below this skip the full field and render as the
    background (the Raymarcher's colour moves by at most this fraction of |colour - background|);
    on a scan of an object against a backdrop that is most rays.
    bounded: every step forward is at most the volume's clearance at its point plus
    overshoot (normalised units): the march cannot step past an occupied cell, whatever the
    sphere-tracing gain and the LSTM's correction ask for (a thin part, a cup's rim).
    Needs a volume with a clearance channel.
    window_head: the march also says where along the ray the light lies, as how far in front of
    and behind its depth (`window`, world units, at least window_min normalised units each way),
    from the same inputs as the opacity (detached: fitting it leaves the march alone); AVR renders
    that stretch instead of a fixed one. It starts at +/-window_init.
    blend_head: the march also says how the ray's light is shared between the point it ends at
    (within a narrow band around it, distill.BLEND_BAND), what lies in front of that and what lies behind
    it, and how far in front and behind those two parts' light sits (a small MLP on the same
    detached inputs as the window, fitted to the teacher's split of the light around its depth).
    A ray whose two side parts hold at least blend_min of its light reads its colour at those two
    points as well and blends the three by the shares: the rays that graze an edge, where the
    field renders part of the near surface and part of what is behind it, which one colour at one
    point cannot be (the glossy object's dark sphere over its pale turntable lost the Raymarcher
    1.2 of its 1.6 dB at 320x240 on the sphere's outline, 2 % of the pixels). Every other ray
    reads one colour, as without the head. It starts below blend_min everywhere. Off by default:
    on the glossy object (refit, torch on the 3 held-out views) it took the Raymarcher from -0.95
    to -1.41 dB at 160x120 and from -1.62 to -1.74 at 320x240 (AVR, whose fill takes the blended
    colour: -0.46 to -0.39, -0.68 to -0.63), with half the rays blending at blend_min 0.1 and the
    colour polish twice as long; with teacher-given shares and points, on the sphere's outline
    only, the same three reads cut the outline's error by 40 % (README, Previews).
    mix_head: rays that graze an edge read a second colour and mix it in. A ray grazes when the
    feature volume's distance mix_probe (normalised units) behind its final point is positive: it
    leaves the surface there, into space other rays crossed (the outline of a sphere over the
    table behind it). Only those rays read the colour at the window's back end (t + window behind,
    within the box: what lies behind the edge) and mix it in by a share a small MLP (mix_hidden)
    gives from the march's summary, the feature volume at the probe and the two colours; the
    colour polish fits it on the image with the colour copy. Every other ray reads one colour.
    Needs the window head. On the glossy object (refit, torch on the 3 held-out views) it took
    the Raymarcher from -0.95 to -0.52 dB at 160x120 and from -1.62 to -0.86 at 320x240 (AVR,
    whose fill takes the mixed colour, -0.37 to -0.32 and -0.48 to -0.42); 23 % of the kept fit
    rays graze there (README, Previews).
    mix_reach: the second colour is read at most this far (normalised units) behind the point,
    not at the window's back end itself (0: there). The field spreads the glossy object's light
    deep behind its surface, so its window's back end lies a median 0.105 box sides behind the
    point, past the edge the ray grazes. 0.05 against the window's end (refit, ONNX, 3 held-out
    views): glossy seed 0 -0.93 -> -0.46 dB at 160x120 and -1.31 -> -1.07 at 320x240, seed 1
    -0.51 -> -0.46 and -1.05 -> -1.05; the demo gear's fresh field -0.84 -> -0.73 and -0.80 ->
    -0.66 (seeds 0, 1; 160x120); the cup -0.30 -> -0.32 and -0.27 -> -0.31. AVR within 0.04 dB
    of before on each (README, Previews). A background further behind the edge than mix_reach
    is then not what the second read sees (tests: the plate before a far wall needs 0)."""

    hidden: int = 8
    steps: int = 10
    grid: int = 64
    learned: int = 2
    step_scale: float = 0.05
    occupancy_alpha: float = 0.1
    skip_below: float = 1.0 / 255.0
    bounded: bool = False
    overshoot: float = 0.01
    window_head: bool = True
    window_min: float = 0.01
    window_init: float = 0.08
    blend_head: bool = False
    blend_min: float = 0.1
    blend_hidden: int = 16
    mix_head: bool = True
    mix_probe: float = 0.05
    mix_reach: float = 0.05
    mix_hidden: int = 16

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


# The window head's outputs are in tenths of a box side (softplus is gentle around 1), so its
# starting bias and its steps sit where Adam's learning rate suits them.
_WINDOW_SCALE = 0.1


class Raymarcher(nn.Module):
    """Marches from the scene-box entry. Each step reads the feature volume at the current point and
    moves by the signed distance to occupied space (sphere tracing on the distilled occupancy grid)
    plus a bounded correction the LSTM predicts, so an untrained marcher already lands on the
    occupancy boundary and training only has to move it to the field's expected depth."""

    def __init__(
        self, scene: SceneBox, volume: FeatureVolume, config: RaymarcherConfig = RaymarcherConfig(),
        colour: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        # The field the final point's colour is read from, when the Raymarcher has its own copy
        # (fine-tuned for single-point reads; see distill.FitConfig.colour); else the shared field.
        self.colour = colour
        self.scene = scene
        lo, hi, unit = scene_tensors(scene)
        self.register_buffer("aabb_min", lo)
        self.register_buffer("aabb_max", hi)
        self.unit = unit
        self.volume = volume
        n_in = volume.channels + 3 + 1
        self.cell = LSTMCell(n_in, config.hidden)
        self.step_head = nn.Linear(config.hidden, 1)
        # Opacity reads the last state and features plus two march summaries that separate hits from
        # misses almost linearly: the closest the ray came to occupied space, and how much of its
        # box span is left (a miss runs out at the exit).
        self.opacity_head = nn.Linear(config.hidden + volume.channels + 2, 1)
        self.window_head = None
        if config.window_head:
            self.window_head = nn.Linear(config.hidden + volume.channels + 2, 2)
            with torch.no_grad():  # softplus(bias) + window_min = window_init, both ways
                self.window_head.weight.zero_()
                x = max(config.window_init - config.window_min, 1e-3)
                self.window_head.bias.fill_(math.log(math.expm1(x / _WINDOW_SCALE)))
        self.blend_head = None
        if config.blend_head:
            n_sum = config.hidden + volume.channels + 2
            self.blend_head = nn.Sequential(nn.Linear(n_sum, config.blend_hidden), nn.ReLU(),
                                            nn.Linear(config.blend_hidden, 5))
            with torch.no_grad():  # all light at the point (side shares ~2 % each), reaches ~0.05
                last = self.blend_head[2]
                last.weight.mul_(0.1)
                last.bias.copy_(torch.tensor([0.0, 4.0, 0.0, 0.0, 0.0]))
                last.bias[3:].fill_(math.log(math.expm1(0.05 / _WINDOW_SCALE)))
        self.mix_head = None
        if config.mix_head:
            if not config.window_head:
                raise ValueError("a mix head reads its second colour at the window's back end; it needs window_head")
            n_mix = config.hidden + 2 * volume.channels + 2 + 6
            self.mix_head = nn.Sequential(nn.Linear(n_mix, config.mix_hidden), nn.ReLU(), nn.Linear(config.mix_hidden, 1))
            with torch.no_grad():  # starts at ~2 % of the second colour
                self.mix_head[2].weight.mul_(0.1)
                self.mix_head[2].bias.fill_(-4.0)
        # Network inputs in normalised units: log density / 10, distance / box side; learned as is.
        if config.bounded and not volume.has_clearance:
            raise ValueError("a bounded march needs a feature volume with a clearance channel")
        scale = torch.ones(volume.channels)
        scale[0], scale[1] = 0.1, 1.0 / unit
        if volume.has_clearance:
            scale[2] = 1.0 / unit
        self.register_buffer("feat_scale", scale)
        # Sphere-tracing gain per step, learned: > 1 over-relaxes where the distance field is loose.
        self.gain = nn.Parameter(torch.ones(config.steps))
        with torch.no_grad():
            self.step_head.weight.zero_()
            self.step_head.bias.zero_()

    def march(self, origins: Tensor, directions: Tensor) -> dict[str, Tensor]:
        """Returns t (N,) final distance clamped to the box, t_raw (unclamped, for the range
        regulariser), opacity (N,) in [0, 1] (0 for rays that miss the box), hit (N,), t0, t1."""
        t0, t1, hit = ray_box(origins, directions, self.aabb_min, self.aabb_max, self.scene.near, self.scene.far)
        # A miss can have an entry distance of ~1e9 (near-parallel slabs); park it at `near` so no
        # huge number reaches the march, its gradients or the range regulariser.
        near = torch.full_like(t0, self.scene.near)
        t0 = torch.where(hit, t0, near)
        t1 = torch.where(hit, t1, near)
        span = t1 - t0 + 1e-6
        n = origins.shape[0]
        h = origins.new_zeros(n, self.config.hidden)
        c = origins.new_zeros(n, self.config.hidden)
        t = t0
        t_raw = t0
        closest = None
        # The cell's input is (features, direction, progress); the direction's share of the gates
        # is the same at every step, so it is computed once (the graph's steps are the hot loop).
        n_feat = self.volume.channels
        w = self.cell.x2g.weight
        w_step = torch.cat([w[:, :n_feat], w[:, n_feat + 3 :]], dim=1)
        dir_gates = directions @ w[:, n_feat : n_feat + 3].t() + self.cell.x2g.bias
        inv_span = 1.0 / span
        table = self.volume.table()
        for k in range(self.config.steps):
            feats = self.volume.lookup(table, origins + t.unsqueeze(-1) * directions)
            distance = feats[:, 1:2]
            closest = distance if closest is None else torch.minimum(closest, distance)
            progress = ((t - t0) * inv_span).unsqueeze(-1)
            x_gates = torch.cat([feats, progress], dim=-1) @ w_step.t() + dir_gates
            h, c = self.cell.update(x_gates, h, c)
            step = self.gain[k] * distance[:, 0] + self.config.step_scale * self.unit * torch.tanh(self.step_head(h)[:, 0])
            if self.config.bounded:
                step = torch.minimum(step, feats[:, 2] + self.config.overshoot * self.unit)
            t_raw = t + step
            t = torch.minimum(torch.maximum(t_raw, t0), t1)
        scaled = self.volume.lookup(table, origins + t.unsqueeze(-1) * directions) * self.feat_scale
        closest = torch.minimum(closest * self.feat_scale[1], scaled[:, 1:2])  # in box sides
        left = ((t1 - t) / span).unsqueeze(-1)
        summary = torch.cat([h, scaled, closest, left], dim=-1)
        logit = self.opacity_head(summary)[:, 0]
        opacity = torch.sigmoid(logit) * hit.to(origins.dtype)
        out = {"t": t, "t_raw": t_raw, "opacity": opacity, "hit": hit, "t0": t0, "t1": t1}
        if self.window_head is not None:
            # A read-out of the march: its loss must not move the march (detached), which it did
            # through the shared state (the cup's Raymarcher lost 0.6 dB).
            reach = _WINDOW_SCALE * nn.functional.softplus(self.window_head(summary.detach())) + self.config.window_min
            out["window"] = reach * self.unit  # (N, 2): in front of t, behind it
            if self.mix_head is not None:
                # The ray grazes when the feature volume's distance is positive mix_probe behind
                # its point (it leaves the surface there); those rays read a second colour at the
                # window's back end (what lies behind the edge) and mix it in (mix_colours).
                probe = self.volume.lookup(table, origins + (t + self.config.mix_probe * self.unit).unsqueeze(-1) * directions)
                out["mix_gate"] = probe[:, 1] > 0.0
                out["mix_feats"] = torch.cat([summary, probe * self.feat_scale], dim=-1).detach()
                behind = out["window"][:, 1]
                if self.config.mix_reach > 0:  # the second colour at most mix_reach behind the point
                    behind = torch.clamp(behind, max=self.config.mix_reach * self.unit)
                out["t_mix"] = torch.minimum(t + behind, t1).detach()
        if self.blend_head is not None:
            b = self.blend_head(summary.detach())
            out["blend_logits"] = b[:, :3]  # (N, 3): light in front of t, at t, behind it
            out["blend_reach"] = _WINDOW_SCALE * nn.functional.softplus(b[:, 3:]) * self.unit  # (N, 2) world
        return out


def rays_to_render(march: dict[str, Tensor], skip_below: float) -> tuple[Tensor, Tensor]:
    """(keep (N,) bool, its indices (K,) int64): the rays that hit the box and that the march gives
    at least `skip_below` opacity. The others are background, so the full field is not asked.
    The index list has a data-dependent length: it exports to NonZero, and Gather / ScatterND."""
    keep = march["hit"] & (march["opacity"] >= skip_below)
    return keep, torch.nonzero(keep).reshape(-1)


def scatter_rays(values: Tensor, index: Tensor, fill: Tensor) -> Tensor:
    """fill (N, ...) with rows `index` replaced by values (K, ...): the inverse of index_select."""
    return fill.index_copy(0, index, values)


def rays_to_blend(march: dict[str, Tensor], keep: Tensor, blend_min: float) -> tuple[Tensor, Tensor]:
    """(shares (N, 3) of the light in front of the march's point, at it and behind it; indices
    (B,) of the `keep` rays whose two side shares reach blend_min, the ones that read three colours)."""
    shares = torch.softmax(march["blend_logits"], dim=-1)
    side = shares[:, 0] + shares[:, 2]
    return shares, torch.nonzero(keep & (side >= blend_min)).reshape(-1)


def blend_points(march: dict[str, Tensor], origins: Tensor, directions: Tensor, index: Tensor) -> Tensor:
    """(B, 2, 3): the points in front of and behind the march's point where rays `index` read
    their side colours, within the ray's box span."""
    t = march["t"].index_select(0, index)
    reach = march["blend_reach"].index_select(0, index)
    t_front = torch.maximum(t - reach[:, 0], march["t0"].index_select(0, index))
    t_back = torch.minimum(t + reach[:, 1], march["t1"].index_select(0, index))
    ts = torch.stack([t_front, t_back], dim=-1)  # (B, 2)
    o, d = origins.index_select(0, index), directions.index_select(0, index)
    return o.unsqueeze(1) + ts.unsqueeze(-1) * d.unsqueeze(1)


def blend_colours(colour_field: PointField, march: dict[str, Tensor], origins: Tensor, directions: Tensor,
                  rgb_point: Tensor, keep: Tensor, blend_min: float) -> Tensor:
    """rgb_point (N, 3) with the rays_to_blend rows replaced by the share-weighted colours at the
    front point, the march's point and the back point (one field evaluation of 2B points)."""
    shares, index = rays_to_blend(march, keep, blend_min)
    b = index.shape[0]
    pts = blend_points(march, origins, directions, index)
    d = directions.index_select(0, index)
    _, side = colour_field.query(pts.reshape(2 * b, 3), d.unsqueeze(1).expand(b, 2, 3).reshape(2 * b, 3))
    side = side.reshape(b, 2, 3)
    s = shares.index_select(0, index)
    mixed = s[:, 0:1] * side[:, 0] + s[:, 1:2] * rgb_point.index_select(0, index) + s[:, 2:3] * side[:, 1]
    return rgb_point.index_copy(0, index, mixed)


def rays_to_mix(march: dict[str, Tensor], keep: Tensor) -> Tensor:
    """Indices (B,) of the `keep` rays that graze (the march's mix_gate): the ones that read a
    second colour (mix_colours)."""
    return torch.nonzero(keep & march["mix_gate"]).reshape(-1)


def mix_weight(marcher: "Raymarcher", feats: Tensor, c_point: Tensor, c_behind: Tensor) -> Tensor:
    """(B, 1): the share of the colour behind the edge in a grazing ray's colour, from the march's
    summary and the two colours read (detached: they are inputs, not what it moves)."""
    x = torch.cat([feats, c_point.detach(), c_behind.detach()], dim=-1)
    return torch.sigmoid(marcher.mix_head(x))


def mix_colours(colour_field: PointField, marcher: "Raymarcher", march: dict[str, Tensor], origins: Tensor,
                directions: Tensor, rgb_point: Tensor, keep: Tensor) -> Tensor:
    """rgb_point (N, 3) with the rays_to_mix rows replaced by their mix of the colour at the
    march's point and the colour at t_mix (one field evaluation of B points)."""
    index = rays_to_mix(march, keep)
    o, d = origins.index_select(0, index), directions.index_select(0, index)
    _, behind = colour_field.query(o + march["t_mix"].index_select(0, index).unsqueeze(-1) * d, d)
    at = rgb_point.index_select(0, index)
    a = mix_weight(marcher, march["mix_feats"].index_select(0, index), at, behind)
    return rgb_point.index_copy(0, index, (1.0 - a) * at + a * behind)


def render_raymarcher(
    field: PointField, marcher: Raymarcher, origins: Tensor, directions: Tensor, background: Tensor,
    detach_point: bool = False, skip_empty: bool = False, blend: bool = True,
) -> dict[str, Tensor]:
    """March, then one full-field evaluation at the final point (in the marcher's own colour copy
    of the field if it has one): rgb (N, 3), depth (N,) (far for rays that miss the box or are
    skipped), opacity (N,), plus the march's t and t_raw for the fit's losses. `detach_point` keeps
    the image loss from moving the final point (the fit supervises depth on its own). `skip_empty`
    evaluates the field only on rays_to_render (the exported graph does; the fit does not, so
    every ray's opacity gets its gradient). `blend` (with a blend head) reads the rays_to_blend
    three colours (blend_colours); the march's fit leaves it off."""
    m = marcher.march(origins, directions)
    t_point = m["t"].detach() if detach_point else m["t"]
    colour_field = marcher.colour if marcher.colour is not None else field
    points = origins + t_point.unsqueeze(-1) * directions
    far = torch.full_like(m["t"], marcher.scene.far)
    if skip_empty:
        keep, index = rays_to_render(m, marcher.config.skip_below)
        _, rgb_kept = colour_field.query(points.index_select(0, index), directions.index_select(0, index))
        rgb_point = scatter_rays(rgb_kept, index, torch.zeros_like(points))
        opacity = torch.where(keep, m["opacity"], torch.zeros_like(m["opacity"]))
        depth = torch.where(keep, m["t"], far)
    else:
        _, rgb_point = colour_field.query(points, directions)
        keep = m["hit"]
        opacity = m["opacity"]
        depth = torch.where(m["hit"], m["t"], far)
    if blend and "blend_logits" in m:
        rgb_point = blend_colours(colour_field, m, origins, directions, rgb_point, keep, marcher.config.blend_min)
    if blend and "mix_gate" in m:
        rgb_point = mix_colours(colour_field, marcher, m, origins, directions, rgb_point, keep)
    op = opacity.unsqueeze(-1)
    rgb = op * rgb_point + (1.0 - op) * background
    out = {"rgb": rgb, "depth": depth, "opacity": opacity, "t": m["t"], "t_raw": m["t_raw"], "hit": m["hit"]}
    for k in ("window", "blend_logits", "blend_reach"):
        if k in m:
            out[k] = m[k]
    return out
