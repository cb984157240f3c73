"""Two hostds on one job API root of a shared broker, where the start-up check cannot see the
other: started in the same instant (one config twice: the same id, the same rig), or one frozen
while the other starts. The broker keeps one
connection per root's client id, so exactly one serves; the one replaced stops with one line
naming the root and leaves the root's retained status alone. A hostd killed with -9 and started
again at once takes its root back (its old session is no holder)."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

from hostd.api import ApiClient
from hostd.config import read_runtime

from hostd_proc import VENV_BIN, HostdProc, wait_job

ROOT = "arcscan/v1/hostd/a"


class IdHostd(HostdProc):
    """HostdProc on a shared broker whose client asks the job API of the id it was given."""

    def __init__(self, data_dir: Path, broker: str, rig_id: str) -> None:
        super().__init__(data_dir, ["--broker", broker, "--rig", "sim", "--rig-id", rig_id,
                                    "--hostd-id", "a", "--time-scale", "50", "--size", "32x24"])
        self.broker = broker

    def api(self) -> ApiClient:
        host, port = self.broker.rsplit(":", 1)
        return ApiClient(host, int(port), hostd_id="a").connect()

    def launch(self) -> None:
        """Start the process and return at once (start() waits for it to answer)."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        (self.data_dir / "hostd.toml").write_text("[pipeline]\ntrain = false\n")
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen([str(VENV_BIN / "hostd"), "run", "--data-dir",
                                          str(self.data_dir), "--http", "off", *self.args],
                                         stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def errors(self) -> list[str]:
        return [line for line in self.log_text().splitlines() if " ERROR " in line]


def _serving_rig(hostd: IdHostd, timeout: float = 10.0) -> str:
    with hostd.api() as api:
        return api.request("status", timeout=timeout)["rig"]["id"]


def _retained_status(mqtt_probe) -> bytes:
    probe = mqtt_probe().subscribe(f"{ROOT}/status")
    return probe.wait_for(f"{ROOT}/status").payload


def test_two_hostds_started_together_on_one_id_leave_one_serving_and_a_kill9_restart_starts(
        mosquitto_broker, mqtt_probe, tmp_path):
    broker = mosquitto_broker.address
    # One config twice (as a unit started twice would be): the same id and the same rig.
    pair = [IdHostd(tmp_path / "one", broker, "rig-one"), IdHostd(tmp_path / "two", broker, "rig-one")]
    for hostd in pair:
        hostd.launch()
    try:
        deadline = time.monotonic() + 60
        while all(h.proc.poll() is None for h in pair):
            assert time.monotonic() < deadline, "both hostds still run on one id after 60 s: " + \
                " | ".join(h.log_tail(5) for h in pair)
            time.sleep(0.1)
        loser = next(h for h in pair if h.proc.poll() is not None)
        winner = next(h for h in pair if h is not loser)
        assert loser.proc.returncode == 1, loser.log_tail()
        # One line naming the root: the start-up check's refusal when it saw the other in
        # time, or the broker's takeover of the root's client id when it did not.
        errors = loser.errors()
        assert len(errors) == 1 and f"{ROOT}/" in errors[0], errors
        assert read_runtime(loser.data_dir) is None
        rig = "rig-one"
        assert _serving_rig(winner) == rig
        time.sleep(1.0)  # the loser's last words, had it said any, are in by now
        assert winner.proc.poll() is None, winner.log_tail()
        assert _retained_status(mqtt_probe) == b"online"
        with winner.api() as api:  # the rig the two shared scans for the one left
            job = api.request("start", views=2, name="after")["job"]
            rec = wait_job(api, job, timeout=60)
        assert rec["state"] == "done" and rec["done"] == 2, rec

        # kill -9 and at once again: the dead hostd's session is no holder of the root.
        winner.kill9()
        winner.start(timeout=60)
        assert _serving_rig(winner) == rig
        assert winner.errors() == [], winner.errors()
    finally:
        for hostd in pair:
            hostd.stop()


def test_a_frozen_hostd_replaced_on_its_id_stops_when_it_wakes_and_leaves_the_root_alone(
        mosquitto_broker, mqtt_probe, tmp_path):
    broker = mosquitto_broker.address
    old, new = IdHostd(tmp_path / "old", broker, "rig-old"), IdHostd(tmp_path / "new", broker, "rig-new")
    old.start(timeout=60)
    old.proc.send_signal(signal.SIGSTOP)
    try:
        # The frozen hostd's status still says online but nothing answers: the new one starts,
        # and its connection ends the frozen one's session.
        new.start(timeout=60)
        assert _serving_rig(new) == "rig-new"
        old.proc.send_signal(signal.SIGCONT)
        assert old.proc.wait(30) == 1, old.log_tail()
        errors = old.errors()
        assert len(errors) == 1 and f"another hostd took over the job API at {ROOT}/" in errors[0] \
            and "hostd-api-a" in errors[0], errors
        assert _serving_rig(new) == "rig-new"
        assert new.proc.poll() is None
        assert _retained_status(mqtt_probe) == b"online"
    finally:
        old.proc.send_signal(signal.SIGCONT)
        old.stop()
        new.stop()


def test_a_restarted_shared_broker_is_no_takeover_and_the_hostd_serves_on(mosquitto_broker, mqtt_probe,
                                                                         tmp_path):
    hostd = IdHostd(tmp_path / "one", mosquitto_broker.address, "rig-one").start(timeout=60)
    try:
        # The lost connection's check finds the broker down, or back with hostd's retained
        # `online` (it keeps its retained messages) and nobody answering it: no takeover.
        mosquitto_broker.stop()
        mosquitto_broker.start()
        deadline = time.monotonic() + 30
        while True:
            try:
                assert _serving_rig(hostd, timeout=2.0) == "rig-one"
                break
            except Exception:
                assert time.monotonic() < deadline, hostd.log_tail()
                time.sleep(0.2)
        assert hostd.proc.poll() is None
        assert hostd.errors() == [], hostd.errors()
        assert "lost the broker" in hostd.log_text()
        assert _retained_status(mqtt_probe) == b"online"
    finally:
        assert hostd.stop() == 0, hostd.log_tail()
