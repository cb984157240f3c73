"""Whole scans with the real processes: mosquitto, rig-sim and `hostd run`, driven over MQTT.

Each interruption the issue names happens mid-scan (hostd kill -9, rig-sim killed, broker
restarted) and the scan must still end with every frame exactly once and a verified dataset.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from hostd.dataset import load_dataset, sha256_file
from hostd.jobs import JobStore

from hostd_proc import HostdProc, alive, child_pids, radiance_children, wait_job

ARCSCAN = str(Path(sys.executable).parent / "arcscan")
SIZE = ["--size", "160x120"]


def _assert_every_frame_once(data_dir: Path, job_id: str, total: int) -> None:
    store = JobStore(data_dir / "jobs.sqlite")
    job = store.get(job_id)
    assert job.state == "done", job
    rows = store.frames(job_id)
    assert len(rows) == total and all(r.written for r in rows)
    assert len({r.file for r in rows}) == total
    images = sorted(p.name for p in (job.scan_dir / "images").iterdir())
    assert images == sorted(Path(r.file).name for r in rows)  # no stray, no duplicate image
    for r in rows:
        assert sha256_file(job.scan_dir / r.file) == r.sha256
    dataset = load_dataset(job.scan_dir)
    assert dataset.complete and len(dataset.frames) == total
    indices = [f.arcscan["index"] for f in dataset.frames]
    assert sorted(indices) == list(range(total))


def test_embedded_hostd_scans_24_views_and_the_dataset_verifies(tmp_path):
    """No broker, no rig: `hostd run` starts its own; `arcscan scan start --wait` finds it."""
    data = tmp_path / "data"
    hostd = HostdProc(data, ["--time-scale", "50", *SIZE]).start()
    try:
        out = subprocess.run([ARCSCAN, "scan", "start", "--views", "24", "--holdout", "2", "--wait",
                              "--data-dir", str(data), "--name", "gear"],
                             capture_output=True, text=True, timeout=180)
        assert out.returncode == 0, out.stdout + out.stderr
        assert "done, 26/26 frames" in out.stdout
        assert "eta" in out.stderr  # the progress bar showed an ETA
        job_id = out.stdout.split()[1].rstrip(":")
        _assert_every_frame_once(data, job_id, 26)
        verify = subprocess.run([ARCSCAN, "dataset", "verify", str(data / "scans" / "gear")],
                                capture_output=True, text=True, timeout=60)
        assert verify.returncode == 0, verify.stderr
        held = [f for f in load_dataset(data / "scans" / "gear").frames if f.holdout]
        assert len(held) == 2
        listing = subprocess.run([ARCSCAN, "scan", "list", "--data-dir", str(data)],
                                 capture_output=True, text=True, timeout=30)
        assert job_id in listing.stdout and "done" in listing.stdout
        # hostd asks `radiance models` for its model list once at start, in the background; on a
        # busy machine that child may outlive a short scan, so it is waited for, not counted.
        deadline = time.monotonic() + 120
        while radiance_children(hostd.proc.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert radiance_children(hostd.proc.pid) == []
        children = child_pids(hostd.proc.pid)
        assert len(children) == 2  # its mosquitto and its rig-sim
    finally:
        assert hostd.stop() == 0
    assert not any(alive(pid) for pid in children)  # clean shutdown ends both


def test_failed_scan_exits_non_zero(tmp_path):
    data = tmp_path / "data"
    hostd = HostdProc(data, ["--time-scale", "50", *SIZE]).start()
    try:
        out = subprocess.run([ARCSCAN, "scan", "start", "--arc", "0,200,30", "--data-dir", str(data)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 1
        assert "E_PLAN" in out.stderr and "outside the rig's limits" in out.stderr
    finally:
        hostd.stop()


@pytest.fixture
def external(mosquitto_broker, rig_sim_factory, tmp_path):
    """hostd on the test's broker with a rig-sim the test controls (so it can kill it)."""
    # Slow enough (time scale 8) that a 16-view scan lasts several seconds to interrupt.
    sim = rig_sim_factory(rig_id="rig-e2e", time_scale=8)
    hostd = HostdProc(tmp_path / "data", ["--broker", mosquitto_broker.address, "--rig", "mqtt",
                                          "--rig-id", "rig-e2e", "--time-scale", "8", *SIZE])
    yield hostd, sim, mosquitto_broker
    hostd.stop()


def _start_scan(hostd: HostdProc, views: int = 16) -> str:
    api = hostd.api()
    try:
        return api.request("start", views=views)["job"]
    finally:
        api.close()


def _wait(hostd: HostdProc, job_id: str, **kw) -> dict:
    api = hostd.api()
    try:
        return wait_job(api, job_id, **kw)
    finally:
        api.close()


def test_kill_9_of_hostd_mid_scan_then_restart_completes_with_every_frame_once(external):
    hostd, sim, broker = external
    hostd.start()
    job_id = _start_scan(hostd)
    _wait(hostd, job_id, min_done=5, timeout=60)
    hostd.kill9()
    store = JobStore(hostd.data_dir / "jobs.sqlite")
    at_kill = store.get(job_id)
    assert at_kill.state == "running" and 5 <= at_kill.written < 16
    hostd.start()
    rec = _wait(hostd, job_id, timeout=120)
    assert rec["state"] == "done", rec
    _assert_every_frame_once(hostd.data_dir, job_id, 16)
    assert f"job {job_id} will resume at capture ({at_kill.written} of 16" in hostd.log_text()


def _restart_rig_sim(hostd, sim, broker) -> None:
    sim.kill()
    time.sleep(1.0)
    sim.start()


def _restart_broker(hostd, sim, broker) -> None:
    broker.stop()
    time.sleep(1.0)
    broker.start()


def _sigterm_hostd(hostd, sim, broker) -> None:
    assert hostd.stop() == 0
    # A clean stop puts the running job back in the queue, mid-scan.
    job = JobStore(hostd.data_dir / "jobs.sqlite").list(1)[0]
    assert job.state == "queued" and 0 < job.written < job.total
    hostd.start()


@pytest.mark.parametrize("interrupt", [_restart_rig_sim, _restart_broker, _sigterm_hostd],
                         ids=["rig-sim-killed-and-restarted", "broker-restarted", "hostd-sigterm"])
def test_scan_completes_after_an_interruption_mid_scan(external, interrupt):
    hostd, sim, broker = external
    hostd.start()
    job_id = _start_scan(hostd)
    _wait(hostd, job_id, min_done=5, timeout=60)
    interrupt(hostd, sim, broker)
    rec = _wait(hostd, job_id, timeout=120)
    assert rec["state"] == "done", rec
    _assert_every_frame_once(hostd.data_dir, job_id, 16)
    if interrupt is _restart_rig_sim:
        # The rig came back unhomed: hostd homed it again before going on.
        assert hostd.log_text().count("homing the rig") >= 2


def test_estop_mid_scan_stops_the_job_keeps_frames_and_resume_after_reset_completes(external):
    hostd, sim, broker = external
    hostd.start()
    job_id = _start_scan(hostd, views=12)
    _wait(hostd, job_id, min_done=3, timeout=60)
    common = ["--broker", broker.address, "--rig-id", "rig-e2e"]
    assert subprocess.run([ARCSCAN, "rig", "estop", *common], timeout=30).returncode == 0
    rec = _wait(hostd, job_id, timeout=60)
    assert rec["state"] == "stopped" and "e-stop" in rec["error"]
    kept = rec["done"]
    assert kept >= 3
    assert subprocess.run([ARCSCAN, "rig", "reset", *common], timeout=30).returncode == 0
    out = subprocess.run([ARCSCAN, "scan", "resume", job_id, "--broker", broker.address],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    rec = _wait(hostd, job_id, timeout=120)
    assert rec["state"] == "done", rec
    _assert_every_frame_once(hostd.data_dir, job_id, 12)


def test_embedded_hostd_killed_9_leaves_nothing_behind_and_resumes_after_pause(tmp_path):
    """The everyday case: `hostd run` with its own broker and rig-sim, killed with -9."""
    data = tmp_path / "data"
    hostd = HostdProc(data, ["--time-scale", "8", *SIZE]).start()
    try:
        first_children = child_pids(hostd.proc.pid)
        job_id = _start_scan(hostd, views=16)
        _wait(hostd, job_id, min_done=3, timeout=60)
        api = hostd.api()
        try:
            assert api.request("pause", job=job_id)["state"] in ("pausing", "paused")
            paused = wait_job(api, job_id, timeout=30)
            assert paused["state"] == "paused"
        finally:
            api.close()
        hostd.kill9()
        hostd.start()  # ends the broker the dead hostd left, starts fresh ones
        time.sleep(0.5)
        assert not any(alive(pid) for pid in first_children)
        api = hostd.api()
        try:
            assert api.request("status", job=job_id)["job"]["state"] == "paused"  # stays paused
            api.request("resume", job=job_id)
            rec = wait_job(api, job_id, timeout=120)
        finally:
            api.close()
        assert rec["state"] == "done", rec
        _assert_every_frame_once(data, job_id, 16)
    finally:
        hostd.stop()


def test_scan_start_wait_follows_a_restarted_embedded_hostd_to_the_end(tmp_path):
    data = tmp_path / "data"
    hostd = HostdProc(data, ["--time-scale", "8", *SIZE]).start()
    address = hostd.api_address()
    waiter = subprocess.Popen([ARCSCAN, "scan", "start", "--views", "16", "--wait", "--quiet",
                               "--data-dir", str(data)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        job_id = None
        deadline = time.monotonic() + 60
        while job_id is None and time.monotonic() < deadline:
            # Closed at once: a connection this process kept open across hostd's restart went on
            # reading the store as it was before the restart (seen: 'queued', 3 frames, after the
            # job was done), while a new process read it as it is.
            store = JobStore(data / "jobs.sqlite")
            try:
                jobs = store.list(1)
            finally:
                store.close()
            job_id = jobs[0].id if jobs and jobs[0].written >= 3 else None
            time.sleep(0.1)
        assert job_id, "the scan did not start"
        assert hostd.stop() == 0
        hostd.start()
        assert hostd.api_address() == address  # same port: connected clients find it again
        out, err = waiter.communicate(timeout=120)
        assert waiter.returncode == 0, out + err
        assert f"job {job_id}: done, 16/16 frames" in out
        _assert_every_frame_once(data, job_id, 16)
    finally:
        if waiter.poll() is None:
            waiter.kill()
        hostd.stop()
