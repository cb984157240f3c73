"""hostd's job API over a real broker with the real `hostd run` process: bad requests get a clear
error on the ack topic and change nothing; one mosquitto_pub queues a scan; SIGTERM is clean."""

from __future__ import annotations

import json
import subprocess
import time

import pytest

from hostd.errors import HostdError
from hostd.jobs import JobStore

from hostd_proc import HostdProc, HostdWatch, wait_job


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


def _ask(probe, payload, rid=None, timeout=10.0):
    """Publish one raw request; the first ack with id `rid` (None: the next ack)."""
    probe.client.publish("arcscan/v1/hostd/cmd", payload, qos=1)
    msg = probe.wait_for("arcscan/v1/hostd/ack", lambda m: json.loads(m.payload)["id"] == rid,
                         timeout=timeout)
    probe.messages.remove(msg)  # so the next ask with the same id waits for a new ack
    return json.loads(msg.payload)


def test_a_name_a_queued_job_writes_into_is_refused_with_e_exists(hostd_no_rig, mqtt_probe):
    probe = mqtt_probe("watch").subscribe("arcscan/v1/hostd/ack")
    first = _ask(probe, json.dumps({"id": "d1", "op": "start", "views": 6, "name": "dup"}), "d1")
    assert first["ok"], first
    # The folder is still empty (the rig is absent): only the job store knows it is taken.
    second = _ask(probe, json.dumps({"id": "d2", "op": "start", "views": 4, "name": "dup"}), "d2")
    assert (second["ok"], second["err"]) == (False, "E_EXISTS"), second
    assert first["job"] in second["msg"] and "dup" in second["msg"]
    api = hostd_no_rig.api()
    try:
        assert [j["job"] for j in api.request("list")["jobs"]] == [first["job"]]
        api.request("cancel", job=first["job"])
        wait_job(api, first["job"], states=("cancelled",), timeout=20)
        # Once that job can no longer write, the name is free again.
        third = _ask(probe, json.dumps({"id": "d3", "op": "start", "views": 4, "name": "dup"}), "d3")
        assert third["ok"], third
    finally:
        api.close()


def test_a_repeated_request_id_is_acked_again_and_not_rerun(hostd_no_rig, mosquitto_broker, mqtt_probe):
    watch = HostdWatch(mosquitto_broker.address, cmd=False)  # bad ids on purpose; acks checked
    probe = mqtt_probe("watch").subscribe("arcscan/v1/hostd/ack")
    request_ = json.dumps({"id": "again", "op": "start", "views": 3})
    first = _ask(probe, request_, "again")
    assert first["ok"], first
    assert _ask(probe, request_, "again") == first
    store = JobStore(hostd_no_rig.data_dir / "jobs.sqlite")
    assert [j.id for j in store.list()] == [first["job"]]
    # Only string ids (1-64 characters) are ids; the ack of anything else has id null.
    for bad in (7, 7.5, True, [1], "", "x" * 65):
        ack = _ask(probe, json.dumps({"id": bad, "op": "start", "views": 3}))
        assert (ack["id"], ack["ok"], ack["err"]) == (None, False, "E_ID"), (bad, ack)
        assert "id must be a string of 1-64 characters" in ack["msg"] and len(ack["msg"]) < 120
    assert [j.id for j in store.list()] == [first["job"]]
    watch.close()
    assert watch.violations == []


def test_huge_deep_and_costly_requests_are_refused_at_once_naming_the_fault(hostd_no_rig, mqtt_probe):
    probe = mqtt_probe("watch").subscribe("arcscan/v1/hostd/ack")
    cases = [
        # A grid of 19001 x 7 poses: refused from its size, before any pose is planned.
        ({"id": "c1", "op": "start", "arc": [-95, 95, 0.01]}, "E_PLAN", "at most 20000"),
        ({"id": "c2", "op": "start", "arc": [-95, 95, 1e-12]}, "E_PLAN", "use a larger step"),
        ({"id": "c3", "op": "start", "views": 3, "name": "n" * 300}, "E_FIELD", "1-64 characters"),
        ({"id": "c4", "op": "start", "views": 3, "name": "ünï"}, "E_FIELD", "letters, digits"),
        ({"id": "c5", "op": "start", "views": 3, "name": "n" * 10_000_000}, "E_PARSE", "at most 16384"),
    ]
    started = time.monotonic()
    for request_, code, words in cases:
        ack = _ask(probe, json.dumps(request_), request_["id"] if code != "E_PARSE" else None)
        assert (ack["ok"], ack["err"]) == (False, code), (str(request_)[:80], ack)
        assert words in ack["msg"] and len(ack["msg"]) < 200, ack["msg"][:300]
    deep = _ask(probe, b'{"id":"c6","op":"start","views":' + b"[" * 100_000 + b"]" * 100_000 + b"}")
    assert (deep["err"], deep["id"]) == ("E_PARSE", None)
    nested = _ask(probe, b'{"id":"c7","views":' + b"[" * 5000 + b"]" * 5000 + b"}")
    assert (nested["err"], nested["msg"]) == ("E_PARSE", "request is nested too deeply")
    assert time.monotonic() - started < 10
    # hostd answers the next request as usual, and nothing was queued.
    api = hostd_no_rig.api()
    try:
        assert api.request("list", timeout=5)["jobs"] == []
    finally:
        api.close()
    assert "n" * 1000 not in hostd_no_rig.log_text()
