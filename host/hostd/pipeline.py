"""The CPU stages of a job (poses, train, evaluate, export, mesh), each a child process: `python -m
radiance`, and for poses `arcscan poses refine` (python -m hostd.cli).

hostd never imports radiance: it starts the child, reads its JSON lines (progress, result) and
keeps its log, republishes progress, and records how the stage ended in the job store. Pause
and shutdown stop a training at a checkpoint (SIGTERM; `--resume` goes on from it), cancel
kills the child at once; a failed child's last log line is the stage's error. A poses stage that
cannot refine (refused, or failed) is skipped with that reason: the training goes on with the
rig's kinematic poses, which are what a scan without the stage trains on anyway.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from hostd.config import PipelineConfig
from hostd.errors import HostdError
from hostd.jobs import Job, JobStore
from hostd.process import die_with_parent
from hostd.sequencer import JobControl

log = logging.getLogger(__name__)

CPU_STAGES = ("poses", "train", "evaluate", "export", "mesh")
EXIT_STOPPED = 75  # `radiance train` stopped by SIGTERM after its checkpoint
_STOP_GRACE_S = 30.0  # a training asked to stop gets this long to write its checkpoint
_TAIL_LINES = 20


class ModelCatalogue:
    """radiance's models and their options (`python -m radiance models --json`), asked once in
    the background at start, so a request's model and `set` keys are checked before queueing."""

    def __init__(self, python: str) -> None:
        self.python = python
        self._done = threading.Event()
        self._models: dict[str, Any] | None = None
        self._error: str | None = None

    def start(self) -> "ModelCatalogue":
        threading.Thread(target=self._load, name="models", daemon=True).start()
        return self

    def _load(self) -> None:
        try:
            out = subprocess.run([self.python, "-m", "radiance", "models", "--json"],
                                 capture_output=True, text=True, timeout=300)
            if out.returncode != 0:
                tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
                self._error = f"`radiance models` exited {out.returncode}: {tail}"
            else:
                self._models = json.loads(out.stdout.strip().splitlines()[-1])
        except (OSError, subprocess.TimeoutExpired, ValueError, IndexError) as exc:
            self._error = f"`radiance models` failed: {exc}"
        if self._error:
            log.error("cannot list radiance's models: %s", self._error)
        self._done.set()

    def get(self, timeout: float = 60.0) -> dict[str, Any]:
        if not self._done.wait(timeout):
            raise HostdError("radiance's model list is not ready yet; try again in a moment")
        if self._models is None:
            raise HostdError(f"radiance is not usable: {self._error}")
        return self._models


class StageFailed(HostdError):
    pass


class StageRunner:
    """Runs one CPU stage of a job as a child process and records its end in the store."""

    def __init__(self, cfg: PipelineConfig, store: JobStore, logs_dir: Path,
                 progress: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.cfg, self.store, self.logs_dir = cfg, store, Path(logs_dir)
        self.progress = progress or (lambda info: None)
        self.python = cfg.python or sys.executable

    # ------------------------------------------------------------ commands

    def threads(self) -> int:
        return self.cfg.threads or os.cpu_count() or 1

    def command(self, job: Job, stage: str) -> list[str]:
        training = job.request.get("train") or {}
        run = str(job.run_dir)
        py = [self.python, "-m", "radiance"]
        threads = ["--threads", str(self.threads())]
        if stage == "poses":
            fit = training.get("poses_intrinsics", "focal")
            return [self.python, "-m", "hostd.cli", "poses", "refine", str(job.scan_dir),
                    "--method", training["poses"], "--out", refined_name(training["poses"], fit), "--json",
                    "--workdir", str(poses_workdir(job)), "--intrinsics", fit,
                    *threads]
        if stage == "train":
            budget = (["--steps", str(training["steps"])] if "steps" in training
                      else ["--minutes", f"{training['minutes']:g}"])
            options = [a for k, v in training.get("set", {}).items()
                       for a in ("--set", f"{k}={json.dumps(v)}")]
            # Always --resume: a run folder with a checkpoint goes on from it (after a kill or a
            # pause), an empty one starts at step 0.
            return [*py, "train", "--data", str(training_data(job)), "--out", run, "--resume",
                    "--model", training["model"], *budget, "--downscale", str(training["downscale"]),
                    "--progress", "json", "--checkpoint-every", f"{self.cfg.checkpoint_every:g}",
                    *threads, *options]
        if stage == "evaluate":
            views = ["--max-views", str(self.cfg.eval_views)] if self.cfg.eval_views else []
            return [*py, "eval", run, "--json", *views, *threads]
        if stage == "export":
            return [*py, "export", run, "--json", *threads, *self.cfg.export_args]
        if stage == "mesh":
            mesh = training.get("mesh") or {}
            threshold = mesh.get("threshold") or self.cfg.mesh_threshold
            return [*py, "mesh", run, "--out", str(mesh_path(job)),
                    "--resolution", str(mesh.get("resolution", self.cfg.mesh_resolution)),
                    *(["--threshold", f"{threshold:g}"] if threshold else []), "--json", *threads]
        raise HostdError(f"{stage} is not a CPU stage")

    # ------------------------------------------------------------ running

    def _report(self, job: Job, stage: str, **extra: Any) -> None:
        info = {"job": job.id, "stage": stage, "phase": stage, "state": "running", **extra}
        try:
            self.progress(info)
        except Exception:
            log.exception("progress report failed")

    def run(self, job_id: str, stage: str, control: JobControl) -> Job:
        """Run `stage` of the job until it ends; returns the job as recorded."""
        job = self.store.get(job_id)
        if job.state in ("done", "cancelled", "failed"):
            return job
        job = self.store.stage_start(job_id, stage)
        log.info("job %s: %s starting", job.id, stage, extra={"job": job.id, "stage": stage})
        unit = {"unit": "step" if "steps" in (job.request.get("train") or {}) else "s"} if stage == "train" else {}
        self._report(job, stage, done=0, total=self._total(job, stage), **unit)
        reused = _reuse_refined(job) if stage == "poses" else None
        # COLMAP's working files: left by a hostd killed in the stage, so cleared before it runs
        # again, and removed however it ends (done, refused, paused, cancelled).
        work = poses_workdir(job) if stage == "poses" else None
        try:
            if work is not None:
                _remove_tree(work, job)
            if reused is not None:
                outcome, error, result = "done", None, reused
            else:
                outcome, error, result = self._run_child(job, stage, control)
        except OSError as exc:
            outcome, error, result = "failed", f"cannot start {'arcscan' if stage == 'poses' else 'radiance'}: {exc}", {}
        finally:
            if work is not None:
                _remove_tree(work, job)
        if stage == "poses" and outcome == "failed":
            # Training goes on with the kinematic poses; the record says why they were kept.
            outcome, result = "skipped", {**result, "poses": "transforms.json"}
            log.warning("job %s: poses not refined, training on the rig's: %s", job.id, error)
        job = self.store.stage_end(job.id, stage, outcome, error, result)
        log.info("job %s: %s %s%s", job.id, stage, outcome, f": {error}" if error else "",
                 extra={"job": job.id, "stage": stage, "state": outcome})
        self._report(job, stage, state=outcome,
                     **({"error": error} if error else {}),
                     **{k: v for k, v in result.items()
                        if k in ("psnr", "ssim", "train_psnr", "step", "faces", "watertight")})
        return job

    def _total(self, job: Job, stage: str) -> float | None:
        training = job.request.get("train") or {}
        if stage == "train":
            return training.get("steps") or 60.0 * float(training.get("minutes", 0))
        return 1

    def _run_child(self, job: Job, stage: str, control: JobControl
                   ) -> tuple[str, str | None, dict[str, Any]]:
        cmd = self.command(job, stage)
        assert job.run_dir is not None
        job.run_dir.parent.mkdir(parents=True, exist_ok=True)
        log_path = self.logs_dir / job.id / f"{stage}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        result: dict[str, Any] = {"log": str(log_path)}
        tail: collections.deque[str] = collections.deque(maxlen=_TAIL_LINES)
        lock = threading.Lock()
        with open(log_path, "a", encoding="utf-8", errors="replace") as log_file:
            log_file.write(f"$ {' '.join(cmd)}\n")
            log_file.flush()
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                                    text=True, errors="replace", start_new_session=True,
                                    preexec_fn=die_with_parent(niceness=self.cfg.nice))
            result["pid"] = proc.pid

            def read_stdout() -> None:
                for line in proc.stdout:
                    with lock:
                        log_file.write(line)
                    self._on_stdout(job, stage, line, result, tail)

            def read_stderr() -> None:
                for line in proc.stderr:
                    with lock:
                        log_file.write(line)
                        if line.strip():
                            tail.append(line.strip())

            readers = [threading.Thread(target=f, daemon=True) for f in (read_stdout, read_stderr)]
            for t in readers:
                t.start()
            asked = self._watch(proc, stage, control)
            for t in readers:
                t.join(10)
            proc.stdout.close()
            proc.stderr.close()
        code = proc.returncode
        result.pop("pid", None)
        if asked == "cancelled":
            return "cancelled", "cancelled on request", result
        if asked in ("paused", "queued"):
            if stage == "train" and code == EXIT_STOPPED:
                result["stopped_at_step"] = result.get("step")
            # Evaluation and export start again from the beginning.
            return asked, ("paused on request" if asked == "paused" else None), result
        if code == 0:
            return "done", None, result
        last = next((line for line in reversed(tail) if "Traceback" not in line), None)
        return "failed", last or f"radiance {stage} exited with {code}", result

    def _watch(self, proc: subprocess.Popen, stage: str, control: JobControl) -> str | None:
        """Wait for the child; end it when asked: cancel kills it at once, pause or shutdown
        stops a training at a checkpoint (SIGTERM) and kills an evaluation or export."""
        asked: str | None = None
        stop_deadline = None
        while True:
            try:
                proc.wait(0.1)
                return asked
            except subprocess.TimeoutExpired:
                pass
            if asked is None:
                if control.cancel.is_set():
                    asked = "cancelled"
                    _signal(proc, signal.SIGKILL)
                elif control.pause.is_set() or control.shutdown.is_set():
                    asked = "paused" if control.pause.is_set() else "queued"
                    if stage == "train":
                        _signal(proc, signal.SIGTERM)
                        stop_deadline = time.monotonic() + _STOP_GRACE_S
                    else:
                        _signal(proc, signal.SIGKILL)
            elif asked != "cancelled" and control.cancel.is_set():
                asked = "cancelled"
                _signal(proc, signal.SIGKILL)
            elif stop_deadline is not None and time.monotonic() > stop_deadline:
                log.warning("radiance train did not stop in %.0fs; killing it", _STOP_GRACE_S)
                _signal(proc, signal.SIGKILL)
                stop_deadline = None

    def _on_stdout(self, job: Job, stage: str, line: str, result: dict[str, Any],
                   tail: collections.deque) -> None:
        line = line.strip()
        if not line:
            return
        try:
            msg = json.loads(line)
        except ValueError:
            tail.append(line)
            return
        if not isinstance(msg, dict):
            return
        if stage == "train":
            event = msg.get("event")
            if event == "start":
                result["resumed_from"] = int(msg.get("step", 0))
                # In the record at once: where a training went on from is what a user checks
                # after a restart.
                self.store.stage_update(job.id, stage, {"resumed_from": result["resumed_from"]})
                if result["resumed_from"]:
                    log.info("job %s: training resumes at step %d", job.id, result["resumed_from"])
            elif event in ("progress", "done"):
                by_steps = "steps" in (job.request.get("train") or {})
                result["step"] = msg.get("step")
                self._report(job, stage, done=msg.get("step") if by_steps else msg.get("train_s"),
                             total=self._total(job, stage), unit="step" if by_steps else "s",
                             step=msg.get("step"), eta_s=msg.get("eta_s"), psnr=msg.get("psnr"))
            elif event == "stopped":
                result["step"] = msg.get("step")
            elif "run" in msg:  # the final result line
                result.update(step=msg.get("step"), train_s=msg.get("train_s"),
                              train_psnr=msg.get("train_psnr"))
        elif stage == "evaluate" and "psnr" in msg:
            result.update(psnr=msg["psnr"], ssim=msg["ssim"], n_views=msg.get("n_views"),
                          eval=msg.get("eval"))
        elif stage == "poses" and "written" in msg:
            result.update(poses_summary(msg))
        elif stage == "export" and "onnx" in msg:
            result["onnx"] = msg["onnx"]
        elif stage == "mesh" and "mesh" in msg:
            result.update({k: msg.get(k) for k in ("mesh", "format", "unit", "faces", "vertices", "watertight",
                                                    "size", "threshold", "resolution", "pieces")})


def refined_name(method: str, intrinsics: str = "focal") -> str:
    """The poses file a job's poses stage writes in the scan folder, one per method (and camera fit)."""
    return ("transforms_refined" + ("" if method == "rig+colmap" else f"_{method}")
            + ("" if intrinsics == "focal" else f"_{intrinsics}") + ".json")


def poses_workdir(job: Job) -> Path:
    """Where a job's poses stage keeps COLMAP's database and model: in the job's run folder (not
    /tmp, where a killed stage's would stay), only while the stage runs."""
    assert job.run_dir is not None
    return job.run_dir / "poses-colmap"


def _remove_tree(path: Path, job: Job) -> None:
    import shutil

    if path.exists():
        shutil.rmtree(path, ignore_errors=True)
        log.info("job %s: removed %s", job.id, path)


def training_data(job: Job) -> Path:
    """What `radiance train --data` reads: the poses stage's file when it refined them, else the
    scan (its transforms.json, the kinematic poses)."""
    stage = job.stage("poses")
    if stage is not None and stage.state == "done" and stage.result.get("poses"):
        return job.scan_dir / stage.result["poses"]
    return job.scan_dir


def poses_summary(report: dict[str, Any]) -> dict[str, Any]:
    """What a job record keeps of `poses refine --json`'s report (not the per-frame rows)."""
    out = {k: report[k] for k in ("method", "views", "registered", "reprojection_px", "change", "alignment",
                                  "intrinsics", "masks", "mask_model", "rig_prior", "principal_from_rig")
           if k in report}
    out["poses"] = Path(report["written"]).name
    for where in ("truth", "truth_registered"):  # the simulated rig's error, medians
        if "after" in report.get(where, {}):
            out[where] = {when: {f"{key}_{what}": report[where][when][key][what]["median"]
                                 for key in ("raw", "aligned") for what in ("centre_mm", "rotation_deg")}
                          for when in ("before", "after")}
    return out


def _reuse_refined(job: Job) -> dict[str, Any] | None:
    """The summary of poses a poses stage already wrote with the job's method (a stage run again
    after a restart, or a new training of the same scan), or None: refinement never replaces a file."""
    training = job.request.get("train") or {}
    method = training.get("poses")
    path = job.scan_dir / refined_name(method or "", training.get("poses_intrinsics", "focal"))
    if not method or not path.is_file():
        return None
    try:
        report = json.loads(path.read_text())["arcscan"]["refine"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if report.get("method") != method:
        return None
    return {**poses_summary({**report, "written": str(path)}), "reused": True}


def mesh_path(job: Job) -> Path:
    """Where a job's mesh stage writes: RUN/mesh/part.<format>."""
    assert job.run_dir is not None
    fmt = ((job.request.get("train") or {}).get("mesh") or {}).get("format", "stl")
    return job.run_dir / "mesh" / f"part.{fmt}"


def _signal(proc: subprocess.Popen, sig: int) -> None:
    """Signal the child's process group (it has its own session), or the child if that fails."""
    try:
        os.killpg(proc.pid, sig)
    except OSError:
        try:
            proc.send_signal(sig)
        except OSError:
            pass
