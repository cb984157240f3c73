"""The job API under a hostd id: its root, the client on it, the spec's channels, and how a hostd
tells that a live one already serves a root (a real mosquitto; the answering hostd is a small
client on the broker, the e2e test runs real ones)."""

from __future__ import annotations

import json
import re
import threading

import paho.mqtt.client as mqtt
import pytest

from hostd import protocol as p
from hostd.api import API_ROOT, ApiClient, api_root, api_topic, live_hostd
from hostd.config import API_TOPIC_NAMES, load
from hostd.errors import HostdError


def test_no_id_keeps_the_single_root_and_an_id_gets_its_own():
    assert api_root() == api_root("") == api_root(None) == API_ROOT == "arcscan/v1/hostd"
    assert api_topic("cmd") == "arcscan/v1/hostd/cmd"
    assert api_root("lab-2") == "arcscan/v1/hostd/lab-2"
    assert api_topic("job/20261213-154205-be9f", "a") == "arcscan/v1/hostd/a/job/20261213-154205-be9f"
    for bad in ("A", "a/b", "+", "#", "a" * 33, "job", "status"):
        with pytest.raises(HostdError, match="hostd id"):
            api_root(bad)


def test_the_spec_documents_every_job_api_channel_under_a_hostd_id():
    text = (p.protocol_dir() / "asyncapi.yaml").read_text()
    for name in ("cmd", "ack", "progress", "job/{job_id}", "status"):
        assert f"address: arcscan/v1/hostd/{name}\n" in text  # the single root, unchanged
        assert f"address: arcscan/v1/hostd/{{hostd_id}}/{name}\n" in text
    assert re.search(r"^    hostd_id:\n      description: >-\n.*\[a-z0-9-\]", text, re.M)
    # Every channel that names {hostd_id} declares it.
    blocks = re.findall(r"^  (\w+):\n    address: (\S+)\n(.*?)(?=^  \w+:\n|^\S)", text, re.M | re.S)
    with_id = [(n, body) for n, addr, body in blocks if "{hostd_id}" in addr]
    assert len(with_id) == 5 and all("$ref: '#/components/parameters/hostd_id'" in b for _, b in with_id)
    assert set(API_TOPIC_NAMES) == {"cmd", "ack", "progress", "job", "status"}


class FakeHostd:
    """Answers every request on `root`/cmd with an ok ack, and says online (retained)."""

    def __init__(self, broker, root: str, answer: bool = True) -> None:
        self.root, self.answer, self.requests = root, answer, []
        ready = threading.Event()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
        self.client.on_connect = lambda c, u, f, rc, pr: c.subscribe(f"{root}/cmd", qos=1)
        self.client.on_subscribe = lambda *a: ready.set()
        self.client.on_message = self._on_message
        self.client.connect(broker.host, broker.port)
        self.client.loop_start()
        assert ready.wait(5)
        self.client.publish(f"{root}/status", b"online", qos=1, retain=True).wait_for_publish(5)

    def _on_message(self, c, u, msg) -> None:
        body = json.loads(msg.payload)
        self.requests.append(body)
        if self.answer:
            c.publish(f"{self.root}/ack", json.dumps({"id": body["id"], "ok": True, "jobs": []}), qos=1)

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def test_the_client_asks_only_its_hostds_root(mosquitto_broker):
    fake = FakeHostd(mosquitto_broker, "arcscan/v1/hostd/x")
    try:
        with ApiClient(mosquitto_broker.host, mosquitto_broker.port, hostd_id="x") as api:
            assert api.request("list", timeout=5)["jobs"] == []
            assert api.hostd_status == "online"
        with ApiClient(mosquitto_broker.host, mosquitto_broker.port, hostd_id="y") as api:
            with pytest.raises(HostdError, match=r"no answer from hostd 'y' \(arcscan/v1/hostd/y/\)"):
                api.request("list", timeout=0.5)
        with ApiClient(mosquitto_broker.host, mosquitto_broker.port) as api:  # the single root
            with pytest.raises(HostdError, match="no answer from hostd on"):
                api.request("list", timeout=0.5)
        assert len(fake.requests) == 1
    finally:
        fake.close()


def _retain(broker, topic: str, payload: bytes) -> None:
    c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
    c.connect(broker.host, broker.port)
    c.loop_start()
    c.publish(topic, payload, qos=1, retain=True).wait_for_publish(5)
    c.loop_stop()
    c.disconnect()


def test_a_root_is_held_only_by_a_hostd_that_says_online_and_answers(mosquitto_broker):
    b, root = mosquitto_broker, "arcscan/v1/hostd/a"
    assert live_hostd(b.host, b.port, root, wait=1) is None  # nothing retained: free
    _retain(b, f"{root}/status", b"offline")
    assert live_hostd(b.host, b.port, root, wait=1) is None
    silent = FakeHostd(b, root, answer=False)  # a stale `online` nobody answers
    try:
        assert live_hostd(b.host, b.port, root, wait=1) is None
        assert [r["op"] for r in silent.requests] == ["status"]
    finally:
        silent.close()
    live = FakeHostd(b, root)
    try:
        why = live_hostd(b.host, b.port, root, wait=5)
        assert why is not None and "another hostd already serves the job API at arcscan/v1/hostd/a/" in why
        assert f"{b.host}:{b.port}" in why and "--hostd-id" in why
        assert live_hostd(b.host, b.port, "arcscan/v1/hostd/b", wait=1) is None  # another id is free
        assert live_hostd(b.host, b.port, API_ROOT, wait=1) is None
    finally:
        live.close()
    assert live_hostd("127.0.0.1", 1, root, wait=1) is None  # no broker: hostd's own connect says why


def test_the_demo_and_hostd_run_refuse_a_bad_hostd_id(capsys, tmp_path):
    from hostd import demo, service

    with pytest.raises(SystemExit):
        demo.main(["--hostd-id", "Lab A"])
    assert "--hostd-id 'Lab A' must be 1-32 chars of [a-z0-9-]" in capsys.readouterr().err
    args = service.build_parser().parse_args(["run", "--hostd-id", "job"])
    with pytest.raises(HostdError, match="hostd.id 'job' is one of the job API's topic names"):
        load(None, tmp_path, service.overrides_from_args(args))
    args = service.build_parser().parse_args(["run", "--hostd-id", "lab-2"])
    assert load(None, tmp_path, service.overrides_from_args(args)).hostd.id == "lab-2"
