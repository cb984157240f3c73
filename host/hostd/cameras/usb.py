"""A USB (UVC) camera through OpenCV's V4L2 backend, set up for repeatable still captures.

It owns the device handle only; it never moves the rig, and it never hands out a frame that
was exposed while the rig was still moving (buffered frames are drained first). Its settings
are the V4L2 controls OpenCV reaches (exposure, focus, gain, white balance and their automatic
modes), each only where the driver answers for it. A failed read (a pulled cable, a USB hiccup)
releases the handle and raises CameraReadError; the next capture opens the device again.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Callable

import numpy as np

from hostd.cameras.base import (
    Camera,
    CameraBusy,
    CameraError,
    CameraReadError,
    CameraSettingError,
    Capture,
    Control,
)
from hostd.geometry import Intrinsics

log = logging.getLogger(__name__)

# V4L2 values of CAP_PROP_AUTO_EXPOSURE as OpenCV passes them: 1 = manual, 3 = aperture priority.
V4L2_EXPOSURE_MANUAL = 1
V4L2_EXPOSURE_AUTO = 3

# The settings by name: (OpenCV property name, the control). The ranges are the UVC drivers'
# usual ones (OpenCV does not report a control's range); a value the driver itself refuses is
# undone with the rest.
CONTROLS: dict[str, tuple[str, Control]] = {
    "auto_exposure": ("CAP_PROP_AUTO_EXPOSURE", Control("auto_exposure", "Auto exposure", "bool")),
    "exposure": ("CAP_PROP_EXPOSURE", Control("exposure", "Exposure", lo=1, hi=10000, step=1,
                                              unit="x 100 us", auto="auto_exposure")),
    "gain": ("CAP_PROP_GAIN", Control("gain", "Gain", lo=0, hi=255, step=1)),
    "autofocus": ("CAP_PROP_AUTOFOCUS", Control("autofocus", "Autofocus", "bool")),
    "focus": ("CAP_PROP_FOCUS", Control("focus", "Focus", lo=0, hi=1023, step=1, auto="autofocus")),
    "auto_wb": ("CAP_PROP_AUTO_WB", Control("auto_wb", "Auto white balance", "bool")),
    "wb_temperature": ("CAP_PROP_WB_TEMPERATURE", Control("wb_temperature", "White balance",
                                                          lo=2000, hi=10000, step=10, unit="K",
                                                          auto="auto_wb")),
}


def _open_v4l2(device: int | str) -> Any:
    import cv2

    return cv2.VideoCapture(device, cv2.CAP_V4L2)


class UsbCamera(Camera):
    """``device`` is a V4L2 index (``0``) or path (``/dev/video0``).

    ``warmup_frames`` are read and dropped after opening (auto exposure and white balance settle);
    ``drain_frames`` are grabbed and dropped before each capture, because the driver queues a few
    frames and the oldest ones were exposed while the rig moved. ``exposure`` locks the exposure
    where the driver allows it, so frames across a scan match; ``None`` leaves it automatic.
    """

    kind = "usb"

    def __init__(self, device: int | str = 0, width: int = 640, height: int = 480,
                 warmup_frames: int = 5, drain_frames: int = 4, exposure: float | None = None,
                 intrinsics: Intrinsics | None = None,
                 opener: Callable[[int | str], Any] = _open_v4l2) -> None:
        self.device = int(device) if isinstance(device, str) and device.isdigit() else device
        self.width, self.height = width, height
        self.warmup_frames, self.drain_frames = warmup_frames, drain_frames
        self.exposure = exposure
        self._intrinsics = intrinsics
        self._opener = opener
        self._cap: Any = None
        self.exposure_locked = False
        self._controls: dict[str, Control] = {}
        self._known: dict[str, Any] = {}
        self._lost = False  # the device went away mid-use: capture opens it again

    @property
    def name(self) -> str:
        return f"usb {self.device}"

    def open(self) -> "UsbCamera":
        import cv2

        cap = self._opener(self.device)
        if cap is None or not cap.isOpened():
            raise CameraReadError(f"USB camera {self.device} cannot be opened (is it plugged in, "
                                  "and is the user in the `video` group?)")
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        # One buffered frame where the driver allows it; draining covers the rest.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if got != (self.width, self.height):
            cap.release()
            raise CameraError(f"USB camera {self.device} cannot deliver {self.width}x{self.height} "
                              f"(it offers {got[0]}x{got[1]}); set camera.width/height to that")
        self._cap = cap
        for _ in range(self.warmup_frames):
            self._read("warm-up")
        self._lost = False
        if self.exposure is not None:
            ok = cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_MANUAL)
            ok = cap.set(cv2.CAP_PROP_EXPOSURE, float(self.exposure)) and ok
            self.exposure_locked = bool(ok)
            if not ok:
                log.warning("camera %s does not allow a manual exposure; leaving it automatic",
                            self.device)
        # A control the driver lacks reads as -1 through OpenCV.
        self._controls = {name: control for name, (prop, control) in CONTROLS.items()
                          if cap.get(getattr(cv2, prop)) >= 0}
        log.info("USB camera %s open at %dx%d (exposure %s; settings: %s)", self.device, self.width,
                 self.height, "locked" if self.exposure_locked else "auto",
                 ", ".join(self._controls) or "none")
        return self

    def _absent_at_start(self) -> None:
        self._lost = True  # not plugged in at start (Camera.start): the first capture opens it

    def controls(self) -> dict[str, Control]:
        return dict(self._controls)

    def _get(self, name: str) -> Any:
        import cv2

        raw = self._cap.get(getattr(cv2, CONTROLS[name][0]))
        if name == "auto_exposure":
            return raw != V4L2_EXPOSURE_MANUAL
        if self._controls[name].kind == "bool":
            return bool(raw)
        return float(raw)

    def control_values(self) -> dict[str, Any]:
        """The driver's values; while a scan (or another frame) has the device, the last read:
        the handle is never used from two threads at once."""
        if self._cap is None:
            return {}
        try:
            with self._free():
                self._known = {name: self._get(name) for name in self._controls}
        except CameraBusy:
            pass
        return dict(self._known)

    def _set(self, name: str, value: Any) -> bool:
        import cv2

        if name == "auto_exposure":
            raw = V4L2_EXPOSURE_AUTO if value else V4L2_EXPOSURE_MANUAL
        else:
            raw = float(value)
        return bool(self._cap.set(getattr(cv2, CONTROLS[name][0]), raw))

    def _apply(self, values: dict[str, Any]) -> None:
        if self._cap is None:
            raise CameraError(f"USB camera {self.device} is not open")
        # Automatic modes first: a manual value only holds once its auto mode is off.
        order = sorted(values, key=lambda n: self._controls[n].kind != "bool")
        before = {name: self._get(name) for name in order}
        done: list[str] = []
        for name in order:
            if not self._set(name, values[name]):
                for back in reversed(done):
                    self._set(back, before[back])
                raise CameraSettingError(f"USB camera {self.device} refused {name} = {values[name]}; "
                                         "nothing was changed")
            done.append(name)
        if "auto_exposure" in values or "exposure" in values:
            self.exposure_locked = "auto_exposure" in self._controls and not self._get("auto_exposure")
        log.info("USB camera %s settings: %s", self.device, values)

    def _read(self, why: str) -> np.ndarray:
        ok, frame = self._cap.read()
        if not ok or frame is None:
            self._drop()
            raise CameraReadError(f"USB camera {self.device} gave no frame ({why})")
        return frame

    def _drop(self) -> None:
        """Let go of a handle that failed a read: V4L2 does not deliver again on a handle whose
        device went away, so the next capture opens the device afresh."""
        self.close()
        self._lost = True

    def capture(self, arc: float, table: float) -> Capture:
        import cv2

        if self._cap is None:
            if not self._lost:
                raise CameraError(f"USB camera {self.device} is not open")
            log.info("USB camera %s: opening it again after a failed read", self.device)
            self.open()
        for _ in range(self.drain_frames):
            if not self._cap.grab():
                self._drop()
                raise CameraReadError(f"USB camera {self.device} stopped delivering frames")
        t = time.time()
        bgr = self._read("capture")
        if bgr.shape[:2] != (self.height, self.width):
            raise CameraError(f"USB camera {self.device} frame is {bgr.shape[1]}x{bgr.shape[0]}, "
                              f"expected {self.width}x{self.height}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return Capture(rgb, None, {"camera": "usb", "device": str(self.device), "time": t,
                                   "exposure_locked": self.exposure_locked})

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    @property
    def intrinsics(self) -> Intrinsics:
        # Without a calibration, the research rig's field of view at this resolution.
        return self._intrinsics or Intrinsics().scaled(self.width, self.height)
