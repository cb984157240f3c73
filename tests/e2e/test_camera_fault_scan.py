"""Camera faults in a real scan: the real hostd, rig-sim and mosquitto, the sim camera's cable
pulled through its fault file ([sim] camera_fault_file). A glitch is ridden out (the job ends
done, every frame once); an unplugged camera fails the job naming it, with its frames kept, the
rig where it was and the live view saying why; `resume` once it is back finishes the scan."""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request

from hostd.atomic import atomic_write_text
from hostd.config import read_runtime
from hostd.dataset import load_dataset, sha256_file
from hostd.jobs import JobStore

from hostd_proc import HostdProc, wait_job

VIEWS = 10


def _hostd(tmp_path, broker, rig_id, http=False, extra="", scale="8"):
    """hostd on the test's broker and rig-sim, its sim camera's cable the file camera.fault;
    `extra`: more of its config file."""
    fault, config = tmp_path / "camera.fault", tmp_path / "hostd.toml"
    config.write_text(f"[pipeline]\ntrain = false\n[sim]\ncamera_fault_file = {json.dumps(str(fault))}\n"
                      + extra)
    args = ["--config", str(config), "--broker", broker.address, "--rig", "mqtt", "--rig-id", rig_id,
            "--time-scale", scale, "--size", "160x120"] + (["--http", "127.0.0.1:0"] if http else [])
    return fault, HostdProc(tmp_path / "data", args).start()


def _written(data, job_id):
    store = JobStore(data / "jobs.sqlite")
    try:
        return [r for r in store.frames(job_id) if r.written]
    finally:
        store.close()


def _check_done(scan_dir, rows):
    files = [r.file for r in rows]
    assert len(files) == len(set(files)) == VIEWS
    assert sorted(p.name for p in (scan_dir / "images").iterdir()) == sorted(f.rsplit("/", 1)[-1] for f in files)
    ds = load_dataset(scan_dir)
    assert ds.complete and len(ds.frames) == VIEWS
    return {f.file_path: f.arcscan["sha256"] for f in ds.frames}


def _camera_view(data, timeout=30.0):
    """GET the live view: (HTTP status, content type, body)."""
    deadline = time.monotonic() + timeout
    while not (read_runtime(data) or {}).get("http"):
        assert time.monotonic() < deadline, "hostd wrote no web address"
        time.sleep(0.1)
    url = read_runtime(data)["http"].rstrip("/") + "/api/camera.jpg"
    try:
        with urllib.request.urlopen(url, timeout=10) as resp:
            return resp.status, resp.headers.get("Content-Type"), resp.read()
    except urllib.error.HTTPError as err:
        return err.code, err.headers.get("Content-Type"), err.read()


def test_a_camera_glitch_mid_scan_is_retried_and_the_job_ends_done_with_every_frame_once(
        mosquitto_broker, rig_sim_factory, tmp_path):
    rig_sim_factory(rig_id="rig-glitch", time_scale=8)
    fault, hostd = _hostd(tmp_path, mosquitto_broker, "rig-glitch")
    data = hostd.data_dir
    try:
        api = hostd.api()
        job_id = api.request("start", views=VIEWS, name="glitch")["job"]
        wait_job(api, job_id, min_done=3, timeout=60)
        atomic_write_text(fault, "glitch 2")
        rec = wait_job(api, job_id, timeout=60)
        api.close()
        assert rec["state"] == "done" and rec["done"] == VIEWS, rec
        _check_done(data / "scans" / "glitch", _written(data, job_id))
        log = hostd.log_text()
        assert log.count("sim camera gave no frame (glitch, ") == 2, log[-3000:]
        assert "answered again after 2 failed grabs" in log
        assert "Traceback" not in log
    finally:
        hostd.stop()


def test_an_unplugged_camera_fails_the_job_naming_it_keeps_its_frames_and_resume_finishes(
        mosquitto_broker, rig_sim_factory, tmp_path):
    rig_sim_factory(rig_id="rig-unplug", time_scale=8)
    # The retry settings of the config reach the sequencer: 3 grabs, not the default 5.
    fault, hostd = _hostd(tmp_path, mosquitto_broker, "rig-unplug", http=True,
                          extra="[camera.retry]\ntries = 3\nfirst_wait = 0.05\n")
    data = hostd.data_dir
    try:
        api = hostd.api()
        job_id = api.request("start", views=VIEWS, name="unplug")["job"]
        wait_job(api, job_id, min_done=3, timeout=60)
        atomic_write_text(fault, "unplugged")
        rec = wait_job(api, job_id, timeout=60)
        assert rec["state"] == "failed", rec
        assert rec["error"].startswith(f"capture: camera sim not answering (sim camera gave no frame "
                                       f"(unplugged: {fault}); 3 tries in 0."), rec
        assert rec["error"].endswith(f"check the cable, then resume the job; frame {rec['done']} is taken next"), rec
        assert 3 <= rec["done"] < VIEWS
        rows = _written(data, job_id)
        scan_dir = data / "scans" / "unplug"
        assert len(rows) == rec["done"]
        before = {r.file: r.sha256 for r in rows}
        assert all(sha256_file(scan_dir / f) == sha for f, sha in before.items())
        assert len(list((scan_dir / "images").iterdir())) == len(rows)  # nothing from a failed grab
        # The rig stays at the pose whose frame failed.
        store = JobStore(data / "jobs.sqlite")
        nxt = store.frames(job_id)[rec["done"]]
        store.close()
        state = api.request("status")["rig"]["state"]
        assert abs(state["arc"] - nxt.arc) < 0.05 and abs(state["table"] - nxt.table) < 0.05, (state, nxt)
        assert state["mode"] == "idle"

        # The live view says why, and hostd goes on answering.
        code, kind, body = _camera_view(data)
        out = json.loads(body)
        assert code == 503 and out["err"] == "E_CAMERA", (code, out)
        assert out["msg"] == f"sim camera gave no frame (unplugged: {fault})", out

        fault.unlink()
        code, kind, body = _camera_view(data)
        assert code == 200 and kind == "image/jpeg" and body[:2] == b"\xff\xd8"
        assert api.request("resume", job=job_id)["state"] == "queued"
        rec = wait_job(api, job_id, timeout=60)
        api.close()
        assert rec["state"] == "done" and rec["done"] == VIEWS, rec
        recorded = _check_done(scan_dir, _written(data, job_id))
        assert all(recorded[f] == sha for f, sha in before.items())  # kept, not retaken
        assert "Traceback" not in hostd.log_text() and "crashed" not in hostd.log_text()
    finally:
        hostd.stop()


def test_hostd_started_with_the_camera_unplugged_comes_up_and_the_first_capture_fails_naming_it(
        mosquitto_broker, rig_sim_factory, tmp_path):
    rig_sim_factory(rig_id="rig-absent-cam", time_scale=50)
    fault = tmp_path / "camera.fault"
    atomic_write_text(fault, "unplugged")
    fault, hostd = _hostd(tmp_path, mosquitto_broker, "rig-absent-cam", scale="50",
                          extra="[camera.retry]\ntries = 2\nfirst_wait = 0.05\n")
    data = hostd.data_dir
    try:
        api = hostd.api()  # the job API is up without the camera
        assert api.request("status")["rig"]["id"] == "rig-absent-cam"
        log = hostd.log_text()
        assert (f"sim camera cannot be opened (unplugged: {fault}); hostd starts without it, and the "
                "next capture opens it") in log, log[-3000:]
        job_id = api.request("start", views=VIEWS, name="absent")["job"]
        rec = wait_job(api, job_id, timeout=60)
        assert rec["state"] == "failed" and rec["done"] == 0, rec
        assert rec["error"].startswith(f"capture: camera sim not answering (sim camera cannot be "
                                       f"opened (unplugged: {fault}); 2 tries in "), rec
        assert not _written(data, job_id)
        fault.unlink()  # plugged in: the next capture opens it
        assert api.request("resume", job=job_id)["state"] == "queued"
        rec = wait_job(api, job_id, timeout=60)
        api.close()
        assert rec["state"] == "done" and rec["done"] == VIEWS, rec
        _check_done(data / "scans" / "absent", _written(data, job_id))
        assert "Traceback" not in hostd.log_text()
    finally:
        hostd.stop()
