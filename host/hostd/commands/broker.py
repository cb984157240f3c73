"""`arcscan broker init DIR --rig ID ...`: a locked-down mosquitto for a lab network.

It writes the files (hostd.broker.init_locked_broker) and prints what goes where; it never
starts, stops or edits a running broker, and it never prints a password.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import socket
import ssl
from pathlib import Path

from hostd.broker import LockedBroker, hostd_map, hostd_user, init_locked_broker
from hostd.config import parse_host_port


def _address(listen: tuple[str, int]) -> str:
    host = listen[0]
    if host in ("0.0.0.0", "::", ""):
        host = socket.gethostname()
    return f"{host}:{listen[1]}"


def sha1_fingerprint(cert: Path) -> str:
    """The first certificate in a PEM file as the rig's ``broker_fp``: SHA-1, ``AA:BB:...``."""
    der = ssl.PEM_cert_to_DER_cert(Path(cert).read_text())
    return ":".join(f"{b:02X}" for b in hashlib.sha1(der).digest())


def _summary(lb: LockedBroker, rigs: list[str], operator: str) -> dict:
    plain = _address(lb.listen)
    return {
        "folder": str(lb.folder), "config": str(lb.config), "passwd": str(lb.passwd),
        "acl": str(lb.acl), "listen": plain,
        "tls_listen": _address(lb.tls_listen) if lb.tls_listen else None,
        "tls_cert": str(lb.tls_cert) if lb.tls_cert else None,
        "tls_sha1": sha1_fingerprint(lb.tls_cert) if lb.tls_cert else None,
        "secrets": {user: str(path) for user, path in lb.secrets.items()},
        "rigs": rigs, "operator": operator,
        # One entry per hostd user: its [hostd] id (null: the single root) and the rigs it drives.
        "hostds": [{"id": h, "user": hostd_user(h), "rigs": r} for h, r in lb.hostds.items()],
    }


def _init(args: argparse.Namespace) -> int:
    listen = parse_host_port(args.listen, what="--listen")
    tls_listen = parse_host_port(args.tls_listen, 8883, what="--tls-listen") \
        if args.tls_listen else None
    self_signed = [n.strip() for n in args.self_signed.split(",") if n.strip()] \
        if args.self_signed else None
    # `arcscan --hostd ID broker init ...` names a hostd as well as `broker init --hostd ID`.
    specs = ([args.hostd] if getattr(args, "hostd", None) else []) + (args.hostd_ids or [])
    lb = init_locked_broker(args.dir, args.rig, listen=listen, tls_listen=tls_listen,
                            tls_cert=args.tls_cert, tls_key=args.tls_key,
                            self_signed=self_signed, operator=args.operator,
                            operator_drives_rigs=args.operator_drives_rigs,
                            run_as=args.run_as, force=args.force,
                            hostds=hostd_map(specs, args.single_root_hostd) or None)
    info = _summary(lb, args.rig, args.operator)
    if args.json:
        print(json.dumps(info))
        return 0
    addr = info["tls_listen"] or info["listen"]
    print(f"wrote {lb.folder}: mosquitto.conf, passwd ({len(lb.secrets)} users, hashed), acl, "
          f"secrets/ (one password file per user, 0600)"
          + (", tls/" if self_signed else ""))
    print(f"anonymous access is off; listener {info['listen']}"
          + (f", TLS listener {info['tls_listen']}" if lb.tls_listen else ""))
    print(f"\nstart it:\n  mosquitto -c {lb.config}")
    for h, rigs in lb.hostds.items():
        user = hostd_user(h)
        where = f"hostd {h!r}" if h else "hostd"
        print(f"\n{where}: its hostd.toml (copy the password file, mode 0600, owned by hostd's "
              f"user); it may " + (f"serve only arcscan/v1/hostd/{h}/ and " if h else
                                   "serve only arcscan/v1/hostd/ (no id's root) and "
                                   if len(lb.hostds) > 1 else "")
              + f"drive {', '.join(rigs)}:")
        if h:
            print(f'  [hostd]\n  id = "{h}"')
        print(f'  [broker]\n  url = "{info["listen"]}"\n  username = "{user}"\n'
              f'  password_file = "{lb.secrets[user]}"')
        print(f'  [rig]\n  id = "{rigs[0]}"'
              + (f"                   # or one of {', '.join(rigs[1:])}" if len(rigs) > 1 else ""))
    print("\neach rig (user = its id; it may read only its cmd and write only its "
          "status/ack/event/state):")
    for rig in args.rig:
        print(f"  arcscan rig provision --port /dev/ttyUSB0 --rig-id {rig} --broker "
              f"{info['listen']} --mqtt-user {rig} --mqtt-pass-file {lb.secrets[rig]} "
              f"--wifi-ssid SSID --wifi-pass-file FILE")
    print(f"\nthe operator's CLI (job API only"
          + (", and the rigs' commands" if args.operator_drives_rigs else "") + "):")
    for h in lb.hostds:
        print(f"  arcscan {f'--hostd {h} ' if h else ''}scan list --broker {info['listen']} "
              f"--username {args.operator} --password-file {lb.secrets[args.operator]}")
    if lb.tls_listen:
        print(f"\nTLS clients trust {lb.tls_cert} and connect to {addr}: in hostd.toml")
        print(f'  url = "{info["tls_listen"]}"\n  tls_ca = "{lb.tls_cert}"')
        print(f"and on the CLI --broker {info['tls_listen']} --tls-ca {lb.tls_cert}")
        print(f"rig-sim: --tls-ca {lb.tls_cert}; a rig on its serial console (it pins the "
              f"certificate; renew it and set it again):\n"
              f"  set broker_port {lb.tls_listen[1]}\n  set broker_fp {info['tls_sha1']}\n  save")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    broker = subparsers.add_parser("broker", help="set up a locked-down MQTT broker")
    sub = broker.add_subparsers(dest="broker_command", metavar="BROKERCMD", required=True)
    p = sub.add_parser(
        "init", help="write a mosquitto config with users, ACLs and optional TLS",
        description="Anonymous access off; users hostd (or hostd-ID per --hostd), an operator "
                    "and one per rig, each with a random password in DIR/secrets/USER.pw; ACLs: "
                    "a rig reads only its own cmd and writes only its own status/ack/event/state, "
                    "hostd drives the rigs and serves the job API (hostd-ID only its own root "
                    "arcscan/v1/hostd/ID/ and its rigs; hostd only the single root beside "
                    "them with --single-root-hostd), the operator uses every job API.")
    p.add_argument("dir", help="folder for mosquitto.conf, passwd, acl, secrets/, data/")
    p.add_argument("--rig", action="append", required=True, metavar="ID",
                   help="a rig's id (1-32 chars of [a-z0-9-]); repeat for each rig")
    p.add_argument("--hostd", action="append", dest="hostd_ids", metavar="ID[:RIG[,RIG]]",
                   help="a hostd with this [hostd] id: user hostd-ID, which may publish only under "
                        "arcscan/v1/hostd/ID/ and drive the rigs named after the colon (none "
                        "named: every --rig); repeat for each hostd. Without it one user hostd "
                        "serves arcscan/v1/hostd/ and drives every rig")
    p.add_argument("--single-root-hostd", nargs="?", const="", metavar="RIG[,RIG]",
                   help="with --hostd: a hostd without an id as well (user hostd, the single root "
                        "arcscan/v1/hostd/ and none of the ids' roots), driving the rigs named "
                        "(none named: every --rig)")
    p.add_argument("--listen", default="0.0.0.0:1883", metavar="HOST:PORT",
                   help="the plain listener (default 0.0.0.0:1883)")
    p.add_argument("--tls-listen", metavar="HOST:PORT", help="a TLS listener as well")
    p.add_argument("--tls-cert", help="server certificate (PEM) for the TLS listener")
    p.add_argument("--tls-key", help="its private key (PEM)")
    p.add_argument("--self-signed", metavar="NAME[,NAME]",
                   help="make a self-signed pair for these host names / IP addresses")
    p.add_argument("--operator", default="operator", help="the operator's user name")
    p.add_argument("--operator-drives-rigs", action="store_true",
                   help="let the operator command rigs directly (arcscan rig ...)")
    p.add_argument("--run-as", metavar="USER",
                   help="the user mosquitto drops to when started as root (it reads its files "
                        "again as that user on a reload)")
    p.add_argument("--force", action="store_true", help="replace an existing config")
    p.add_argument("--json", action="store_true", help="print the paths as JSON")
    p.set_defaults(func=_init)
