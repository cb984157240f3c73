"""arcscan camera calibrate: intrinsics and distortion from ChArUco board photos. The photos are
rendered here through a known camera (OpenCV's own board image, projected with distortion), so
the fit can be checked against what made them."""

from __future__ import annotations

import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from hostd.camera_calibration import Board, CameraCalibrationError, calibrate_photos
from hostd.cli import main
from hostd.geometry import Intrinsics, load_geometry

BOARD = Board()  # 7x5 squares of 30 mm, 22 mm markers, DICT_5X5_100
TRUE = Intrinsics(640, 480, 610.0, 606.0, 331.5, 233.0, -0.12, 0.03, 0.0, 0.0)
PX_PER_MM = 8


def render_photo(camera: Intrinsics, rvec: tuple[float, float, float], tvec_mm: tuple[float, float, float]) -> np.ndarray:
    """The board (its plane z = 0, mm) photographed by `camera` at the OpenCV pose (rvec, tvec)."""
    b = BOARD.opencv()
    w_mm, h_mm = BOARD.squares_x * BOARD.square_mm, BOARD.squares_y * BOARD.square_mm
    texture = b.generateImage((int(w_mm * PX_PER_MM), int(h_mm * PX_PER_MM)), marginSize=0, borderBits=1)
    texture = cv2.GaussianBlur(texture, (0, 0), 2.0)  # no aliasing where it is shrunk ~5 times
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    norm = cv2.undistortPoints(pix, camera.K, camera.distortion).reshape(-1, 2)
    rot, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))
    H = np.column_stack([rot[:, 0], rot[:, 1], np.asarray(tvec_mm, dtype=np.float64)])
    board_h = np.linalg.solve(H, np.column_stack([norm, np.ones(len(norm))]).T)
    xy = (board_h[:2] / board_h[2]).T * PX_PER_MM
    map_x = xy[:, 0].reshape(camera.height, camera.width).astype(np.float32)
    map_y = xy[:, 1].reshape(camera.height, camera.width).astype(np.float32)
    photo = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=160)
    return photo


POSES = [((0.35, 0.0, 0.0), (-105.0, -75.0, 420.0)), ((-0.35, 0.1, 0.0), (-105.0, -75.0, 430.0)),
         ((0.0, 0.4, 0.1), (-100.0, -70.0, 410.0)), ((0.05, -0.4, -0.1), (-110.0, -80.0, 440.0)),
         ((0.25, 0.3, 0.3), (-90.0, -95.0, 450.0)), ((-0.3, -0.25, -0.2), (-130.0, -55.0, 460.0)),
         ((0.1, 0.1, 1.2), (-20.0, -140.0, 400.0)), ((0.3, -0.2, -0.5), (-150.0, -20.0, 500.0))]


@pytest.fixture(scope="module")
def photos(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp("board")
    out = []
    for i, (rvec, tvec) in enumerate(POSES):
        path = folder / f"board_{i}.png"
        cv2.imwrite(str(path), render_photo(TRUE, rvec, tvec))
        out.append(path)
    return out


def test_camera_calibration_recovers_the_focal_length_principal_point_and_distortion(photos: list[Path]) -> None:
    cal = calibrate_photos(photos, BOARD)
    cam = cal.intrinsics
    assert (cam.width, cam.height) == (640, 480)
    for name in ("fl_x", "fl_y", "cx", "cy"):
        assert getattr(cam, name) == pytest.approx(getattr(TRUE, name), rel=0.01), name
    assert cam.k1 == pytest.approx(TRUE.k1, abs=0.015)
    assert abs(cam.p1) < 2e-3 and abs(cam.p2) < 2e-3
    assert cal.rms_px < 0.5
    assert all(0 < s < 5 for s in (cal.sigma["fl_x"], cal.sigma["cx"]))


def test_camera_calibrate_writes_a_new_geometry_config_keeping_the_given_geometry(photos: list[Path], tmp_path: Path,
                                                                                     capsys: pytest.CaptureFixture) -> None:
    base = tmp_path / "rig.toml"
    base.write_text("[geometry]\narc_radius_mm = 612.5\narc_zero_deg = 0.4\n")
    out = tmp_path / "calibrated.toml"
    assert main(["camera", "calibrate", *map(str, photos), "--geometry", str(base), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"{out}: camera 640x480 from 8 photos" in printed and "fl_x" in printed
    g = load_geometry(out)
    assert g.arc_radius_mm == 612.5 and g.arc_zero_deg == 0.4
    assert g.camera.fl_x == pytest.approx(TRUE.fl_x, rel=0.01) and g.camera.k1 < -0.1
    assert tomllib.loads(out.read_text())["calibration"]["photos"] == 8
    assert main(["camera", "calibrate", *map(str, photos), "--out", str(out)]) == 1  # never replaced
    assert "already exists" in capsys.readouterr().err


def test_a_photo_without_the_board_is_refused_by_name_and_nothing_written(photos: list[Path], tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture) -> None:
    blank = tmp_path / "wall.png"
    rng = np.random.default_rng(0)
    cv2.imwrite(str(blank), rng.integers(0, 255, (480, 640), dtype=np.uint8))
    out = tmp_path / "c.toml"
    assert main(["camera", "calibrate", *map(str, photos[:5]), str(blank), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{blank}: 0 ChArUco corners found" in err and not out.exists()
    with pytest.raises(CameraCalibrationError, match="at least 4"):
        calibrate_photos(photos[:3], BOARD)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(photos[0])), (320, 240)))
    with pytest.raises(CameraCalibrationError, match="one calibration is for one image size"):
        calibrate_photos([*photos[:4], small], BOARD)
    with pytest.raises(CameraCalibrationError, match="unknown ArUco dictionary"):
        calibrate_photos(photos, Board(dictionary="DICT_NOPE"))
