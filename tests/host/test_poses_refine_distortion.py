"""`poses refine --distortion k1`: rig+colmap fits the lens's first radial term with the focal
length (COLMAP's SIMPLE_RADIAL), writes it as the refined file's k1 (which the training's loader
undoes), and refuses it, holding the dataset's lens and adjusting the poses again, where its
uncertainty is too large to tell it; a lens with other terms is refused by name."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import hostd.poses_refine as poses_refine
from hostd.cli import main as arcscan
from hostd.dataset import load_truth
from hostd.poses_refine import K1_MAX_SIGMA, RefineError, refine, write_refined

pytest.importorskip("pycolmap")


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # 48 views at 320x240, as tests/host/test_poses_refine.py: 30 views register, the poses end
    # some 4 mm off, too little and too poorly placed to pin k1 (its 1-sigma about 0.16).
    folder = tmp_path_factory.mktemp("distortion") / "scan"
    assert arcscan(["synth", "--views", "48", "--holdout", "0", "--size", "320x240", "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    return folder


def test_a_k1_too_uncertain_is_refused_and_the_lens_held(scan: Path, capsys: pytest.CaptureFixture) -> None:
    capsys.readouterr()
    assert arcscan(["poses", "refine", str(scan), "--distortion", "k1", "--out", "held.json", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    lens = report["intrinsics"]["distortion"]
    assert lens["used"] is False and lens["fitted"] == "k1", lens
    assert lens["k1_sigma"] > K1_MAX_SIGMA
    assert f"above the bound {K1_MAX_SIGMA}" in lens["why"] and "the lens's distortion stays the dataset's" in lens["why"]
    assert "k1" not in report["intrinsics"]["after"]
    doc = json.loads((scan / "held.json").read_text())
    assert doc["k1"] == 0.0 and doc["camera_model"] == "OPENCV"
    # The poses were adjusted again with the lens held, and are as good as a refine that held it all along.
    after = report["truth_registered"]["after"]["aligned"]
    assert after["rotation_deg"]["median"] < 0.6 and after["centre_mm"]["median"] < 4.5, after


def test_a_k1_within_the_bounds_is_written_and_read_by_the_training(scan: Path, monkeypatch) -> None:
    monkeypatch.setattr(poses_refine, "K1_MAX_SIGMA", 1.0)  # this small scan's k1 taken, to follow it through
    result = refine(scan, distortion="k1", seed=0)
    lens = result.report["intrinsics"]["distortion"]
    assert lens["used"] is True and "why" not in lens, lens
    k1 = result.intrinsics["k1"]
    assert k1 == lens["k1"] and k1 != 0.0 and abs(k1) <= poses_refine.K1_MAX
    assert result.report["intrinsics"]["before"]["k1"] == 0.0
    path = write_refined(scan, result, "k1.json")
    doc = json.loads(path.read_text())
    assert doc["k1"] == k1 and doc["k2"] == 0.0 and doc["fl_x"] == result.intrinsics["fl_x"]
    from radiance.data.loader import _frames_from_transforms

    frames = _frames_from_transforms(path, doc, None)
    assert frames[0].distortion["k1"] == k1 and frames[0].distortion["k2"] == 0.0


def test_bad_distortion_requests_are_named(scan: Path, tmp_path: Path) -> None:
    with pytest.raises(RefineError, match="distortion must be one of held, k1, got 'k1k2'"):
        refine(scan, distortion="k1k2")
    with pytest.raises(RefineError, match="distortion 'k1' is fitted by rig\\+colmap only, not colmap"):
        refine(scan, method="colmap", distortion="k1")
    lensed = tmp_path / "lensed"
    shutil.copytree(scan, lensed, ignore=shutil.ignore_patterns("*.json", ".poses_work"))
    doc = json.loads((scan / "transforms.json").read_text())
    doc.update(k1=-0.08, k2=0.02)  # a board's lens, to be held as it is
    (lensed / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(RefineError, match="fits k1 alone with k2, p1 and p2 at 0, but the dataset's lens has k2 0.02"):
        refine(lensed, distortion="k1")
    assert not any(p.name.startswith("transforms_refined") for p in lensed.iterdir())


def test_rig_calibrate_takes_a_refines_k1_with_its_focal_length_or_keeps_a_camera_files_lens(
        scan: Path, tmp_path: Path) -> None:
    from test_calibrate_rig import _fake_refinement

    from hostd.calibration import calibrate_lens, calibrate_scan

    true_cam = load_truth(scan, check_images=False).intrinsics  # at the scan's 320x240
    after = {"fl_x": true_cam.fl_x, "fl_y": true_cam.fl_x, "k1": -0.07}
    _fake_refinement(scan, name="refined_k1.json", noise_deg=0.05,
                     intrinsics={"before": {"fl_x": 1.0, "fl_y": 1.0, "k1": 0.0}, "after": after})
    cal, poses = calibrate_scan(scan, "refined_k1.json")
    lens = calibrate_lens(scan, poses, cal.believed, "refine", fit=cal.report)
    # The configured camera is 640x480: the focal length doubles, k1 (of normalised radii) does not.
    assert lens.camera.k1 == -0.07 and lens.camera.fl_x == pytest.approx(2 * true_cam.fl_x)
    assert "k1" in lens.from_refine and "fl_x" in lens.from_refine
    # A camera file's lens with k2: the refine fitted f and k1 on other distortion, so both stay the file's.
    camera_file = tmp_path / "camera.toml"
    camera_file.write_text("[geometry.camera]\nfl_x = 1250.0\nfl_y = 1250.0\ncx = 321.0\ncy = 239.0\nk1 = -0.09\n"
                           "k2 = 0.03\n")
    lens = calibrate_lens(scan, poses, cal.believed, "refine", camera_file, fit=cal.report)
    assert (lens.camera.fl_x, lens.camera.k1, lens.camera.k2) == (1250.0, -0.09, 0.03)
    assert "focal length kept from" in lens.note


def test_a_refine_given_the_boards_lens_holds_its_distortion_and_writes_it_whole(scan: Path, tmp_path: Path) -> None:
    # The lens of a 640x480 board calibration (a stand-in near the hobby lens's truth), on the
    # 320x240 scan: scaled to its size, distortion held (k1, k2 of normalised radii do not scale).
    camera_file = tmp_path / "camera.toml"
    camera_file.write_text("[geometry.camera]\nwidth = 640\nheight = 480\nfl_x = 1229.0\nfl_y = 1229.0\ncx = 325.5\n"
                           "cy = 236.5\nk1 = -0.085\nk2 = 0.03\n")
    result = refine(scan, camera=camera_file, seed=0)
    given = result.report["intrinsics"]["lens"]
    assert given["from"] == str(camera_file)
    assert (given["fl_x"], given["cx"], given["k1"], given["k2"]) == (614.5, 162.75, -0.085, 0.03)
    assert result.report["intrinsics"]["before"]["fl_x"] == 614.5  # the focal refine starts from the board's
    assert abs(result.intrinsics["fl_x"] / 614.5 - 1) < 0.01
    doc = json.loads(write_refined(scan, result, "board.json").read_text())
    assert (doc["k1"], doc["k2"], doc["cx"], doc["cy"]) == (-0.085, 0.03, 162.75, 118.25)
    assert doc["fl_x"] == result.intrinsics["fl_x"]


def test_a_camera_file_without_a_calibrated_camera_or_of_another_shape_is_refused(scan: Path, tmp_path: Path) -> None:
    bare = tmp_path / "bare.toml"
    bare.write_text("[geometry]\narc_radius_mm = 600.0\n")
    with pytest.raises(RefineError, match="bare.toml: no calibrated camera"):
        refine(scan, camera=bare)
    wide = tmp_path / "wide.toml"
    wide.write_text("[geometry.camera]\nwidth = 1280\nheight = 720\nfl_x = 1000.0\nfl_y = 1000.0\ncx = 640.0\n"
                    "cy = 360.0\n")
    with pytest.raises(RefineError, match="calibrated at 1280x720, the scan's images are 320x240, another shape"):
        refine(scan, camera=wide)
    with pytest.raises(RefineError, match="missing.toml: no such camera file"):
        refine(scan, camera=tmp_path / "missing.toml")
