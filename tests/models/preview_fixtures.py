"""A small stand-in radiance field and scene for the preview tests: an opaque coloured sphere whose
colour also runs through a real hash-grid encoding, so export exercises the same gathers as a field.

Deterministic and analytic where the tests need ground truth; it never trains.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from radiance.field_components.grid_encoding import HashGridEncoding
from radiance.scene import SceneBox

SCENE = SceneBox(aabb_min=(-1.0, -1.0, -1.0), aabb_max=(1.0, 1.0, 1.0), near=1.0, far=5.0)
RADIUS = 0.5


class SphereField(nn.Module):
    """sigma = 200 inside a sphere of radius 0.5 (soft edge), colour varying with position and view."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.encoding = HashGridEncoding(levels=4, features_per_level=2, log2_table_size=12,
                                         base_resolution=4, max_resolution=32, init_scale=0.5)
        with torch.no_grad():
            self.encoding.table.uniform_(-0.5, 0.5, generator=g)
        self.head = nn.Linear(self.encoding.n_output_dims + 3, 3)
        with torch.no_grad():
            self.head.weight.normal_(0.0, 0.3, generator=g)
            self.head.bias.zero_()

    def density(self, points: Tensor) -> Tensor:
        r = torch.linalg.norm(points, dim=-1)
        return 200.0 * torch.sigmoid((RADIUS - r) * 60.0)

    def query(self, points: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        x01 = (points + 1.0) * 0.5
        feats = self.encoding(x01)
        base = torch.stack([torch.sin(3.0 * points[:, 0]), torch.cos(3.0 * points[:, 1]), torch.sin(2.0 * points[:, 2])], -1)
        rgb = torch.sigmoid(1.5 * base + 0.3 * self.head(torch.cat([feats, directions], dim=-1)))
        return self.density(points), rgb


def orbit_rays(n_views: int, width: int, height: int, radius: float = 3.0, seed: int = 0) -> tuple[Tensor, Tensor, np.ndarray]:
    """Pixel rays of `n_views` cameras on a ring around the sphere, looking at the origin (OpenGL
    camera: -z forward, y up). Returns origins, directions (V*H*W, 3) and c2w (V, 3, 4)."""
    rng = np.random.default_rng(seed)
    focal = 0.9 * width
    origins, dirs, poses = [], [], []
    for v in range(n_views):
        az = 2 * math.pi * v / n_views + rng.uniform(-0.1, 0.1)
        el = rng.uniform(0.2, 0.6)
        eye = radius * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        fwd = -eye / np.linalg.norm(eye)
        right = np.cross(fwd, [0.0, 0.0, 1.0]); right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        c2w = np.stack([right, up, -fwd, eye], axis=1)
        poses.append(c2w)
        ys, xs = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
        d_cam = np.stack([(xs + 0.5 - width / 2) / focal, -(ys + 0.5 - height / 2) / focal, -np.ones_like(xs, float)], -1)
        d = d_cam.reshape(-1, 3) @ c2w[:, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        dirs.append(d)
        origins.append(np.broadcast_to(eye, d.shape))
    o = torch.from_numpy(np.concatenate(origins)).float()
    d = torch.from_numpy(np.concatenate(dirs)).float()
    return o, d, np.stack(poses).astype(np.float32)


def small_marcher_config():
    from radiance.renderers.raymarcher import RaymarcherConfig

    return RaymarcherConfig(hidden=8, steps=10, grid=24)


@pytest.fixture(scope="session")
def sphere_field() -> SphereField:
    return SphereField().eval()


# Each test module imports these fixtures, which makes pytest see one definition per module; this
# cache keeps the expensive ones (fit, export) to once per session all the same.
_SESSION: dict[str, object] = {}


@pytest.fixture(scope="session")
def fitted(sphere_field):
    """A Raymarcher fitted on the sphere (about ten seconds on a free core), and the fit's losses."""
    if "fitted" not in _SESSION:
        _SESSION["fitted"] = _fit(sphere_field)
    return _SESSION["fitted"]


def _fit(sphere_field):
    from radiance.distill import FitConfig, fit_raymarcher
    from radiance.renderers.avr import render_volume_uniform

    torch.manual_seed(0)
    bg = torch.ones(3)
    # 64x48 views: the feature volume is carved by these rays, and fewer leave gaps in it.
    o, d, _ = orbit_rays(6, 64, 48)
    with torch.no_grad():
        target = render_volume_uniform(sphere_field, SCENE, o, d, 256, bg)["rgb"]
    marcher, parts = fit_raymarcher(sphere_field, SCENE, o, d, target, bg, small_marcher_config(),
                                    FitConfig(iterations=150, batch=512, pool=18432, teacher_samples=128,
                                              colour_iterations=100, colour_batch=2048))
    return marcher.eval(), parts


@pytest.fixture(scope="session")
def exported(sphere_field, tmp_path_factory):
    if "exported" not in _SESSION:
        _SESSION["exported"] = _export(sphere_field, tmp_path_factory)
    return _SESSION["exported"]


def _export(sphere_field, tmp_path_factory):
    """The three graphs of the sphere exported once per session: (run dir, paths, torch graphs, spec).

    An unfitted Raymarcher with 3 steps: parity needs the same ops, not a good march, and every
    unrolled step adds a minute of export time on a busy 2-core machine."""
    from radiance.distill import build_feature_volume
    from radiance.export import PreviewSpec, build_graphs, export_previews
    from radiance.renderers.raymarcher import Raymarcher, RaymarcherConfig

    torch.manual_seed(0)
    cfg = RaymarcherConfig(hidden=8, steps=3, grid=16)
    marcher = Raymarcher(SCENE, build_feature_volume(sphere_field, SCENE, cfg), cfg).eval()
    spec = PreviewSpec(sphere_field, marcher, SCENE, (1.0, 1.0, 1.0), volume_samples=24,
                       info={"training_psnr": 31.5, "eval_psnr": 30.25,
                             "camera": {"centre": [0.0, 0.0, 0.0], "radius": 3.0, "elevation_deg": 25.0,
                                        "fov_x_deg": 55.0, "width": 40, "height": 30, "up": [0.0, 0.0, 1.0]}})
    out = tmp_path_factory.mktemp("previews") / "run"
    paths = export_previews(spec, out / "onnx")
    return out, paths, build_graphs(spec), spec
