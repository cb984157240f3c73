"""A scan whose disk fills up: the real hostd, rig-sim and mosquitto, the scans folder on a
size-limited tmpfs (mounted by the test, as root). The job fails naming the full disk and the
file, its earlier frames stay intact, no temp file is left, and `resume` finishes it once the
space is back."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from hostd.dataset import load_dataset, sha256_file
from hostd.jobs import JobStore

from hostd_proc import HostdProc, wait_job

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from soak import fill_disk, mount_tmpfs, unmount  # noqa: E402  (bench/ is not a package)


@pytest.fixture
def small_scans(tmp_path):
    scans = tmp_path / "data" / "scans"
    why = mount_tmpfs(scans, "16m")
    if why is not None:
        pytest.skip(f"cannot mount a tmpfs for the scans ({why}); tests/host/test_disk_full.py covers "
                    f"the writer through its fault hook")
    yield scans
    unmount(scans)


def test_a_scan_on_a_full_disk_fails_naming_it_keeps_its_frames_and_resumes(mosquitto_broker, rig_sim_factory,
                                                                             small_scans, tmp_path):
    rig_sim_factory(rig_id="rig-disk", time_scale=8)
    data = tmp_path / "data"
    hostd = HostdProc(data, ["--broker", mosquitto_broker.address, "--rig", "mqtt", "--rig-id", "rig-disk",
                             "--time-scale", "8", "--size", "160x120"]).start()
    try:
        api = hostd.api()
        job_id = api.request("start", views=12, name="full")["job"]
        wait_job(api, job_id, min_done=3, timeout=60)
        filler = fill_disk(small_scans)
        rec = wait_job(api, job_id, timeout=60)
        scan_dir = small_scans / "full"
        assert rec["state"] == "failed", rec
        assert rec["error"].startswith(f"capture: disk full writing {scan_dir}/"), rec
        assert rec["error"].endswith("(No space left on device); free some space, then resume the job"), rec
        assert 3 <= rec["done"] < 12
        store = JobStore(data / "jobs.sqlite")
        rows = [r for r in store.frames(job_id) if r.written]
        store.close()
        assert len(rows) == rec["done"]
        before = {r.file: r.sha256 for r in rows}
        assert all(sha256_file(scan_dir / f) == sha for f, sha in before.items())
        assert not list(small_scans.rglob("*.tmp"))
        assert "Traceback" not in hostd.log_text() and "crashed" not in hostd.log_text()

        filler.unlink()
        assert api.request("resume", job=job_id)["state"] == "queued"
        rec = wait_job(api, job_id, timeout=90)
        api.close()
        assert rec["state"] == "done" and rec["done"] == 12, rec
        ds = load_dataset(scan_dir)
        assert ds.complete and len(ds.frames) == 12
        recorded = {f.file_path: f.arcscan["sha256"] for f in ds.frames}
        assert all(recorded[f] == sha for f, sha in before.items())  # the earlier frames were kept, not retaken
        assert not list(small_scans.rglob("*.tmp"))
    finally:
        hostd.stop()
