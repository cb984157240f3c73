"""Provisioning a rig over its serial console: Wi-Fi, broker and rig id written with `set`,
read back with `show` and compared, then `save` and `reboot`.

It speaks only the console's line protocol (every reply line starts with `ok` or `error:`;
`show` ends with a line `ok`) and never prints, logs or puts in an error a password.
"""

from __future__ import annotations

import errno
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from hostd import protocol
from hostd.config import ConfigError, parse_host_port
from hostd.errors import HostdError

BAUD = 115200  # firmware/src/board.h kSerialBaud

# The firmware's Settings fields (firmware/src/settings.h): the longest value each holds, in
# bytes. Secrets are written but never shown: the console's `show` masks them.
FIELD_BYTES = {"wifi_ssid": 32, "wifi_pass": 64, "broker_host": 64, "mqtt_user": 32,
               "mqtt_pass": 64, "rig_id": 32, "ota_pass": 32}
SECRETS = frozenset({"wifi_pass", "mqtt_pass", "ota_pass"})
# Every setting, in the order provisioning sets them.
KEYS = ("wifi_ssid", "wifi_pass", "broker_host", "broker_port", "rig_id", "mqtt_user",
        "mqtt_pass", "ota_pass")
# What `show` prints for a secret: "(set)" / "(empty)" on the device.
_SHOWN_EMPTY = ("", "(empty)", "(none)", "-")
_OK = re.compile(r"ok(\s|$)")
_ERROR = "error:"


class ProvisionError(HostdError):
    """Provisioning failed; the message says at which step and what to check."""


class Refused(ProvisionError):
    """The console answered `error: ...`."""


class NoReply(ProvisionError):
    """The console said nothing that ends a reply in time."""


@dataclass(frozen=True)
class Settings:
    """What provisioning writes. None: left as the rig has it."""

    wifi_ssid: str
    wifi_pass: str
    broker_host: str
    broker_port: int
    rig_id: str
    mqtt_user: str | None = None
    mqtt_pass: str | None = None
    ota_pass: str | None = None

    def items(self) -> list[tuple[str, str]]:
        """(key, console text) in the order they are set; refuses what the console cannot carry."""
        out = []
        for key in KEYS:
            value = getattr(self, key)
            if value is None:
                continue
            text = str(value)
            check_value(key, text)
            out.append((key, text))
        return out


def check_value(key: str, text: str) -> None:
    """A value the console can take in one `set KEY VALUE` line and `show` can give back."""
    what = key if key in SECRETS else f"{key} {text!r}"
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in text):
        raise ProvisionError(f"{what} holds a control character (newline, tab ...); "
                             "the console takes one line per setting")
    if text != text.strip():
        raise ProvisionError(f"{what} starts or ends with a space, which the console drops")
    limit = FIELD_BYTES.get(key)
    if limit is not None and len(text.encode("utf-8")) > limit:
        raise ProvisionError(f"{key} is {len(text.encode('utf-8'))} bytes; the rig holds at "
                             f"most {limit}")
    wpa = 8 <= len(text) <= 63 or re.fullmatch(r"[0-9a-fA-F]{64}", text)
    if key == "wifi_pass" and text and not wpa:
        raise ProvisionError("wifi_pass must be 8-63 characters (a WPA2 passphrase) or 64 hex "
                             "digits; leave the file empty for an open network")
    if key == "rig_id":
        try:
            protocol.topic(text, "cmd")
        except protocol.ProtocolError as exc:
            raise ProvisionError(exc.msg) from None
    if key == "broker_port" and not (text.isdigit() and 0 < int(text) < 65536):
        raise ProvisionError(f"broker_port {text!r} is not 1-65535")


def read_secret(path: str | Path, what: str) -> str:
    """A password from a file (its one line; a trailing newline is not part of it)."""
    p = Path(path).expanduser()
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ProvisionError(f"{what} file {p}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ProvisionError(f"{what} file {p} is not UTF-8 text") from None
    text = text.rstrip("\r\n")
    if "\n" in text:
        raise ProvisionError(f"{what} file {p} holds more than one line")
    return text


def settings_from(wifi_ssid: str, wifi_pass: str, broker: str, rig_id: str,
                  mqtt_user: str | None = None, mqtt_pass: str | None = None,
                  ota_pass: str | None = None) -> Settings:
    try:
        host, port = parse_host_port(broker)
    except ConfigError as exc:
        raise ProvisionError(str(exc)) from None
    settings = Settings(wifi_ssid, wifi_pass, host, port, rig_id, mqtt_user, mqtt_pass, ota_pass)
    settings.items()  # every value checked before the port is opened
    return settings


class Console:
    """The rig's serial console: one command line out, its reply lines back."""

    def __init__(self, port: str, baud: int = BAUD, timeout: float = 3.0) -> None:
        import serial  # pyserial: only provisioning needs it

        self.port, self.timeout = port, timeout
        self._buffer = b""
        ser = serial.Serial()
        ser.port, ser.baudrate, ser.timeout = port, baud, 0.05
        ser.exclusive = True
        # Deasserted DTR and RTS: on boards with the auto-reset circuit (NodeMCU, D1 mini)
        # asserting them holds the ESP8266 in reset or in its boot loader.
        ser.dtr = ser.rts = False
        try:
            ser.open()
        except serial.SerialException as exc:
            raise ProvisionError(_open_error(port, exc)) from None
        self._serial = ser

    def close(self) -> None:
        self._serial.close()

    def __enter__(self) -> "Console":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write_line(self, line: str) -> None:
        import serial

        try:
            self._serial.write(line.encode("utf-8") + b"\n")
            self._serial.flush()
        except (serial.SerialException, OSError) as exc:
            raise ProvisionError(f"cannot write to {self.port}: {exc}") from None

    def read_line(self, deadline: float) -> str | None:
        """The next line (without its end), or None when the deadline passes first."""
        import serial

        while b"\n" not in self._buffer:
            if time.monotonic() >= deadline:
                return None
            try:
                chunk = self._serial.read(max(1, self._serial.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise ProvisionError(f"{self.port} went away: {exc}") from None
            self._buffer += chunk
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line.decode("utf-8", "replace").strip("\r")

    def drain(self, quiet: float = 0.2) -> None:
        """Drop what the rig printed before (boot messages, logs) until it is quiet."""
        while self.read_line(time.monotonic() + quiet) is not None:
            pass
        self._buffer = b""

    def command(self, line: str, shown: str | None = None, multi: bool = False,
                timeout: float | None = None) -> list[str]:
        """Send `line`, return its reply: the `ok ...` line, or for `multi` every line before
        the closing `ok`. An `error:` reply raises. `shown` is how the command appears in
        errors (a `set` of a secret must not appear with its value)."""
        shown = shown or line
        self.write_line(line)
        deadline = time.monotonic() + (timeout or self.timeout)
        lines: list[str] = []
        while True:
            got = self.read_line(deadline)
            if got is None:
                raise NoReply(
                    f"no reply to `{shown}` from {self.port} in {timeout or self.timeout:g}s"
                    + (f" (it printed: {_tail(lines)})" if lines else ""))
            text = got.strip()
            if text.startswith(_ERROR):
                raise Refused(f"the rig refused `{shown}`: {text[len(_ERROR):].strip()}")
            if _OK.match(text):
                return lines if multi else [text]
            if multi:
                lines.append(text)
            # Anything else before a single-line reply is the rig's own log output.


def _tail(lines: list[str]) -> str:
    return " | ".join(lines[-3:])


def _open_error(port: str, exc: Exception) -> str:
    code = getattr(exc, "errno", None)
    if code == errno.ENOENT or not Path(port).exists():
        return (f"serial port {port} does not exist: plug the rig in and look for it "
                "(ls /dev/ttyUSB* /dev/ttyACM*)")
    if code in (errno.EACCES, errno.EPERM):
        return (f"no permission to open {port}: add yourself to its group "
                f"(sudo usermod -aG dialout $USER, then log in again)")
    if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK):
        return f"{port} is in use by another program (pio device monitor?): close it first"
    return f"cannot open {port}: {exc}"


def parse_show(lines: list[str]) -> dict[str, str]:
    """`show`'s lines ("  key value", also "key: value" / "key = value") -> {key: value}."""
    shown: dict[str, str] = {}
    for line in lines:
        m = re.match(r"\s*([a-z_]+)\s*[:=]?\s*(.*?)\s*$", line)
        if m and m.group(1) in KEYS:
            shown[m.group(1)] = m.group(2)
    return shown


def verify(wanted: list[tuple[str, str]], shown: dict[str, str]) -> None:
    """What `show` reports matches what was set; secrets only as set or empty, never in clear."""
    wrong = []
    for key, value in wanted:
        if key not in shown:
            wrong.append(f"{key} not listed")
        elif key in SECRETS:
            if value and shown[key] == value:
                raise ProvisionError(f"the rig's `show` prints {key} in clear; its firmware "
                                     "must mask passwords (nothing was saved)")
            if bool(value) == (shown[key] in _SHOWN_EMPTY):
                wrong.append(f"{key} shown as {shown[key] or 'empty'!r}, "
                             f"expected {'set' if value else 'empty'}")
        elif shown[key] != value:
            wrong.append(f"{key} is {shown[key]!r}, expected {value!r}")
    if wrong:
        raise ProvisionError("`show` does not give back what was set: " + "; ".join(wrong)
                             + " (nothing was saved)")


def provision(console: Console, settings: Settings, reboot: bool = True,
              report: Callable[[str], None] = lambda step: None) -> dict[str, str]:
    """Set every value, verify with `show`, `save`, `reboot`. Returns what `show` printed
    (secrets as the rig masks them). Raises ProvisionError at the first step that fails;
    until `save` succeeds the rig keeps its stored settings."""
    items = settings.items()
    console.drain()
    _handshake(console)
    for key, value in items:
        shown = f"set {key} ***" if key in SECRETS else f"set {key} {value}"
        line = f"set {key} {value}" if value else f"set {key}"
        console.command(line, shown=shown)
        report(f"{shown}: ok")
    shown_settings = parse_show(console.command("show", multi=True))
    verify(items, shown_settings)
    report(f"show: all {len(items)} settings read back as set")
    console.command("save")
    report("save: ok")
    if reboot:
        _reboot(console)
        report("reboot: ok")
    return shown_settings


def _handshake(console: Console, tries: int = 3) -> None:
    """One reply proves the console is there (a board reset by opening the port is booting)."""
    for attempt in range(tries):
        try:
            console.command("get rig_id", timeout=max(0.3, console.timeout / tries))
            return
        except Refused:
            return  # an `error:` reply: still a console that answers
        except NoReply:
            if attempt == tries - 1:
                raise ProvisionError(
                    f"no reply from the rig's console on {console.port}: check that the rig "
                    f"is powered and running the ArcScan firmware, the baud rate ({BAUD}), and "
                    "that no other program holds the port") from None
            console.drain()


def _reboot(console: Console) -> None:
    """`reboot`: an `ok`, or silence as the board restarts mid-reply, both count as done."""
    try:
        console.command("reboot", timeout=2.0)
    except Refused:
        raise
    except ProvisionError:
        pass  # no reply, or the port went away: a restarting board cuts its console


def wait_online(settings: Settings, timeout: float, report: Callable[[str], None]) -> None:
    """After the reboot, wait for the rig's retained `online` on the broker it was given."""
    from hostd.rig import RigClient

    client = RigClient(settings.broker_host, settings.broker_port, settings.rig_id,
                       username=settings.mqtt_user or None, password=settings.mqtt_pass or None)
    try:
        client.start(timeout=timeout)
        client.wait_online(timeout)
    except HostdError as exc:
        raise ProvisionError(f"saved and rebooted, but the rig did not come online: {exc}; "
                             "watch its console (pio device monitor) for the Wi-Fi and MQTT "
                             "messages") from None
    finally:
        client.close()
    report(f"rig {settings.rig_id} is online on {settings.broker_host}:{settings.broker_port}")


def summary(settings: Settings, port: str) -> dict[str, Any]:
    """What was provisioned, without a password (for --json and the last line)."""
    return {"port": port, "rig_id": settings.rig_id, "wifi_ssid": settings.wifi_ssid,
            "broker": f"{settings.broker_host}:{settings.broker_port}",
            "mqtt_user": settings.mqtt_user, "ota_pass_set": bool(settings.ota_pass)}
