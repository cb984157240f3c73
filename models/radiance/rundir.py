"""The run folder: one owner for the names of everything a run keeps on disk.

Training, evaluation, export and the services that drive them (hostd, which only reads the
paths it is given) agree on these names through RunDir; it reads small JSON files and never
imports torch or a model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from radiance.errors import RadianceError

CONFIG_FILE = "config.json"
DATASET_FILE = "dataset.json"
CHECKPOINT_FILE = "checkpoint.pt"
CHECKPOINT_INFO = "checkpoint.json"  # small sidecar: step and time of checkpoint.pt, cheap to poll
METRICS_FILE = "metrics.jsonl"
PLOT_FILE = "train_psnr.png"
SNAPSHOT_DIR = "snapshots"
EVAL_FILE = "eval.json"
RENDER_DIR = "renders"
ONNX_DIR = "onnx"
PREVIEWS_DIR = "previews"
RAYMARCHER_FIT = "raymarcher.pt"  # the fitted Raymarcher (march, feature volume, colour copy)
ONNX_RENDERERS = ("volume", "raymarcher", "avr")


@dataclass(frozen=True)
class RunDir:
    """Paths inside one run folder, and the few reads that need no model."""

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    @property
    def config(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def dataset(self) -> Path:
        return self.path / DATASET_FILE

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINT_FILE

    @property
    def checkpoint_info(self) -> Path:
        return self.path / CHECKPOINT_INFO

    @property
    def metrics(self) -> Path:
        return self.path / METRICS_FILE

    @property
    def plot(self) -> Path:
        return self.path / PLOT_FILE

    @property
    def snapshots(self) -> Path:
        return self.path / SNAPSHOT_DIR

    def eval(self, name: str = EVAL_FILE) -> Path:
        return self.path / name

    @property
    def renders(self) -> Path:
        return self.path / RENDER_DIR

    @property
    def onnx_dir(self) -> Path:
        return self.path / ONNX_DIR

    def onnx(self, renderer: str) -> Path:
        return self.onnx_dir / f"{renderer}.onnx"

    @property
    def previews(self) -> Path:
        return self.path / PREVIEWS_DIR

    @property
    def raymarcher_fit(self) -> Path:
        return self.previews / RAYMARCHER_FIT

    def is_run(self) -> bool:
        return self.config.is_file()

    def read_json(self, path: Path) -> Any:
        """A JSON file of this run; RadianceError naming the file if it is missing or broken."""
        try:
            return json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise RadianceError(f"{path}: missing") from None
        except (OSError, ValueError) as exc:
            raise RadianceError(f"{path}: unreadable ({exc})") from None

    def config_json(self) -> dict[str, Any]:
        if not self.is_run():
            raise RadianceError(f"{self.path}: not a run directory (no {CONFIG_FILE})")
        return self.read_json(self.config)

    def checkpoint_step(self) -> int | None:
        """The step of the last checkpoint (from its sidecar), None before the first."""
        try:
            return int(json.loads(self.checkpoint_info.read_text())["step"])
        except (OSError, ValueError, KeyError, TypeError):
            return None
