"""The sequencer against an in-process rig double (the hardware edge) and the real sim camera:
every frame once, resume after any interruption, offline waits, re-homing, e-stop, camera failure."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field

import pytest

from hostd.cameras.base import CameraError
from hostd.cameras.sim import SimCamera
from hostd.config import RigConfig
from hostd.dataset import load_dataset, sha256_file
from hostd.jobs import JobStore
from hostd.planner import plan_scan
from hostd.rig.errors import RigEstop, RigOffline, RigRebooted
from hostd.sequencer import JobControl, ScanSink, Sequencer
from hostd.simworld import GearParams, SimWorld


@dataclass
class _State:
    arc: float = 0.0
    table: float = 0.0
    homed: bool = False
    mode: str = "unhomed"

    @property
    def data(self):
        return {"arc": self.arc, "table": self.table, "homed": self.homed, "mode": self.mode}


@dataclass
class _Event:
    data: dict


@dataclass
class FakeRig:
    """Rig double: ``faults`` maps a move number (1-based) to what happens on that move."""

    rig_id: str = "fake"
    faults: dict = field(default_factory=dict)
    state: _State = field(default_factory=_State)
    online: bool = True
    moves: list = field(default_factory=list)
    homes: int = 0
    _calls: int = 0

    def wait_online(self, timeout):
        deadline = time.monotonic() + timeout
        while not self.online:
            if time.monotonic() > deadline:
                raise RigOffline("offline")
            time.sleep(0.01)

    def get_config(self):
        return {"settle_time": 0.0, "arc_max_speed": 90.0}

    def wait_state(self, predicate, timeout):
        self.state = _State(self.state.arc, self.state.table, False, "unhomed")  # homing ended
        assert predicate(self.state)
        return self.state

    def home(self, timeout):
        if self.faults.pop("home-busy", None):
            from hostd.rig.errors import RigRefused
            raise RigRefused("E_BUSY", "busy homing", "home")
        self.homes += 1
        self.state = _State(-95.0, 0.0, True, "idle")
        return _Event({"ev": "homed", "arc": -95.0, "table": 0.0})

    def move(self, arc, table, timeout):
        self._calls += 1
        fault = self.faults.pop(self._calls, None)
        if fault == "offline":
            self.online = False
            threading.Timer(0.2, lambda: setattr(self, "online", True)).start()
            raise RigOffline("rig went offline during move")
        if fault == "reboot":
            self.state = _State()
            raise RigRebooted("rig rebooted")
        if fault == "estop":
            self.state = _State(self.state.arc, self.state.table, True, "estop")
            raise RigEstop("e-stop during move")
        if not self.state.homed:
            from hostd.rig.errors import RigRefused
            raise RigRefused("E_UNHOMED", "home first", "move")
        self.moves.append((arc, table))
        # Reported a hair off the target, as a stepper's step rounding would.
        self.state = _State(arc + 0.01, table, True, "idle")
        return _Event({"ev": "arrived", "arc": arc + 0.01, "table": table})


class FailingCamera(SimCamera):
    def __init__(self, fail_at, *a, **k):
        super().__init__(*a, **k)
        self.fail_at, self.n = fail_at, 0

    def capture(self, arc, table):
        self.n += 1
        if self.n == self.fail_at:
            raise CameraError("USB camera 0 gave no frame (capture); check the cable")
        return super().capture(arc, table)


@pytest.fixture(scope="module")
def camera():
    return SimCamera(48, 36, noise=False).open()


def _setup(tmp_path, rig, camera, views=8, holdout=2):
    store = JobStore(tmp_path / "jobs.sqlite")
    plan = plan_scan({"views": views, "holdout": holdout})
    job = store.create("scan", {"views": views}, tmp_path / "scan", plan.poses)
    progress = []
    seq = Sequencer(store, rig, camera, lambda j, cam: ScanSink(j.scan_dir, cam),
                    RigConfig(time_scale=1000, offline_wait=5), progress=progress.append)
    return store, job, seq, progress


def _check_complete(store, job, rig_moves=None):
    rows = store.frames(job.id)
    assert all(r.written for r in rows)
    files = [r.file for r in rows]
    assert len(set(files)) == len(files) == job.total
    for r in rows:
        assert sha256_file(job.scan_dir / r.file) == r.sha256
    index = json.loads((job.scan_dir / "transforms.json").read_text())
    assert [f["file_path"] for f in index["frames"]] == files
    assert index.get("test_filenames", []) == [r.file for r in rows if r.holdout]
    dataset = load_dataset(job.scan_dir)  # the dataset reader's own checks, images included
    assert dataset.complete and len(dataset.frames) == job.total
    return rows


def test_scan_visits_every_pose_once_and_writes_a_verified_dataset(tmp_path, camera):
    rig = FakeRig()
    store, job, seq, progress = _setup(tmp_path, rig, camera)
    done = seq.run(job.id)
    assert done.state == "done" and done.written == 10
    rows = _check_complete(store, job)
    assert rig.moves == [(r.arc, r.table) for r in rows]
    assert rig.homes == 1
    # Frames record the reported pose next to the commanded one.
    assert rows[0].info["arc"] == pytest.approx(rows[0].arc + 0.01)
    caps = [p for p in progress if p["phase"] == "capture" and p["state"] == "running"]
    assert [p["done"] for p in caps] == list(range(1, 11))
    assert progress[-1] | {"scan_dir": None} == {"job": job.id, "stage": "capture", "phase": "capture",
                                                 "state": "done", "done": 10, "total": 10, "scan_dir": None}
    capture = done.stage("capture")
    assert capture.state == "done" and capture.result["frames"] == 10
    assert capture.started <= capture.ended
    assert caps[-1]["eta_s"] == 0 and all(p["eta_s"] >= 0 for p in caps)
    # The simulated camera's backdrop and object box reach the dataset, as `arcscan synth` writes
    # them: without the backdrop a trainer composites on white and cannot carve the grey room.
    meta = json.loads((job.scan_dir / "transforms.json").read_text())["arcscan"]
    assert meta["background"] == list(SimWorld.background)
    assert meta["scene_aabb"] == [list(b) for b in GearParams.from_seed(0).bounds_m()]


def test_pause_then_resume_skips_written_frames_and_captures_none_twice(tmp_path, camera):
    rig = FakeRig()
    store, job, seq, progress = _setup(tmp_path, rig, camera)
    control = JobControl()
    seq.progress = lambda p: (progress.append(p), p.get("done") == 4 and control.pause.set())
    assert seq.run(job.id, control).state == "paused"
    assert store.get(job.id).written == 4
    first = {r.file: (job.scan_dir / r.file).stat().st_mtime_ns for r in store.frames(job.id) if r.written}
    assert seq.run(job.id, JobControl()).state == "done"
    rows = _check_complete(store, job)
    assert len(rig.moves) == 10  # no pose visited twice
    for f, mtime in first.items():
        assert (job.scan_dir / f).stat().st_mtime_ns == mtime


def test_a_frame_that_no_longer_verifies_is_captured_again(tmp_path, camera):
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, camera, views=4, holdout=0)
    seq.run(job.id)
    victim = store.frames(job.id)[2]
    (job.scan_dir / victim.file).write_bytes(b"garbage")
    store.set_state(job.id, "queued")
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)
    assert rig.moves[-1] == (victim.arc, victim.table) and len(rig.moves) == 5


def test_rig_offline_mid_scan_waits_then_continues(tmp_path, camera):
    rig = FakeRig(faults={3: "offline"})
    store, job, seq, progress = _setup(tmp_path, rig, camera)
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)
    assert len(rig.moves) == 10
    assert any(p["phase"] == "waiting" for p in progress)


def test_rig_that_rebooted_is_homed_again_and_the_scan_continues(tmp_path, camera):
    rig = FakeRig(faults={5: "reboot"})
    store, job, seq, _ = _setup(tmp_path, rig, camera)
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)
    assert rig.homes == 2


def test_estop_stops_the_scan_keeps_the_data_and_resume_completes(tmp_path, camera):
    rig = FakeRig(faults={4: "estop"})
    store, job, seq, _ = _setup(tmp_path, rig, camera)
    stopped = seq.run(job.id)
    assert stopped.state == "stopped" and "e-stop" in stopped.error
    assert stopped.written == 3
    kept = [r for r in store.frames(job.id) if r.written]
    assert all((job.scan_dir / r.file).is_file() for r in kept)
    # Still in e-stop: resuming refuses to move until someone resets the rig.
    assert seq.run(job.id).state == "stopped"
    rig.state = _State(0, 0, False, "unhomed")  # after `reset`
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)


def test_camera_failure_pauses_the_job_with_the_reason(tmp_path):
    cam = FailingCamera(3, 48, 36, noise=False).open()
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, cam)
    paused = seq.run(job.id)
    assert paused.state == "paused" and "camera" in paused.error and "cable" in paused.error
    assert paused.written == 2
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)


def test_cancel_ends_the_job_and_keeps_frames(tmp_path, camera):
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, camera)
    control = JobControl()
    seq.progress = lambda p: p.get("done") == 2 and control.cancel.set()
    assert seq.run(job.id, control).state == "cancelled"
    assert store.get(job.id).written == 2
    assert seq.run(job.id).state == "cancelled"  # a cancelled job never runs again


def test_a_job_with_every_frame_written_finishes_without_the_rig(tmp_path, camera):
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, camera, views=3, holdout=0)
    control = JobControl()
    seq.progress = lambda p: p.get("done") == 3 and control.pause.set()
    assert seq.run(job.id, control).state == "paused"  # all three written, index not yet
    assert not (job.scan_dir / "transforms.json").exists()
    rig.online = False
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)


def test_a_rig_still_busy_from_before_is_waited_for_not_failed(tmp_path, camera):
    rig = FakeRig(faults={"home-busy": True})
    store, job, seq, _ = _setup(tmp_path, rig, camera, views=3, holdout=0)
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)
