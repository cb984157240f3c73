"""arcscan rig calibrate: the hobby rig's geometry fitted to a scan's refined poses. The stand-in
refinement is the scan's true poses in a frame of their own (a similarity off the rig's) with
the noise of a real refinement (0.5 mm, 0.35 deg a view, README Poses), so what is checked is
the fit: each injected parameter back within 10 % of its error (or 0.2 mm / 0.05 deg), the
config it writes and what it refuses."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hostd.calibration import CalibrationError, calibrate_scan
from hostd.cli import main as arcscan
from hostd.commands.poses import pose_error
from hostd.dataset import load_dataset, load_truth
from hostd.geometry import camera_to_world, load_geometry, load_rig_errors

HOBBY = load_rig_errors("hobby")
# Observable: arc zero, the arc pivot off the table axis (x/y, the table axis error included),
# both backlashes, the servo's gain and curve; (true value, tolerance).
EXPECTED = {
    "arc_zero_deg": HOBBY.arc_zero_deg,
    "arc_centre_x_mm": HOBBY.arc_centre_mm[0] - HOBBY.table_axis_mm[0],
    "arc_centre_y_mm": HOBBY.arc_centre_mm[1] - HOBBY.table_axis_mm[1],
    "arc_backlash_deg": HOBBY.arc_backlash_deg,
    "servo_gain": HOBBY.servo_gain,
    "servo_curve_deg": HOBBY.servo_curve_deg,
    "servo_backlash_deg": HOBBY.servo_backlash_deg,
}


def _tolerance(name: str, value: float) -> float:
    floor = 0.2 if name.endswith("_mm") else 0.05 if name.endswith("_deg") else 0.0
    return max(0.1 * abs(value), floor)


def _fake_refinement(scan: Path, registered: set[str] | None = None, method: str = "rig+colmap",
                     seed: int = 0, name: str = "transforms_refined.json", mount: np.ndarray | None = None,
                     intrinsics: dict | None = None, noise_deg: float = 0.35) -> Path:
    """transforms_refined.json (or `name`) as poses refine writes it, with the truth's poses moved
    by a similarity (2 deg, 5 mm, scale 0.995) and noised per view (`noise_deg`, 0.5 mm); `mount`:
    each camera also turned by this rotation in its own axes; `intrinsics`: what the refine fitted
    (its `arcscan.refine.intrinsics` block, the after values also the file's)."""
    rng = np.random.default_rng(seed)
    truth = {f.file_path: f.transform_matrix for f in load_truth(scan, check_images=False).frames}
    gauge = Rotation.from_rotvec(np.radians([0.6, -0.9, 1.8])).as_matrix()
    turn = np.eye(3) if mount is None else mount
    doc = json.loads((scan / "transforms.json").read_text())
    for frame in doc["frames"]:
        m = truth[frame["file_path"]].copy()
        noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg) / np.sqrt(3), 3)).as_matrix()
        m[:3, :3] = noise @ gauge @ m[:3, :3] @ turn
        m[:3, 3] = 0.995 * gauge @ m[:3, 3] + np.array([0.004, -0.003, 0.002]) + rng.normal(0, 0.0005 / np.sqrt(3), 3)
        frame["transform_matrix"] = m.tolist()
        frame["arcscan"]["refine"] = {"registered": registered is None or frame["file_path"] in registered}
    doc["arcscan"]["refine"] = {"method": method}
    if intrinsics:
        doc.update(intrinsics["after"])
        doc["arcscan"]["refine"]["intrinsics"] = intrinsics
    out = scan / name
    out.write_text(json.dumps(doc))
    return out


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("calibrate") / "scan"
    assert arcscan(["synth", "--views", "48", "--holdout", "0", "--size", "80x60", "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    _fake_refinement(folder)
    return folder


def test_rig_calibrate_recovers_each_injected_parameter_of_the_hobby_rig(scan: Path) -> None:
    cal, _ = calibrate_scan(scan)
    assert cal.report["used"] == 48
    for name, true in EXPECTED.items():
        got, sigma = cal.values[name], cal.sigma[name]
        assert abs(got - true) <= _tolerance(name, true), (name, got, true)
        # The uncertainty is a real one: not zero, and the error within 4 of it.
        assert 0 < sigma and abs(got - true) < 4 * sigma + 1e-3 * abs(true), (name, got, true, sigma)
    assert set(cal.held) == {"table_zero_deg", "arc_centre_z_mm", "arc_radius_mm"}
    assert cal.report["residual"]["centre_mm_median"] < 1.0


def test_rig_calibrate_writes_a_new_config_whose_kinematics_are_nearer_the_truth(scan: Path, tmp_path: Path,
                                                                                capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "geometry.toml"
    assert arcscan(["rig", "calibrate", str(scan), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"{out}: rig geometry fitted to 48 of 48 views (transforms_refined.json)" in printed
    assert "servo_gain" in printed and "+-" in printed and "table_zero_deg" in printed and "held" in printed
    written = tomllib.loads(out.read_text())
    assert set(written["calibration"]["fitted"]) == set(EXPECTED)
    assert written["calibration"]["sigma"]["servo_gain"] > 0
    g = load_geometry(out)
    assert g.servo_gain == pytest.approx(HOBBY.servo_gain, abs=0.003)
    # The scan's frames posed by the calibrated kinematics, against the truth (aligned: the frame
    # and scale are not observable); backlash is left out of the kinematics.
    frames = load_dataset(scan, check_images=False).frames
    truth = {f.file_path: f.transform_matrix for f in load_truth(scan, check_images=False).frames}
    before = pose_error({f.file_path: f.transform_matrix for f in frames}, truth)["aligned"]
    after = pose_error({f.file_path: camera_to_world(f.arcscan["arc"], f.arcscan["table"], g) for f in frames},
                       truth)["aligned"]
    assert after["rotation_deg"]["median"] < 0.5 * before["rotation_deg"]["median"]
    assert after["centre_mm"]["median"] < 0.5 * before["centre_mm"]["median"]
    # Never replaced.
    text = out.read_text()
    assert arcscan(["rig", "calibrate", str(scan), "--out", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err and out.read_text() == text


def test_too_few_views_degenerate_coverage_and_kinematic_poses_are_refused_nothing_written(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    folder = tmp_path / "scan"
    assert arcscan(["synth", "--views", "48", "--holdout", "0", "--size", "80x60", "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    frames = load_dataset(folder, check_images=False).frames
    out = tmp_path / "g.toml"
    assert arcscan(["rig", "calibrate", str(folder), "--out", str(out)]) == 1
    assert "transforms_refined.json: no refined poses (run arcscan poses refine first)" in capsys.readouterr().err
    cases = {
        "10 registered views; at least 12": {f.file_path for f in frames[:10]},
        "degenerate coverage: 1 arc angle(s)": {f.file_path for f in frames if f.arcscan["arc"] == frames[0].arcscan["arc"]},
    }
    for message, registered in cases.items():
        _fake_refinement(folder, registered)
        assert arcscan(["rig", "calibrate", str(folder), "--out", str(out)]) == 1
        assert message in capsys.readouterr().err and not out.exists(), message
    _fake_refinement(folder, method="rig")
    with pytest.raises(CalibrationError, match="these are the kinematic poses"):
        calibrate_scan(folder)
    assert arcscan(["rig", "calibrate", str(folder), "--out", str(tmp_path / "g.json")]) == 1
    assert "written as a .toml file" in capsys.readouterr().err


def test_a_calibrated_servo_response_is_one_model_for_poses_directions_and_the_planner() -> None:
    from hostd.geometry import GeometryError, RigGeometry, arc_direction, rig_angles_for_view

    g = RigGeometry(servo_gain=0.03, servo_curve_deg=1.5, table_zero_deg=-1.0)
    for t in (0.0, 37.5, 90.0, 180.0):
        assert g.servo_reported(g.servo_angle(t)) == pytest.approx(t, abs=1e-9)
    assert g.servo_angle(180.0) == pytest.approx(185.4)
    for arc, table in ((40.0, 10.0), (-70.0, 150.0)):
        # The camera looks at the arc's pivot: its back axis is the pivot-to-camera direction.
        assert np.allclose(camera_to_world(arc, table, g)[:3, 2], arc_direction(arc, table, g), atol=1e-12)
    arc, table = rig_angles_for_view(30.0, 50.0, g)
    d = arc_direction(arc, table, g)
    assert np.degrees(np.arccos(d[2])) == pytest.approx(50.0) and \
        np.degrees(np.arctan2(d[1], d[0])) == pytest.approx(30.0, abs=1e-6)
    assert RigGeometry.from_dict(g.to_dict()) == g
    with pytest.raises(GeometryError, match="servo_curve_deg 70.0 folds the servo's response"):
        RigGeometry(servo_curve_deg=70)
    with pytest.raises(GeometryError, match="servo_gain is a fraction"):
        RigGeometry.from_dict({"servo_gain": 0.7})
