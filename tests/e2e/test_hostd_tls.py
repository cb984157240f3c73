"""hostd and the CLI over TLS: a real mosquitto on the config `arcscan broker init --self-signed`
wrote, hostd with `[broker] tls_ca` on its TLS listener (rig client and job API), the CLI with
`--tls-ca`; a missing CA, another CA and a plain client on the TLS port are one-line errors, in
hostd and in the CLI."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from hostd.api import ApiClient
from hostd.broker import EmbeddedBroker, free_loopback_port, self_signed_pair
from hostd.config import read_runtime
from hostd.errors import HostdError

VENV_BIN = Path(sys.executable).parent
ARCSCAN = str(VENV_BIN / "arcscan")


@pytest.fixture(scope="module")
def tls_broker():
    # Not under pytest's tmp folder: run as root, mosquitto drops to its own user, which must
    # be able to enter every parent folder.
    top = Path(tempfile.mkdtemp(prefix="arcscan-tls-"))
    top.chmod(0o755)
    plain, tls = free_loopback_port(), free_loopback_port()
    out = subprocess.run(
        [ARCSCAN, "broker", "init", str(top / "broker"), "--rig", "rig1", "--listen", f"127.0.0.1:{plain}",
         "--tls-listen", f"127.0.0.1:{tls}", "--self-signed", "localhost,127.0.0.1", "--json"],
        capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    broker = EmbeddedBroker(folder=top / "broker", port=plain, config=info["config"]).start()
    info["tls_addr"] = f"127.0.0.1:{tls}"
    info["password"] = {u: Path(p).read_text().strip() for u, p in info["secrets"].items()}
    info["top"] = top
    yield info
    broker.stop()
    shutil.rmtree(top, ignore_errors=True)


def _hostd(data: Path, config: Path) -> subprocess.Popen:
    data.mkdir(parents=True, exist_ok=True)
    with (data / "hostd-test.log").open("ab") as log:
        return subprocess.Popen([str(VENV_BIN / "hostd"), "run", "--data-dir", str(data), "--config", str(config),
                                 "--size", "160x120", "--http", "off"],
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def test_hostd_and_the_cli_work_over_tls_and_a_wrong_tls_setup_is_one_line(tls_broker, tmp_path):
    host, port = tls_broker["tls_addr"].rsplit(":", 1)
    ca = tls_broker["tls_cert"]
    config = tmp_path / "hostd.toml"
    config.write_text(f'[broker]\nurl = "{tls_broker["tls_addr"]}"\nusername = "hostd"\n'
                      f'password_file = "{tls_broker["secrets"]["hostd"]}"\ntls_ca = "{ca}"\n'
                      '[rig]\nkind = "mqtt"\nid = "rig1"\n[pipeline]\ntrain = false\n')
    data = tmp_path / "data"
    proc = _hostd(data, config)
    try:
        deadline = time.monotonic() + 60
        while not (read_runtime(data) or {}).get("pid") == proc.pid:
            assert proc.poll() is None, (data / "hostd-test.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "hostd wrote no runtime file"
            time.sleep(0.1)
        # The job API answers over TLS, to a client that checks the broker's certificate.
        with ApiClient(host, int(port), "operator", tls_broker["password"]["operator"], tls_ca=ca) as api:
            deadline = time.monotonic() + 20
            while True:
                try:
                    assert api.request("list", timeout=3)["jobs"] == []
                    break
                except HostdError:
                    assert time.monotonic() < deadline
            assert api.hostd_status == "online"

        def cli(*extra: str) -> subprocess.CompletedProcess:
            return subprocess.run([ARCSCAN, "scan", "list", "--broker", tls_broker["tls_addr"], "--username",
                                   "operator", "--password-file", tls_broker["secrets"]["operator"], *extra],
                                  capture_output=True, text=True, timeout=30)

        ok = cli("--tls-ca", ca)
        assert ok.returncode == 0 and "no jobs" in ok.stdout, ok.stderr
        plain = cli()
        assert plain.returncode == 1 and plain.stderr.count("\n") == 1, plain.stderr
        assert "did not accept the connection" in plain.stderr and "--tls-ca" in plain.stderr
        other = tmp_path / "other"
        other.mkdir()
        self_signed_pair(other / "ca.crt", other / "ca.key", ["localhost", "127.0.0.1"])
        wrong_ca = cli("--tls-ca", str(other / "ca.crt"))
        assert wrong_ca.returncode == 1 and wrong_ca.stderr.count("\n") == 1, wrong_ca.stderr
        assert "TLS with the broker" in wrong_ca.stderr and "certificate verify failed" in wrong_ca.stderr
        missing = cli("--tls-ca", str(tmp_path / "nope.crt"))
        assert missing.returncode == 1 and missing.stderr.count("\n") == 1, missing.stderr
        assert f"TLS CA file {tmp_path / 'nope.crt'} is missing" in missing.stderr
        log = (data / "hostd-test.log").read_text()
        assert f"connected to broker {tls_broker['tls_addr']} for rig rig1" in log  # the rig client too
        assert "Traceback" not in log
    finally:
        _stop(proc)
    assert proc.returncode == 0, (data / "hostd-test.log").read_text()[-2000:]


def test_hostd_with_another_ca_exits_with_one_line_naming_tls_ca(tls_broker, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    self_signed_pair(other / "ca.crt", other / "ca.key", ["localhost", "127.0.0.1"])
    config = tmp_path / "hostd.toml"
    config.write_text(f'[broker]\nurl = "{tls_broker["tls_addr"]}"\nusername = "hostd"\n'
                      f'password_file = "{tls_broker["secrets"]["hostd"]}"\ntls_ca = "{other / "ca.crt"}"\n'
                      '[rig]\nkind = "mqtt"\nid = "rig1"\n[pipeline]\ntrain = false\n')
    proc = _hostd(tmp_path / "data", config)
    try:
        assert proc.wait(60) == 1
    finally:
        if proc.poll() is None:
            _stop(proc)
    log = (tmp_path / "data" / "hostd-test.log").read_text()
    errors = [line for line in log.splitlines() if " ERROR " in line]
    assert len(errors) == 1 and "Traceback" not in log, log
    assert (f"TLS with the broker at {tls_broker['tls_addr']} failed (certificate verify failed: self-signed "
            f"certificate); check broker.tls_ca") in errors[0]


def test_a_tls_ca_for_the_embedded_broker_is_refused(tmp_path):
    config = tmp_path / "hostd.toml"
    config.write_text('[broker]\ntls_ca = "/etc/ssl/ca.crt"\n')
    out = subprocess.run([str(VENV_BIN / "hostd"), "run", "--data-dir", str(tmp_path / "data"), "--config",
                          str(config), "--http", "off"], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "broker.tls_ca is for a broker someone else runs" in out.stderr, out.stderr
