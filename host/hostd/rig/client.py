"""The rig link: commands with ids over MQTT, acks and completion events matched to them.

It speaks protocol v1 through hostd.protocol (never a second codec) and never decides scan
policy: it reports what happened with named errors and lets the sequencer choose.

The rig publishes acks, events and state at QoS 0, so any of them can be lost. A command whose
ack does not come is resent with the same id (the rig answers a repeated id again and never
runs it twice); a completion event that does not come is recovered from the retained state.
"""

from __future__ import annotations

import itertools
import logging
import math
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable


from hostd import protocol
from hostd.mqttclient import new_client
from hostd.protocol import Ack, Event, ProtocolError, State
from hostd.rig.errors import (
    RigError,
    RigEstop,
    RigFault,
    RigOffline,
    RigRebooted,
    RigRefused,
    RigStopped,
    RigTimeout,
)

log = logging.getLogger(__name__)

# A reported position this close to the target (degrees) counts as there.
AT_TARGET_DEG = 0.05
OPEN_LIMITS = protocol.Limits(arc_min=-180.0, arc_max=180.0, table_min=0.0, table_max=180.0,
                              arc_max_speed=90.0)


@dataclass(frozen=True)
class Incident:
    """A rig-wide event that ends whatever is in progress (no command id)."""

    seq: int
    kind: str  # "fault" | "estop" | "boot" | "offline"
    data: dict[str, Any]


class RigClient:
    """One rig on one broker. Thread-safe; callbacks run on paho's network thread."""

    def __init__(self, host: str, port: int, rig_id: str, *, username: str | None = None,
                 password: str | None = None, ack_timeout: float = 1.0, retries: int = 5,
                 client_id: str | None = None, keepalive: int = 10, tls_ca: str | None = None) -> None:
        protocol.topic(rig_id, "cmd")  # refuses a bad rig id early
        self.host, self.port, self.rig_id = host, port, rig_id
        self.ack_timeout = ack_timeout
        self.retries = retries
        # Ids must not repeat across hostd restarts: the rig keeps a ring of recent ids and would
        # answer a reused one with an old ack instead of running it.
        self._id_prefix = secrets.token_hex(3)
        self._counter = itertools.count(1)
        self._cond = threading.Condition()
        self._acks: dict[str, Ack] = {}
        self._ack_states: dict[str, int] = {}
        self._events: dict[str, list[Event]] = {}
        self._incidents: list[Incident] = []
        self._incident_seq = itertools.count(1)
        self._status: str | None = None
        self._state: State | None = None
        self._state_count = 0
        self._connected = False
        self._refused: str | None = None
        self._listeners: list[Callable[[str, Any], None]] = []
        self._client = new_client(client_id or f"hostd-{rig_id}-{secrets.token_hex(3)}", tls_ca=tls_ca)
        if username:
            self._client.username_pw_set(username, password)
        self._client.on_connect = self._on_connect
        self._client.on_disconnect = self._on_disconnect
        self._client.on_message = self._on_message
        self._client.reconnect_delay_set(min_delay=0.05, max_delay=1)
        self._keepalive = keepalive
        self._started = False
        # What the codec checks before sending: the rig's own limits once read (get_config);
        # until then the widest the config allows, so the rig, which owns safety, decides.
        self.limits = OPEN_LIMITS

    # ------------------------------------------------------------ connection

    def start(self, timeout: float = 10.0) -> "RigClient":
        """Connect (retrying in the background for as long as the client lives)."""
        if not self._started:
            self._client.connect_async(self.host, self.port, keepalive=self._keepalive)
            self._client.loop_start()
            self._started = True
        if timeout:
            self.wait_connected(timeout)
        return self

    def close(self) -> None:
        if self._started:
            with self._cond:
                self._started = False  # first: waiters end, the disconnect is no "loss"
                self._cond.notify_all()
            self._client.disconnect()
            self._client.loop_stop()

    def __enter__(self) -> "RigClient":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_connected(self, timeout: float) -> None:
        self._wait(lambda: self._connected or self._refused is not None, timeout)
        if self._refused is not None and not self._connected:
            raise RigError(f"broker at {self.host}:{self.port} refused the connection: "
                           f"{self._refused}; check the user name and password")
        if not self._connected:
            raise RigOffline(f"cannot reach the broker at {self.host}:{self.port} in {timeout:g}s")

    def _on_connect(self, client, userdata, flags, reason_code, properties) -> None:
        if reason_code.is_failure:
            log.warning("broker refused connection: %s", reason_code)
            with self._cond:
                self._refused = str(reason_code)
                self._cond.notify_all()
            return
        for name in ("status", "ack", "event", "state"):
            client.subscribe(protocol.topic(self.rig_id, name), qos=1)
        with self._cond:
            self._connected = True
            self._refused = None
            self._cond.notify_all()
        log.info("connected to broker %s:%s for rig %s", self.host, self.port, self.rig_id)

    def _on_disconnect(self, client, userdata, flags, reason_code, properties) -> None:
        with self._cond:
            self._connected = False
            self._cond.notify_all()
        if self._started:
            log.warning("lost the broker %s:%s (%s); reconnecting", self.host, self.port, reason_code)

    def add_listener(self, fn: Callable[[str, Any], None]) -> None:
        """``fn(kind, obj)`` for every status, state and event (on the network thread)."""
        self._listeners.append(fn)

    # ------------------------------------------------------------ incoming

    def _on_message(self, client, userdata, msg) -> None:
        try:
            _, name = protocol.parse_topic(msg.topic)
            if name == "ack":
                self._got_ack(protocol.decode_ack(msg.payload))
            elif name == "event":
                self._got_event(protocol.decode_event(msg.payload))
            elif name == "state":
                self._got_state(protocol.decode_state(msg.payload))
            elif name == "status":
                self._got_status(protocol.decode_status(msg.payload))
            else:
                return
        except ProtocolError as exc:
            log.warning("ignoring a message on %s that breaks the protocol: %s", msg.topic, exc)
            return
        except Exception:  # a bug here must not kill paho's thread
            log.exception("error handling %s", msg.topic)

    def _notify(self, kind: str, obj: Any) -> None:
        for fn in list(self._listeners):
            try:
                fn(kind, obj)
            except Exception:
                log.exception("rig listener failed on %s", kind)

    def _got_ack(self, ack: Ack) -> None:
        if ack.id is None:
            log.warning("rig could not read a command: %s %s", ack.err, ack.msg)
            return
        with self._cond:
            self._acks[ack.id] = ack
            # States counted from here on were sent after the rig took the command.
            self._ack_states[ack.id] = self._state_count
            self._cond.notify_all()

    def _got_event(self, event: Event) -> None:
        with self._cond:
            if event.id is not None:
                self._events.setdefault(event.id, []).append(event)
            if event.ev in ("fault", "estop", "boot"):
                self._incidents.append(Incident(next(self._incident_seq), event.ev, dict(event.data)))
                del self._incidents[:-64]
            self._cond.notify_all()
        if event.ev in ("fault", "estop", "boot"):
            log.warning("rig %s: %s %s", self.rig_id, event.ev, dict(event.data))
        self._notify("event", event)

    def _got_state(self, state: State) -> None:
        with self._cond:
            self._state = state
            self._state_count += 1
            self._cond.notify_all()
        self._notify("state", state)

    def _got_status(self, status: str) -> None:
        with self._cond:
            changed = status != self._status
            self._status = status
            if status == "offline" and changed:
                self._incidents.append(Incident(next(self._incident_seq), "offline", {}))
            self._cond.notify_all()
        if changed:
            log.info("rig %s is %s", self.rig_id, status)
        self._notify("status", status)

    # ------------------------------------------------------------ views

    @property
    def online(self) -> bool:
        return self._connected and self._status == "online"

    @property
    def status(self) -> str | None:
        return self._status

    @property
    def state(self) -> State | None:
        return self._state

    @property
    def connected(self) -> bool:
        return self._connected

    def wait_online(self, timeout: float) -> None:
        """Block until the broker is connected and the rig's retained status is ``online``."""
        if not self._wait(lambda: self.online, timeout):
            where = "the broker" if not self._connected else f"rig {self.rig_id}"
            raise RigOffline(f"{where} is offline (waited {timeout:g}s)")

    def wait_state(self, predicate: Callable[[State], bool], timeout: float) -> State:
        if not self._wait(lambda: self._state is not None and predicate(self._state), timeout):
            raise RigTimeout(f"rig {self.rig_id} state did not reach the expected condition in {timeout:g}s")
        assert self._state is not None
        return self._state

    def _wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.5))
            return True

    # ------------------------------------------------------------ commands

    def new_id(self) -> str:
        return f"h{self._id_prefix}{next(self._counter):x}"[: protocol.MAX_ID_LEN]

    def request(self, op: str, *, cid: str | None = None, **fields: Any) -> Ack:
        """Send one command and return its ack; resend with the same id when the ack is lost.

        Raises RigRefused (the rig said no), RigOffline (rig or broker down), RigTimeout.
        """
        cid = cid or self.new_id()
        try:
            payload = protocol.encode_command(op, cid, self.limits, **fields)
        except ProtocolError as exc:
            raise RigRefused(exc.code, f"{exc.msg} (refused before sending)", op) from None
        cmd_topic = protocol.topic(self.rig_id, "cmd")
        for attempt in range(self.retries + 1):
            if not self._connected:
                raise RigOffline(f"not connected to the broker {self.host}:{self.port}")
            if self._status == "offline":
                raise RigOffline(f"rig {self.rig_id} is offline")
            if attempt:
                log.info("no ack for %s %s in %.2fs; resending (attempt %d)", op, cid,
                         self.ack_timeout, attempt + 1)
            self._client.publish(cmd_topic, payload, qos=protocol.CMD_QOS)
            if self._wait(lambda: cid in self._acks or self._status == "offline"
                          or not self._connected, self.ack_timeout):
                with self._cond:
                    ack = self._acks.get(cid)
                if ack is None:
                    continue  # offline or disconnected: the loop head raises
                if not ack.ok:
                    raise RigRefused(ack.err or "E_?", ack.msg or "", op)
                return ack
        raise RigTimeout(f"rig {self.rig_id} did not ack {op} ({cid}) after "
                         f"{self.retries + 1} tries of {self.ack_timeout:g}s")

    def _incident_mark(self) -> int:
        with self._cond:
            return self._incidents[-1].seq if self._incidents else 0

    def _new_incident(self, mark: int) -> Incident | None:
        for incident in self._incidents:
            if incident.seq > mark:
                return incident
        return None

    @staticmethod
    def _raise_incident(incident: Incident, op: str) -> None:
        if incident.kind == "fault":
            raise RigFault(str(incident.data.get("code", "F_?")), str(incident.data.get("msg", "")))
        if incident.kind == "estop":
            raise RigEstop(f"rig e-stop during {op}; reset it before moving again")
        if incident.kind == "boot":
            raise RigRebooted(f"rig rebooted during {op}; it must be homed again")
        raise RigOffline(f"rig went offline during {op}")

    def run(self, op: str, done: Iterable[str], timeout: float,
            at_target: Callable[[State], bool] | None = None, **fields: Any) -> Event:
        """Send a command and wait for its completion event (one of ``done``).

        ``at_target`` recovers a lost completion event: a state report after the ack that shows
        the rig idle where the command wanted it counts as done.
        """
        done = tuple(done)
        mark = self._incident_mark()
        cid = self.new_id()
        with self._cond:
            was_homed = bool(self._state and self._state.homed)
        self.request(op, cid=cid, **fields)
        with self._cond:
            ack_seq = self._ack_states.get(cid, self._state_count)

        result: list[Event] = []

        def finished() -> bool:
            if not self._started:
                return True  # closed while waiting (hostd shutting down)
            for event in self._events.get(cid, ()):
                result.append(event)
                return True
            if self._new_incident(mark) is not None or self._status == "offline":
                return True
            state = self._state
            if state is not None and was_homed and not state.homed and op != "home":
                return True
            if (at_target and state is not None and self._state_count > ack_seq
                    and at_target(state)):
                return True
            return False

        if not self._wait(finished, timeout):
            raise RigTimeout(f"rig {self.rig_id} did not finish {op} ({cid}) in {timeout:g}s")
        if result:
            event = result[0]
            if event.ev in done:
                return event
            if event.ev == "stopped":
                reason = event.data.get("reason", "stop")
                if reason == "estop":
                    raise RigEstop(f"rig e-stop during {op}; reset it before moving again")
                if reason == "fault":
                    # The fault event itself follows; wait briefly for its code.
                    self._wait(lambda: self._new_incident(mark) is not None, 1.0)
                    with self._cond:
                        incident = self._new_incident(mark)
                    if incident is not None and incident.kind == "fault":
                        self._raise_incident(incident, op)
                    raise RigFault("F_?", f"{op} stopped by a fault")
                raise RigStopped(f"{op} stopped: {reason}")
            raise RigError(f"{op} ended with unexpected event {event.ev}")
        if not self._started:
            raise RigOffline(f"rig client closed during {op}")
        with self._cond:
            incident = self._new_incident(mark)
            state = self._state
        if incident is not None:
            self._raise_incident(incident, op)
        if self._status == "offline":
            raise RigOffline(f"rig {self.rig_id} went offline during {op}")
        if state is not None and was_homed and not state.homed and op != "home":
            raise RigRebooted(f"rig {self.rig_id} came back unhomed during {op}")
        assert state is not None
        log.info("completion event of %s %s lost; taking the rig's state as done", op, cid)
        data = {"ev": done[0], "id": cid, "arc": state.arc, "table": state.table,
                "t_ms": state.uptime_ms, "recovered": True}
        return Event(done[0], cid, data)

    # ------------------------------------------------------------ ops

    def ping(self) -> Ack:
        return self.request("ping")

    def home(self, timeout: float = 120.0) -> Event:
        return self.run("home", ("homed",), timeout,
                        at_target=lambda s: s.homed and s.mode == "idle")

    def move(self, arc: float | None = None, table: float | None = None,
             speed: float | None = None, timeout: float = 120.0) -> Event:
        """Move to the target and wait for ``arrived`` (after the rig's settle time)."""
        fields: dict[str, Any] = {}
        if arc is not None:
            fields["arc"] = float(arc)
        if table is not None:
            fields["table"] = float(table)
        if speed is not None:
            fields["speed"] = float(speed)

        def there(s: State) -> bool:
            return s.mode == "idle" and all(
                math.isclose(getattr(s, f"{axis}_target"), value, abs_tol=AT_TARGET_DEG)
                and math.isclose(getattr(s, axis), value, abs_tol=AT_TARGET_DEG)
                for axis, value in (("arc", arc), ("table", table)) if value is not None
            )

        return self.run("move", ("arrived",), timeout, at_target=there, **fields)

    def stop(self) -> Ack:
        return self.request("stop")

    def estop(self) -> Ack:
        return self.request("estop")

    def reset(self) -> Ack:
        return self.request("reset")

    def get_config(self) -> dict[str, Any]:
        ack = self.request("get_config")
        config = dict(ack.config or {})
        self.limits = protocol.Limits.from_config(config)
        return config

    def set_config(self, config: dict[str, Any]) -> dict[str, Any]:
        ack = self.request("set_config", config=config)
        if ack.config:
            self.limits = protocol.Limits.from_config(ack.config)
        return dict(ack.config or {})
