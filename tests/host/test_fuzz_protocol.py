"""Property-based tests of the protocol codec from the hostile side: any bytes on `cmd` decode to
a valid command or one named error whose ack fits the schema; never a crash, never a slow
decode. Then the same payloads against the real rig-sim: one well-formed ack with the codec's
own verdict (none for a payload over the rig's buffer), and the rig's state never changes."""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from hostd import protocol
from hostd.protocol import ERROR_CODES, MAX_PAYLOAD, OPS, ProtocolError

# Strings a hostile client tries: paths, NUL, control characters, unicode, long runs.
HOSTILE_TEXT = st.one_of(
    st.text(max_size=40),
    st.sampled_from(["../", "../../etc/passwd", "\x00", "a\x00b", "\u202e", "\ud800", "é☃😀",
                     "%s%n", "\\", '"', "x" * 600, "x" * 10_000, " ", "", "NaN", "1e999"]),
)
NUMBERS = st.one_of(st.integers(min_value=-(10 ** 30), max_value=10 ** 30), st.integers(-200, 400),
                    st.floats(allow_nan=False, allow_infinity=False), st.just(1e308))
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, HOSTILE_TEXT)
JSON = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=6), st.dictionaries(HOSTILE_TEXT, inner, max_size=6)),
    max_leaves=30)
FIELD_NAMES = st.sampled_from(["arc", "table", "speed", "config", "id", "op", "x"])
GOOD_IDS = st.text(alphabet="abcXYZ019_.-", min_size=1, max_size=16)
IDS = st.one_of(st.text(alphabet="abcXYZ019_.-", min_size=1, max_size=16), HOSTILE_TEXT,
                st.integers(), st.none())
CONFIG = st.dictionaries(st.one_of(st.sampled_from(sorted(protocol.CONFIG_KEYS)), HOSTILE_TEXT),
                         st.one_of(NUMBERS, SCALARS), max_size=4)


@st.composite
def commands(draw) -> dict:
    """Command-shaped objects, mostly one wrong thing deep: a good id and a known op most of the
    time, the op's own fields (now and then others), values of any type or range."""
    roll = draw(st.integers(0, 9))
    body: dict = {"id": draw(IDS) if roll == 0 else draw(GOOD_IDS)}
    body["op"] = draw(HOSTILE_TEXT) if roll == 1 else draw(st.sampled_from(OPS))
    own = sorted(protocol._OP_FIELDS.get(body["op"], ()))
    names = FIELD_NAMES if roll == 2 or not own else st.sampled_from(own)
    for name in draw(st.lists(names, max_size=3, unique=True)):
        body[name] = draw(CONFIG if name == "config" else st.one_of(NUMBERS, JSON))
    if roll == 3:
        body.pop("id", None)
    return body


def _as_bytes(body: object) -> bytes:
    return json.dumps(body, separators=(",", ":")).encode()


PAYLOADS = st.one_of(
    st.binary(max_size=700),
    JSON.map(_as_bytes),
    commands().map(_as_bytes),
    commands().map(_as_bytes),
    commands().map(_as_bytes),
    st.binary(min_size=1, max_size=40).map(lambda b: b'{"id":"a","op":"ping"' + b),
    st.integers(min_value=1, max_value=20_000).map(lambda n: b"[" * n + b"]" * n),
)


def _verdict(payload: bytes) -> dict:
    """What the codec says: the ack the rig must send (ok, or the refusal)."""
    try:
        cmd = protocol.decode_command(payload)
    except ProtocolError as exc:
        return exc.to_ack()
    return {"id": cmd.id, "ok": True, "op": cmd.op, "fields": dict(cmd.fields)}


@settings(max_examples=600, deadline=None)
@given(PAYLOADS)
def test_any_payload_decodes_to_a_command_or_one_named_error(payload):
    try:
        cmd = protocol.decode_command(payload)
    except ProtocolError as exc:
        assert exc.code in ERROR_CODES
        ack = exc.to_ack()
        protocol.validate("ack", ack)  # the refusal is a well-formed ack, its msg short
        assert ack["id"] is None or (isinstance(ack["id"], str) and len(ack["id"]) <= 16)
        if len(payload) > MAX_PAYLOAD:
            assert exc.code == "E_TOO_LONG"
        return
    assert len(payload) <= MAX_PAYLOAD and cmd.op in OPS
    # A valid command survives its own wire form unchanged.
    again = protocol.decode_command(cmd.to_json())
    assert (again.id, again.op, dict(again.fields)) == (cmd.id, cmd.op, dict(cmd.fields))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000) | JSON.map(_as_bytes))
def test_any_rig_message_decodes_or_is_e_message(payload):
    for decode in (protocol.decode_ack, protocol.decode_event, protocol.decode_state,
                   protocol.decode_status):
        try:
            decode(payload)
        except ProtocolError as exc:
            assert exc.code == "E_MESSAGE", exc


@settings(max_examples=200, deadline=None)
@given(commands())
def test_encode_command_never_sends_what_the_rig_would_refuse(body):
    fields = {k: v for k, v in body.items() if k not in ("id", "op")}
    try:
        payload = protocol.encode_command(body.get("op"), body.get("id"), **fields)
    except ProtocolError as exc:
        assert exc.code in ERROR_CODES
        return
    assert _verdict(payload)["ok"] is True


# ---------------------------------------------------------------- against the real rig-sim

# Ops that change the rig when they are valid: the fuzzer must find refusals, not drive it.
CHANGING = {"home", "move", "estop", "reset", "set_config", "stop"}


class AckLog:
    """A rig's acks cut per payload: a ping sent after it is the barrier whose ack ends its batch
    (the rig answers in order), so a missing or a second ack is seen, not waited out."""

    def __init__(self, channel) -> None:
        self.channel, self.n, self.used = channel, 0, set()

    def acks_for(self, payload: bytes) -> list[dict]:
        self.n += 1
        barrier = f"fz{self.n}"
        start = len(self.channel.seen["ack"])
        self.channel.send(payload)
        self.channel.send(protocol.encode_command("ping", barrier))
        self.channel.expect("ack", {"id": barrier}, timeout=5)
        seen = self.channel.seen["ack"]
        end = next(i for i in range(start, len(seen)) if seen[i].get("id") == barrier)
        return seen[start:end]


@pytest.fixture
def rig(rig_sim, rig_channel):
    channel = rig_channel("rig-1")
    channel.expect("status", "online")
    return channel, AckLog(channel), channel.expect("state")


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(payload=PAYLOADS)
def test_rig_sim_answers_any_payload_as_the_codec_does_and_keeps_its_state(rig, payload):
    channel, log, first = rig
    verdict = _verdict(payload)
    if verdict["ok"]:
        assume(verdict["op"] not in CHANGING)
    # A repeated id is answered with its first ack (by design): keep every example's id new.
    assume(verdict.get("id") is None or verdict["id"] not in log.used)
    if verdict.get("id"):
        log.used.add(verdict["id"])
    event("ok" if verdict["ok"] else verdict["err"])
    acks = log.acks_for(payload)
    if verdict.get("err") == "E_TOO_LONG":
        # Over the rig's buffer the broker may cut the packet short of the rig: one refusal or none.
        assert len(acks) <= 1 and all(a.get("err") == "E_TOO_LONG" for a in acks), acks
    else:
        assert len(acks) == 1, f"{payload[:120]!r}: acks {acks}"
        ack = acks[0]
        assert ack["ok"] == verdict["ok"], f"{payload[:120]!r}: rig {ack}, codec {verdict}"
        assert ack.get("id") == verdict["id"]
        if not ack["ok"]:
            assert ack["err"] == verdict["err"], f"{payload[:120]!r}: rig {ack}, codec {verdict}"
    assert not channel.violations, channel.violations
    # Nothing it was sent moved it or changed its mode: it is as it booted.
    now = channel.seen["state"][-1]
    assert (now["mode"], now["homed"], now["arc_target"], now["table_target"]) == \
        (first["mode"], first["homed"], first["arc_target"], first["table_target"])
