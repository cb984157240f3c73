"""The private test broker is a real mosquitto: QoS 1, retained messages, last will, restarts."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest

from hostd.broker import EmbeddedBroker, port_accepts
from hostd.errors import HostdError


def test_broker_listens_on_loopback_only_and_stops(tmp_path):
    broker = EmbeddedBroker(folder=tmp_path / "b").start()
    try:
        assert port_accepts("127.0.0.1", broker.port)
        assert f"listener {broker.port} 127.0.0.1" in broker.config_path.read_text()
    finally:
        broker.stop()
    assert not port_accepts("127.0.0.1", broker.port)


def test_qos1_message_is_delivered_with_qos1(mqtt_probe):
    sub = mqtt_probe("sub").subscribe("t/qos", qos=1)
    pub = mqtt_probe("pub")
    info = pub.client.publish("t/qos", b"hello", qos=1)
    info.wait_for_publish(5)
    msg = sub.wait_for("t/qos")
    assert msg.payload == b"hello"
    assert msg.qos == 1


def test_retained_message_reaches_a_later_subscriber(mqtt_probe):
    pub = mqtt_probe("pub")
    pub.client.publish("t/status", b"online", qos=1, retain=True).wait_for_publish(5)
    late = mqtt_probe("late").subscribe("t/status")
    msg = late.wait_for("t/status")
    assert msg.payload == b"online"
    assert msg.retain


def test_retained_message_survives_broker_restart(mosquitto_broker, mqtt_probe):
    pub = mqtt_probe("pub")
    pub.client.publish("t/keep", b"kept", qos=1, retain=True).wait_for_publish(5)
    pub.close()
    mosquitto_broker.stop()
    mosquitto_broker.start()
    after = mqtt_probe("after").subscribe("t/keep")
    assert after.wait_for("t/keep", timeout=5).payload == b"kept"


def test_last_will_is_published_when_a_client_dies_abruptly(mosquitto_broker, mqtt_probe):
    watcher = mqtt_probe("watcher").subscribe("rig/status")
    # A separate process holds a connection with a will, announces itself, then is SIGKILLed:
    # no DISCONNECT is ever sent, so the broker must publish the will.
    script = textwrap.dedent(
        f"""
        import time, paho.mqtt.client as mqtt
        c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="doomed")
        c.will_set("rig/status", b"offline", qos=1, retain=True)
        c.connect("{mosquitto_broker.host}", {mosquitto_broker.port}, keepalive=2)
        c.loop_start()
        c.publish("rig/status", b"online", qos=1, retain=True).wait_for_publish(5)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        watcher.wait_for("rig/status", lambda m: m.payload == b"online", timeout=10)
        proc.kill()
        proc.wait()
        will = watcher.wait_for("rig/status", lambda m: m.payload == b"offline", timeout=10)
        assert will.payload == b"offline"
    finally:
        proc.kill()
    # The will was retained: a newcomer learns the client is gone.
    late = mqtt_probe("late").subscribe("rig/status")
    assert late.wait_for("rig/status").payload == b"offline"


def test_start_reports_why_mosquitto_failed(tmp_path, mosquitto_broker):
    clash = EmbeddedBroker(folder=tmp_path / "clash", port=mosquitto_broker.port)
    with pytest.raises(HostdError, match="mosquitto"):
        clash.start(timeout=3)


def test_broker_tied_to_its_parent_ends_when_the_parent_is_killed(tmp_path):
    # hostd's embedded broker must not outlive a `kill -9` of hostd.
    script = textwrap.dedent(
        f"""
        import sys, time
        from hostd.broker import EmbeddedBroker
        b = EmbeddedBroker(folder={str(tmp_path / "tied")!r}, die_with_parent=True).start()
        print(b.port, b.proc.pid, flush=True)
        time.sleep(60)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        port, broker_pid = map(int, parent.stdout.readline().split())
        assert port_accepts("127.0.0.1", port)
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 10
        while port_accepts("127.0.0.1", port) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not port_accepts("127.0.0.1", port), "broker outlived its parent"
    finally:
        parent.kill()
        try:
            os.kill(broker_pid, signal.SIGKILL)
        except (OSError, UnboundLocalError):
            pass


def _uid_of(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("Uid:"):
            return int(line.split()[1])  # the real uid
    raise AssertionError(f"no Uid line for {pid}")


root_only = pytest.mark.skipif(os.geteuid() != 0, reason="only root has privileges to drop")


@root_only
def test_embedded_broker_started_by_root_runs_as_the_mosquitto_user():
    import pwd
    import shutil
    import tempfile

    try:
        user = pwd.getpwnam("mosquitto")
    except KeyError:
        pytest.skip("no mosquitto user")
    top = Path(tempfile.mkdtemp(prefix="arcscan-drop-"))
    top.chmod(0o755)
    broker = EmbeddedBroker(folder=top / "broker")
    try:
        broker.start()
        assert "user mosquitto" in broker.config_path.read_text()
        assert _uid_of(broker.proc.pid) == user.pw_uid
        # Persistence still works as that user: a retained message survives a restart.
        c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
        c.connect(broker.host, broker.port)
        c.loop_start()
        c.publish("t/keep", b"kept", qos=1, retain=True).wait_for_publish(5)
        c.loop_stop()
        c.disconnect()
        broker.stop()
        assert (top / "broker" / "mosquitto.db").stat().st_uid == user.pw_uid
        broker.start()
        got: list = []
        c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
        c.on_message = lambda cl, u, m: got.append(m.payload)
        c.connect(broker.host, broker.port)
        c.subscribe("t/keep", 1)
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            c.loop(0.1)
        c.disconnect()
        assert got == [b"kept"]
    finally:
        broker.stop()
        shutil.rmtree(top, ignore_errors=True)


@root_only
def test_embedded_broker_stays_root_with_a_warning_where_mosquitto_cannot_reach(tmp_path, caplog):
    # pytest's tmp folders are 0700 root: the mosquitto user could not enter them.
    broker = EmbeddedBroker(folder=tmp_path / "closed")
    with caplog.at_level("WARNING", logger="hostd.broker"):
        broker.start()
    try:
        assert "user root" in broker.config_path.read_text()
        assert "runs as root" in caplog.text and str(tmp_path / "closed") in caplog.text
    finally:
        broker.stop()
