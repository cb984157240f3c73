"""A job is the whole way from the turntable to a previewable model and a mesh: the real `hostd
run` with its embedded broker, rig-sim and sim camera, and real (tiny) radiance children: 80x60
images, tens of steps, one thread, a small Raymarcher fit, a 64-point mesh grid. Every hostd message seen is checked against
protocol/schemas."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from hostd.api import STAGES
from hostd.errors import HostdError

from hostd_proc import (TEST_PIPELINE, HostdProc, HostdWatch, alive, radiance_children,
                        wait_job)

ARCSCAN = str(Path(sys.executable).parent / "arcscan")
SCAN = ["--time-scale", "50", "--size", "160x120"]
# 160x120 captures trained at 80x60; a job asked for a mesh gets a coarse one, at a threshold
# that 30 steps reach (their field's density peaks at a few per metre, the default is 150).
PIPELINE = {**TEST_PIPELINE, "downscale": 2, "mesh_resolution": 64, "mesh_threshold": 1.0}
TRAIN_ONLY = {**PIPELINE, "evaluate": False, "export": False}


def _wait(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout}s")


# A training request's first answer waits for hostd's model list (`radiance models`, a torch
# import in a child it starts with): 3-10 s on loaded cores, past the request's default 10 s.
START_TIMEOUT = 90


def _checkpoint_step(run: Path) -> int:
    try:
        return int(json.loads((run / "checkpoint.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        return 0


def _stage(record: dict, name: str) -> dict:
    return next(s for s in record["stages"] if s["name"] == name)


def test_one_start_request_captures_trains_evaluates_exports_and_meshes(tmp_path):
    import onnxruntime as ort

    data = tmp_path / "data"
    hostd = HostdProc(data, SCAN, pipeline=PIPELINE).start()
    watch = HostdWatch(hostd.api_address())
    try:
        # Bad mesh settings are refused at the request, nothing queued.
        api = hostd.api()
        try:
            for mesh, words in (({"format": "obj"}, "train.mesh.format 'obj' is not a mesh format; one of stl, ply, glb"),
                                ({"resolution": 4}, "train.mesh.resolution must be 8-1024 grid points, got 4")):
                with pytest.raises(HostdError, match="E_FIELD: " + words):
                    api.request("start", timeout=90, views=4, mesh=mesh)
            assert api.request("list")["jobs"] == []
        finally:
            api.close()
        out = subprocess.run([ARCSCAN, "scan", "start", "--views", "10", "--holdout", "2", "--steps", "30",
                              "--mesh", "--wait", "--data-dir", str(data)], capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stdout + out.stderr[-3000:] + hostd.log_tail()
        job_id = out.stdout.split()[1].rstrip(":")
        for stage in STAGES:
            assert f"{stage} {job_id}" in out.stderr, stage  # one progress bar per stage
        assert "psnr" in out.stderr  # the training bar shows it
        api = hostd.api()
        try:
            record = api.request("status", job=job_id)["job"]
        finally:
            api.close()
        assert [s["state"] for s in record["stages"]] == ["done"] * 5
        assert record["state"] == "done" and record["done"] == 12
        assert _stage(record, "train")["result"]["step"] == 30
        assert 0 < record["psnr"] < 60 and 0 < record["ssim"] <= 1
        run = Path(record["run_dir"])
        assert run == data / "runs" / job_id and (run / "eval.json").is_file()
        assert set(record["onnx"]) == {"volume", "raymarcher", "avr"}
        rays = {"origins": np.tile(np.float32([[0, 0, 0.6]]), (4, 1)),
                "directions": np.tile(np.float32([[0, 0, -1]]), (4, 1))}
        for name, path in record["onnx"].items():
            assert Path(path).parent == run / "onnx"
            session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
            rgb = session.run(["rgb"], rays)[0]
            assert rgb.shape == (4, 3) and np.isfinite(rgb).all(), name

        # The mesh: RUN/mesh/part.stl ([pipeline] mesh_format), in millimetres, what the record says.
        mesh = record["mesh"]
        assert mesh["path"] == str(run / "mesh" / "part.stl") and (mesh["format"], mesh["unit"]) == ("stl", "mm")
        assert _stage(record, "mesh")["result"]["resolution"] == 64
        stl = trimesh.load(mesh["path"])
        assert len(stl.faces) == mesh["faces"] > 0 and stl.is_watertight == mesh["watertight"]
        assert (stl.extents < 200).all()  # mm: the gear is tens of millimetres across, not 0.05
        ended = [b for n, b in watch.messages if n == "progress" and b["stage"] == "mesh" and b["state"] == "done"]
        assert [(b["faces"], b["watertight"]) for b in ended] == [(mesh["faces"], mesh["watertight"])]

        show = subprocess.run([ARCSCAN, "job", "show", job_id, "--data-dir", str(data)],
                              capture_output=True, text=True, timeout=60)
        assert show.returncode == 0, show.stderr
        for words in ("capture   done", "train     done", "evaluate  done", "export    done", "mesh      done",
                      f"{mesh['faces']} faces", "held-out PSNR", str(run / "onnx" / "avr.onnx"), mesh["path"]):
            assert words in show.stdout, (words, show.stdout)
        copy = tmp_path / "part.stl"
        fetched = subprocess.run([ARCSCAN, "job", "mesh", job_id, "--out", str(copy), "--data-dir", str(data)],
                                 capture_output=True, text=True, timeout=60)
        assert fetched.returncode == 0 and copy.read_bytes() == Path(mesh["path"]).read_bytes(), fetched.stderr
        wrong = subprocess.run([ARCSCAN, "job", "mesh", job_id, "--out", str(tmp_path / "part.ply"),
                                "--data-dir", str(data)], capture_output=True, text=True, timeout=60)
        assert wrong.returncode != 0 and "the job's mesh is stl" in wrong.stderr, wrong.stderr
        sheet = tmp_path / "sheet.png"
        preview = subprocess.run([ARCSCAN, "preview", job_id, "--orbit", "2", "--size", "40x30", "--out", str(sheet),
                                  "--threads", "1", "--data-dir", str(data)], capture_output=True, text=True, timeout=120)
        assert preview.returncode == 0 and sheet.stat().st_size > 0, preview.stderr  # a job id, not a folder
        progress = [b for n, b in watch.messages if n == "progress" and b["stage"] == "train"]
        assert any("psnr" in b and "eta_s" in b for b in progress)
        assert {b["stage"] for n, b in watch.messages if n == "progress"} == set(STAGES)
        # Only the two bad mesh requests, which the start schema refuses as hostd does.
        assert [v.split(": ")[:3] for v in watch.violations] == [
            ["arcscan/v1/hostd/cmd", "E_MESSAGE", "hostd-cmd-start"]] * 2, watch.violations
    finally:
        watch.close()
        hostd.stop()


def test_pause_and_kill_9_during_training_resume_from_its_checkpoint_to_the_same_step_count(tmp_path):
    # Enough steps that the kill lands before the end (it comes with the first checkpoints after
    # the resume, a second or two of training: step 9 at load 12), few enough that the rest of
    # the run after the restart is short (200 steps took 15 s more at load 12).
    steps = 120
    data = tmp_path / "data"
    hostd = HostdProc(data, SCAN, pipeline=TRAIN_ONLY).start()
    api = hostd.api()
    try:
        ack = api.request("start", timeout=START_TIMEOUT, views=8, holdout=1, train={"steps": steps})
        job, run = ack["job"], Path(ack["run_dir"])
        _wait(lambda: _checkpoint_step(run) >= 3, 180, "a training checkpoint")

        # pause: the training writes a checkpoint and stops; resume goes on from it
        assert api.request("pause", job=job)["state"] == "pausing"
        paused = wait_job(api, job, ("paused",), timeout=60)
        assert _stage(paused, "train")["state"] == "pending"
        assert radiance_children(hostd.proc.pid) == []
        stopped_at = _checkpoint_step(run)
        api.request("resume", job=job)
        resumed = _wait(lambda: _stage(api.request("status", job=job)["job"], "train")["result"]
                        .get("resumed_from") == stopped_at and radiance_children(hostd.proc.pid),
                        120, "the training resuming after the pause")

        # kill -9 of hostd: its training child dies with it; the next start resumes it
        _wait(lambda: _checkpoint_step(run) >= stopped_at + 3, 120, "a checkpoint after the resume")
        (trainer,) = resumed
        api.close()
        hostd.kill9()
        _wait(lambda: not alive(trainer), 10, "the training child ending with hostd")
        killed_at = _checkpoint_step(run)
        assert stopped_at < killed_at < steps
        hostd.start()
        api = hostd.api()
        done = wait_job(api, job, ("done", "failed"), timeout=300)
        train = _stage(done, "train")
        assert done["state"] == "done" and train["state"] == "done", done
        assert train["result"]["resumed_from"] >= killed_at  # from the checkpoint, not step 0
        assert train["result"]["step"] == steps  # the step count of an uninterrupted run
        logged = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
        assert logged == sorted(set(logged)) and logged[-1] == steps  # no step twice
        assert [s["state"] for s in done["stages"]] == ["done", "done", "skipped", "skipped"]
    finally:
        api.close()
        hostd.stop()


def test_kill_9_during_export_restarts_the_export_and_keeps_the_training(tmp_path):
    """The export is not resumable: after kill -9 of hostd mid-export, the next start runs the
    export stage again, from the trained run that is already on disk (the training is not run
    again), and the job ends with three ONNX files onnxruntime opens."""
    import onnxruntime as ort

    steps = 10  # the export needs a trained run, not a good one
    data = tmp_path / "data"
    pipeline = {**PIPELINE, "evaluate": False, "mesh": False}
    hostd = HostdProc(data, SCAN, pipeline=pipeline).start()
    api = hostd.api()
    try:
        ack = api.request("start", timeout=START_TIMEOUT, views=8, holdout=1, train={"steps": steps})
        job, run = ack["job"], Path(ack["run_dir"])

        def exporting():
            record = api.request("status", job=job)["job"]
            if record["state"] in ("done", "failed"):
                raise AssertionError(f"the job ended before its export could be interrupted: {record}")
            children = [c for c in radiance_children(hostd.proc.pid)
                        if b"export" in Path(f"/proc/{c}/cmdline").read_bytes().split(b"\0")]
            return children if _stage(record, "export")["state"] == "running" else None

        (exporter,) = _wait(exporting, 400, "the export stage running in a child")
        trained = (run / "checkpoint.pt").stat().st_mtime_ns
        api.close()
        hostd.kill9()
        _wait(lambda: not alive(exporter), 10, "the export child ending with hostd")
        hostd.start()
        api = hostd.api()
        done = wait_job(api, job, ("done", "failed"), timeout=400)
        assert done["state"] == "done", done
        assert [s["state"] for s in done["stages"]] == ["done", "done", "skipped", "done"]
        assert _stage(done, "train")["result"]["step"] == steps
        assert (run / "checkpoint.pt").stat().st_mtime_ns == trained  # the training did not run again
        assert set(done["onnx"]) == {"volume", "raymarcher", "avr"}
        for name, path in done["onnx"].items():
            session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
            assert [o.name for o in session.get_outputs()][:2] == ["rgb", "depth"], name
    finally:
        api.close()
        hostd.stop()


def test_second_capture_overlaps_the_first_training_cancel_ends_it_and_a_failed_stage_says_why(tmp_path):
    data = tmp_path / "data"
    hostd = HostdProc(data, SCAN, pipeline=TRAIN_ONLY).start()
    watch = HostdWatch(hostd.api_address())
    api = hostd.api()
    try:
        first = api.request("start", timeout=START_TIMEOUT, views=6, holdout=1, train={"steps": 100000})["job"]
        watch.wait_for(lambda n, b: n == "progress" and b.get("job") == first and b["stage"] == "train"
                       and b.get("done", 0) > 0, timeout=180)
        # Long enough (31 views, about 3 s) for an e-stop to land in the middle.
        second = api.request("start", views=30, holdout=1, train=False)["job"]
        watch.wait_for(lambda n, b: n == "progress" and b.get("job") == second and b.get("done", 0) >= 2,
                       timeout=60)
        # An e-stop stops the capture (its frames kept), never the training beside it.
        rig_cmd = "arcscan/v1/sim/cmd"
        watch.client.publish(rig_cmd, json.dumps({"id": "t-estop", "op": "estop"}), qos=1)
        stopped = wait_job(api, second, ("stopped",), timeout=60)
        assert 2 <= stopped["done"] < stopped["total"]
        assert _stage(api.request("status", job=first)["job"], "train")["state"] == "running"
        watch.client.publish(rig_cmd, json.dumps({"id": "t-reset", "op": "reset"}), qos=1)
        _wait(lambda: (api.request("status")["rig"]["state"] or {}).get("mode") not in (None, "estop"),
              30, "the rig leaving e-stop")
        api.request("resume", job=second)
        scanned = wait_job(api, second, ("done",), timeout=120)
        training = api.request("status", job=first)["job"]
        # The rig captured job 2 while job 1 trained: job 2 did not wait for the CPU.
        assert _stage(training, "train")["state"] == "running" and training["state"] == "running"
        assert _stage(scanned, "capture")["started"] >= _stage(training, "capture")["ended"]
        assert _stage(scanned, "capture")["ended"] > _stage(training, "train")["started"]

        assert api.request("status")["busy"] == {first: "train"}
        (trainer,) = radiance_children(hostd.proc.pid)
        t0 = time.monotonic()
        assert api.request("cancel", job=first)["state"] == "cancelling"
        _wait(lambda: not alive(trainer), 5, "the training child ending")
        assert time.monotonic() - t0 < 2.0
        cancelled = wait_job(api, first, ("cancelled",), timeout=30)
        assert _stage(cancelled, "train") | {"started": 0, "ended": 0, "result": {}} == {
            "name": "train", "state": "failed", "started": 0, "ended": 0, "result": {},
            "error": "cancelled on request"}
        assert _stage(cancelled, "capture")["state"] == "done"

        # A stage that fails keeps what came before and names the child's last log line.
        scan_dir = Path(scanned["scan_dir"])
        (scan_dir / "transforms.json").write_text("{broken")
        retrain = api.request("train", scan=second, steps=5, evaluate=False, export=False)
        failed = wait_job(api, retrain["job"], ("failed",), timeout=120)
        error = _stage(failed, "train")["error"]
        assert error.startswith("radiance train: error:") and "transforms.json" in error, error
        assert failed["error"] == f"train: {error}"
        assert len(list((scan_dir / "images").iterdir())) == 31  # the scan is untouched
        assert watch.violations == []
    finally:
        api.close()
        watch.close()
        hostd.stop()
