"""The in-memory dataset every reader produces, its validation, downscaling and train/test split.

Images stay uint8 (a 120-view 160x120 scan is 7 MB); nothing here makes rays or touches a model.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from radiance.errors import RadianceError
from radiance.scene import SceneBox

log = logging.getLogger(__name__)

# The most pixels one view may have: checked from the file's header before it is decoded, so a
# small file that declares a huge image (a decompression bomb) fails with a message instead of
# exhausting memory. 100 Mpx cover the largest full-frame sensors and decode to 300 MB of RGB.
MAX_IMAGE_PIXELS = 100_000_000


@dataclass(frozen=True)
class LoadOptions:
    """How to read a dataset.

    downscale: integer factor (1 = full size). background: RGB in [0, 1] that RGBA images are
    blended on (and that the renderer composites over); None = the dataset's own (an ArcScan scan
    records the colour its backdrop has), else white. holdout_every: if > 0, hold out every k-th
    view instead of the dataset's own split; if 0, use the dataset's split, or every 8th view when
    it has none.
    """

    downscale: int = 1
    background: tuple[float, float, float] | None = None
    holdout_every: int = 0


DEFAULT_HOLDOUT_EVERY = 8


@dataclass
class Frame:
    """One view as a reader found it, before checks: image path, pose, intrinsics, split flag."""

    path: Path
    c2w: np.ndarray  # (4, 4) or (3, 4), OpenGL camera-to-world
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    holdout: bool | None = None  # None: the dataset says nothing about this view
    distortion: dict[str, float] = field(default_factory=dict)
    image: np.ndarray | None = None  # pixels already in memory (npz); else read from `path`


@dataclass
class Dataset:
    """Checked, cached views. images (N, H, W, 3) uint8 already blended on `background`;
    c2w (N, 3, 4) float32 (OpenGL: x right, y up, camera looks down -z); intrinsics (N, 4) float32
    as fx, fy, cx, cy in pixels of the (downscaled) images."""

    images: np.ndarray
    c2w: np.ndarray
    intrinsics: np.ndarray
    names: list[str]
    train_indices: np.ndarray
    test_indices: np.ndarray
    scene: SceneBox
    background: tuple[float, float, float]
    source_format: str
    root: Path

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def summary(self) -> dict[str, object]:
        return {
            "format": self.source_format,
            "root": str(self.root),
            "views": len(self),
            "train_views": int(len(self.train_indices)),
            "test_views": int(len(self.test_indices)),
            "width": self.width,
            "height": self.height,
            "scene": self.scene.to_dict(),
        }


def image_header_size(path: Path) -> tuple[int, int]:
    """(width, height) that the image file declares, read from its header without decoding it;
    refused over MAX_IMAGE_PIXELS."""
    import warnings

    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise RadianceError(f"{path}: image file is missing")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the limit below is the one that counts
        try:
            with Image.open(path) as im:
                width, height = im.size
        except Image.DecompressionBombError as exc:
            raise RadianceError(f"{path}: image declares too many pixels ({exc}); refused before decoding it") from None
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
            raise RadianceError(f"{path}: not a readable image ({' '.join(str(exc).split())})") from None
    if width * height > MAX_IMAGE_PIXELS:
        raise RadianceError(f"{path}: image declares {width}x{height} = {width * height} pixels, over the limit of "
                            f"{MAX_IMAGE_PIXELS}; refused before decoding it")
    return width, height


def read_image(path: Path, background: tuple[float, float, float]) -> np.ndarray:
    """Read an image as uint8 RGB, blending an alpha channel over `background`."""
    if not path.is_file():
        raise RadianceError(f"{path}: image file is missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RadianceError(f"{path}: not a readable image")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise RadianceError(f"{path}: unsupported pixel type {img.dtype}; use 8- or 16-bit PNG/JPEG")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    rgb = img[:, :, 2::-1] if img.shape[2] == 4 else img[:, :, ::-1]
    alpha = img[:, :, 3] if img.shape[2] == 4 else None
    return blend(np.ascontiguousarray(rgb), alpha, background)


def blend(rgb: np.ndarray, alpha: np.ndarray | None, background: tuple[float, float, float]) -> np.ndarray:
    """Composite uint8 RGB with a uint8 alpha over `background`; uint8 RGB out."""
    if alpha is None:
        return rgb
    a = alpha.astype(np.float32)[..., None] / 255.0
    out = rgb.astype(np.float32) / 255.0 * a + np.asarray(background, dtype=np.float32) * (1.0 - a)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


def undistort(img: np.ndarray, frame: Frame) -> np.ndarray:
    """Remove OpenCV-model lens distortion (k1, k2, p1, p2, k3), keeping the same intrinsics: a
    point the lens put at (u, v) lands where the pinhole camera fx, fy, cx, cy puts it, the pixel
    whose ray (rays.pixel_rays) passes through it.

    cx, cy count as nerfstudio does (pixel u spans [u, u+1), its centre at u + 0.5, the sim
    camera's convention too); OpenCV puts pixel centres at whole numbers, so it is given the
    principal point half a pixel less. Without that shift the lens's centre sits half a pixel off
    and a strong lens's corners land 0.18 px wrong (tests/models/test_loader_distortion.py: k1 -0.3,
    k2 0.08; 0.04 px with it; the hobby lens's error was about 0.01 px)."""
    d = frame.distortion
    coeffs = np.array([d.get("k1", 0.0), d.get("k2", 0.0), d.get("p1", 0.0), d.get("p2", 0.0), d.get("k3", 0.0)])
    if not np.any(coeffs):
        return img
    k = np.array([[frame.fx, 0, frame.cx - 0.5], [0, frame.fy, frame.cy - 0.5], [0, 0, 1]], dtype=np.float64)
    return cv2.undistort(img, k, coeffs)


def _check_image(path: Path, img: np.ndarray, expected: tuple[int, int]) -> None:
    h, w = img.shape[:2]
    if (w, h) != expected:
        raise RadianceError(
            f"{path}: image is {w}x{h} but the dataset says {expected[0]}x{expected[1]}; all views must share one size"
        )
    if int(img.min()) >= 250:
        raise RadianceError(f"{path}: image is all white (overexposed or empty capture); remove or recapture it")
    if int(img.max()) == int(img.min()):
        raise RadianceError(f"{path}: image is blank (every pixel is {int(img.min())}); remove or recapture it")


def _check_pose(path: Path, c2w: np.ndarray) -> np.ndarray:
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape not in ((4, 4), (3, 4)):
        raise RadianceError(f"{path}: transform_matrix has shape {c2w.shape}, expected 4x4 or 3x4")
    if not np.all(np.isfinite(c2w)):
        raise RadianceError(f"{path}: transform_matrix has non-finite values (NaN or inf)")
    rot = c2w[:3, :3]
    scale = np.linalg.norm(rot, axis=0)
    if np.any(scale < 1e-6):
        raise RadianceError(f"{path}: transform_matrix has a degenerate rotation")
    return c2w[:3, :4]


def _split(frames: list[Frame], holdout_every: int) -> tuple[np.ndarray, np.ndarray]:
    n = len(frames)
    flags = [f.holdout for f in frames]
    if holdout_every <= 0 and any(flag is not None for flag in flags) and any(flags):
        test = np.array([i for i, flag in enumerate(flags) if flag], dtype=np.int64)
    else:
        k = holdout_every if holdout_every > 0 else DEFAULT_HOLDOUT_EVERY
        if holdout_every <= 0:
            log.info("dataset has no split of its own; holding out every %dth view", k)
        test = np.arange(0, n, k, dtype=np.int64) if n > 1 else np.zeros(0, dtype=np.int64)
    train = np.setdiff1d(np.arange(n, dtype=np.int64), test)
    if len(train) == 0:
        raise RadianceError("every view is held out; nothing is left to train on (check holdout flags or --holdout-every)")
    return train, test


WHITE = (1.0, 1.0, 1.0)


def assemble(frames: list[Frame], options: LoadOptions, source_format: str, root: Path,
             dataset_background: tuple[float, float, float] | None = None) -> Dataset:
    """Read, check, downscale and split the frames a reader found; derive the scene box."""
    background = options.background or dataset_background or WHITE
    from radiance.data.scene_box import scene_box_from_cameras

    if not frames:
        raise RadianceError(f"{root}: dataset lists no frames")
    if options.downscale < 1:
        raise RadianceError(f"--downscale must be a positive integer, got {options.downscale}")
    expected = (frames[0].width, frames[0].height)
    if expected[0] * expected[1] > MAX_IMAGE_PIXELS:
        raise RadianceError(f"{frames[0].path}: the dataset says {expected[0]}x{expected[1]} = "
                            f"{expected[0] * expected[1]} pixels a view, over the limit of {MAX_IMAGE_PIXELS}")
    images, poses, intr, names = [], [], [], []
    for frame in frames:
        c2w = _check_pose(frame.path, frame.c2w)
        for name, value in (("fl_x", frame.fx), ("fl_y", frame.fy)):
            if not np.isfinite(value) or value <= 0:
                raise RadianceError(f"{frame.path}: focal length {name}={value} must be a positive number")
        if frame.image is not None:
            alpha = frame.image[..., 3] if frame.image.shape[-1] == 4 else None
            img = blend(np.ascontiguousarray(frame.image[..., :3]), alpha, background)
        else:
            declared = image_header_size(frame.path)
            if declared != expected:  # before decoding: the header may declare a bomb
                raise RadianceError(f"{frame.path}: image is {declared[0]}x{declared[1]} but the dataset says "
                                    f"{expected[0]}x{expected[1]}; all views must share one size")
            img = read_image(frame.path, background)
        _check_image(frame.path, img, expected)
        img = undistort(img, frame)
        fx, fy, cx, cy = frame.fx, frame.fy, frame.cx, frame.cy
        if options.downscale > 1:
            w = max(1, round(img.shape[1] / options.downscale))
            h = max(1, round(img.shape[0] / options.downscale))
            sx, sy = w / img.shape[1], h / img.shape[0]
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            fx, fy, cx, cy = fx * sx, fy * sy, cx * sx, cy * sy
        images.append(img)
        poses.append(c2w)
        intr.append((fx, fy, cx, cy))
        names.append(str(frame.path.relative_to(root)) if frame.path.is_relative_to(root) else str(frame.path))
    train, test = _split(frames, options.holdout_every)
    c2w_arr = np.stack(poses).astype(np.float32)
    intr_arr = np.asarray(intr, dtype=np.float32)
    height, width = images[0].shape[:2]
    scene = scene_box_from_cameras(c2w_arr, intr_arr, width, height)
    ds = Dataset(
        images=np.stack(images),
        c2w=c2w_arr,
        intrinsics=intr_arr,
        names=names,
        train_indices=train,
        test_indices=test,
        scene=scene,
        background=tuple(float(v) for v in background),  # type: ignore[arg-type]
        source_format=source_format,
        root=root,
    )
    log.info("loaded %s dataset %s: %d views (%d train, %d held out) at %dx%d",
             source_format, root, len(ds), len(train), len(test), ds.width, ds.height)
    return ds
