"""Where a standalone `arcscan poses refine SCAN` (no --workdir) keeps COLMAP's files: in
SCAN/.poses_work, never in /tmp, so a refine killed with -9 leaves its work beside the scan, and
the next refine of the scan clears it; a second refine of the same scan at once is refused."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hostd.cli import main as arcscan
from hostd.poses_refine import WORK, RefineBounds, RefineError, refine

pytest.importorskip("pycolmap")

ARCSCAN = str(Path(sys.executable).parent / "arcscan")


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("work") / "scan"
    # 36 views at 240x180 of the perfect rig: 16 register, enough for --min-registered 0.3.
    assert arcscan(["synth", "--views", "36", "--holdout", "0", "--size", "240x180", "--out", str(folder)]) == 0
    return folder


def _env(tmp: Path) -> dict[str, str]:
    tmp.mkdir(exist_ok=True)
    return {**os.environ, "TMPDIR": str(tmp)}


def test_a_refine_killed_mid_way_leaves_its_work_in_the_scan_and_the_next_clears_it(scan, tmp_path):
    tmp = tmp_path / "tmp"
    proc = subprocess.Popen([ARCSCAN, "poses", "refine", str(scan), "--out", "killed.json"], env=_env(tmp),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (scan / WORK / "database.db").exists():
            assert proc.poll() is None, "the refine ended before it made its database"
            assert time.monotonic() < deadline, "no database within 60 s"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert (scan / WORK).is_dir() and list(tmp.iterdir()) == []
    (scan / WORK / "stale.txt").write_text("left by the killed run")
    done = subprocess.run([ARCSCAN, "poses", "refine", str(scan), "--out", "again.json", "--min-registered", "0.3"],
                          env=_env(tmp), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (scan / "again.json").is_file() and not (scan / "killed.json").exists()
    assert not (scan / WORK).exists() and list(tmp.iterdir()) == []


def test_a_refused_refine_removes_its_work_too(scan, tmp_path):
    bare = tmp_path / "bare"  # refused inside the work folder, before COLMAP: no alpha for masks "alpha"
    shutil.copytree(scan, bare, ignore=shutil.ignore_patterns("masks"))
    doc = json.loads((bare / "transforms.json").read_text())
    for frame in doc["frames"]:
        del frame["arcscan"]["alpha_path"], frame["arcscan"]["alpha_sha256"]
    (bare / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(RefineError, match="masks 'alpha' needs an alpha image for every frame"):
        refine(bare, masks="alpha")
    assert not (bare / WORK).exists()


def test_a_second_refine_of_a_scan_at_once_is_refused(scan):
    (scan / WORK).mkdir()
    fd = os.open(scan / WORK, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # as a refine working in it holds it
        with pytest.raises(RefineError, match="another poses refine of this scan is working in it"):
            refine(scan)
        assert (scan / WORK).is_dir()  # the other's work is left alone
    finally:
        os.close(fd)
        os.rmdir(scan / WORK)
