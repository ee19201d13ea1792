"""A property-based client against the published OpenAPI spec (issue 16, item 2): random path
parameters (real ids, traversal, unicode, huge), query values, headers and JSON bodies —
schema-shaped and not — sent to every operation with keys of every scope. No response may be a
5xx, or carry a traceback or a local path. CI: ``MEGOVISTA_API_FUZZ_EXAMPLES`` (default 300);
the long run sets 2000 or more."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings, strategies as st

from services.api import create_app
from services.auth import create_api_key
from services.db import REPO_ROOT
from services.embedded import start_embedded
from tests.services.conftest import embedded_settings
from tests.services.helpers import upload, wait_state

pytestmark = pytest.mark.slow  # hypothesis over every API operation

EXAMPLES = int(os.environ.get("MEGOVISTA_API_FUZZ_EXAMPLES", "300"))
STATE: dict[str, Any] = {}
CODES: dict[int, int] = {}

JUNK = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-2 ** 70, 2 ** 70),
                              st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=30)),
                    lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=10), c, max_size=4)),
                    max_leaves=10)
SEGMENT = st.one_of(st.text(min_size=1, max_size=40), st.sampled_from(
    ["..", "../..", "%2e%2e%2f", "..%2f..%2fetc%2fpasswd", "/etc/passwd", "a" * 5000, "0", "-1", "null",
     "\u0000", "%00", "qc.json", "manifest.json", "brightness.csv", "lerobot", "marks", "1", "99999"]))


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory, recording: Path):
    data = tmp_path_factory.mktemp("api-fuzz")
    ctx, rec = start_embedded(embedded_settings(data, rate_limit_per_s=0.0, project_max_uploading=10 ** 6,
                                                metrics_token="fuzz-metrics-token"))
    client = TestClient(create_app(ctx), raise_server_exceptions=False)
    keys = {s: create_api_key(ctx.db, "fuzz", s)[0] for s in ("upload", "read", "review", "admin")}
    keys["other"] = create_api_key(ctx.db, "fuzz-other", "admin")[0]
    eid, _ = upload(client, keys["upload"], recording, parts=1)
    wait_state(client, keys["read"], eid, ("published",))
    STATE.update(client=client, keys=keys, eid=eid, spec=client.get("/openapi.json").json())
    yield STATE
    rec.stop()
    ctx.close()


def _operations(spec: dict) -> list[tuple[str, str, dict]]:
    return [(m.upper(), p, op) for p, ops in spec["paths"].items() for m, op in ops.items()]


def _resolve(spec: dict, schema: dict) -> dict:
    while "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[1]
        schema = spec["components"]["schemas"][name]
    return schema


def _from_schema(draw, spec: dict, schema: dict, depth: int = 0) -> Any:
    schema = _resolve(spec, schema or {})
    if draw(st.integers(0, 9)) == 0 or depth > 3:
        return draw(JUNK)  # anything at all
    if "anyOf" in schema:
        return _from_schema(draw, spec, draw(st.sampled_from(schema["anyOf"])), depth + 1)
    if "enum" in schema:
        return draw(st.sampled_from(schema["enum"]))
    t = schema.get("type")
    if t == "object" or "properties" in schema:
        out = {}
        for k, sub in schema.get("properties", {}).items():
            if draw(st.booleans()):
                out[k] = _from_schema(draw, spec, sub, depth + 1)
        if draw(st.integers(0, 4)) == 0:
            out[draw(st.text(max_size=8))] = draw(JUNK)
        return out
    if t == "array":
        return [_from_schema(draw, spec, schema.get("items", {}), depth + 1) for _ in range(draw(st.integers(0, 3)))]
    if t == "integer":
        return draw(st.one_of(st.integers(-10, 10), st.integers(-2 ** 64, 2 ** 64)))
    if t == "number":
        return draw(st.floats(allow_nan=False, allow_infinity=False))
    if t == "boolean":
        return draw(st.booleans())
    if t == "string":
        return draw(st.one_of(st.text(max_size=40), st.sampled_from(["0" * 64, "f" * 64, "2026-01-01T00:00:00Z",
                                                                      "http://127.0.0.1:9/x", "pass", "fail"])))
    return draw(JUNK)


@st.composite
def requests(draw: st.DrawFn) -> dict:
    spec, keys, eid = STATE["spec"], STATE["keys"], STATE["eid"]
    method, path, op = draw(st.sampled_from(_operations(spec)))
    url = path
    for p in op.get("parameters", []):
        if p["in"] == "path":
            if p["name"] == "episode_id":
                v = draw(st.one_of(st.just(eid), st.just(eid), SEGMENT))
            else:
                v = draw(st.one_of(SEGMENT, st.integers(-5, 20000).map(str)))
            url = url.replace("{" + p["name"] + "}", quote(v, safe="/.%"))
    query = {}
    for p in op.get("parameters", []):
        if p["in"] == "query" and draw(st.booleans()):
            v = _from_schema(draw, spec, p.get("schema", {}))
            query[p["name"]] = v if isinstance(v, (str, int, float)) else str(v)
    headers = {}
    who = draw(st.sampled_from(list(keys) + ["none", "forged", "metrics"]))
    if who in keys:
        headers["Authorization"] = f"Bearer {keys[who]}"
    elif who == "forged":
        headers["X-API-Key"] = draw(st.sampled_from(["mgv_", "mgv_x_y", "mgv_" + "a" * 300, "Bearer", ""]))
    elif who == "metrics":
        headers["Authorization"] = "Bearer fuzz-metrics-token"
    if draw(st.booleans()):
        headers[draw(st.sampled_from(["X-Part-Sha256", "X-Sha256", "Content-Type"]))] = draw(
            st.sampled_from(["", "0" * 64, "zz", "application/json", "text/plain", "a" * 1000]))
    body: dict[str, Any] = {}
    rb = op.get("requestBody")
    if method == "PUT":
        body["content"] = draw(st.binary(max_size=2048))
    elif rb is not None or draw(st.integers(0, 5)) == 0:
        schema = rb["content"]["application/json"]["schema"] if rb else {}
        kind = draw(st.integers(0, 5))
        if kind == 0:
            body["content"] = draw(st.binary(max_size=300))
        else:
            body["json"] = _from_schema(draw, spec, schema)
    return {"method": method, "url": url, "params": query, "headers": headers, **body}


@settings(max_examples=EXAMPLES, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(req=st.data())
def test_no_request_to_any_operation_gets_a_5xx(api, req) -> None:
    r_ = req.draw(requests())
    client: TestClient = api["client"]
    try:
        r = client.request(r_["method"], r_["url"], params=r_["params"], headers=r_["headers"],
                           **{k: r_[k] for k in ("json", "content") if k in r_})
    except (UnicodeEncodeError, httpx.InvalidURL, httpx.LocalProtocolError):
        return  # a header or URL the HTTP client itself refuses to send
    CODES[r.status_code] = CODES.get(r.status_code, 0) + 1
    assert r.status_code < 500, (r_["method"], r_["url"], r_["params"], r_.get("json"), r_.get("content", b"")[:200], r.status_code, r.text[:300])
    if r.headers.get("content-type", "").startswith(("application/json", "text/")):
        text = r.text
        for bad in ("Traceback", 'File "', str(REPO_ROOT), tempfile.gettempdir() + "/megovista"):
            assert bad not in text, (r_["method"], r_["url"], bad, text[:500])


def test_regression_a_body_that_is_not_utf8_is_a_422_not_a_500(api) -> None:
    """Found by the fuzzer: FastAPI's validation handler echoed the body and crashed on 0x80."""
    h = {"X-API-Key": api["keys"]["upload"]}
    r = api["client"].post("/v1/episodes", content=b"\x80", headers=h)  # no Content-Type: read as bytes
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][0] == "body", r.text
    for body in (b"\x80", b"\xff\xfe{", b'{"name": "\xc3"}'):
        r = api["client"].post("/v1/episodes", content=body, headers={**h, "Content-Type": "application/json"})
        assert r.status_code in (400, 422), r.text


def test_zz_report_codes() -> None:
    print(f"\nAPI fuzz: {sum(CODES.values())} requests; status codes: {dict(sorted(CODES.items()))}")
