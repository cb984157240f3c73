"""Camera intrinsics from photos of a ChArUco board (OpenCV's aruco module): focal lengths,
principal point and distortion (k1 k2 p1 p2), each with its uncertainty.

It only reads photos; a photo without the board (or too little of it) is refused by name, never
skipped silently, since a calibration from fewer views than asked for is a different one.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hostd.errors import HostdError
from hostd.geometry import GeometryError, Intrinsics

log = logging.getLogger(__name__)

MIN_PHOTOS = 4
MIN_CORNERS = 8  # ChArUco corners a photo needs (not all on one line)
MAX_RMS_PX = 2.0


class CameraCalibrationError(HostdError):
    """Photos that cannot calibrate the camera; nothing was written."""


@dataclass(frozen=True)
class Board:
    """A ChArUco board: squares across (x) and down (y), square and marker sides in mm, and the
    ArUco dictionary's OpenCV name."""

    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 30.0
    marker_mm: float = 22.0
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise CameraCalibrationError(f"camera calibrate: the board needs at least 3x3 squares, got "
                                         f"{self.squares_x}x{self.squares_y}")
        if not 0 < self.marker_mm < self.square_mm:
            raise CameraCalibrationError(f"camera calibrate: the marker ({self.marker_mm} mm) must be smaller than "
                                         f"the square ({self.square_mm} mm) and positive")

    def opencv(self) -> Any:
        import cv2

        code = getattr(cv2.aruco, self.dictionary, None)
        if not self.dictionary.startswith("DICT_") or not isinstance(code, int):
            raise CameraCalibrationError(f"camera calibrate: unknown ArUco dictionary {self.dictionary!r} "
                                         f"(e.g. DICT_5X5_100, DICT_4X4_50)")
        dictionary = cv2.aruco.getPredefinedDictionary(code)
        if (self.squares_x * self.squares_y) // 2 > dictionary.bytesList.shape[0]:
            raise CameraCalibrationError(f"camera calibrate: {self.dictionary} has too few markers for a "
                                         f"{self.squares_x}x{self.squares_y} board")
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm, self.marker_mm, dictionary)


@dataclass
class CameraCalibration:
    intrinsics: Intrinsics
    sigma: dict[str, float]
    rms_px: float
    used: int
    corners: int
    per_photo_px: dict[str, float]

    def table(self) -> dict[str, Any]:
        """The `[calibration]` table a geometry config records it in."""
        return {"photos": self.used, "corners": self.corners, "rms_px": self.rms_px,
                "camera": {k: getattr(self.intrinsics, k) for k in ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2")},
                "sigma": dict(self.sigma), "per_photo_px": dict(self.per_photo_px)}


def _read(path: Path) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise CameraCalibrationError(f"{path}: no such photo")
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise CameraCalibrationError(f"{path}: not an image OpenCV can read")
    return image


def detect(image: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray]:
    """(object points in mm, image points in px) of the board's ChArUco corners found in `image`."""
    import cv2

    cb = board.opencv()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(image)
    if ids is None or len(ids) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 2), np.float32)
    obj, img = cb.matchImagePoints(corners, ids)
    if len(ids) >= 4 and cb.checkCharucoCornersCollinear(ids):
        return np.zeros((0, 3), np.float32), np.zeros((0, 2), np.float32)
    return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)


def calibrate_photos(paths: list[Path], board: Board) -> CameraCalibration:
    """Calibrate from every photo (all must show the board, all the same size)."""
    import cv2

    if len(paths) < MIN_PHOTOS:
        raise CameraCalibrationError(f"camera calibrate: {len(paths)} photos; at least {MIN_PHOTOS} of the board "
                                     f"from different angles are needed")
    objects, images, size = [], [], None
    for path in paths:
        image = _read(path)
        if size is None:
            size = image.shape[::-1]
        elif image.shape[::-1] != size:
            raise CameraCalibrationError(f"{path}: {image.shape[1]}x{image.shape[0]}, but the first photo is "
                                         f"{size[0]}x{size[1]}; one calibration is for one image size")
        obj, img = detect(image, board)
        if len(obj) < MIN_CORNERS:
            raise CameraCalibrationError(
                f"{path}: {len(obj)} ChArUco corners found, {MIN_CORNERS} needed (no {board.squares_x}x"
                f"{board.squares_y} {board.dictionary} board in view, or too little of it); remove the photo or "
                f"retake it")
        objects.append(obj)
        images.append(img)
    rms, K, dist, _, _, std, _, per_view = cv2.calibrateCameraExtended(
        objects, images, size, None, None, flags=cv2.CALIB_FIX_K3)
    if not np.isfinite(rms) or rms > MAX_RMS_PX:
        raise CameraCalibrationError(f"camera calibrate: reprojection error {rms:.2f} px (over {MAX_RMS_PX}); the "
                                     f"board's size or dictionary may not match --squares/--dictionary")
    d = dist.ravel()
    std = std.ravel()
    try:
        cam = Intrinsics(int(size[0]), int(size[1]), K[0, 0], K[1, 1], K[0, 2], K[1, 2], d[0], d[1], d[2], d[3])
    except GeometryError as exc:
        raise CameraCalibrationError(f"camera calibrate: the fit is not a camera ({exc})") from None
    # OpenCV's order: fx fy cx cy k1 k2 p1 p2 k3 ...
    sigma = dict(zip(("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2"), (float(v) for v in std[:8])))
    log.info("camera calibrate: %d photos, rms %.3f px", len(paths), rms)
    return CameraCalibration(cam, sigma, float(rms), len(paths), int(sum(len(o) for o in objects)),
                             {str(p): float(e) for p, e in zip(paths, np.asarray(per_view).ravel())})
