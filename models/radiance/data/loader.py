"""Find the format of what --data points at and read it into Frames: transforms.json, Blender, npz.

Readers only parse and locate files; checking, caching and splitting happen in dataset.assemble, and
no reader ever guesses a missing camera parameter silently.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from radiance.data.dataset import Dataset, Frame, LoadOptions, assemble, image_header_size
from radiance.errors import RadianceError

BLENDER_SPLITS = ("train", "val", "test")
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG")
# A transforms JSON is about 1 kB a frame: 32 MiB is far past any real capture and bounds what a
# damaged or hostile file can make the parser allocate.
MAX_JSON_BYTES = 32 * 1024 * 1024


def _read_json(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_JSON_BYTES + 1)  # never more than the limit, even if the file grows meanwhile
    except FileNotFoundError:
        raise RadianceError(f"{path}: file is missing") from None
    if len(raw) > MAX_JSON_BYTES:
        raise RadianceError(f"{path}: file is {max(len(raw), path.stat().st_size)} bytes, over the limit of "
                            f"{MAX_JSON_BYTES} bytes ({MAX_JSON_BYTES // 2**20} MiB) for a dataset's JSON; not read")
    try:
        data = json.loads(raw.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RadianceError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise RadianceError(f"{path}: not valid JSON (nested too deeply)") from None
    if not isinstance(data, dict):
        raise RadianceError(f"{path}: expected a JSON object at the top level")
    return data


def _image_path(base: Path, file_path: str) -> Path:
    path = (base / file_path).resolve() if not Path(file_path).is_absolute() else Path(file_path)
    if path.suffix or path.is_file():
        return path
    for suffix in _IMAGE_SUFFIXES:  # Blender files list "./train/r_0" without an extension
        candidate = path.with_name(path.name + suffix)
        if candidate.is_file():
            return candidate
    return path.with_name(path.name + ".png")


def _dataset_background(path: Path, data: dict[str, Any]) -> tuple[float, float, float] | None:
    """The backdrop colour an ArcScan scan records (top-level arcscan.background), if any."""
    block = data.get("arcscan")
    if not isinstance(block, dict) or "background" not in block:
        return None
    try:
        bg = tuple(float(v) for v in block["background"])
    except (TypeError, ValueError):
        bg = ()
    if len(bg) != 3 or not all(0.0 <= v <= 1.0 for v in bg):
        raise RadianceError(f"{path}: arcscan.background must be three numbers in [0, 1], got {block['background']!r}")
    return bg  # type: ignore[return-value]


def _image_size(path: Path) -> tuple[int, int]:
    return image_header_size(path)  # from the header: a bomb is refused before it is decoded


def _frames_from_transforms(path: Path, data: dict[str, Any], split_holdout: bool | None) -> list[Frame]:
    """Frames of one transforms JSON (nerfstudio / instant-ngp / Blender keys)."""
    base = path.parent
    frames_json = data.get("frames")
    if not isinstance(frames_json, list) or not frames_json:
        raise RadianceError(f"{path}: 'frames' must be a non-empty list")
    test_names = {str(Path(p)) for p in data.get("test_filenames", [])}
    test_names |= {str(Path(p)) for p in data.get("val_filenames", [])}
    frames = []
    first_size: tuple[int, int] | None = None
    for i, fr in enumerate(frames_json):
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise RadianceError(f"{path}: frame {i} needs 'file_path' and 'transform_matrix'")
        img_path = _image_path(base, str(fr["file_path"]))
        if not img_path.is_file():
            raise RadianceError(f"{img_path}: image file is missing (frame {i} of {path.name})")
        merged = {**data, **fr}  # nerfstudio allows per-frame intrinsics
        try:
            c2w = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise RadianceError(f"{img_path}: transform_matrix is not a numeric matrix (frame {i} of {path.name})") from None
        if "w" in merged and "h" in merged:
            w, h = int(merged["w"]), int(merged["h"])
        else:
            if first_size is None:
                first_size = _image_size(img_path)
            w, h = first_size
        if "fl_x" in merged:
            fx = float(merged["fl_x"])
            fy = float(merged.get("fl_y", fx))
        elif "camera_angle_x" in merged:
            fx = 0.5 * w / math.tan(0.5 * float(merged["camera_angle_x"]))
            fy = 0.5 * h / math.tan(0.5 * float(merged["camera_angle_y"])) if "camera_angle_y" in merged else fx
        else:
            raise RadianceError(f"{path}: no focal length (need fl_x/fl_y or camera_angle_x)")
        cx = float(merged.get("cx", 0.5 * w))
        cy = float(merged.get("cy", 0.5 * h))
        holdout = split_holdout
        block = fr.get("arcscan")
        if isinstance(block, dict) and "holdout" in block:
            holdout = bool(block["holdout"])
        rel = str(Path(str(fr["file_path"])))
        if rel in test_names:
            holdout = True
        if holdout is None and (test_names or any(isinstance(f, dict) and "arcscan" in f for f in frames_json)):
            holdout = False
        distortion = {k: float(merged[k]) for k in ("k1", "k2", "k3", "p1", "p2") if k in merged}
        frames.append(Frame(img_path, c2w, fx, fy, cx, cy, w, h, holdout, distortion))
    return frames


def _load_npz(path: Path, options: LoadOptions) -> Dataset:
    """tiny_nerf_data.npz: images (N, H, W, 3) floats in [0, 1], poses (N, 4, 4), focal."""
    try:
        data = np.load(path)
    except (OSError, ValueError) as exc:
        raise RadianceError(f"{path}: not a readable .npz ({exc})") from None
    for key in ("images", "poses", "focal"):
        if key not in data:
            raise RadianceError(f"{path}: missing array {key!r} (expected images, poses, focal)")
    images, poses, focal = data["images"], data["poses"], float(data["focal"])
    if images.ndim != 4 or images.shape[-1] not in (3, 4) or poses.shape[0] != images.shape[0]:
        raise RadianceError(f"{path}: images {images.shape} and poses {poses.shape} do not describe the same views")
    if images.dtype != np.uint8:
        images = np.clip(np.rint(images.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    h, w = images.shape[1:3]
    frames = [
        # The path names the view in error messages ("tiny.npz[3]: image is all white").
        Frame(path.with_name(f"{path.name}[{i}]"), pose, focal, focal, 0.5 * w, 0.5 * h, w, h, None, image=img)
        for i, (img, pose) in enumerate(zip(images, poses))
    ]
    ds = assemble(frames, options, "npz", path.parent)
    ds.root = path
    return ds


def load_dataset(data: Path | str, options: LoadOptions | None = None) -> Dataset:
    """Read the dataset at `data`: a transforms.json (or its directory), a Blender scene directory
    (transforms_train.json ...), or a .npz file. Raises RadianceError naming what is wrong."""
    options = options or LoadOptions()
    path = Path(data).expanduser()
    if not path.exists():
        raise RadianceError(f"{path}: dataset path does not exist")
    if path.is_file() and path.suffix == ".npz":
        return _load_npz(path, options)
    if path.is_dir() and (path / "transforms.json").is_file():
        path = path / "transforms.json"
    if path.is_file() and path.suffix == ".json":
        data = _read_json(path)
        return assemble(_frames_from_transforms(path, data, None), options, "transforms", path.parent,
                        _dataset_background(path, data))
    if path.is_dir() and (path / "transforms_train.json").is_file():
        frames: list[Frame] = []
        has_test = (path / "transforms_test.json").is_file()
        for split in BLENDER_SPLITS:
            js = path / f"transforms_{split}.json"
            if not js.is_file() or (split == "val" and has_test):
                continue  # val duplicates test's role; train on train, hold out test
            frames += _frames_from_transforms(js, _read_json(js), split != "train")
        return assemble(frames, options, "blender", path)
    if path.is_dir():
        npz = sorted(path.glob("*.npz"))
        if len(npz) == 1:
            return _load_npz(npz[0], options)
    raise RadianceError(
        f"{path}: no dataset found; expected transforms.json, transforms_train.json (Blender) or a .npz file"
    )
