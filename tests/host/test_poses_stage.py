"""The pipeline's poses stage without hostd around it: a refused refinement (a real `arcscan poses
refine` child on a 12-view scan too small to register) skips the stage with the reason and the
training reads the rig's poses; an earlier refinement with the job's method is used again, not
replaced; a bad method is refused in the request and in the config."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from hostd.api import ApiError, resolve_training, stages_for
from hostd.cli import main as arcscan
from hostd.commands.job import _figures, print_job
from hostd.config import ConfigError, PipelineConfig, load
from hostd.jobs import JobStore
from hostd.pipeline import StageRunner, training_data
from hostd.sequencer import JobControl

pytest.importorskip("pycolmap")

CATALOGUE = {"fast": {"options": {}}}


def _job(tmp_path: Path, scan: Path, poses: str = "rig+colmap"):
    store = JobStore(tmp_path / "jobs.sqlite")
    training = resolve_training({"steps": 1, "poses": poses, "poses_intrinsics": "focal"}, PipelineConfig(), CATALOGUE)
    job = store.create("scan", {"train": training}, scan, [], stages=stages_for(training), run_dir=tmp_path / "run")
    store.stage_start(job.id, "capture")
    store.stage_end(job.id, "capture", "done", result={"frames": 12})
    return store, job


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("stage") / "scan"
    assert arcscan(["synth", "--views", "12", "--holdout", "0", "--size", "160x120", "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    return folder


def test_a_refused_refinement_skips_the_stage_with_its_reason_and_training_reads_the_rig_poses(
        tmp_path: Path, small_scan: Path, capsys: pytest.CaptureFixture) -> None:
    scan = tmp_path / "scan"
    shutil.copytree(small_scan, scan)
    store, job = _job(tmp_path, scan)
    assert [s.name for s in job.stages] == ["capture", "poses", "train", "evaluate", "export"]
    runner = StageRunner(PipelineConfig(threads=1), store, tmp_path / "logs")
    job = runner.run(job.id, "poses", JobControl())
    stage = job.stage("poses")
    assert stage.state == "skipped", stage
    assert "views registered" in stage.error and "kinematic poses kept" in stage.error
    assert stage.result["poses"] == "transforms.json"
    assert job.state == "queued" and job.next_stage().name == "train" and job.error is None
    assert training_data(job) == scan
    assert runner.command(job, "train")[4:6] == ["--data", str(scan)]
    assert sorted(p.name for p in scan.glob("*.json")) == ["transforms.json", "transforms_true.json"]
    assert (tmp_path / "logs" / job.id / "poses.log").read_text().startswith("$ ")
    print_job(job.to_dict())  # what `arcscan job show` prints of it
    line = next(line for line in capsys.readouterr().out.splitlines() if line.strip().startswith("poses"))
    assert "skipped" in line and "kinematic poses kept" in line


def test_an_earlier_refinement_with_the_jobs_method_is_used_again_not_replaced(tmp_path: Path,
                                                                              small_scan: Path) -> None:
    scan = tmp_path / "scan"
    shutil.copytree(small_scan, scan)
    doc = json.loads((scan / "transforms.json").read_text())
    doc["arcscan"]["refine"] = {"method": "rig+colmap", "views": 12, "registered": 12, "reprojection_px": 0.3}
    refined = scan / "transforms_refined.json"
    refined.write_text(json.dumps(doc))
    before = refined.read_bytes()
    store, job = _job(tmp_path, scan)
    runner = StageRunner(PipelineConfig(threads=1), store, tmp_path / "logs")
    job = runner.run(job.id, "poses", JobControl())
    stage = job.stage("poses")
    assert stage.state == "done" and stage.result["reused"] is True
    assert (stage.result["registered"], stage.result["poses"]) == (12, "transforms_refined.json")
    assert runner.command(job, "train")[4:6] == ["--data", str(refined)]
    assert refined.read_bytes() == before and not (tmp_path / "logs" / job.id).exists()  # no child ran
    assert _figures("poses", stage.result) == "12 of 12 views registered, trains on transforms_refined.json (reused)"
    # Another method is another file: colmap's would be transforms_refined_colmap.json.
    command = runner.command(_job(tmp_path / "b", scan, "colmap")[1], "poses")
    assert command[command.index("--out") + 1] == "transforms_refined_colmap.json"


def test_a_bad_poses_method_is_refused_in_the_request_and_in_the_config(tmp_path: Path) -> None:
    with pytest.raises(ApiError, match="train.poses must be one of rig, colmap, rig\\+colmap, got 'sfm'"):
        resolve_training({"poses": "sfm"}, PipelineConfig(), CATALOGUE)
    rig = resolve_training({"poses": "rig"}, PipelineConfig(), CATALOGUE)
    assert "poses" not in rig and "poses" not in stages_for(rig)  # the kinematic poses: no stage
    assert resolve_training({}, PipelineConfig(poses="colmap"), CATALOGUE)["poses"] == "colmap"
    path = tmp_path / "hostd.toml"
    path.write_text('[pipeline]\nposes = "sfm"\n')
    with pytest.raises(ConfigError, match="pipeline.poses 'sfm' must be one of rig, colmap, rig\\+colmap"):
        load(path, tmp_path)
