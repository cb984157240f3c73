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
        client.tls_set_context(tls_context(tls_ca))
    return client


def tls_context(tls_ca: str | Path) -> ssl.SSLContext:
    """A client context that trusts only `tls_ca`, checks host names and speaks TLS 1.2+."""
    path = Path(tls_ca).expanduser()
    try:
        context = ssl.create_default_context(cafile=str(path))
    except FileNotFoundError:
        raise HostdError(f"TLS CA file {path} is missing (broker.tls_ca / --tls-ca)") from None
    except (OSError, ssl.SSLError) as exc:
        raise HostdError(f"TLS CA file {path} is not a readable PEM certificate ({exc}) "
                         f"(broker.tls_ca / --tls-ca)") from None
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    return context


def tls_failure(exc: ssl.SSLError) -> str:
    """Why a TLS handshake failed, in a few words."""
    if isinstance(exc, ssl.SSLCertVerificationError):
        return f"certificate verify failed: {exc.verify_message}"
    return exc.reason or str(exc)


def check_tls(host: str, port: int, tls_ca: str | Path, setting: str) -> None:
    """HostdError when the broker at host:port answers but TLS with it fails (another CA, a host
    name the certificate does not name): that will not mend by retrying. A broker that is
    down, or that drops the handshake, passes: the client keeps trying, as it would without TLS."""
    context = tls_context(tls_ca)
    try:
        with socket.create_connection((host, port), timeout=5) as raw:
            with context.wrap_socket(raw, server_hostname=host):
                pass
    except ssl.SSLCertVerificationError as exc:
        raise HostdError(f"TLS with the broker at {host}:{port} failed ({tls_failure(exc)}); check {setting} "
                         f"(the broker's CA or self-signed certificate)") from None
    except OSError:
        pass
