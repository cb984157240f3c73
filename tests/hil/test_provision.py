"""`arcscan rig provision`: what it reports when the rig is missing, silent, refuses a value,
or reads back something else, and the input it refuses before opening a port.

The consoles here are FakeConsole, a console on a pty that answers the firmware's console
contract but misbehaves on purpose (rig-host, the real firmware, does not): the run against the
real firmware is tests/hil/test_provision_rig_host.py.
"""

from __future__ import annotations

import json
import os
import select
import threading
import tty
from pathlib import Path

import pytest

from hostd import provision as pv
from hostd.cli import main

pytestmark = pytest.mark.timeout(30)

SECRETS = {"wifi_pass": "correct horse battery", "mqtt_pass": "mqtt-Secret-42"}


class FakeConsole:
    """The console contract on a pty, as a thread: `set`/`get`/`show`/`save`/`reboot`, every
    reply `ok ...` or `error: ...`, `show` closed by `ok`, passwords masked as `(set)`.
    `refuse`, `drop_from_show` and `show_in_clear` make it misbehave on purpose."""

    KEYS = ("wifi_ssid", "wifi_pass", "broker_host", "broker_port", "mqtt_user", "mqtt_pass",
            "rig_id", "ota_pass")

    def __init__(self, saved: Path, refuse: str = "", drop_from_show: str = "",
                 show_in_clear: bool = False) -> None:
        self.saved_path = saved
        self.refuse, self.drop, self.clear = refuse, drop_from_show, show_in_clear
        self.values = {k: "" for k in self.KEYS} | {"broker_port": "1883", "rig_id": "rig1"}
        self.received: list[str] = []
        self.master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, as a UART is
        self.slave, self.path = slave, os.ttyname(slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        os.close(self.master)
        os.close(self.slave)

    def _serve(self) -> None:
        buffer = b""
        os.write(self.master, b"boot noise \xff\xfe\r\nsettings: none stored\r\n")
        while not self._stop.is_set():
            if not select.select([self.master], [], [], 0.05)[0]:
                continue
            buffer += os.read(self.master, 1024)
            while b"\n" in buffer:
                line, _, buffer = buffer.partition(b"\n")
                text = line.decode().strip()
                self.received.append(text)
                if text:
                    reply = self._answer(text)
                    os.write(self.master, "".join(f"{r}\r\n" for r in reply).encode())

    def _shown(self, key: str) -> str:
        if key.endswith("_pass") and not self.clear:
            return "(set)" if self.values[key] else "(empty)"
        return self.values[key]

    def _answer(self, text: str) -> list[str]:
        cmd, _, rest = text.partition(" ")
        key, _, value = rest.partition(" ")
        if cmd == "set" and key in self.values:
            if key == self.refuse:
                return [f"error: {key} refused"]
            self.values[key] = value
            return [f"log: {key} changed", f"ok {key} (save, then reboot to apply)"]
        if cmd == "get" and key in self.values:
            return [f"ok {key} {self._shown(key)}"]
        if cmd == "show":
            return [f"  {k:<12} {self._shown(k)}" for k in self.KEYS if k != self.drop] + ["ok"]
        if cmd == "save":
            self.saved_path.write_text(json.dumps(self.values))
            return ["ok saved"]
        if cmd == "reboot":
            return ["ok rebooting"]
        return [f"error: unknown command {cmd}"]


@pytest.fixture
def console(tmp_path):
    made: list[FakeConsole] = []

    def make(**misbehave) -> FakeConsole:
        made.append(FakeConsole(tmp_path / "settings.json", **misbehave))
        return made[-1]

    yield make
    for c in made:
        c.close()


@pytest.fixture
def secret_files(tmp_path):
    paths = {}
    for key, value in SECRETS.items():
        paths[key] = tmp_path / f"{key}.txt"
        paths[key].write_text(value + "\n")
    return paths


def provision_args(port: str, files: dict, *extra: str) -> list[str]:
    return ["rig", "provision", "--port", port, "--wifi-ssid", "workshop 2G",
            "--wifi-pass-file", str(files["wifi_pass"]), "--broker", "192.168.1.10:1884",
            "--rig-id", "bench-rig", "--mqtt-user", "rig", "--mqtt-pass-file",
            str(files["mqtt_pass"]), "--timeout", "1", *extra]


def test_the_fake_console_takes_a_whole_provisioning(console, secret_files, capsys):
    # The misbehaviour tests below mean something only if the well-behaved fake passes.
    rig = console()
    assert main(provision_args(rig.path, secret_files)) == 0
    saved = json.loads(rig.saved_path.read_text())
    assert saved | SECRETS == saved and saved["rig_id"] == "bench-rig"
    assert rig.received[-3:] == ["show", "save", "reboot"]


def test_a_refused_setting_is_named_and_nothing_is_saved(console, secret_files, capsys):
    rig = console(refuse="broker_port")
    assert main(provision_args(rig.path, secret_files)) == 1
    err = capsys.readouterr().err
    assert "the rig refused `set broker_port 1884`: broker_port refused" in err
    assert not rig.saved_path.exists() and "save" not in rig.received


def test_a_refused_password_is_reported_without_its_value(console, secret_files, capsys):
    rig = console(refuse="wifi_pass")
    assert main(provision_args(rig.path, secret_files)) == 1
    out, err = capsys.readouterr()
    assert "the rig refused `set wifi_pass ***`" in err
    assert SECRETS["wifi_pass"] not in out + err


def test_a_setting_show_does_not_give_back_stops_before_save(console, secret_files, capsys):
    rig = console(drop_from_show="rig_id")
    assert main(provision_args(rig.path, secret_files)) == 1
    assert "`show` does not give back what was set: rig_id not listed" in capsys.readouterr().err
    assert "save" not in rig.received


def test_a_console_that_shows_passwords_in_clear_is_refused(console, secret_files, capsys):
    rig = console(show_in_clear=True)
    assert main(provision_args(rig.path, secret_files)) == 1
    out, err = capsys.readouterr()
    assert "prints wifi_pass in clear" in err and "save" not in rig.received
    assert SECRETS["wifi_pass"] not in out + err


def test_a_silent_console_is_reported_as_no_reply(secret_files, capsys):
    master, slave = os.openpty()  # a port with nothing on its other end
    try:
        tty.setraw(slave)
        path = os.ttyname(slave)
        assert main(provision_args(path, secret_files)) == 1
    finally:
        os.close(master)
        os.close(slave)
    err = capsys.readouterr().err
    assert f"no reply from the rig's console on {path}" in err and "baud rate" in err


def test_a_missing_port_says_so(secret_files, tmp_path, capsys):
    missing = str(tmp_path / "ttyUSB9")
    assert main(provision_args(missing, secret_files)) == 1
    assert f"serial port {missing} does not exist: plug the rig in" in capsys.readouterr().err


@pytest.mark.parametrize("change, words", [
    (["--rig-id", "Bench_Rig"], "rig id 'Bench_Rig' must be 1-32 chars of [a-z0-9-]"),
    (["--broker", "192.168.1.10:0"], "port '0' is not 1-65535"),
    (["--wifi-ssid", "x" * 33], "wifi_ssid is 33 bytes; the rig holds at most 32"),
    (["--wifi-ssid", " lead"], "starts or ends with a space"),
    (["--wifi-pass-file", "/nonexistent/wifi"], "--wifi-pass-file file /nonexistent/wifi: No such file"),
])
def test_bad_input_is_refused_before_the_port_is_opened(console, secret_files, capsys,
                                                        change, words):
    rig = console()
    args = provision_args(rig.path, secret_files)
    at = args.index(change[0])
    args[at:at + 2] = change
    assert main(args) == 1
    assert words in capsys.readouterr().err
    assert rig.received == []


def test_a_short_wifi_passphrase_is_refused_without_showing_it(console, secret_files, capsys):
    secret_files["wifi_pass"].write_text("short\n")
    assert main(provision_args(console().path, secret_files)) == 1
    err = capsys.readouterr().err
    assert "wifi_pass must be 8-63 characters" in err and "short" not in err.split("must")[0]


def test_show_lines_parse_in_the_forms_a_console_prints():
    assert pv.parse_show(["  wifi_ssid    my net", "rig_id: rig1", "broker_port = 1883",
                          "mqtt_pass (set)", "noise line here"]) == {
        "wifi_ssid": "my net", "rig_id": "rig1", "broker_port": "1883", "mqtt_pass": "(set)"}
