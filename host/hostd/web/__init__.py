"""The rig's web page: an HTTP + WebSocket server (Starlette on uvicorn) inside hostd's process.

It is one more client: rig actions go through hostd's RigClient (the protocol's range checks,
then the firmware's), job actions through the same JobApi as the MQTT API. It never moves the
rig or changes a job any other way.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import secrets
import socket
import threading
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
from hostd.errors import HostdError
from hostd.rig import RigError
from hostd.rig.errors import RigOffline, RigRefused

log = logging.getLogger("hostd.web")

STATIC = Path(__file__).parent / "static"
COOKIE = "arcscan_token"
RIG_OPS = ("home", "move", "jog", "stop", "estop", "reset")
MOVING_OPS = ("home", "move", "jog")  # refused while a scan is capturing
MAX_BODY = 16384


class WebError(Exception):
    def __init__(self, status: int, code: str, msg: str) -> None:
        super().__init__(msg)
        self.status, self.code, self.msg = status, code, msg


def _error(status: int, code: str, msg: str) -> JSONResponse:
    return JSONResponse({"ok": False, "err": code, "msg": msg}, status_code=status)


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


class WebServer:
    """`service` is hostd's Service (its rig client, JobApi and job store)."""

    def __init__(self, service: Any, host: str, port: int, token: str | None) -> None:
        self.service, self.host, self.token = service, host, token
        self.hub = _Hub()
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise HostdError(f"web page: cannot listen on {host}:{port}: {exc.strerror}; "
                             "pick another with --http HOST:PORT or turn it off with --http off") from None
        self.sock.listen(64)
        self.port = self.sock.getsockname()[1]
        self.server = None
        self.thread: threading.Thread | None = None
        self.app = Starlette(routes=[
            Route("/", self.index),
            Route("/api/state", self.state),
            Route("/api/rig/{op}", self.rig_op, methods=["POST"]),
            Route("/api/jobs", self.jobs_op, methods=["POST"]),
            WebSocketRoute("/ws", self.ws),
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
        except WebError as exc:
            return _error(exc.status, exc.code, exc.msg)
        except ApiError as exc:
            return _error(400, exc.code, exc.msg)
        except HostdError as exc:
            return _error(409, "E_FAILED", str(exc))
        return JSONResponse({"ok": True, **result}, headers={"Cache-Control": "no-store"})

    # ------------------------------------------------------------ live

    def _on_rig(self, kind: str, obj: Any) -> None:
        if kind in ("state", "status"):
            self.hub.publish(self.rig_view())
        elif kind == "event":
            self.hub.publish({"type": "event", "event": dict(obj.data)})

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
