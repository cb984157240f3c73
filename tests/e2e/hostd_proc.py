"""The real `hostd run` process for end-to-end tests: started on a data dir, waited on until its
job API answers, killed (-9) or stopped (SIGTERM) and restarted like an operator would."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from hostd.api import ApiClient
from hostd.config import read_runtime

VENV_BIN = Path(sys.executable).parent


# Small radiance children for tests: one thread, checkpoints every second, a quick export.
TEST_PIPELINE = {"threads": 1, "checkpoint_every": 1.0, "eval_views": 1,
                 "export_args": ["--fit-iterations", "50", "--fit-pool", "8192",
                                 "--colour-iterations", "20", "--volume-samples", "32"]}


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    return "[" + ", ".join(_toml_value(v) for v in value) + "]"


class HostdProc:
    """`pipeline`: the [pipeline] table written to <data-dir>/hostd.toml (unless args name a
    --config); by default no training, so scan tests end at the capture."""

    def __init__(self, data_dir: Path, args: list[str], username: str | None = None,
                 password: str | None = None, pipeline: dict | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.args = args
        self.pipeline = {"train": False} if pipeline is None else pipeline
        self.username, self.password = username, password
        self.proc: subprocess.Popen | None = None
        self.log_path = self.data_dir / "hostd-test.log"
        self.starts = 0

    def start(self, timeout: float = 60.0) -> "HostdProc":
        self.data_dir.mkdir(parents=True, exist_ok=True)
        if "--config" not in self.args:
            lines = ["[pipeline]"] + [f"{k} = {_toml_value(v)}" for k, v in self.pipeline.items()]
            (self.data_dir / "hostd.toml").write_text("\n".join(lines) + "\n")
        log = self.log_path.open("ab")
        # The web page only where a test asks for it: 8080 is one port for many tests.
        web = [] if "--http" in self.args else ["--http", "off"]
        self.proc = subprocess.Popen(
            [str(VENV_BIN / "hostd"), "run", "--data-dir", str(self.data_dir), *web, *self.args],
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        self.starts += 1
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"hostd exited with {self.proc.returncode}: {self.log_tail()}")
            info = read_runtime(self.data_dir)
            if info and info.get("pid") == self.proc.pid:
                api = self.api()
                try:
                    api.request("status", timeout=5)
                    return self
                except Exception:
                    pass
                finally:
                    api.close()
            time.sleep(0.1)
        raise AssertionError(f"hostd did not answer in {timeout}s: {self.log_tail()}")

    def api_address(self) -> str:
        info = read_runtime(self.data_dir)
        assert info, "hostd wrote no runtime file"
        return str(info["broker"])

    def api(self) -> ApiClient:
        info = read_runtime(self.data_dir)
        assert info, "hostd wrote no runtime file"
        host, port = info["broker"].rsplit(":", 1)
        return ApiClient(host, int(port), self.username, self.password).connect()

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"hostd did not stop on SIGTERM in {timeout}s: {self.log_tail()}")

    def log_tail(self, lines: int = 30) -> str:
        if not self.log_path.exists():
            return ""
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


def wait_job(api: ApiClient, job_id: str, states=("done", "failed", "cancelled", "paused", "stopped"),
             timeout: float = 120.0, min_done: int | None = None) -> dict:
    """Poll the job record until it is in `states` (or has `min_done` frames)."""
    deadline = time.monotonic() + timeout
    rec: dict = {}
    while time.monotonic() < deadline:
        try:
            rec = api.request("status", timeout=5, job=job_id)["job"]
        except Exception:
            time.sleep(0.2)
            continue
        if min_done is not None and rec["done"] >= min_done:
            return rec
        if min_done is None and rec["state"] in states:
            return rec
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not get there in {timeout}s: {json.dumps(rec)}")


def child_pids(pid: int) -> list[int]:
    out = []
    for task in Path("/proc").glob("[0-9]*"):
        try:
            stat = (task / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid:
            out.append(int(task.name))
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


class HostdWatch:
    """Every message on arcscan/v1/hostd/# (retained ones included), each checked against its
    JSON Schema (protocol/schemas/hostd-*.json); `violations` lists the ones that failed.
    `cmd=False` leaves requests unchecked (tests that send malformed ones on purpose).
    `hostd_id`: the job API of the hostd with that id only (arcscan/v1/hostd/<id>/#); without it
    the whole tree, as the single root's hostd sees it. `username`/`password`: a locked broker's
    login (one that may read that root)."""

    def __init__(self, address: str, cmd: bool = True, hostd_id: str | None = None,
                 username: str | None = None, password: str | None = None) -> None:
        import threading

        import paho.mqtt.client as mqtt

        from hostd.api import api_root, validate_message

        root = api_root(hostd_id)  # the single root without an id
        self._validate, self._root, self.check_cmd = validate_message, root, cmd
        self.messages: list[tuple[str, object]] = []
        self.violations: list[str] = []
        self._cond = threading.Condition()
        host, port = address.rsplit(":", 1)
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
        if username:
            self.client.username_pw_set(username, password)
        subscribed = threading.Event()
        self.client.on_connect = lambda c, u, f, rc, p: c.subscribe(f"{root}/#", qos=1)
        self.client.on_subscribe = lambda c, u, mid, rcs, p: subscribed.set()
        self.client.on_message = self._on_message
        self.client.reconnect_delay_set(min_delay=0.1, max_delay=1)
        self.client.connect(host, int(port), keepalive=10)
        self.client.loop_start()
        if not subscribed.wait(5):
            raise TimeoutError(f"HostdWatch could not subscribe to {root}/# on {address}")

    def _on_message(self, client, userdata, msg) -> None:
        name = msg.topic[len(self._root) + 1:]
        try:
            body = msg.payload.decode() if name == "status" else json.loads(msg.payload)
        except ValueError as exc:
            body = None
            self.violations.append(f"{msg.topic}: not JSON ({exc})")
        if body is not None and (name != "cmd" or self.check_cmd):
            try:
                self._validate(name, body)
            except Exception as exc:
                self.violations.append(f"{msg.topic}: {exc}: {str(body)[:300]}")
        with self._cond:
            self.messages.append((name, body))
            self._cond.notify_all()

    def wait_for(self, predicate, timeout: float = 60.0):
        """The first (name, body) so far or to come that matches `predicate(name, body)`."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for item in self.messages:
                    if predicate(*item):
                        return item
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no hostd message matched in {timeout}s; last: "
                                         f"{[str(m)[:160] for m in self.messages[-5:]]}")
                self._cond.wait(left)

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def radiance_children(pid: int) -> list[int]:
    """hostd's `python -m radiance ...` children."""
    out = []
    for child in child_pids(pid):
        try:
            cmd = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"radiance" in cmd and b"-m" in cmd:
            out.append(child)
    return out
