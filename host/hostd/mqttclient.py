"""Every host-side MQTT client, made one way: paho with TCP_NODELAY on each socket it opens.

Protocol messages are small and come in bursts (a QoS 1 publish, its PUBACK, the rig's ack):
with Nagle's algorithm on, a small write after an unacknowledged one waits for the peer's
delayed ACK, about 40 ms on Linux, which is most of a command's round trip on loopback.
It makes clients; it never subscribes, publishes or decides anything about topics.
"""

from __future__ import annotations

import socket
import ssl
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt

from hostd.errors import HostdError


def no_delay(sock: Any) -> None:
    """Turn Nagle's algorithm off on a TCP socket (a TLS socket passes it to its own)."""
    try:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except (OSError, AttributeError):
        pass  # not TCP (a Unix or WebSocket transport): nothing to turn off


def new_client(client_id: str = "", tls_ca: str | Path | None = None, **kwargs: Any) -> mqtt.Client:
    """A paho client (callback API 2) that sets TCP_NODELAY on every (re)connect's socket.

    `tls_ca` (a PEM file of the certificate authority, or of a self-signed broker certificate)
    makes it speak TLS 1.2 or later and check the broker's certificate and host name against it."""
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id, **kwargs)
    client.on_socket_open = lambda c, userdata, sock: no_delay(sock)
    if tls_ca is not None:
        path = Path(tls_ca).expanduser()
        try:
            context = ssl.create_default_context(cafile=str(path))
        except FileNotFoundError:
            raise HostdError(f"TLS CA file {path} is missing (broker.tls_ca / --tls-ca)") from None
        except (OSError, ssl.SSLError) as exc:
            raise HostdError(f"TLS CA file {path} is not a readable PEM certificate ({exc}) "
                             f"(broker.tls_ca / --tls-ca)") from None
        context.minimum_version = ssl.TLSVersion.TLSv1_2
        client.tls_set_context(context)
    return client
