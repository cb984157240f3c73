"""arcscan rig calibrate's lens: the principal point of a refine that fitted it reaches the
calibration file's [geometry.camera] with its uncertainty, moved by the camera turn the rig fit
finds (a refine trades its principal point against a turn of every camera), and an implausible
one is refused naming the file and the field. The stand-in refinement is the scan's true poses
in a frame of their own with a real refinement's noise (as test_calibrate_rig), each camera
turned on its mount by what the refine's principal point error would turn it."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
from scipy.spatial.transform import Rotation
from test_calibrate_rig import _fake_refinement

from hostd.calibration import REFINED_PRINCIPAL, CalibrationError, calibrate_lens, calibrate_scan
from hostd.cli import main as arcscan
from hostd.dataset import load_truth
from hostd.geometry import RigGeometry

# The refine's principal point error (px at the scan's size); each camera turned to make up for it.
SHIFT_PX = (2.0, -1.5)


def _refinement(scan: Path, cx: float, cy: float, fl: float | None = None, turn: bool = True,
                name: str = REFINED_PRINCIPAL) -> Path:
    """A refine's file that fitted (cx, cy) (and fl), its poses the truth's in a frame of their
    own with per-view noise; `turn`: each camera turned so that its image with (cx, cy) is the
    true camera's."""
    true_cam = load_truth(scan, check_images=False).intrinsics
    doc = json.loads((scan / "transforms.json").read_text())
    # Camera axes x right, y up, z back: a turn about +y moves the axis toward -x (image left),
    # one about +x toward +y (image up): the turned camera sees with (cx, cy) what the true one does.
    dx, dy = (cx - true_cam.cx) / true_cam.fl_x, (cy - true_cam.cy) / true_cam.fl_y
    mount = Rotation.from_rotvec([-dy, -dx, 0.0]).as_matrix() if turn else None
    after = {"cx": cx, "cy": cy} | ({"fl_x": fl, "fl_y": fl} if fl else {})
    intrinsics = {"before": {k: doc[k] for k in after}, "after": after, "sigma": {k: 0.5 for k in after}}
    return _fake_refinement(scan, name=name, mount=mount, intrinsics=intrinsics, noise_deg=0.1)


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("lens") / "scan"
    assert arcscan(["synth", "--views", "48", "--holdout", "0", "--size", "160x120", "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    return folder


def test_the_refines_principal_point_reaches_the_calibration_file_moved_by_the_camera_turn(
        scan: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    true_cam = load_truth(scan, check_images=False).intrinsics  # at the scan's 160x120
    _refinement(scan, true_cam.cx + SHIFT_PX[0], true_cam.cy + SHIFT_PX[1])
    out = tmp_path / "cal.toml"
    assert arcscan(["rig", "calibrate", str(scan), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"(transforms_refined_principal.json)" in printed and "camera (refine): cx, cy from the refine" in printed
    written = tomllib.loads(out.read_text())
    camera, record = written["geometry"]["camera"], written["calibration"]["camera"]
    # The configured camera is 640x480: four times the scan's size; the truth scaled to it.
    assert (camera["width"], camera["height"]) == (640, 480)
    assert camera["cx"] == pytest.approx(4 * true_cam.cx, abs=4 * 0.1) and camera["cx"] != pytest.approx(320.0)
    assert camera["cy"] == pytest.approx(4 * true_cam.cy, abs=4 * 0.1)
    # Without the turn's correction it would be the refine's, SHIFT_PX (x4) off.
    assert abs(camera["cx"] - 4 * (true_cam.cx + SHIFT_PX[0])) > 6.0
    assert record["source"] == "refine" and record["from_refine"] == ["cx", "cy"]
    assert record["files"] == [str(scan / REFINED_PRINCIPAL)]
    assert 0 < record["sigma"]["cx"] < 1.0 and 0 < record["sigma"]["cy"] < 1.0
    assert camera["fl_x"] == written["calibration"]["base_geometry"]["camera"]["fl_x"]  # not fitted: configured
    # --intrinsics-from none keeps the scan's configured camera.
    kept = tmp_path / "none.toml"
    assert arcscan(["rig", "calibrate", str(scan), "--out", str(kept), "--intrinsics-from", "none"]) == 0
    assert tomllib.loads(kept.read_text())["geometry"]["camera"]["cx"] == 320.0


def test_a_fitted_focal_length_is_taken_and_a_camera_files_lens_keeps_its_own(scan: Path, tmp_path: Path) -> None:
    true_cam = load_truth(scan, check_images=False).intrinsics
    _refinement(scan, true_cam.cx, true_cam.cy, fl=true_cam.fl_x, name="refined_f.json", turn=False)
    cal, poses = calibrate_scan(scan, "refined_f.json")
    lens = calibrate_lens(scan, poses, cal.believed, fit=cal.report)
    assert lens.camera.fl_x == pytest.approx(4 * true_cam.fl_x) and lens.sigma["fl_x"] == pytest.approx(2.0)
    # A camera file with distortion: its focal length stays (the refine fitted with none), and
    # its distortion and sigma come with it.
    camera_file = tmp_path / "camera.toml"
    camera_file.write_text("[geometry.camera]\nfl_x = 1250.0\nfl_y = 1250.0\ncx = 321.0\ncy = 239.0\nk1 = -0.05\n"
                           "[calibration.sigma]\nfl_x = 1.5\nk1 = 0.01\n")
    lens = calibrate_lens(scan, poses, cal.believed, camera_file=camera_file, fit=cal.report)
    assert lens.camera.fl_x == 1250.0 and lens.camera.k1 == -0.05 and lens.sigma["fl_x"] == 1.5
    assert lens.camera.cx == pytest.approx(4 * true_cam.cx, abs=0.4) and "focal length kept from" in lens.note
    lens = calibrate_lens(scan, poses, cal.believed, "camera-file", camera_file)
    assert (lens.camera.cx, lens.source) == (321.0, "camera-file")
    with pytest.raises(CalibrationError, match="needs --camera FILE"):
        calibrate_lens(scan, poses, cal.believed, "camera-file")


@pytest.mark.parametrize("field, value, message", [
    ("cx", 0.5 * 160 + 17.0, "arcscan.refine.intrinsics.after.cx = 97.00 px is 17.0 px off the image centre 80"),
    ("cy", 0.5 * 120 - 13.0, "arcscan.refine.intrinsics.after.cy = 47.00 px is 13.0 px off the image centre 60"),
    ("fl_x", None, "arcscan.refine.intrinsics.after.fl_x = "),
])
def test_an_implausible_refined_lens_is_refused_naming_file_and_field_nothing_written(
        scan: Path, tmp_path: Path, capsys: pytest.CaptureFixture, field: str, value: float | None,
        message: str) -> None:
    true_cam = load_truth(scan, check_images=False).intrinsics
    cx, cy = (value, true_cam.cy) if field == "cx" else (true_cam.cx, value) if field == "cy" else (80.0, 60.0)
    fl = 1.12 * RigGeometry().camera.scaled(160, 120).fl_x if field == "fl_x" else None
    name = f"refined_{field}.json"
    path = _refinement(scan, cx, cy, fl=fl, name=name, turn=False)
    out = tmp_path / "cal.toml"
    assert arcscan(["rig", "calibrate", str(scan), "--poses", name, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{path}: {message}" in err and not out.exists(), err
    if field == "fl_x":
        assert "+12.0% off the configured" in err
