"""A private mosquitto broker on loopback: hostd's embedded broker and the tests' broker.

It writes its own config in its own folder and never touches a system mosquitto service.
It listens on 127.0.0.1 only; a broker reachable from the network is configured by the user.
"""

from __future__ import annotations

import getpass
import logging
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

from hostd import process
from hostd.errors import HostdError

log = logging.getLogger(__name__)

MOSQUITTO_CANDIDATES = ("/usr/sbin/mosquitto", "/usr/bin/mosquitto")


def find_mosquitto() -> str:
    found = shutil.which("mosquitto")
    if found:
        return found
    for candidate in MOSQUITTO_CANDIDATES:
        if Path(candidate).exists():
            return candidate
    raise HostdError("mosquitto is not installed: run `make setup` (Debian package mosquitto)")


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_accepts(host: str, port: int, timeout: float = 0.2) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


class EmbeddedBroker:
    """mosquitto on 127.0.0.1:`port` with a generated config and persistence in `folder`.

    Retained messages persist across `stop()`/`start()` (as they do on a real broker), so a
    broker restart mid-scan behaves like the real thing.
    """

    def __init__(self, folder: Path | str | None = None, port: int | None = None,
                 die_with_parent: bool = False) -> None:
        self._own_folder = folder is None
        self.folder = Path(folder) if folder else Path(tempfile.mkdtemp(prefix="arcscan-broker-"))
        self.folder.mkdir(parents=True, exist_ok=True)
        self.host = "127.0.0.1"
        self.port = port or free_loopback_port()
        self.proc: subprocess.Popen | None = None
        # hostd's own broker ends with hostd (even on kill -9); it saves its retained messages
        # on SIGTERM, so a restarted hostd finds them again.
        self._preexec = process.die_with_parent(signal.SIGTERM) if die_with_parent else None

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def config_path(self) -> Path:
        return self.folder / "mosquitto.conf"

    @property
    def log_path(self) -> Path:
        return self.folder / "mosquitto.log"

    def write_config(self) -> Path:
        lines = [
            f"listener {self.port} {self.host}",
            "allow_anonymous true",
            # Small MQTT packets (acks, events) go out at once instead of waiting ~40 ms for a
            # delayed TCP ACK (Nagle); the protocol's round trips are made of such packets.
            "set_tcp_nodelay true",
            "persistence true",
            f"persistence_location {self.folder}/",
            "autosave_interval 1",
            f"log_dest file {self.log_path}",
            "log_type error",
            "log_type warning",
            "log_type notice",
            # Running as root, mosquitto would otherwise switch to the `mosquitto` user and lose
            # access to this folder.
            f"user {getpass.getuser()}",
        ]
        self.config_path.write_text("\n".join(lines) + "\n")
        return self.config_path

    def start(self, timeout: float = 10.0) -> "EmbeddedBroker":
        if self.running:
            return self
        if port_accepts(self.host, self.port):
            raise HostdError(
                f"cannot start mosquitto: {self.address} is already in use by another program"
            )
        self.write_config()
        self.proc = subprocess.Popen(
            [find_mosquitto(), "-c", str(self.config_path)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            preexec_fn=self._preexec,
            # Its own process group: a Ctrl-C at hostd's terminal is hostd's to handle (it
            # stops the broker last, after saying offline), not the broker's.
            start_new_session=True,
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
                raise HostdError(
                    f"mosquitto exited at start (code {self.proc.returncode}) on {self.address}: "
                    f"{err.strip() or self.log_tail()}"
                )
            if port_accepts(self.host, self.port):
                log.info("broker listening on %s", self.address)
                return self
            time.sleep(0.02)
        self.stop()
        raise HostdError(f"mosquitto did not accept connections on {self.address} in {timeout}s")

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stderr:
            self.proc.stderr.close()
        self.proc = None
        # Wait until the port is free again, so start() on the same port succeeds.
        deadline = time.monotonic() + timeout
        while port_accepts(self.host, self.port) and time.monotonic() < deadline:
            time.sleep(0.02)

    def close(self) -> None:
        self.stop()
        if self._own_folder:
            shutil.rmtree(self.folder, ignore_errors=True)

    def log_tail(self, lines: int = 20) -> str:
        if not self.log_path.exists():
            return ""
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def __enter__(self) -> "EmbeddedBroker":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
