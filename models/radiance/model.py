"""The model interface every radiance field implements, and the registry that names them.

Training, evaluation and export talk to models only through `RadianceModel`; this module must never
import a concrete field eagerly (the registry imports it on first use, so a missing one is harmless).
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor, nn

from radiance.errors import RadianceError
from radiance.model_catalog import MODELS
from radiance.scene import SceneBox


class RadianceModel(nn.Module):
    """Base class: a field plus its sampler and renderer, as a function of rays.

    Subclasses implement `render_rays`. Everything that must survive a checkpoint (occupancy grids
    included) lives in parameters or registered buffers, so `state_dict()` is the whole model; a
    private torch.Generator should be saved through nn.Module's get_extra_state/set_extra_state so
    a resumed run draws the same numbers. The class attributes are the training defaults that
    `radiance train` uses unless --lr / --batch-rays say otherwise.
    """

    default_lr: float = 5e-4
    default_batch_rays: int = 1024
    # Final learning rate as a fraction of the first; decayed exponentially over the budget.
    default_lr_final: float = 0.1

    def render_rays(
        self,
        origins: Tensor,
        directions: Tensor,
        near: Tensor,
        far: Tensor,
        background: Tensor,
        training: bool,
    ) -> dict[str, Tensor]:
        """Render R rays.

        origins, directions: (R, 3) world frame, directions unit length. near, far: (R,) distances
        along the ray. background: (3,) or (R, 3) colour in [0, 1]. training: True inside the
        training loop (stratified jitter, occupancy-grid bookkeeping), False for evaluation.
        Returns at least rgb (R, 3), depth (R,), opacity (R,); extra keys are allowed (e.g.
        rgb_coarse) and are consumed by `loss`.
        """
        raise NotImplementedError

    def loss(self, outputs: dict[str, Tensor], target_rgb: Tensor) -> Tensor:
        """Training loss for one batch; default MSE on rgb. Override to add coarse/regularisers."""
        return torch.mean((outputs["rgb"] - target_rgb) ** 2)

    def on_train_step(self, step: int) -> None:
        """Called after every optimiser step (e.g. to refresh an occupancy grid). Default: nothing."""

    def param_groups(self, lr: float) -> list[dict[str, Any]]:
        """Optimiser parameter groups; override to give e.g. a hash grid and an MLP different lrs."""
        return [{"params": [p for p in self.parameters() if p.requires_grad], "lr": lr}]


@dataclass(frozen=True)
class ModelEntry:
    """Where a model lives: `module` is imported on first use, then `config` and `model` read from it.

    `model` is called as model(config, scene: SceneBox) -> RadianceModel.
    """

    name: str
    module: str
    config: str
    model: str
    description: str = ""


# The descriptions are the catalogue's (radiance.model_catalog, read without torch).
_REGISTRY: dict[str, ModelEntry] = {
    "fast": ModelEntry("fast", "radiance.fields.fast", "FastConfig", "FastModel",
                       MODELS["fast"]["description"]),
    "tinynerf": ModelEntry("tinynerf", "radiance.fields.tinynerf", "TinyNerfConfig", "TinyNerfModel",
                           MODELS["tinynerf"]["description"]),
    "nerf": ModelEntry("nerf", "radiance.fields.nerf", "NerfConfig", "NerfModel",
                       MODELS["nerf"]["description"]),
}


def register_model(entry: ModelEntry) -> None:
    """Add or replace a registry entry (plugins, tests)."""
    _REGISTRY[entry.name] = entry


def model_names() -> list[str]:
    return list(_REGISTRY)


def resolve_model(name: str) -> tuple[type, Callable[..., RadianceModel]]:
    """Return (config dataclass, constructor) for a registered model name."""
    entry = _REGISTRY.get(name)
    if entry is None:
        raise RadianceError(f"unknown model {name!r}; choose one of: {', '.join(_REGISTRY)}")
    try:
        module = importlib.import_module(entry.module)
    except ModuleNotFoundError as exc:
        if exc.name == entry.module:
            raise RadianceError(f"model {name!r} is not available in this build ({entry.module} is missing)") from exc
        raise
    return getattr(module, entry.config), getattr(module, entry.model)


def make_config(name: str, overrides: dict[str, Any] | None = None) -> Any:
    """Build model `name`'s config from its defaults plus `overrides`; unknown keys are an error."""
    config_cls, _ = resolve_model(name)
    overrides = dict(overrides or {})
    known = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise RadianceError(
            f"model {name!r} has no option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    return config_cls(**overrides)


def build_model(name: str, scene: SceneBox, config: Any | None = None) -> RadianceModel:
    """Construct model `name` for `scene`, with `config` or the defaults."""
    config_cls, ctor = resolve_model(name)
    model = ctor(config if config is not None else config_cls(), scene)
    if not isinstance(model, RadianceModel):
        raise RadianceError(f"model {name!r} constructor returned {type(model).__name__}, not a RadianceModel")
    return model
