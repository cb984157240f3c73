"""hostd's `[geometry] calibration = FILE`: the file `arcscan rig calibrate` writes is the geometry
of new scans, refused at the config's read (naming the file and the field) when it is missing,
corrupt or of another rig, and named with its checksum in the scans it posed."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from hostd import config as cfgmod
from hostd.calibration import write_config
from hostd.config import ConfigError
from hostd.geometry import GeometryError, RigErrors, RigGeometry, TrueRig, load_calibration

CALIBRATED = RigGeometry(arc_zero_deg=0.8, arc_centre_mm=(-1.2, 2.3, 15.0), servo_gain=0.03, servo_curve_deg=1.5,
                         arc_backlash_deg=0.2, servo_backlash_deg=1.0)


def calibration_file(path: Path, rig: str = "sim", geometry: RigGeometry = CALIBRATED) -> Path:
    """A calibration file as `arcscan rig calibrate` writes it (its `[calibration]` abridged)."""
    return write_config(path, geometry, {"rig": rig, "scan": "scan-a", "base_geometry": RigGeometry().to_dict()},
                        "test calibration")


def _hostd_toml(folder: Path, geometry: str, rig: str = "sim") -> Path:
    path = folder / "hostd.toml"
    path.write_text(f'[rig]\nid = "{rig}"\n[geometry]\n{geometry}\n')
    return path


def test_a_calibration_file_is_the_geometry_with_its_path_checksum_and_rig(tmp_path: Path) -> None:
    path = calibration_file(tmp_path / "cal.toml")
    g = RigGeometry.from_dict({"calibration": str(path)})
    assert g == CALIBRATED  # the backlash included; the record is not a parameter
    assert g.calibration["path"] == str(path.resolve()) and g.calibration["rig"] == "sim"
    assert g.calibration["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert g.calibration["base"] == RigGeometry().to_dict()
    assert "calibration" not in g.to_dict() and RigGeometry.from_dict(g.to_dict()) == g


def test_hostd_reads_a_calibration_named_relative_to_its_config(tmp_path: Path) -> None:
    calibration_file(tmp_path / "cal.toml")
    config = cfgmod.load(_hostd_toml(tmp_path, 'calibration = "cal.toml"'), data_dir=tmp_path / "data")
    assert config.geometry == {"calibration": str(tmp_path / "cal.toml")}
    assert RigGeometry.from_dict(config.geometry) == CALIBRATED


@pytest.mark.parametrize("content, message", [
    (None, "calibration file is missing"),
    ("[geometry\narc_zero_deg = 1", "corrupt, not valid TOML"),
    ("[calibration]\nrig = \"sim\"\n", "no [geometry] table"),
    ("[geometry]\narc_zero_deg = 1.0\n", "no [calibration] table"),
    ("[geometry]\narc_zero_deg = 1.0\n[calibration]\nscan = \"a\"\n", "[calibration] rig is missing"),
    ("[geometry]\narc_zero_deg = \"high\"\n[calibration]\nrig = \"sim\"\n", "[geometry] arc_zero_deg must be a number"),
    ("[geometry]\narc_backlash_deg = -0.2\n[calibration]\nrig = \"sim\"\n", "[geometry] arc_backlash_deg is lost motion"),
    ("[geometry]\nwobble = 1\n[calibration]\nrig = \"sim\"\n", "[geometry] unknown key 'wobble'"),
])
def test_a_missing_or_corrupt_calibration_is_refused_at_the_config_read_naming_file_and_field(
        tmp_path: Path, content: str | None, message: str) -> None:
    cal = tmp_path / "cal.toml"
    if content is not None:
        cal.write_text(content)
    with pytest.raises(ConfigError) as err:
        cfgmod.load(_hostd_toml(tmp_path, f'calibration = "{cal}"'), data_dir=tmp_path / "data")
    assert str(err.value).startswith(f"[geometry]: geometry.calibration: {cal}")
    assert message in str(err.value)


def test_a_calibration_of_another_rig_or_mixed_with_geometry_keys_is_refused(tmp_path: Path) -> None:
    cal = calibration_file(tmp_path / "cal.toml", rig="bench-2")
    with pytest.raises(ConfigError, match=r"\[calibration\] rig is 'bench-2', but this hostd drives rig 'sim' \(rig.id\)"):
        cfgmod.load(_hostd_toml(tmp_path, f'calibration = "{cal}"'), data_dir=tmp_path / "data")
    assert cfgmod.load(_hostd_toml(tmp_path, f'calibration = "{cal}"', rig="bench-2"),
                       data_dir=tmp_path / "data").rig.id == "bench-2"
    with pytest.raises(ConfigError, match="remove 'arc_zero_deg'"):
        cfgmod.load(_hostd_toml(tmp_path, f'calibration = "{cal}"\narc_zero_deg = 1.0'), data_dir=tmp_path / "data")
    with pytest.raises(ConfigError, match="geometry.calibration must be the path of a calibration file, got 3"):
        cfgmod.load(_hostd_toml(tmp_path, "calibration = 3"), data_dir=tmp_path / "data")


def test_the_simulated_rig_stays_the_rig_it_was_built_as_when_the_belief_is_calibrated() -> None:
    # The sim camera builds its TrueRig on the configured geometry: calibrating that must not
    # move the truth (the errors are against the geometry the rig was built to).
    errors = RigErrors(arc_zero_deg=0.8, servo_gain=0.03, servo_curve_deg=1.5, arc_backlash_deg=0.2)
    nominal = TrueRig(RigGeometry(), errors)
    believed = RigGeometry.from_dict(CALIBRATED.to_dict())
    from dataclasses import replace

    calibrated = TrueRig(replace(believed, calibration={"base": RigGeometry().to_dict()}), errors)
    uncorrected = TrueRig(believed, errors)  # no base recorded: the errors stack on the belief
    for arc, table in ((30.0, 10.0), (-45.0, 120.0), (60.0, 40.0)):
        a, b = nominal.pose(arc, table), calibrated.pose(arc, table)
        assert (a[0] == b[0]).all() and a[1] == b[1]
        assert abs(uncorrected.pose(arc, table)[0][:3, 3] - a[0][:3, 3]).max() > 1e-3  # metres


def test_rig_calibrate_writes_a_file_hostd_can_point_at(tmp_path: Path) -> None:
    from hostd.calibration import RigCalibration, calibration_table

    values = {"arc_zero_deg": 0.8, "arc_centre_x_mm": -1.2, "arc_centre_y_mm": 2.3, "arc_backlash_deg": 0.2,
              "servo_gain": 0.03, "servo_curve_deg": 1.5, "servo_backlash_deg": 1.0}
    cal = RigCalibration(RigGeometry(), values, {k: 0.01 for k in values}, {},
                         {"views": 40, "used": 40, "residual": {"centre_mm_median": 0.4, "rotation_deg_median": 0.3}})
    with pytest.raises(Exception, match="records no rig id"):
        calibration_table(cal, "scan-a", "transforms_refined.json")
    cal.rig = "sim"
    path = write_config(tmp_path / "cal.toml", cal.geometry, calibration_table(cal, "scan-a", "transforms_refined.json"),
                        "test")
    g = load_calibration(path)
    assert g == CALIBRATED and g.calibration["base"] == RigGeometry().to_dict()
    # A geometry file that is not a calibration (no [calibration]) is refused by name.
    plain = tmp_path / "plain.toml"
    plain.write_text("[geometry]\narc_zero_deg = 1.0\n")
    with pytest.raises(GeometryError, match=f"{plain}: no \\[calibration\\] table"):
        load_calibration(plain)
    assert json.loads(json.dumps(g.calibration)) == g.calibration  # what a dataset records
