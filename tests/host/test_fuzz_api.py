"""Property-based tests of the job API from the hostile side: any bytes on hostd/cmd give a
JSON request or E_PARSE; any request is carried out or refused with one of the API's E_* codes,
whose ack fits the schema and quotes no huge value; a refused request changes nothing, and a
scan folder never lands outside the data dir's scans/."""

from __future__ import annotations

import json
import threading

import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from hostd import config as hostd_config
from hostd.api import (ERRORS, FIELDS, MAX_REQUEST_BYTES, OPS, ApiError, JobApi, decode_request,
                       request_id, validate_message)
from hostd.geometry import Limits
from hostd.jobs import JobStore

CATALOGUE = {"fast": {"options": {"levels": 8, "density_bias": 2.0}},
             "tinynerf": {"options": {"n_samples": 64}}}
HOSTILE_TEXT = st.one_of(
    st.text(max_size=30),
    st.sampled_from(["../", "../../etc", "..", ".", "/abs/path", "a/b", "a\x00b", "\x00",
                     "\u202e", "\ud800", "é☃😀", "CON", "x" * 65, "x" * 10_000, "", " ",
                     "fast", "grid", "even", "glb", "stl"]),
)
NUMBERS = st.one_of(st.integers(min_value=-(10 ** 20), max_value=10 ** 20), st.floats(),
                    st.sampled_from([0, 1, -1, 0.01, 1e-300, 1e308, 10 ** 6, 2 ** 63]))
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, HOSTILE_TEXT)
JSON = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(HOSTILE_TEXT, inner, max_size=5)),
    max_leaves=25)
RANGES = st.lists(NUMBERS, min_size=0, max_size=4)
FIELD_VALUES = {
    "views": st.one_of(st.integers(min_value=-5, max_value=10 ** 7), st.integers(1, 60), JSON),
    "holdout": st.one_of(st.integers(min_value=-5, max_value=400), JSON),
    "arc": st.one_of(RANGES, JSON), "table": st.one_of(RANGES, JSON),
    "plan": st.one_of(st.sampled_from(["grid", "even"]), JSON),
    "name": HOSTILE_TEXT | st.text(alphabet="abc-_.", min_size=1, max_size=8),
    "job": HOSTILE_TEXT, "scan": HOSTILE_TEXT, "limit": st.one_of(st.integers(), JSON),
    "train": st.one_of(st.booleans(), st.dictionaries(
        st.sampled_from(["model", "minutes", "steps", "downscale", "set", "evaluate", "export",
                         "mesh", "warp"]), JSON, max_size=4)),
    "mesh": st.one_of(st.booleans(), st.dictionaries(
        st.sampled_from(["format", "resolution", "threshold", "x"]), JSON, max_size=3)),
}


GOOD_IDS = st.text(alphabet="abcdefXYZ0123456789-_", min_size=1, max_size=12)
ALL_FIELDS = sorted(set().union(*FIELDS.values()) | {"extra"})


@st.composite
def requests(draw) -> object:
    """Request-shaped objects, mostly one wrong thing deep: a good id and a known op most of the
    time, the op's own fields (now and then another's), values of any type or range."""
    roll = draw(st.integers(0, 19))
    if roll == 0:
        return draw(JSON)
    if roll >= 16:  # a start that may well be queued, with a name from the hostile side
        return {"id": draw(GOOD_IDS), "op": "start", "views": draw(st.integers(1, 40)),
                **({"name": draw(FIELD_VALUES["name"])} if draw(st.booleans()) else {}),
                **({"train": False} if draw(st.booleans()) else {})}
    body: dict = {"id": draw(HOSTILE_TEXT | NUMBERS) if roll == 1 else draw(GOOD_IDS)}
    body["op"] = draw(HOSTILE_TEXT) if roll == 2 else draw(st.sampled_from(OPS))
    own = sorted(FIELDS.get(body["op"], ())) or ALL_FIELDS
    names = st.sampled_from(ALL_FIELDS) if roll == 3 else st.sampled_from(own)
    for name in draw(st.lists(names, max_size=4, unique=True)):
        body[name] = draw(FIELD_VALUES.get(name, JSON))
    return body


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    data = tmp_path_factory.mktemp("fuzzdata")
    cfg = hostd_config.load(data_dir=data)
    store = JobStore(cfg.jobs_db)
    job_api = JobApi(store, cfg, lambda: CATALOGUE, Limits, lambda: {"id": "rig-1", "status": "offline", "state": None},
                     lambda job: job.to_dict(), {}, threading.Lock(), lambda: None)
    return job_api, store, cfg


def _folders(root) -> set:
    return {p for p in root.rglob("*")} if root.exists() else set()


@settings(max_examples=500, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(requests())
# Found by this test: a 10 kB job id was echoed whole in E_JOB, and a lone surrogate (valid
# JSON) reached SQLite and came back as E_INTERNAL.
@example({"id": "a", "op": "pause", "job": "x" * 10_000})
@example({"id": "a", "op": "status", "job": "\ud800"})
@example({"id": "a", "op": "start", "views": 3, "name": "../../etc"})
def test_any_request_is_carried_out_or_refused_with_a_named_code(api, request):
    job_api, store, cfg = api
    jobs_before = len(store.list(limit=100_000))
    files_before = _folders(cfg.data_dir)
    try:
        # As the service takes it: the wire's bytes, decoded and checked, then carried out.
        request = decode_request(json.dumps(request).encode())
        result = job_api.handle(request)
    except ApiError as exc:
        event(exc.code)
        assert exc.code in ERRORS and exc.code not in ("E_INTERNAL", "E_FAILED"), exc
        assert len(exc.msg) <= 400, f"{len(exc.msg)}-character message: {exc.msg[:200]}"
        validate_message("ack", {"id": request_id(request), "ok": False, "err": exc.code,
                                 "msg": exc.msg})
        # Refused: nothing queued, nothing written.
        assert len(store.list(limit=100_000)) == jobs_before
        assert _folders(cfg.data_dir) == files_before
        return
    event(f"ok {request.get('op')}")
    body = {"id": request_id(request), "ok": True, **result}
    json.dumps(body, allow_nan=False)  # every ack is plain JSON
    validate_message("ack", body)
    if request.get("op") == "start":
        scan_dir = cfg.scans_dir / result["scan_dir"].rsplit("/", 1)[-1]
        assert str(scan_dir) == result["scan_dir"] and scan_dir.parent == cfg.scans_dir


HOSTILE_BYTES = st.one_of(
    st.binary(max_size=300),
    JSON.map(lambda v: json.dumps(v).encode()),
    requests().map(lambda v: json.dumps(v).encode()),
    st.integers(min_value=1, max_value=200_000).map(lambda n: b"[" * n + b"]" * n),
    st.integers(min_value=1, max_value=200_000).map(lambda n: b'{"a":' * n + b"1" + b"}" * n),
    st.integers(min_value=MAX_REQUEST_BYTES - 8, max_value=10 ** 7).map(
        lambda n: b'{"id":"a","op":"start","name":"' + b"x" * n + b'"}'),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(HOSTILE_BYTES)
def test_any_bytes_decode_to_json_or_e_parse_and_large_ones_unread(payload):
    try:
        decode_request(payload)
    except ApiError as exc:
        assert exc.code == "E_PARSE"
        assert len(exc.msg) <= 200
        if len(payload) > MAX_REQUEST_BYTES:
            # Refused on its size alone, before any parsing: its cost does not grow with it.
            assert exc.msg.startswith(f"request is {len(payload)} bytes")
        return
    assert len(payload) <= MAX_REQUEST_BYTES
