"""Scans on the imperfect simulated rig: the real mosquitto, rig-sim and rig link, the sequencer
and the sim camera with a true geometry. The scan's transforms.json keeps the poses the rig
believes; transforms_true.json the truth, also across a paused and resumed scan."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hostd.cameras import make_camera
from hostd.cameras.base import CameraError
from hostd.cameras.sim import SimCamera
from hostd.config import CameraConfig, RigConfig, SimConfig
from hostd.dataset import TRUE_TRANSFORMS, ScanSink, load_dataset, load_truth
from hostd.geometry import RigGeometry, camera_to_world, load_rig_errors
from hostd.jobs import JobStore
from hostd.planner import plan_scan
from hostd.rig import RigClient
from hostd.sequencer import Sequencer

RIG = "rig-truth"


class FailingOnce(SimCamera):
    """A sim camera whose capture number `fail_at` fails, as an unplugged camera would."""

    def __init__(self, fail_at: int, **kwargs):
        super().__init__(48, 36, noise=False, **kwargs)
        self.fail_at, self.n = fail_at, 0

    def capture(self, arc, table):
        self.n += 1
        if self.n == self.fail_at:
            raise CameraError("sim camera unplugged (test)")
        return super().capture(arc, table)


@pytest.fixture
def rig(mosquitto_broker, rig_sim_factory):
    rig_sim_factory(rig_id=RIG, time_scale=50)
    client = RigClient(mosquitto_broker.host, mosquitto_broker.port, RIG).start(timeout=5)
    client.wait_online(5)
    yield client
    client.close()


def _scan(tmp_path, rig, camera, views=6, holdout=1):
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("scan", {"views": views}, tmp_path / "scan",
                       plan_scan({"views": views, "holdout": holdout}).poses)
    seq = Sequencer(store, rig, camera, lambda j, cam: ScanSink(j.scan_dir, cam, rig_id=RIG), RigConfig(time_scale=50, offline_wait=5))
    return store, job, seq


def test_a_scan_on_the_imperfect_rig_keeps_the_believed_poses_and_the_truth_beside_them(tmp_path, rig, tmp_path_factory):
    errors_file = tmp_path_factory.mktemp("errors") / "axis.toml"
    errors_file.write_text("[true_geometry]\ntable_axis_mm = [1.2, -0.8]\n[true_geometry.servo]\n"
                           "gain = 0.03\ncurve_deg = 1.5\nbacklash_deg = 1.0\n")
    camera = make_camera(CameraConfig(width=48, height=36, noise=False), RigGeometry(),
                         SimConfig(true_geometry=str(errors_file))).open()
    store, job, seq = _scan(tmp_path, rig, camera)
    job = seq.run(job.id)
    assert job.state == "done", job
    believed, truth = load_dataset(job.scan_dir), load_truth(job.scan_dir)
    assert believed.complete and truth.complete and len(truth.frames) == len(believed.frames) == job.total
    assert truth.meta["errors"] == load_rig_errors(errors_file).to_dict()
    # The believed poses are the configured kinematics of the reported angles, with no truth in them.
    doc = json.loads((job.scan_dir / "transforms.json").read_text())
    assert doc["arcscan"].pop("rig") == RIG  # the rig id, which happens to say "truth"
    assert "truth" not in json.dumps(doc)
    previous, direction = None, 1.0
    for b, t in zip(believed.frames, truth.frames):
        assert b.file_path == t.file_path and b.arcscan["sha256"] == t.arcscan["sha256"]
        arc, table = b.arcscan["arc"], b.arcscan["table"]
        np.testing.assert_allclose(b.transform_matrix, camera_to_world(arc, table, check_limits=False), atol=1e-12)
        # The truth by the set amounts: the servo's response and backlash in the true table angle...
        if previous is not None and table != previous:
            direction = 1.0 if table > previous else -1.0
        previous = table
        expected = 0.03 * table + 1.5 * math.sin(math.pi * table / 180.0) - 0.5 * direction
        assert t.arcscan["table"] - table == pytest.approx(expected, abs=1e-9)
        # ... and the axis offset, measured as the camera centre's distance from where the
        # believed kinematics put it after the same (true) table turn.
        same_turn = camera_to_world(arc, t.arcscan["table"], check_limits=False)
        shift_mm = 1000 * np.linalg.norm(t.transform_matrix[:3, 3] - same_turn[:3, 3])
        assert shift_mm == pytest.approx(math.hypot(1.2, 0.8), abs=1e-6)


def test_a_paused_and_resumed_scan_keeps_the_truth_of_every_frame(tmp_path, rig):
    camera = FailingOnce(3, true_errors=load_rig_errors("hobby")).open()
    store, job, seq = _scan(tmp_path, rig, camera)
    job = seq.run(job.id)
    assert job.state == "paused" and "unplugged" in job.error
    assert not (job.scan_dir / "transforms.json").exists() and not (job.scan_dir / TRUE_TRANSFORMS).exists()
    job = seq.run(job.id)
    assert job.state == "done", job
    truth, believed = load_truth(job.scan_dir), load_dataset(job.scan_dir)
    assert [f.file_path for f in truth.frames] == [f.file_path for f in believed.frames]
    assert len(truth.frames) == job.total
    assert truth.intrinsics == load_rig_errors("hobby").apply(RigGeometry()).camera.scaled(48, 36)
    for b, t in zip(believed.frames, truth.frames):
        assert not np.allclose(b.transform_matrix, t.transform_matrix, atol=1e-4)


def test_a_perfect_sim_camera_writes_no_truth(tmp_path, rig):
    camera = make_camera(CameraConfig(width=48, height=36, noise=False), RigGeometry(), SimConfig()).open()
    store, job, seq = _scan(tmp_path, rig, camera, views=3, holdout=0)
    assert seq.run(job.id).state == "done"
    assert (job.scan_dir / "transforms.json").exists() and not (job.scan_dir / TRUE_TRANSFORMS).exists()


def test_hostd_with_sim_true_geometry_scans_the_imperfect_rig(tmp_path):
    """`[sim] true_geometry` in hostd's config reaches the camera of the real `hostd run`."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "e2e"))
    from hostd_proc import HostdProc, wait_job

    data = tmp_path / "data"
    config = tmp_path / "hostd.toml"
    config.write_text('[pipeline]\ntrain = false\n[sim]\ntrue_geometry = "hobby"\n')
    hostd = HostdProc(data, ["--config", str(config), "--time-scale", "50", "--size", "64x48"]).start()
    try:
        api = hostd.api()
        try:
            job_id = api.request("start", views=4, name="imperfect")["job"]
            assert wait_job(api, job_id)["state"] == "done"
        finally:
            api.close()
    finally:
        assert hostd.stop() == 0
    truth = load_truth(data / "scans" / "imperfect")
    assert len(truth.frames) == 4 and truth.meta["errors"] == load_rig_errors("hobby").to_dict()
    assert truth.intrinsics.k1 == -0.08 and load_dataset(data / "scans" / "imperfect").intrinsics.k1 == 0.0
