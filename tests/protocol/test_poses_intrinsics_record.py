"""A job whose poses stage fits the camera's principal point is recorded with its resolved
training's `poses_intrinsics`, and that record (and the train request that asks for it) is valid
against protocol/schemas: the schema once knew the key only in the request, so such a job
published a record that failed its own schema."""

from __future__ import annotations

from pathlib import Path

import pytest

from hostd.api import resolve_training, stages_for, validate_message
from hostd.config import POSES_INTRINSICS, PipelineConfig
from hostd.jobs import JobStore
from hostd.protocol import ProtocolError

PRESETS = {"fast": {"options": {}}}


@pytest.mark.parametrize("fit", POSES_INTRINSICS)
def test_a_job_record_with_each_poses_intrinsics_is_valid(tmp_path: Path, fit: str) -> None:
    training = resolve_training({"steps": 1, "poses": "rig+colmap", "poses_intrinsics": fit},
                                PipelineConfig(), PRESETS)
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("scan", {"train": training}, tmp_path / "scan", [], stages=stages_for(training),
                       run_dir=tmp_path / "run")
    record = job.to_dict()
    assert record["request"]["train"].get("poses_intrinsics", "focal") == fit
    validate_message(f"job/{job.id}", record)
    validate_message("cmd", {"id": "r1", "op": "train", "scan": job.id, "poses": "rig+colmap",
                             "poses_intrinsics": fit})


def test_an_unknown_poses_intrinsics_in_a_record_is_refused_by_name(tmp_path: Path) -> None:
    training = resolve_training({"steps": 1, "poses": "rig+colmap", "poses_intrinsics": "principal"},
                                PipelineConfig(), PRESETS)
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("scan", {"train": training}, tmp_path / "scan", [], stages=stages_for(training),
                       run_dir=tmp_path / "run")
    record = job.to_dict()
    record["request"]["train"]["poses_intrinsics"] = "everything"
    with pytest.raises(ProtocolError, match="poses_intrinsics"):
        validate_message(f"job/{job.id}", record)
