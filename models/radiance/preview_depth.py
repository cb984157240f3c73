"""How well the Raymarcher's depth agrees with the volume baseline's on held-out rays: the figures
that say whether a preview's error is a wrong colour or a wrong surface.

Pure measurement over a frozen field and a fitted marcher; it never fits or changes either.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from radiance.distill import Teacher, teacher_from_weights, uniform_weights
from radiance.renderers.raymarcher import PointField, Raymarcher
from radiance.scene import SceneBox


@dataclass(frozen=True)
class DepthAgreement:
    """Over the rays the baseline renders opaque (opacity > 0.5), in box sides (the scene box's
    longest side = 1): the march's distance from the baseline's median depth (median, p90, p99),
    the fraction of those rays whose first surface (where the baseline first loses 5 % of the
    light) lies outside the AVR window around the march's depth (the march's own window when it
    has one, else +/- avr_delta), and the fraction the march ends behind that first surface by
    more than the window reaches in front of it (passed through a thin part or into a
    concavity's far wall)."""

    opaque_rays: int
    median: float
    p90: float
    p99: float
    first_surface_outside_window: float
    behind_first_surface: float

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


@torch.no_grad()
def baseline_teacher(field: PointField, scene: SceneBox, origins: Tensor, directions: Tensor, samples: int,
                     chunk: int = 4096) -> Teacher:
    """The volume baseline's median depth, first surface and opacity along each ray."""
    parts = [teacher_from_weights(uniform_weights(field, scene, origins[s:s + chunk], directions[s:s + chunk], samples),
                                  scene.far)
             for s in range(0, origins.shape[0], chunk)]
    return Teacher.cat(parts)


@torch.no_grad()
def depth_agreement(field: PointField, marcher: Raymarcher, origins: Tensor, directions: Tensor, samples: int,
                    avr_delta: float, chunk: int = 4096, base: Teacher | None = None) -> DepthAgreement:
    """The DepthAgreement of `marcher` with the `samples`-sample baseline on these rays (`base`: its
    baseline_teacher, when the caller has it already)."""
    scene, unit = marcher.scene, marcher.unit
    if base is None:
        base = baseline_teacher(field, scene, origins, directions, samples, chunk)
    marches = [marcher.march(origins[s:s + chunk], directions[s:s + chunk]) for s in range(0, origins.shape[0], chunk)]
    t = torch.cat([m["t"] for m in marches])
    if all("window" in m for m in marches):  # the march's own window, as AVR renders it
        window = torch.cat([m["window"] for m in marches]) / unit
        ahead, behind = window[:, 0], window[:, 1]
    else:
        ahead = behind = torch.full_like(t, avr_delta)
    opaque = base.opacity > 0.5
    n = int(opaque.sum())
    if n == 0:
        nan = float("nan")
        return DepthAgreement(0, nan, nan, nan, nan, nan)
    err = (t - base.depth).abs()[opaque] / unit
    q = torch.quantile(err, torch.tensor([0.5, 0.9, 0.99]))
    gap = (t - base.front)[opaque] / unit
    ahead, behind = ahead[opaque], behind[opaque]
    return DepthAgreement(
        opaque_rays=n, median=float(q[0]), p90=float(q[1]), p99=float(q[2]),
        first_surface_outside_window=float(((gap > ahead) | (-gap > behind)).float().mean()),
        behind_first_surface=float((gap > ahead).float().mean()),
    )
