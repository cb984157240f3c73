"""hostd pointed at a calibration file: `[geometry] calibration = "cal.toml"` (beside its config) is
the geometry of its scans, the dataset names the file and its sha256, and the calibration's
backlash poses each frame from the direction it was approached, so on a simulated rig with that
backlash the recorded poses are the true ones; the job record's capture result names the file too. The real `hostd run` with its mosquitto and
rig-sim; a calibration of another rig stops hostd at its start, naming the file and the field."""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

from hostd.api import validate_message
from hostd.calibration import write_config
from hostd.cli import main as arcscan
from hostd.dataset import load_dataset
from hostd.geometry import RigGeometry

from hostd_proc import VENV_BIN, HostdProc, wait_job

LASH = RigGeometry(arc_backlash_deg=0.6, servo_backlash_deg=1.0)


def _config(data: Path, rig: str = "sim") -> Path:
    (data / "lash.toml").write_text("[true_geometry]\narc_backlash_deg = 0.6\n[true_geometry.servo]\nbacklash_deg = 1.0\n")
    write_config(data / "cal.toml", LASH, {"rig": rig, "base_geometry": RigGeometry().to_dict()}, "test calibration")
    config = data / "hostd.toml"
    config.write_text('[pipeline]\ntrain = false\n[geometry]\ncalibration = "cal.toml"\n'
                      f'[sim]\ntrue_geometry = "{data / "lash.toml"}"\n')
    return config


def test_hostd_scans_with_the_calibration_it_points_at_and_names_it_in_the_dataset(tmp_path: Path, capsys) -> None:
    data = tmp_path / "data"
    data.mkdir()
    config = _config(data)
    hostd = HostdProc(data, ["--config", str(config), "--time-scale", "50", "--size", "64x48"]).start()
    api = hostd.api()
    try:
        job = api.request("start", timeout=30, views=10, holdout=1)["job"]
        record = wait_job(api, job, timeout=60)
        assert record["state"] == "done", json.dumps(record)[-2000:] + hostd.log_tail()
    finally:
        api.close()
        hostd.stop()
    scan = Path(record["scan_dir"])
    dataset = load_dataset(scan)
    cal = data / "cal.toml"
    assert dataset.meta["calibration"]["path"] == str(cal.resolve())
    assert dataset.meta["calibration"]["sha256"] == hashlib.sha256(cal.read_bytes()).hexdigest()
    assert dataset.meta["rig"] == "sim" and dataset.meta["geometry"]["arc_backlash_deg"] == 0.6
    validate_message(f"job/{job}", record)  # the record, calibration and all, is what its schema says
    capture = next(s for s in record["stages"] if s["name"] == "capture")  # the job record names it too
    assert capture["result"]["calibration"] == {k: dataset.meta["calibration"][k] for k in ("path", "sha256", "rig")}
    assert {tuple(f.arcscan["approach"]) for f in dataset.frames} >= {(1.0, -1.0), (-1.0, -1.0)}
    capsys.readouterr()
    assert arcscan(["poses", "error", str(scan), "--json"]) == 0
    raw = json.loads(capsys.readouterr().out)["raw"]
    assert raw["rotation_deg"]["max"] < 1e-4 and raw["centre_mm"]["max"] < 1e-4  # the truth, backlash and all


def test_hostd_refuses_to_start_with_a_calibration_of_another_rig(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    config = _config(data, rig="bench-2")
    proc = subprocess.run([str(VENV_BIN / "hostd"), "run", "--config", str(config), "--data-dir", str(data),
                           "--http", "off"], capture_output=True, text=True, timeout=30)
    assert proc.returncode != 0
    assert f"geometry.calibration: {(data / 'cal.toml').resolve()}: [calibration] rig is 'bench-2'" in proc.stderr
    assert not (data / "hostd.json").exists()  # nothing started
