"""Protocol v1 conformance suite: what protocol/spec.md promises, checked against any rig
(the device or rig-sim) over its broker, with a pass/fail table and the ack latency.

It speaks only the wire protocol, through hostd.protocol's codec, and never changes what the
rig stores (no set_config): a rig owner can run it on a calibrated rig.

    python hil/conformance.py --broker HOST:PORT --rig ID [--username U --password-file F]
                              [--sim-pid PID | --skip-power-off] [--pings 100]

Exit status: 0 when every check passed (skipped ones aside), 1 when any failed, 2 for a bad
command line. `make hil BROKER=HOST:PORT RIG=ID` runs it; tests/hil runs it against rig-sim.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import secrets
import signal
import socket
import statistics
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import paho.mqtt.client as mqtt

from hostd import protocol
from hostd.config import ConfigError, parse_host_port
from hostd.mqttclient import new_client

# A reported arc this close to its target (degrees) is there: the rig counts whole steps.
ARC_TOL = 0.05
# The table is the commanded servo angle, rounded on the wire.
TABLE_TOL = 0.5
MOTION = ("homing", "moving", "settling")


class Failed(Exception):
    """A check found the rig breaking the contract; the message says what it saw."""


class Skipped(Exception):
    """A check cannot run: what it needs failed before (the message says what)."""


# ---------------------------------------------------------------------------- the link


@dataclass
class Message:
    arrived: float  # time.monotonic() on arrival
    body: Any  # decoded JSON (ack, event, state) or text (status)
    retained: bool


class Link:
    """One MQTT client on a rig's topics. Every ack, event, state and status is decoded by
    hostd.protocol (which checks it against protocol/schemas) and kept in arrival order;
    `expect()` waits for the next one that matches, from a cursor per topic.

    Unlike hostd's RigClient it hides nothing: null-id acks, repeated acks and every state
    are visible, because those are what a conformance check has to look at."""

    NAMES = ("status", "ack", "event", "state")

    def __init__(self, host: str, port: int, rig_id: str, username: str | None = None,
                 password: str | None = None) -> None:
        self.host, self.port, self.rig_id = host, port, rig_id
        self.username, self.password = username, password
        self._cond = threading.Condition()
        self.seen: dict[str, list[Message]] = {name: [] for name in self.NAMES}
        self._cursor = {name: 0 for name in self.NAMES}
        self.violations: list[str] = []
        self.count = 0
        self._subscribed = False
        self._refused: str | None = None
        # TCP_NODELAY, as every host-side client: its latency figures are the rig's, not Nagle's.
        self.client = new_client(f"arcscan-hil-{secrets.token_hex(3)}")
        if username:
            self.client.username_pw_set(username, password)
        self.client.on_connect = self._on_connect
        self.client.on_subscribe = self._on_subscribe
        self.client.on_message = self._on_message

    def connect(self, timeout: float) -> "Link":
        self.client.connect_async(self.host, self.port, keepalive=10)
        self.client.loop_start()
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._subscribed and self._refused is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise Failed(f"cannot reach the broker at {self.host}:{self.port} "
                                 f"in {timeout:g}s")
                self._cond.wait(left)
        if self._refused is not None:
            raise Failed(f"the broker at {self.host}:{self.port} refused the connection "
                         f"({self._refused}); check --username and --password-file")
        return self

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()

    def _on_connect(self, client, userdata, flags, reason_code, properties) -> None:
        if reason_code.is_failure:
            with self._cond:
                self._refused = str(reason_code)
                self._cond.notify_all()
            return
        # Our writes are tiny and latency is what we measure: no Nagle delay on them.
        sock = client.socket()
        if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # Not `+`: our own commands echoed back at QoS 1 would need PUBACKs that hold up the
        # next command.
        client.subscribe([(protocol.topic(self.rig_id, name), 1) for name in self.NAMES])

    def _on_subscribe(self, client, userdata, mid, reason_codes, properties) -> None:
        # Only once the broker grants the subscription is no message of the rig missed.
        with self._cond:
            self._subscribed = True
            self._cond.notify_all()

    def _on_message(self, client, userdata, msg) -> None:
        arrived = time.monotonic()
        name = msg.topic.rsplit("/", 1)[-1]
        decode = {"status": protocol.decode_status, "ack": protocol.decode_ack,
                  "event": protocol.decode_event, "state": protocol.decode_state}.get(name)
        try:
            if decode is None:
                raise protocol.ProtocolError("E_TOPIC", f"unexpected topic {msg.topic}")
            decode(msg.payload)
            body = msg.payload.decode() if name == "status" else json.loads(msg.payload)
        except (protocol.ProtocolError, ValueError) as exc:
            with self._cond:
                self.violations.append(f"{msg.topic} {bytes(msg.payload[:120])!r}: {exc}")
            return
        with self._cond:
            self.count += 1
            self.seen[name].append(Message(arrived, body, bool(msg.retain)))
            self._cond.notify_all()

    def send(self, payload: bytes | str) -> float:
        """Publish one cmd payload (QoS 1, as the spec says); returns when it was sent."""
        sent = time.monotonic()
        info = self.client.publish(protocol.topic(self.rig_id, "cmd"), payload,
                                   qos=protocol.CMD_QOS)
        if info.rc != mqtt.MQTT_ERR_SUCCESS:
            raise Failed(f"cannot publish to the broker: {mqtt.error_string(info.rc)}")
        return sent

    def skip_to_end(self, *names: str) -> None:
        """Expectations on `names` from now on look only at messages that arrive later."""
        with self._cond:
            for name in names or self.NAMES:
                self._cursor[name] = len(self.seen[name])

    def unseen(self, name: str) -> list[Any]:
        """Bodies of the `name` messages after the cursor, without moving it."""
        with self._cond:
            return [m.body for m in self.seen[name][self._cursor[name]:]]

    def latest(self, name: str) -> Any:
        with self._cond:
            return self.seen[name][-1].body if self.seen[name] else None

    def expect(self, name: str, match: Callable[[Any], bool] | dict | str | None,
               timeout: float, what: str = "") -> Message:
        """The next `name` message after the cursor for which `match` holds (a predicate, a
        dict of fields that must be equal, a status text, None: any); earlier ones are passed
        over. Raises Failed naming what did arrive."""
        pred = _predicate(match)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                seen = self.seen[name]
                for i in range(self._cursor[name], len(seen)):
                    if pred(seen[i].body):
                        self._cursor[name] = i + 1
                        return seen[i]
                left = deadline - time.monotonic()
                if left <= 0:
                    last = [m.body for m in seen[self._cursor[name]:]][-4:]
                    raise Failed(f"no {what or name} in {timeout:g}s"
                                 + (f"; {name} got: {_short(last)}" if last else f"; no {name} at all"))
                self._cond.wait(left)


def _predicate(match: Callable[[Any], bool] | dict | str | None) -> Callable[[Any], bool]:
    if match is None:
        return lambda body: True
    if callable(match):
        return match
    if isinstance(match, dict):
        return lambda body: isinstance(body, dict) and all(
            k in body and body[k] == v and type(body[k]) is type(v) for k, v in match.items())
    return lambda body: body == match


def _short(value: Any, limit: int = 300) -> str:
    text = json.dumps(value, separators=(",", ":")) if not isinstance(value, str) else value
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _near(a: float, b: float, tol: float) -> bool:
    return math.isclose(a, b, abs_tol=tol)


# ---------------------------------------------------------------------------- the rig


@dataclass
class Options:
    ack_timeout: float = 2.0
    move_timeout: float = 60.0
    online_timeout: float = 10.0
    pings: int = 100
    power_off: str = "prompt"  # "prompt" | "kill" | "skip"
    sim_pid: int | None = None
    power_off_timeout: float = 60.0


@dataclass
class Rig:
    """What the checks share: the link, the rig's config once read, fresh command ids."""

    link: Link
    options: Options
    config: dict[str, Any] = field(default_factory=dict)
    latencies_ms: list[float] = field(default_factory=list)
    homing_failed: str = ""

    def __post_init__(self) -> None:
        # Ids unique to this run: the rig answers a repeated id from its ring of the last 16
        # with the old ack, so a second run must not reuse the first one's ids.
        self._prefix = secrets.token_hex(3)
        self._n = 0

    def new_id(self, tag: str) -> str:
        self._n += 1
        return f"{tag}{self._prefix}{self._n:x}"[: protocol.MAX_ID_LEN]

    @property
    def limits(self) -> protocol.Limits:
        return protocol.Limits.from_config(self.config) if self.config else protocol.Limits()

    def send(self, op: str, cid: str | None = None, **fields: Any) -> tuple[str, float]:
        """Send one well-formed command (checked by the codec against the rig's limits)."""
        cid = cid or self.new_id(op[0])
        return cid, self.link.send(protocol.encode_command(op, cid, self.limits, **fields))

    def ack(self, cid: str, what: str = "") -> dict[str, Any]:
        return self.link.expect("ack", {"id": cid}, self.options.ack_timeout,
                                what or f"ack for {cid}").body

    def command(self, op: str, **fields: Any) -> tuple[str, dict[str, Any]]:
        """Send, and return (id, ack); a refusal is returned, not raised."""
        cid, _ = self.send(op, **fields)
        return cid, self.ack(cid, f"ack for {op} {cid}")

    def ok(self, op: str, **fields: Any) -> str:
        cid, ack = self.command(op, **fields)
        if ack["ok"] is not True:
            raise Failed(f"{op} refused: {ack.get('err')} {ack.get('msg')}")
        return cid

    def state(self, match: Callable[[Any], bool] | dict, what: str,
              timeout: float | None = None) -> dict[str, Any]:
        return self.link.expect("state", match, timeout or self.options.move_timeout, what).body

    def completion(self, cid: str, done: str, timeout: float | None = None) -> dict[str, Any]:
        """The event that ends command `cid`: `done`, or Failed naming what ended it."""
        event = self.link.expect("event", lambda e: e.get("id") == cid,
                                 timeout or self.options.move_timeout, f"{done} event for {cid}").body
        if event["ev"] != done:
            why = f"{cid} ended with {event['ev']} {_short(event)}"
            if event.get("reason") == "fault":
                try:
                    fault = self.link.expect("event", {"ev": "fault"}, 2.0).body
                    why += f"; fault {fault.get('code')}: {fault.get('msg')}"
                except Failed:
                    pass
            raise Failed(why)
        return event

    # ---- states the checks start from

    def settle_ms(self) -> float:
        return float(self.config.get("settle_time", 0.0)) * 1000.0

    def at_rest(self) -> dict[str, Any]:
        """Stop whatever runs and wait until the rig is not homing, moving or settling."""
        self.link.skip_to_end("state")
        self.ok("stop")
        latest = self.link.latest("state")
        if latest and latest["mode"] not in MOTION:
            return latest  # nothing was running: stop changes nothing, so no state follows
        return self.state(lambda s: s["mode"] not in MOTION, "state at rest after stop")

    def unhomed(self) -> None:
        if self.at_rest()["mode"] == "unhomed":
            return
        self.link.skip_to_end("state")
        self.ok("reset")
        self.state({"mode": "unhomed"}, "state unhomed after reset", self.options.ack_timeout + 3)

    def homed(self) -> None:
        """Idle and homed; homes (after a reset if latched) only when it is not."""
        latest = self.link.latest("state")
        if latest is None or latest["mode"] in MOTION:
            latest = self.at_rest()
        if latest["mode"] == "idle" and latest["homed"] is True:
            return
        if self.homing_failed:
            # On a real rig a homing that never finds the endstop drives into the frame:
            # one try is enough.
            raise Skipped(f"needs a homed rig, and homing failed ({self.homing_failed})")
        if latest["mode"] in ("fault", "estop"):
            self.unhomed()
        self.home()

    def home(self) -> dict[str, Any]:
        """Home and return the homed event; a failure is remembered (see homed())."""
        self.link.skip_to_end("state", "event")
        try:
            cid = self.ok("home")
            self.state({"mode": "homing"}, "state homing", self.options.ack_timeout + 3)
            homed = self.completion(cid, "homed", self.home_timeout())
            self.state({"mode": "idle", "homed": True}, "state idle and homed")
        except Failed as exc:
            fault = re.search(r"\bF_[A-Z_]+", str(exc))
            self.homing_failed = fault.group(0) if fault else "see the home row"
            raise
        return homed

    def home_timeout(self) -> float:
        return max(self.options.move_timeout, float(self.config.get("home_timeout", 0)) + 10)

    def move(self, **target: float) -> tuple[dict[str, Any], dict[str, Any]]:
        """A move that must arrive: returns (settling state, arrived event)."""
        self.link.skip_to_end("state")
        cid = self.ok("move", **target)
        settling = self.state({"mode": "settling"}, f"state settling for {_short(target)}")
        arrived = self.completion(cid, "arrived")
        return settling, arrived

    def far_end(self) -> float:
        """The arc limit farther from where the arc is: a long move to interrupt."""
        arc = self.link.latest("state")["arc"]
        lo, hi = self.limits.arc_min, self.limits.arc_max
        return hi if abs(hi - arc) >= abs(lo - arc) else lo

    def moving_away(self, target: float) -> tuple[str, float]:
        """Start a long move to `target` and return (id, start arc) once it is under way."""
        start = self.link.latest("state")["arc"]
        self.link.skip_to_end("state", "event")
        cid = self.ok("move", arc=target)
        self.state(lambda s: s["mode"] == "moving" and abs(s["arc"] - start) > 0.5,
                   "state moving away from the start")
        return cid, start


# ---------------------------------------------------------------------------- the checks
# Each check takes the Rig, returns a one-line detail for the table, raises Failed (or any
# exception) when the rig breaks the contract, and sets up the state it needs itself, so one
# failing check does not take the next ones down with it.


def check_online(rig: Rig) -> str:
    """The broker holds the rig's retained `online` and state; ping and get_config answer."""
    link, o = rig.link, rig.options
    status = link.expect("status", None, o.online_timeout, "retained status (is the rig id right?)")
    if status.body != "online":
        raise Failed(f"status is {status.body!r}: the rig is not connected")
    state = link.expect("state", None, o.online_timeout, "retained state").body
    cid, ack = rig.command("ping")
    if ack["ok"] is not True or not isinstance(ack.get("t_ms"), int):
        raise Failed(f"ping ack without ok and t_ms: {_short(ack)}")
    cid, ack = rig.command("get_config")
    if ack["ok"] is not True or not isinstance(ack.get("config"), dict):
        raise Failed(f"get_config ack without config: {_short(ack)}")
    rig.config = dict(ack["config"])
    return (f"fw {state['fw']}, {state['mode']}, up {state['uptime_ms'] / 1000:.0f} s, "
            f"arc [{rig.limits.arc_min:g}, {rig.limits.arc_max:g}]")


def check_ping_latency(rig: Rig) -> str:
    """Pings one after another; every ack names its id and comes at once."""
    for _ in range(rig.options.pings):
        cid, sent = rig.send("ping")
        got = rig.link.expect("ack", {"id": cid}, rig.options.ack_timeout, f"ack for {cid}")
        if got.body["ok"] is not True:
            raise Failed(f"ping refused: {_short(got.body)}")
        rig.latencies_ms.append((got.arrived - sent) * 1000.0)
    return f"{len(rig.latencies_ms)} pings acked"


def check_move_refused_unhomed(rig: Rig) -> str:
    rig.unhomed()
    mid = (rig.limits.arc_min + rig.limits.arc_max) / 2
    _, ack = rig.command("move", arc=mid)
    if (ack["ok"], ack.get("err")) != (False, "E_UNHOMED"):
        raise Failed(f"move before homing: {_short(ack)}, expected E_UNHOMED")
    rig.ok("ping")  # answered in order: a move that started would show by now
    moved = [s for s in rig.link.unseen("state") if s["mode"] != "unhomed"]
    if moved:
        raise Failed(f"the refused move changed the mode: {_short(moved[0])}")
    return f"E_UNHOMED: {ack.get('msg')}"


def check_home(rig: Rig) -> str:
    """Homing from unhomed: ack, homing, homed at arc_home + home_backoff, table at its min."""
    latest = rig.link.latest("state")
    if not latest or latest["mode"] != "unhomed":
        rig.unhomed()
    homed = rig.home()
    want = float(rig.config["arc_home"]) + float(rig.config["home_backoff"])
    if not _near(homed["arc"], want, ARC_TOL):
        raise Failed(f"homed at arc {homed['arc']}, expected arc_home + home_backoff = {want:g}")
    if not _near(homed["table"], rig.limits.table_min, TABLE_TOL):
        raise Failed(f"homed with table {homed['table']}, expected {rig.limits.table_min:g}")
    return f"homed at arc {homed['arc']:g}, table {homed['table']:g}"


def move_targets(limits: protocol.Limits) -> list[dict[str, float]]:
    """Targets inside the rig's own limits: both axes, each alone, and a slower arc move."""
    a_lo, a_hi, t_lo, t_hi = limits.arc_min, limits.arc_max, limits.table_min, limits.table_max
    r = lambda x: round(x, 1)  # noqa: E731
    return [
        {"arc": r(a_lo + (a_hi - a_lo) * 0.5), "table": r((t_lo + t_hi) / 2)},
        {"arc": r(a_lo + (a_hi - a_lo) * 0.75), "table": r(t_hi)},
        {"arc": r(a_lo + (a_hi - a_lo) * 0.25)},
        {"table": r(t_lo + (t_hi - t_lo) * 0.25)},
        {"arc": r(a_lo + (a_hi - a_lo) * 0.5), "speed": r(limits.arc_max_speed / 2)},
    ]


def check_moves(rig: Rig) -> str:
    """Moves to several targets: moving with the targets, settling, arrived there after the
    settle time (by the rig's own clock), then idle."""
    rig.homed()
    worst_arc = worst_table = 0.0
    targets = move_targets(rig.limits)
    for target in targets:
        rig.link.skip_to_end("state")
        cid = rig.ok("move", **target)
        rig.state(lambda s: s["mode"] == "moving" and all(
            _near(s[f"{axis}_target"], target[axis], ARC_TOL) for axis in ("arc", "table")
            if axis in target), f"state moving to {_short(target)}")
        settling = rig.state({"mode": "settling"}, f"state settling at {_short(target)}")
        arrived = rig.completion(cid, "arrived")
        for axis, tol in (("arc", ARC_TOL), ("table", TABLE_TOL)):
            if axis in target and not _near(arrived[axis], target[axis], tol):
                raise Failed(f"arrived at {axis} {arrived[axis]}, target {target[axis]}")
        worst_arc = max(worst_arc, abs(arrived["arc"] - target.get("arc", arrived["arc"])))
        worst_table = max(worst_table, abs(arrived["table"] - target.get("table", arrived["table"])))
        waited = arrived["t_ms"] - settling["uptime_ms"]
        if waited < rig.settle_ms() - 1:
            raise Failed(f"arrived {waited} ms after settling began, settle_time is "
                         f"{rig.settle_ms():g} ms")
        rig.state({"mode": "idle"}, f"state idle after arriving at {_short(target)}")
    return (f"{len(targets)} arrived; worst error arc {worst_arc:.3f}, table {worst_table:.2f} deg;"
            f" settle >= {rig.settle_ms():g} ms")


def check_retarget(rig: Rig) -> str:
    """A move while moving re-targets at once: the first gets stopped (superseded) after the
    second's ack, the second arrives."""
    rig.homed()
    first, start = rig.moving_away(rig.far_end())
    second = round(start + (rig.link.latest("state")["arc"] - start) / 2, 1)
    cid = rig.ok("move", arc=second)
    stopped = rig.link.expect("event", {"id": first}, rig.options.move_timeout,
                              f"stopped event for {first}").body
    if (stopped["ev"], stopped.get("reason")) != ("stopped", "superseded"):
        raise Failed(f"the first move ended with {_short(stopped)}, expected stopped, superseded")
    arrived = rig.completion(cid, "arrived")
    if not _near(arrived["arc"], second, ARC_TOL):
        raise Failed(f"the second move arrived at arc {arrived['arc']}, target {second:g}")
    return f"superseded on the way, arrived at arc {arrived['arc']:g}"


def check_repeated_id(rig: Rig) -> str:
    """A repeated id (a QoS 1 redelivery) gets the same ack again and is not run again."""
    rig.homed()
    a, b = move_targets(rig.limits)[2]["arc"], move_targets(rig.limits)[0]["arc"]
    first_id = rig.new_id("m")
    rig.link.skip_to_end("state")
    rig.send("move", first_id, arc=a)
    first = rig.ack(first_id)
    rig.completion(first_id, "arrived")
    rig.move(arc=b)
    rig.state({"mode": "idle"}, "state idle")
    rig.link.skip_to_end("state", "event")
    rig.send("move", first_id, arc=a)
    again = rig.ack(first_id, "the repeated ack")
    if again != first:
        raise Failed(f"repeated id acked {_short(again)}, first time {_short(first)}")
    rig.ok("ping")  # commands are handled in order: a rerun would have started by now
    ran = [s for s in rig.link.unseen("state") if s["mode"] != "idle"] + rig.link.unseen("event")
    if ran:
        raise Failed(f"the repeated command ran again: {_short(ran[0])}")
    return "same ack again, nothing ran"


def range_cases(limits: protocol.Limits, cid: Callable[[], str]) -> list[tuple[bytes, str, str]]:
    """(payload, error code, a word the msg must name) for moves the rig must refuse."""
    def move(**fields: Any) -> bytes:
        return json.dumps({"id": cid(), "op": "move", **fields}).encode()
    return [
        (move(arc=limits.arc_max + 5), "E_RANGE", "arc"),
        (move(arc=limits.arc_min - 5), "E_RANGE", "arc"),
        (move(table=limits.table_max + 1), "E_RANGE", "table"),
        (move(table=limits.table_min - 1), "E_RANGE", "table"),
        (move(arc=0, speed=limits.arc_max_speed * 2), "E_RANGE", "speed"),
        (move(arc=0, speed=0), "E_RANGE", "speed"),
        (f'{{"id":"{cid()}","op":"move","arc":1e999}}'.encode(), "E_RANGE", "arc"),
        (move(arc="10"), "E_TYPE", "arc"),
        (move(), "E_FIELD", "arc"),
        (move(arc=1, spin=2), "E_FIELD", "spin"),
        (json.dumps({"id": cid(), "op": "spin"}).encode(), "E_OP", "spin"),
    ]


def check_range_errors(rig: Rig) -> str:
    """Unsafe or malformed moves are refused with their named code, and nothing moves."""
    rig.homed()
    rig.link.skip_to_end("state")
    cases = range_cases(rig.limits, lambda: rig.new_id("r"))
    for payload, err, word in cases:
        cid = json.loads(payload)["id"]
        rig.link.send(payload)
        ack = rig.ack(cid, f"ack for {payload.decode()}")
        if (ack["ok"], ack.get("err")) != (False, err):
            raise Failed(f"{payload.decode()} acked {_short(ack)}, expected {err}")
        if word not in (ack.get("msg") or ""):
            raise Failed(f"{err} for {payload.decode()}: msg {ack.get('msg')!r} does not name {word}")
    rig.ok("ping")
    moved = [s for s in rig.link.unseen("state") if s["mode"] != "idle"]
    if moved:
        raise Failed(f"a refused move moved the rig: {_short(moved[0])}")
    return f"{len(cases)} refused with their codes, nothing moved"


GARBAGE: tuple[tuple[bytes, str], ...] = (
    (b"not json", "E_PARSE"),
    (b'{"id":"x1","op":"ping"', "E_PARSE"),
    (b"[]", "E_PARSE"),
    (b"\xff\xfe{}", "E_PARSE"),
    (b'{"id":"x1","op":"move","arc":NaN}', "E_PARSE"),
    (b'{"id":"x1","id":"x2","op":"ping"}', "E_PARSE"),
    (b'{"id":"x1","op":"ping","pad":"' + b"x" * 600 + b'"}', "E_TOO_LONG"),
    (b'{"op":"ping"}', "E_ID"),
    (b'{"id":"","op":"ping"}', "E_ID"),
    (b'{"id":"abcdefghijklmnopq","op":"ping"}', "E_ID"),
    (b'{"id":"bad id!","op":"ping"}', "E_ID"),
)


def check_garbage(rig: Rig) -> str:
    """Payloads that are not commands get an ack with a null id and a named code each."""
    for payload, err in GARBAGE:
        rig.link.skip_to_end("ack")
        rig.link.send(payload)
        ack = rig.link.expect("ack", lambda a: a["id"] is None, rig.options.ack_timeout,
                              f"null-id ack for {payload[:40]!r}").body
        if (ack["ok"], ack.get("err")) != (False, err) or not ack.get("msg"):
            raise Failed(f"{payload[:40]!r} acked {_short(ack)}, expected {err} with a msg")
    rig.ok("ping")  # and the rig still answers
    return f"{len(GARBAGE)} payloads refused with a null id"


def check_stop(rig: Rig) -> str:
    """stop mid-move decelerates to rest short of the target: stopped (stop), then idle."""
    rig.homed()
    target = rig.far_end()
    cid, start = rig.moving_away(target)
    rig.ok("stop")
    stopped = rig.link.expect("event", {"id": cid}, rig.options.move_timeout,
                              f"stopped event for {cid}").body
    if (stopped["ev"], stopped.get("reason")) != ("stopped", "stop"):
        raise Failed(f"the move ended with {_short(stopped)}, expected stopped, reason stop")
    if abs(stopped["arc"] - target) < 0.5:
        raise Failed(f"stopped at arc {stopped['arc']}, at the target {target:g}: not mid-move")
    state = rig.state(lambda s: s["mode"] not in ("moving", "settling"), "state at rest")
    if (state["mode"], state["homed"]) != ("idle", True):
        raise Failed(f"after stop: {_short(state)}, expected idle and homed")
    return f"from arc {start:g} toward {target:g}, stopped at {stopped['arc']:g}, idle"


def check_estop_reset(rig: Rig) -> str:
    """estop mid-move halts and latches: moves and homing refused until reset; reset leaves
    the rig unhomed."""
    rig.homed()
    target = rig.far_end()
    cid, _ = rig.moving_away(target)
    rig.ok("estop")
    stopped = rig.link.expect("event", {"id": cid}, rig.options.ack_timeout + 3,
                              f"stopped event for {cid}").body
    if (stopped["ev"], stopped.get("reason")) != ("stopped", "estop"):
        raise Failed(f"the move ended with {_short(stopped)}, expected stopped, reason estop")
    rig.link.expect("event", {"ev": "estop"}, rig.options.ack_timeout + 3, "estop event")
    state = rig.state({"mode": "estop"}, "state estop", rig.options.ack_timeout + 3)
    if state["homed"] is not False:
        raise Failed(f"e-stopped but still homed: {_short(state)}")
    for op, fields in (("move", {"arc": 0.0}), ("home", {})):
        _, ack = rig.command(op, **fields)
        if ack.get("err") != "E_ESTOP":
            raise Failed(f"{op} while e-stopped acked {_short(ack)}, expected E_ESTOP")
    rig.link.skip_to_end("state")
    rig.ok("reset")
    state = rig.state({"mode": "unhomed"}, "state unhomed after reset", rig.options.ack_timeout + 3)
    if state["homed"] is not False:
        raise Failed(f"reset left homed true: {_short(state)}")
    return f"halted at arc {stopped['arc']:g}, refused move and home, reset to unhomed"


def check_power_off(rig: Rig) -> str:
    """A rig that loses power disappears with its last will: `offline`, retained."""
    o = rig.options
    latest = rig.link.latest("status")
    if latest != "online":
        raise Failed(f"status is {latest!r} before the power-off")
    rig.link.skip_to_end("status")
    if o.power_off == "kill":
        os.kill(o.sim_pid, signal.SIGKILL)  # as abrupt as a power cut: no DISCONNECT
        how = f"killed pid {o.sim_pid}"
    else:
        print(f"\n>>> power the rig off now (unplug it); waiting up to {o.power_off_timeout:g} s "
              "for its last will", file=sys.stderr, flush=True)
        how = "powered off"
    started = time.monotonic()
    rig.link.expect("status", "offline", o.power_off_timeout, "status offline (the last will)")
    took = time.monotonic() - started
    # A client that connects now must get the will as the retained status.
    link = rig.link
    late = Link(link.host, link.port, link.rig_id, link.username, link.password)
    try:
        late.connect(o.online_timeout)
        retained = late.expect("status", None, o.ack_timeout + 3, "retained status")
    finally:
        late.close()
    if (retained.body, retained.retained) != ("offline", True):
        raise Failed(f"a new subscriber got status {retained.body!r} (retained "
                     f"{retained.retained}), expected the retained offline")
    return f"{how}: offline after {took:.1f} s, retained"


def check_schemas(rig: Rig) -> str:
    """Every message the rig sent during the run matches protocol/schemas."""
    if rig.link.violations:
        raise Failed(f"{len(rig.link.violations)} broke the schemas, first: {rig.link.violations[0]}")
    return f"{rig.link.count} messages, all valid"


@dataclass(frozen=True)
class Check:
    name: str
    run: Callable[[Rig], str]
    needs_rig: bool = True  # skipped when the rig is not online


CHECKS: tuple[Check, ...] = (
    Check("online", check_online),
    Check("ping latency", check_ping_latency),
    Check("move refused unhomed", check_move_refused_unhomed),
    Check("home", check_home),
    Check("moves arrive", check_moves),
    Check("move retargets", check_retarget),
    Check("repeated id", check_repeated_id),
    Check("range errors", check_range_errors),
    Check("garbage payloads", check_garbage),
    Check("stop", check_stop),
    Check("estop and reset", check_estop_reset),
    Check("power off (LWT)", check_power_off),
    Check("schemas", check_schemas, needs_rig=False),
)


# ---------------------------------------------------------------------------- running


@dataclass
class Row:
    name: str
    result: str  # PASS | FAIL | SKIP
    seconds: float
    detail: str


def run_checks(rig: Rig, checks: Sequence[Check] = CHECKS,
               report: Callable[[Row], None] = lambda row: None) -> list[Row]:
    """Run `checks` in order; after `online` fails the rig-dependent rest is skipped."""
    rows: list[Row] = []
    offline = False
    for check in checks:
        if check.run is check_power_off and rig.options.power_off == "skip":
            row = Row(check.name, "SKIP", 0.0, "--skip-power-off")
        elif offline and check.needs_rig:
            row = Row(check.name, "SKIP", 0.0, "rig not online")
        else:
            started = time.monotonic()
            try:
                row = Row(check.name, "PASS", 0.0, check.run(rig))
            except Failed as exc:
                row = Row(check.name, "FAIL", 0.0, str(exc))
            except Skipped as exc:
                row = Row(check.name, "SKIP", 0.0, str(exc))
            except Exception as exc:  # a broken reply (missing key ...) is a failure too
                row = Row(check.name, "FAIL", 0.0, f"{type(exc).__name__}: {exc}")
            row.seconds = time.monotonic() - started
            offline = offline or (check.run is check_online and row.result == "FAIL")
        rows.append(row)
        report(row)
    return rows


def percentile(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]


def format_row(row: Row) -> str:
    return f"{row.name:<22} {row.result:<5} {row.seconds:>7.2f}  {row.detail}"


def parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, Options]:
    parser = argparse.ArgumentParser(
        prog="hil/conformance.py",
        description="Run the protocol v1 conformance checks against a rig over MQTT.")
    parser.add_argument("--broker", required=True, help="HOST:PORT of the rig's MQTT broker")
    parser.add_argument("--rig", required=True, help="the rig id (topics arcscan/v1/ID/...)")
    parser.add_argument("--username", help="MQTT user name")
    parser.add_argument("--password-file", help="file holding the MQTT password")
    parser.add_argument("--pings", type=int, default=100, help="pings for the ack latency")
    parser.add_argument("--ack-timeout", type=float, default=2.0, help="seconds per ack")
    parser.add_argument("--move-timeout", type=float, default=60.0,
                        help="seconds for a move or a stop to finish (homing: home_timeout + 10)")
    parser.add_argument("--online-timeout", type=float, default=10.0,
                        help="seconds to reach the broker and see the rig's retained status")
    power = parser.add_mutually_exclusive_group()
    power.add_argument("--sim-pid", type=int,
                       help="the rig is rig-sim with this pid: SIGKILL it for the power-off check")
    power.add_argument("--skip-power-off", action="store_true",
                       help="leave the rig on; the last-will check is skipped")
    parser.add_argument("--power-off-timeout", type=float, default=60.0,
                        help="seconds to wait for the last will after the power-off prompt "
                             "(the broker sends it 1.5 keepalives = 15 s after the rig went)")
    args = parser.parse_args(argv)
    try:
        protocol.topic(args.rig, "cmd")
        args.host, args.port = parse_host_port(args.broker)
    except (protocol.ProtocolError, ConfigError) as exc:
        parser.error(str(exc))
    if args.pings < 1:
        parser.error("--pings must be at least 1")
    args.password = None
    if args.password_file:
        try:
            args.password = open(args.password_file, encoding="utf-8").read().strip()
        except OSError as exc:
            parser.error(f"--password-file {args.password_file}: {exc.strerror}")
    options = Options(ack_timeout=args.ack_timeout, move_timeout=args.move_timeout,
                      online_timeout=args.online_timeout, pings=args.pings,
                      power_off="kill" if args.sim_pid else "skip" if args.skip_power_off
                      else "prompt", sim_pid=args.sim_pid,
                      power_off_timeout=args.power_off_timeout)
    return args, options


def main(argv: Sequence[str] | None = None) -> int:
    args, options = parse_args(argv)
    print(f"conformance of rig {args.rig} on {args.host}:{args.port} (protocol v1)", flush=True)
    print(f"{'check':<22} {'result':<5} {'time s':>7}  detail", flush=True)
    link = Link(args.host, args.port, args.rig, args.username, args.password)
    rig = Rig(link, options)
    try:
        try:
            link.connect(options.online_timeout)
        except Failed as exc:
            print(format_row(Row("broker", "FAIL", 0.0, str(exc))), flush=True)
            return 1
        rows = run_checks(rig, report=lambda row: print(format_row(row), flush=True))
    finally:
        link.close()
    lat = rig.latencies_ms
    print()
    if lat:
        print(f"ack latency over {len(lat)} pings: median {statistics.median(lat):.2f} ms, "
              f"p99 {percentile(lat, 0.99):.2f} ms, max {max(lat):.2f} ms")
    failed = [r.name for r in rows if r.result == "FAIL"]
    counts = {k: sum(r.result == k for r in rows) for k in ("PASS", "FAIL", "SKIP")}
    print(f"{len(rows)} checks: {counts['PASS']} passed, {counts['FAIL']} failed, "
          f"{counts['SKIP']} skipped" + (f" (failed: {', '.join(failed)})" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
