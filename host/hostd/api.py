"""hostd's job API, once: topics, ops and their fields, request validation, the ops as hostd
carries them out (JobApi), the client and `wait_for_job`, shared by the service, the CLI, the
demo and the tests.

Validation is pure (it reads the request, the pipeline defaults and the model catalogue, and
returns what to queue or raises ApiError); JobApi changes jobs only through the job store and
never moves the rig or starts a process.

Topics (JSON payloads; protocol/asyncapi.yaml and protocol/schemas/hostd-*.json specify them):
  arcscan/v1/hostd/cmd        {"id": "...", "op": "start"|"train"|"pause"|"resume"|"cancel"|"status"|"list", ...}
  arcscan/v1/hostd/ack        {"id": ..., "ok": true, ...} or {"id": ..., "ok": false, "err": "E_...", "msg": ...}
  arcscan/v1/hostd/progress   {"job", "stage", "phase", "state", "done", "total", "eta_s", ...}
  arcscan/v1/hostd/job/<id>   the job's latest record, stages included (retained)
  arcscan/v1/hostd/status     "online" / "offline" (retained; offline is the will)

A hostd with an id (`[hostd] id`) has the same topics under arcscan/v1/hostd/<id>/, so several
hostds share one broker; one without keeps the root above. A hostd refuses to start on a root
that a live hostd already serves (live_hostd).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import secrets
import ssl
import sys
import threading
import time
from typing import Any, Callable, Mapping


from hostd.config import MESH_FORMATS, MESH_RESOLUTIONS, POSES_INTRINSICS, hostd_id_problem
from hostd.errors import HostdError, shown
from hostd.jobs import FINAL, MAY_WRITE, Job, JobError, new_job_id
from hostd.mqttclient import new_client, tls_failure
from hostd.planner import PlanError, estimate_seconds, plan_scan

_log = logging.getLogger("hostd")

API_ROOT = "arcscan/v1/hostd"
TOPICS = ("cmd", "ack", "progress", "job/+", "status")
OPS = ("start", "train", "pause", "resume", "cancel", "status", "list")
ERRORS = ("E_PARSE", "E_ID", "E_OP", "E_FIELD", "E_PLAN", "E_JOB", "E_STATE", "E_EXISTS",
          "E_FAILED", "E_DISK", "E_INTERNAL")
# A request is a few hundred bytes; anything far larger is refused before it is parsed, so no
# request can cost much to read or be echoed back whole.
MAX_REQUEST_BYTES = 16384
MAX_ID_CHARS = 64
# Ops that change jobs: a repeated id of one gets its first ack again and is not carried out
# twice (QoS 1 redelivers). Reads are answered afresh.
CHANGING_OPS = ("start", "train", "pause", "resume", "cancel")
REMEMBERED_ACKS = 512
# The training settings a request may give (the `train` object of start, the top level of train).
TRAIN_KEYS = ("model", "minutes", "steps", "downscale", "set", "evaluate", "export", "mesh", "poses",
              "poses_intrinsics")
# How a training gets its poses: "rig" (the kinematic ones, no poses stage) or a refinement.
POSES_METHODS = ("rig", "colmap", "rig+colmap")
# The mesh settings a request may give (`"mesh": true` or an object of these).
MESH_KEYS = ("format", "resolution", "threshold")
# Fields each op may carry besides id and op.
FIELDS: dict[str, frozenset[str]] = {
    "start": frozenset({"views", "holdout", "arc", "table", "plan", "name", "train", "mesh", "poses"}),
    "train": frozenset({"scan", *TRAIN_KEYS}),
    "pause": frozenset({"job"}),
    "resume": frozenset({"job"}),
    "cancel": frozenset({"job"}),
    "status": frozenset({"job"}),
    "list": frozenset({"limit"}),
}
STAGES = ("capture", "train", "evaluate", "export", "mesh")
# Job states a waiting client stops at (queued and running go on).
END_STATES = ("done", "failed", "cancelled", "paused", "stopped")


def api_root(hostd_id: str | None = None) -> str:
    """The job API's root: API_ROOT, or API_ROOT/<id> for a hostd with an id."""
    if not hostd_id:
        return API_ROOT
    problem = hostd_id_problem(hostd_id)
    if problem:
        raise HostdError(f"hostd id {problem}")
    return f"{API_ROOT}/{hostd_id}"


def api_client_id(hostd_id: str | None = None) -> str:
    """The MQTT client id of the hostd serving the job API of `hostd_id` (the single root's
    without one): the same for every hostd on one root, so a broker lets only one connect."""
    api_root(hostd_id)  # the id's rule
    return f"hostd-api-{hostd_id}" if hostd_id else "hostd-api"


def api_topic(name: str, hostd_id: str | None = None) -> str:
    return f"{api_root(hostd_id)}/{name}"


class ApiError(HostdError):
    """A refused request: ``code`` goes on the ack as ``err``, ``msg`` names what was wrong."""

    def __init__(self, code: str, msg: str) -> None:
        super().__init__(f"{code}: {msg}")
        self.code, self.msg = code, msg


# ---------------------------------------------------------------- validation


def decode_request(payload: bytes) -> Any:
    """The JSON of one request, or ApiError(E_PARSE) for one too large, too deep or not JSON."""
    if len(payload) > MAX_REQUEST_BYTES:
        raise ApiError("E_PARSE", f"request is {len(payload)} bytes; at most {MAX_REQUEST_BYTES}")
    try:
        request = json.loads(payload)
        # A lone surrogate ("\ud800") is valid JSON but no text: it would fail deep inside
        # (SQLite, a file name) instead of here.
        json.dumps(request, ensure_ascii=False).encode("utf-8")
    except RecursionError:
        raise ApiError("E_PARSE", "request is nested too deeply") from None
    except UnicodeEncodeError:
        raise ApiError("E_PARSE", "request holds an unpaired UTF-16 surrogate "
                       "(\\ud800-\\udfff)") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ApiError("E_PARSE", f"request is not JSON: {exc}") from None
    return request


def request_id(request: Any) -> str | None:
    """The request's id when it is a valid one (a string of 1-64 characters), else None."""
    rid = request.get("id") if isinstance(request, dict) else None
    return rid if isinstance(rid, str) and 1 <= len(rid) <= MAX_ID_CHARS else None


def check_envelope(request: Any) -> str:
    """The op of a request whose fields are all known for it; ApiError otherwise."""
    if not isinstance(request, dict):
        raise ApiError("E_PARSE", "request must be a JSON object")
    rid = request.get("id")
    if rid is not None and request_id(request) is None:
        raise ApiError("E_ID", f"id must be a string of 1-{MAX_ID_CHARS} characters, got {shown(rid)}")
    if "op" not in request:
        raise ApiError("E_FIELD", f"op missing; one of {', '.join(OPS)}")
    op = request["op"]
    if op not in OPS:
        raise ApiError("E_OP", f"unknown op {shown(op, 32)}; one of {', '.join(OPS)}")
    extra = set(request) - {"id", "op"} - FIELDS[op]
    if extra:
        raise ApiError("E_FIELD", f"unknown field {shown(sorted(extra)[0])} for {op} "
                       f"(allowed: {', '.join(sorted(FIELDS[op])) or 'none'})")
    return op


def check_name(name: Any) -> str | None:
    """A scan folder name: letters, digits, - _ . only, never hidden; None when not given."""
    if name is None:
        return None
    if not isinstance(name, str) or not 1 <= len(name) <= 64:
        raise ApiError("E_FIELD", f"name {shown(name)} must be a string of 1-64 characters")
    if name.startswith(".") or not all(ch.isascii() and (ch.isalnum() or ch in "-_.") for ch in name):
        raise ApiError("E_FIELD", f"name {shown(name)} must be letters, digits, - _ . only, not "
                       "starting with a dot")
    return name


def _number(where: str, value: Any, integer: bool = False) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (
            isinstance(value, float) and not math.isfinite(value)):
        raise ApiError("E_FIELD", f"{where} must be a {'whole ' if integer else ''}number, got {shown(value)}")
    if integer and not float(value).is_integer():
        raise ApiError("E_FIELD", f"{where} must be a whole number, got {shown(value)}")
    return int(value) if integer else value


def _option_matches(default: Any, value: Any) -> bool:
    """Whether `value` has the type of the option's default (an int where a float goes is fine)."""
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if isinstance(default, str):
        return isinstance(value, str)
    if isinstance(default, list):
        return isinstance(value, list)
    return default is None or not isinstance(value, (dict,))


def _settings(value: Any, keys: tuple[str, ...], where: str) -> dict[str, Any] | None:
    """A settings field given as false (None: off), true or null (an empty object: the defaults)
    or an object of `keys`; ApiError(E_FIELD) for anything else."""
    if value is False:
        return None
    if value is None or value is True:
        return {}
    if not isinstance(value, dict):
        raise ApiError("E_FIELD", f"{where} must be true, false or an object of "
                       f"{', '.join(keys)}, got {shown(value)}")
    extra = set(value) - set(keys)
    if extra:
        raise ApiError("E_FIELD", f"unknown field {shown(sorted(extra)[0])} in {where} "
                       f"(allowed: {', '.join(keys)})")
    return value


def resolve_training(value: Any, defaults: Any, catalogue: Mapping[str, Any], where: str = "train"
                     ) -> dict[str, Any] | None:
    """The training settings a job runs with: `defaults` ([pipeline]) overridden by `value`
    (True/absent: the defaults; False: none; an object of TRAIN_KEYS). `catalogue` is
    radiance's models with their options (`python -m radiance models --json`)."""
    value = _settings(value, TRAIN_KEYS, where)
    if value is None:
        return None
    model = value.get("model", defaults.model)
    if not isinstance(model, str) or model not in catalogue:
        raise ApiError("E_FIELD", f"{where}.model {shown(model)} is not a model; one of "
                       f"{', '.join(catalogue)}")
    if "minutes" in value and "steps" in value:
        raise ApiError("E_FIELD", f"{where}: give minutes or steps, not both")
    out: dict[str, Any] = {"model": model}
    if "steps" in value:
        steps = _number(f"{where}.steps", value["steps"], integer=True)
        if steps < 1:
            raise ApiError("E_FIELD", f"{where}.steps must be at least 1, got {steps}")
        out["steps"] = steps
    else:
        minutes = _number(f"{where}.minutes", value.get("minutes", defaults.minutes))
        if not minutes > 0:
            raise ApiError("E_FIELD", f"{where}.minutes must be positive, got {minutes}")
        out["minutes"] = minutes
    downscale = _number(f"{where}.downscale", value.get("downscale", defaults.downscale), integer=True)
    if downscale < 1:
        raise ApiError("E_FIELD", f"{where}.downscale must be at least 1, got {downscale}")
    out["downscale"] = downscale
    options = value.get("set", {})
    if not isinstance(options, dict):
        raise ApiError("E_FIELD", f"{where}.set must be an object of model options, got {shown(options)}")
    known = catalogue[model].get("options", {})
    for key, option in options.items():
        if key not in known:
            raise ApiError("E_FIELD", f"{where}.set: model {shown(model)} has no option {shown(key)}; known: "
                           f"{', '.join(sorted(known))}")
        if not _option_matches(known[key], option):
            raise ApiError("E_FIELD", f"{where}.set.{key} must be like its default {shown(known[key])}, "
                           f"got {shown(option)}")
    out["set"] = dict(options)
    for flag in ("evaluate", "export"):
        chosen = value.get(flag, getattr(defaults, flag))
        if not isinstance(chosen, bool):
            raise ApiError("E_FIELD", f"{where}.{flag} must be true or false, got {shown(chosen)}")
        out[flag] = chosen
    asked = value.get("mesh")
    mesh = resolve_mesh(defaults.mesh if asked is None else asked, defaults, f"{where}.mesh")
    if mesh is not None:  # left out when off, so a job without a mesh reads as before
        out["mesh"] = mesh
    poses = value.get("poses", defaults.poses)
    if poses not in POSES_METHODS:
        raise ApiError("E_FIELD", f"{where}.poses must be one of {', '.join(POSES_METHODS)}, got {shown(poses)}")
    if poses != "rig":  # left out for the kinematic poses, as mesh is when off
        out["poses"] = poses
    fit = value.get("poses_intrinsics", defaults.poses_intrinsics)
    if fit not in POSES_INTRINSICS:
        raise ApiError("E_FIELD", f"{where}.poses_intrinsics must be one of {', '.join(POSES_INTRINSICS)}, "
                       f"got {shown(fit)}")
    if "poses_intrinsics" in value and (poses == "rig" or (poses == "colmap" and fit != "focal")):
        # Only rig+colmap fits the camera as told; COLMAP alone solves it its own way.
        raise ApiError("E_FIELD", f"{where}.poses_intrinsics needs a poses stage that fits the camera as told "
                       f"({where}.poses rig+colmap), not {where}.poses {shown(poses)}")
    # Left out for "focal": a record without the key was written when that was the default.
    if fit != "focal" and poses == "rig+colmap":
        out["poses_intrinsics"] = fit
    return out


def resolve_mesh(value: Any, defaults: Any, where: str = "mesh") -> dict[str, Any] | None:
    """The mesh a job writes after its export: None for false, else its format and resolution
    (and threshold, when given) with `defaults` ([pipeline] mesh_*) for what `value` leaves out."""
    value = _settings(value, MESH_KEYS, where)
    if value is None:
        return None
    fmt = value.get("format", defaults.mesh_format)
    if not isinstance(fmt, str) or fmt not in MESH_FORMATS:
        raise ApiError("E_FIELD", f"{where}.format {shown(fmt)} is not a mesh format; one of "
                       f"{', '.join(MESH_FORMATS)}")
    resolution = _number(f"{where}.resolution", value.get("resolution", defaults.mesh_resolution),
                         integer=True)
    low, high = MESH_RESOLUTIONS
    if not low <= resolution <= high:
        raise ApiError("E_FIELD", f"{where}.resolution must be {low}-{high} grid points, got {resolution}")
    out: dict[str, Any] = {"format": fmt, "resolution": resolution}
    threshold = value.get("threshold", defaults.mesh_threshold or None)
    if threshold is not None:
        threshold = _number(f"{where}.threshold", threshold)
        if not threshold > 0:
            raise ApiError("E_FIELD", f"{where}.threshold must be a positive density, got {threshold}")
        out["threshold"] = threshold
    return out


def stages_for(training: Mapping[str, Any] | None, capture: bool = True) -> dict[str, str]:
    """Each stage of a job and whether it runs ("pending") or not ("skipped")."""
    run = {"capture": capture, "train": training is not None,
           "evaluate": bool(training and training["evaluate"]),
           "export": bool(training and training["export"])}
    stages = {name: "pending" if run[name] else "skipped" for name in STAGES if name != "mesh"}
    # The poses stage is optional too: a job has it (before the training) only when it refines.
    if training and training.get("poses"):
        stages = {"capture": stages.pop("capture"), "poses": "pending", **stages}
    # The mesh stage is optional: a job has it only when it writes a mesh.
    if training and training.get("mesh"):
        stages["mesh"] = "pending"
    return stages


def validate_message(name: str, body: Any) -> None:
    """Check one message of topic `name` (cmd, ack, progress, job/<id>, status) against its JSON
    Schema in protocol/schemas (hostd-*.json); ProtocolError(E_MESSAGE) names the first fault."""
    from hostd.protocol import ProtocolError, validate

    if name == "cmd":
        op = body.get("op") if isinstance(body, dict) else None
        if op not in OPS:
            raise ProtocolError("E_MESSAGE", f"cmd: op {op!r} is not one of {', '.join(OPS)}")
        schema = f"hostd-cmd-{op}"
    elif name.startswith("job/"):
        schema = "hostd-job"
        if isinstance(body, dict) and body.get("job") != name[4:]:
            raise ProtocolError("E_MESSAGE", f"{name}: record of job {body.get('job')!r}")
    else:
        schema = {"ack": "hostd-ack", "progress": "hostd-progress", "status": "status"}.get(name)
        if schema is None:
            raise ProtocolError("E_MESSAGE", f"{API_ROOT}/{name} is not a hostd topic")
    validate(schema, body)


# ---------------------------------------------------------------- the ops, as hostd carries them out


class JobApi:
    """Carries out the ops: checks a request in full, then queues or changes jobs through the
    job store. `claims` (job id -> what a worker runs, with its JobControl) and `lock` are the
    service's; the callables give radiance's model list, the rig's limits and summary, a job's
    record, and wake the workers."""

    def __init__(self, store: Any, config: Any, models: Callable[[], Mapping[str, Any]],
                 limits: Callable[[], Any], rig_summary: Callable[[], dict[str, Any]],
                 record: Callable[[Any], dict[str, Any]], claims: dict[str, Any],
                 lock: threading.Lock, wake: Callable[[], None]) -> None:
        self.store, self.config = store, config
        self.models, self.limits, self.rig_summary, self.record = models, limits, rig_summary, record
        self.claims, self.lock, self.wake = claims, lock, wake

    def handle(self, request: Any) -> dict[str, Any]:
        """Validate and carry out one request; raises ApiError and then changes nothing."""
        op = check_envelope(request)
        return getattr(self, f"_op_{op}")(request)

    def _job_arg(self, request: dict[str, Any], required: bool = True, field_name: str = "job"
                 ) -> Job | None:
        job_id = request.get(field_name)
        if job_id is None:
            if required:
                raise ApiError("E_FIELD", f"{request['op']} needs {field_name} (a job id)")
            return None
        if not isinstance(job_id, str):
            raise ApiError("E_FIELD", f"{field_name} must be a job id string")
        if len(job_id) > MAX_ID_CHARS:  # no job has such an id; never echo it whole
            raise ApiError("E_JOB", f"no job {shown(job_id)}")
        try:
            return self.store.get(job_id)
        except JobError as exc:
            raise ApiError("E_JOB", str(exc)) from None

    def _training(self, value: Any, where: str) -> dict[str, Any] | None:
        if value is False or (value is None and not self.config.pipeline.train):
            return None
        return resolve_training(value, self.config.pipeline, self.models(), where)

    @staticmethod
    def _with_mesh(request: dict[str, Any]) -> Any:
        """start's `train`, with its top-level `mesh` and `poses` (shorthands for train.mesh and
        train.poses) folded in."""
        train = request.get("train")
        for key in ("mesh", "poses"):
            if key not in request:
                continue
            if train is False:
                raise ApiError("E_FIELD", f"{key} needs a training; leave out \"train\": false")
            if isinstance(train, dict) and key in train:
                raise ApiError("E_FIELD", f"give {key} once: at the top level or in train, not both")
            if train is not None and train is not True and not isinstance(train, dict):
                return train  # resolve_training names what is wrong with it
            train = {**(train if isinstance(train, dict) else {}), key: request[key]}
        return train

    def plan_start(self, request: Any) -> dict[str, Any]:
        """What `start` would queue (its poses, ETA and training), after the same checks;
        queues nothing. The web page's new-scan view draws it before the user starts."""
        if isinstance(request, dict):
            request = {**request, "op": "start"}
        check_envelope(request)
        _, plan, training, limits = self._start_plan(request)
        return {"poses": [p.to_dict() for p in plan.poses], "kind": plan.kind,
                "total": len(plan.poses), "holdout": plan.holdout_count,
                "estimate_s": round(self._estimate(plan, limits), 1), "train": training}

    def _estimate(self, plan: Any, limits: Any) -> float:
        return estimate_seconds(plan.poses, limits, (limits.arc_min, 0.0), 0.05,
                                self.config.rig.time_scale)

    def _start_plan(self, request: dict[str, Any]) -> tuple[str | None, Any, Any, Any]:
        plan_keys = {"views", "arc", "table", "plan"} & set(request)
        if not plan_keys:
            raise ApiError("E_FIELD", "start needs views (N views spread evenly), arc/table "
                           "ranges [min, max, step], or plan \"grid\" (the default 30-degree grid)")
        if "plan" in request and request["plan"] not in ("grid", "even"):
            raise ApiError("E_FIELD", f"plan must be \"grid\" or \"even\", got {shown(request['plan'])}")
        name = check_name(request.get("name"))
        plan_req = {k: v for k, v in request.items() if k in ("views", "holdout", "arc", "table")}
        if request.get("plan") == "even" and "views" not in plan_req:
            raise ApiError("E_FIELD", "plan \"even\" needs views")
        training = self._training(self._with_mesh(request), "train")
        limits = self.limits()
        try:
            plan = plan_scan(plan_req, limits, self.config.scan.arc_step, self.config.scan.table_step)
        except PlanError as exc:
            raise ApiError("E_PLAN", str(exc)) from None
        return name, plan, training, limits

    def _op_start(self, request: dict[str, Any]) -> dict[str, Any]:
        name, plan, training, limits = self._start_plan(request)
        plan_req = {k: v for k, v in request.items() if k in ("views", "holdout", "arc", "table")}
        job_id = new_job_id()
        scan_dir = self.config.scans_dir / (name or job_id)
        stored = plan_req | ({"name": name} if name else {}) | {"train": training}
        with self.lock:
            # A queued, running or resumable job writes there too, though the folder may not
            # exist yet: two jobs in one folder overwrite each other's frames.
            writers = self.store.scan_jobs_into(scan_dir, MAY_WRITE)
            if writers:
                raise ApiError("E_EXISTS", f"job {writers[0]} writes into scan folder {scan_dir}; "
                               "pick another name")
            if scan_dir.exists() and any(scan_dir.iterdir()):
                raise ApiError("E_EXISTS", f"scan folder {scan_dir} already exists; pick another name")
            job = self.store.create("scan", stored, scan_dir, plan.poses, job_id=job_id,
                                    stages=stages_for(training),
                                    run_dir=self.config.runs_dir / job_id if training else None)
        estimate = self._estimate(plan, limits)
        _log.info("job %s queued: %d views (%d held out), about %.0fs%s", job.id, plan.train_count,
                 plan.holdout_count, estimate,
                 f", then {training['model']} training" if training else "")
        self.wake()
        return {"job": job.id, "total": job.total, "holdout": plan.holdout_count,
                "estimate_s": round(estimate, 1), "scan_dir": str(scan_dir),
                "run_dir": str(job.run_dir) if job.run_dir else None,
                "stages": [s.name for s in job.stages if s.state != "skipped"], "train": training}

    def _op_train(self, request: dict[str, Any]) -> dict[str, Any]:
        """Train (evaluate, export) the scan of an earlier job again, with other settings."""
        source = self._job_arg(request, field_name="scan")
        assert source is not None
        capture = source.stage("capture")
        if capture is None or capture.state != "done" or not (source.scan_dir / "transforms.json").is_file():
            raise ApiError("E_STATE", f"job {source.id} has no finished scan to train on "
                           f"(capture {capture.state if capture else 'absent'})")
        settings = {k: v for k, v in request.items() if k not in ("id", "op", "scan")}
        training = resolve_training(settings, self.config.pipeline, self.models(), "train")
        assert training is not None
        job_id = new_job_id()
        with self.lock:
            job = self.store.create("train", {"scan": source.id, "train": training}, source.scan_dir,
                                    [], job_id=job_id, stages=stages_for(training, capture=False),
                                    run_dir=self.config.runs_dir / job_id)
        _log.info("job %s queued: %s training on the scan of %s", job.id, training["model"], source.id)
        self.wake()
        return {"job": job.id, "total": 0, "scan_dir": str(job.scan_dir), "run_dir": str(job.run_dir),
                "stages": [s.name for s in job.stages if s.state != "skipped"], "train": training}

    def _op_pause(self, request: dict[str, Any]) -> dict[str, Any]:
        job = self._job_arg(request)
        assert job is not None
        with self.lock:
            claim = self.claims.get(job.id)
            if claim is not None:
                claim.control.pause.set()
                return {"job": job.id, "state": "pausing", "stage": claim.stage}
            job = self.store.get(job.id)
            if job.state not in ("queued", "running"):
                raise ApiError("E_STATE", f"job {job.id} is {job.state}; only a queued or "
                               "running job can be paused")
            job = self.store.set_state(job.id, "paused", "paused on request")
        return {"job": job.id, "state": job.state}

    def _op_resume(self, request: dict[str, Any]) -> dict[str, Any]:
        job = self._job_arg(request)
        assert job is not None
        with self.lock:
            job = self.store.get(job.id)
            if job.state not in ("paused", "stopped", "failed") or job.id in self.claims:
                raise ApiError("E_STATE", f"job {job.id} is {job.state}; only a paused, stopped "
                               "or failed job can be resumed")
            job = self.store.resume(job.id)
        self.wake()
        return {"job": job.id, "state": job.state}

    def _op_cancel(self, request: dict[str, Any]) -> dict[str, Any]:
        job = self._job_arg(request)
        assert job is not None
        with self.lock:
            claim = self.claims.get(job.id)
            if claim is not None:
                claim.control.cancel.set()
                return {"job": job.id, "state": "cancelling", "stage": claim.stage}
            job = self.store.get(job.id)
            if job.state in FINAL:
                raise ApiError("E_STATE", f"job {job.id} is already {job.state}")
            job = self.store.cancel(job.id)
        return {"job": job.id, "state": job.state}

    def _op_status(self, request: dict[str, Any]) -> dict[str, Any]:
        job = self._job_arg(request, required=False)
        rig = self.rig_summary()
        if job is not None:
            return {"job": self.record(job), "rig": rig}
        with self.lock:
            running = {job_id: claim.stage for job_id, claim in self.claims.items()}
        capture = next((j for j, s in running.items() if s == "capture"), None)
        return {"running": capture, "busy": running,
                "jobs": [self.record(j) for j in self.store.list(10)], "rig": rig}

    def _op_list(self, request: dict[str, Any]) -> dict[str, Any]:
        limit = request.get("limit", 50)
        if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= 1000:
            raise ApiError("E_FIELD", f"limit must be an integer in [1, 1000], got {shown(limit)}")
        return {"jobs": [self.record(j) for j in self.store.list(limit)]}


# ---------------------------------------------------------------- client


class ApiClient:
    """Requests to hostd with ids, matched to their acks; progress messages and job records to
    callbacks (`on_message` sees every message, as (topic name, decoded body))."""

    def __init__(self, host: str, port: int, username: str | None = None,
                 password: str | None = None, source: str = "", tls_ca: str | None = None,
                 hostd_id: str | None = None) -> None:
        self.host, self.port, self.source = host, port, source
        # The job API of the hostd with this id (arcscan/v1/hostd/<id>/...), or the single root.
        self.hostd_id = hostd_id or None
        self.root = api_root(self.hostd_id)
        self._cond = threading.Condition()
        self._acks: dict[str, dict[str, Any]] = {}
        self._ids = itertools.count(1)
        self._prefix = secrets.token_hex(3)
        self.hostd_status: str | None = None
        self.on_progress: Callable[[dict[str, Any]], None] | None = None
        self.on_job: Callable[[dict[str, Any]], None] | None = None
        self.on_message: Callable[[str, Any], None] | None = None
        self._client = new_client(f"arcscan-cli-{self._prefix}", tls_ca=tls_ca)
        self._tls = tls_ca is not None
        if username:
            self._client.username_pw_set(username, password)
        self._client.on_connect = self._on_connect
        self._client.on_message = self._on_message
        # A hostd restarted on the same data dir comes back on the same port: follow it.
        self._client.reconnect_delay_set(min_delay=0.1, max_delay=2)
        self._connected = False
        self._refused: str | None = None

    def _on_connect(self, c, userdata, flags, reason_code, properties) -> None:
        if reason_code.is_failure:
            with self._cond:
                self._refused = str(reason_code)
                self._cond.notify_all()
            return
        for name in ("ack", "progress", "status", "job/+"):
            c.subscribe(f"{self.root}/{name}", qos=1)
        with self._cond:
            self._connected = True
            self._cond.notify_all()

    def _on_message(self, c, userdata, msg) -> None:
        name = msg.topic[len(self.root) + 1:]
        if name == "status":
            text = msg.payload.decode(errors="replace")
            with self._cond:
                self.hostd_status = text
                self._cond.notify_all()
            if self.on_message:
                self.on_message(name, text)
            return
        try:
            body = json.loads(msg.payload)
        except ValueError:
            return
        if self.on_message:
            self.on_message(name, body)
        if name == "ack" and isinstance(body, dict) and isinstance(body.get("id"), str):
            with self._cond:
                self._acks[body["id"]] = body
                self._cond.notify_all()
        elif name == "progress" and self.on_progress:
            self.on_progress(body)
        elif name.startswith("job/") and self.on_job:
            self.on_job(body)

    def connect(self, timeout: float = 5.0) -> "ApiClient":
        if self._connected:
            return self
        try:
            self._client.connect(self.host, self.port, keepalive=10)
        except ssl.SSLError as exc:  # before OSError, which it is: the broker is there, TLS failed
            raise HostdError(f"TLS with the broker at {self.host}:{self.port} failed ({tls_failure(exc)}); "
                             f"check --tls-ca (the broker's CA or self-signed certificate) and that the port "
                             f"is its TLS listener") from None
        except OSError as exc:
            raise HostdError(f"cannot reach the broker at {self.host}:{self.port} ({exc.strerror or exc}); "
                             f"is `hostd run` running? (address from {self.source or 'flags'})") from None
        self._client.loop_start()
        with self._cond:
            self._cond.wait_for(lambda: self._connected or self._refused, timeout)
        if self._refused:
            self.close()
            raise HostdError(f"broker at {self.host}:{self.port} refused the connection: "
                             f"{self._refused}; check --username and --password-file")
        if not self._connected:
            self.close()
            hint = "" if self._tls else " (a TLS listener answers no plain client: give --tls-ca)"
            raise HostdError(f"broker at {self.host}:{self.port} did not accept the connection{hint}")
        return self

    def close(self) -> None:
        self._client.disconnect()
        self._client.loop_stop()

    def __enter__(self) -> "ApiClient":
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, op: str, timeout: float = 10.0, **fields: Any) -> dict[str, Any]:
        """Send one request; return the ack body, or raise HostdError with hostd's message."""
        rid = f"c{self._prefix}{next(self._ids)}"
        self._client.publish(f"{self.root}/cmd", json.dumps({"id": rid, "op": op, **fields}), qos=1)
        with self._cond:
            if not self._cond.wait_for(lambda: rid in self._acks, timeout):
                hint = " (hostd is offline)" if self.hostd_status == "offline" else ""
                who = f"hostd {self.hostd_id!r} ({self.root}/)" if self.hostd_id else "hostd"
                raise HostdError(f"no answer from {who} on {self.host}:{self.port} in {timeout:g}s"
                                 f"{hint}: is `hostd run` running"
                                 f"{' with that [hostd] id' if self.hostd_id else ''}?")
            ack = self._acks.pop(rid)
        if not ack.get("ok"):
            raise HostdError(f"hostd refused {op}: {ack.get('err')}: {ack.get('msg')}")
        return ack


def live_hostd(host: str, port: int, root: str, username: str | None = None,
               password: str | None = None, tls_ca: str | None = None, wait: float = 5.0,
               settle: float = 0.0) -> str | None:
    """Why a hostd may not serve the job API at `root` on this broker: a live hostd already
    does (its retained status is `online` and it answers a status request within `wait` s);
    None when none does, or when the broker cannot be asked (hostd's own connection says why).
    A retained `online` that nobody answers (left by a broker that lost its clients' wills) is
    no holder. `settle`: how much longer to wait for an `offline` status to become `online` (the
    will of a connection the broker has just replaced, then the new hostd's `online`)."""
    token = secrets.token_hex(4)
    cond = threading.Condition()
    seen: dict[str, Any] = {"subscribed": False, "status": None, "answered": False, "failed": False}
    client = new_client(f"hostd-probe-{token}", tls_ca=tls_ca)
    if username:
        client.username_pw_set(username, password)

    def on_connect(c, userdata, flags, reason_code, properties) -> None:
        if reason_code.is_failure:
            with cond:
                seen["failed"] = True
                cond.notify_all()
            return
        c.subscribe([(f"{root}/status", 1), (f"{root}/ack", 1)])

    def on_subscribe(c, userdata, mid, reason_codes, properties) -> None:
        with cond:
            seen["subscribed"] = True
            cond.notify_all()

    def on_message(c, userdata, msg) -> None:
        with cond:
            if msg.topic == f"{root}/status":
                seen["status"] = msg.payload.decode(errors="replace")
            else:
                try:
                    body = json.loads(msg.payload)
                except ValueError:
                    return
                if isinstance(body, dict) and body.get("id") == f"probe-{token}":
                    seen["answered"] = True
            cond.notify_all()

    client.on_connect, client.on_subscribe, client.on_message = on_connect, on_subscribe, on_message
    try:
        client.connect(host, port, keepalive=10)
    except (OSError, ssl.SSLError):
        return None
    client.loop_start()
    try:
        with cond:
            if not cond.wait_for(lambda: seen["subscribed"] or seen["failed"], wait):
                return None
            if seen["failed"]:
                return None
            # The broker sends a retained message right behind the SUBACK; give it a moment.
            cond.wait_for(lambda: seen["status"] is not None, 0.5)
            if settle > 0 and seen["status"] == "offline":
                cond.wait_for(lambda: seen["status"] == "online", settle)
            if seen["status"] != "online":
                return None
        client.publish(f"{root}/cmd", json.dumps({"id": f"probe-{token}", "op": "status"}), qos=1)
        with cond:
            if not cond.wait_for(lambda: seen["answered"], wait):
                _log.info("%s/status says online but nothing answered a status request in %gs; "
                          "taking the job API root", root, wait)
                return None
        return (f"another hostd already serves the job API at {root}/ on the broker {host}:{port} "
                f"(its status is online and it answered a status request); give this one its own "
                f"[hostd] id (hostd run --hostd-id ID) or stop that one first")
    finally:
        client.disconnect()
        client.loop_stop()


# ---------------------------------------------------------------- waiting with bars


def fmt_eta(seconds: Any) -> str:
    if not isinstance(seconds, (int, float)):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 60}:{seconds % 60:02d}"


class _StageBars:
    """One tqdm bar per stage that runs, each made when its stage first reports."""

    UNITS = {"capture": "view", "train": "s", "evaluate": "stage", "export": "stage", "mesh": "stage"}

    def __init__(self, job_id: str, show: bool) -> None:
        self.job_id, self.show = job_id, show
        self.bars: dict[str, Any] = {}

    def bar(self, stage: str, total: Any, unit: str | None = None) -> Any:
        from tqdm import tqdm

        if stage not in self.bars:
            # Bars of earlier stages are closed first, so each stays on its own finished line.
            for other in list(self.bars):
                self.close(other)
            self.bars[stage] = tqdm(total=total, unit=unit or self.UNITS.get(stage, "it"),
                                    desc=f"{stage} {self.job_id}", disable=not self.show,
                                    file=sys.stderr, dynamic_ncols=True)
        return self.bars[stage]

    def update(self, info: Mapping[str, Any]) -> None:
        stage = info.get("stage") or "capture"
        if stage in self.bars and self.bars[stage] is None:
            return  # closed
        total = info.get("total")
        bar = self.bar(stage, total if isinstance(total, (int, float)) else None, info.get("unit"))
        if isinstance(total, (int, float)) and bar.total != total:
            bar.total = total
        if isinstance(info.get("done"), (int, float)):
            bar.n = info["done"]
        parts = [str(info.get("phase", stage))]
        if "psnr" in info and isinstance(info["psnr"], (int, float)):
            parts.append(f"psnr {info['psnr']:.2f} dB")
        if "eta_s" in info:
            parts.append(f"eta {fmt_eta(info['eta_s'])}")
        if info.get("state") not in (None, "running"):
            parts.append(str(info["state"]))
        if info.get("state") == "done" and bar.total:
            bar.n = bar.total
        bar.set_postfix_str(", ".join(parts), refresh=False)
        bar.refresh()
        if info.get("state") == "done":
            self.close(stage)

    def close(self, stage: str) -> None:
        bar = self.bars.get(stage)
        if bar is not None:
            bar.close()
            self.bars[stage] = None

    def close_all(self) -> None:
        for stage in list(self.bars):
            self.close(stage)


def wait_for_job(api: ApiClient, job_id: str, total: int | None = None, timeout: float | None = None,
                 show: bool = True) -> dict[str, Any]:
    """Block until the job reaches an end state (END_STATES); one progress bar per stage, with
    its ETA, on stderr. Returns the job's record."""
    ended = threading.Event()
    bars = _StageBars(job_id, show)
    lock = threading.Lock()

    def progress(info: dict[str, Any]) -> None:
        if isinstance(info, dict) and info.get("job") == job_id:
            with lock:
                bars.update(info)

    def job(record: dict[str, Any]) -> None:
        # The retained job record ends the wait, also for a job that ended before we subscribed.
        if isinstance(record, dict) and record.get("job") == job_id and record.get("state") in END_STATES:
            ended.set()

    api.on_progress, api.on_job = progress, job
    deadline = None if timeout is None else time.monotonic() + timeout
    try:
        while not ended.wait(2.0):
            # Also ask now and then, in case a message was lost while the broker restarted.
            try:
                job(api.request("status", timeout=5.0, job=job_id)["job"])
            except HostdError:
                pass
            if deadline and time.monotonic() > deadline:
                raise HostdError(f"job {job_id} did not end in {timeout:g}s")
        rec = api.request("status", timeout=10.0, job=job_id)["job"]
    finally:
        api.on_progress = api.on_job = None
        with lock:
            bars.close_all()
    return rec
