"""hostd's job API over a real broker with the real `hostd run` process: bad requests get a clear
error on the ack topic and change nothing; one mosquitto_pub queues a scan; SIGTERM is clean."""

from __future__ import annotations

import json
import subprocess
import time

import pytest

from hostd.errors import HostdError
from hostd.jobs import JobStore

from hostd_proc import HostdProc, HostdWatch


@pytest.fixture
def hostd_no_rig(mosquitto_broker, tmp_path):
    # A rig id nobody answers on: requests are checked without moving anything.
    h = HostdProc(tmp_path / "data", ["--broker", mosquitto_broker.address, "--rig", "mqtt",
                                      "--rig-id", "absent", "--size", "160x120"]).start()
    yield h
    h.stop()


BAD = [
    ({"op": "launch"}, "E_OP", "unknown op 'launch'"),
    ({"views": 10}, "E_FIELD", "op missing"),
    ({"op": "start"}, "E_FIELD", "start needs views"),
    ({"op": "start", "arc": [-120, 90, 30]}, "E_PLAN", "arc range [-120, 90] outside the rig's limits [-95, 95]"),
    ({"op": "start", "views": 0}, "E_PLAN", "views must be at least 1"),
    ({"op": "start", "views": 12, "speed": 3}, "E_FIELD", "unknown field 'speed' for start"),
    ({"op": "start", "views": 12, "name": "../etc"}, "E_FIELD", "name '../etc' must be"),
    ({"op": "cancel"}, "E_FIELD", "cancel needs job"),
    ({"op": "pause", "job": "nope"}, "E_JOB", "no job 'nope'"),
    ({"op": "list", "limit": "all"}, "E_FIELD", "limit must be an integer"),
    ({"op": "start", "views": 12, "train": {"model": "warp"}}, "E_FIELD", "train.model 'warp' is not a model; one of fast"),
    ({"op": "start", "views": 12, "train": {"minutes": -1}}, "E_FIELD", "train.minutes must be positive"),
    ({"op": "start", "views": 12, "train": {"set": {"warp": 1}}}, "E_FIELD", "model 'fast' has no option 'warp'"),
    ({"op": "start", "views": 12, "train": {"set": {"levels": "many"}}}, "E_FIELD", "train.set.levels must be like"),
    ({"op": "start", "views": 12, "train": {"minutes": 1, "steps": 5}}, "E_FIELD", "minutes or steps, not both"),
    ({"op": "start", "views": 12, "train": {"speed": 5}}, "E_FIELD", "unknown field 'speed' in train"),
    ({"op": "start", "views": 12, "train": "yes"}, "E_FIELD", "train must be true, false or an object"),
    ({"op": "train"}, "E_FIELD", "train needs scan"),
    ({"op": "train", "scan": "nope", "minutes": 2}, "E_JOB", "no job 'nope'"),
]


def test_bad_job_requests_get_a_clear_error_and_change_nothing(hostd_no_rig, mosquitto_broker, mqtt_probe):
    watch = HostdWatch(mosquitto_broker.address, cmd=False)  # the requests are bad on purpose
    probe = mqtt_probe("watch").subscribe("arcscan/v1/hostd/ack")
    scans = hostd_no_rig.data_dir / "scans"
    before = sorted(p.name for p in scans.iterdir())
    for n, (request_, code, words) in enumerate(BAD):
        rid = f"r{n}"
        probe.client.publish("arcscan/v1/hostd/cmd", json.dumps({"id": rid, **request_}), qos=1)
        # The first training check waits for radiance's model list (a child at hostd's start).
        msg = probe.wait_for("arcscan/v1/hostd/ack", lambda m: json.loads(m.payload)["id"] == rid,
                             timeout=60)
        ack = json.loads(msg.payload)
        assert (ack["ok"], ack["err"]) == (False, code), (request_, ack)
        assert words in ack["msg"], (request_, ack)
    store = JobStore(hostd_no_rig.data_dir / "jobs.sqlite")
    assert store.list() == []
    assert sorted(p.name for p in scans.iterdir()) == before
    watch.close()
    assert watch.violations == [] and sum(n == "ack" for n, _ in watch.messages) == len(BAD)


def test_malformed_payload_is_refused_with_a_null_id(hostd_no_rig, mqtt_probe):
    probe = mqtt_probe("watch").subscribe("arcscan/v1/hostd/ack")
    probe.client.publish("arcscan/v1/hostd/cmd", b"{not json", qos=1)
    ack = json.loads(probe.wait_for("arcscan/v1/hostd/ack", timeout=10).payload)
    assert ack == {"id": None, "ok": False, "err": "E_PARSE", "msg": ack["msg"]}
    assert "not JSON" in ack["msg"]


def test_one_mosquitto_pub_queues_a_scan_and_cancel_ends_it(hostd_no_rig, mosquitto_broker, mqtt_probe):
    watch = HostdWatch(mosquitto_broker.address)
    probe = mqtt_probe("watch").subscribe("arcscan/v1/hostd/#")
    subprocess.run(["mosquitto_pub", "-h", mosquitto_broker.host, "-p", str(mosquitto_broker.port),
                    "-q", "1", "-t", "arcscan/v1/hostd/cmd",
                    "-m", '{"id":"s1","op":"start","views":12,"holdout":2}'], check=True, timeout=10)
    ack = json.loads(probe.wait_for("arcscan/v1/hostd/ack", timeout=10).payload)
    assert ack["ok"] and ack["total"] == 14 and ack["holdout"] == 2 and ack["estimate_s"] > 0
    job = ack["job"]
    record = probe.wait_for(f"arcscan/v1/hostd/job/{job}", timeout=10)
    assert json.loads(record.payload)["total"] == 14
    api = hostd_no_rig.api()
    try:
        # The rig is absent: the job waits for it, and can be cancelled meanwhile.
        assert api.request("cancel", job=job)["state"] in ("cancelled", "cancelling")
        with pytest.raises(HostdError, match="E_STATE"):
            for _ in range(50):
                api.request("cancel", job=job)
                time.sleep(0.1)
        listed = api.request("list")["jobs"]
        assert [j["job"] for j in listed] == [job] and listed[0]["state"] == "cancelled"
        capture, *rest = listed[0]["stages"]
        assert capture["state"] in ("failed", "skipped") and [s["state"] for s in rest] == ["skipped"] * 3
    finally:
        api.close()
        watch.close()
    assert watch.violations == []


def test_sigterm_stops_hostd_cleanly_and_says_offline(hostd_no_rig, mqtt_probe):
    probe = mqtt_probe("watch").subscribe("arcscan/v1/hostd/status")
    probe.wait_for("arcscan/v1/hostd/status", lambda m: m.payload == b"online", timeout=10)
    assert hostd_no_rig.stop() == 0
    probe.wait_for("arcscan/v1/hostd/status", lambda m: m.payload == b"offline", timeout=10)
    assert not (hostd_no_rig.data_dir / "hostd.json").exists()
    assert "hostd stopped" in hostd_no_rig.log_text()
