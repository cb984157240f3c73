"""The job store: jobs and frames survive a killed process; bad ids and states are refused."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from hostd.jobs import JobError, JobStore
from hostd.planner import plan_scan


def test_job_and_planned_frames_are_stored_before_anything_runs(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    plan = plan_scan({"views": 6, "holdout": 2})
    job = store.create("scan", {"views": 6}, tmp_path / "scan", plan.poses)
    assert job.state == "queued" and job.total == 8 and job.written == 0
    rows = store.frames(job.id)
    assert [r.index for r in rows] == list(range(8))
    assert sum(r.holdout for r in rows) == 2
    assert store.active() == [job]
    mode = store._query("PRAGMA journal_mode")[0][0]
    assert mode == "wal"


def test_written_frames_and_state_survive_kill_9_of_the_writer(tmp_path):
    db = tmp_path / "jobs.sqlite"
    code = textwrap.dedent(f"""
        import os, signal
        from hostd.jobs import JobStore
        from hostd.planner import plan_scan
        s = JobStore({str(db)!r})
        j = s.create("scan", {{"views": 4}}, {str(tmp_path)!r}, plan_scan({{"views": 4}}).poses, job_id="j1")
        s.set_state("j1", "running")
        s.frame_written("j1", 0, "images/frame_0000.png", "ab" * 32, {{"arc": 1.0}})
        s.frame_written("j1", 1, "images/frame_0001.png", "cd" * 32, {{"arc": 2.0}})
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert proc.returncode == -9, proc.stderr
    store = JobStore(db)
    job = store.get("j1")
    assert job.state == "running" and job.written == 2
    assert [j.id for j in store.active()] == ["j1"]
    rows = store.frames("j1")
    assert rows[1].sha256 == "cd" * 32 and rows[1].info == {"arc": 2.0}
    assert not rows[2].written


def test_forgotten_frame_is_pending_again(tmp_path):
    store = JobStore(tmp_path / "j.sqlite")
    job = store.create("scan", {}, tmp_path, plan_scan({"views": 2}).poses)
    store.frame_written(job.id, 0, "a.png", "00" * 32, {})
    assert store.get(job.id).written == 1
    store.frame_forget(job.id, 0)
    assert store.get(job.id).written == 0


def test_unknown_job_duplicate_id_and_bad_state_are_refused(tmp_path):
    store = JobStore(tmp_path / "j.sqlite")
    with pytest.raises(JobError, match="no job 'nope'"):
        store.get("nope")
    poses = plan_scan({"views": 2}).poses
    store.create("scan", {}, tmp_path, poses, job_id="x")
    with pytest.raises(JobError, match="job x already exists"):
        store.create("scan", {}, tmp_path, poses, job_id="x")
    assert len(store.frames("x")) == 2  # the failed insert left nothing behind
    with pytest.raises(JobError, match="unknown job state 'flying'"):
        store.set_state("x", "flying")


def test_a_corrupt_job_store_gives_a_clear_error(tmp_path):
    bad = tmp_path / "jobs.sqlite"
    bad.write_bytes(b"this is not a database" * 100)
    with pytest.raises(JobError, match="cannot be opened"):
        JobStore(bad)
    assert bad.read_bytes().startswith(b"this is not")


PIPELINE = {"capture": "pending", "train": "pending", "evaluate": "pending", "export": "skipped"}


def test_stages_move_the_job_through_capture_train_evaluate_and_each_change_is_announced(tmp_path):
    store = JobStore(tmp_path / "j.sqlite")
    seen = []
    store.listeners.append(lambda job: seen.append((job.state, [s.state for s in job.stages])))
    job = store.create("scan", {}, tmp_path / "scan", plan_scan({"views": 2}).poses, stages=PIPELINE,
                       run_dir=tmp_path / "run")
    assert job.next_stage().name == "capture" and job.run_dir == tmp_path / "run"
    store.stage_start(job.id, "capture")
    job = store.stage_end(job.id, "capture", "done", result={"frames": 2})
    assert job.state == "queued" and job.next_stage().name == "train"  # waits for the CPU
    store.stage_start(job.id, "train")
    store.stage_update(job.id, "train", {"resumed_from": 0})
    job = store.stage_end(job.id, "train", "paused", "paused on request", {"step": 40})
    assert job.state == "paused" and job.stage("train").state == "pending"
    assert job.stage("train").result == {"resumed_from": 0, "step": 40}  # kept for the resume
    store.resume(job.id)
    store.stage_start(job.id, "train")
    store.stage_end(job.id, "train", "done", result={"step": 60, "train_psnr": 25.0})
    store.stage_start(job.id, "evaluate")
    job = store.stage_end(job.id, "evaluate", "done", result={"psnr": 24.5, "ssim": 0.8})
    assert job.state == "done" and job.next_stage() is None
    record = job.to_dict()
    assert (record["psnr"], record["ssim"], record["train_psnr"], record["onnx"]) == (24.5, 0.8, 25.0, None)
    assert [s["state"] for s in record["stages"]] == ["done", "done", "done", "skipped"]
    assert seen[0] == ("queued", ["pending", "pending", "pending", "skipped"])
    assert seen[-1] == ("done", ["done", "done", "done", "skipped"])


def test_a_failed_stage_keeps_the_earlier_ones_and_resume_runs_it_again(tmp_path):
    store = JobStore(tmp_path / "j.sqlite")
    job = store.create("scan", {}, tmp_path, [], stages=PIPELINE)
    store.stage_end(job.id, "capture", "done", result={"frames": 0})
    store.stage_start(job.id, "train")
    job = store.stage_end(job.id, "train", "failed", "radiance train: error: no images")
    assert job.state == "failed" and job.error == "train: radiance train: error: no images"
    assert job.stage("capture").state == "done" and job.stage("evaluate").state == "pending"
    job = store.resume(job.id)
    assert job.state == "queued" and job.next_stage().name == "train" and job.stage("train").error is None


def test_cancel_fails_the_running_stage_and_skips_the_rest(tmp_path):
    store = JobStore(tmp_path / "j.sqlite")
    job = store.create("scan", {}, tmp_path, [], stages=PIPELINE)
    store.stage_end(job.id, "capture", "done")
    store.stage_start(job.id, "train")
    job = store.stage_end(job.id, "train", "cancelled")
    assert job.state == "cancelled"
    assert [(s.state, s.error) for s in job.stages] == [
        ("done", None), ("failed", "cancelled on request"), ("skipped", None), ("skipped", None)]
    other = store.create("scan", {}, tmp_path, [], stages=PIPELINE)
    assert [s.state for s in store.cancel(other.id).stages] == ["skipped"] * 4
    with pytest.raises(JobError, match="unknown stage outcome 'later'"):
        store.stage_end(other.id, "train", "later")
    with pytest.raises(JobError, match="stage 'colmap'"):
        store.create("scan", {}, tmp_path, [], stages={"colmap": "pending"})


def test_a_version_1_store_is_upgraded_with_a_capture_stage_per_job(tmp_path):
    import sqlite3

    db = tmp_path / "jobs.sqlite"
    con = sqlite3.connect(db)
    con.executescript("""
        CREATE TABLE jobs (id TEXT PRIMARY KEY, kind TEXT NOT NULL, state TEXT NOT NULL,
            request TEXT NOT NULL, scan_dir TEXT NOT NULL, created REAL NOT NULL,
            updated REAL NOT NULL, error TEXT, total INTEGER NOT NULL);
        CREATE TABLE frames (job_id TEXT NOT NULL, idx INTEGER NOT NULL, arc REAL NOT NULL,
            tbl REAL NOT NULL, holdout INTEGER NOT NULL, file TEXT, sha256 TEXT, info TEXT,
            written REAL, PRIMARY KEY (job_id, idx));
        INSERT INTO jobs VALUES ('old', 'scan', 'done', '{}', '/s', 1, 2, NULL, 0);
        INSERT INTO jobs VALUES ('half', 'scan', 'paused', '{}', '/t', 1, 2, NULL, 0);
        PRAGMA user_version=1;
    """)
    con.close()
    store = JobStore(db)
    assert [s.state for s in store.get("old").stages] == ["done"]
    assert store.get("half").next_stage().name == "capture" and store.get("half").run_dir is None
    assert store._query("PRAGMA user_version")[0][0] == 2


def test_the_job_store_and_its_wal_are_readable_by_the_owner_only(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        store = JobStore(tmp_path / "jobs.sqlite")
        store.create("scan", {"views": 1}, tmp_path / "scan", plan_scan({"views": 1}).poses)
        files = [tmp_path / n for n in ("jobs.sqlite", "jobs.sqlite-wal", "jobs.sqlite-shm")]
        assert all(f.exists() for f in files)
        assert {f.name: f.stat().st_mode & 0o777 for f in files} == {f.name: 0o600 for f in files}
        store.close()
        # A store an older hostd left readable to all is closed up when opened.
        (tmp_path / "jobs.sqlite").chmod(0o644)
        JobStore(tmp_path / "jobs.sqlite").close()
        assert (tmp_path / "jobs.sqlite").stat().st_mode & 0o777 == 0o600
    finally:
        os.umask(old)


def test_scan_jobs_into_a_folder_are_found_by_state(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    poses = plan_scan({"views": 1}).poses
    a = store.create("scan", {}, tmp_path / "dup", poses)
    store.create("train", {}, tmp_path / "dup", [])
    assert store.scan_jobs_into(tmp_path / "dup", ("queued",)) == [a.id]
    store.cancel(a.id)
    assert store.scan_jobs_into(tmp_path / "dup", ("queued", "running")) == []


def test_a_done_mesh_stage_puts_its_file_in_the_record(tmp_path):
    from hostd.api import validate_message

    store = JobStore(tmp_path / "j.sqlite")
    job = store.create("train", {}, tmp_path, [], stages={"train": "pending", "mesh": "pending"},
                       run_dir=tmp_path / "run")
    store.stage_end(job.id, "train", "done")
    assert store.get(job.id).to_dict()["mesh"] is None  # not before its stage is done
    store.stage_start(job.id, "mesh")
    result = {"mesh": str(tmp_path / "run" / "mesh" / "part.ply"), "format": "ply", "unit": "mm", "faces": 900,
              "vertices": 452, "watertight": True, "size": [40.0, 40.0, 12.5], "threshold": 150.0,
              "resolution": 64, "pieces": 1, "log": "mesh.log"}
    record = store.stage_end(job.id, "mesh", "done", result=result).to_dict()
    assert record["state"] == "done" and [s["name"] for s in record["stages"]] == ["train", "mesh"]
    assert record["mesh"] == {"path": result["mesh"], "format": "ply", "unit": "mm", "faces": 900,
                              "watertight": True}
    validate_message(f"job/{job.id}", record)
