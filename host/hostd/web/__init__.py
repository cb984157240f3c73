"""The rig's web page: an HTTP + WebSocket server (Starlette on uvicorn) inside hostd's process.

It is one more client: rig actions go through hostd's RigClient (the protocol's range checks,
then the firmware's), job actions (and the new-scan view's plan) through the same JobApi as the
MQTT API. It never moves the rig or changes a job any other way, and serves only files of a
job's own scan and run folders (images, by name inside them).
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import math
import secrets
import socket
import threading
import time
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from hostd.api import ApiError
from hostd.cameras.base import CameraBusy, CameraSettingError
from hostd.errors import HostdError
from hostd.jobs import JobError
from hostd.web.mesh import MeshCache
from hostd.web.preview import RENDERERS, SIZE_RANGE, PreviewError, Previews, encode_jpeg
from hostd.web.preview import Stages as PreviewStages, Worker as PreviewWorker
from hostd.rig import RigError
from hostd.rig.errors import RigOffline, RigRefused

log = logging.getLogger("hostd.web")

STATIC = Path(__file__).parent / "static"
COOKIE = "arcscan_token"
RIG_OPS = ("home", "move", "jog", "stop", "estop", "reset")
MOVING_OPS = ("home", "move", "jog")  # refused while a scan is capturing
MAX_BODY = 16384
IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}
THUMB_RANGE = (16, 640)
CURVE_POINTS = 400  # a training's curve as the page draws it: at most this many points


class WebError(Exception):
    """A refusal as the page gets it: HTTP status, error code, message (and `extra` fields)."""

    def __init__(self, status: int, code: str, msg: str, extra: dict[str, Any] | None = None) -> None:
        super().__init__(msg)
        self.status, self.code, self.msg, self.extra = status, code, msg, extra


def _error(status: int, code: str, msg: str, extra: dict[str, Any] | None = None) -> JSONResponse:
    return JSONResponse({"ok": False, "err": code, "msg": msg, **(extra or {})}, status_code=status)


def _refused(exc: Exception) -> JSONResponse:
    """A refused job request as the page shows it: the web layer's own error as it says, the
    job API's (ApiError: bad input) as 400 with its code, any other hostd error as 409."""
    if isinstance(exc, WebError):
        return _error(exc.status, exc.code, exc.msg, exc.extra)
    if isinstance(exc, ApiError):
        return _error(400, exc.code, exc.msg)
    return _error(409, "E_FAILED", str(exc))


class _Hub:
    """Live updates to every open WebSocket; fed from the rig's and the job store's threads."""

    def __init__(self) -> None:
        self.loop: asyncio.AbstractEventLoop | None = None
        self.queues: set[asyncio.Queue] = set()

    def publish(self, message: dict[str, Any]) -> None:
        loop = self.loop
        if loop is None or not self.queues:
            return
        text = json.dumps(message, default=str)
        for queue in list(self.queues):
            loop.call_soon_threadsafe(queue.put_nowait, text)


def listen_socket(host: str, port: int) -> socket.socket:
    """The page's listening TCP socket. IPPROTO_TCP is named, not left 0: asyncio turns Nagle
    off (TCP_NODELAY) only on accepted sockets whose proto says TCP, and with Nagle on, a
    preview frame's JPEG waited ~40 ms behind its metadata message for the client's delayed ACK."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise HostdError(f"web page: cannot listen on {host}:{port}: {exc.strerror}; "
                         "pick another with --http HOST:PORT or turn it off with --http off") from None
    sock.listen(64)
    return sock


class WebServer:
    """`service` is hostd's Service (its rig client, JobApi and job store)."""

    def __init__(self, service: Any, host: str, port: int, token: str | None) -> None:
        self.service, self.host, self.token = service, host, token
        self.hub = _Hub()
        self.sock = listen_socket(host, port)
        self.port = self.sock.getsockname()[1]
        self.server = None
        self.thread: threading.Thread | None = None
        self.previews = Previews(service.config.http.preview_threads,
                                 cache_dir=service.config.data_dir / "cache" / "preview")
        self.preview_worker: PreviewWorker | None = None  # started by the first preview socket
        self._sheets: dict[str, tuple[float, bytes]] = {}  # job -> (transforms.json mtime, PNG)
        self._meshes = MeshCache()
        self.app = Starlette(routes=[
            Route("/", self.index),
            Route("/api/state", self.state),
            Route("/api/rig/{op}", self.rig_op, methods=["POST"]),
            Route("/api/jobs", self.jobs_op, methods=["POST"]),
            Route("/api/new-scan", self.new_scan),
            Route("/api/plan", self.plan, methods=["POST"]),
            Route("/api/jobs/{job}/frames", self.frames),
            Route("/api/jobs/{job}/image/{root}/{path:path}", self.image),
            Route("/api/jobs/{job}/contact.png", self.contact),
            Route("/api/jobs/{job}/training", self.training),
            Route("/api/jobs/{job}/mesh.bin", self.mesh),
            Route("/api/camera.jpg", self.camera_frame),
            Route("/api/camera", self.camera_settings, methods=["GET", "POST"]),
            WebSocketRoute("/ws", self.ws),
            WebSocketRoute("/ws/preview", self.preview_ws),
            Mount("/static", StaticFiles(directory=STATIC), name="static"),
        ])

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    # ------------------------------------------------------------ life cycle

    def start(self) -> "WebServer":
        import uvicorn

        config = uvicorn.Config(self._guarded, log_level="warning", access_log=False,
                                ws="websockets-sansio", lifespan="off", interface="asgi3",
                                timeout_graceful_shutdown=2)
        self.server = uvicorn.Server(config)
        self.service.rig.add_listener(self._on_rig)
        self.service.store.listeners.append(self._on_job)
        self.thread = threading.Thread(target=self._serve, name="web", daemon=True)
        self.thread.start()
        return self

    def _serve(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self.hub.loop = asyncio.get_running_loop()
        await self.server.serve(sockets=[self.sock])

    def stop(self) -> None:
        if self.server is not None:
            self.server.should_exit = True
        if self.thread is not None:
            self.thread.join(timeout=10)
        if self.preview_worker is not None:
            self.preview_worker.close()
        self.sock.close()

    # ------------------------------------------------------------ the token

    def _token_ok(self, scope: dict[str, Any]) -> bool:
        if self.token is None:
            return True
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        offered = []
        auth = headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            offered.append(auth[7:].strip())
        cookie = SimpleCookie()
        try:
            cookie.load(headers.get("cookie", ""))
        except Exception:
            pass
        if COOKIE in cookie:
            offered.append(cookie[COOKIE].value)
        from urllib.parse import parse_qs

        offered += parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [])
        return any(secrets.compare_digest(t.encode(), self.token.encode()) for t in offered)

    async def _guarded(self, scope, receive, send) -> None:
        """Every request and WebSocket shows the token first (header, cookie or ?token=)."""
        if scope["type"] in ("http", "websocket") and not self._token_ok(scope):
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 4401, "reason": "token needed"})
                return
            response = _error(401, "E_AUTH", "this hostd's web page needs its token: open "
                              "http://HOST:PORT/?token=TOKEN (the one in http.token_file)")
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)

    # ------------------------------------------------------------ pages

    async def index(self, request: Request) -> Response:
        response = FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})
        if self.token and "token" in request.query_params:
            response.set_cookie(COOKIE, request.query_params["token"], httponly=True, samesite="strict")
        return response

    def snapshot(self) -> dict[str, Any]:
        svc = self.service
        return {"type": "state", "rig": self.rig_view(), "limits": self.limits_view(),
                "jobs": [svc._job_record(j) for j in svc.store.list(50)]}

    def rig_view(self) -> dict[str, Any]:
        rig = self.service.rig
        state = rig.state
        return {"type": "rig", "id": rig.rig_id, "status": rig.status, "online": rig.online,
                "state": dict(state.data) if state else None}

    def limits_view(self) -> dict[str, float]:
        lim = self.service.limits
        return {k: getattr(lim, k) for k in ("arc_min", "arc_max", "table_min", "table_max")}

    async def state(self, request: Request) -> Response:
        await run_in_threadpool(self.service._current_limits)
        return JSONResponse(self.snapshot())

    async def _body(self, request: Request) -> dict[str, Any]:
        raw = await request.body()
        if len(raw) > MAX_BODY:
            raise WebError(413, "E_PARSE", f"request body over {MAX_BODY} bytes")
        try:
            body = json.loads(raw or b"{}")
        except ValueError as exc:
            raise WebError(400, "E_PARSE", f"request body is not JSON: {exc}") from None
        if not isinstance(body, dict):
            raise WebError(400, "E_PARSE", "request body must be a JSON object")
        return body

    # ------------------------------------------------------------ rig

    async def rig_op(self, request: Request) -> Response:
        op = request.path_params["op"]
        try:
            if op not in RIG_OPS:
                raise WebError(404, "E_OP", f"unknown rig action {op!r}; one of {', '.join(RIG_OPS)}")
            body = await self._body(request)
            result = await run_in_threadpool(self._rig_action, op, body)
        except WebError as exc:
            return _error(exc.status, exc.code, exc.msg)
        except RigRefused as exc:
            return _error(409, exc.code, f"rig refused {op}: {exc.msg}")
        except RigOffline as exc:
            return _error(503, "E_OFFLINE", str(exc))
        except RigError as exc:
            return _error(409, "E_RIG", str(exc))
        log.info("web: rig %s %s", op, body or "")
        return JSONResponse({"ok": True, "op": op, **result})

    @staticmethod
    def _number(body: dict[str, Any], key: str) -> float | None:
        value = body.get(key)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise WebError(400, "E_FIELD", f"{key} must be a number of degrees, got {value!r}")
        return float(value)

    def _rig_action(self, op: str, body: dict[str, Any]) -> dict[str, Any]:
        rig = self.service.rig
        allowed = {"move": {"arc", "table"}, "jog": {"axis", "step"}}.get(op, set())
        extra = set(body) - allowed
        if extra:
            raise WebError(400, "E_FIELD", f"unknown field {sorted(extra)[0]!r} for {op} "
                           f"(allowed: {', '.join(sorted(allowed)) or 'none'})")
        if op in MOVING_OPS:
            with self.service._lock:
                capturing = [j for j, c in self.service._claims.items() if c.stage == "capture"]
            if capturing:
                raise WebError(409, "E_BUSY", f"job {capturing[0]} is capturing; pause it before "
                               f"moving the rig by hand")
        if op == "move":
            arc, table = self._number(body, "arc"), self._number(body, "table")
            if arc is None and table is None:
                raise WebError(400, "E_FIELD", "move needs arc and/or table (degrees)")
            fields = {k: v for k, v in (("arc", arc), ("table", table)) if v is not None}
        elif op == "jog":
            axis, step = body.get("axis"), self._number(body, "step")
            if axis not in ("arc", "table"):
                raise WebError(400, "E_FIELD", f"axis must be \"arc\" or \"table\", got {axis!r}")
            if step is None:
                raise WebError(400, "E_FIELD", "jog needs step (degrees, + or -)")
            state = rig.state
            if state is None:
                raise RigOffline(f"rig {rig.rig_id} has sent no state yet")
            fields = {axis: round(getattr(state, axis) + step, 3)}
        else:
            fields = {}
        if op in ("move", "jog"):
            self.service._current_limits()  # the rig's own limits, so the refusal names them
            rig.request("move", **fields)
            return {"target": fields}
        rig.request(op)
        return {}

    # ------------------------------------------------------------ jobs

    async def jobs_op(self, request: Request) -> Response:
        try:
            body = await self._body(request)
            body.setdefault("id", f"web-{secrets.token_hex(4)}")
            result = await run_in_threadpool(self.service.handle, body)
        except (WebError, HostdError) as exc:
            return _refused(exc)
        return JSONResponse({"ok": True, **result}, headers={"Cache-Control": "no-store"})

    # ------------------------------------------------------------ new scan

    async def new_scan(self, request: Request) -> Response:
        """What the new-scan form offers: radiance's models and their options, the pipeline's
        defaults, the rig's limits."""
        try:
            models = await run_in_threadpool(self.service._models)
        except HostdError as exc:
            return _error(503, "E_FAILED", str(exc))
        p = self.service.config.pipeline
        defaults = {k: getattr(p, k) for k in ("train", "model", "minutes", "downscale", "evaluate",
                                                "export", "mesh")}
        await run_in_threadpool(self.service._current_limits)
        return JSONResponse({"models": models, "defaults": defaults, "limits": self.limits_view()})

    async def plan(self, request: Request) -> Response:
        """The poses (with their directions on the sphere), the ETA and the training a start
        request would queue, through the job API's own checks; nothing is queued."""
        from hostd.planner import direction

        try:
            body = await self._body(request)
            out = await run_in_threadpool(self.service.jobs.plan_start, body)
        except (WebError, HostdError) as exc:
            return _refused(exc)
        for pose in out["poses"]:
            pose["xyz"] = [round(v, 5) for v in direction(pose["arc"], pose["table"])]
        return JSONResponse({"ok": True, **out})

    # ------------------------------------------------------------ a job's files

    def _job(self, job_id: str) -> Any:
        try:
            return self.service.store.get(job_id)
        except JobError as exc:
            raise WebError(404, "E_JOB", str(exc)) from None

    async def frames(self, request: Request) -> Response:
        """A scan's poses in order, each with its image's name once captured."""
        try:
            job = self._job(request.path_params["job"])
        except WebError as exc:
            return _error(exc.status, exc.code, exc.msg)
        rows = await run_in_threadpool(self.service.store.frames, job.id)
        return JSONResponse({"job": job.id, "total": job.total, "frames": [
            {"index": r.index, "arc": r.arc, "table": r.table, "holdout": r.holdout,
             "file": r.file if r.written else None} for r in rows]},
            headers={"Cache-Control": "no-store"})

    @staticmethod
    def _inside(root: Path, rel: str) -> Path:
        """`rel` as a file inside `root`, or WebError: no other file of the host is served."""
        path = (root / rel).resolve()
        base = root.resolve()
        if path.suffix.lower() not in IMAGE_TYPES:
            raise WebError(400, "E_FIELD", f"{rel!r} is not an image (.png, .jpg)")
        if base not in path.parents:
            raise WebError(400, "E_FIELD", f"{rel!r} is not inside the job's folder")
        if not path.is_file():
            raise WebError(404, "E_FILE", f"{rel!r}: no such file in {base}")
        return path

    async def image(self, request: Request) -> Response:
        """An image of the job's scan (root "scan") or run ("run") folder; ?w=N scales it to N
        pixels wide as a JPEG (the gallery's thumbnails)."""
        try:
            job = self._job(request.path_params["job"])
            root = {"scan": job.scan_dir, "run": job.run_dir}.get(request.path_params["root"])
            if root is None:
                raise WebError(404, "E_FIELD", "image root must be scan or run (the job has no run "
                               "folder)" if request.path_params["root"] == "run" else
                               "image root must be scan or run")
            path = self._inside(Path(root), request.path_params["path"])
            width = request.query_params.get("w")
            if width is None:
                return FileResponse(path, media_type=IMAGE_TYPES[path.suffix.lower()])
            if not width.isdigit() or not THUMB_RANGE[0] <= int(width) <= THUMB_RANGE[1]:
                raise WebError(400, "E_FIELD", f"w must be a width of {THUMB_RANGE[0]}-"
                               f"{THUMB_RANGE[1]} pixels, got {width!r}")
            data = await run_in_threadpool(_thumbnail, path, int(width))
        except WebError as exc:
            return _error(exc.status, exc.code, exc.msg)
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})

    async def contact(self, request: Request) -> Response:
        """The scan's contact sheet (hostd.dataset.contact_sheet), once its dataset is written."""
        try:
            job = self._job(request.path_params["job"])
            index = Path(job.scan_dir) / "transforms.json"
            if not index.is_file():
                raise WebError(409, "E_STATE", f"job {job.id}'s scan has no dataset yet "
                               "(its capture writes transforms.json last)")
            data = await run_in_threadpool(self._sheet, job.id, Path(job.scan_dir), index.stat().st_mtime)
        except WebError as exc:
            return _error(exc.status, exc.code, exc.msg)
        except HostdError as exc:
            return _error(409, "E_FAILED", str(exc))
        return Response(data, media_type="image/png", headers={"Cache-Control": "no-store"})

    def _sheet(self, job_id: str, scan_dir: Path, mtime: float) -> bytes:
        cached = self._sheets.get(job_id)
        if cached and cached[0] == mtime:
            return cached[1]
        from hostd.dataset import contact_sheet, encode_png, load_dataset

        data = encode_png(contact_sheet(load_dataset(scan_dir, check_images=False)))
        self._sheets[job_id] = (mtime, data)
        return data

    async def training(self, request: Request) -> Response:
        """A job's training as far as it went: the train-PSNR curve (RUN/metrics.jsonl), the
        held-out figures (RUN/eval.json) and the evaluation's renders, and its ONNX previews."""
        try:
            job = self._job(request.path_params["job"])
        except WebError as exc:
            return _error(exc.status, exc.code, exc.msg)
        if job.run_dir is None:
            return _error(409, "E_STATE", f"job {job.id} does not train (a capture only)")
        out = await run_in_threadpool(_training_files, Path(job.run_dir))
        return JSONResponse({"job": job.id, **out}, headers={"Cache-Control": "no-store"})

    async def mesh(self, request: Request) -> Response:
        """The job's mesh (its mesh stage's file) in the viewer's binary (hostd.web.mesh)."""
        try:
            job = self._job(request.path_params["job"])
            stage = job.stage("mesh")
            if stage is None or stage.state != "done" or not stage.result.get("mesh"):
                raise WebError(409, "E_STATE", f"job {job.id} has no mesh" + (
                    f" yet (its mesh stage is {stage.state})" if stage else
                    " (it was not asked for one: train with mesh)"))
            path = Path(stage.result["mesh"])
            if job.run_dir is None or Path(job.run_dir).resolve() not in path.resolve().parents:
                raise WebError(400, "E_FILE", f"job {job.id}'s mesh {path} is not in its run folder")
            if not path.is_file():
                raise WebError(404, "E_FILE", f"job {job.id}'s mesh {path} is gone")
            data = await run_in_threadpool(self._meshes.get, path, stage.result.get("unit"))
        except WebError as exc:
            return _error(exc.status, exc.code, exc.msg)
        except HostdError as exc:
            return _error(422, "E_FILE", str(exc))
        return Response(data, media_type="application/octet-stream", headers={"Cache-Control": "no-store"})

    # ------------------------------------------------------------ camera

    def _capturing(self) -> str | None:
        """The job whose scan has the camera: one claimed for its capture stage, or the one
        holding the camera's lock (hostd.cameras.base.Camera.scan)."""
        svc = self.service
        with svc._lock:
            capturing = [j for j, c in svc._claims.items() if c.stage == "capture"]
        return capturing[0] if capturing else svc.camera.holder

    def _busy(self, job_id: str) -> WebError:
        """E_BUSY naming the scan, with its last captured frame for the live view to show."""
        err = WebError(409, "E_BUSY", f"job {job_id} is capturing with the camera; the live view "
                       "goes on when its capture ends", {"job": job_id, "last": None})
        try:
            rows = [r for r in self.service.store.frames(job_id) if r.written]
        except JobError:
            rows = []
        if rows:
            last = rows[-1]
            err.extra["last"] = {"index": last.index, "done": len(rows), "file": last.file,
                                 "url": f"/api/jobs/{job_id}/image/scan/{last.file}"}
        return err

    async def camera_frame(self, request: Request) -> Response:
        """The camera's view at the rig's current pose, as a JPEG (the page asks a few times a
        second). Refused while a scan captures (the camera is the scan's then): the refusal
        names the scan and its last captured frame."""
        try:
            data = await run_in_threadpool(self._camera_jpeg)
        except WebError as exc:
            return _error(exc.status, exc.code, exc.msg, exc.extra)
        except HostdError as exc:
            return _error(503, "E_CAMERA", str(exc))
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    def _camera_jpeg(self) -> bytes:
        svc = self.service
        busy = self._capturing()
        if busy:
            raise self._busy(busy)
        state = svc.rig.state
        arc, table = (state.arc, state.table) if state is not None else (0.0, 0.0)
        try:
            frame = svc.camera.live(arc, table)
        except CameraBusy as exc:
            if exc.owner is None:
                raise WebError(503, "E_BUSY", str(exc)) from None
            raise self._busy(exc.owner) from None
        return encode_jpeg(frame.rgb)

    async def camera_settings(self, request: Request) -> Response:
        """GET: the camera's settings (name, range, value) and the scan holding it, if any.
        POST {name: value, ...}: change them, all checked first (a bad name or value changes
        nothing), refused while a scan captures (its frames must match)."""
        camera = self.service.camera
        try:
            if request.method == "POST":
                body = await self._body(request)
                busy = self._capturing()
                if busy:
                    raise WebError(409, "E_BUSY", f"job {busy} is capturing; its frames must all "
                                   "be taken with one setting, so change it when the capture ends")
                await run_in_threadpool(camera.set_controls, body)
                log.info("web: camera settings %s", body)
            settings = await run_in_threadpool(camera.settings)
        except WebError as exc:
            return _error(exc.status, exc.code, exc.msg)
        except CameraBusy as exc:
            return _error(409, "E_BUSY", str(exc))
        except CameraSettingError as exc:
            return _error(400, "E_FIELD", str(exc))
        except HostdError as exc:
            return _error(503, "E_CAMERA", str(exc))
        return JSONResponse({"ok": True, "kind": camera.kind, "settings": settings,
                             "capturing": self._capturing()}, headers={"Cache-Control": "no-store"})

    # ------------------------------------------------------------ preview

    async def preview_ws(self, websocket: WebSocket) -> None:
        """Orbit views of a job's trained object: the page sends {"az", "el", "w", "h",
        "renderer", "seq"}; each is answered by a text {"type": "frame", "seq", ...} and the
        JPEG as bytes. Frames render on the preview worker (one thread) while the one before
        is being sent, so a client may keep two views in flight; a view still waiting when a
        newer one comes is dropped for it (no answer: the next frame's seq says which it was)."""
        await websocket.accept()
        job_id = websocket.query_params.get("job", "")
        try:
            job = self._job(job_id)
            if job.run_dir is None:
                raise WebError(409, "E_STATE", f"job {job.id} has no run folder (a capture only)")
        except WebError as exc:
            await websocket.send_text(json.dumps({"type": "error", "err": exc.code, "msg": exc.msg}))
            await websocket.close(code=4404)
            return
        if self.preview_worker is None:
            self.preview_worker = PreviewWorker()
        worker, run_dir, owner = self.preview_worker, Path(job.run_dir), object()
        loop = asyncio.get_running_loop()
        answers: asyncio.Queue = asyncio.Queue()  # error dicts and frame futures, in request order

        async def read() -> None:
            while True:
                text = await websocket.receive_text()
                received = time.perf_counter()
                try:
                    req = _view_request(text)
                except WebError as exc:
                    answers.put_nowait({"type": "error", "err": exc.code, "msg": exc.msg})
                    continue
                future = worker.submit(owner, functools.partial(self._preview_frame, run_dir, req, received))
                answers.put_nowait(asyncio.wrap_future(future, loop=loop))

        reader = asyncio.create_task(read())
        try:
            while True:
                getter = asyncio.ensure_future(answers.get())
                await asyncio.wait({reader, getter}, return_when=asyncio.FIRST_COMPLETED)
                if not getter.done():
                    getter.cancel()
                    break
                answer = getter.result()
                if not isinstance(answer, dict):
                    await asyncio.wait({reader, answer}, return_when=asyncio.FIRST_COMPLETED)
                    if not answer.done():
                        break
                    if answer.cancelled():
                        continue  # a newer view replaced it
                    if isinstance(answer.exception(), PreviewError):
                        answer = {"type": "error", "err": "E_PREVIEW", "msg": str(answer.exception())}
                if isinstance(answer, dict):
                    await websocket.send_text(json.dumps(answer))
                    continue
                meta, data = answer.result()
                await websocket.send_text(json.dumps(meta))
                await websocket.send_bytes(data)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            reader.cancel()
            if reader.done() and not reader.cancelled():
                reader.exception()  # the client went away: nothing to report
            worker.drop(owner)

    def _preview_frame(self, run_dir: Path, req: dict[str, Any], received: float) -> tuple[dict[str, Any], bytes]:
        """One view, on the preview worker: the frame's metadata and its JPEG. The metadata
        carries each step's [wall ms, CPU ms] and, for a client on this machine (the bench),
        hostd's monotonic clock (`time.perf_counter`) when the request came and the JPEG was
        ready."""
        start = time.perf_counter()
        stages = PreviewStages()
        with stages("open"):
            renderer = self.previews.get(run_dir, req["renderer"])
        img, graph_s = renderer.frame(req["az"], req["el"], req["w"], req["h"], stages)
        with stages("encode"):
            data = encode_jpeg(img)
        done = time.perf_counter()
        meta = {"type": "frame", "seq": req["seq"], "renderer": req["renderer"], "w": req["w"], "h": req["h"],
                "az": req["az"], "el": req["el"], "render_ms": round(graph_s * 1000, 1),
                "frame_ms": round((done - start) * 1000, 1), "queued_ms": round((start - received) * 1000, 2),
                "stages": stages.as_dict(), "rays": stages.rays, "t_received": received, "t_ready": done}
        return meta, data

    # ------------------------------------------------------------ live

    def _on_rig(self, kind: str, obj: Any) -> None:
        if kind in ("state", "status"):
            self.hub.publish(self.rig_view())
        elif kind == "event":
            self.hub.publish({"type": "event", "event": dict(obj.data)})

    def on_progress(self, info: dict[str, Any]) -> None:
        """A job's progress (a captured frame, a training step with its PSNR) to the page."""
        if self.hub.queues:
            self.hub.publish({"type": "progress", "progress": info})

    def _on_job(self, job: Any) -> None:
        if self.hub.queues:
            self.hub.publish({"type": "job", "job": self.service._job_record(job)})

    async def ws(self, websocket: WebSocket) -> None:
        await websocket.accept()
        queue: asyncio.Queue = asyncio.Queue()
        self.hub.queues.add(queue)
        try:
            await websocket.send_text(json.dumps(self.snapshot(), default=str))
            while True:
                await websocket.send_text(await queue.get())
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            self.hub.queues.discard(queue)


def _view_request(text: str) -> dict[str, Any]:
    """One preview request, checked: azimuth and elevation in degrees, a size in range, a
    renderer; WebError names the first bad value."""
    try:
        body = json.loads(text)
    except ValueError as exc:
        raise WebError(400, "E_PARSE", f"preview request is not JSON: {exc}") from None
    if not isinstance(body, dict):
        raise WebError(400, "E_PARSE", "preview request must be a JSON object")
    extra = set(body) - {"az", "el", "w", "h", "renderer", "seq"}
    if extra:
        raise WebError(400, "E_FIELD", f"unknown field {sorted(extra)[0]!r} in a preview request")
    out: dict[str, Any] = {"renderer": body.get("renderer", "raymarcher")}
    if out["renderer"] not in RENDERERS:
        raise WebError(400, "E_FIELD", f"renderer must be one of {', '.join(RENDERERS)}, got "
                       f"{str(out['renderer'])[:40]!r}")
    for key, default, lo, hi in (("az", 0.0, -1e6, 1e6), ("el", 30.0, -89.0, 89.0)):
        value = body.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or not lo <= value <= hi:
            raise WebError(400, "E_FIELD", f"{key} must be degrees in [{lo:g}, {hi:g}], got {str(value)[:40]}")
        out[key] = float(value)
    for key, default in (("w", 160), ("h", 120)):
        value = body.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or not SIZE_RANGE[0] <= value <= SIZE_RANGE[1]:
            raise WebError(400, "E_FIELD", f"{key} must be {SIZE_RANGE[0]}-{SIZE_RANGE[1]} pixels, "
                           f"got {str(value)[:40]}")
        out[key] = value
    seq = body.get("seq", 0)
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2 ** 53:
        raise WebError(400, "E_FIELD", f"seq must be a whole number from 0, got {str(seq)[:40]}")
    out["seq"] = seq
    return out


def _thumbnail(path: Path, width: int) -> bytes:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise WebError(415, "E_FILE", f"{path.name} is not a readable image")
    h, w = img.shape[:2]
    if width < w:
        img = cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise WebError(500, "E_FILE", f"could not encode a thumbnail of {path.name}")
    return buf.tobytes()


def _training_files(run: Path) -> dict[str, Any]:
    """The curve, held-out figures, render names and previews a run folder holds so far."""
    curve: list[dict[str, float]] = []
    try:
        with open(run / "metrics.jsonl", encoding="utf-8") as f:
            for line in f:
                try:
                    row = json.loads(line)
                except ValueError:
                    continue  # a line being written
                if isinstance(row, dict) and isinstance(row.get("psnr"), (int, float)):
                    curve.append({"step": row.get("step"), "time": row.get("time"), "psnr": row["psnr"]})
    except OSError:
        pass
    if len(curve) > CURVE_POINTS:
        stride = math.ceil(len(curve) / CURVE_POINTS)
        curve = curve[::stride] + ([curve[-1]] if (len(curve) - 1) % stride else [])
    evaluation = None
    try:
        data = json.loads((run / "eval.json").read_text())
        evaluation = {"psnr": data.get("psnr"), "ssim": data.get("ssim"), "n_views": data.get("n_views"),
                      "views": [{k: v.get(k) for k in ("index", "name", "psnr", "ssim")}
                                for v in data.get("views", []) if isinstance(v, dict)]}
    except (OSError, ValueError, AttributeError):
        pass
    renders = sorted(p.name for p in (run / "renders").glob("*.png")) if (run / "renders").is_dir() else []
    previews = [r for r in RENDERERS if (run / "onnx" / f"{r}.onnx").is_file()]
    return {"curve": curve, "eval": evaluation, "renders": renders, "previews": previews}
