"""The validators hostd.protocol makes with every `$ref` inlined once (so a message resolves no
reference) find exactly what jsonschema finds following the references: the same errors, at
the same places, with the same words, for valid messages and for each one broken many ways."""

from __future__ import annotations

import json

import jsonschema
import pytest
from referencing import Registry, Resource

from hostd import protocol as p

SCHEMAS = p.protocol_dir() / "schemas"

def _full_config() -> dict:
    """A config with every key, each at its smallest allowed value (or 1)."""
    props = json.loads((SCHEMAS / "common.json").read_text())["$defs"]["config"]["properties"]
    out = {}
    for key, spec in props.items():
        value = spec.get("minimum", spec.get("exclusiveMinimum", 0) + 1)
        out[key] = float(value) if spec.get("type") == "number" else int(value)
    return out


STATE = {"seq": 5, "mode": "moving", "arc": 12.5, "table": 30.0, "arc_target": 40.0,
         "table_target": 90.0, "homed": True, "fw": "1.0.0", "uptime_ms": 123456, "rssi": -50}
SAMPLES = {
    "state": [STATE],
    "ack": [{"id": "h1a", "ok": True, "t_ms": 5},
            {"id": None, "ok": False, "err": "E_PARSE", "msg": "not JSON"},
            {"id": "c1", "ok": True, "t_ms": 9, "config": _full_config()}],
    "event": [{"ev": "arrived", "id": "m1", "arc": 10.0, "table": 20.0, "t_ms": 100},
              {"ev": "fault", "code": "F_STALL", "msg": "arc stalled", "t_ms": 5},
              {"ev": "stopped", "id": "m2", "reason": "estop", "arc": 1.0, "table": 2.0, "t_ms": 3},
              {"ev": "boot", "fw": "1.0.0", "t_ms": 0}],
    "cmd": [{"id": "m1", "op": "move", "arc": 30.0, "table": 90.0, "speed": 20.0},
            {"id": "s1", "op": "set_config", "config": {"table_trim": 1.5}}, {"id": "p", "op": "ping"}],
    "hostd-progress": [{"job": "j1", "stage": "capture", "phase": "capture", "state": "running",
                        "done": 2, "total": 6, "eta_s": 1.5}],
    "hostd-ack": [{"id": "r1", "ok": True, "job": "j1", "state": "queued", "total": 6},
                  {"id": "r2", "ok": False, "err": "E_FIELD", "msg": "views must be 1-500"}],
}
WRONG = ["x", None, -1, 1e12, [], {}, True]


def _reference(name: str):
    """The validator as jsonschema makes it from the files, following each reference."""
    resources = []
    for other in sorted(SCHEMAS.glob("*.json")):
        doc = json.loads(other.read_text())
        resources += [(other.name, Resource.from_contents(doc)), (doc["$id"], Resource.from_contents(doc))]
    doc = json.loads((SCHEMAS / f"{name}.json").read_text())
    cls = jsonschema.validators.validator_for(doc)
    return cls(doc, registry=Registry().with_resources(resources), format_checker=cls.FORMAT_CHECKER)


def _errors(validator, message) -> list[tuple]:
    def flat(errors):
        for e in errors:
            yield (tuple(map(str, e.absolute_path)), e.message, e.validator)
            yield from flat(e.context or [])
    return sorted(flat(validator.iter_errors(message)), key=repr)


def _broken(message: dict):
    yield message
    for key in message:
        yield {k: v for k, v in message.items() if k != key}
        for wrong in WRONG:
            yield {**message, key: wrong}
    yield {**message, "extra": 1}
    yield [message]
    yield "text"


@pytest.mark.parametrize("name", sorted(f.stem for f in SCHEMAS.glob("*.json")))
def test_every_schema_is_inlined_to_no_reference(name):
    # (the root's $defs stay as written: nothing refers to them any more)
    checked = {k: v for k, v in p._validator(name).schema.items() if k != "$defs"}
    assert "$ref" not in json.dumps(checked), name
    assert p.schema(name) == json.loads((SCHEMAS / f"{name}.json").read_text())


@pytest.mark.parametrize("kind", sorted(SAMPLES))
def test_inlined_validators_find_what_the_referencing_ones_find(kind):
    checked = 0
    for sample in SAMPLES[kind]:
        names = [kind]
        if kind in ("cmd", "event"):
            names.append(f"{kind}-{sample['op' if kind == 'cmd' else 'ev']}")
        for name in names:
            inlined, reference = p._validator(name), _reference(name)
            assert not list(reference.iter_errors(sample)), (name, sample)
            for message in _broken(sample):
                assert _errors(inlined, message) == _errors(reference, message), (name, message)
                checked += 1
    assert checked > 50
