"""A full disk: atomic writes leave the old file and no temp file, a dataset keeps its earlier
frames and continues once there is room, and the job store still records why a job stopped
(its reserve) and never hides SQLite's error. On a real size-limited filesystem (a tmpfs the
test mounts, when it may) and, everywhere, through the disk's edge in hostd.atomic."""

from __future__ import annotations

import errno
import os
import sqlite3
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import hostd.atomic
from hostd.atomic import atomic_write_bytes
from hostd.dataset import DatasetWriter, load_dataset
from hostd.errors import disk_full
from hostd.geometry import Intrinsics, RigGeometry, camera_to_world
from hostd.jobs import RESERVE_BYTES, JobStore

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from soak import fill_disk, mount_tmpfs, unmount  # noqa: E402  (bench/ is not a package)


@pytest.fixture
def small_disk(tmp_path):
    folder = tmp_path / "disk"
    why = mount_tmpfs(folder, "4m")
    if why is not None:
        pytest.skip(f"cannot mount a tmpfs here ({why}); the fault-hook tests cover the writer")
    yield folder
    unmount(folder)


CAM = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)


def _frame(writer: DatasetWriter, i: int) -> None:
    rgb = np.random.default_rng(i).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    writer.add_frame(rgb, camera_to_world(20.0, 30.0 * i, RigGeometry()), arc=20.0, table=30.0 * i)


def _temps(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*.tmp")]


def test_an_atomic_write_on_a_full_disk_keeps_the_old_file_and_leaves_no_temp(small_disk):
    target = atomic_write_bytes(small_disk / "a" / "state.json", b'{"v": 1}\n')
    filler = fill_disk(small_disk)
    with pytest.raises(OSError) as err:
        atomic_write_bytes(target, os.urandom(256 * 1024))
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(target)
    assert disk_full(err.value).startswith(f"disk full writing {target} (No space left on device)")
    assert target.read_bytes() == b'{"v": 1}\n' and not _temps(small_disk)
    filler.unlink()
    atomic_write_bytes(target, b'{"v": 2}\n')
    assert target.read_bytes() == b'{"v": 2}\n'


def _enospc_after(limit: int):
    """The disk's edge as a disk with `limit` bytes free: writes up to it, then ENOSPC."""
    left = [limit]
    real = hostd.atomic.write_all

    def write_all(fd: int, data: bytes) -> None:
        if len(data) > left[0]:
            os.write(fd, data[:left[0]])
            left[0] = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        left[0] -= len(data)
        real(fd, data)
    return write_all


def test_a_dataset_on_a_full_disk_keeps_its_frames_and_continues_after_space_is_freed(tmp_path, monkeypatch):
    writer = DatasetWriter.open(tmp_path / "scan", CAM)
    for i in range(3):
        _frame(writer, i)
    before = (tmp_path / "scan" / "transforms.json").read_bytes()
    monkeypatch.setattr(hostd.atomic, "write_all", _enospc_after(1000))
    with pytest.raises(OSError) as err:
        _frame(writer, 3)
    image = tmp_path / "scan" / "images" / "frame_00003.png"
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(image)
    assert not image.exists() and not _temps(tmp_path)
    assert (tmp_path / "scan" / "transforms.json").read_bytes() == before
    assert len(load_dataset(tmp_path / "scan").frames) == 3  # every earlier frame verifies
    monkeypatch.undo()
    writer = DatasetWriter.open(tmp_path / "scan", CAM)  # what a resumed job does
    _frame(writer, 3)
    writer.finish()
    ds = load_dataset(tmp_path / "scan")
    assert [f.file_path for f in ds.frames] == [f"images/frame_{i:05d}.png" for i in range(4)] and ds.complete


def test_a_full_disk_mid_flush_keeps_the_previous_transforms_json(tmp_path, monkeypatch):
    writer = DatasetWriter.open(tmp_path / "scan", CAM)
    _frame(writer, 0)
    before = (tmp_path / "scan" / "transforms.json").read_bytes()
    monkeypatch.setattr(hostd.atomic, "write_all", _enospc_after(0))
    with pytest.raises(OSError, match="No space left on device"):
        writer.finish()
    assert (tmp_path / "scan" / "transforms.json").read_bytes() == before and not _temps(tmp_path)


def _job(store: JobStore, folder: Path) -> str:
    poses = [SimpleNamespace(index=i, arc=0.0, table=10.0 * i, holdout=False) for i in range(50)]
    job = store.create("scan", {"op": "start", "views": 50}, folder / "scans" / "x", poses)
    store.stage_start(job.id, "capture")
    return job.id


def test_the_job_store_on_a_full_disk_gives_up_its_reserve_to_record_the_failure(small_disk):
    store = JobStore(small_disk / "jobs.sqlite")
    assert store.reserve_path.stat().st_size == RESERVE_BYTES
    job_id = _job(store, small_disk)
    filler = fill_disk(small_disk)
    for i in range(50):  # until the WAL needs a block it does not have
        store.frame_written(job_id, i, f"images/frame_{i:05d}.png", f"{i:064x}", {"pad": "p" * 2000})
        if not store.reserve_path.exists():
            break
    assert not store.reserve_path.exists(), "the disk never filled"
    written = i + 1
    store.stage_end(job_id, "capture", "failed", "disk full writing frame_00050.png")
    # Without a reserve and still full: SQLite's own error, and the store holds what it held.
    fill_disk(small_disk)  # take what the reserve freed
    with pytest.raises(sqlite3.OperationalError, match="database or disk is full"):
        for i in range(written, 50):
            store.frame_written(job_id, i, f"images/frame_{i:05d}.png", f"{i:064x}", {"pad": "p" * 2000})
    # Resuming while the disk is full is refused as a full disk (naming what could not be written).
    with pytest.raises(OSError) as err:
        store.resume(job_id)
    assert disk_full(err.value) == (f"disk full writing {store.reserve_path} (No space left on device); "
                                    f"free some space, then resume the job")
    store.close()
    reopened = JobStore(small_disk / "jobs.sqlite")
    job = reopened.get(job_id)
    assert job.state == "failed" and "disk full" in job.error and job.written >= written
    filler.unlink()
    assert reopened.resume(job_id).state == "queued"
    assert reopened.reserve_path.stat().st_size == RESERVE_BYTES


def test_a_reserve_that_cannot_be_written_for_another_reason_does_not_block_resume(tmp_path):
    (tmp_path / "jobs.sqlite-reserve").mkdir()  # in the way: EISDIR, not a full disk
    store = JobStore(tmp_path / "jobs.sqlite")
    job_id = _job(store, tmp_path)
    store.stage_end(job_id, "capture", "failed", "camera unplugged")
    assert store.resume(job_id).state == "queued"
    assert (tmp_path / "jobs.sqlite-reserve").is_dir()
