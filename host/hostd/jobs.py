"""The job store: every job, its stages and its planned frames, in SQLite (WAL) in the data dir.

A job is stages (capture -> train -> evaluate -> export, then mesh when asked), each with its
own state, times and result; every change of a job's or a stage's state is one transaction here, so what the runners
and the API see is always one consistent record. A job and its planned frames are written
before the rig moves, and a frame is marked written only after its image is on disk, so a hostd
killed at any instant resumes without losing or repeating a frame. It stores facts; it never
moves the rig, starts a process or touches image files.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from hostd.errors import HostdError

SCHEMA_VERSION = 2
# A job in one of these is picked up again after a restart.
ACTIVE = ("queued", "running")
STATES = ("queued", "running", "paused", "done", "failed", "cancelled", "stopped")
FINAL = ("done", "failed", "cancelled")
# A scan job in one of these may still write frames into its folder (a failed one can resume).
MAY_WRITE = ("queued", "running", "paused", "stopped", "failed")
STAGES = ("capture", "poses", "train", "evaluate", "export", "mesh")  # poses and mesh only in jobs that run them
STAGE_STATES = ("pending", "running", "done", "failed", "skipped")
# How a stage run ends, as the runner reports it: done and failed end the stage; paused,
# stopped and queued (hostd shutting down) leave it pending for a later resume; cancelled
# fails it and skips the rest.
OUTCOMES = ("done", "failed", "paused", "stopped", "queued", "cancelled", "skipped")
# Space the store keeps beside its database (`jobs.sqlite-reserve`) and gives up when the disk is
# full, so that the change recording why a job stopped still commits; restored at open and resume.
RESERVE_BYTES = 1 << 20

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id       TEXT PRIMARY KEY,
    kind     TEXT NOT NULL,
    state    TEXT NOT NULL,
    request  TEXT NOT NULL,
    scan_dir TEXT NOT NULL,
    created  REAL NOT NULL,
    updated  REAL NOT NULL,
    error    TEXT,
    total    INTEGER NOT NULL,
    run_dir  TEXT
);
CREATE TABLE IF NOT EXISTS stages (
    job_id   TEXT NOT NULL REFERENCES jobs(id),
    pos      INTEGER NOT NULL,
    name     TEXT NOT NULL,
    state    TEXT NOT NULL,
    started  REAL,
    ended    REAL,
    result   TEXT NOT NULL DEFAULT '{}',
    error    TEXT,
    PRIMARY KEY (job_id, name)
);
CREATE TABLE IF NOT EXISTS frames (
    job_id   TEXT NOT NULL REFERENCES jobs(id),
    idx      INTEGER NOT NULL,
    arc      REAL NOT NULL,
    tbl      REAL NOT NULL,
    holdout  INTEGER NOT NULL,
    file     TEXT,
    sha256   TEXT,
    info     TEXT,
    written  REAL,
    PRIMARY KEY (job_id, idx)
);
"""


class JobError(HostdError):
    """A job that does not exist or cannot make the requested change."""


@dataclass(frozen=True)
class Stage:
    name: str
    state: str
    started: float | None
    ended: float | None
    result: dict[str, Any]
    error: str | None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "state": self.state, "started": self.started,
                "ended": self.ended, "result": self.result, "error": self.error}


@dataclass(frozen=True)
class Job:
    id: str
    kind: str
    state: str
    request: dict[str, Any]
    scan_dir: Path
    created: float
    updated: float
    error: str | None
    total: int
    written: int
    run_dir: Path | None = None
    stages: tuple[Stage, ...] = ()

    def stage(self, name: str) -> Stage | None:
        return next((s for s in self.stages if s.name == name), None)

    def next_stage(self) -> Stage | None:
        """The stage to run next (pending, or running when hostd was killed during it)."""
        return next((s for s in self.stages if s.state in ("pending", "running")), None)

    def to_dict(self) -> dict[str, Any]:
        train = self.stage("train")
        evaluation = self.stage("evaluate")
        export = self.stage("export")
        mesh = self.stage("mesh")
        return {
            "job": self.id, "kind": self.kind, "state": self.state, "request": self.request,
            "scan_dir": str(self.scan_dir), "created": self.created, "updated": self.updated,
            "error": self.error, "total": self.total, "done": self.written,
            "run_dir": str(self.run_dir) if self.run_dir else None,
            "stages": [s.to_dict() for s in self.stages],
            # The figures and files a user asks for first, lifted out of the stages' results.
            "train_psnr": train.result.get("train_psnr") if train else None,
            "psnr": evaluation.result.get("psnr") if evaluation else None,
            "ssim": evaluation.result.get("ssim") if evaluation else None,
            "onnx": export.result.get("onnx") if export else None,
            "mesh": ({"path": mesh.result["mesh"],
                      **{k: mesh.result.get(k) for k in ("format", "unit", "faces", "watertight")}}
                     if mesh and mesh.state == "done" and mesh.result.get("mesh") else None),
        }


@dataclass(frozen=True)
class FrameRow:
    job_id: str
    index: int
    arc: float
    table: float
    holdout: bool
    file: str | None
    sha256: str | None
    info: dict[str, Any] | None

    @property
    def written(self) -> bool:
        return self.sha256 is not None


class _JobIds:
    """Job ids, `YYYYMMDD-HHMMSS-xxxx` (UTC, 4 random hex digits), never the same twice in one
    process: two drawn in one second met 1 time in 65536 a pair, which a script's burst of
    starts hits (100 in a second: 7 %), and the second start then failed on the store."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._second, self._drawn = "", set()

    def new(self) -> str:
        with self._lock:
            while True:
                second = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
                if second != self._second:
                    self._second, self._drawn = second, set()
                if len(self._drawn) < 0x10000:
                    break
                time.sleep(0.01)  # every id of this second is taken
            while True:
                job_id = f"{second}-{secrets.token_hex(2)}"
                if job_id not in self._drawn:
                    self._drawn.add(job_id)
                    return job_id


new_job_id = _JobIds().new


def _disk_is_full(exc: BaseException) -> bool:
    return isinstance(exc, sqlite3.OperationalError) and "disk is full" in str(exc)


class JobStore:
    """SQLite in WAL mode; every change is one committed transaction (synchronous=FULL: the WAL
    is fsynced at every commit), so what a call returned survives a kill -9 of the process right
    after, and a power cut too. On a full disk a change that cannot commit gives up the store's
    reserve and is tried once more; if it still cannot, sqlite3's "database or disk is full"
    error is raised and the store holds what it held before the change."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        # Called with the job after every change of a job's or a stage's state (the service
        # publishes the record); a failing listener never undoes the change.
        self.listeners: list[Callable[[Job], None]] = []
        # Owner only: the store holds every request, and SQLite gives its -wal and -shm files
        # the database's own mode.
        try:
            os.close(os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600))
            for path in (self.path, Path(f"{self.path}-wal"), Path(f"{self.path}-shm")):
                if path.exists() and path.stat().st_mode & 0o077:
                    os.chmod(path, 0o600)  # a store made by an older hostd
        except OSError as exc:
            raise JobError(f"job store {self.path} cannot be created: {exc.strerror}") from None
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=10.0,
                                       isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.executescript(_SCHEMA)
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            if version == 1:
                self._upgrade_from_1()
            elif version == 0:
                self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            elif version != SCHEMA_VERSION:
                raise JobError(f"job store {self.path} has schema {version}, this hostd "
                               f"knows {SCHEMA_VERSION}: upgrade hostd")
        except sqlite3.DatabaseError as exc:
            raise JobError(f"job store {self.path} cannot be opened: {exc}") from None
        if not self.keep_reserve():
            log.warning("job store %s: no room for its %d-byte reserve; a full disk may leave a job's "
                        "end unrecorded", self.path, RESERVE_BYTES)

    @property
    def reserve_path(self) -> Path:
        return Path(f"{self.path}-reserve")

    def keep_reserve(self) -> bool:
        """Make sure the reserve exists (written, not sparse: it must hold real blocks); False
        when the disk has no room for it (any other failure is logged and passes)."""
        path = self.reserve_path
        if path.exists() and path.stat().st_size == RESERVE_BYTES:
            return True
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                from hostd.atomic import write_all

                write_all(fd, os.urandom(RESERVE_BYTES))  # random: a compressing filesystem keeps it whole
                os.fsync(fd)
            finally:
                os.close(fd)
            return True
        except OSError as exc:
            try:
                path.unlink(missing_ok=True)
            except OSError:
                pass  # not a file we made: left alone
            log.warning("job store %s: cannot write its reserve: %s", self.path, exc.strerror)
            # Only a full disk counts: a store that may not write the file works on without it.
            return exc.errno not in (errno.ENOSPC, errno.EDQUOT)

    def _upgrade_from_1(self) -> None:
        """A version-1 store (scan jobs only, no stages): each job gets its capture stage."""
        self._db.execute("BEGIN IMMEDIATE")
        try:
            columns = [r[1] for r in self._db.execute("PRAGMA table_info(jobs)")]
            if "run_dir" not in columns:
                self._db.execute("ALTER TABLE jobs ADD COLUMN run_dir TEXT")
            for job_id, state in self._db.execute("SELECT id, state FROM jobs").fetchall():
                stage = {"done": "done", "failed": "failed", "cancelled": "skipped"}.get(state, "pending")
                self._db.execute("INSERT OR IGNORE INTO stages (job_id, pos, name, state) "
                                 "VALUES (?, 0, 'capture', ?)", (job_id, stage))
            self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _tx(self, statements: Iterable[tuple[str, Sequence[Any]]]) -> None:
        statements = list(statements)
        with self._lock:
            try:
                self._commit(statements)
            except sqlite3.OperationalError as exc:
                if not _disk_is_full(exc) or not self.reserve_path.exists():
                    raise
                self.reserve_path.unlink()
                log.error("job store %s: disk full; gave up its %d-byte reserve to commit a change "
                          "(free some space, then resume)", self.path, RESERVE_BYTES)
                self._commit(statements)

    def _commit(self, statements: list[tuple[str, Sequence[Any]]]) -> None:
        self._db.execute("BEGIN IMMEDIATE")
        try:
            for sql, args in statements:
                self._db.execute(sql, args)
            self._db.execute("COMMIT")
        except BaseException:
            # SQLite rolls back by itself on some errors (a full disk among them): a second
            # ROLLBACK would then hide the real error behind "no transaction is active".
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
            raise

    def _changed(self, job_id: str) -> Job:
        job = self.get(job_id)
        for listener in self.listeners:
            try:
                listener(job)
            except Exception:
                log.exception("job store listener failed")
        return job

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # ------------------------------------------------------------ jobs

    def create(self, kind: str, request: dict[str, Any], scan_dir: Path,
               poses: Sequence[Any], job_id: str | None = None,
               stages: Mapping[str, str] | None = None, run_dir: Path | None = None) -> Job:
        """Insert a queued job, its stages (name -> "pending" or "skipped", in order; default
        a capture only) and all its planned frames in one transaction."""
        job_id = job_id or new_job_id()
        stages = dict(stages or {"capture": "pending"})
        for name, state in stages.items():
            if name not in STAGES or state not in ("pending", "skipped"):
                raise JobError(f"stage {name!r} ({state!r}) is not one of {', '.join(STAGES)}, "
                               "pending or skipped")
        now = time.time()
        statements: list[tuple[str, Sequence[Any]]] = [(
            "INSERT INTO jobs (id, kind, state, request, scan_dir, created, updated, total, run_dir)"
            " VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?)",
            (job_id, kind, json.dumps(request), str(scan_dir), now, now, len(poses),
             str(run_dir) if run_dir else None),
        )]
        for pos, (name, state) in enumerate(stages.items()):
            statements.append(("INSERT INTO stages (job_id, pos, name, state) VALUES (?, ?, ?, ?)",
                               (job_id, pos, name, state)))
        for pose in poses:
            statements.append((
                "INSERT INTO frames (job_id, idx, arc, tbl, holdout) VALUES (?, ?, ?, ?, ?)",
                (job_id, pose.index, pose.arc, pose.table, int(pose.holdout)),
            ))
        try:
            self._tx(statements)
        except sqlite3.IntegrityError:
            raise JobError(f"job {job_id} already exists") from None
        return self._changed(job_id)

    _JOB_COLUMNS = ("SELECT j.id, j.kind, j.state, j.request, j.scan_dir, j.created, j.updated,"
                    " j.error, j.total, (SELECT COUNT(*) FROM frames f WHERE f.job_id = j.id"
                    " AND f.sha256 IS NOT NULL), j.run_dir FROM jobs j")

    def get(self, job_id: str) -> Job:
        rows = self._query(f"{self._JOB_COLUMNS} WHERE j.id = ?", (job_id,))
        if not rows:
            raise JobError(f"no job {job_id!r}")
        return self._job(rows[0])

    def _job(self, row: tuple) -> Job:
        stages = tuple(
            Stage(r[0], r[1], r[2], r[3], json.loads(r[4] or "{}"), r[5]) for r in self._query(
                "SELECT name, state, started, ended, result, error FROM stages WHERE job_id = ?"
                " ORDER BY pos", (row[0],)))
        return Job(row[0], row[1], row[2], json.loads(row[3]), Path(row[4]), row[5], row[6],
                   row[7], row[8], row[9], Path(row[10]) if row[10] else None, stages)

    def list(self, limit: int = 50, states: Sequence[str] | None = None) -> list[Job]:
        where, args = "", []
        if states:
            where = f"WHERE j.state IN ({','.join('?' * len(states))})"
            args = list(states)
        rows = self._query(f"{self._JOB_COLUMNS} {where} ORDER BY j.created DESC, j.id DESC LIMIT ?",
                           (*args, limit))
        return [self._job(r) for r in rows]

    def scan_jobs_into(self, scan_dir: Path, states: Sequence[str]) -> list[str]:
        """Ids of the scan jobs in `states` that write into `scan_dir`."""
        rows = self._query(f"SELECT id FROM jobs WHERE kind = 'scan' AND scan_dir = ? AND state IN "
                           f"({','.join('?' * len(states))}) ORDER BY created", (str(scan_dir), *states))
        return [r[0] for r in rows]

    def active(self) -> list[Job]:
        """Jobs to run: queued or (after a crash) still marked running, oldest first."""
        return sorted(self.list(1000, ACTIVE), key=lambda j: (j.created, j.id))

    def set_state(self, job_id: str, state: str, error: str | None = None) -> Job:
        """The job's own state, stages untouched (pause or stop of a job that is not running)."""
        if state not in STATES:
            raise JobError(f"unknown job state {state!r}")
        self.get(job_id)
        self._tx([self._job_update(job_id, state, error)])
        return self._changed(job_id)

    @staticmethod
    def _job_update(job_id: str, state: str, error: str | None) -> tuple[str, Sequence[Any]]:
        return ("UPDATE jobs SET state = ?, error = ?, updated = ? WHERE id = ?",
                (state, error, time.time(), job_id))

    # ------------------------------------------------------------ stages

    def _stage(self, job_id: str, name: str) -> tuple[Job, Stage]:
        job = self.get(job_id)
        stage = job.stage(name)
        if stage is None:
            raise JobError(f"job {job_id} has no {name} stage")
        return job, stage

    def stage_start(self, job_id: str, name: str, result: Mapping[str, Any] | None = None) -> Job:
        """The stage runs (again, after a restart or a resume); the job is running."""
        _, stage = self._stage(job_id, name)
        merged = {**stage.result, **(result or {})}
        self._tx([
            ("UPDATE stages SET state = 'running', started = ?, ended = NULL, error = NULL,"
             " result = ? WHERE job_id = ? AND name = ?",
             (time.time(), json.dumps(merged), job_id, name)),
            self._job_update(job_id, "running", None),
        ])
        return self._changed(job_id)

    def stage_update(self, job_id: str, name: str, result: Mapping[str, Any]) -> Job:
        """Merge `result` into a stage's result (figures known before it ends)."""
        _, stage = self._stage(job_id, name)
        self._tx([("UPDATE stages SET result = ? WHERE job_id = ? AND name = ?",
                   (json.dumps({**stage.result, **result}), job_id, name))])
        return self.get(job_id)

    def stage_end(self, job_id: str, name: str, outcome: str, error: str | None = None,
                  result: Mapping[str, Any] | None = None) -> Job:
        """How one run of a stage ended, and what that makes of the job, in one transaction:

        done: the stage is done; the job is done when no stage is left, else queued for the next.
        skipped: the stage could not do its work (`error` says why) and the job goes on as done.
        failed: the stage failed with `error`; the job failed, every earlier stage's output kept.
        paused / stopped / queued: the stage is pending again (it resumes), the job is so.
        cancelled: the stage failed ("cancelled on request"), later ones skipped, job cancelled.
        """
        if outcome not in OUTCOMES:
            raise JobError(f"unknown stage outcome {outcome!r}; one of {', '.join(OUTCOMES)}")
        job, stage = self._stage(job_id, name)
        now = time.time()
        merged = json.dumps({**stage.result, **(result or {})})
        later = [s.name for s in job.stages[job.stages.index(stage) + 1:] if s.state == "pending"]
        statements: list[tuple[str, Sequence[Any]]] = []

        def set_stage(state: str, ended: float | None, err: str | None) -> None:
            statements.append(("UPDATE stages SET state = ?, ended = ?, error = ?, result = ?"
                               " WHERE job_id = ? AND name = ?",
                               (state, ended, err, merged, job_id, name)))

        if outcome == "done":
            set_stage("done", now, None)
            statements.append(self._job_update(job_id, "queued" if later else "done", None))
        elif outcome == "failed":
            set_stage("failed", now, error)
            statements.append(self._job_update(job_id, "failed", f"{name}: {error}"))
        elif outcome == "skipped":  # it could not do its work, and the job goes on without it
            set_stage("skipped", now, error)
            statements.append(self._job_update(job_id, "queued" if later else "done", None))
        elif outcome == "cancelled":
            set_stage("failed", now, error or "cancelled on request")
            statements += [("UPDATE stages SET state = 'skipped' WHERE job_id = ? AND name = ?",
                            (job_id, other)) for other in later]
            statements.append(self._job_update(job_id, "cancelled", error or "cancelled on request"))
        else:
            set_stage("pending", None, None)
            statements.append(self._job_update(job_id, outcome, error))
        self._tx(statements)
        return self._changed(job_id)

    def cancel(self, job_id: str, error: str = "cancelled on request") -> Job:
        """Cancel a job that is not running: its pending stages are skipped."""
        self.get(job_id)
        self._tx([("UPDATE stages SET state = 'skipped' WHERE job_id = ? AND state IN"
                   " ('pending', 'running')", (job_id,)),
                  self._job_update(job_id, "cancelled", error)])
        return self._changed(job_id)

    def resume(self, job_id: str) -> Job:
        """A paused, stopped or failed job is queued again; a failed stage runs again. Refused
        with a full disk's OSError (ENOSPC, naming the reserve) while the store cannot restore
        its reserve: the job would stop again at once."""
        self.get(job_id)
        if not self.keep_reserve():
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.reserve_path))
        self._tx([("UPDATE stages SET state = 'pending', error = NULL, ended = NULL"
                   " WHERE job_id = ? AND state = 'failed'", (job_id,)),
                  self._job_update(job_id, "queued", None)])
        return self._changed(job_id)

    # ------------------------------------------------------------ frames

    def frames(self, job_id: str) -> list[FrameRow]:
        rows = self._query(
            "SELECT job_id, idx, arc, tbl, holdout, file, sha256, info FROM frames"
            " WHERE job_id = ? ORDER BY idx", (job_id,))
        return [FrameRow(r[0], r[1], r[2], r[3], bool(r[4]), r[5], r[6],
                         json.loads(r[7]) if r[7] else None) for r in rows]

    def frame_written(self, job_id: str, index: int, file: str, sha256: str,
                      info: dict[str, Any]) -> None:
        """Record a frame whose image is already on disk (atomically written)."""
        self._tx([(
            "UPDATE frames SET file = ?, sha256 = ?, info = ?, written = ? WHERE job_id = ? AND idx = ?",
            (file, sha256, json.dumps(info), time.time(), job_id, index),
        ), ("UPDATE jobs SET updated = ? WHERE id = ?", (time.time(), job_id))])

    def frame_forget(self, job_id: str, index: int) -> None:
        """Mark a frame to be captured again (its file was missing or did not verify)."""
        self._tx([("UPDATE frames SET file = NULL, sha256 = NULL, info = NULL, written = NULL"
                   " WHERE job_id = ? AND idx = ?", (job_id, index))])
