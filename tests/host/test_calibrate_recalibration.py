"""arcscan rig calibrate on a scan taken with an already-calibrated geometry: the fit goes on from
the calibration (the arc zero and pivot as the error left, the servo response and backlash as a
whole) and the new config describes the rig as well as a fit from an uncalibrated scan would.

Scan A: the hobby rig with the nominal geometry, calibrated, then the calibration's values put
off (half the servo response, 0.4 deg on the arc zero, a third of the backlash: a calibration
from a poor first scan). Scan B: the same true rig with that calibration as its geometry
(`arcscan synth --geometry`), refined as well as a real refinement (0.35 deg a view, the stand-in
of test_calibrate_rig); its recalibration must land on the true rig."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from hostd.calibration import calibrate_scan, to_toml
from hostd.cli import main as arcscan
from hostd.commands.poses import pose_error
from hostd.dataset import load_dataset, load_truth
from hostd.geometry import camera_to_world, load_geometry

from test_calibrate_rig import EXPECTED, _fake_refinement, _tolerance


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("recal")
    a, b, first = root / "a", root / "b", root / "first.toml"
    assert arcscan(["synth", "--views", "48", "--holdout", "0", "--size", "80x60", "--out", str(a),
                    "--true-geometry", "hobby"]) == 0
    _fake_refinement(a)
    fitted = root / "fitted.toml"
    assert arcscan(["rig", "calibrate", str(a), "--out", str(fitted)]) == 0
    doc = tomllib.loads(fitted.read_text())
    g = doc["geometry"]
    g.update(servo_gain=g["servo_gain"] / 2, servo_curve_deg=g["servo_curve_deg"] / 2,
             arc_zero_deg=g["arc_zero_deg"] + 0.4, servo_backlash_deg=g["servo_backlash_deg"] / 3)
    first.write_text(to_toml(doc, "a calibration put off"))
    # As hostd reads it ([geometry] calibration = FILE): the rig is believed to be the calibration,
    # while the simulated truth stays the hobby errors against what the rig was built to.
    config = root / "hostd_geometry.toml"
    config.write_text(f'[geometry]\ncalibration = "{first}"\n')
    assert arcscan(["synth", "--views", "48", "--holdout", "0", "--size", "80x60", "--out", str(b),
                    "--true-geometry", "hobby", "--geometry", str(config)]) == 0
    # What a hostd scan records of the calibration it was taken with (ScanSink; synth records none).
    meta = json.loads((b / "transforms.json").read_text())
    meta["arcscan"]["calibration"] = dict(load_geometry(config).calibration)
    (b / "transforms.json").write_text(json.dumps(meta))
    _fake_refinement(b, seed=1)
    return a, b, first


def _aligned_error(scan: Path, geometry) -> dict:
    """The kinematic poses of `geometry` for the scan's reported angles (each move's direction
    applied) against the truth, median aligned."""
    from hostd.geometry import approach_directions

    ds = load_dataset(scan, check_images=False)
    frames = sorted(ds.frames, key=lambda f: f.arcscan["index"])
    moves = approach_directions([(float(f.arcscan["arc"]), float(f.arcscan["table"])) for f in frames])
    poses = {f.file_path: camera_to_world(float(f.arcscan["arc"]), float(f.arcscan["table"]), geometry,
                                          check_limits=False, approach=m) for f, m in zip(frames, moves)}
    truth = {f.file_path: f.transform_matrix for f in load_truth(scan, check_images=False).frames}
    return pose_error(poses, truth)["aligned"]


def test_a_scan_taken_with_a_calibration_is_recalibrated_onto_the_true_rig(scans, tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture) -> None:
    a, b, first = scans
    believed_b = load_dataset(b, check_images=False).meta["geometry"]
    assert believed_b["servo_gain"] != 0  # B was taken with the calibration's servo response
    cal, _ = calibrate_scan(b)
    rec = cal.report["recalibration"]
    assert rec["previous"]["servo_gain"] == pytest.approx(believed_b["servo_gain"])
    assert rec["change"]["arc_zero_deg"] == pytest.approx(cal.values["arc_zero_deg"])  # a delta on B's geometry
    geometry = cal.geometry
    believed = load_geometry(first)
    # The new geometry is the true rig: each parameter within target of the injected error.
    totals = {"arc_zero_deg": geometry.arc_zero_deg, "arc_centre_x_mm": geometry.arc_centre_mm[0],
              "arc_centre_y_mm": geometry.arc_centre_mm[1], "arc_backlash_deg": geometry.arc_backlash_deg,
              "servo_gain": geometry.servo_gain, "servo_curve_deg": geometry.servo_curve_deg,
              "servo_backlash_deg": geometry.servo_backlash_deg}
    nominal = load_dataset(a, check_images=False).meta["geometry"]
    totals["arc_zero_deg"] -= nominal["arc_zero_deg"]
    totals["arc_centre_x_mm"] -= nominal["arc_centre_mm"][0]
    totals["arc_centre_y_mm"] -= nominal["arc_centre_mm"][1]
    firsts = {"arc_zero_deg": believed.arc_zero_deg - nominal["arc_zero_deg"], "servo_gain": believed.servo_gain,
              "servo_curve_deg": believed.servo_curve_deg, "servo_backlash_deg": believed.servo_backlash_deg}
    off_first = [n for n, v in firsts.items() if abs(v - EXPECTED[n]) > _tolerance(n, EXPECTED[n])]
    assert off_first, f"the first calibration is within target already ({firsts}): the test would prove nothing"
    for name, truth in EXPECTED.items():
        assert abs(totals[name] - truth) <= _tolerance(name, truth), (name, totals[name], truth)
    # B's kinematics improve with the recalibration, and beat the first calibration's.
    before = _aligned_error(b, believed)
    after = _aligned_error(b, geometry)
    assert after["rotation_deg"]["median"] < 0.6 * before["rotation_deg"]["median"], (before, after)
    assert after["centre_mm"]["median"] < before["centre_mm"]["median"]

    # Through the CLI: a new file, the previous calibration named, what changed printed.
    out = tmp_path / "second.toml"
    assert arcscan(["rig", "calibrate", str(b), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "on top of the scan's calibration" in printed and "change" in printed
    doc = tomllib.loads(out.read_text())
    assert "recalibration" not in tomllib.loads((a.parent / "fitted.toml").read_text())["calibration"]  # A: a first one
    assert doc["calibration"]["recalibration"]["calibration"]["path"] == str(first)
    assert doc["calibration"]["base_geometry"]["servo_gain"] == 0  # still what the rig was built to
    second = load_geometry(out)
    assert second.servo_gain == pytest.approx(geometry.servo_gain)
    assert second.arc_zero_deg == pytest.approx(geometry.arc_zero_deg)

