"""The poses stage: a job configured with `[pipeline] poses = "rig+colmap"` refines its scan's poses
(arcscan poses refine, a child process) between the capture and the training, keeps the report
in its record and trains on transforms_refined_principal-from-rig.json (the default camera fit). The real `hostd run` with its rig-sim and the
sim camera of the imperfect hobby rig, 30 views at 320x240, two training steps. (A refused
refinement, the stage skipped and the training on the rig's poses: tests/host/test_poses_stage.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hostd.api import validate_message
from hostd.errors import HostdError

from hostd_proc import TEST_PIPELINE, HostdProc, HostdWatch, _toml_value, wait_job

pytest.importorskip("pycolmap")

PIPELINE = {**TEST_PIPELINE, "downscale": 4, "evaluate": False, "export": False, "poses": "rig+colmap"}


def _stage(record: dict, name: str) -> dict:
    return next(s for s in record["stages"] if s["name"] == name)


def _train_command(data: Path, job: str) -> str:
    return (data / "logs" / job / "train.log").read_text().splitlines()[0]


def test_a_poses_stage_refines_the_scan_before_training_and_the_training_uses_its_poses(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    config = data / "hostd.toml"
    config.write_text("[pipeline]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in PIPELINE.items())
                      + '[sim]\ntrue_geometry = "hobby"\n')
    hostd = HostdProc(data, ["--config", str(config), "--time-scale", "50", "--size", "320x240"]).start()
    watch = HostdWatch(hostd.api_address())
    api = hostd.api()
    try:
        # A bad poses method is refused like any other field, nothing queued.
        with pytest.raises(HostdError, match="E_FIELD: train.poses must be one of rig, colmap, rig\\+colmap, got 'sfm'"):
            api.request("start", timeout=90, views=24, holdout=0, poses="sfm")
        with pytest.raises(HostdError, match="E_FIELD: poses needs a training"):
            api.request("start", timeout=30, views=24, holdout=0, poses="colmap", train=False)
        assert api.request("list")["jobs"] == []

        # Three rings of ten views, 15 degrees apart: most of them see enough of the gear to register.
        job = api.request("start", timeout=30, arc=[30, 60, 15], table=[0, 180, 20], holdout=0,
                          train={"steps": 2})["job"]
        record = wait_job(api, job, timeout=180)
        assert record["state"] == "done", json.dumps(record)[-3000:] + hostd.log_tail()
        assert [s["name"] for s in record["stages"]][:3] == ["capture", "poses", "train"]
        poses = _stage(record, "poses")
        assert poses["state"] == "done" and poses["error"] is None
        result = poses["result"]
        assert result["method"] == "rig+colmap" and result["poses"] == "transforms_refined_principal-from-rig.json"
        assert record["request"]["train"]["poses_intrinsics"] == "principal-from-rig"
        assert 15 <= result["registered"] <= result["views"] == 30
        # The report's last priors and the principal point's move (or why not), in a valid record.
        assert isinstance(result["rig_prior"]["used"], bool) and isinstance(result["principal_from_rig"]["used"], bool)
        assert result["rig_prior"]["used"] or result["rig_prior"]["why"]
        assert result["principal_from_rig"]["used"] or result["principal_from_rig"]["why"]
        validate_message(f"job/{job}", record)
        truth = result["truth_registered"]  # the sim's true poses: refined is nearer
        assert truth["after"]["aligned_rotation_deg"] < truth["before"]["aligned_rotation_deg"]
        scan = Path(record["scan_dir"])
        assert (scan / "transforms_refined_principal-from-rig.json").is_file()
        assert f"--data {scan / 'transforms_refined_principal-from-rig.json'} " in _train_command(data, job)

        ended = [b["state"] for n, b in watch.messages if n == "progress" and b["stage"] == "poses"]
        assert ended[0] == "running" and ended[-1] == "done"
        # Only the bad request, which the start schema refuses as hostd does.
        assert [v.split(": ")[:3] for v in watch.violations] == [
            ["arcscan/v1/hostd/cmd", "E_MESSAGE", "hostd-cmd-start"]], watch.violations
    finally:
        api.close()
        watch.close()
        hostd.stop()
