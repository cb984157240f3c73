"""Every host-side MQTT client turns Nagle's algorithm off, on its first socket and after a
reconnect: with it on, each small publish after an unacknowledged one waits ~40 ms."""

from __future__ import annotations

import socket

from hostd.api import ApiClient
from hostd.mqttclient import new_client
from hostd.rig import RigClient


def _nodelay(client) -> int:
    sock = client.socket()
    assert sock is not None, "client has no socket"
    return sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)


def test_the_rig_link_and_the_job_api_client_set_tcp_nodelay(mosquitto_broker):
    rig = RigClient(mosquitto_broker.host, mosquitto_broker.port, "rig-nd").start(timeout=5)
    api = ApiClient(mosquitto_broker.host, mosquitto_broker.port).connect()
    try:
        assert _nodelay(rig._client) == 1
        assert _nodelay(api._client) == 1
    finally:
        rig.close()
        api.close()


def test_a_reconnected_socket_has_tcp_nodelay_too(mosquitto_broker):
    client = new_client("nd")
    client.connect(mosquitto_broker.host, mosquitto_broker.port)
    first = client.socket()
    client.reconnect()
    try:
        assert client.socket() is not first and _nodelay(client) == 1
    finally:
        client.disconnect()
