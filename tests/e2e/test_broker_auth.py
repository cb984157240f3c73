"""`arcscan broker init` against a real mosquitto run on the config it wrote: anonymous and
wrong-password clients are refused, each role reaches its own topics and nothing else, the TLS
listener speaks only TLS, and hostd and the CLI get in with the credentials it printed."""

from __future__ import annotations

import os
import pwd
import subprocess

import paho.mqtt.client as mqtt
from hostd.mqttclient import new_client

from broker_fixtures import ARCSCAN, Client, broker_fixture, dropped, login_fixture
from hostd_proc import HostdProc

RIGS = ["rig1", "rig2"]


# A broker from `arcscan broker init` (plain and TLS listeners on loopback), running.
locked = broker_fixture("locked", "arcscan-locked-", *sum((["--rig", r] for r in RIGS), []),
                        "--self-signed", "localhost,127.0.0.1", tls=True)
as_user = login_fixture("locked")


def test_anonymous_and_wrong_password_clients_are_refused(as_user):
    assert as_user(None).connack == "Not authorized"
    assert as_user("rig1", "not-the-password").connack == "Not authorized"
    assert as_user("nobody", "x").connack == "Not authorized"
    assert as_user("rig1").connack == "Success"


def test_a_rig_reads_its_commands_and_writes_its_reports_only(as_user):
    rig1, rig2, hostd = as_user("rig1"), as_user("rig2"), as_user("hostd")
    hostd.subscribe("arcscan/v1/rig1/state", "arcscan/v1/hostd/cmd", "arcscan/v1/hostd/ack")
    rig1.subscribe("arcscan/v1/rig1/cmd", "arcscan/v1/rig2/cmd")
    rig2.subscribe("arcscan/v1/rig2/cmd")
    # Its own state reaches hostd; hostd's command reaches it.
    rig1.publish("arcscan/v1/rig1/state", b"own")
    hostd.wait_for("arcscan/v1/rig1/state", b"own")
    hostd.publish("arcscan/v1/rig1/cmd", b"go")
    rig1.wait_for("arcscan/v1/rig1/cmd", b"go")
    # It cannot command another rig, speak for hostd, or read another rig's commands.
    assert dropped(rig1, "arcscan/v1/rig2/cmd", rig2, hostd, "arcscan/v1/rig2/cmd")
    assert dropped(rig1, "arcscan/v1/hostd/cmd", hostd, rig1, "arcscan/v1/rig1/state")
    assert dropped(rig1, "arcscan/v1/hostd/ack", hostd, rig1, "arcscan/v1/rig1/state")
    assert dropped(rig1, "arcscan/v1/rig2/state", hostd, rig1, "arcscan/v1/rig1/state")
    hostd.publish("arcscan/v1/rig2/cmd", b"for rig2 only")
    hostd.publish("arcscan/v1/rig1/cmd", b"barrier")
    rig1.wait_for("arcscan/v1/rig1/cmd", b"barrier")
    assert ("arcscan/v1/rig2/cmd", b"for rig2 only") not in rig1.messages


def test_the_operator_uses_the_job_api_and_cannot_speak_for_a_rig(as_user):
    op, hostd, rig1 = as_user("operator"), as_user("hostd"), as_user("rig1")
    hostd.subscribe("arcscan/v1/hostd/cmd", "arcscan/v1/rig1/state")
    rig1.subscribe("arcscan/v1/rig1/cmd")
    op.subscribe("arcscan/v1/hostd/ack", "arcscan/v1/rig1/state")
    op.publish("arcscan/v1/hostd/cmd", b'{"id":"a","op":"list"}')
    hostd.wait_for("arcscan/v1/hostd/cmd", b'{"id":"a","op":"list"}')
    hostd.publish("arcscan/v1/hostd/ack", b"ack")
    op.wait_for("arcscan/v1/hostd/ack", b"ack")
    rig1.publish("arcscan/v1/rig1/state", b"seen by the operator")
    op.wait_for("arcscan/v1/rig1/state", b"seen by the operator")
    assert dropped(op, "arcscan/v1/rig1/state", hostd, op, "arcscan/v1/hostd/cmd")
    assert dropped(op, "arcscan/v1/rig1/cmd", rig1, hostd, "arcscan/v1/rig1/cmd")
    assert dropped(op, "arcscan/v1/hostd/ack", op, hostd, "arcscan/v1/hostd/ack")


def test_init_prints_the_certificates_sha1_for_a_rigs_broker_fp(locked):
    openssl = subprocess.run(["openssl", "x509", "-noout", "-fingerprint", "-sha1", "-in",
                              locked["tls_cert"]], capture_output=True, text=True, timeout=10)
    assert openssl.returncode == 0, openssl.stderr
    assert locked["tls_sha1"] == openssl.stdout.strip().split("=", 1)[1]
    assert len(locked["tls_sha1"]) == 59


def test_tls_listener_takes_tls_and_refuses_plain_clients(locked):
    tls = Client(locked["tls_port"], "operator", locked["password"]["operator"],
                 tls_ca=locked["tls_cert"])
    try:
        assert tls.connack == "Success"
    finally:
        tls.close()
    plain = new_client()
    plain.username_pw_set("operator", locked["password"]["operator"])
    got: list = []
    plain.on_connect = lambda c, u, f, rc, p: got.append(rc)
    plain.connect("127.0.0.1", locked["tls_port"], keepalive=5)
    for _ in range(50):  # the broker hangs up on the plain CONNECT: no CONNACK ever comes
        if plain.loop(timeout=0.1) != mqtt.MQTT_ERR_SUCCESS:
            break
    assert got == []
    plain.disconnect()


def test_init_refuses_bad_rig_ids_and_an_existing_config(tmp_path):
    def init(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([ARCSCAN, "broker", "init", str(tmp_path / "b"), *args,
                               "--run-as", pwd.getpwuid(os.geteuid()).pw_name],
                              capture_output=True, text=True, timeout=60)

    for bad, said in [("../x", "[a-z0-9-]"), ("rig/+", "[a-z0-9-]"), ("hostd", "job API"),
                      ("operator", "taken")]:
        out = init("--rig", bad)
        assert out.returncode == 1 and said in out.stderr, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1
    assert init("--rig", "a", "--rig", "a").stderr.strip().endswith("is given twice")
    assert init("--rig", "a").returncode == 0
    again = init("--rig", "a")
    assert again.returncode == 1 and "--force" in again.stderr
    assert oct((tmp_path / "b" / "secrets" / "a.pw").stat().st_mode & 0o777) == "0o600"


def test_hostd_and_the_cli_use_the_printed_credentials(locked, tmp_path):
    addr = f"127.0.0.1:{locked['plain_port']}"
    config = tmp_path / "hostd.toml"
    config.write_text(f'[broker]\nurl = "{addr}"\nusername = "hostd"\n'
                      f'password_file = "{locked["secrets"]["hostd"]}"\n'
                      '[rig]\nkind = "mqtt"\nid = "rig1"\n[pipeline]\ntrain = false\n')
    hostd = HostdProc(tmp_path / "data", ["--config", str(config), "--size", "160x120"],
                      "operator", locked["password"]["operator"]).start()
    try:
        def cli(user: str, password_file: str) -> subprocess.CompletedProcess:
            return subprocess.run([ARCSCAN, "scan", "list", "--broker", addr, "--username", user,
                                   "--password-file", password_file],
                                  capture_output=True, text=True, timeout=30)

        ok = cli("operator", locked["secrets"]["operator"])
        assert ok.returncode == 0 and "no jobs" in ok.stdout, ok.stderr
        wrong = tmp_path / "wrong.pw"
        wrong.write_text("nope\n")
        wrong.chmod(0o600)
        bad = cli("operator", str(wrong))
        assert bad.returncode == 1
        assert bad.stderr.count("\n") == 1 and "--password-file" in bad.stderr
    finally:
        hostd.stop()
