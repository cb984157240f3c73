"""Backlash in the recorded poses: the dataset writer replays the scan's moves in capture order, so
a geometry that knows each axis's lost motion poses every frame from the direction it was
approached. The real mosquitto, rig-sim, rig link, sequencer and sim camera of a rig with backlash;
the poses' error against the truth measured by `arcscan poses error`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hostd.calibration import write_config
from hostd.cameras import make_camera
from hostd.cli import main as arcscan
from hostd.config import CameraConfig, RigConfig, SimConfig
from hostd.dataset import ScanSink, load_dataset
from hostd.geometry import RigGeometry, approach_directions, camera_to_world
from hostd.jobs import JobStore
from hostd.planner import plan_scan
from hostd.rig import RigClient
from hostd.sequencer import Sequencer

RIG = "rig-lash"
LASH = "[true_geometry]\narc_backlash_deg = 0.6\n[true_geometry.servo]\nbacklash_deg = 1.0\n"


@pytest.fixture
def rig(mosquitto_broker, rig_sim_factory):
    rig_sim_factory(rig_id=RIG, time_scale=50)
    client = RigClient(mosquitto_broker.host, mosquitto_broker.port, RIG).start(timeout=5)
    client.wait_online(5)
    yield client
    client.close()


def _scan(folder: Path, rig: RigClient, geometry: RigGeometry, errors: Path) -> Path:
    """One scan of 8 + 1 views, the camera and the sink given `geometry` as hostd gives them its own."""
    camera = make_camera(CameraConfig(width=48, height=36, noise=False), geometry,
                         SimConfig(true_geometry=str(errors))).open()
    store = JobStore(folder / "jobs.sqlite")
    job = store.create("scan", {"views": 8}, folder / "scan", plan_scan({"views": 8, "holdout": 1}).poses)
    seq = Sequencer(store, rig, camera, lambda j, cam: ScanSink(j.scan_dir, cam, geometry, RIG),
                    RigConfig(time_scale=50, offline_wait=5))
    job = seq.run(job.id)
    assert job.state == "done", job
    return job.scan_dir


def _error(scan: Path, capsys: pytest.CaptureFixture) -> dict:
    capsys.readouterr()
    assert arcscan(["poses", "error", str(scan), "--json"]) == 0
    return json.loads(capsys.readouterr().out)["raw"]


def test_a_calibration_that_knows_the_backlash_brings_the_recorded_poses_to_the_truth(
        tmp_path: Path, rig: RigClient, capsys: pytest.CaptureFixture) -> None:
    errors = tmp_path / "lash.toml"
    errors.write_text(LASH)
    nominal = _scan(tmp_path / "a", rig, RigGeometry(), errors)
    calibration = write_config(tmp_path / "cal.toml", RigGeometry(arc_backlash_deg=0.6, servo_backlash_deg=1.0),
                               {"rig": RIG, "base_geometry": RigGeometry().to_dict()}, "test")
    believed = RigGeometry.from_dict({"calibration": str(calibration)})
    calibrated = _scan(tmp_path / "b", rig, believed, errors)

    before, after = _error(nominal, capsys), _error(calibrated, capsys)
    # Without the backlash every frame is off by half of it (0.3 deg of arc, 0.5 of table); with it none.
    assert before["rotation_deg"]["median"] > 0.3 and before["centre_mm"]["median"] > 2.0
    assert after["rotation_deg"]["max"] < 1e-4 and after["centre_mm"]["max"] < 1e-4  # acos rounding

    dataset = load_dataset(calibrated, check_images=False)
    assert dataset.meta["calibration"]["path"] == str(calibration.resolve())
    assert dataset.meta["calibration"]["sha256"] == believed.calibration["sha256"]
    assert dataset.meta["rig"] == RIG and dataset.meta["geometry"]["servo_backlash_deg"] == 1.0
    # Each frame records the direction it was approached from, replayed in capture order, and
    # its pose is the kinematics of the reported angles from that direction.
    frames = sorted(dataset.frames, key=lambda f: f.arcscan["index"])
    angles = [(f.arcscan["arc"], f.arcscan["table"]) for f in frames]
    approaches = approach_directions(angles)
    assert {a for a, _ in approaches} == {t for _, t in approaches} == {1.0, -1.0}  # both axes reverse
    for frame, (arc, table), approach in zip(frames, angles, approaches):
        assert frame.arcscan["approach"] == list(approach)
        np.testing.assert_allclose(frame.transform_matrix,
                                   camera_to_world(arc, table, believed, check_limits=False, approach=approach),
                                   atol=1e-12)
    # A geometry without backlash records no approach (datasets as before).
    assert "approach" not in load_dataset(nominal, check_images=False).frames[0].arcscan
    assert "calibration" not in load_dataset(nominal, check_images=False).meta
