"""Camera faults at the hardware edge and what the sequencer does about them: the sim camera's
fault file (a pulled cable, a hiccup) failing reads as a USB camera's do, and the retry policy
against the in-process rig double and the real sim camera: a glitch is ridden out where the rig
stands, a camera that stays silent fails the capture naming it, and `resume` finishes the scan;
a USB camera (against a V4L2 double) that drops off the bus mid-scan is opened again."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from hostd.atomic import atomic_write_text
from hostd.cameras import make_camera
from hostd.cameras.base import CameraError, CameraReadError
from hostd.cameras.sim import SimCamera
from hostd.config import CameraConfig, ConfigError, SimConfig, load
from hostd.dataset import sha256_file
from hostd.sequencer import CameraRetry, JobControl

from test_sequencer import FakeRig, _check_complete, _setup  # noqa: E402  (the sequencer's rig double)

FAST = CameraRetry(tries=3, first_wait=0.01, factor=2.0, max_wait=0.05)


def _cam(tmp_path, noise=False):
    return SimCamera(48, 36, noise=noise, fault_file=tmp_path / "camera.fault").open()


def test_unplugged_fails_every_read_until_the_file_is_removed(tmp_path):
    cam = _cam(tmp_path)
    fault = tmp_path / "camera.fault"
    assert cam.capture(0, 0).rgb.shape == (36, 48, 3)
    atomic_write_text(fault, "unplugged\n")
    for _ in range(3):
        with pytest.raises(CameraReadError, match=f"sim camera gave no frame \\(unplugged: {fault}\\)"):
            cam.capture(0, 0)
    atomic_write_text(fault, "")  # an empty file is a pulled cable too
    with pytest.raises(CameraReadError, match="unplugged"):
        cam.capture(0, 0)
    fault.unlink()
    assert cam.capture(0, 0).rgb.shape == (36, 48, 3)


def test_glitch_fails_the_next_n_reads_once_per_write_of_the_file(tmp_path):
    cam = _cam(tmp_path)
    fault = tmp_path / "camera.fault"
    atomic_write_text(fault, "glitch 2")
    for n in (1, 2):
        with pytest.raises(CameraReadError, match=f"glitch, {n} of 2"):
            cam.capture(0, 0)
    for _ in range(3):  # spent: reads succeed while the file stays
        cam.capture(0, 0)
    atomic_write_text(fault, "glitch 1")  # a new write is a new glitch
    with pytest.raises(CameraReadError, match="glitch, 1 of 1"):
        cam.capture(0, 0)
    cam.capture(0, 0)


def test_a_failed_read_leaves_the_next_frame_as_it_would_have_been(tmp_path):
    clean = SimCamera(48, 36, noise=True).open()
    glitched = _cam(tmp_path, noise=True)
    atomic_write_text(tmp_path / "camera.fault", "glitch 1")
    with pytest.raises(CameraReadError):
        glitched.capture(10, 20)
    # The read noise is seeded by the frame count: a failed read did not count.
    assert np.array_equal(clean.capture(10, 20).rgb, glitched.capture(10, 20).rgb)


def test_a_sim_camera_unplugged_at_start_does_not_open_and_hostd_starts_without_it(tmp_path, caplog):
    fault = tmp_path / "camera.fault"
    atomic_write_text(fault, "unplugged")
    with pytest.raises(CameraReadError, match=f"sim camera cannot be opened \\(unplugged: {fault}\\)"):
        SimCamera(48, 36, fault_file=fault).open()
    cam = SimCamera(48, 36, noise=False, fault_file=fault)
    with caplog.at_level("WARNING", logger="hostd.cameras"):
        assert cam.start() is cam
    assert f"sim camera cannot be opened (unplugged: {fault}); hostd starts without it, and the next " \
           "capture opens it" in caplog.text
    with pytest.raises(CameraReadError, match="cannot be opened"):
        cam.live(0.0, 0.0)  # the live view says why
    fault.unlink()
    assert cam.capture(0, 0).rgb.shape == (36, 48, 3)  # plugged in: the next capture opens it
    assert np.array_equal(cam.capture(10, 20).rgb, SimCamera(48, 36, noise=False).open().capture(10, 20).rgb)


def test_a_glitch_at_start_is_a_read_that_fails_not_a_camera_that_does_not_open(tmp_path):
    atomic_write_text(tmp_path / "camera.fault", "glitch 1")
    cam = _cam(tmp_path)  # opens; the glitch is not spent by opening
    with pytest.raises(CameraReadError, match="glitch, 1 of 1"):
        cam.capture(0, 0)
    cam.capture(0, 0)


def test_a_sim_camera_unplugged_at_start_fails_the_scan_naming_it_and_resume_finishes(tmp_path):
    fault = tmp_path / "camera.fault"
    atomic_write_text(fault, "unplugged")
    cam = SimCamera(48, 36, noise=False, fault_file=fault).start()
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, cam, views=4, holdout=0)
    seq.camera_retry = FAST
    rec = seq.run(job.id)
    assert rec.state == "failed" and rec.written == 0, rec
    assert rec.error.startswith(f"capture: camera sim not answering (sim camera cannot be opened "
                                f"(unplugged: {fault}); 3 tries in "), rec.error
    assert not list(job.scan_dir.rglob("*.png"))  # nothing from a camera that never opened
    fault.unlink()
    store.resume(job.id)
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)


@pytest.mark.parametrize("text", ["glitch", "glitch 0", "glitch two", "hello"])
def test_a_fault_file_saying_something_else_is_an_error_naming_it(tmp_path, text):
    cam = _cam(tmp_path)
    atomic_write_text(tmp_path / "camera.fault", text)
    with pytest.raises(CameraError, match=f"sim.camera_fault_file {tmp_path / 'camera.fault'} says "
                                          f"{text!r}; write 'unplugged' or 'glitch N'") as err:
        cam.capture(0, 0)
    assert not isinstance(err.value, CameraReadError)  # a setup mistake, not one to retry


def test_the_fault_file_is_a_sim_setting_and_reaches_the_sim_camera(tmp_path):
    cam = make_camera(CameraConfig(kind="sim", width=32, height=24), None,
                      SimConfig(camera_fault_file=str(tmp_path / "f")))
    assert cam.fault is not None and cam.fault.path == tmp_path / "f"
    assert make_camera(CameraConfig(kind="sim", width=32, height=24), None, SimConfig()).fault is None
    (tmp_path / "hostd.toml").write_text(f'[camera]\nkind = "usb"\n[sim]\ncamera_fault_file = "{tmp_path}/f"\n')
    with pytest.raises(ConfigError, match="sim.camera_fault_file needs camera.kind 'sim', not 'usb'"):
        load(tmp_path / "hostd.toml")


def test_retry_waits_grow_to_the_cap_and_bad_values_are_refused():
    assert CameraRetry().waits() == pytest.approx([0.1, 0.3, 0.9, 2.0])
    assert CameraRetry(tries=1).waits() == []
    assert CameraRetry(tries=4, first_wait=0.5, factor=1.0).waits() == [0.5, 0.5, 0.5]
    for bad in ({"tries": 0}, {"first_wait": -1}, {"factor": 0.5}, {"max_wait": -0.1}):
        with pytest.raises(ValueError, match="camera retry needs"):
            CameraRetry(**bad)


def _fault_at(seq, fault, text, done):
    """Write the fault file once the scan has `done` frames; the retry notes it reports."""
    notes = []

    def progress(p):
        if p.get("done") == done and p.get("phase") == "capture":
            atomic_write_text(fault, text)
        if p.get("phase") == "waiting":
            notes.append(p["note"])

    seq.progress = progress
    return notes


def test_a_glitch_mid_scan_is_ridden_out_at_the_same_pose_and_every_frame_is_taken_once(tmp_path):
    cam = _cam(tmp_path)
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, cam)
    seq.camera_retry = FAST
    notes = _fault_at(seq, tmp_path / "camera.fault", "glitch 2", 3)
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)
    assert notes == ["camera sim: no frame; trying again"] * 2
    assert len(rig.moves) == job.total  # no move while the camera was retried


def test_a_camera_that_stays_silent_fails_the_capture_naming_it_and_resume_finishes(tmp_path):
    cam = _cam(tmp_path)
    fault = tmp_path / "camera.fault"
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, cam)
    seq.camera_retry = FAST
    notes = _fault_at(seq, fault, "unplugged", 3)
    failed = seq.run(job.id)
    assert len(notes) == 2
    assert failed.state == "failed", failed
    assert failed.error.startswith(f"capture: camera sim not answering (sim camera gave no frame "
                                   f"(unplugged: {fault}); 3 tries in "), failed.error
    assert failed.error.endswith("check the cable, then resume the job; frame 3 is taken next")
    assert failed.written == 3 and len(rig.moves) == 4  # the rig went to frame 3's pose, no further
    kept = {r.file: r.sha256 for r in store.frames(job.id) if r.written}
    assert all(sha256_file(job.scan_dir / f) == sha for f, sha in kept.items())
    assert sorted((job.scan_dir / "images").iterdir()) == sorted(job.scan_dir / f for f in kept)

    fault.unlink()
    store.resume(job.id)
    seq.progress = lambda p: None
    assert seq.run(job.id).state == "done"
    rows = _check_complete(store, job)
    assert all(r.sha256 == kept[r.file] for r in rows if r.file in kept)  # kept, not retaken


def test_a_pause_during_the_retries_ends_them_at_once(tmp_path):
    cam = _cam(tmp_path)
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, cam)
    seq.camera_retry = CameraRetry(tries=5, first_wait=30.0, max_wait=60.0)  # unpaused: minutes
    control = JobControl()
    fault = tmp_path / "camera.fault"

    def progress(p):
        if p.get("phase") == "capture" and p.get("done") == 2:
            atomic_write_text(fault, "unplugged")
        if p.get("phase") == "waiting":  # the first retry's wait
            threading.Timer(0.1, control.pause.set).start()

    seq.progress = progress
    paused = seq.run(job.id, control)
    assert paused.state == "paused" and paused.written == 2, paused


def test_a_usb_camera_that_drops_off_the_bus_mid_scan_is_opened_again_and_the_scan_ends_done(tmp_path):
    from hostd.cameras.usb import UsbCamera
    from test_cameras import FakeV4L2

    # Warm-up 2 + 3 frames, then the device is gone; once it does not even open; then it is back.
    devices = [FakeV4L2((320, 240), fail_after=5), FakeV4L2(opened=False), FakeV4L2((320, 240))]
    opened = []

    def opener(device):
        opened.append(devices[min(len(opened), 2)])
        return opened[-1]

    cam = UsbCamera("/dev/video0", 320, 240, warmup_frames=2, drain_frames=0, opener=opener).open()
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, cam, views=6, holdout=0)
    seq.camera_retry = FAST
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)
    assert opened == devices and len(rig.moves) == 6


def test_a_usb_camera_not_plugged_in_at_start_lets_hostd_start_and_the_first_scan_opens_it(tmp_path, caplog):
    from hostd.cameras.usb import UsbCamera
    from test_cameras import FakeV4L2

    # Absent when hostd starts and at the scan's first try; plugged in from the second.
    devices = [FakeV4L2(opened=False), FakeV4L2(opened=False), FakeV4L2((320, 240))]
    opened = []

    def opener(device):
        opened.append(devices[min(len(opened), 2)])
        return opened[-1]

    with caplog.at_level("WARNING", logger="hostd.cameras"):
        cam = UsbCamera("/dev/video0", 320, 240, warmup_frames=1, drain_frames=0, opener=opener).start()
    assert "USB camera /dev/video0 cannot be opened" in caplog.text and "the next capture opens it" in caplog.text
    with pytest.raises(CameraReadError, match="cannot be opened"):
        cam.live(0.0, 0.0)  # the live view says why, and does not stop anything
    rig = FakeRig()
    store, job, seq, _ = _setup(tmp_path, rig, cam, views=4, holdout=0)
    seq.camera_retry = FAST
    assert seq.run(job.id).state == "done"
    _check_complete(store, job)
    assert opened == devices


def test_a_usb_camera_that_cannot_give_the_configured_size_still_refuses_at_start():
    from hostd.cameras.usb import UsbCamera
    from test_cameras import FakeV4L2

    cam = UsbCamera("/dev/video0", 800, 600, opener=lambda device: FakeV4L2((640, 480)))
    with pytest.raises(CameraError, match="cannot deliver 800x600 .*offers 640x480"):
        cam.start()
