"""What every camera gives the sequencer: open, capture at a pose, close, and its intrinsics;
the settings it has (exposure, focus...) and the one lock that shares it between a scan and a
live view.

It defines the interface and the errors; it never knows about rigs or files.
"""

from __future__ import annotations

import logging
import math
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from hostd.errors import HostdError

log = logging.getLogger(__name__)


class CameraError(HostdError):
    """A camera that cannot open or deliver a frame; the scan pauses on it."""


class CameraReadError(CameraError):
    """The camera gave no frame: a failed read, or a device gone that does not open again (a
    pulled cable, a USB hiccup). Every camera raises this one type for it, so the sequencer can
    tell it from a camera set up wrong, and retry it."""


class CameraBusy(CameraError):
    """A scan holds the camera (`owner`: its job id, None when it was another live-view
    frame); a live view or a setting must wait."""

    def __init__(self, owner: str | None) -> None:
        super().__init__(f"job {owner} is capturing with the camera" if owner else
                         "the camera is busy with another frame")
        self.owner = owner


class CameraSettingError(CameraError):
    """A setting the camera does not have, or a value out of its range: nothing was changed."""


@dataclass(frozen=True)
class Control:
    """One setting: a number in [lo, hi] by `step` (kind "range") or on/off (kind "bool");
    `auto` names the bool control that makes this one automatic, if any."""

    name: str
    label: str
    kind: str = "range"
    lo: float = 0.0
    hi: float = 1.0
    step: float = 1.0
    unit: str = ""
    auto: str | None = None

    def check(self, value: Any) -> float | bool:
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise CameraSettingError(f"camera setting {self.name} must be true or false, got "
                                         f"{str(value)[:40]!r}")
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise CameraSettingError(f"camera setting {self.name} must be a number, got {str(value)[:40]!r}")
        if not self.lo <= value <= self.hi:
            raise CameraSettingError(f"camera setting {self.name} must be in [{self.lo:g}, {self.hi:g}]"
                                     f"{' ' + self.unit if self.unit else ''}, got {value:g}")
        return float(value)

    def describe(self, value: Any) -> dict[str, Any]:
        out = {"name": self.name, "label": self.label, "kind": self.kind, "value": value}
        if self.kind == "range":
            out.update(min=self.lo, max=self.hi, step=self.step, unit=self.unit)
        if self.auto:
            out["auto"] = self.auto
        return out


class _Use:
    """Who holds the camera: a scan (for its whole capture stage) or one live-view frame."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.owner: str | None = None


_USE_INIT = threading.Lock()


@dataclass(frozen=True)
class Capture:
    """One frame: RGB uint8 (H, W, 3), an optional alpha mask (H, W) and capture facts."""

    rgb: np.ndarray
    alpha: np.ndarray | None
    info: dict[str, Any]


class Camera:
    """Base class; ``capture(arc, table)`` gets the pose the rig *reported* after arriving."""

    kind = "base"

    @property
    def name(self) -> str:
        """The camera as messages name it ("sim", "usb /dev/video0")."""
        return self.kind

    def open(self) -> "Camera":
        return self

    def start(self) -> "Camera":
        """open(), as a service starting up does it, except that a camera that is not there (a
        lab host booting before its camera is plugged in, a hub that enumerates late, the sim
        camera's cable pulled) is no reason for hostd to stay down with the rig and the job API:
        it is logged, and the first capture (a scan's or the live view's) opens it, or fails
        naming it as a cable pulled mid-scan does. A camera that is there but set up wrong (a
        size it cannot give) still refuses."""
        try:
            return self.open()
        except CameraReadError as exc:
            log.warning("%s; hostd starts without it, and the next capture opens it", exc)
            self._absent_at_start()
            return self

    def _absent_at_start(self) -> None:
        """What a camera notes when start() found it absent (the next capture opens it)."""

    # ------------------------------------------------------------ sharing

    @property
    def _use(self) -> _Use:
        use = self.__dict__.get("_camera_use")
        if use is None:
            with _USE_INIT:
                use = self.__dict__.setdefault("_camera_use", _Use())
        return use

    @contextmanager
    def scan(self, owner: str) -> Iterator["Camera"]:
        """Hold the camera for a scan's capture stage: a live-view frame being taken ends
        first, and none is taken (nor a setting changed) until the scan lets go."""
        use = self._use
        use.lock.acquire()
        use.owner = owner
        try:
            yield self
        finally:
            use.owner = None
            use.lock.release()

    @property
    def holder(self) -> str | None:
        """The job whose scan holds the camera now, or None."""
        return self._use.owner

    def live(self, arc: float, table: float) -> Capture:
        """A frame for a live view, only while no scan holds the camera (CameraBusy names
        the scan's job); never waits for a scan."""
        with self._free():
            return self.capture(arc, table)

    @contextmanager
    def _free(self) -> Iterator[None]:
        use = self._use
        if use.owner is not None:
            raise CameraBusy(use.owner)
        if not use.lock.acquire(timeout=5.0):  # another live frame, or a scan just starting
            raise CameraBusy(use.owner)
        try:
            yield
        finally:
            use.lock.release()

    # ------------------------------------------------------------ settings

    def controls(self) -> dict[str, Control]:
        """The settings this camera has, by name (none by default)."""
        return {}

    def control_values(self) -> dict[str, Any]:
        """Each setting's current value."""
        return {}

    def settings(self) -> list[dict[str, Any]]:
        """The settings with their ranges and current values, as the web page shows them."""
        values = self.control_values()
        return [c.describe(values.get(name)) for name, c in self.controls().items()]

    def set_controls(self, values: dict[str, Any]) -> list[dict[str, Any]]:
        """Change settings: every name and value is checked before any is applied
        (CameraSettingError names the first bad one, and nothing changes), and none while a
        scan holds the camera (CameraBusy): its frames must match. Returns settings()."""
        controls = self.controls()
        if not isinstance(values, dict) or not values:
            raise CameraSettingError("give the camera settings to change as {name: value}")
        checked = {}
        for name, value in values.items():
            if name not in controls:
                have = ", ".join(controls) or "none"
                raise CameraSettingError(f"the {self.kind} camera has no setting {str(name)[:40]!r} "
                                         f"(it has: {have})")
            checked[name] = controls[name].check(value)
        with self._free():
            self._apply(checked)
        return self.settings()

    def _apply(self, values: dict[str, Any]) -> None:
        """Apply checked values, all or none (raise CameraSettingError having undone any)."""
        raise CameraSettingError(f"the {self.kind} camera has no settings")

    def capture(self, arc: float, table: float) -> Capture:
        """One frame at the pose the rig reported; CameraReadError when no frame came (the
        caller may try again: a camera whose device went away opens it again on the next
        call, so a cable plugged back in is found without a restart)."""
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
