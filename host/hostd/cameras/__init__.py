"""Cameras hostd captures with: ``usb`` (OpenCV V4L2) and ``sim`` (the simulated world).

It only builds the configured camera; capture policy (when, at which pose) is the sequencer's.
"""

from __future__ import annotations

from hostd.cameras.base import Camera, CameraError, CameraReadError, Capture
from hostd.config import CameraConfig


def make_camera(config: CameraConfig, geometry=None, sim=None) -> Camera:
    """The camera the config names, not yet opened; `sim` (the config's [sim]) may make the
    simulated rig imperfect (`true_geometry`: an error-set name or a TOML file) and give the sim
    camera a pulled cable on cue (`camera_fault_file`)."""
    if config.kind == "sim":
        from hostd.cameras.sim import SimCamera

        errors = None
        if sim is not None and sim.true_geometry:
            from hostd.geometry import load_rig_errors

            errors = load_rig_errors(sim.true_geometry)
        return SimCamera(config.width, config.height, seed=config.seed, noise=config.noise,
                         geometry=geometry, object_name=config.object, true_errors=errors,
                         fault_file=sim.camera_fault_file if sim is not None else "")
    if config.kind == "usb":
        from hostd.cameras.usb import UsbCamera

        intrinsics = geometry.camera.scaled(config.width, config.height) if geometry else None
        return UsbCamera(config.device, config.width, config.height, config.warmup_frames,
                         config.drain_frames, config.exposure, intrinsics)
    raise CameraError(f"camera.kind {config.kind!r} must be 'sim' or 'usb'")


__all__ = ["Camera", "CameraError", "CameraReadError", "Capture", "make_camera"]
