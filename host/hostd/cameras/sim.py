"""The simulated camera: renders a simulated object (the gear by default) from the pose the rig *reports*.

Using the reported angles (not the commanded ones) means a rig that stops short shows up in the
images exactly as a real camera would show it. With `true_errors` it is an imperfect rig: the
images come from where the camera really is (hostd.geometry.TrueRig: the true radius, pivot,
zeros, servo response, backlash and lens), while `intrinsics` stays the configured camera; each
capture's info carries the truth (`truth`) for the dataset's transforms_true.json. Its one
setting is an exposure in stops: the world's light is scaled by 2 ** stops, the room's colour in
the dataset's `background` with it. With `fault_file` it has a cable to pull, for tests and
the soak: while that file exists its reads fail as a USB camera's do (CameraReadError), every
one (`unplugged`, or an empty file) or the next N after each write of the file (`glitch N`),
and while it says `unplugged` the camera does not open either (hostd starts without it).
It never moves the rig and never writes files.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from hostd.cameras.base import Camera, CameraError, CameraReadError, Capture, Control
from hostd.geometry import Intrinsics, RigErrors, RigGeometry, TrueRig, camera_to_world


EXPOSURE = Control("exposure", "Exposure", lo=-3.0, hi=3.0, step=0.1, unit="stops")


class FaultFile:
    """The sim camera's cable: `fail()` says why this read fails, or None. The file is read at
    each call; `glitch N` makes the next N reads fail once per version of the file (a new write,
    best by rename, is a new glitch), after which reads succeed while it stays."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._version: tuple | None = None
        self._left = 0

    def _read(self) -> tuple[os.stat_result | None, str | None, str]:
        """(stat, why it is unplugged or None, text); no stat when there is no file."""
        try:
            st = os.stat(self.path)
            text = self.path.read_text(errors="replace")[:64].strip()
        except FileNotFoundError:
            return None, None, ""
        except OSError as exc:  # the file is there but unreadable: as good as a pulled cable
            return None, f"unplugged: {self.path} ({exc.strerror})", ""
        if text in ("", "unplugged"):
            return st, f"unplugged: {self.path}", text
        return st, None, text

    def unplugged(self) -> str | None:
        """Why the camera is not there at all (the cable is out), or None; a glitch is a read
        that fails, not a device gone, so it is neither spent nor reported here."""
        return self._read()[1]

    def fail(self) -> str | None:
        st, why, text = self._read()
        if why or st is None:
            return why
        word, _, count = text.partition(" ")
        if word != "glitch" or not count.strip().isdigit() or int(count) < 1:
            raise CameraError(f"sim.camera_fault_file {self.path} says {text!r}; write 'unplugged' "
                              "or 'glitch N' (N >= 1) in it, or remove it")
        version = (st.st_ino, st.st_mtime_ns, st.st_size, text)
        if version != self._version:
            self._version, self._left = version, int(count)
        if self._left <= 0:
            return None
        self._left -= 1
        return f"glitch, {int(count) - self._left} of {int(count)}: {self.path}"


class SimCamera(Camera):
    """``object_name`` picks the simulated object and ``seed`` its member of the family;
    ``noise`` adds read noise like a real sensor; ``true_errors`` makes the rig imperfect;
    ``fault_file`` (a path, "" for none) fails its reads on cue (FaultFile)."""

    kind = "sim"

    def __init__(self, width: int = 640, height: int = 480, seed: int = 0, noise: bool = True,
                 geometry: RigGeometry | None = None, object_name: str = "gear",
                 true_errors: RigErrors | None = None, fault_file: Path | str = "") -> None:
        from hostd.simworld.objects import make_object

        self.width, self.height, self.seed, self.noise = width, height, seed, noise
        self.object = make_object(object_name, seed)  # an unknown name fails here, before any capture
        self.geometry = geometry or RigGeometry()
        self.true_rig = None if true_errors is None else TrueRig(self.geometry, true_errors)
        self._world = None
        self._frames = 0
        self.exposure_stops = 0.0
        self.fault = FaultFile(fault_file) if fault_file else None

    def open(self) -> "SimCamera":
        """Ready the simulated world; with the cable pulled (the fault file says `unplugged`)
        it does not open, as a USB camera would not (CameraReadError: hostd starts without it,
        and the next capture opens it)."""
        if self._world is None:
            from hostd.simworld.scene import SimWorld

            why = self.fault.unplugged() if self.fault else None
            if why:
                raise CameraReadError(f"sim camera cannot be opened ({why})")

            self._world = SimWorld(self.object)
        return self

    def capture(self, arc: float, table: float) -> Capture:
        from hostd.simworld.scene import RenderOptions

        self.open()
        why = self.fault.fail() if self.fault else None
        if why:  # before anything counts: a failed read leaves the next frame as it would be
            raise CameraReadError(f"sim camera gave no frame ({why})")
        # The reported pose can sit a hair outside the soft limits (step rounding).
        info: dict[str, Any] = {"camera": "sim", "seed": self.seed}
        if self.true_rig is None:
            c2w, intrinsics = camera_to_world(arc, table, self.geometry, check_limits=False), self.intrinsics
        else:
            c2w, angles = self.true_rig.pose(arc, table)
            intrinsics = self.true_rig.geometry.camera.scaled(self.width, self.height)
            info["truth"] = {"transform_matrix": c2w.tolist(), **angles}
        options = RenderOptions(noise_sigma=1.5 if self.noise else 0.0, exposure=2.0 ** self.exposure_stops)
        if self.exposure_stops:
            info["exposure_stops"] = self.exposure_stops
        self._frames += 1
        info["time"] = time.time()
        frame = self._world.render(c2w, intrinsics, options, seed=self.seed * 100003 + self._frames)
        return Capture(frame.rgb, frame.alpha, info)

    def truth(self) -> Any:
        """A hostd.dataset.Truth (no frames yet) when the rig is imperfect, else None."""
        if self.true_rig is None:
            return None
        from hostd.dataset import Truth

        return Truth(self.true_rig.geometry.camera.scaled(self.width, self.height), self.true_rig.record())

    def scene_info(self) -> dict[str, Any]:
        from hostd.simworld.scene import SimWorld

        info = SimWorld.dataset_info(self.object)
        gain = 2.0 ** self.exposure_stops
        info["background"] = [min(1.0, c * gain) for c in info["background"]]
        return info

    def controls(self) -> dict[str, Control]:
        return {"exposure": EXPOSURE}

    def control_values(self) -> dict[str, Any]:
        return {"exposure": self.exposure_stops}

    def _apply(self, values: dict[str, Any]) -> None:
        self.exposure_stops = float(values.get("exposure", self.exposure_stops))

    @property
    def intrinsics(self) -> Intrinsics:
        return self.geometry.camera.scaled(self.width, self.height)
