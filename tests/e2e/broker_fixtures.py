"""A locked-down broker for end-to-end tests: `arcscan broker init` run, a real mosquitto on the
config it wrote, and paho clients logged in as its users that record what reaches them."""

from __future__ import annotations

import json
import shutil
import ssl
import subprocess
import sys
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import pytest

from hostd.broker import EmbeddedBroker, free_loopback_port
from hostd.mqttclient import new_client

VENV_BIN = Path(sys.executable).parent
ARCSCAN = str(VENV_BIN / "arcscan")


@contextmanager
def broker_from_init(prefix: str, *init_args: str, tls: bool = False) -> Iterator[dict]:
    """`arcscan broker init <dir> INIT_ARGS --listen 127.0.0.1:<free port> [--tls-listen ...]
    --json`, and mosquitto running on what it wrote until the block ends. Yields init's JSON
    with `plain_port`, `tls_port` (with `tls`) and `password` (each user's, read back from its
    file) added."""
    # Not under pytest's tmp folder: run as root, mosquitto drops to its own user, which must
    # be able to enter every parent folder.
    top = Path(tempfile.mkdtemp(prefix=prefix))
    top.chmod(0o755)
    plain = free_loopback_port()
    tls_port = free_loopback_port() if tls else None
    listen = ["--listen", f"127.0.0.1:{plain}"]
    if tls_port:
        listen += ["--tls-listen", f"127.0.0.1:{tls_port}"]
    broker = None
    try:
        out = subprocess.run([ARCSCAN, "broker", "init", str(top / "broker"), *init_args, *listen,
                              "--json"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        info = json.loads(out.stdout)
        broker = EmbeddedBroker(folder=top / "broker", port=plain, config=info["config"]).start()
        info["plain_port"] = plain
        if tls_port:
            info["tls_port"] = tls_port
        info["password"] = {u: Path(p).read_text().strip() for u, p in info["secrets"].items()}
        yield info
    finally:
        if broker is not None:
            broker.stop()
        shutil.rmtree(top, ignore_errors=True)


class Client:
    """A paho client under one user that records what it receives and how it was answered."""

    def __init__(self, port: int, user: str | None = None, password: str | None = None,
                 tls_ca: str | None = None) -> None:
        self.cond = threading.Condition()
        self.messages: list[tuple[str, bytes]] = []
        self.connack: str | None = None
        self.c = new_client()
        if user:
            self.c.username_pw_set(user, password)
        if tls_ca:
            self.c.tls_set(ca_certs=tls_ca, cert_reqs=ssl.CERT_REQUIRED)
        self.c.on_connect = self._on_connect
        self.c.on_message = self._on_message
        self.c.connect("127.0.0.1", port, keepalive=10)
        self.c.loop_start()
        with self.cond:
            self.cond.wait_for(lambda: self.connack is not None, 5)

    def _on_connect(self, c, userdata, flags, reason_code, properties) -> None:
        with self.cond:
            self.connack = str(reason_code)
            self.cond.notify_all()
            if reason_code.is_failure:
                c.disconnect()

    def _on_message(self, c, userdata, msg) -> None:
        with self.cond:
            self.messages.append((msg.topic, msg.payload))
            self.cond.notify_all()

    def subscribe(self, *topics: str) -> "Client":
        done = threading.Event()
        self.c.on_subscribe = lambda c, u, mid, rcs, p: done.set()
        self.c.subscribe([(t, 1) for t in topics])
        assert done.wait(5), "no SUBACK"
        return self

    def publish(self, topic: str, payload: bytes) -> None:
        self.c.publish(topic, payload, qos=1).wait_for_publish(5)

    def wait_for(self, topic: str, payload: bytes, timeout: float = 5.0) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: (topic, payload) in self.messages, timeout), \
                f"{payload!r} never arrived on {topic}; got {self.messages}"

    def close(self) -> None:
        # DISCONNECT first: the network thread sends it and ends at once, instead of the
        # loop_stop() waiting out its select timeout (a second per client).
        self.c.disconnect()
        self.c.loop_stop()


@contextmanager
def logins(info: dict) -> Iterator[Callable[..., Client]]:
    """`make(user)`: a Client on `info`'s plain listener with the password init wrote for
    `user`, which must be let in; `make(user, password)` (or `make(None)`, anonymous) is let in
    or not, as its `connack` says. Every one is closed when the block ends."""
    made: list[Client] = []

    def make(user: str | None, password: str | None = None) -> Client:
        printed = password is None and user is not None
        client = Client(info["plain_port"], user, info["password"][user] if printed else password)
        made.append(client)
        if printed:
            assert client.connack == "Success", (user, client.connack)
        return client

    try:
        yield make
    finally:
        for client in made:
            client.close()


def broker_fixture(name: str, prefix: str, *init_args: str, tls: bool = False):
    """A module-scoped fixture called `name`: broker_from_init(prefix, *init_args, tls=tls)."""

    @pytest.fixture(scope="module", name=name)
    def fixture():
        with broker_from_init(prefix, *init_args, tls=tls) as info:
            yield info

    return fixture


def login_fixture(broker: str):
    """An `as_user` fixture: logins() to the broker of the fixture called `broker`."""

    @pytest.fixture(name="as_user")
    def fixture(request):
        with logins(request.getfixturevalue(broker)) as make:
            yield make

    return fixture


def dropped(forbidden_from: Client, topic: str, observer: Client, barrier_from: Client,
            barrier_topic: str) -> bool:
    """True when `forbidden_from`'s publish on `topic` never reaches `observer`.

    The broker routes a QoS 1 publish before it acknowledges it, and keeps a subscriber's
    messages in order: once a barrier published after that PUBACK has arrived, so would have
    the forbidden message, had the broker let it through.
    """
    forbidden_from.publish(topic, b"forbidden")
    barrier_from.publish(barrier_topic, b"barrier")
    observer.wait_for(barrier_topic, b"barrier")
    return (topic, b"forbidden") not in observer.messages
