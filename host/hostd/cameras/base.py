"""What every camera gives the sequencer: open, capture at a pose, close, and its intrinsics.

It defines the interface and the error; it never knows about scans, rigs or files.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hostd.errors import HostdError


class CameraError(HostdError):
    """A camera that cannot open or deliver a frame; the scan pauses on it."""


@dataclass(frozen=True)
class Capture:
    """One frame: RGB uint8 (H, W, 3), an optional alpha mask (H, W) and capture facts."""

    rgb: np.ndarray
    alpha: np.ndarray | None
    info: dict[str, Any]


class Camera:
    """Base class; ``capture(arc, table)`` gets the pose the rig *reported* after arriving."""

    kind = "base"

    def open(self) -> "Camera":
        return self

    def capture(self, arc: float, table: float) -> Capture:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def scene_info(self) -> dict[str, Any]:
        """What this camera knows of the scene, for the dataset's `arcscan` block: a simulated
        world knows its backdrop colour (`background`, which trainers composite on and carve
        empty space by) and the object's box (`scene_aabb`); a real camera knows neither."""
        return {}

    def truth(self) -> Any:
        """Where a simulated imperfect rig's camera really is (a hostd.dataset.Truth without
        frames; each capture's info then has `truth`), or None: a real camera cannot know."""
        return None

    @property
    def intrinsics(self) -> Any:
        """A hostd.geometry.Intrinsics at the size this camera delivers."""
        raise NotImplementedError

    def __enter__(self) -> "Camera":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
