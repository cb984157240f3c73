"""A private mosquitto broker on loopback (hostd's embedded broker, the tests' broker), and the
locked-down config of a broker on the network (`arcscan broker init`): users, ACLs, TLS.

It writes configs in its own folders and never touches a system mosquitto service; the embedded
broker listens on 127.0.0.1 only and never keeps root's privileges when it can do without them.
"""

from __future__ import annotations

import getpass
import grp
import logging
import os
import pwd
import secrets
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from hostd import process, protocol
from hostd.api import API_ROOT, TOPICS as API_TOPICS, api_root
from hostd.config import hostd_id_problem
from hostd.errors import HostdError

log = logging.getLogger(__name__)

MOSQUITTO_CANDIDATES = ("/usr/sbin/mosquitto", "/usr/bin/mosquitto")
# The unprivileged user Debian's mosquitto package creates; mosquitto switches to it by itself
# when started as root without a `user` line.
BROKER_USER = "mosquitto"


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


def reachable_by(user: pwd.struct_passwd, path: Path) -> bool:
    """Whether `user` may enter every folder from / down to `path` (mode bits, not ACLs)."""
    groups = {user.pw_gid} | {g.gr_gid for g in _groups_of(user.pw_name)}
    for folder in [path, *path.parents]:
        st = folder.stat()
        if st.st_uid == user.pw_uid:
            bit = 0o100
        elif st.st_gid in groups:
            bit = 0o010
        else:
            bit = 0o001
        if not st.st_mode & bit:
            return False
    return True


def _groups_of(name: str) -> list:
    return [g for g in grp.getgrall() if name in g.gr_mem]


def unprivileged_user(folder: Path) -> pwd.struct_passwd | None:
    """The `mosquitto` user where it exists and can reach `folder`'s parent, else None."""
    try:
        user = pwd.getpwnam(BROKER_USER)
    except KeyError:
        return None
    return user if reachable_by(user, folder.resolve().parent) else None


def hand_over(folder: Path, user: pwd.struct_passwd) -> None:
    """Give `folder` and what is in it (config, persistence, log) to `user`, closed to others."""
    for path in [folder, *folder.rglob("*")]:
        os.chown(path, user.pw_uid, user.pw_gid, follow_symlinks=False)
    folder.chmod(0o700)


class EmbeddedBroker:
    """mosquitto on 127.0.0.1:`port` with a generated config and persistence in `folder`.

    Retained messages persist across `stop()`/`start()` (as they do on a real broker), so a
    broker restart mid-scan behaves like the real thing.
    """

    def __init__(self, folder: Path | str | None = None, port: int | None = None,
                 die_with_parent: bool = False, config: Path | str | None = None,
                 host: str = "127.0.0.1") -> None:
        self._own_folder = folder is None
        self.folder = Path(folder) if folder else Path(tempfile.mkdtemp(prefix="arcscan-broker-"))
        self.folder.mkdir(parents=True, exist_ok=True)
        self.host = host
        self.port = port or free_loopback_port()
        # A config written elsewhere (`arcscan broker init`) is run as it is; its listener must
        # be host:port, which start() waits on.
        self._given_config = Path(config) if config else None
        self.proc: subprocess.Popen | None = None
        # hostd's own broker ends with hostd (even on kill -9); it saves its retained messages
        # on SIGTERM, so a restarted hostd finds them again.
        self._preexec = process.die_with_parent(signal.SIGTERM) if die_with_parent else None

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def config_path(self) -> Path:
        return self._given_config or self.folder / "mosquitto.conf"

    @property
    def log_path(self) -> Path:
        return self.folder / "mosquitto.log"

    def write_config(self) -> Path:
        if self._given_config:
            return self._given_config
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
            f"user {self._run_as()}",
        ]
        self.config_path.write_text("\n".join(lines) + "\n")
        return self.config_path

    def _run_as(self) -> str:
        """The user mosquitto runs as: the caller, or (called by root) the `mosquitto` user when
        it can reach this folder, which is then handed to it; root only where it cannot."""
        if os.geteuid() != 0:
            return getpass.getuser()
        user = unprivileged_user(self.folder)
        if user is None:
            log.warning("the embedded broker runs as root: no user %r, or it cannot reach %s "
                        "(a parent folder is closed to others)", BROKER_USER, self.folder)
            return "root"
        hand_over(self.folder, user)
        return user.pw_name

    def start(self, timeout: float = 10.0) -> "EmbeddedBroker":
        if self.running:
            return self
        if port_accepts(self.host, self.port):
            raise HostdError(
                f"cannot start mosquitto: {self.address} is already in use by another program"
            )
        self.write_config()
        # A given config logs to stderr: into the log file, so a chatty broker never fills a
        # pipe nobody reads.
        err = self.log_path.open("ab") if self._given_config else subprocess.PIPE
        self.proc = subprocess.Popen(
            [find_mosquitto(), "-c", str(self.config_path)],
            stdout=subprocess.DEVNULL,
            stderr=err,
            preexec_fn=self._preexec,
            # Its own process group: a Ctrl-C at hostd's terminal is hostd's to handle (it
            # stops the broker last, after saying offline), not the broker's.
            start_new_session=True,
        )
        if err is not subprocess.PIPE:
            err.close()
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


# ---------------------------------------------------------------------------------------------
# A broker on the network, locked down (`arcscan broker init`).

HOSTD_USER = "hostd"
OPERATOR_USER = "operator"
# The user of the hostd with id ID (`broker init --hostd ID`): its job API is arcscan/v1/hostd/ID/.
HOSTD_ID_USER = "hostd-{}"
# What each rig may do: read only its own commands, write only its own reports.
RIG_READS = ("cmd",)
RIG_WRITES = ("status", "ack", "event", "state")


def hostd_user(hostd_id: str | None) -> str:
    """The broker user of the hostd with this id (None: the hostd of the single root)."""
    return HOSTD_ID_USER.format(hostd_id) if hostd_id else HOSTD_USER


def parse_hostd(spec: str) -> tuple[str, list[str] | None]:
    """`--hostd ID` (it may drive every rig) or `--hostd ID:RIG[,RIG...]` (only those)."""
    hostd_id, sep, rigs = spec.partition(":")
    problem = hostd_id_problem(hostd_id)
    if problem:
        raise HostdError(f"--hostd {spec!r}: the id {problem}")
    if not sep:
        return hostd_id, None
    listed = [r.strip() for r in rigs.split(",") if r.strip()]
    if not listed:
        raise HostdError(f"--hostd {spec!r}: no rig after the colon (ID:RIG[,RIG...], or ID "
                         f"alone for every rig)")
    return hostd_id, listed


@dataclass
class LockedBroker:
    """What `init_locked_broker` wrote: paths to hand to mosquitto, hostd, the rigs and users."""

    folder: Path
    config: Path
    passwd: Path
    acl: Path
    listen: tuple[str, int]
    tls_listen: tuple[str, int] | None
    secrets: dict[str, Path] = field(default_factory=dict)  # user -> file holding the password
    tls_cert: Path | None = None
    tls_key: Path | None = None
    run_as: str | None = None
    # hostd id -> the rigs its user may drive; {None: every rig} for the single root's hostd.
    hostds: dict[str | None, list[str]] = field(default_factory=dict)


def _drives(rigs: list[str]) -> list[str]:
    """ACL lines of a user that commands `rigs` and reads their reports (the hostd role)."""
    out = []
    for rig in rigs:
        out.append(f"topic write {protocol.topic(rig, 'cmd')}")
        out += [f"topic read {protocol.topic(rig, n)}" for n in RIG_WRITES]
    return out


def acl_text(rig_ids: list[str], operator: str = OPERATOR_USER,
             operator_drives_rigs: bool = False,
             hostds: dict[str | None, list[str] | None] | None = None) -> str:
    """mosquitto ACL lines: each rig its own topics, hostd its rigs' commands and its job API
    root, the operator every root's requests (and, if asked, the rigs' commands too). Nothing
    else is allowed.

    No `hostds`: one hostd (user `hostd`) serves the single root arcscan/v1/hostd/ and drives
    every rig. With `hostds` (id -> rigs, None: every rig), user hostd-ID may write and read only
    arcscan/v1/hostd/ID/# and drive only its rigs; the key None is the single root's hostd
    beside them (user `hostd`, that root's own topics), and without it there is none.
    """
    out = ["# Written by `arcscan broker init`: anything not granted here is refused.", ""]
    for rig in rig_ids:
        out.append(f"user {rig}")
        out += [f"topic read {protocol.topic(rig, n)}" for n in RIG_READS]
        out += [f"topic write {protocol.topic(rig, n)}" for n in RIG_WRITES]
        out.append("")
    for hostd_id, rigs in (hostds or {None: None}).items():
        if hostd_id is None:
            # The single root's topics one by one: `arcscan/v1/hostd/#` would also be every
            # hostd id's root (no id is one of these names, so none overlaps an id's).
            grants = [f"topic readwrite {API_ROOT}/{name}" for name in API_TOPICS]
        else:
            grants = [f"topic readwrite {api_root(hostd_id)}/#"]
        out += [f"user {hostd_user(hostd_id)}", *grants,
                *_drives(rig_ids if rigs is None else rigs), ""]
    roots = [api_root(hostd_id) for hostd_id in (hostds or {None: None})]
    out += [f"user {operator}", *[f"topic write {root}/cmd" for root in roots],
            f"topic read {API_ROOT}/#"]
    for rig in rig_ids:
        if operator_drives_rigs:
            out += _drives([rig])
        else:
            out += [f"topic read {protocol.topic(rig, n)}" for n in ("status", "state")]
    return "\n".join(out) + "\n"


def check_users(rig_ids: list[str], operator: str,
                hostds: dict[str | None, list[str] | None] | None = None) -> None:
    """Rig ids are topic levels and user names at once: refuse what would break either, and a
    hostd mapped to a rig that is not one of them."""
    if not rig_ids:
        raise HostdError("broker init needs at least one --rig ID")
    hostd_users = {hostd_user(h): h for h in hostds or {}}
    seen: set[str] = set()
    for rig in rig_ids:
        try:
            protocol.topic(rig, "cmd")
        except protocol.ProtocolError as exc:
            raise HostdError(f"--rig {rig!r}: {exc.msg}") from None
        if rig in (HOSTD_USER, operator):
            raise HostdError(f"--rig {rig!r}: that name is taken by the {rig} user "
                             f"(and arcscan/v1/hostd/ is the job API)")
        if rig in hostd_users:
            raise HostdError(f"--rig {rig!r}: that name is taken by the user of --hostd "
                             f"{hostd_users[rig]}")
        if rig in seen:
            raise HostdError(f"--rig {rig!r} is given twice")
        seen.add(rig)
    if not operator or not all(c.isalnum() or c in "-_" for c in operator) or \
            operator == HOSTD_USER or operator in hostd_users:
        raise HostdError(f"--operator {operator!r}: a user name of letters, digits, - and _, "
                         f"not {HOSTD_USER!r} or a hostd-ID user")
    for hostd_id, rigs in (hostds or {}).items():
        option = f"--hostd {hostd_id}" if hostd_id else "--single-root-hostd"
        for rig in rigs or []:
            if rig not in seen:
                raise HostdError(f"{option}{':' if hostd_id else ' '}{rig}: {rig!r} is not one of "
                                 f"the --rig ids ({', '.join(rig_ids)})")
        if rigs is not None and len(set(rigs)) != len(rigs):
            raise HostdError(f"{option}: a rig is listed twice ({','.join(rigs)})")


def parse_single_root_hostd(spec: str) -> list[str] | None:
    """`--single-root-hostd` alone (None: it may drive every rig) or `--single-root-hostd
    RIG[,RIG...]` (only those)."""
    if not spec:
        return None
    listed = [r.strip() for r in spec.split(",") if r.strip()]
    if not listed:
        raise HostdError(f"--single-root-hostd {spec!r}: no rig named (RIG[,RIG...], or nothing "
                         f"for every rig)")
    return listed


def hostd_map(specs: list[str], single_root: str | None = None
              ) -> dict[str | None, list[str] | None]:
    """The `--hostd` values as id -> rigs (None: every rig); an id given twice is refused.
    `single_root` (the `--single-root-hostd` value, "" for every rig): the hostd of the single
    root arcscan/v1/hostd/ as well, under the key None."""
    out: dict[str | None, list[str] | None] = {}
    if single_root is not None:
        out[None] = parse_single_root_hostd(single_root)
    for spec in specs:
        hostd_id, rigs = parse_hostd(spec)
        if hostd_id in out:
            raise HostdError(f"--hostd {hostd_id!r} is given twice (ID:RIG,RIG for several rigs)")
        out[hostd_id] = rigs
    return out


def hash_passwords(passwd: Path, users: dict[str, str]) -> None:
    """A mosquitto password file with each user's password hashed by mosquitto_passwd.

    The plain text goes to a 0600 file that `mosquitto_passwd -U` hashes in place, so no
    password ever appears on a command line (where `ps` would show it).
    """
    tool = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"
    if not Path(tool).exists():
        raise HostdError("mosquitto_passwd is not installed: run `make setup` "
                         "(Debian package mosquitto)")
    fd = os.open(passwd, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.writelines(f"{user}:{pw}\n" for user, pw in users.items())
    out = subprocess.run([tool, "-U", str(passwd)], capture_output=True, text=True, timeout=60)
    if out.returncode != 0 or any(":" not in line or "$" not in line
                                  for line in passwd.read_text().splitlines()):
        passwd.unlink(missing_ok=True)
        raise HostdError(f"mosquitto_passwd could not hash {passwd}: "
                         f"{(out.stderr or out.stdout).strip() or 'no hash written'}")


def self_signed_pair(cert: Path, key: Path, names: list[str], days: int = 825) -> None:
    """A self-signed server certificate for `names` (host names or IP addresses) with openssl."""
    tool = shutil.which("openssl")
    if not tool:
        raise HostdError("openssl is not installed (Debian package openssl): it makes the "
                         "self-signed pair; or give --tls-cert and --tls-key")
    sans = ",".join(("IP:" if _is_ip(n) else "DNS:") + n for n in names)
    out = subprocess.run(
        [tool, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
         "-nodes", "-days", str(days), "-subj", f"/CN={names[0]}", "-addext",
         f"subjectAltName={sans}", "-keyout", str(key), "-out", str(cert)],
        capture_output=True, text=True, timeout=60)
    if out.returncode != 0:
        raise HostdError(f"openssl could not make a certificate for {names}: "
                         f"{out.stderr.strip().splitlines()[-1] if out.stderr.strip() else ''}")
    key.chmod(0o600)


def _user_exists(name: str) -> bool:
    try:
        pwd.getpwnam(name)
        return True
    except KeyError:
        return False


def _is_ip(name: str) -> bool:
    try:
        socket.inet_pton(socket.AF_INET6 if ":" in name else socket.AF_INET, name)
        return True
    except OSError:
        return False


def init_locked_broker(folder: Path | str, rig_ids: list[str], *,
                       listen: tuple[str, int] = ("0.0.0.0", 1883),
                       tls_listen: tuple[str, int] | None = None,
                       tls_cert: Path | str | None = None, tls_key: Path | str | None = None,
                       self_signed: list[str] | None = None, operator: str = OPERATOR_USER,
                       operator_drives_rigs: bool = False, run_as: str | None = None,
                       force: bool = False,
                       hostds: dict[str | None, list[str] | None] | None = None) -> LockedBroker:
    """Write a mosquitto config with anonymous access off, a hashed password file, per-role
    ACLs and (optionally) a TLS listener into `folder`, and one password file per user.

    `hostds` (hostd id -> the rigs it drives, None: every rig): a user hostd-ID per id, each
    confined to its own job API root, and under the key None the user `hostd` of the single root
    beside them; without `hostds` that user alone serves the single root."""
    folder = Path(folder).expanduser().resolve()
    check_users(rig_ids, operator, hostds)
    if tls_listen and not (self_signed or (tls_cert and tls_key)):
        raise HostdError("--tls-listen needs --tls-cert and --tls-key, or --self-signed NAME")
    if (tls_cert or tls_key or self_signed) and not tls_listen:
        raise HostdError("a TLS certificate was given but no --tls-listen HOST:PORT")
    if (folder / "mosquitto.conf").exists() and not force:
        raise HostdError(f"{folder} already holds a broker config; --force writes a new one "
                         "(and new passwords for every user)")
    if run_as is None and os.geteuid() == 0 and _user_exists(BROKER_USER):
        # mosquitto started as root drops to this user before it reads the password file.
        run_as = BROKER_USER
    user = None
    if run_as:
        try:
            user = pwd.getpwnam(run_as)
        except KeyError:
            raise HostdError(f"--run-as {run_as!r}: no such user") from None
    folder.mkdir(parents=True, exist_ok=True)
    if user is not None and user.pw_uid != os.geteuid() and not reachable_by(user, folder.parent):
        raise HostdError(f"mosquitto runs as user {run_as!r}, which cannot reach {folder} (a "
                         f"parent folder is closed to it): pick a folder under e.g. /etc or "
                         f"/var/lib, or --run-as another user")
    folder.chmod(0o750 if user else 0o700)
    (folder / "secrets").mkdir(mode=0o700, exist_ok=True)
    (folder / "data").mkdir(mode=0o700, exist_ok=True)
    out = LockedBroker(folder, folder / "mosquitto.conf", folder / "passwd", folder / "acl",
                       listen, tls_listen, run_as=run_as)
    out.hostds = {h: (list(rig_ids) if rigs is None else list(rigs))
                  for h, rigs in hostds.items()} if hostds else {None: list(rig_ids)}

    passwords = {name: secrets.token_urlsafe(24)
                 for name in [*(hostd_user(h) for h in out.hostds), operator, *rig_ids]}
    for name, pw in passwords.items():
        path = folder / "secrets" / f"{name}.pw"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(pw + "\n")
        out.secrets[name] = path
    hash_passwords(out.passwd, passwords)
    fd = os.open(out.acl, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(acl_text(rig_ids, operator, operator_drives_rigs, hostds))

    if self_signed:
        (folder / "tls").mkdir(mode=0o700, exist_ok=True)
        out.tls_cert, out.tls_key = folder / "tls" / "server.crt", folder / "tls" / "server.key"
        self_signed_pair(out.tls_cert, out.tls_key, self_signed)
    elif tls_cert and tls_key:
        out.tls_cert, out.tls_key = Path(tls_cert).resolve(), Path(tls_key).resolve()
        for path in (out.tls_cert, out.tls_key):
            if not path.is_file():
                raise HostdError(f"TLS file {path} does not exist")

    lines = [
        "# Written by `arcscan broker init`. Start with: mosquitto -c " + str(out.config),
        "per_listener_settings false",
        "allow_anonymous false",
        f"password_file {out.passwd}",
        f"acl_file {out.acl}",
        "set_tcp_nodelay true",
        "persistence true",
        f"persistence_location {folder / 'data'}/",
        "log_dest stderr",
        "log_type error",
        "log_type warning",
        "log_type notice",
        "connection_messages true",
    ]
    if run_as:
        lines.append(f"user {run_as}")
    lines += ["", f"listener {listen[1]} {listen[0]}"]
    if tls_listen:
        lines += ["", f"listener {tls_listen[1]} {tls_listen[0]}",
                  f"certfile {out.tls_cert}", f"keyfile {out.tls_key}",
                  "tls_version tlsv1.2"]
    out.config.write_text("\n".join(lines) + "\n")
    out.config.chmod(0o600)
    if user is not None:
        # mosquitto reads its files again on a reload (SIGHUP), after it dropped to this user.
        for path in [out.config, out.passwd, out.acl, folder / "data",
                     *([out.tls_cert, out.tls_key] if self_signed else [])]:
            os.chown(path, user.pw_uid, user.pw_gid)
        os.chown(folder, 0 if os.geteuid() == 0 else -1, user.pw_gid)
        if self_signed:
            os.chown(folder / "tls", user.pw_uid, user.pw_gid)
    return out
