"""The poses stage's camera fit and its working files: `[pipeline] poses_intrinsics` (or
train.poses_intrinsics in a request) reaches `arcscan poses refine --intrinsics`, checked at the
config and at the request; COLMAP's database and model live in the job's run folder while the
stage runs and are gone after it however it ends (refused, cancelled), and a folder left by a
killed hostd is cleared when the stage starts again. Real `arcscan poses refine` children."""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import pytest

from hostd.api import ApiError, resolve_training, stages_for
from hostd.cli import main as arcscan
from hostd.config import ConfigError, PipelineConfig, load
from hostd.jobs import JobStore
from hostd.pipeline import StageRunner, poses_workdir, refined_name
from hostd.sequencer import JobControl

pytest.importorskip("pycolmap")

CATALOGUE = {"fast": {"options": {}}}


def _job(tmp_path: Path, scan: Path, training: dict):
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("scan", {"train": training}, scan, [], stages=stages_for(training), run_dir=tmp_path / "run")
    store.stage_start(job.id, "capture")
    store.stage_end(job.id, "capture", "done", result={"frames": 12})
    return store, job


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("work") / "scan"
    assert arcscan(["synth", "--views", "24", "--holdout", "0", "--size", "160x120", "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    return folder


def test_poses_intrinsics_is_checked_at_the_request_and_the_config_and_reaches_the_refine(tmp_path: Path) -> None:
    from hostd.config import POSES_INTRINSICS
    from hostd.poses_refine import INTRINSICS

    assert POSES_INTRINSICS == INTRINSICS  # the config's list is the refine's
    with pytest.raises(ApiError, match="train.poses_intrinsics must be one of focal, principal, principal-from-rig, got 'k1'"):
        resolve_training({"poses": "rig+colmap", "poses_intrinsics": "k1"}, PipelineConfig(), CATALOGUE)
    with pytest.raises(ApiError, match="train.poses_intrinsics needs a poses stage"):
        resolve_training({"poses_intrinsics": "principal"}, PipelineConfig(), CATALOGUE)
    path = tmp_path / "hostd.toml"
    path.write_text('[pipeline]\nposes = "rig+colmap"\nposes_intrinsics = "k1"\n')
    with pytest.raises(ConfigError, match="pipeline.poses_intrinsics 'k1' must be one of focal, principal"):
        load(path, tmp_path)
    path.write_text('[pipeline]\nposes = "rig+colmap"\nposes_intrinsics = "principal"\n')
    defaults = load(path, tmp_path).pipeline
    training = resolve_training({}, defaults, CATALOGUE)
    assert training["poses_intrinsics"] == "principal"
    # The default, principal-from-rig, is in the record (a record without the key is a focal fit's,
    # the default before it); a fit without a stage is left out.
    assert resolve_training({"poses": "rig+colmap"}, PipelineConfig(), CATALOGUE)["poses_intrinsics"] == \
        "principal-from-rig"
    assert "poses_intrinsics" not in resolve_training({"poses": "rig+colmap", "poses_intrinsics": "focal"},
                                                      PipelineConfig(), CATALOGUE)
    assert "poses_intrinsics" not in resolve_training({"poses": "rig"}, defaults, CATALOGUE)
    # COLMAP alone solves the camera its own way: the default fit is not recorded for it (its file
    # is transforms_refined_colmap.json), and one asked for is refused by name.
    colmap = resolve_training({"poses": "colmap"}, PipelineConfig(), CATALOGUE)
    assert "poses_intrinsics" not in colmap and refined_name("colmap", colmap.get("poses_intrinsics", "focal")) \
        == "transforms_refined_colmap.json"
    with pytest.raises(ApiError, match="train.poses_intrinsics needs a poses stage that fits the camera as told "
                                       r"\(train.poses rig\+colmap\), not train.poses 'colmap'"):
        resolve_training({"poses": "colmap", "poses_intrinsics": "principal"}, PipelineConfig(), CATALOGUE)
    store, job = _job(tmp_path, tmp_path / "scan", training)
    cmd = StageRunner(PipelineConfig(threads=1), store, tmp_path / "logs").command(job, "poses")
    assert cmd[cmd.index("--intrinsics") + 1] == "principal"
    assert cmd[cmd.index("--out") + 1] == "transforms_refined_principal.json"  # not the focal fit's file
    assert cmd[cmd.index("--workdir") + 1] == str(tmp_path / "run" / "poses-colmap")
    focal = StageRunner(PipelineConfig(threads=1), store, tmp_path / "logs").command(
        _job(tmp_path / "f", tmp_path / "scan", resolve_training({"poses": "rig+colmap", "poses_intrinsics": "focal"},
                                                                 PipelineConfig(), CATALOGUE))[1],
        "poses")
    assert focal[focal.index("--intrinsics") + 1] == "focal"  # said, since the refine's own default is not
    assert focal[focal.index("--out") + 1] == "transforms_refined.json"


def test_a_killed_stages_working_files_are_cleared_at_its_next_start_and_gone_after_it(
        tmp_path: Path, scan: Path) -> None:
    small = tmp_path / "scan"
    shutil.copytree(scan, small)
    training = resolve_training({"steps": 1, "poses": "rig+colmap"}, PipelineConfig(), CATALOGUE)
    store, job = _job(tmp_path, small, training)
    work = poses_workdir(job)
    (work / "sparse").mkdir(parents=True)
    (work / "database.db").write_bytes(b"left by a hostd killed in the stage")
    runner = StageRunner(PipelineConfig(threads=1), store, tmp_path / "logs")
    seen: list[bool] = []
    original = runner._run_child

    def child(job, stage, control):  # what the child finds when it starts: no stale database
        seen.append((work / "database.db").exists())
        return original(job, stage, control)

    runner._run_child = child
    job = runner.run(job.id, "poses", JobControl())
    assert seen == [False]
    assert job.stage("poses").state in ("done", "skipped")
    assert not work.exists() and (tmp_path / "run").is_dir()


def test_a_cancelled_poses_stage_leaves_no_colmap_folder(tmp_path: Path, scan: Path) -> None:
    copy = tmp_path / "scan"
    shutil.copytree(scan, copy)
    training = resolve_training({"steps": 1, "poses": "rig+colmap"}, PipelineConfig(), CATALOGUE)
    store, job = _job(tmp_path, copy, training)
    work = poses_workdir(job)
    control = JobControl()
    appeared: list[bool] = []

    def cancel_when_colmap_works() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (work / "database.db").exists():
            time.sleep(0.02)
        appeared.append((work / "database.db").exists())
        control.cancel.set()

    watcher = threading.Thread(target=cancel_when_colmap_works)
    watcher.start()
    job = StageRunner(PipelineConfig(threads=1), store, tmp_path / "logs").run(job.id, "poses", control)
    watcher.join(70)
    assert appeared == [True]  # COLMAP was working in the run folder when the cancel came
    assert job.state == "cancelled" and job.stage("poses").error == "cancelled on request", job
    assert not work.exists()
    assert not (copy / "transforms_refined.json").exists()
