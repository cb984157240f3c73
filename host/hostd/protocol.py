"""Protocol v1 codec: strict host->rig command encoding/decoding and rig->host message decoding.

It mirrors the firmware decoder's rules and error codes exactly; it never talks to a broker.

API (everything a rig client needs)::

    topic(rig_id, name) -> str                 # "arcscan/v1/<rig_id>/<name>"
    parse_topic(topic) -> (rig_id, name)       # inverse; ProtocolError(E_TOPIC) if not ours
    encode_command(op, id, limits=None, **fields) -> bytes  # checked as the rig would, compact
    decode_command(payload, limits=Limits()) -> Command   # same codes as the firmware
    decode_ack(payload) -> Ack
    decode_event(payload) -> Event
    decode_state(payload) -> State
    decode_status(payload) -> str              # "online" | "offline"
    validate(schema_name, message) -> None     # JSON Schema check (protocol/schemas/<name>.json)

Every failure raises ``ProtocolError(code, msg, id=None)``; ``code`` is one of ``ERROR_CODES``
for commands (the firmware's table) or ``E_MESSAGE`` / ``E_TOPIC`` for a rig->host message or
topic that does not follow the contract. ``msg`` names the field and the value that was wrong.

``protocol_dir()`` finds ``protocol/`` next to ``host/`` (hostd is installed editable);
``ARCSCAN_PROTOCOL_DIR`` overrides it.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

from hostd.errors import HostdError
from hostd.geometry import Limits  # the one limits type; the protocol range-checks commands against it

__all__ = [
    "ACK_QOS",
    "CMD_QOS",
    "CONFIG_KEYS",
    "ERROR_CODES",
    "EVENTS",
    "MAX_ID_LEN",
    "MAX_MSG_LEN",
    "MAX_PAYLOAD",
    "MAX_TOKENS",
    "MODES",
    "OPS",
    "TOPIC_NAMES",
    "Ack",
    "Command",
    "Event",
    "Limits",
    "ProtocolError",
    "State",
    "decode_ack",
    "decode_command",
    "decode_event",
    "decode_state",
    "decode_status",
    "encode_command",
    "parse_topic",
    "protocol_dir",
    "schema",
    "topic",
    "validate",
]

PROTOCOL_VERSION = "v1"
TOPIC_ROOT = "arcscan"
MAX_PAYLOAD = 512
MAX_TOKENS = 64  # jsmn tokens: every key and every value, containers included
MAX_ID_LEN = 16
MAX_MSG_LEN = 63
CMD_QOS = 1
ACK_QOS = 0
TOPIC_NAMES = ("status", "cmd", "ack", "event", "state")
OPS = ("ping", "home", "move", "stop", "estop", "reset", "get_config", "set_config")
MODES = ("unhomed", "homing", "idle", "moving", "settling", "fault", "estop")
EVENTS = ("arrived", "homed", "stopped", "estop", "fault", "boot")
ERROR_CODES = (
    "E_PARSE",
    "E_TOO_LONG",
    "E_ID",
    "E_OP",
    "E_FIELD",
    "E_TYPE",
    "E_RANGE",
    "E_UNHOMED",
    "E_ESTOP",
    "E_FAULT",
    "E_BUSY",
    "E_CONFIG",
)

# The fields each op may carry besides id and op; anything else is E_FIELD.
_OP_FIELDS: dict[str, frozenset[str]] = {
    "ping": frozenset(),
    "home": frozenset(),
    "move": frozenset({"arc", "table", "speed"}),
    "stop": frozenset(),
    "estop": frozenset(),
    "reset": frozenset(),
    "get_config": frozenset(),
    "set_config": frozenset({"config"}),
}

# Config keys the rig accepts in set_config and their JSON type ("number" or "integer": a
# number with no fraction). The rig checks the merged values against their bounds (E_CONFIG);
# the codec checks only that the object is non-empty, every key is known and every value has
# the right type. protocol/schemas/common.json lists the same keys with defaults and bounds.
CONFIG_KEYS: dict[str, str] = {
    "motor_steps": "integer",
    "microsteps": "integer",
    "pinion_teeth": "integer",
    "arc_teeth": "integer",
    "arc_min": "number",
    "arc_max": "number",
    "table_min": "number",
    "table_max": "number",
    "arc_max_speed": "number",
    "arc_accel": "number",
    "arc_home_speed": "number",
    "arc_home": "number",
    "home_backoff": "number",
    "home_timeout": "number",
    "table_max_speed": "number",
    "settle_time": "number",
    "servo_min_us": "integer",
    "servo_max_us": "integer",
    "table_trim": "number",
    "state_hz": "number",
    "heartbeat": "number",
}

_ID_RE = re.compile(r"[A-Za-z0-9_.-]{1,16}")
_RIG_ID_RE = re.compile(r"[a-z0-9-]{1,32}")


class ProtocolError(HostdError, ValueError):
    """A message that breaks the contract; ``code`` is the wire error code, ``id`` the command
    id when it could be read (the rig acks with it), else None."""

    def __init__(self, code: str, msg: str, id: str | None = None) -> None:
        if code in ERROR_CODES:
            msg = msg[:MAX_MSG_LEN]  # the rig's ack carries at most 63 chars
        super().__init__(f"{code}: {msg}")
        self.code = code
        self.msg = msg
        self.id = id

    def to_ack(self) -> dict[str, Any]:
        """The refusal ack the rig sends for this error."""
        return {"id": self.id, "ok": False, "err": self.code, "msg": self.msg}


@dataclass(frozen=True)
class Command:
    """A decoded, valid host->rig command. ``fields`` holds the op's own fields."""

    id: str
    op: str
    fields: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> bytes:
        """The compact wire form (id and op first, as the firmware's own messages are)."""
        body = {"id": self.id, "op": self.op, **self.fields}
        return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()


@dataclass(frozen=True)
class Ack:
    """One ack: ``ok`` with optional ``t_ms`` (ping) / ``config``; or ``err`` + ``msg``."""

    id: str | None
    ok: bool
    err: str | None = None
    msg: str | None = None
    t_ms: int | None = None
    config: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class Event:
    """One event; ``id`` is the command it completes (None for estop/fault/boot); ``data`` is
    the whole message (arc, table, t_ms, reason, code, msg, fw ...)."""

    ev: str
    id: str | None
    data: Mapping[str, Any]


@dataclass(frozen=True)
class State:
    """One retained state report."""

    seq: int
    mode: str
    arc: float
    table: float
    arc_target: float
    table_target: float
    homed: bool
    fw: str
    uptime_ms: int
    rssi: int | None
    data: Mapping[str, Any]


# ---------------------------------------------------------------- topics


def topic(rig_id: str, name: str) -> str:
    """The topic ``arcscan/v1/<rig_id>/<name>``; refuses a bad rig id or an unknown name."""
    if not isinstance(rig_id, str) or not _RIG_ID_RE.fullmatch(rig_id):
        raise ProtocolError("E_TOPIC", f"rig id {rig_id!r} must be 1-32 chars of [a-z0-9-]")
    if name not in TOPIC_NAMES:
        raise ProtocolError("E_TOPIC", f"topic name {name!r} not one of {', '.join(TOPIC_NAMES)}")
    return f"{TOPIC_ROOT}/{PROTOCOL_VERSION}/{rig_id}/{name}"


def parse_topic(topic_str: str) -> tuple[str, str]:
    """``(rig_id, name)`` of a rig topic; ProtocolError(E_TOPIC) for anything else."""
    parts = topic_str.split("/")
    if len(parts) != 4 or parts[0] != TOPIC_ROOT or parts[1] != PROTOCOL_VERSION:
        raise ProtocolError("E_TOPIC", f"{topic_str!r} is not arcscan/v1/<rig_id>/<name>")
    topic(parts[2], parts[3])  # validates both parts
    return parts[2], parts[3]


# ---------------------------------------------------------------- commands


def _refuse_constant(token: str) -> Any:
    raise ProtocolError("E_PARSE", f"non-JSON token {token}")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    seen: dict[str, Any] = {}
    for key, value in pairs:
        if key in seen:
            raise ProtocolError("E_PARSE", f"duplicate key {key}")
        seen[key] = value
    return seen


def _load_json(payload: bytes | str) -> Any:
    """JSON as the firmware reads it: UTF-8, no NaN/Infinity, no duplicate keys."""
    if isinstance(payload, (bytes, bytearray, memoryview)):
        try:
            text = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ProtocolError("E_PARSE", f"payload is not UTF-8 (byte {exc.start})") from None
    else:
        text = payload
    try:
        return json.loads(text, parse_constant=_refuse_constant, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        at = len(text[: exc.pos].encode("utf-8", "surrogatepass"))
        raise ProtocolError("E_PARSE", f"invalid JSON at byte {at}: {exc.msg}") from None
    except RecursionError:
        raise ProtocolError("E_PARSE", "JSON nested too deeply") from None


def _payload_len(payload: bytes | str) -> int:
    if isinstance(payload, str):
        return len(payload.encode("utf-8", "surrogatepass"))
    return len(payload)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _tokens(value: Any) -> int:
    """How many jsmn tokens the firmware needs for ``value``."""
    if isinstance(value, dict):
        return 1 + sum(1 + _tokens(v) for v in value.values())
    if isinstance(value, list):
        return 1 + sum(_tokens(v) for v in value)
    return 1


def _as_float(value: int | float) -> float:
    """The double the firmware reads: an integer literal too big for one is infinite."""
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _finite(name: str, value: Any, cid: str) -> float:
    if not _is_number(value):
        raise ProtocolError("E_TYPE", f"{name} must be a number", cid)
    number = _as_float(value)
    if not math.isfinite(number):
        raise ProtocolError("E_RANGE", f"{name} is not finite", cid)
    return number


def _num(value: float, decimals: int = 3) -> str:
    """A number as the firmware writes it in a msg: at most `decimals` decimals, no trailing
    zeros, no -0, clamped to +-2e6 (its formatter's range)."""
    value = max(-2e6, min(2e6, value))
    text = f"{value:.{decimals}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def _in_range(name: str, value: float, lo: float, hi: float, cid: str) -> None:
    # The refused value shows 6 decimals, so 95.0001 does not read as 95.
    if not lo <= value <= hi:
        raise ProtocolError("E_RANGE", f"{name} {_num(value, 6)} outside [{_num(lo)}, {_num(hi)}]", cid)


def _check_config(config: Any, cid: str) -> dict[str, Any]:
    if not isinstance(config, dict):
        raise ProtocolError("E_TYPE", "config must be an object", cid)
    if not config:
        raise ProtocolError("E_FIELD", "config is empty", cid)
    for key, value in config.items():
        kind = CONFIG_KEYS.get(key)
        if kind is None:
            raise ProtocolError("E_CONFIG", f"unknown config key {key}"[:MAX_MSG_LEN], cid)
        if kind == "integer":
            # As the firmware: a non-finite number has no integer value, so it is a wrong type.
            if not _is_number(value) or not _as_float(value).is_integer():
                raise ProtocolError("E_TYPE", f"config.{key} must be an integer", cid)
        else:
            _finite(f"config.{key}", value, cid)
    return dict(config)


def _check_fields(cid: str, op: str, body: dict[str, Any], limits: Limits) -> dict[str, Any]:
    allowed = _OP_FIELDS[op]
    for key in body:
        if key not in ("id", "op") and key not in allowed:
            raise ProtocolError("E_FIELD", f"unknown field {key} for {op}", cid)
    fields: dict[str, Any] = {}
    if op == "move":
        if "arc" not in body and "table" not in body:
            raise ProtocolError("E_FIELD", "move needs arc or table", cid)
        for name, lo, hi in (
            ("arc", limits.arc_min, limits.arc_max),
            ("table", limits.table_min, limits.table_max),
        ):
            if name in body:
                fields[name] = _finite(name, body[name], cid)
                _in_range(name, fields[name], lo, hi, cid)
        if "speed" in body:
            speed = _finite("speed", body["speed"], cid)
            if not 0.0 < speed <= limits.arc_max_speed:
                raise ProtocolError(
                    "E_RANGE", f"speed {_num(speed, 6)} outside (0, {_num(limits.arc_max_speed)}]",
                    cid,
                )
            fields["speed"] = speed
    elif op == "set_config":
        if "config" not in body:
            raise ProtocolError("E_FIELD", "set_config needs config", cid)
        fields["config"] = _check_config(body["config"], cid)
    return fields


def decode_command(payload: bytes | str, limits: Limits | None = None) -> Command:
    """Decode and validate one cmd payload exactly as the firmware does.

    These are steps 1-8 of protocol/spec.md's "Order of checks" (the first failure wins):
    size (E_TOO_LONG), JSON (E_PARSE), id (E_ID), op (E_OP), fields (E_FIELD, E_TYPE, E_RANGE,
    E_CONFIG for an unknown config key). The error carries the id once it has been read, as the
    rig's ack does. Step 4 (a repeated id) and steps 9-10 (mode, merged config) are the rig's.
    """
    limits = limits or Limits()
    size = _payload_len(payload)
    if size > MAX_PAYLOAD:
        raise ProtocolError("E_TOO_LONG", f"payload {size} bytes over {MAX_PAYLOAD}")
    body = _load_json(payload)
    if not isinstance(body, dict):
        raise ProtocolError("E_PARSE", f"payload is a JSON {type(body).__name__}, not an object")
    if _tokens(body) > MAX_TOKENS:
        raise ProtocolError("E_PARSE", f"over {MAX_TOKENS} JSON tokens")
    cid = body.get("id")
    if "id" not in body:
        raise ProtocolError("E_ID", "id missing")
    if not isinstance(cid, str):
        raise ProtocolError("E_ID", "id must be a string")
    if not cid or len(cid) > MAX_ID_LEN:
        raise ProtocolError("E_ID", f"id must be 1-{MAX_ID_LEN} chars, got {len(cid)}")
    if not _ID_RE.fullmatch(cid):
        raise ProtocolError("E_ID", "id may hold only [A-Za-z0-9_.-]")
    op = body.get("op")
    if "op" not in body:
        raise ProtocolError("E_OP", "op missing", cid)
    if not isinstance(op, str) or op not in OPS:
        shown = op if isinstance(op, str) else json.dumps(op)
        raise ProtocolError("E_OP", f"unknown op {shown[:24]}", cid)
    return Command(cid, op, _check_fields(cid, op, body, limits))


def encode_command(op: str, id: str, limits: Limits | None = None, **fields: Any) -> bytes:
    """The wire payload of one command, checked by the same rules as ``decode_command`` so
    that what the host sends is never refused for its form."""
    body: dict[str, Any] = {"id": id, "op": op, **fields}
    for name, value in fields.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise ProtocolError("E_RANGE", f"{name} is not finite", id if isinstance(id, str) else None)
    try:
        payload = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise ProtocolError("E_TYPE", f"cannot encode {op}: {exc}") from None
    return decode_command(payload, limits).to_json()


# ---------------------------------------------------------------- rig -> host messages


def protocol_dir() -> Path:
    """The repo's ``protocol/`` folder (ARCSCAN_PROTOCOL_DIR overrides)."""
    override = os.environ.get("ARCSCAN_PROTOCOL_DIR")
    if override:
        return Path(override)
    return Path(__file__).resolve().parents[2] / "protocol"


@lru_cache(maxsize=None)
def _validator(name: str) -> Any:
    import jsonschema
    from referencing import Registry, Resource

    schemas = protocol_dir() / "schemas"
    path = schemas / f"{name}.json"
    if not path.is_file():
        raise ProtocolError("E_MESSAGE", f"no schema {name} at {path}")
    # Every schema file, read once: the registry's resources and the documents $refs are
    # inlined from (neither changes them).
    docs = {other.name: json.loads(other.read_text()) for other in sorted(schemas.glob("*.json"))}
    resources = []
    for file, other in docs.items():
        resources.append((file, Resource.from_contents(other)))
        if "$id" in other:
            resources.append((other["$id"], Resource.from_contents(other)))
    registry = Registry().with_resources(resources)
    doc = docs[path.name]
    cls = jsonschema.validators.validator_for(doc)
    cls.check_schema(doc)
    try:
        inlined = _inline_refs(doc, doc, docs)
    except _Unresolvable:
        return cls(doc, registry=registry, format_checker=cls.FORMAT_CHECKER)
    return cls(inlined, registry=registry, format_checker=cls.FORMAT_CHECKER)


class _Unresolvable(Exception):
    """A $ref that _inline_refs leaves to jsonschema (recursive, or one it cannot follow)."""


def _inline_refs(node: Any, doc: dict[str, Any], docs: dict[str, Any], depth: int = 0) -> Any:
    """`node` (a part of schema `doc`) with every `$ref` replaced by what it points to (another
    file of protocol/schemas, or a place in one), once, when the validator is made: resolving
    references at every message cost jsonschema more than the checks themselves (a rig state
    175 -> 60 us, and hostd reads ~17 states a frame while scanning). A `$ref` beside other
    keywords becomes `allOf` of both, as draft 2020-12 evaluates it; the errors are the same."""
    if depth > 32:
        raise _Unresolvable("too deep")
    if isinstance(node, list):
        return [_inline_refs(v, doc, docs, depth + 1) for v in node]
    if not isinstance(node, dict):
        return node
    ref = node.get("$ref")
    out = {k: (v if k == "$defs" else _inline_refs(v, doc, docs, depth + 1))
           for k, v in node.items() if k != "$ref"}
    if not isinstance(ref, str):
        return out
    file, _, pointer = ref.partition("#")
    target_doc = docs.get(file) if file else doc
    if target_doc is None or (pointer and not pointer.startswith("/")):
        raise _Unresolvable(ref)
    target: Any = target_doc
    for part in [p for p in pointer.split("/") if p]:
        try:
            target = target[part.replace("~1", "/").replace("~0", "~")]
        except (KeyError, IndexError, TypeError):
            raise _Unresolvable(ref) from None
    target = _inline_refs(target, target_doc, docs, depth + 1)
    if isinstance(target, dict):
        target = {k: v for k, v in target.items() if k not in ("$id", "$schema", "$defs")}
    return {"allOf": [target, out]} if out else target


def schema(name: str) -> dict[str, Any]:
    """The JSON Schema ``protocol/schemas/<name>.json`` as a dict (as written, references kept)."""
    _validator(name)  # a schema that is not there is a ProtocolError
    return json.loads((protocol_dir() / "schemas" / f"{name}.json").read_text())


def _leaf_errors(errors: Any) -> list[Any]:
    leaves = []
    for error in errors:
        leaves.extend(_leaf_errors(error.context) if error.context else [error])
    return leaves


def validate(schema_name: str, message: Any) -> None:
    """Raise ProtocolError(E_MESSAGE) naming the first violation if ``message`` (a decoded JSON
    value, or for ``status`` the text) does not match schema ``schema_name``."""
    # A cmd or event is validated against its own op's/ev's schema when the discriminator is
    # known, so the error names the wrong field instead of "not valid under any of oneOf".
    key = {"cmd": ("op", OPS), "event": ("ev", EVENTS)}.get(schema_name)
    if key and isinstance(message, dict) and message.get(key[0]) in key[1]:
        schema_name = f"{schema_name}-{message[key[0]]}"
    errors = list(_validator(schema_name).iter_errors(message))
    # Plain errors (a wrong ev, a missing field) say more than a failed branch of oneOf.
    leaves = [e for e in errors if not e.context] or _leaf_errors(errors)
    if leaves:
        error = min(leaves, key=lambda e: ([str(p) for p in e.absolute_path], e.message))
        where = "/".join(str(p) for p in error.absolute_path) or "message"
        raise ProtocolError("E_MESSAGE", f"{schema_name}: {where}: {error.message}")


def _load_message(kind: str, payload: bytes | str) -> dict[str, Any]:
    try:
        body = _load_json(payload)
    except ProtocolError as exc:
        raise ProtocolError("E_MESSAGE", f"{kind}: {exc.msg}") from None
    validate(kind, body)
    return body


def decode_ack(payload: bytes | str) -> Ack:
    """One ack message, schema-checked."""
    b = _load_message("ack", payload)
    return Ack(b["id"], b["ok"], b.get("err"), b.get("msg"), b.get("t_ms"), b.get("config"))


def decode_event(payload: bytes | str) -> Event:
    """One event message, schema-checked."""
    b = _load_message("event", payload)
    return Event(b["ev"], b.get("id"), b)


def decode_state(payload: bytes | str) -> State:
    """One state message, schema-checked."""
    b = _load_message("state", payload)
    return State(
        b["seq"], b["mode"], b["arc"], b["table"], b["arc_target"], b["table_target"],
        b["homed"], b["fw"], b["uptime_ms"], b.get("rssi"), b,
    )


def decode_status(payload: bytes | str) -> str:
    """The retained status text, ``online`` or ``offline``."""
    text = payload.decode("utf-8", "replace") if isinstance(payload, (bytes, bytearray)) else payload
    validate("status", text)
    return text
