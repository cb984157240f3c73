"""The scan sequencer: for each planned pose, move, wait for `arrived`, capture, write, record.

It drives one job from the job store to an end (done, paused, cancelled, stopped, failed) and
survives every interruption by resuming from the store: a frame counts only once its file is on
disk and its sha256 is recorded, and is never captured twice. A camera that gives no frame is
retried where the rig stands (CameraRetry, [camera.retry]); one that stays silent fails the capture stage, and
`resume` goes on from that frame. It never plans and never speaks
MQTT itself (the rig client does), and it never deletes a frame already written.
"""

from __future__ import annotations

import logging
import statistics
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from hostd.cameras.base import Camera, CameraError, CameraReadError
from hostd.config import CameraRetry, RigConfig  # CameraRetry: [camera.retry], from here as before
from hostd.dataset import ScanSink, sha256_file  # ScanSink: the scans' dataset sink, from here as before
from hostd.errors import HostdError
from hostd.geometry import Limits
from hostd.jobs import FrameRow, Job, JobStore
from hostd.planner import Pose, estimate_seconds
from hostd.rig.errors import (
    RigError,
    RigEstop,
    RigFault,
    RigOffline,
    RigRebooted,
    RigRefused,
    RigStopped,
    RigTimeout,
)

log = logging.getLogger(__name__)

# Refusals that mean "home first" or "busy": fixable by the sequencer itself.
_REHOME_CODES = ("E_UNHOMED",)
_BUSY_MODES = ("homing", "moving", "settling")
_STOP_CODES = ("E_ESTOP", "E_FAULT")
_MAX_ATTEMPTS_PER_POSE = 8
# How far (degrees) the rig's reported position or target may be from the pose at capture.
_AT_POSE_DEG = 0.05
_STATE_WAIT_S = 2.0  # real seconds for the state after `arrived` to say idle at the pose


class ScanAborted(HostdError):
    """The scan ended before its last frame; ``state`` is the job state to record."""

    def __init__(self, state: str, msg: str) -> None:
        super().__init__(msg)
        self.state = state


@dataclass
class JobControl:
    """Requests from the API to a running job, checked between poses (and while waiting)."""

    pause: threading.Event = field(default_factory=threading.Event)
    cancel: threading.Event = field(default_factory=threading.Event)
    shutdown: threading.Event = field(default_factory=threading.Event)

    def interrupted(self) -> bool:
        return self.pause.is_set() or self.cancel.is_set() or self.shutdown.is_set()


class Sequencer:
    """Runs scan jobs. ``sink_factory(job)`` gives the dataset sink of the job's scan folder:
    ``add(pose, capture, reported) -> (file, sha256)``, ``finish(frames)`` and ``verify()``."""

    def __init__(self, store: JobStore, rig: Any, camera: Camera,
                 sink_factory: Callable[[Job, Camera], Any], rig_config: RigConfig | None = None,
                 progress: Callable[[dict[str, Any]], None] | None = None,
                 camera_retry: CameraRetry | None = None) -> None:
        self.store, self.rig, self.camera = store, rig, camera
        self.camera_retry = camera_retry or CameraRetry()
        self.sink_factory = sink_factory
        self.cfg = rig_config or RigConfig()
        self.progress = progress or (lambda info: None)
        self.limits = Limits()
        self.rig_config: dict[str, Any] | None = None  # as read at the scan's start
        self.pose_seconds: list[float] = []  # wall time per pose, for the ETA
        # Per pose, seconds: total, motion (trapezoid + settle, scaled), move (command to
        # `arrived`), capture, write, record; what hostd adds is total - motion.
        self.timings: list[dict[str, float]] = []

    # ------------------------------------------------------------ rig readiness

    def _wait_online(self, control: JobControl, job: Job) -> None:
        if self.rig.online:
            return
        self._report(job, "waiting", note=f"rig {self.rig.rig_id} offline; waiting")
        deadline = time.monotonic() + self.cfg.offline_wait
        while not self.rig.online:
            self._check(control)
            if time.monotonic() > deadline:
                raise ScanAborted("paused", f"rig {self.rig.rig_id} offline for "
                                  f"{self.cfg.offline_wait:g}s; resume the job when it is back")
            try:
                self.rig.wait_online(0.25)
            except RigOffline:
                pass
        log.info("rig %s is back online", self.rig.rig_id)

    def _ensure_homed(self, control: JobControl, job: Job) -> None:
        state = self.rig.state
        if state is not None and state.mode in ("estop",):
            raise ScanAborted("stopped", "rig is in e-stop; the data is kept: reset the rig, "
                              "then resume the job")
        if state is not None and state.mode == "fault":
            raise ScanAborted("stopped", "rig is in fault; reset it, then resume the job")
        if state is not None and state.homed and state.mode != "unhomed":
            return
        self._report(job, "homing")
        log.info("homing the rig")
        self.rig.home(timeout=self.cfg.home_timeout)

    def _refresh_limits(self) -> None:
        self.rig_config = None  # an unread config is compared with nothing, not an old one
        try:
            self.rig_config = self.rig.get_config()
            self.limits = Limits.from_config(self.rig_config)
        except (RigError, ValueError) as exc:
            log.warning("cannot read the rig's config (%s); using default speeds", exc)

    def _off_pose(self, pose: Pose, state: Any = None) -> str | None:
        """Why the rig is not standing still at `pose` by `state` (default: its latest), or None."""
        state = state if state is not None else self.rig.state
        if state is None:
            return None
        if state.mode != "idle":
            return f"the rig is {state.mode}"
        for axis, want in (("arc", pose.arc), ("table", pose.table)):
            for key in (axis, f"{axis}_target"):
                got = getattr(state, key, None)
                if isinstance(got, (int, float)) and abs(got - want) > _AT_POSE_DEG:
                    return f"the rig reports {key} {got:g}, the pose is {want:g}"
        return None

    def _at_pose(self, pose: Pose) -> str | None:
        """None once the rig's state says it stands at `pose`; the `arrived` event can come
        a moment before the state that says idle, so that state is waited for, briefly."""
        if self._off_pose(pose) is None:
            return None
        try:
            self.rig.wait_state(lambda st: self._off_pose(pose, st) is None, _STATE_WAIT_S)
        except RigTimeout:
            return self._off_pose(pose)
        return None

    def _config_change(self) -> str | None:
        """The rig's config keys that differ from the scan's start, read now; a barrier too:
        the rig answers after every command it took before, so the state we hold is as new."""
        if self.rig_config is None:
            return None
        now = self.rig.get_config()
        changed = sorted(k for k in set(now) | set(self.rig_config) if now.get(k) != self.rig_config.get(k))
        return ", ".join(f"{k} {self.rig_config.get(k)!r} -> {now.get(k)!r}" for k in changed[:4]) or None

    # ------------------------------------------------------------ control

    @staticmethod
    def _check(control: JobControl) -> None:
        if control.cancel.is_set():
            raise ScanAborted("cancelled", "cancelled on request")
        if control.shutdown.is_set():
            raise ScanAborted("queued", "hostd is shutting down; the job resumes at restart")
        if control.pause.is_set():
            raise ScanAborted("paused", "paused on request")

    # ------------------------------------------------------------ one pose

    def _visit(self, pose: Pose, control: JobControl, job: Job) -> dict[str, Any]:
        """Move to the pose and wait until the rig reports it arrived, recovering on the way."""
        last: Exception | None = None
        for attempt in range(_MAX_ATTEMPTS_PER_POSE):
            self._check(control)
            try:
                self._wait_online(control, job)
                self._ensure_homed(control, job)
                event = self.rig.move(arc=pose.arc, table=pose.table,
                                      timeout=self.cfg.move_timeout)
                return dict(event.data)
            except RigOffline as exc:
                last = exc
                log.warning("pose %d: %s; waiting for the rig", pose.index, exc)
            except RigTimeout as exc:
                last = exc
                log.warning("pose %d: %s; trying again", pose.index, exc)
                time.sleep(min(0.2 * (attempt + 1), 1.0))
            except RigRebooted as exc:
                last = exc
                log.warning("pose %d: %s; homing again", pose.index, exc)
            except RigRefused as exc:
                if exc.code in _REHOME_CODES:
                    last = exc
                    continue
                if exc.code == "E_BUSY":
                    # Still busy with a command from before (e.g. a hostd restarted mid-homing):
                    # let it finish, then go on.
                    last = exc
                    log.info("pose %d: rig busy; waiting until it is idle", pose.index)
                    try:
                        self.rig.wait_state(lambda st: st.mode not in _BUSY_MODES,
                                            self.cfg.move_timeout)
                    except RigTimeout:
                        pass
                    continue
                if exc.code in _STOP_CODES:
                    raise ScanAborted("stopped", f"{exc}; the data is kept: reset the rig, "
                                      "then resume the job") from None
                raise ScanAborted("failed", str(exc)) from None
            except RigEstop as exc:
                raise ScanAborted("stopped", f"{exc}; the data is kept") from None
            except RigFault as exc:
                raise ScanAborted("stopped", f"{exc}; the data is kept") from None
            except RigStopped as exc:
                # Someone pressed stop: treat it as a pause so a person can look first.
                raise ScanAborted("paused", f"{exc}; resume the job to continue") from None
        raise ScanAborted("paused", f"pose {pose.index} not reached after "
                          f"{_MAX_ATTEMPTS_PER_POSE} tries ({last}); resume the job to retry")

    # ------------------------------------------------------------ the job

    def _verify_written(self, job: Job, rows: list[FrameRow]) -> list[FrameRow]:
        """Frames recorded as written whose file is missing or changed are captured again."""
        pending = []
        for row in rows:
            if row.written:
                path = job.scan_dir / (row.file or "")
                if path.is_file() and sha256_file(path) == row.sha256:
                    continue
                log.warning("frame %d of %s is missing or does not verify; capturing it again",
                            row.index, job.id)
                self.store.frame_forget(job.id, row.index)
            pending.append(row)
        return pending

    def _eta(self, remaining: list[FrameRow], here: tuple[float, float]) -> float:
        if len(self.pose_seconds) >= 3:
            return statistics.median(self.pose_seconds[-20:]) * len(remaining)
        poses = [Pose(r.index, r.arc, r.table, r.holdout) for r in remaining]
        return estimate_seconds(poses, self.limits, here, 0.05, self.cfg.time_scale)

    def _report(self, job: Job, phase: str, **extra: Any) -> None:
        info = {"job": job.id, "stage": "capture", "phase": phase, "state": "running", **extra}
        try:
            self.progress(info)
        except Exception:
            log.exception("progress report failed")

    def run(self, job_id: str, control: JobControl | None = None) -> Job:
        """Run the job's capture stage until it ends; returns the job as recorded in the store
        (the store decides what the stage's end makes of the job)."""
        control = control or JobControl()
        job = self.store.get(job_id)
        if job.state in ("done", "cancelled", "failed"):
            return job
        job = self.store.stage_start(job_id, "capture")
        log.info("job %s running: %d of %d frames written", job.id, job.written, job.total,
                 extra={"job": job.id, "state": "running", "done": job.written, "total": job.total})
        try:
            sink = self.sink_factory(job, self.camera)
            with self.camera.scan(job.id):  # no live-view frame while the scan captures
                self._run(job, sink, control)
        except ScanAborted as exc:
            log.info("job %s: %s (%s)", job.id, exc.state, exc,
                     extra={"job": job.id, "state": exc.state, "reason": str(exc)})
            return self._end(job, exc.state, None if exc.state == "queued" else str(exc))
        except CameraError as exc:
            log.error("job %s: camera failed: %s", job.id, exc)
            return self._end(job, "paused", f"camera: {exc}")
        except HostdError as exc:
            log.error("job %s failed: %s", job.id, exc)
            return self._end(job, "failed", str(exc))
        result: dict[str, Any] = {"frames": self.store.get(job.id).written, "scan_dir": str(job.scan_dir)}
        source = getattr(getattr(sink, "geometry", None), "calibration", None)
        if source:  # the calibration file the poses came from, as the dataset names it
            result["calibration"] = {k: source[k] for k in ("path", "sha256", "rig")}
        job = self.store.stage_end(job.id, "capture", "done", result=result)
        self._report(job, "capture", state="done", done=job.written, total=job.total,
                     scan_dir=str(job.scan_dir))
        log.info("job %s: capture done, %d frames in %s", job.id, job.written, job.scan_dir,
                 extra={"job": job.id, "state": job.state, "done": job.written,
                        "scan_dir": str(job.scan_dir)})
        return job

    def _end(self, job: Job, outcome: str, error: str | None) -> Job:
        job = self.store.stage_end(job.id, "capture", outcome, error)
        self._report(job, "capture", state=outcome, done=job.written, total=job.total,
                     error=job.error)
        return job

    def _run(self, job: Job, sink: Any, control: JobControl) -> None:
        pending = self._verify_written(job, self.store.frames(job.id))
        total = job.total
        if pending:
            # Every frame on disk already (killed just before the index): no need for the rig.
            # Homing happens in _visit, where a busy or rebooted rig is recovered from.
            self._wait_online(control, job)
            self._refresh_limits()
        state = self.rig.state
        here = (state.arc, state.table) if state is not None else (0.0, 0.0)
        for n, row in enumerate(pending):
            self._check(control)
            t0 = time.monotonic()
            pose = Pose(row.index, row.arc, row.table, row.holdout)
            arrived, capture, t_arrived = self._capture_at(pose, control, job)
            t_captured = time.monotonic()
            reported = (float(arrived.get("arc", pose.arc)), float(arrived.get("table", pose.table)))
            file, digest, info = sink.add(pose, capture, reported)
            t_written = time.monotonic()
            self.store.frame_written(job.id, row.index, file, digest, info)
            t1 = time.monotonic()
            motion = self._motion_seconds(here, (pose.arc, pose.table))
            self.pose_seconds.append(t1 - t0)
            self.timings.append({
                "index": row.index, "total": t1 - t0, "motion": motion,
                "move": t_arrived - t0, "capture": t_captured - t_arrived,
                "write": t_written - t_captured, "record": t1 - t_written,
            })
            here = (pose.arc, pose.table)
            done = total - (len(pending) - n - 1)
            self._report(job, "capture", done=done, total=total, index=row.index,
                         eta_s=round(self._eta(pending[n + 1:], here), 2),
                         capture_s=round(t1 - t_arrived, 4))
            del self.timings[:-1000], self.pose_seconds[:-1000]
        self._check(control)
        rows = self.store.frames(job.id)
        missing = [r.index for r in rows if not r.written]
        if missing:
            raise ScanAborted("paused", f"frames {missing[:5]} not written; resume the job")
        sink.finish(rows)

    def _capture_at(self, pose: Pose, control: JobControl, job: Job) -> tuple[dict[str, Any], Any, float]:
        """Visit the pose and capture, checking the rig's state before and after the capture
        and its config after: another client's move or stop in between makes the frame be
        taken again (a frame at the wrong pose would be kept as the right one), a config
        change (a trim, a gearing) pauses the job, since every later frame would differ."""
        why = "?"
        for attempt in range(_MAX_ATTEMPTS_PER_POSE):
            arrived = self._visit(pose, control, job)
            t_arrived = time.monotonic()
            why = self._at_pose(pose)
            if why is None:
                capture = self._grab(pose, control, job, float(arrived.get("arc", pose.arc)),
                                     float(arrived.get("table", pose.table)))
                try:
                    changed = self._config_change()
                except RigError as exc:
                    changed, why = None, f"the rig's config could not be read after it ({exc})"
                else:
                    why = self._off_pose(pose)
                if changed:
                    raise ScanAborted("paused", f"the rig's config changed during the scan "
                                      f"({changed}); frame {pose.index} was not kept. Check "
                                      "the rig, then resume the job to go on with this config")
                if why is None:
                    return arrived, capture, t_arrived
            log.warning("pose %d: %s around the capture; taking the frame again", pose.index, why,
                        extra={"job": job.id, "index": pose.index, "reason": why})
            self._check(control)
        raise ScanAborted("paused", f"pose {pose.index}: {why} at every one of "
                          f"{_MAX_ATTEMPTS_PER_POSE} captures; resume the job to retry")

    def _grab(self, pose: Pose, control: JobControl, job: Job, arc: float, table: float) -> Any:
        """One frame from the camera, retried by `camera_retry` while it gives none; the rig
        is not moved meanwhile. A camera still silent after the last try fails the capture
        stage (every earlier frame kept; `resume` starts again at this pose)."""
        waits = self.camera_retry.waits()
        t0 = time.monotonic()
        for attempt in range(len(waits) + 1):
            try:
                capture = self.camera.capture(arc, table)
            except CameraReadError as exc:
                last = exc
                if attempt == len(waits):
                    break
                log.warning("pose %d: %s; trying again in %.1f s (%d of %d)", pose.index, exc,
                            waits[attempt], attempt + 2, len(waits) + 1,
                            extra={"job": job.id, "index": pose.index, "reason": str(exc)})
                self._report(job, "waiting", note=f"camera {self.camera.name}: no frame; trying again")
                self._sleep(control, waits[attempt])
                continue
            if attempt:
                log.info("pose %d: camera %s answered again after %d failed grabs", pose.index,
                         self.camera.name, attempt, extra={"job": job.id, "index": pose.index})
            return capture
        raise ScanAborted("failed", f"camera {self.camera.name} not answering ({last}; "
                          f"{len(waits) + 1} tries in {time.monotonic() - t0:.1f} s): check the "
                          f"cable, then resume the job; frame {pose.index} is taken next")

    def _sleep(self, control: JobControl, seconds: float) -> None:
        """Wait, ending early (ScanAborted) on a pause, cancel or shutdown."""
        deadline = time.monotonic() + seconds
        while True:
            self._check(control)
            left = deadline - time.monotonic()
            if left <= 0:
                return
            control.cancel.wait(min(left, 0.05))

    def _motion_seconds(self, frm: tuple[float, float], to: tuple[float, float]) -> float:
        from hostd.planner import pose_time

        return pose_time(frm, to, self.limits) / self.cfg.time_scale
