"""The simulated world: an object of a family (a machined gear by default; thin, concave,
occluding, finely printed and glossy objects beside it) on a white turntable in a white room,
rendered at any camera pose (a simulated camera and the source of synthetic scan datasets).

It only makes images; it never touches the rig, the network or a dataset folder. Names load on
first use, so `hostd.simworld.catalogue` (the object names) costs no numpy import.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "GearParams": "gear", "WorldError": "gear", "gear_mesh": "gear", "table_mesh": "gear",
    "RenderOptions": "scene", "SimFrame": "scene", "SimWorld": "scene", "camera_rays": "scene",
    "Material": "objects", "SimObject": "objects", "make_object": "objects",
    "OBJECT_NAMES": "catalogue",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'hostd.simworld' has no attribute {name!r}")
    return getattr(importlib.import_module(f"hostd.simworld.{_EXPORTS[name]}"), name)
