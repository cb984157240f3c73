"""The real rig-sim on a broker made by `arcscan broker init`: it logs in with its rig's
credentials (`--username`, `--password-file`) and serves that rig's commands to hostd's rig
client; the ACL keeps it off another rig's topics; over the TLS listener it trusts `--tls-ca`
and checks the host name; a refused login, a failed handshake and a plain client on the TLS
port each end it with one line on stderr and exit 1, not a silent retry loop."""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from hostd.broker import EmbeddedBroker, free_loopback_port, self_signed_pair
from hostd.errors import HostdError
from hostd.rig import RigClient
from hostd.rig.sim import RigSim, find_rig_sim

from test_broker_auth import Client, locked  # noqa: F401  (the module's broker fixture)

pytestmark = pytest.mark.timeout(60)


def _rig_client(locked, port: int, rig: str, tls: bool = False) -> RigClient:  # noqa: F811
    return RigClient("127.0.0.1", port, rig, username="hostd", password=locked["password"]["hostd"],
                     ack_timeout=0.5, retries=2, tls_ca=locked["tls_cert"] if tls else None)


def _rig_sim(locked, tmp_path: Path, port: int, rig_id: str, user: str,  # noqa: F811
             password_file: str, tls: bool = False) -> RigSim:
    return RigSim(f"127.0.0.1:{port}", rig_id, 50, username=user, password_file=password_file,
                  tls_ca=locked["tls_cert"] if tls else "", log_path=tmp_path / f"{rig_id}.log")


def _run(*args: str, timeout: float = 15) -> subprocess.CompletedProcess:
    """rig-sim run to its end: it must exit by itself well within `timeout`."""
    return subprocess.run([str(find_rig_sim()), "--time-scale", "50", *args],
                          capture_output=True, text=True, timeout=timeout)


def _one_line(out: subprocess.CompletedProcess) -> str:
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 1 and len(lines) == 1, (out.returncode, out.stderr)
    assert out.stdout == ""  # never `ready`
    return lines[0]


def test_rig_sim_logs_in_as_its_rig_and_serves_its_commands(locked, tmp_path):  # noqa: F811
    sim = _rig_sim(locked, tmp_path, locked["plain_port"], "rig1", "rig1",
                   locked["secrets"]["rig1"]).start()
    try:
        with _rig_client(locked, locked["plain_port"], "rig1") as rig:
            rig.wait_online(5)
            assert rig.ping().ok
            rig.home(timeout=20)
            assert rig.wait_state(lambda s: s.homed and s.mode == "idle", 5).homed
    finally:
        sim.stop()


def test_rig_sim_with_one_rigs_login_cannot_act_as_another(locked, tmp_path):  # noqa: F811
    # rig1's credentials, rig2's topics: the ACL drops its status, state and events, and the
    # broker never hands it rig2's commands. mosquitto grants the subscription (SUBACK 1) and
    # filters the messages, so rig-sim comes up, mute and deaf on rig2.
    hostd = Client(locked["plain_port"], "hostd", locked["password"]["hostd"])
    hostd.subscribe("arcscan/v1/rig2/#", "arcscan/v1/rig1/#")
    sim = _rig_sim(locked, tmp_path, locked["plain_port"], "rig2", "rig1",
                   locked["secrets"]["rig1"]).start()
    try:
        # A barrier: rig1's own report, published after rig-sim's boot reports went out.
        rig1 = Client(locked["plain_port"], "rig1", locked["password"]["rig1"])
        rig1.publish("arcscan/v1/rig1/state", b"barrier")
        hostd.wait_for("arcscan/v1/rig1/state", b"barrier")
        rig1.close()
        assert not [m for m in hostd.messages if m[0].startswith("arcscan/v1/rig2/")], \
            hostd.messages
        # Its commands never reach it: a ping gets no ack (rig-sim answers one in a few ms).
        hostd.publish("arcscan/v1/rig2/cmd", b'{"id":"p1","op":"ping"}')
        time.sleep(1.0)
        assert sim.running
    finally:
        sim.stop()
        hostd.close()
    assert not [m for m in hostd.messages if m[0].startswith("arcscan/v1/rig2/")]  # no ack


def test_a_wrong_password_is_one_line_and_exit_1(locked, tmp_path):  # noqa: F811
    wrong = tmp_path / "wrong.pw"
    wrong.write_text("not-the-password\n")
    wrong.chmod(0o600)
    started = time.monotonic()
    line = _one_line(_run("--broker", f"127.0.0.1:{locked['plain_port']}", "--rig-id", "rig1",
                          "--username", "rig1", "--password-file", str(wrong)))
    assert time.monotonic() - started < 10  # not the start's 10 s retry window
    assert line == (f"rig-sim: the broker at 127.0.0.1:{locked['plain_port']} refused the login "
                    "as rig1: Connection Refused: not authorised.")
    anonymous = _one_line(_run("--broker", f"127.0.0.1:{locked['plain_port']}", "--rig-id", "rig1"))
    assert "refused the connection (no --username given)" in anonymous
    # hostd's launcher reports the same line when rig-sim never becomes ready.
    with pytest.raises(HostdError, match="refused the login as rig1"):
        _rig_sim(locked, tmp_path, locked["plain_port"], "rig1", "rig1", str(wrong)).start()


def test_the_password_comes_from_a_file_that_only_its_owner_reads(locked, tmp_path):  # noqa: F811
    shared = tmp_path / "shared.pw"
    shared.write_text(locked["password"]["rig1"] + "\n")
    shared.chmod(0o644)
    proc = subprocess.Popen([str(find_rig_sim()), "--broker", f"127.0.0.1:{locked['plain_port']}",
                             "--rig-id", "rig1", "--username", "rig1", "--password-file",
                             str(shared)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().startswith("rig-sim ready rig_id=rig1")  # it logs in
        warning = proc.stderr.readline().strip()
        assert warning == (f"rig-sim: warning: password file {shared} can be read by other "
                           f"users (mode 644); `chmod 600 {shared}`")
    finally:
        proc.terminate()
        proc.wait(10)
    refused = _run("--broker", "127.0.0.1:9", "--rig-id", "rig1", "--username", "rig1",
                   "--password", "secret")
    assert refused.returncode == 2 and "give --password-file" in refused.stderr
    empty = tmp_path / "empty.pw"
    empty.write_text("\n")
    out = _run("--broker", "127.0.0.1:9", "--rig-id", "rig1", "--username", "rig1",
               "--password-file", str(empty))
    assert out.returncode == 2 and out.stderr.strip() == f"rig-sim: --password-file {empty}: the file is empty"
    missing = _run("--broker", "127.0.0.1:9", "--rig-id", "rig1", "--password-file", str(empty))
    assert missing.returncode == 2 and "--password-file needs --username" in missing.stderr


def test_rig_sim_over_the_tls_listener(locked, tmp_path):  # noqa: F811
    sim = _rig_sim(locked, tmp_path, locked["tls_port"], "rig1", "rig1", locked["secrets"]["rig1"],
                   tls=True).start()
    try:
        with _rig_client(locked, locked["tls_port"], "rig1", tls=True) as rig:
            rig.wait_online(5)
            assert rig.ping().ok
    finally:
        sim.stop()
    login = ["--rig-id", "rig1", "--username", "rig1", "--password-file", locked["secrets"]["rig1"]]
    # Plain MQTT on the TLS port: the broker hangs up on each CONNECT; three of them end it.
    plain = _one_line(_run("--broker", f"127.0.0.1:{locked['tls_port']}", *login))
    assert plain.endswith("before answering CONNECT (a TLS listener answers no plain client: "
                          "give --tls-ca)"), plain
    # TLS on the plain port, and a CA that did not sign the broker's certificate.
    on_plain = _one_line(_run("--broker", f"127.0.0.1:{locked['plain_port']}", *login,
                              "--tls-ca", locked["tls_cert"]))
    assert on_plain.startswith(f"rig-sim: TLS with the broker at 127.0.0.1:{locked['plain_port']} "
                               "failed (") and on_plain.endswith("; check --tls-ca")
    other = tmp_path / "other.pem"
    self_signed_pair(other, tmp_path / "other.key", ["localhost", "127.0.0.1"])
    wrong_ca = _one_line(_run("--broker", f"127.0.0.1:{locked['tls_port']}", *login,
                              "--tls-ca", str(other)))
    assert "certificate verify failed" in wrong_ca, wrong_ca
    missing = _run("--broker", f"127.0.0.1:{locked['tls_port']}", *login,
                   "--tls-ca", str(tmp_path / "none.pem"))
    assert missing.returncode == 2 and f"--tls-ca {tmp_path / 'none.pem'}: cannot read it" in missing.stderr


def test_the_broker_host_name_is_checked(tmp_path):
    """A certificate the CA file trusts, made out to another name: the handshake fails."""
    top = Path(tempfile.mkdtemp(prefix="arcscan-tlsname-"))
    top.chmod(0o755)
    try:
        cert, key = top / "cert.pem", top / "key.pem"
        self_signed_pair(cert, key, ["elsewhere.invalid"])
        key.chmod(0o644)  # mosquitto may run as its own user
        port = free_loopback_port()
        conf = top / "mosquitto.conf"
        conf.write_text(f"per_listener_settings false\nallow_anonymous true\n"
                        f"listener {port} 127.0.0.1\ncertfile {cert}\nkeyfile {key}\n")
        broker = EmbeddedBroker(folder=top, port=port, config=conf).start()
        try:
            line = _one_line(_run("--broker", f"127.0.0.1:{port}", "--rig-id", "rig1",
                                  "--tls-ca", str(cert)))
            assert line.startswith(f"rig-sim: TLS with the broker at 127.0.0.1:{port} failed ("), line
            assert "certificate verify failed" in line, line
        finally:
            broker.stop()
    finally:
        shutil.rmtree(top, ignore_errors=True)


def test_hostd_starts_its_sim_rig_with_the_rigs_login_over_tls(locked, tmp_path):  # noqa: F811
    """hostd's own rig-sim (rig.kind "sim") on the locked broker's TLS listener: it logs in as the
    rig (rig.sim_username / rig.sim_password_file) and speaks TLS with broker.tls_ca."""
    from hostd.api import ApiClient
    from hostd.config import read_runtime

    from hostd_proc import HostdProc, wait_job

    ca = locked["tls_cert"]
    config = tmp_path / "hostd.toml"
    config.write_text(f'[broker]\nurl = "127.0.0.1:{locked["tls_port"]}"\nusername = "hostd"\n'
                      f'password_file = "{locked["secrets"]["hostd"]}"\ntls_ca = "{ca}"\n'
                      f'[rig]\nkind = "sim"\nid = "rig1"\ntime_scale = 50.0\nsim_username = "rig1"\n'
                      f'sim_password_file = "{locked["secrets"]["rig1"]}"\n[pipeline]\ntrain = false\n')
    data = tmp_path / "data"
    hostd = HostdProc(data, ["--config", str(config), "--size", "64x48"])
    hostd.api = lambda: ApiClient("127.0.0.1", locked["tls_port"], "operator",  # over TLS
                                  locked["password"]["operator"], tls_ca=ca).connect()
    hostd.start()
    try:
        with hostd.api() as api:
            job = api.request("start", views=3, name="locked")["job"]
            rec = wait_job(api, job, timeout=60)
            assert rec["state"] == "done" and rec["done"] == 3, rec
        cmdline = Path(f"/proc/{read_runtime(data)['children'][0]}/cmdline").read_bytes().split(b"\0")
        assert cmdline[cmdline.index(b"--username") + 1] == b"rig1"
        assert cmdline[cmdline.index(b"--tls-ca") + 1] == ca.encode()
        assert locked["password"]["rig1"].encode() not in b" ".join(cmdline)  # the file's name only
    finally:
        hostd.stop()


def test_the_sim_rigs_login_keys_are_checked(tmp_path):
    from hostd.config import ConfigError, load

    def check(text: str) -> str:
        path = tmp_path / "hostd.toml"
        path.write_text(text)
        with pytest.raises(ConfigError) as err:
            load(path)
        return str(err.value)

    assert "need rig.kind 'sim', not 'mqtt'" in check('[rig]\nkind = "mqtt"\nsim_username = "rig1"\n')
    assert check('[rig]\nsim_password_file = "/x.pw"\n') == "rig.sim_password_file needs rig.sim_username"
