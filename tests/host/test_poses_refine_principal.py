"""`poses refine --principal-from-rig`: the turn every refined camera shares against the rig's
model goes out of the poses and into the principal point. The stand-in refinement is the hobby
scan's true poses with every camera turned by a known rotation in its own axes (what a refine
that held a principal point a few pixels off gives) and a real refinement's noise; the real rig
fit (hostd.calibration.fit_rig) must find the turn, take it out of the poses and move the
principal point by the pixels it is worth."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hostd.cli import main as arcscan
from hostd.commands.poses import pose_error
from hostd.dataset import load_dataset, load_truth
from hostd.poses_refine import _principal_from_rig

from test_calibrate_rig import _fake_refinement

TURN_DEG = np.array([-0.20, 0.28, 0.0])  # what the hobby lens's 6, -4 px give at 640x480 (x right, y up)


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("principal") / "scan"
    assert arcscan(["synth", "--views", "48", "--holdout", "0", "--size", "80x60", "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    _fake_refinement(folder, mount=Rotation.from_rotvec(np.radians(TURN_DEG)).as_matrix(), noise_deg=0.05)
    return folder


def test_the_shared_turn_goes_into_the_principal_point(scan: Path) -> None:
    ds = load_dataset(scan, check_images=False)
    refined = {f.file_path: f.transform_matrix for f in load_dataset(scan, check_images=False,
                                                                     name="transforms_refined.json").frames}
    truth = {f.file_path: f.transform_matrix for f in load_truth(scan, check_images=False).frames}
    before = pose_error(refined, truth)["aligned"]
    poses, fitted = dict(refined), {}
    info = _principal_from_rig(ds, poses, sorted(refined), fitted)
    assert info["used"] is True
    assert np.allclose(info["turn_deg"], TURN_DEG, atol=0.02), info["turn_deg"]
    after = pose_error(poses, truth)["aligned"]
    assert before["rotation_deg"]["median"] > 0.3
    # poses error splits the aligned rotation error the same way: the shared turn, and what is left.
    assert np.allclose(before["camera_turn_deg"], TURN_DEG, atol=0.02), before["camera_turn_deg"]
    assert before["rotation_deg_less_turn"]["median"] < 0.1
    assert after["rotation_deg"]["median"] < 0.1, after["rotation_deg"]
    assert after["centre_mm"]["median"] == pytest.approx(before["centre_mm"]["median"])  # the centres stay
    # The principal point moves by what the turn is worth: f tan(angle), x with the turn about y,
    # y (down) with the turn about x.
    cam = ds.intrinsics
    px = cam.fl_x * np.tan(np.radians(0.02))  # the turn's tolerance in pixels
    assert fitted["cx"] - cam.cx == pytest.approx(cam.fl_x * np.tan(np.radians(TURN_DEG[1])), abs=px)
    assert fitted["cy"] - cam.cy == pytest.approx(cam.fl_y * np.tan(np.radians(TURN_DEG[0])), abs=px)
    assert json.dumps(info)


def test_without_the_rig_fit_nothing_changes_and_the_report_says_why(scan: Path) -> None:
    ds = load_dataset(scan, check_images=False)
    refined = {f.file_path: f.transform_matrix for f in load_dataset(scan, check_images=False,
                                                                     name="transforms_refined.json").frames}
    few = sorted(refined)[:6]
    poses, fitted = dict(refined), {}
    info = _principal_from_rig(ds, poses, few, fitted)
    assert info["used"] is False and "at least 12 are needed" in info["why"], info
    assert fitted == {} and all(poses[k] is refined[k] for k in refined)
    bare = SimpleNamespace(meta={}, frames=ds.frames, intrinsics=ds.intrinsics)
    info = _principal_from_rig(bare, poses, sorted(refined), fitted)
    assert info == {"used": False, "why": "the dataset records no rig geometry (arcscan.geometry)"}


def test_a_rig_fit_too_poor_to_carry_the_turn_leaves_the_principal_point_and_says_why(scan: Path) -> None:
    """The cup's refine: every ring bent a few mm and turned a fraction of a degree its own way
    (few points, the whole model bent). The rig's model misses those poses by more than the bound,
    so the turn it finds is not taken for the principal point's."""
    ds = load_dataset(scan, check_images=False)
    refined = {f.file_path: f.transform_matrix for f in load_dataset(scan, check_images=False,
                                                                     name="transforms_refined.json").frames}
    rng = np.random.default_rng(7)
    bends = {}
    bent = {}
    for frame in ds.frames:
        ring = round(float(frame.arcscan["arc"]), 3)
        if ring not in bends:  # one rigid bend a ring: 2.5 mm, 0.6 deg, each ring its own way
            axis = rng.normal(size=3)
            shift = rng.normal(size=3)
            bends[ring] = (Rotation.from_rotvec(np.radians(0.6) * axis / np.linalg.norm(axis)).as_matrix(),
                           0.0025 * shift / np.linalg.norm(shift))
        rot, shift = bends[ring]
        m = refined[frame.file_path].copy()
        m[:3, :3] = rot @ m[:3, :3]
        m[:3, 3] = rot @ m[:3, 3] + shift
        bent[frame.file_path] = m
    assert len(bends) >= 3
    poses, fitted = dict(bent), {}
    info = _principal_from_rig(ds, poses, sorted(bent), fitted)
    assert info["used"] is False, info
    assert "too poorly" in info["why"] and "the principal point stays" in info["why"], info["why"]
    residual = info["rig_residual"]
    assert (residual["centre_mm_median"] > info["bound"]["centre_mm_median"]
            or residual["rotation_deg_median"] > info["bound"]["rotation_deg_median"]), info
    assert len(info["turn_deg"]) == 3 and len(info["turn_sigma_deg"]) == 3  # what was found, for the record
    assert fitted == {} and all(poses[k] is bent[k] for k in bent)  # the focal refine's poses and camera stay
    assert json.dumps(info)
    # The same poses unbent pass the bound (the first test moves them).
    info = _principal_from_rig(ds, dict(refined), sorted(refined), {})
    assert info["used"] is True
    assert info["rig_residual"]["centre_mm_median"] <= info["bound"]["centre_mm_median"]
    assert info["rig_residual"]["rotation_deg_median"] <= info["bound"]["rotation_deg_median"]
