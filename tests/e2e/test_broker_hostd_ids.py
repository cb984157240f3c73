"""`arcscan broker init --hostd a:rig1 --hostd b:rig2` against a real mosquitto run on the config
it wrote: each hostd user publishes only under its own job API root and drives only its own rig,
the operator commands both roots, and a real hostd with id `a` serves its job API with the
credentials init printed (rig-sim logged in as its rig)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from hostd.api import ApiClient
from hostd.config import read_runtime

from broker_fixtures import ARCSCAN, broker_fixture, dropped, login_fixture
from hostd_proc import HostdProc, HostdWatch, wait_job


# A broker from `broker init` with two hostd ids, each mapped to its own rig, running.
locked_ids = broker_fixture("locked_ids", "arcscan-locked-ids-", "--rig", "rig1", "--rig", "rig2",
                            "--hostd", "a:rig1", "--hostd", "b:rig2")
as_user = login_fixture("locked_ids")


def test_init_writes_a_user_per_hostd_id_and_none_for_the_single_root(locked_ids):
    assert sorted(locked_ids["secrets"]) == ["hostd-a", "hostd-b", "operator", "rig1", "rig2"]
    assert locked_ids["hostds"] == [{"id": "a", "user": "hostd-a", "rigs": ["rig1"]},
                                    {"id": "b", "user": "hostd-b", "rigs": ["rig2"]}]
    for path in locked_ids["secrets"].values():
        assert oct(Path(path).stat().st_mode & 0o777) == "0o600", path


def test_a_hostd_user_publishes_only_under_its_root_and_drives_only_its_rig(as_user):
    a, b, op = as_user("hostd-a"), as_user("hostd-b"), as_user("operator")
    rig1, rig2 = as_user("rig1"), as_user("rig2")
    op.subscribe("arcscan/v1/hostd/#")
    b.subscribe("arcscan/v1/hostd/b/cmd")
    rig1.subscribe("arcscan/v1/rig1/cmd")
    rig2.subscribe("arcscan/v1/rig2/cmd")
    a.subscribe("arcscan/v1/rig1/state", "arcscan/v1/rig2/state", "arcscan/v1/hostd/#")
    # Its own root and its own rig: through.
    a.publish("arcscan/v1/hostd/a/ack", b"own ack")
    op.wait_for("arcscan/v1/hostd/a/ack", b"own ack")
    a.publish("arcscan/v1/rig1/cmd", b"go")
    rig1.wait_for("arcscan/v1/rig1/cmd", b"go")
    rig1.publish("arcscan/v1/rig1/state", b"rig1 state")
    a.wait_for("arcscan/v1/rig1/state", b"rig1 state")
    # b's root, the single root, b's rig: dropped.
    for topic in ("arcscan/v1/hostd/b/ack", "arcscan/v1/hostd/b/status", "arcscan/v1/hostd/b/job/x",
                  "arcscan/v1/hostd/ack", "arcscan/v1/hostd/status"):
        assert dropped(a, topic, op, a, "arcscan/v1/hostd/a/ack"), topic
    assert dropped(a, "arcscan/v1/hostd/b/cmd", b, op, "arcscan/v1/hostd/b/cmd")
    assert dropped(a, "arcscan/v1/rig2/cmd", rig2, b, "arcscan/v1/rig2/cmd")
    # Nor does it read b's requests or b's rig.
    rig2.publish("arcscan/v1/rig2/state", b"rig2 state")
    op.publish("arcscan/v1/hostd/b/cmd", b"for b only")
    op.publish("arcscan/v1/hostd/a/cmd", b"barrier")
    a.wait_for("arcscan/v1/hostd/a/cmd", b"barrier")
    assert ("arcscan/v1/hostd/b/cmd", b"for b only") not in a.messages
    assert ("arcscan/v1/rig2/state", b"rig2 state") not in a.messages


def test_the_operator_commands_both_hostds_and_reads_both_roots(as_user):
    a, b, op = as_user("hostd-a"), as_user("hostd-b"), as_user("operator")
    a.subscribe("arcscan/v1/hostd/a/cmd")
    b.subscribe("arcscan/v1/hostd/b/cmd")
    op.subscribe("arcscan/v1/hostd/+/ack")
    for hostd, name in ((a, "a"), (b, "b")):
        op.publish(f"arcscan/v1/hostd/{name}/cmd", b'{"id":"1","op":"list"}')
        hostd.wait_for(f"arcscan/v1/hostd/{name}/cmd", b'{"id":"1","op":"list"}')
        hostd.publish(f"arcscan/v1/hostd/{name}/ack", name.encode())
        op.wait_for(f"arcscan/v1/hostd/{name}/ack", name.encode())
    # It asks; it never answers for a hostd.
    assert dropped(op, "arcscan/v1/hostd/a/ack", op, a, "arcscan/v1/hostd/a/ack")


class IdHostd(HostdProc):
    """HostdProc whose client is the operator on the job API of the id in hostd.json."""

    def api(self) -> ApiClient:
        info = read_runtime(self.data_dir)
        assert info, "hostd wrote no runtime file"
        host, port = info["broker"].rsplit(":", 1)
        return ApiClient(host, int(port), self.username, self.password,
                         hostd_id=info.get("hostd_id")).connect()


def test_a_hostd_with_id_a_serves_its_job_api_with_the_printed_credentials(locked_ids, tmp_path):
    addr = f"127.0.0.1:{locked_ids['plain_port']}"
    config = tmp_path / "hostd.toml"
    config.write_text(f'[hostd]\nid = "a"\n'
                      f'[broker]\nurl = "{addr}"\nusername = "hostd-a"\n'
                      f'password_file = "{locked_ids["secrets"]["hostd-a"]}"\n'
                      f'[rig]\nkind = "sim"\nid = "rig1"\nsim_username = "rig1"\n'
                      f'sim_password_file = "{locked_ids["secrets"]["rig1"]}"\n'
                      '[pipeline]\ntrain = false\n')
    watch = HostdWatch(addr, hostd_id="a", username="operator",
                       password=locked_ids["password"]["operator"])
    hostd = IdHostd(tmp_path / "data", ["--config", str(config), "--time-scale", "50",
                                        "--size", "32x24"],
                    "operator", locked_ids["password"]["operator"]).start()
    try:
        with hostd.api() as api:
            job = api.request("start", views=2, name="locked")["job"]
            # The operator's CLI with the printed login, while the scan runs.
            cli = subprocess.Popen([ARCSCAN, "--hostd", "a", "scan", "list", "--broker", addr,
                                    "--username", "operator", "--password-file",
                                    locked_ids["secrets"]["operator"], "--json"],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            rec = wait_job(api, job, timeout=60)
        assert rec["state"] == "done" and rec["done"] == 2, rec
        assert len(list((hostd.data_dir / "scans" / "locked" / "images").glob("*.png"))) == 2
        watch.wait_for(lambda name, body: name == f"job/{job}" and body["state"] == "done")
        assert ("status", "online") in watch.messages
        assert watch.violations == []
        out, err = cli.communicate(timeout=30)
        assert cli.returncode == 0, err
        assert [j["job"] for j in json.loads(out)] == [job]
    finally:
        watch.close()
        assert hostd.stop() == 0, hostd.log_tail()
