"""Which masks the pipeline's poses stage used, and the background model's summary, in the job
record: the stage's result carries `masks` and `mask_model` from the refinement's report, and the
record is valid against protocol/schemas/hostd-job.json (a wrong value is not)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from hostd.api import resolve_training, stages_for, validate_message
from hostd.cli import main as arcscan
from hostd.config import PipelineConfig
from hostd.dataset import load_dataset
from hostd.jobs import JobStore
from hostd.pipeline import StageRunner, poses_summary
from hostd.poses_refine import _write_masks
from hostd.protocol import ProtocolError
from hostd.sequencer import JobControl

pytest.importorskip("pycolmap")


@pytest.fixture(scope="module")
def bare_scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 24-view synth scan with its alpha images dropped (a USB camera's)."""
    folder = tmp_path_factory.mktemp("record") / "scan"
    assert arcscan(["synth", "--views", "24", "--holdout", "0", "--size", "160x120", "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    doc = json.loads((folder / "transforms.json").read_text())
    for frame in doc["frames"]:
        frame["arcscan"].pop("alpha_path", None)
        frame["arcscan"].pop("alpha_sha256", None)
    (folder / "transforms.json").write_text(json.dumps(doc))
    return folder


def _refined(scan: Path, info: dict) -> Path:
    """transforms_refined.json as `poses refine` writes it, its report carrying `info` (what
    _write_masks said of the masks it made)."""
    doc = json.loads((scan / "transforms.json").read_text())
    doc["arcscan"]["refine"] = {"method": "rig+colmap", "views": 24, "registered": 24, "reprojection_px": 0.31,
                                **info}
    path = scan / "transforms_refined.json"
    path.write_text(json.dumps(doc))
    return path


def test_the_poses_stage_records_which_masks_and_the_models_summary_and_the_record_is_valid(
        tmp_path: Path, bare_scan: Path) -> None:
    scan = tmp_path / "scan"
    shutil.copytree(bare_scan, scan)
    info = _write_masks(load_dataset(scan), tmp_path / "masks", "auto")[1]  # the real model's words
    assert info["masks"] == "background" and info["mask_model"]["rings"] >= 2
    _refined(scan, info)
    job = _poses_stage_of_a_captured_job(tmp_path, scan)
    result = job.stage("poses").result
    assert result["masks"] == "background"
    assert result["mask_model"] == info["mask_model"]
    assert set(result["mask_model"]) == {"from", "rings", "views_without_model", "object_share_median"}
    record = job.to_dict()
    validate_message(f"job/{job.id}", record)  # the schema knows both keys
    for key, bad in (("masks", "sometimes"), ("mask_model", 3)):
        broken = json.loads(json.dumps(record))
        next(s for s in broken["stages"] if s["name"] == "poses")["result"][key] = bad
        with pytest.raises(ProtocolError, match=key):
            validate_message(f"job/{job.id}", broken)


def test_alpha_and_a_fallback_to_none_are_recorded_as_the_report_says() -> None:
    base = {"method": "rig+colmap", "views": 8, "registered": 8, "written": "/s/transforms_refined.json"}
    assert poses_summary({**base, "masks": "alpha"})["masks"] == "alpha"
    fallback = poses_summary({**base, "masks": "none", "mask_model": "no alpha images and no arc ring of 3 views"})
    assert (fallback["masks"], fallback["mask_model"]) == ("none", "no alpha images and no arc ring of 3 views")
    assert "masks" not in poses_summary(base)  # an older report without the key keeps the record as it was


def test_the_poses_stage_records_the_rig_prior_and_the_principal_points_move_or_why_not(
        tmp_path: Path, bare_scan: Path) -> None:
    """The stage's result carries the report's `rig_prior` block (the fitted rig's sigma and fit, or
    why it was refused) and `principal_from_rig` (the turn moved, or why not), and the record with
    either is valid; a wrong shape is not."""
    scan = tmp_path / "scan"
    shutil.copytree(bare_scan, scan)
    fitted = {"used": True, "sigma_mm": 0.405, "fit_residual": {"centre_mm_median": 0.405, "rotation_deg_median": 0.045},
              "model_to_adjusted_mm": {"median": 0.405, "p90": 1.2, "max": 6.8}}
    refused = {"used": False, "why": "the rig's model fits the refined poses with 2.38 mm (bound 1.0 mm) ...",
               "turn_deg": [-0.16, 0.82, -0.04], "turn_sigma_deg": [0.06, 0.06, 0.06],
               "rig_residual": {"centre_mm_median": 2.38, "rotation_deg_median": 0.50},
               "bound": {"centre_mm_median": 1.0, "rotation_deg_median": 0.1}}
    _refined(scan, {"masks": "alpha", "rig_prior": fitted, "principal_from_rig": refused})
    job = _poses_stage_of_a_captured_job(tmp_path, scan)
    result = job.stage("poses").result
    assert result["rig_prior"] == fitted and result["principal_from_rig"] == refused
    record = job.to_dict()
    validate_message(f"job/{job.id}", record)
    for key, value in (("rig_prior", {"used": False, "why": "rig_prior 'kinematic': the configured rig's centres only"}),
                       ("principal_from_rig", {"used": True, "turn_deg": [-0.19, 0.28, 0.0],
                                               "turn_sigma_deg": [0.002, 0.002, 0.002],
                                               "rig_residual": {"centre_mm_median": 0.06, "rotation_deg_median": 0.02},
                                               "bound": {"centre_mm_median": 1.0, "rotation_deg_median": 0.1},
                                               "principal_before": {"cx": 320.0, "cy": 240.0}})):
        other = json.loads(json.dumps(record))
        next(s for s in other["stages"] if s["name"] == "poses")["result"][key] = value
        validate_message(f"job/{job.id}", other)
    for key, bad in (("rig_prior", {"sigma_mm": 0.4}), ("rig_prior", {"used": "yes"}),
                     ("principal_from_rig", {"used": True, "turn_deg": [0.1, 0.2]}), ("principal_from_rig", 3)):
        broken = json.loads(json.dumps(record))
        next(s for s in broken["stages"] if s["name"] == "poses")["result"][key] = bad
        with pytest.raises(ProtocolError, match=key):
            validate_message(f"job/{job.id}", broken)
    base = {"method": "rig+colmap", "views": 8, "registered": 8, "written": "/s/transforms_refined.json"}
    assert "rig_prior" not in poses_summary(base)  # a report from before the fitted rig keeps its record


def _poses_stage_of_a_captured_job(tmp_path: Path, scan: Path):
    """A rig+colmap job whose capture is done, its poses stage run (on the scan's refinement)."""
    store = JobStore(tmp_path / "jobs.sqlite")
    training = resolve_training({"steps": 1, "poses": "rig+colmap", "poses_intrinsics": "focal"}, PipelineConfig(),
                                {"fast": {"options": {}}})
    job = store.create("scan", {"train": training}, scan, [], stages=stages_for(training), run_dir=tmp_path / "run")
    store.stage_start(job.id, "capture")
    store.stage_end(job.id, "capture", "done", result={"frames": 24})
    return StageRunner(PipelineConfig(threads=1), store, tmp_path / "logs").run(job.id, "poses", JobControl())
