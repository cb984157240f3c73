"""Found by the soak: a kill -9 of hostd in the middle of writing a frame left the atomic write's
temp file (`.frame_00010.png.<random>.tmp`) in the scan's images folder for good. A restarted
hostd removes such leftovers from the folders of the jobs it resumes, before writing again."""

from __future__ import annotations

from hostd.jobs import JobStore

from hostd_proc import HostdProc, wait_job


def test_a_restart_after_kill_9_removes_temp_files_the_kill_left(mosquitto_broker, rig_sim_factory,
                                                                  tmp_path):
    rig_sim_factory(rig_id="rig-tmp", time_scale=8)
    hostd = HostdProc(tmp_path / "data", ["--broker", mosquitto_broker.address, "--rig", "mqtt",
                                          "--rig-id", "rig-tmp", "--time-scale", "8",
                                          "--size", "160x120"]).start()
    try:
        api = hostd.api()
        job_id = api.request("start", views=12)["job"]
        wait_job(api, job_id, min_done=3, timeout=60)
        api.close()
        hostd.kill9()
        scan_dir = JobStore(tmp_path / "data" / "jobs.sqlite").get(job_id).scan_dir
        # What atomic_write_bytes leaves when killed between its temp file and the rename.
        cut = scan_dir / "images" / ".frame_00005.png.k1ll3d.tmp"
        cut.write_bytes(b"\x89PNG half a frame")
        hostd.start()
        api = hostd.api()
        rec = wait_job(api, job_id, timeout=120)
        api.close()
        assert rec["state"] == "done", rec
        assert not list(scan_dir.rglob("*.tmp"))
        assert f"job {job_id}: removed {cut}" in hostd.log_text()
        assert len(list((scan_dir / "images").iterdir())) == 12
    finally:
        hostd.stop()
