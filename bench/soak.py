"""Soak: real hostd, mosquitto and rig-sim scanning job after job for a while, under random
faults from a seeded schedule; then every job and every frame is checked, and a table printed.

    .venv/bin/python bench/soak.py --seconds 600 --seed 1            # about 8 rig-hours at 50x
    .venv/bin/python bench/soak.py --seconds 30 --seed 3 --json       # the short one in make test

Faults: hostd kill -9 and SIGTERM, hostd frozen (SIGSTOP), broker restart and broker frozen,
rig-sim kill -9 (power cut), reboot (clean stop) and frozen (a stalled socket: past its
keepalive the broker drops it), an e-stop from another client, and a full disk: the scans
folder is a size-limited tmpfs the soak mounts (as root; without, that kind is left out and
said so), filled for 0.5-3 s by a file the soak then deletes; and camera faults through the
sim camera's fault file ([sim] camera_fault_file): a glitch (the next 1-3 reads fail, which
hostd rides out) and the cable pulled for 0.5-5 s (past hostd's ~3 s of retries the capture
fails naming the camera; `--faults camera` names both); and kill -9 of hostd while a job's
train or export stage runs in its radiance child (`--faults training`): every `--train-every`th
job trains a tiny model for a few steps and exports it, and each such fault waits for the next
child of that stage to be running (each job's stage is hit once). After the run: each job in a named final state; every frame
the store says is written is on disk once with its sha256, no image the store does not know;
done scans load as verified datasets; a training job's stages are done, its run folder and its
ONNX files are there and onnxruntime runs them, no radiance child outlived the hostd it was
killed with; no temp file; no process left. The soak only restarts what it broke and resumes what an operator would (after an e-stop:
reset, then resume; after a full disk or a pulled cable, once the space or the camera is back,
resume the jobs it failed); it never touches the data dir but to fill and empty the disk.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

from hostd import protocol
from hostd.api import ApiClient
from hostd.atomic import atomic_write_text
from hostd.broker import EmbeddedBroker
from hostd.config import read_runtime
from hostd.dataset import DatasetError, load_dataset, sha256_file
from hostd.jobs import JobStore
from hostd.mqttclient import new_client
from hostd.rig.sim import RigSim

VENV_BIN = Path(sys.executable).parent
FINAL = ("done", "failed", "cancelled")
CAPTURE_FAULTS = ("hostd_kill9", "hostd_sigterm", "hostd_freeze", "broker_restart", "broker_freeze",
                  "rig_kill9", "rig_reboot", "rig_freeze", "estop", "disk_full",
                  "camera_glitch", "camera_unplug")
# kill -9 of hostd while a job's stage runs in a radiance child: (kind, stage).
STAGE_KILLS = {"train_kill9": "train", "export_kill9": "export"}
FAULTS = CAPTURE_FAULTS + tuple(STAGE_KILLS)
# A name for several kinds at once, in --faults.
GROUPS = {"camera": ("camera_glitch", "camera_unplug"), "capture": CAPTURE_FAULTS,
          "training": tuple(STAGE_KILLS)}
# A training job's stages when it ends well (evaluate off: the soak checks the files, not PSNR);
# any other stage is skipped.
TRAINED_STAGES = {"capture": "done", "train": "done", "evaluate": "skipped", "export": "done"}
# A tiny export: a short Raymarcher fit, small pools and grid (the graphs are the same kind).
EXPORT_ARGS = "--fit-iterations 5 --colour-iterations 0 --fit-pool 2048 --teacher-rays 2048 --grid 16 --volume-samples 16"
LABELS = {
    "hostd_kill9": "hostd kill -9", "hostd_sigterm": "hostd SIGTERM",
    "hostd_freeze": "hostd frozen 0.2-2 s", "broker_restart": "broker restart",
    "broker_freeze": "broker frozen 0.2-2 s", "rig_kill9": "rig-sim kill -9 (power cut)",
    "rig_reboot": "rig-sim reboot (clean)", "rig_freeze": "rig-sim frozen 0.2-4 s (stalled link)",
    "estop": "e-stop, then reset + resume",
    "disk_full": "disk full 0.5-3 s, then resume",
    "camera_glitch": "camera glitch (the next 1-3 reads fail)",
    "camera_unplug": "camera unplugged 0.5-5 s, then resume",
    "train_kill9": "hostd kill -9 during training",
    "export_kill9": "hostd kill -9 during the export",
}
DISK_FULL = "disk full"  # how hostd's job record names it (hostd.errors.disk_full)
CAMERA_GONE = "capture: camera "  # and a camera that stopped answering (hostd.sequencer)


def _failed_by(job: dict) -> str | None:
    """The fault a failed job names that the soak fixes and resumes: "disk" or "camera"."""
    error = job.get("error") or ""
    if job["state"] != "failed":
        return None
    if DISK_FULL in error:
        return "disk"
    if error.startswith(CAMERA_GONE) and "not answering" in error:
        return "camera"
    return None


def mount_tmpfs(folder: Path, size: str) -> str | None:
    """Mount a size-limited tmpfs on `folder` (as root); None, or why it could not."""
    folder.mkdir(parents=True, exist_ok=True)
    try:
        run = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(folder)],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    return None if run.returncode == 0 else (run.stderr.strip() or f"mount exited {run.returncode}")


def unmount(folder: Path) -> None:
    subprocess.run(["umount", "-l", str(folder)], capture_output=True, timeout=10)


def fill_disk(folder: Path, name: str = ".filler") -> Path:
    """Take every free block of the filesystem holding `folder` (a file of that name in it, to
    delete to give the space back)."""
    path = folder / name
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    try:
        st = os.statvfs(folder)
        try:
            os.posix_fallocate(fd, os.fstat(fd).st_size, max(1, st.f_bavail * st.f_frsize))
        except OSError:
            pass  # no fallocate here, or a little less room than statvfs said: the writes take the rest
        for size in (1 << 16, 1 << 10, 1):
            try:
                while True:
                    os.write(fd, b"\xa5" * size)
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
    finally:
        os.close(fd)
    return path


class Hostd:
    """`hostd run` on the soak's broker and rig; started and waited on until its API answers."""

    def __init__(self, data: Path, broker: str, rig_id: str, time_scale: float,
                 camera_fault: Path, export_args: list[str] | None = None) -> None:
        self.data, self.broker, self.camera_fault = data, broker, camera_fault
        self.export_args = export_args or []
        self.args = [str(VENV_BIN / "hostd"), "run", "--data-dir", str(data), "--broker", broker,
                     "--rig", "mqtt", "--rig-id", rig_id, "--time-scale", f"{time_scale:g}",
                     "--size", "160x120", "--http", "off"]
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self, timeout: float = 90.0, wait: bool = True) -> None:
        """Start it; with `wait`, until it has written its runtime file (its API is up)."""
        self.data.mkdir(parents=True, exist_ok=True)
        # Scans train only when asked (the soak's training jobs); those children are small: one
        # thread, a checkpoint every second (what a kill -9 loses), 80x60 images, a tiny export.
        (self.data / "hostd.toml").write_text(
            "[pipeline]\ntrain = false\nevaluate = false\nthreads = 1\ncheckpoint_every = 1.0\n"
            f"downscale = 2\nexport_args = {json.dumps(self.export_args)}\n"
            f"[sim]\ncamera_fault_file = {json.dumps(str(self.camera_fault))}\n")
        with (self.data / "hostd-soak.log").open("ab") as log:
            self.proc = subprocess.Popen(self.args, stdout=log, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        self.starts += 1
        if not wait:
            return
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"hostd exited with {self.proc.returncode}; see "
                                   f"{self.data / 'hostd-soak.log'}")
            info = read_runtime(self.data)
            if info and info.get("pid") == self.proc.pid:
                return
            time.sleep(0.1)
        raise RuntimeError(f"hostd did not come up in {timeout}s")

    def ready(self) -> bool:
        info = read_runtime(self.data)
        return bool(self.proc and info and info.get("pid") == self.proc.pid)

    def signal(self, sig: int) -> None:
        if self.proc and self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def stop(self, timeout: float = 60.0) -> int:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGCONT)
        self.proc.terminate()
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


class RigWatch:
    """The rig's retained state and status, and a way to send it a command as another client."""

    def __init__(self, broker: EmbeddedBroker, rig_id: str) -> None:
        self.rig_id, self.mode, self.status = rig_id, None, None
        self.acks: dict[str, dict] = {}
        self.cond = threading.Condition()
        self.n = 0
        self.c = new_client(f"soak-watch-{os.getpid()}")
        self.c.on_connect = lambda c, u, f, rc, p: c.subscribe(
            [(protocol.topic(rig_id, n), 1) for n in ("state", "status", "ack")])
        self.c.on_message = self._on_message
        self.c.reconnect_delay_set(0.1, 1.0)
        self.c.connect(broker.host, broker.port, keepalive=10)
        self.c.loop_start()

    def _on_message(self, c, userdata, msg) -> None:
        name = msg.topic.rsplit("/", 1)[-1]
        with self.cond:
            if name == "status":
                self.status = msg.payload.decode(errors="replace")
            elif name == "state":
                try:
                    self.mode = json.loads(msg.payload).get("mode")
                except ValueError:
                    pass
            elif name == "ack":
                try:
                    body = json.loads(msg.payload)
                    self.acks[str(body.get("id"))] = body
                except ValueError:
                    pass
            self.cond.notify_all()

    def send(self, op: str, timeout: float = 5.0) -> dict | None:
        self.n += 1
        cid = f"soak{self.n}"
        self.c.publish(protocol.topic(self.rig_id, "cmd"), protocol.encode_command(op, cid), qos=1)
        with self.cond:
            self.cond.wait_for(lambda: cid in self.acks, timeout)
            return self.acks.get(cid)

    def close(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()


class Soak:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args, self.work = args, work
        self.rng = random.Random(args.seed)
        self.rig_id = f"soak-{args.seed}-{os.getpid()}"[:32]
        self.broker = EmbeddedBroker(folder=work / "broker")
        self.faults = Counter()
        self.recovery: dict[str, list[float]] = defaultdict(list)
        self.pending: list[tuple[str, float]] = []  # faults waiting for the next frame
        self.notes: list[str] = []
        self.submitted: list[str] = []
        self.tries = 0  # start requests sent, each with its own name
        self.past_end = False  # the fault phase's time is up and every kind injected (or armed)
        self.resumes = Counter()
        self.api: ApiClient | None = None
        self.frames_seen = 0
        self.scans = work / "data" / "scans"
        self.scans_mounted = False
        self.skipped: dict[str, str] = {}
        self.camera_fault = work / "camera.fault"  # outside the data dir: the cable, not the disk
        self.replug_at: float | None = None  # when a pulled cable goes back in
        self.training = any(k in STAGE_KILLS for k in args.faults)
        self.armed: dict[str, float] = {}  # stage kills waiting for their stage: kind -> since
        self.fire_at: dict[str, float] = {}  # an armed kill whose stage runs: kind -> when it hits
        self.hit: set[tuple[str, str]] = set()  # (job, stage) killed once already
        self.stage_pending: list[tuple[str, str, str, float]] = []  # (kind, job, stage, at)
        self.killed_children: list[tuple[int, str, float]] = []  # (pid, stage, killed at)
        self.outlived: list[str] = []  # radiance children still alive 10 s after their hostd

    # ------------------------------------------------------------------ processes
    def start(self) -> None:
        if "disk_full" in self.args.faults:
            why = mount_tmpfs(self.scans, self.args.scans_size)
            self.scans_mounted = why is None
            if why is not None:
                self.skipped["disk_full"] = f"cannot mount a tmpfs on {self.scans}: {why}"
                self.args.faults = [k for k in self.args.faults if k != "disk_full"]
        self.broker.start()
        self.sim = RigSim(self.broker.address, self.rig_id, self.args.time_scale,
                          log_path=self.work / "rig-sim.log")
        self.sim.start()
        self.hostd = Hostd(self.work / "data", self.broker.address, self.rig_id,
                           self.args.time_scale, self.camera_fault, self.args.export_args.split())
        self.hostd.start()
        self.watch = RigWatch(self.broker, self.rig_id)

    def _api(self) -> ApiClient | None:
        if self.api is None:
            try:
                self.api = ApiClient(self.broker.host, self.broker.port).connect(timeout=2)
            except Exception:
                self.api = None
        return self.api

    def request(self, op: str, **fields) -> dict | None:
        api = self._api()
        if api is None:
            return None
        try:
            return api.request(op, timeout=3, **fields)
        except Exception:
            return None

    # ------------------------------------------------------------------ faults
    def inject(self, kind: str) -> None:
        rng = self.rng
        if kind in STAGE_KILLS:
            # Armed: it fires when a job's stage next runs in a child (kill_in_stage).
            self.armed.setdefault(kind, time.monotonic())
            return
        if kind == "hostd_kill9":
            self.hostd.signal(signal.SIGKILL)
            self.hostd.proc.wait()
            # Not waited on: the next faults may hit hostd while it starts, as they would.
            self.hostd.start(wait=False)
        elif kind == "hostd_sigterm":
            ready = self.hostd.ready()
            code = self.hostd.stop()
            # Before its handlers are set up a SIGTERM ends it at once, which is fine; once
            # ready it must shut down cleanly.
            if code != 0 and ready:
                self.notes.append(f"hostd exited {code} on SIGTERM")
            self.hostd.start(wait=False)
        elif kind == "hostd_freeze":
            self._freeze(self.hostd.proc.pid, rng.uniform(0.2, 2.0))
        elif kind == "broker_restart":
            self.broker.stop()
            time.sleep(rng.uniform(0.1, 1.5))
            self.broker.start()
        elif kind == "broker_freeze":
            self._freeze(self.broker.proc.pid, rng.uniform(0.2, 2.0))
        elif kind == "rig_kill9":
            self.sim.kill()
            time.sleep(rng.uniform(0.1, 1.0))
            self.sim.start()
        elif kind == "rig_reboot":
            self.sim.stop()
            self.sim.start()
        elif kind == "rig_freeze":
            self._freeze(self.sim.proc.pid, rng.uniform(0.2, 4.0))
        elif kind == "estop":
            self.watch.send("estop")
        elif kind == "disk_full":
            filler = fill_disk(self.scans)
            try:
                time.sleep(rng.uniform(0.5, 3.0))
            finally:
                filler.unlink()
        elif kind == "camera_glitch":
            # Left in place: each hostd start meets it once more, like a flaky cable.
            atomic_write_text(self.camera_fault, f"glitch {rng.randint(1, 3)}\n")
        elif kind == "camera_unplug":
            # Not waited out here: other faults may come while the cable is out.
            atomic_write_text(self.camera_fault, "unplugged\n")
            self.replug_at = time.monotonic() + rng.uniform(0.5, 5.0)
        self.faults[kind] += 1
        self.pending.append((kind, time.monotonic()))

    def kill_in_stage(self, jobs: list[dict]) -> None:
        """Fire an armed stage kill once a job's `train` or `export` stage is running in a
        radiance child of hostd: kill -9 of hostd, and a start not waited on, as above."""
        if not self.armed or self.hostd.proc is None or self.hostd.proc.poll() is not None:
            return
        for kind in list(self.armed):
            stage = STAGE_KILLS[kind]
            # Each job's stage is killed once: a training killed at every try would never end.
            running = [j["job"] for j in jobs if j["state"] == "running" and (j["job"], stage) not in self.hit
                       and _stage_state(j, stage) == "running"]
            children = radiance_children(self.hostd.proc.pid, stage)
            if not (running and children):
                self.fire_at.pop(kind, None)  # the stage ended first: wait for the next one
                continue
            # At a random moment of the child's life: its start, its steps, its checkpoints.
            at = self.fire_at.setdefault(kind, time.monotonic() + self.rng.uniform(0, self.args.kill_within))
            if time.monotonic() < at:
                continue
            del self.fire_at[kind]
            self.hostd.signal(signal.SIGKILL)
            self.hostd.proc.wait()
            now = time.monotonic()
            self.killed_children += [(pid, stage, now) for pid in children]
            self.hostd.start(wait=False)
            del self.armed[kind]
            self.faults[kind] += 1
            self.stage_pending += [(kind, job, stage, now) for job in running]
            self.hit.update((job, stage) for job in running)
            return  # one kill at a time: the other waits for the new hostd's children

    def watch_children(self, jobs: list[dict], final: bool = False) -> None:
        """Note a killed stage's recovery (its stage done again) and any radiance child that
        outlived the hostd it was killed with by 10 s (`final`: any still alive now)."""
        now = time.monotonic()
        stages = {j["job"]: {s["name"]: s["state"] for s in j.get("stages", [])} for j in jobs}
        for item in list(self.stage_pending):
            kind, job, stage, at = item
            if stages.get(job, {}).get(stage) == "done":
                self.recovery[kind].append(now - at)
                self.stage_pending.remove(item)
        for item in list(self.killed_children):
            pid, stage, at = item
            if not _alive(pid):
                self.killed_children.remove(item)
            elif final or now - at > 10:
                self.outlived.append(f"radiance {stage} child {pid} alive {now - at:.0f} s after "
                                     "its hostd was killed")
                self.killed_children.remove(item)

    @staticmethod
    def _freeze(pid: int, seconds: float) -> None:
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(seconds)
        finally:
            os.kill(pid, signal.SIGCONT)

    # ------------------------------------------------------------------ the operator
    def replug(self, now: bool = False) -> None:
        """Put a pulled camera cable back once its time is up (`now`: at once)."""
        if self.replug_at is not None and (now or time.monotonic() >= self.replug_at):
            self.camera_fault.unlink(missing_ok=True)
            self.replug_at = None

    def tend(self, submit: bool) -> list[dict]:
        """Resume what stopped, keep the queue full, note progress; the job records."""
        self.replug(now=not submit)  # the drain injects nothing, and leaves nothing unplugged
        for proc, name in ((self.hostd.proc, "hostd"), (self.sim.proc, "rig-sim"),
                           (self.broker.proc, "broker")):
            if proc is None or proc.poll() is not None:
                self.notes.append(f"{name} exited on its own ({proc and proc.returncode})")
                {"hostd": self.hostd.start, "rig-sim": self.sim.start,
                 "broker": self.broker.start}[name]()
        listed = self.request("list", limit=1000)
        if listed is None:
            return []
        jobs = listed.get("jobs", [])
        self.kill_in_stage(jobs)
        self.watch_children(jobs)
        frames = sum(j.get("done", 0) for j in jobs)
        if frames > self.frames_seen:
            now = time.monotonic()
            for kind, at in self.pending:
                self.recovery[kind].append(now - at)
            self.pending.clear()
            self.frames_seen = frames
        stuck = [j for j in jobs if j["state"] in ("stopped", "paused")]
        if stuck and self.watch.mode in ("estop", "fault"):
            self.watch.send("reset")
        # A job a full disk failed: the soak has already given the space back; one the camera
        # failed, once the cable is back in.
        stuck += [j for j in jobs if _failed_by(j) == "disk"
                  or (_failed_by(j) == "camera" and self.replug_at is None)]
        for j in stuck:
            if self.request("resume", job=j["job"]) is not None:
                why = _failed_by(j)
                self.resumes[f"failed ({why})" if why else j["state"]] += 1
        # The queue depth counts scans: a job past its capture trains beside the next scans.
        active = [j for j in jobs if j["state"] not in FINAL and _stage_state(j, "capture") != "done"]
        # Past the end (a stage kill still waiting for its stage), only the training it waits for.
        trains_now = any(_trains(j["request"]) and j["state"] not in FINAL for j in jobs)
        if self.past_end and (trains_now or not self.armed):
            submit = False
        if submit and len(active) < self.args.depth:
            # A new name at every try: a start whose ack was lost (a slow hostd) made its job,
            # and trying that name again would be refused for good (E_EXISTS).
            n, self.tries = self.tries, self.tries + 1
            # One training job at a time, every --train-every th job, or at once while a stage
            # kill waits for a stage to run.
            training = self.training and not trains_now and (
                n % self.args.train_every == 0 or bool(self.armed))
            train = ({"steps": self.args.train_steps, "evaluate": False, "export": self.args.export}
                     if training else False)
            ack = self.request("start", views=self.args.views, name=f"soak-{n:04d}", train=train)
            if ack and ack.get("job"):
                self.submitted.append(ack["job"])
        return jobs

    def run(self) -> dict:
        t0 = time.monotonic()
        end = t0 + self.args.seconds
        kinds = self.args.faults
        # Every kind once first (in a seeded order), so a short run still meets each of them.
        first = self.rng.sample(kinds, len(kinds))
        next_fault = t0 + self.rng.expovariate(1 / self.args.mean_gap)
        # A loaded machine still meets every kind once (a stage kill once its stage has run).
        while time.monotonic() < end or first or self.armed:
            self.past_end = time.monotonic() >= end and not first  # every kind met, or armed
            self.tend(submit=True)
            # Past the end, only the kinds not met yet (an armed stage kill fires on its own).
            if time.monotonic() >= next_fault and (first or time.monotonic() < end):
                self.inject(first.pop(0) if first else self.rng.choice(kinds))
                next_fault = time.monotonic() + self.rng.expovariate(1 / self.args.mean_gap)
            time.sleep(0.2)
        # Drain: no new jobs, no new faults; resume until every job has ended.
        drain_end = time.monotonic() + self.args.drain
        jobs: list[dict] = []
        while time.monotonic() < drain_end:
            jobs = self.tend(submit=False)
            if jobs and len(jobs) >= len(self.submitted) and all(
                    j["state"] in FINAL and not _failed_by(j) for j in jobs):
                break
            time.sleep(0.2)
        wall = time.monotonic() - t0
        self.watch_children(jobs, final=True)
        if self.api:
            self.api.close()
        self.watch.close()
        code = self.hostd.stop()
        if code != 0:
            self.notes.append(f"hostd exited {code} at the end")
        self.sim.stop()
        self.broker.stop()
        return self.check(wall)

    # ------------------------------------------------------------------ the verdict
    def check(self, wall: float) -> dict:
        data = self.work / "data"
        store = JobStore(data / "jobs.sqlite")
        jobs = store.list(limit=100_000)
        states = Counter(j.state for j in jobs)
        frames = lost = duplicated = inconsistent = bad_datasets = trained = trained_ok = 0
        problems: list[str] = []
        for job in jobs:
            rows = [r for r in store.frames(job.id) if r.written]
            files = [r.file for r in rows]
            if len(set(files)) != len(files) or len({r.index for r in rows}) != len(rows):
                duplicated += len(files) - len(set(files))
                problems.append(f"{job.id}: a frame recorded twice")
            if job.written != len(rows):
                inconsistent += 1
                problems.append(f"{job.id}: written {job.written} but {len(rows)} frame rows")
            for r in rows:
                path = job.scan_dir / r.file
                if not path.is_file() or sha256_file(path) != r.sha256:
                    lost += 1
                    problems.append(f"{job.id}: {r.file} missing or changed")
            images = job.scan_dir / "images"
            on_disk = {p.name for p in images.iterdir()} if images.is_dir() else set()
            # A leftover temp file is counted once, below, not as a stray image too.
            stray = {n for n in on_disk - {Path(f).name for f in files}
                     if not (n.startswith(".") and n.endswith(".tmp"))}
            duplicated += len(stray)
            if stray:
                problems.append(f"{job.id}: images the store does not know: {sorted(stray)[:3]}")
            frames += len(rows)
            if _trains(job.request):  # known by its request: a start whose ack was lost counts too
                trained += 1
                wrong = _check_trained(job, self.args.train_steps, job.request["train"].get("export", True))
                trained_ok += wrong is None
                if wrong:
                    problems.append(f"{job.id} (training): {wrong}")
            if job.state == "done":
                try:
                    ds = load_dataset(job.scan_dir)
                    if not ds.complete or len(ds.frames) != job.total:
                        raise DatasetError(f"{len(ds.frames)} of {job.total} frames")
                except DatasetError as exc:
                    bad_datasets += 1
                    problems.append(f"{job.id}: dataset does not verify: {exc}")
        temp = [str(p) for p in data.rglob("*.tmp")]
        orphans = _processes_naming(str(data), str(self.work / "broker"), self.rig_id)
        unfinished = sum(n for s, n in states.items() if s not in FINAL)
        # A job a full disk or the camera failed was to be resumed: left failed, it is unfinished too.
        unfinished += sum(1 for j in jobs if _failed_by({"state": j.state, "error": j.error}))
        return {
            "seed": self.args.seed, "wall_s": round(wall, 1), "time_scale": self.args.time_scale,
            "rig_hours": round(wall * self.args.time_scale / 3600, 2),
            "faults": dict(self.faults), "faults_total": sum(self.faults.values()),
            "recovery_s": {k: {"median": round(statistics.median(v), 2),
                               "max": round(max(v), 2), "n": len(v)}
                           for k, v in self.recovery.items()},
            "unrecovered_at_end": len(self.pending),
            "jobs": dict(states), "jobs_total": len(jobs), "unfinished": unfinished,
            "resumes": dict(self.resumes),
            "training": {"jobs": trained, "verified": trained_ok,
                         "children_outlived": len(self.outlived),
                         "kills_unfired": sorted(self.armed)},
            "camera": _camera_log(data / "hostd-soak.log"), "frames": frames, "lost": lost,
            "duplicated": duplicated, "inconsistent": inconsistent, "bad_datasets": bad_datasets,
            "temp_files": len(temp), "orphans": len(orphans), "hostd_starts": self.hostd.starts,
            "notes": self.notes, "problems": (self.outlived + problems)[:20], "skipped": self.skipped,
            "ok": not (lost or duplicated or inconsistent or bad_datasets or temp or orphans
                       or unfinished or self.notes or self.outlived or self.armed
                       or trained_ok != trained),
        }


def _trains(request: dict) -> bool:
    """Whether a job's start request asked for a training (the soak's training jobs)."""
    return isinstance(request, dict) and isinstance(request.get("train"), dict)


def _stage_state(job: dict, name: str) -> str | None:
    return next((s["state"] for s in job.get("stages", []) if s["name"] == name), None)


def _check_trained(job, steps: int, export: bool = True) -> str | None:
    """What is wrong with a training job at the end, or None: its stages, its run folder, its
    step count, its ONNX files (each run by onnxruntime on a few rays, finite; with `export`)."""
    import numpy as np
    import onnxruntime as ort

    states = {s.name: s.state for s in job.stages}
    want = {**TRAINED_STAGES, "export": "done" if export else "skipped"}
    if job.state != "done" or {n: states.get(n, "skipped") for n in want} != want:
        return f"ended {job.state} with stages {states} ({job.error})"
    if job.run_dir is None or not (job.run_dir / "checkpoint.json").is_file():
        return f"no run folder with a checkpoint at {job.run_dir}"
    step = job.stage("train").result.get("step")
    if step != steps:
        return f"trained {step} steps, not {steps}"
    if not export:
        return None
    onnx = job.stage("export").result.get("onnx") or {}
    if not onnx:
        return "the export names no ONNX file"
    rays = {"origins": np.tile(np.float32([[0, 0, 0.6]]), (4, 1)),
            "directions": np.tile(np.float32([[0, 0, -1]]), (4, 1))}
    for name, path in onnx.items():
        if Path(path).parent != job.run_dir / "onnx" or not Path(path).is_file():
            return f"ONNX {name} {path} is not in {job.run_dir / 'onnx'}"
        try:
            session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
            rgb = session.run(["rgb"], rays)[0]
        except Exception as exc:  # a file cut short by the kill would not load
            return f"ONNX {name} {path} does not run: {str(exc)[:200]}"
        if rgb.shape != (4, 3) or not np.isfinite(rgb).all():
            return f"ONNX {name} gives {rgb.shape} or non-finite colours"
    return None


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def radiance_children(pid: int, stage: str) -> list[int]:
    """hostd's `python -m radiance <stage> ...` children."""
    out = []
    for task in Path("/proc").glob("[0-9]*"):
        try:
            ppid = int((task / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (task / "cmdline").read_bytes().split(b"\0") if ppid == pid else []
        except (OSError, ValueError, IndexError):
            continue
        if b"radiance" in cmd and stage.encode() in cmd:
            out.append(int(task.name))
    return out


def _camera_log(log: Path) -> dict[str, int]:
    """What hostd's log says it did about the camera: grabs retried, poses where the camera
    answered again, captures failed because it did not."""
    out = {"retried": 0, "answered_again": 0, "failed": 0}
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return out
    for line in lines:
        if "camera gave no frame" in line and "trying again" in line:
            out["retried"] += 1
        elif "answered again after" in line:
            out["answered_again"] += 1
        elif ": failed (camera " in line and "not answering" in line:
            out["failed"] += 1
    return out


def _processes_naming(*needles: str) -> list[int]:
    """Live processes whose command line holds one of `needles` (ours: nobody else's has them),
    the soak itself and whatever started it left out."""
    ours, pid = set(), os.getpid()
    while pid > 1:
        ours.add(pid)
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            break
    out = []
    for task in Path("/proc").glob("[0-9]*"):
        try:
            cmd = (task / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (task / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if int(task.name) not in ours and state != "Z" and any(n in cmd for n in needles):
            out.append(int(task.name))
    return out


def print_table(r: dict) -> None:
    print(f"soak: seed {r['seed']}, {r['wall_s']:.0f} s at time scale {r['time_scale']:g} = "
          f"{r['rig_hours']} rig-hours, {r['faults_total']} faults, hostd started "
          f"{r['hostd_starts']} times")
    print(f"| fault | injected | recovered (next frame; a stage kill: the stage done) median / max s |")
    print("| --- | --- | --- |")
    for kind in FAULTS:
        if kind not in r["faults"]:
            continue
        rec = r["recovery_s"].get(kind)
        shown = f"{rec['median']} / {rec['max']} ({rec['n']})" if rec else "-"
        print(f"| {LABELS[kind]} | {r['faults'][kind]} | {shown} |")
    jobs = ", ".join(f"{n} {s}" for s, n in sorted(r["jobs"].items()))
    print(f"jobs: {r['jobs_total']} ({jobs}); resumed {sum(r['resumes'].values())} times; "
          f"frames {r['frames']}")
    tr = r["training"]
    if tr["jobs"]:
        print(f"training: {tr['jobs']} jobs trained and exported, {tr['verified']} verified (stages "
              f"done, run folder, ONNX files run), radiance children outliving their hostd "
              f"{tr['children_outlived']}" + (f", kills never fired: {tr['kills_unfired']}"
                                              if tr["kills_unfired"] else ""))
    if any(k.startswith("camera") for k in r["faults"]):
        cam = r["camera"]
        print(f"camera: hostd retried {cam['retried']} grabs, the camera answered again at "
              f"{cam['answered_again']} poses, {cam['failed']} captures failed naming it "
              f"(resumed {r['resumes'].get('failed (camera)', 0)} times)")
    print(f"lost {r['lost']}, duplicated {r['duplicated']}, store inconsistent {r['inconsistent']}, "
          f"datasets failing {r['bad_datasets']}, unfinished {r['unfinished']}, "
          f"temp files {r['temp_files']}, orphan processes {r['orphans']}")
    for kind, why in r["skipped"].items():
        print(f"not injected: {LABELS[kind]} ({why})")
    for line in r["notes"] + r["problems"]:
        print(f"  ! {line}")
    print("PASS" if r["ok"] else "FAIL")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=600.0, help="wall time with faults")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--time-scale", type=float, default=50.0)
    p.add_argument("--views", type=int, default=12, help="views per scan")
    p.add_argument("--depth", type=int, default=2, help="jobs kept queued or running")
    p.add_argument("--mean-gap", type=float, default=2.5, help="mean seconds between faults")
    p.add_argument("--faults", default=",".join(FAULTS), help="kinds to draw from")
    p.add_argument("--drain", type=float, default=120.0, help="seconds for jobs to end after")
    p.add_argument("--scans-size", default="256m",
                   help="size of the scans folder's tmpfs, the disk that disk_full fills (a 600 s run writes ~100 MB)")
    p.add_argument("--train-every", type=int, default=4,
                   help="every Nth job trains and exports (with the training faults)")
    p.add_argument("--train-steps", type=int, default=20, help="steps of a training job")
    p.add_argument("--export-args", default=EXPORT_ARGS, help="radiance export options of a training job")
    p.add_argument("--no-export", dest="export", action="store_false",
                   help="training jobs do not export (export_kill9 then never fires)")
    p.add_argument("--kill-within", type=float, default=5.0,
                   help="a stage kill hits 0 to this many seconds into its child's life")
    p.add_argument("--work", help="folder for the run (default: a temp folder, removed)")
    p.add_argument("--keep", action="store_true", help="keep the temp folder")
    p.add_argument("--json", action="store_true", help="print the result as one JSON line")
    args = p.parse_args(argv)
    args.faults = list(dict.fromkeys(k for f in args.faults.split(",") if f.strip()
                                     for k in GROUPS.get(f.strip(), (f.strip(),))))
    unknown = sorted(set(args.faults) - set(FAULTS))
    if unknown:
        p.error(f"unknown fault {unknown[0]!r}; known: {', '.join(FAULTS + tuple(GROUPS))}")
    if not args.export and "export_kill9" in args.faults:
        p.error("export_kill9 needs training jobs that export: leave out --no-export, or the fault")
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="arcscan-soak-"))
    # A SIGTERM (a timeout around the run) still stops what the soak started.
    signal.signal(signal.SIGTERM, lambda sig, frame: sys.exit(128 + sig))
    soak = Soak(args, work)
    try:
        soak.start()
        result = soak.run()
    finally:
        for stop in (lambda: soak.hostd.stop(), lambda: soak.sim.stop(), soak.broker.stop):
            try:
                stop()
            except Exception:
                pass
        if soak.scans_mounted:  # after the check, which reads the scans
            unmount(soak.scans)
    if args.json:
        print(json.dumps(result))
    else:
        print_table(result)
    if not args.work and not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
