"""`arcscan rig provision` against rig-host (the firmware's own glue, firmware/src, built for
Linux) through its pty: what the firmware saved in its LittleFS folder is what was set, and
after the reboot the rig comes online on the broker under its new id."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from hostd.cli import main
from hostd.process import die_with_parent

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[2]
RIG_HOST = REPO / "build" / "firmware" / "rig-host"
WIFI_PASS = "correct horse battery"
MQTT_PASS = "mqtt-Secret-42"


@pytest.fixture
def rig_host(tmp_path, mosquitto_broker):
    """rig-host with an empty LittleFS folder, its console on a pty, its network on the broker."""
    assert RIG_HOST.is_file(), f"{RIG_HOST} is missing: build it with `make firmware`"
    fs = tmp_path / "fs"
    fs.mkdir()
    out = tmp_path / "rig-host.out"
    with open(out, "wb") as stdout, open(tmp_path / "rig-host.log", "wb") as stderr:
        proc = subprocess.Popen([str(RIG_HOST), "--fs", str(fs), "--serial-pty", "--broker",
                                 mosquitto_broker.address], stdout=stdout, stderr=stderr,
                                preexec_fn=die_with_parent())
    try:
        deadline = time.monotonic() + 10
        while not out.read_text().startswith("serial: ") or "\n" not in out.read_text():
            assert proc.poll() is None, f"rig-host exited {proc.returncode}: " \
                                        f"{(tmp_path / 'rig-host.log').read_text()[-500:]}"
            assert time.monotonic() < deadline, "rig-host printed no `serial: PATH` in 10 s"
            time.sleep(0.02)
        yield out.read_text().splitlines()[0].removeprefix("serial: ").strip(), fs
    finally:
        proc.kill()
        proc.wait()


def test_provision_saves_what_it_set_and_the_rebooted_rig_comes_online_under_its_new_id(
        rig_host, mosquitto_broker, tmp_path, capsys):
    port, fs = rig_host
    (tmp_path / "wifi").write_text(WIFI_PASS + "\n")
    (tmp_path / "mqtt").write_text(MQTT_PASS + "\n")
    code = main(["rig", "provision", "--port", port, "--wifi-ssid", "workshop 2G",
                 "--wifi-pass-file", str(tmp_path / "wifi"), "--broker", mosquitto_broker.address,
                 "--rig-id", "bench-rig", "--mqtt-user", "rig", "--mqtt-pass-file",
                 str(tmp_path / "mqtt"), "--wait-online", "20"])
    out, err = capsys.readouterr()
    assert code == 0, out + err
    saved = json.loads((fs / "settings.json").read_text())
    assert {k: saved[k] for k in ("wifi_ssid", "wifi_pass", "broker_host", "broker_port",
                                  "rig_id", "mqtt_user", "mqtt_pass")} == {
        "wifi_ssid": "workshop 2G", "wifi_pass": WIFI_PASS, "broker_host": mosquitto_broker.host,
        "broker_port": mosquitto_broker.port, "rig_id": "bench-rig", "mqtt_user": "rig",
        "mqtt_pass": MQTT_PASS}
    assert saved["ota_pass"] == ""  # not given: left as it was
    assert "set wifi_pass ***: ok" in out and "show: all 7 settings read back as set" in out
    assert f"rig bench-rig is online on {mosquitto_broker.address}" in out
    assert WIFI_PASS not in out + err and MQTT_PASS not in out + err
