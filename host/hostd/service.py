"""`hostd run`: the service in the foreground, with its job API over MQTT (hostd.api).

It wires the layers together (broker, rig link, camera, job store, sequencer, the radiance
stage runner) and runs two queues: the rig captures one job while the CPU trains, evaluates and
exports another (at most `[pipeline] max_trainings` at once). It never moves the rig except
through the sequencer, never imports radiance (its stages are child processes), and a request
it refuses changes nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import paho.mqtt.client as mqtt

from hostd import config as cfgmod
from hostd.api import (CHANGING_OPS, REMEMBERED_ACKS, ApiError, JobApi, api_client_id,
                       api_root, decode_request, live_hostd, request_id)
from hostd.atomic import atomic_write_text, remove_stale_temps
from hostd.broker import EmbeddedBroker, port_accepts
from hostd.cameras import make_camera
from hostd.config import Config
from hostd.errors import HostdError, disk_full, shown
from hostd.geometry import Limits
from hostd.jobs import Job, JobStore
from hostd.mqttclient import check_tls, new_client
from hostd.pipeline import CPU_STAGES, ModelCatalogue, StageRunner
from hostd.process import DataDirLock
from hostd.rig import RigClient, RigError, RigSim
from hostd import __version__
from hostd.sequencer import JobControl, ScanSink, Sequencer

log = logging.getLogger("hostd")


PORT_FILE = "port"  # in the embedded broker's folder: its port, reused at the next start


# ---------------------------------------------------------------- logging


class JsonFormatter(logging.Formatter):
    """One JSON object per line, with any `extra=` fields, for journald and log shippers."""

    _skip = set(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {"message", "asctime"}

    def format(self, record: logging.LogRecord) -> str:
        out = {"t": round(record.created, 3), "level": record.levelname.lower(),
               "logger": record.name, "msg": record.getMessage()}
        out.update({k: v for k, v in record.__dict__.items() if k not in self._skip})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def setup_logging(fmt: str, verbose: bool = False) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.DEBUG if verbose else logging.INFO)


# ---------------------------------------------------------------- the service


@dataclass
class _Claim:
    """A job a worker holds: which stage runs and how to ask it to stop."""

    stage: str
    control: JobControl = field(default_factory=JobControl)


class Service:
    """hostd: owns the embedded broker and rig-sim (when configured), the rig link, the camera,
    the job store, the rig worker, the CPU workers and the API client."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.data_dir = config.data_dir
        # The job API's root: arcscan/v1/hostd, or arcscan/v1/hostd/<id> with [hostd] id.
        self.api_root = api_root(config.hostd.id or None)
        self.broker: EmbeddedBroker | None = None
        self.rig_sim: RigSim | None = None
        self.rig: RigClient | None = None
        self.api: mqtt.Client | None = None
        self.store: JobStore | None = None
        self.sequencer: Sequencer | None = None
        self.stages: StageRunner | None = None
        self.models: ModelCatalogue | None = None
        self.jobs: JobApi | None = None
        self.stop_event = threading.Event()
        self._wake = threading.Condition()
        self._lock = threading.Lock()  # claims and job state changes: API vs workers
        self._claims: dict[str, _Claim] = {}
        self._workers: list[threading.Thread] = []
        self._supervisor: threading.Thread | None = None
        self._children_done = threading.Event()  # set once close() has stopped the children
        self._last_progress: dict[str, dict[str, Any]] = {}
        self._answered: OrderedDict[str, str] = OrderedDict()  # request id -> its ack, sent
        self.limits = Limits()
        self.web = None  # hostd.web.WebServer when [http] listen is set
        self.failure: str | None = None  # why this hostd must stop (another took its API root)
        self._dir_lock = DataDirLock(self.data_dir)
        self._answering = threading.local()  # on the API's thread while a request is answered
        self._wake_on_puback: set[int] = set()  # acks whose PUBACK wakes the workers (API thread)

    # ------------------------------------------------------------ life cycle

    def start(self) -> "Service":
        cfg = self.config
        # First of all, before anything is written in the data dir: one hostd per data dir (two
        # would share one job store and one broker folder).
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._dir_lock.acquire()
        if not cfg.broker.embedded:
            # Before anything starts (rig-sim on the shared broker, radiance's model list): two
            # hostds on one job API root would both take every request and overwrite each
            # other's retained records. The embedded broker is this hostd's own.
            host, port = cfg.broker.host_port()
            holder = live_hostd(host, port, self.api_root, cfg.broker.username,
                                cfg.broker.password(), cfg.broker.tls_ca)
            if holder:
                raise HostdError(holder)
        cfg.scans_dir.mkdir(parents=True, exist_ok=True)
        self._reap_stale_children()
        self.store = JobStore(cfg.jobs_db)
        self.store.listeners.append(self._publish_job)
        python = cfg.pipeline.python or sys.executable
        self.models = ModelCatalogue(python).start()
        if cfg.broker.embedded:
            folder = self.data_dir / "broker"
            self.broker = EmbeddedBroker(folder, port=cfg.broker.port or _reusable_port(folder),
                                         die_with_parent=True)
            self.broker.start()
            host, port = self.broker.host, self.broker.port
            atomic_write_text(folder / PORT_FILE, f"{port}\n")
        else:
            host, port = cfg.broker.host_port()
        self.broker_host, self.broker_port = host, port
        if cfg.rig.kind == "sim":
            self.rig_sim = RigSim(f"{host}:{port}", cfg.rig.id, cfg.rig.time_scale,
                                  cfg.rig.sim_binary, cfg.rig.sim_config,
                                  log_path=self.data_dir / "rig-sim.log",
                                  username=cfg.rig.sim_username,
                                  password_file=cfg.rig.sim_password_file,
                                  tls_ca=cfg.broker.tls_ca or "").start()
        # Recorded as soon as the children exist, so a hostd killed from here on can be
        # cleaned up after, and the CLI finds the broker.
        self._started_at = time.time()
        self._write_runtime()
        if self.broker or self.rig_sim:
            self._supervisor = threading.Thread(target=self._supervise, name="supervisor", daemon=True)
            self._supervisor.start()
        password = cfg.broker.password()
        if cfg.broker.tls_ca:
            check_tls(host, port, cfg.broker.tls_ca, "broker.tls_ca")
        self.rig = RigClient(host, port, cfg.rig.id, username=cfg.broker.username,
                             password=password, ack_timeout=cfg.rig.ack_timeout,
                             retries=cfg.rig.retries, keepalive=cfg.broker.keepalive,
                             tls_ca=cfg.broker.tls_ca)
        self.rig.start(timeout=0)
        self.geometry = self._geometry()
        self.camera = make_camera(cfg.camera, self.geometry, cfg.sim).start()
        self.sequencer = Sequencer(self.store, self.rig, self.camera,
                                   lambda job, cam: ScanSink(job.scan_dir, cam, self.geometry, cfg.rig.id),
                                   cfg.rig, progress=self._publish_progress,
                                   camera_retry=cfg.camera.retry)
        self.stages = StageRunner(cfg.pipeline, self.store, self.data_dir / "logs",
                                  progress=self._publish_progress)
        self.jobs = JobApi(self.store, cfg, self._models, self._current_limits, self._rig_summary,
                           self._job_record, self._claims, self._lock, self._wake_runner)
        self._start_api(host, port, cfg.broker.username, password, cfg.broker.tls_ca)
        if self.failure:
            raise HostdError(self.failure)
        if cfg.http.enabled:
            from hostd.web import WebServer

            web_host, web_port = cfg.http.host_port()
            self.web = WebServer(self, web_host, web_port, cfg.http.token()).start()
            self._write_runtime()
            log.info("web page on %s", self.web.url)
        for job in self.store.active():
            stage = job.next_stage()
            log.info("job %s will resume at %s (%d of %d frames written)", job.id,
                     stage.name if stage else "its end", job.written, job.total)
            for folder in (job.scan_dir, job.run_dir):
                for stale in remove_stale_temps(folder) if folder else ():
                    log.warning("job %s: removed %s, a write cut short by the last exit",
                                job.id, stale)
        # Each worker starts its radiance children and lives as long as they do, so the
        # children's parent-death signal (sent when the starting thread ends) only comes with
        # hostd's own end.
        workers = [("rig", ("capture",))] + [(f"cpu-{n}", CPU_STAGES)
                                             for n in range(cfg.pipeline.max_trainings)]
        for name, stages in workers:
            thread = threading.Thread(target=self._work, args=(stages,), name=name, daemon=True)
            thread.start()
            self._workers.append(thread)
        log.info("hostd %s ready: broker %s:%s, job API %s/, rig %s (%s), camera %s, data %s",
                 __version__, host, port, self.api_root, cfg.rig.id, cfg.rig.kind, cfg.camera.kind,
                 self.data_dir)
        return self

    def _geometry(self):
        """The rig's geometry and camera calibration from the config's [geometry] table."""
        from hostd.geometry import RigGeometry

        return RigGeometry.from_dict(self.config.geometry)

    def _write_runtime(self) -> None:
        cfgmod.write_runtime(self.data_dir, {
            "pid": os.getpid(), "broker": f"{self.broker_host}:{self.broker_port}",
            "embedded": self.config.broker.embedded, "rig_id": self.config.rig.id, "api": self.api_root,
            "hostd_id": self.config.hostd.id or None,
            "version": __version__, "children": [p for p in (self._broker_pid(), self._sim_pid()) if p],
            "started": self._started_at, "http": self.web.url if self.web else None,
        })

    def _supervise(self) -> None:
        """Restart the embedded broker or rig-sim when either exits, with backoff (0.5 s,
        doubling to 30 s while it keeps failing): without the broker hostd has no API, and a
        scan would wait `offline_wait` for a rig-sim that is gone. This thread starts the new
        child, so it lives until close() has stopped them (their parent-death signal is tied
        to the thread that started them)."""
        children = {"broker": self.broker, "rig-sim": self.rig_sim}
        delay = {name: 0.5 for name in children}
        next_try = {name: 0.0 for name in children}
        up_since = {name: time.monotonic() for name in children}
        while not self._children_done.wait(0.2):
            if self.stop_event.is_set():
                continue
            for name, child in children.items():
                if child is None:
                    continue
                now = time.monotonic()
                if child.running:
                    if now - up_since[name] > 60:
                        delay[name] = 0.5  # it stayed up: a later exit starts the backoff anew
                    continue
                if now < next_try[name]:
                    continue
                code = child.proc.returncode if child.proc is not None else None
                log.warning("%s exited (code %s); restarting it", name, code,
                            extra={"child": name, "exit": code})
                try:
                    if name == "broker":
                        child.stop()  # reaps it and waits for the port to be free
                    child.start()
                except HostdError as exc:
                    log.error("cannot restart %s: %s; next try in %gs", name, exc, delay[name])
                else:
                    log.info("%s restarted (pid %d)", name, child.proc.pid)
                    up_since[name] = now
                    self._write_runtime()
                    self._record_restart(name, code)
                next_try[name] = now + delay[name]
                delay[name] = min(delay[name] * 2, 30.0)

    def _record_restart(self, child: str, code: int | None) -> None:
        """Note the restart in the result of every stage that was running through it."""
        assert self.store is not None
        with self._lock:
            running = [(job_id, claim.stage) for job_id, claim in self._claims.items()]
        for job_id, stage in running:
            try:
                job = self.store.get(job_id)
                found = job.stage(stage)
                before = list(found.result.get("restarts", [])) if found else []
                self.store.stage_update(job_id, stage, {"restarts": before + [
                    {"child": child, "at": round(time.time(), 3), "exit": code}]})
                log.info("job %s: %s restarted during %s", job_id, child, stage,
                         extra={"job": job_id, "stage": stage, "child": child})
            except Exception:
                log.exception("could not record the %s restart in job %s", child, job_id)

    def _broker_pid(self) -> int | None:
        return self.broker.proc.pid if self.broker and self.broker.proc else None

    def _sim_pid(self) -> int | None:
        return self.rig_sim.proc.pid if self.rig_sim and self.rig_sim.proc else None

    def _reap_stale_children(self) -> None:
        """A hostd killed with -9 leaves its broker and rig-sim behind; end them (only those,
        by the pids it recorded) before starting new ones. The recorded hostd pid is not asked
        about: this hostd holds the data dir's lock, so that one is gone (its pid may be
        another process's by now)."""
        info = cfgmod.read_runtime(self.data_dir)
        if not info:
            return
        for child in info.get("children", []):
            if isinstance(child, int) and _alive(child) and _cmdline_has(child, ("mosquitto", "rig-sim")):
                log.info("ending pid %d left behind by the previous hostd", child)
                try:
                    os.kill(child, signal.SIGTERM)
                except OSError:
                    pass
                for _ in range(100):
                    if not _alive(child):
                        break
                    time.sleep(0.05)

    def close(self) -> None:
        """Clean shutdown: a capture goes back to queued at a pose boundary, a training stops
        at a checkpoint, an evaluation or export starts again at the next start."""
        self.stop_event.set()
        with self._lock:
            for claim in self._claims.values():
                claim.control.shutdown.set()
        with self._wake:
            self._wake.notify_all()
        if self.web:
            _step("stopping the web page", self.web.stop)
        if self.rig:
            # Ends a wait for `arrived` at once; a frame being written is finished first.
            self.rig.close()
        for thread in self._workers:
            thread.join(timeout=60)
        # Each step on its own: a broker that is already gone (or any one failure) must not
        # keep the rest from being cleaned up.
        if self.api and self.failure:
            self.api.loop_stop()  # the root is another hostd's: its status is not ours to set
        elif self.api:
            api = self.api
            _step("saying offline", lambda: api.publish(self._topic("status"), b"offline", qos=1,
                                                       retain=True).wait_for_publish(2))
            _step("disconnecting the API", api.disconnect)
            _step("stopping the API client", api.loop_stop)
        if getattr(self, "camera", None):
            _step("closing the camera", self.camera.close)
        if self.rig_sim:
            _step("stopping rig-sim", self.rig_sim.stop)
        if self.broker:
            _step("stopping the broker", self.broker.stop)
        self._children_done.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=10)
        if self.store:
            _step("closing the job store", self.store.close)
        info = cfgmod.read_runtime(self.data_dir)
        if info and info.get("pid") == os.getpid() and self._dir_lock.held:
            (self.data_dir / cfgmod.RUNTIME_FILE).unlink(missing_ok=True)
        self._dir_lock.release()  # last: another hostd may start here from now on
        log.info("hostd stopped")

    # ------------------------------------------------------------ the two queues

    def _claim_next(self, stages: Sequence[str]) -> tuple[Job, _Claim] | None:
        """The oldest active job whose next stage is one of `stages` and that no worker holds."""
        assert self.store is not None
        with self._lock:
            for job in self.store.active():
                stage = job.next_stage()
                if stage is None or stage.name not in stages or job.id in self._claims:
                    continue
                claim = _Claim(stage.name)
                self._claims[job.id] = claim
                return job, claim
        return None

    def _work(self, stages: Sequence[str]) -> None:
        assert self.sequencer is not None and self.stages is not None and self.store is not None
        while not self.stop_event.is_set():
            picked = self._claim_next(stages)
            if picked is None:
                with self._wake:
                    self._wake.wait(1.0)
                continue
            job, claim = picked
            try:
                if claim.stage == "capture":
                    self.sequencer.run(job.id, claim.control)
                else:
                    self.stages.run(job.id, claim.stage, claim.control)
            except Exception as exc:
                disk = disk_full(exc)
                if disk:
                    log.error("job %s failed in %s: %s", job.id, claim.stage, disk)
                else:
                    log.exception("job %s crashed in %s", job.id, claim.stage)
                self.store.stage_end(job.id, claim.stage, "failed",
                                     disk or "internal error; see the hostd log")
            finally:
                with self._lock:
                    self._claims.pop(job.id, None)
            # The next stage of this job may be another worker's.
            self._wake_runner()

    def _wake_runner(self) -> None:
        if getattr(self._answering, "active", False):
            self._answering.wake = True  # once the ack is out (_on_api_message)
            return
        with self._wake:
            self._wake.notify_all()

    # ------------------------------------------------------------ API

    def _topic(self, name: str) -> str:
        return f"{self.api_root}/{name}"

    def _start_api(self, host: str, port: int, username: str | None, password: str | None,
                   tls_ca: str | None = None) -> None:
        # One client id per job API root: the broker keeps one connection per id, so of two
        # hostds on one root the later connection ends the earlier's at once (no window between
        # the start-up check and the retained `online`), and a hostd restarted after kill -9
        # takes over the session its dead self may still hold until the keepalive runs out.
        client = new_client(api_client_id(self.config.hostd.id or None), tls_ca=tls_ca)
        if username:
            client.username_pw_set(username, password)
        client.will_set(self._topic("status"), b"offline", qos=1, retain=True)
        client.reconnect_delay_set(min_delay=0.05, max_delay=1)

        answered = threading.Event()
        refused: list[str] = []

        def on_connect(c, userdata, flags, reason_code, properties):
            if reason_code.is_failure:
                log.warning("broker %s:%s refused hostd's API connection: %s", host, port, reason_code)
                refused.append(str(reason_code))
                answered.set()
                return
            c.subscribe(self._topic("cmd"), qos=1)
            c.publish(self._topic("status"), b"online", qos=1, retain=True)
            answered.set()

        def on_disconnect(c, userdata, flags, reason_code, properties):
            if self._wake_on_puback:  # no PUBACK may come now: the workers go on at once
                self._wake_on_puback.clear()
                self._wake_runner()
            if reason_code.is_failure and not self.stop_event.is_set():
                self._check_taken_over(c, host, port, username, password, tls_ca)

        client.on_connect = on_connect
        client.on_disconnect = on_disconnect
        client.on_message = self._on_api_message
        client.on_publish = self._on_api_publish
        client.connect_async(host, port, keepalive=self.config.broker.keepalive)
        client.loop_start()
        self.api = client
        # A broker that is down may come up later (keep trying); one that says no will not.
        if not answered.wait(10):
            log.warning("broker %s:%s not reachable yet; hostd keeps trying", host, port)
        elif refused:
            raise HostdError(f"broker {host}:{port} refused hostd: {refused[0]}; check "
                             "broker.username and broker.password_file in the config")

    def _check_taken_over(self, client: mqtt.Client, host: str, port: int, username: str | None,
                          password: str | None, tls_ca: str | None) -> None:
        """After a lost connection to a shared broker: stop for good when another hostd's
        connection with this root's client id replaced this one (it says `online` and answers
        a status request), rather than reconnect and take the root back from it, which would
        end its connection in turn, and so on. A broker that went away, or restarted, has no
        such hostd on it: the client reconnects as before. Runs on the client's network thread,
        which so holds off the reconnect until the answer is in."""
        if self.config.broker.embedded:
            return  # this hostd's own broker: no other hostd on it
        holder = live_hostd(host, port, self.api_root, username, password, tls_ca,
                            wait=2.0, settle=1.0)
        if not holder:
            log.info("lost the broker %s:%s; reconnecting", host, port)
            return
        self.failure = (f"another hostd took over the job API at {self.api_root}/ on the broker "
                        f"{host}:{port} (its connection, with this root's client id "
                        f"{api_client_id(self.config.hostd.id or None)}, replaced this one's); "
                        f"this hostd stops: give each hostd its own [hostd] id (hostd run "
                        f"--hostd-id ID)")
        # No reconnect: the root is the other's now. (A disconnect() here would not hold: paho
        # marks the connection lost after this callback; the ended loop does.)
        client.loop_stop()

    def _on_api_message(self, client, userdata, msg) -> None:
        # A started job wakes the workers only once the broker has its ack (its PUBACK): the
        # job is committed already, and paho writes the ack only after this callback, so a
        # worker taking the job at once (the store, the rig, the GIL) would hold the ack back.
        self._answering.active, self._answering.wake = True, False
        info = None
        try:
            info = self._answer(msg)
        finally:
            self._answering.active = False
            if self._answering.wake:
                if info is not None and info.rc == mqtt.MQTT_ERR_SUCCESS and not info.is_published():
                    self._wake_on_puback.add(info.mid)
                else:
                    self._wake_runner()

    def _on_api_publish(self, client, userdata, mid, reason_code, properties) -> None:
        if mid in self._wake_on_puback:
            self._wake_on_puback.discard(mid)
            self._wake_runner()

    def _answer(self, msg) -> mqtt.MQTTMessageInfo | None:
        rid, op = None, None
        try:
            request = decode_request(msg.payload)
            rid = request_id(request)
            op = request.get("op") if isinstance(request, dict) else None
            if rid is not None and op in CHANGING_OPS and rid in self._answered:
                # A redelivery (or a client's retry): the first answer again, nothing redone.
                log.info("request %s (%s) seen before; acking it again", rid, op)
                return self._send_ack(self._answered[rid])
            body = {"ok": True, **self.handle(request)}
        except ApiError as exc:
            log.warning("refused API request %r: %s", msg.payload[:200], exc)
            body = {"ok": False, "err": exc.code, "msg": exc.msg}
        except HostdError as exc:
            log.warning("API request failed: %s", exc)
            body = {"ok": False, "err": "E_FAILED", "msg": str(exc)}
        except Exception as exc:
            disk = disk_full(exc)
            if disk:
                log.error("API request failed: %s", disk)
                body = {"ok": False, "err": "E_DISK", "msg": disk}
            else:
                log.exception("API request crashed")
                body = {"ok": False, "err": "E_INTERNAL", "msg": shown(f"{type(exc).__name__}: {exc}", 300)}
        payload = json.dumps({"id": rid, **body})
        if rid is not None and op in CHANGING_OPS:
            self._answered[rid] = payload
            while len(self._answered) > REMEMBERED_ACKS:
                self._answered.popitem(last=False)
        return self._send_ack(payload)

    def _send_ack(self, payload: str) -> mqtt.MQTTMessageInfo:
        assert self.api is not None
        return self.api.publish(self._topic("ack"), payload, qos=1)

    def handle(self, request: Any) -> dict[str, Any]:
        """Validate and carry out one API request; raises ApiError and then changes nothing."""
        assert self.jobs is not None
        return self.jobs.handle(request)

    def _models(self) -> dict[str, Any]:
        assert self.models is not None
        return self.models.get()

    def _current_limits(self) -> Limits:
        if self.rig is not None and self.rig.online:
            try:
                self.limits = Limits.from_config(self.rig.get_config())
            except (RigError, ValueError) as exc:
                log.info("using the last known rig limits (%s)", exc)
        return self.limits

    def _rig_summary(self) -> dict[str, Any]:
        assert self.rig is not None
        state = self.rig.state
        return {"id": self.rig.rig_id, "status": self.rig.status,
                "state": dict(state.data) if state else None}

    def _job_record(self, job: Job) -> dict[str, Any]:
        record = job.to_dict()
        progress = self._last_progress.get(job.id)
        if progress and job.state == "running" and progress.get("eta_s") is not None:
            record["eta_s"] = progress.get("eta_s")
        return record

    def _publish_job(self, job: Job) -> None:
        if self.api is not None:
            self.api.publish(self._topic(f"job/{job.id}"), json.dumps(self._job_record(job)),
                             qos=1, retain=True)

    def _publish_progress(self, info: dict[str, Any]) -> None:
        info = {k: v for k, v in info.items() if v is not None}
        self._last_progress[info["job"]] = info
        if self.api is not None:
            self.api.publish(self._topic("progress"), json.dumps(info), qos=1)
        if self.web is not None:
            self.web.on_progress(info)
        if info.get("state") == "running" and info.get("phase") in ("capture", "train"):
            log.info("job %s: %s %s/%s, eta %ss", info["job"], info["phase"], info.get("done"),
                     info.get("total"), info.get("eta_s"),
                     extra={"job": info["job"], "stage": info.get("stage"), "done": info.get("done"),
                            "total": info.get("total"), "eta_s": info.get("eta_s")})


def _step(what: str, fn) -> None:
    try:
        fn()
    except Exception as exc:
        log.warning("shutdown: %s failed (%s: %s); going on", what, type(exc).__name__, exc)


def _reusable_port(folder: Path) -> int | None:
    """The embedded broker's port of the last run, if it is free: clients that were connected
    (an `arcscan scan start --wait`, a script) reconnect on their own after a restart."""
    try:
        port = int((folder / PORT_FILE).read_text().strip())
    except (OSError, ValueError):
        return None
    if not 1024 <= port < 65536 or port_accepts("127.0.0.1", port):
        return None
    return port


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def _cmdline_has(pid: int, names: Sequence[str]) -> bool:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return False
    return any(name in cmd for name in names)


# ---------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hostd", description="ArcScan's scanning service.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    run = sub.add_parser("run", help="run the service in the foreground")
    run.add_argument("--config", type=Path, help="TOML config (default: <data-dir>/hostd.toml, "
                     "then ~/.config/arcscan/hostd.toml)")
    run.add_argument("--data-dir", type=Path, help="scans, jobs.sqlite (default: XDG data dir)")
    run.add_argument("--broker", help="host:port of a broker to use instead of the embedded one")
    run.add_argument("--rig", choices=("sim", "mqtt"), help="start rig-sim, or use a rig on the broker")
    run.add_argument("--rig-id", help="the rig's id (topic arcscan/v1/<rig-id>/...)")
    run.add_argument("--hostd-id", help="this hostd's id: its job API under arcscan/v1/hostd/<id>/ "
                     "(several hostds on one broker); [hostd] id")
    run.add_argument("--time-scale", type=float, help="rig-sim time scale (faster than real)")
    run.add_argument("--camera", choices=("sim", "usb"))
    run.add_argument("--size", help="camera WxH, e.g. 640x480")
    run.add_argument("--http", metavar="HOST:PORT", help="where the web page listens "
                     "(default 127.0.0.1:8080; 'off' for none)")
    run.add_argument("--log-format", choices=("text", "json"))
    run.add_argument("-v", "--verbose", action="store_true")
    cfg = sub.add_parser("config", help="print the effective config as JSON")
    cfg.add_argument("--config", type=Path)
    cfg.add_argument("--data-dir", type=Path)
    return parser


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if getattr(args, "broker", None):
        out.setdefault("broker", {})["url"] = args.broker
    if getattr(args, "rig", None):
        out.setdefault("rig", {})["kind"] = args.rig
    if getattr(args, "rig_id", None):
        out.setdefault("rig", {})["id"] = args.rig_id
    if getattr(args, "hostd_id", None):
        out.setdefault("hostd", {})["id"] = args.hostd_id
    if getattr(args, "time_scale", None):
        out.setdefault("rig", {})["time_scale"] = args.time_scale
    if getattr(args, "camera", None):
        out.setdefault("camera", {})["kind"] = args.camera
    if getattr(args, "size", None):
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
        except ValueError:
            raise cfgmod.ConfigError(f"--size {args.size!r} is not WxH, e.g. 640x480") from None
        out.setdefault("camera", {}).update(width=w, height=h)
    if getattr(args, "http", None):
        out.setdefault("http", {})["listen"] = "" if args.http == "off" else args.http
    if getattr(args, "log_format", None):
        out["log_format"] = args.log_format
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = cfgmod.load(args.config, args.data_dir, overrides_from_args(args))
    except HostdError as exc:
        print(f"hostd: error: {exc}", file=sys.stderr)
        return 2
    if args.command == "config":
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    setup_logging(config.log_format, args.verbose)
    service = Service(config)
    stop = threading.Event()

    def on_signal(signum, frame):
        log.info("signal %s: shutting down", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        service.start()
    except HostdError as exc:
        log.error("%s", exc)
        service.close()
        return 1
    try:
        while not stop.wait(0.5):
            if service.failure:
                log.error("%s", service.failure)
                break
    finally:
        service.close()
    return 1 if service.failure else 0


if __name__ == "__main__":
    sys.exit(main())
