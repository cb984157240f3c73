"""Starts and stops the rig-sim binary (the firmware core on Linux) as hostd's simulated rig.

It only manages the process; it never speaks the protocol itself.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Sequence

from hostd.errors import HostdError
from hostd.process import die_with_parent

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[3]
BUILT = REPO_ROOT / "build" / "firmware" / "sim" / "rig-sim"


def find_rig_sim(configured: str = "") -> Path:
    """The rig-sim binary: the configured path, ``$ARCSCAN_RIG_SIM``, the repo build, PATH."""
    for candidate in (configured, os.environ.get("ARCSCAN_RIG_SIM", "")):
        if candidate:
            path = Path(candidate).expanduser()
            if path.is_file() and os.access(path, os.X_OK):
                return path
            raise HostdError(f"rig-sim {path} is not an executable file")
    if BUILT.is_file():
        return BUILT
    found = shutil.which("rig-sim")
    if found:
        return Path(found)
    raise HostdError(f"rig-sim not found at {BUILT}: build it with `make firmware`")


class RigSim:
    """One rig-sim process on a broker; ``kill()`` is abrupt (the broker publishes its will)."""

    def __init__(self, broker: str, rig_id: str, time_scale: float = 1.0,
                 binary: str = "", config: str = "", faults: Sequence[str] = (),
                 log_path: Path | None = None, username: str = "", password_file: str = "",
                 tls_ca: str = "") -> None:
        self.broker, self.rig_id, self.time_scale = broker, rig_id, time_scale
        # The login is the rig's own (a locked broker lets a rig write only its topics); the
        # password stays in its file, never on rig-sim's command line.
        self.username, self.password_file, self.tls_ca = username, password_file, tls_ca
        self.binary = find_rig_sim(binary)
        self.config, self.faults = config, list(faults)
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None

    def command(self) -> list[str]:
        cmd = [str(self.binary), "--broker", self.broker, "--rig-id", self.rig_id,
               "--time-scale", f"{self.time_scale:g}"]
        if self.config:
            cmd += ["--config", self.config]
        for fault in self.faults:
            cmd += ["--fault", fault]
        if self.username:
            cmd += ["--username", self.username]
        if self.password_file:
            cmd += ["--password-file", str(self.password_file)]
        if self.tls_ca:
            cmd += ["--tls-ca", str(self.tls_ca)]
        return cmd

    def start(self, timeout: float = 15.0) -> "RigSim":
        """Start rig-sim and wait for its one stdout line ``rig-sim ready ...``."""
        if self.running:
            return self
        log_file = None
        if self.log_path:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            log_file = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.command(), stdout=subprocess.PIPE,
                                     stderr=log_file or subprocess.DEVNULL,
                                     preexec_fn=die_with_parent(),
                                     start_new_session=True)  # Ctrl-C is hostd's to handle
        if log_file:
            log_file.close()  # the child holds its own copy
        ready = threading.Event()

        def pump(proc: subprocess.Popen = self.proc) -> None:
            # Drains stdout for the process's life so rig-sim never blocks on a full pipe.
            assert proc.stdout is not None
            for line in proc.stdout:
                if line.startswith(b"rig-sim ready"):
                    ready.set()
            proc.stdout.close()

        threading.Thread(target=pump, name="rig-sim-stdout", daemon=True).start()
        deadline = time.monotonic() + timeout
        while not ready.wait(0.05):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                code = self.proc.poll()
                self.kill()
                raise HostdError(f"rig-sim did not become ready in {timeout:g}s (exit {code}); "
                                 f"see {self.log_path or 'its stderr'}: {self.log_tail()}")
        log.info("rig-sim %s ready (pid %d) on %s, time scale %g", self.rig_id, self.proc.pid,
                 self.broker, self.time_scale)
        return self

    def log_tail(self, lines: int = 5) -> str:
        if not self.log_path or not self.log_path.exists():
            return ""
        return " | ".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL: no clean disconnect, as a power cut would be."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        self.proc = None
