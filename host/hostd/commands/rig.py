"""`arcscan rig ...`: drive the rig directly over MQTT (status, home, move, stop, estop, reset, config).

Each command is one protocol exchange through hostd.rig.RigClient; it never bypasses the rig's
own checks (limits, homing, e-stop are the firmware's to enforce).
"""

from __future__ import annotations

import argparse
import json
import logging
from typing import Any

from hostd.commands.calibrate import register_rig
from hostd.config import resolve_endpoint
from hostd.errors import HostdError


def add_connection_args(parser: argparse.ArgumentParser, job_api: bool = True) -> None:
    """--broker, credentials and --data-dir, shared by the rig and scan commands; --hostd too
    where the command talks to a job API (`job_api`), not on the rig commands, which talk to a
    rig (--rig-id) whichever hostd drives it."""
    g = parser.add_argument_group("connection (default: the broker of the local hostd)")
    g.add_argument("--broker", help="host:port of the MQTT broker")
    g.add_argument("--username", help="MQTT user name (or $ARCSCAN_MQTT_USERNAME)")
    g.add_argument("--password-file", help="file holding the MQTT password (or $ARCSCAN_MQTT_PASSWORD)")
    g.add_argument("--tls-ca", help="CA (or self-signed) certificate of the broker's TLS listener: speak TLS")
    g.add_argument("--data-dir", help="data dir of the local hostd (default: XDG data dir)")
    g.add_argument("--config", help="hostd TOML config to read the broker from")
    if not job_api:
        return
    # Also before the command (`arcscan --hostd ID scan list`): no default here, or it would
    # overwrite the one given there.
    g.add_argument("--hostd", metavar="ID", default=argparse.SUPPRESS,
                   help="the job API of the hostd with this id (arcscan/v1/hostd/ID/); default: the "
                        "running hostd's, else the config's [hostd] id, else the single root")


def endpoint(args: argparse.Namespace, rig_id: str | None = None):
    return resolve_endpoint(args.broker, args.data_dir, args.config, args.username,
                            args.password_file, rig_id, args.tls_ca, getattr(args, "hostd", None))


def _client(args: argparse.Namespace):
    from hostd.rig import RigClient

    if not getattr(args, "verbose", False):
        # The link's connect/online notes belong in hostd's log, not in a one-shot command.
        logging.getLogger("hostd.rig").setLevel(logging.WARNING)
    if getattr(args, "hostd", None) is not None:
        # Only `arcscan --hostd ID rig ...` gets here: the rig commands take no --hostd.
        raise HostdError(f"--hostd {args.hostd}: the rig commands talk to a rig, not to a hostd's "
                         f"job API; name the rig with --rig-id")
    ep = endpoint(args, getattr(args, "rig_id", None))
    client = RigClient(ep.host, ep.port, ep.rig_id, username=ep.username, password=ep.password,
                       ack_timeout=args.ack_timeout, retries=3, tls_ca=ep.tls_ca)
    try:
        client.start(timeout=args.timeout)
    except HostdError as exc:
        client.close()
        raise HostdError(f"{exc} (broker from {ep.source}; pass --broker HOST:PORT)") from None
    return client


def _out(args: argparse.Namespace, obj: Any, text: str) -> None:
    print(json.dumps(obj, indent=2, default=str) if args.json else text)


def _status(args: argparse.Namespace) -> int:
    client = _client(args)
    try:
        # Status and state are retained: they arrive right after subscribing.
        client._wait(lambda: client.status is not None and client.state is not None, args.timeout)
        state = client.state
        data = dict(state.data) if state else None
        _out(args, {"rig": client.rig_id, "status": client.status, "state": data},
             f"rig {client.rig_id}: {client.status or 'unknown (no status retained)'}"
             + (f", {state.mode}, arc {state.arc:g}, table {state.table:g}, "
                f"homed {'yes' if state.homed else 'no'}, fw {state.fw}" if state else ""))
        return 0 if client.status == "online" else 1
    finally:
        client.close()


def _home(args: argparse.Namespace) -> int:
    client = _client(args)
    try:
        client.wait_online(args.timeout)
        ev = client.home(timeout=args.move_timeout)
        _out(args, dict(ev.data), f"homed: arc {ev.data.get('arc', '?')}, table {ev.data.get('table', '?')}")
        return 0
    finally:
        client.close()


def _move(args: argparse.Namespace) -> int:
    if args.arc is None and args.table is None:
        raise HostdError("rig move needs --arc and/or --table (degrees)")
    client = _client(args)
    try:
        client.wait_online(args.timeout)
        ev = client.move(args.arc, args.table, args.speed, timeout=args.move_timeout)
        _out(args, dict(ev.data), f"arrived: arc {ev.data.get('arc')}, table {ev.data.get('table')}")
        return 0
    finally:
        client.close()


def _simple(op: str):
    def run(args: argparse.Namespace) -> int:
        client = _client(args)
        try:
            client.wait_online(args.timeout)
            getattr(client, op)()
            _out(args, {"op": op, "ok": True}, f"{op}: ok")
            return 0
        finally:
            client.close()
    return run


def _parse_setting(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise HostdError(f"--set {text!r} is not KEY=VALUE")
    try:
        return key, json.loads(value)
    except ValueError:
        raise HostdError(f"--set {key}: {value!r} is not a number or true/false") from None


def _config(args: argparse.Namespace) -> int:
    client = _client(args)
    try:
        client.wait_online(args.timeout)
        if args.set:
            config = client.set_config(dict(_parse_setting(s) for s in args.set))
            config = config or client.get_config()
        else:
            config = client.get_config()
        _out(args, config, "\n".join(f"{k} = {v}" for k, v in sorted(config.items())))
        return 0
    finally:
        client.close()


def _provision(args: argparse.Namespace) -> int:
    from hostd import provision as pv

    def secret(path: str | None, what: str) -> str | None:
        return None if path is None else pv.read_secret(path, what)

    settings = pv.settings_from(
        args.wifi_ssid, secret(args.wifi_pass_file, "--wifi-pass-file"), args.broker,
        args.rig_id, args.mqtt_user, secret(args.mqtt_pass_file, "--mqtt-pass-file"),
        secret(args.ota_pass_file, "--ota-pass-file"))
    report = (lambda step: None) if args.json else (lambda step: print(step, flush=True))
    if not args.verbose:
        # --wait-online's broker link notes (connected, the rig's boot) repeat what it reports.
        logging.getLogger("hostd.rig").setLevel(logging.ERROR)
    with pv.Console(args.port, args.baud, args.timeout) as console:
        pv.provision(console, settings, reboot=not args.no_reboot, report=report)
    if args.wait_online:
        pv.wait_online(settings, args.wait_online, report)
    summary = pv.summary(settings, args.port)
    _out(args, summary, f"rig {settings.rig_id} provisioned on {args.port}: Wi-Fi "
         f"{settings.wifi_ssid!r}, broker {summary['broker']}"
         + (f" as {settings.mqtt_user}" if settings.mqtt_user else ""))
    return 0


def _add_provision(rig_sub: argparse._SubParsersAction) -> None:
    p = rig_sub.add_parser(
        "provision", help="write Wi-Fi, broker and rig id to a rig over its serial console",
        description="Sets the values with the console's `set`, reads them back with `show`, "
                    "then `save` and `reboot`. Passwords come from files and are never shown.")
    p.add_argument("--port", required=True, help="serial port of the rig, e.g. /dev/ttyUSB0")
    p.add_argument("--wifi-ssid", required=True)
    p.add_argument("--wifi-pass-file", required=True,
                   help="file holding the Wi-Fi passphrase (empty file: an open network)")
    p.add_argument("--broker", required=True, help="HOST:PORT of the MQTT broker the rig uses")
    p.add_argument("--rig-id", required=True, help="1-32 chars of [a-z0-9-]")
    p.add_argument("--mqtt-user", help="MQTT user name of the rig (\"\": none)")
    p.add_argument("--mqtt-pass-file", help="file holding the rig's MQTT password")
    p.add_argument("--ota-pass-file", help="file holding the OTA password (empty file: OTA off)")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--timeout", type=float, default=3.0, help="seconds per console reply")
    p.add_argument("--no-reboot", action="store_true", help="save, but do not reboot")
    p.add_argument("--wait-online", type=float, metavar="SECONDS",
                   help="after the reboot, wait until the rig is online on its broker")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_provision)


def register(subparsers: argparse._SubParsersAction) -> None:
    rig = subparsers.add_parser("rig", help="drive the rig directly (status, home, move, ...)")
    rig_sub = rig.add_subparsers(dest="rig_command", metavar="RIGCMD", required=True)

    def sub(name: str, help_: str, func) -> argparse.ArgumentParser:
        p = rig_sub.add_parser(name, help=help_)
        p.add_argument("--rig-id", help="rig id (default: the local hostd's rig)")
        p.add_argument("--json", action="store_true", help="print JSON")
        p.add_argument("--timeout", type=float, default=5.0, help="seconds to reach broker and rig")
        p.add_argument("--ack-timeout", type=float, default=1.0)
        p.add_argument("--move-timeout", type=float, default=120.0)
        add_connection_args(p, job_api=False)
        p.set_defaults(func=func)
        return p

    sub("status", "show the rig's status and state", _status)
    sub("home", "home the arc (and the table to 0)", _home)
    move = sub("move", "move to --arc/--table degrees and wait until arrived", _move)
    move.add_argument("--arc", type=float)
    move.add_argument("--table", type=float)
    move.add_argument("--speed", type=float, help="arc speed in deg/s")
    sub("stop", "stop the motion in progress", _simple("stop"))
    sub("estop", "e-stop: halt at once; only reset clears it", _simple("estop"))
    sub("reset", "clear a fault or e-stop (the rig must be homed again)", _simple("reset"))
    cfg = sub("config", "print the rig's config, or change it with --set KEY=VALUE", _config)
    cfg.add_argument("--set", action="append", metavar="KEY=VALUE")
    _add_provision(rig_sub)
    register_rig(rig_sub)  # offline: fits a scan's refined poses, needs no rig


