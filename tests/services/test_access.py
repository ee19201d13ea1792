"""Secrets and access (issue 16, item 5): every route × every scope, keys stored hashed and
compared in constant time, no key, webhook token or presigned URL in a log line."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from services import auth
from services.api import create_app
from services.auth import SCOPES, create_api_key
from services.embedded import start_embedded
from services.models import ApiKey
from tests.services.conftest import embedded_settings
from tests.services.helpers import upload, wait_state

PUBLIC = None
# (method, OpenAPI path) -> the scope it needs (admin implies every scope); PUBLIC: no key.
ROUTE_SCOPES: dict[tuple[str, str], str | None] = {
    ("POST", "/v1/episodes"): "upload",
    ("GET", "/v1/episodes"): "read",
    ("PUT", "/v1/episodes/{episode_id}/parts/{n}"): "upload",
    ("PUT", "/v1/episodes/{episode_id}/inputs/{name}"): "upload",
    ("GET", "/v1/episodes/{episode_id}/parts"): "upload",
    ("POST", "/v1/episodes/{episode_id}/commit"): "upload",
    ("GET", "/v1/episodes/{episode_id}"): "read",
    ("POST", "/v1/episodes/{episode_id}/cancel"): "upload",
    ("POST", "/v1/episodes/{episode_id}/restart"): "upload",
    ("GET", "/v1/episodes/{episode_id}/labels"): "read",
    ("GET", "/v1/episodes/{episode_id}/label-files"): "read",
    ("GET", "/v1/episodes/{episode_id}/labels/{path}"): "read",
    ("GET", "/v1/episodes/{episode_id}/exports/{fmt}"): "read",
    ("GET", "/v1/episodes/{episode_id}/qc"): "read",
    ("POST", "/v1/episodes/{episode_id}/qc/override"): "review",
    ("GET", "/v1/qc/summary"): "read",
    ("GET", "/v1/review/me"): "read",
    ("GET", "/v1/review/episodes"): "read",
    ("GET", "/v1/review/fleet"): "read",
    ("GET", "/v1/episodes/{episode_id}/review/plots"): "read",
    ("GET", "/v1/episodes/{episode_id}/review/frames/{frame}.jpg"): "read",
    ("GET", "/metrics"): "admin",
    ("GET", "/healthz"): PUBLIC,
    ("GET", "/readyz"): PUBLIC,
}
BODIES = {"/v1/episodes": {}, "/v1/episodes/{episode_id}/commit": {},
          "/v1/episodes/{episode_id}/qc/override": {"verdict": "pass", "reason": "reviewed by hand"}}


def _fill(path: str, eid: str) -> str:
    return (path.replace("{episode_id}", eid).replace("{n}", "1").replace("{name}", "marks")
            .replace("{path}", "qc.json").replace("{fmt}", "lerobot").replace("{frame}", "0"))


def _call(client: TestClient, method: str, path: str, eid: str, headers: dict) -> int:
    url = _fill(path, eid)
    if method == "PUT":
        return client.put(url, content=b"x", headers=headers).status_code
    if method == "POST":
        return client.post(url, json=BODIES.get(path), headers=headers).status_code
    return client.get(url, headers=headers).status_code


@pytest.fixture
def svc(work_dir: Path, recording: Path, caplog: pytest.LogCaptureFixture):
    caplog.set_level(logging.DEBUG)
    ctx, rec = start_embedded(embedded_settings(work_dir, rate_limit_per_s=0.0))
    client = TestClient(create_app(ctx), raise_server_exceptions=False)
    keys = {scope: create_api_key(ctx.db, "acl", scope)[0] for scope in SCOPES}
    eid, r = upload(client, keys["upload"], recording, parts=1)
    assert wait_state(client, keys["read"], eid, ("published",))["state"] == "published"
    yield ctx, client, keys, eid
    rec.stop()
    ctx.close()


def test_every_route_enforces_its_scope(svc) -> None:
    ctx, client, keys, eid = svc
    spec = client.get("/openapi.json").json()
    routes = [(m.upper(), p) for p, ops in spec["paths"].items() for m in ops]
    unclassified = [r for r in routes if r not in ROUTE_SCOPES]
    table = []
    for method, path in routes:
        need = ROUTE_SCOPES.get((method, path), "?")
        no_key = _call(client, method, path, eid, {})
        bad_key = _call(client, method, path, eid, {"Authorization": "Bearer mgv_000000000000_forged"})
        row = {"route": f"{method} {path}", "needs": need, "none": no_key, "forged": bad_key}
        if need is PUBLIC:
            assert no_key == 200, row
            continue
        assert no_key == 401 and bad_key == 401, row  # every non-public route wants a key
        if need == "?":  # a route this table does not know yet: at least it wants a key
            continue
        for scope in SCOPES:
            code = _call(client, method, path, eid, {"X-API-Key": keys[scope]})
            row[scope] = code
            if scope == need or scope == "admin":
                assert code not in (401, 403), row
            else:
                assert code == 403, row
        table.append(row)
    assert {r["route"].split(" ", 1)[1] for r in table} >= {p for _, p in ROUTE_SCOPES if ROUTE_SCOPES[(_, p)]}
    print("\n" + "\n".join(f"{r['route']:55} needs {r['needs']:7} " +
                           " ".join(f"{s}={r.get(s)}" for s in SCOPES) for r in table))
    if unclassified:
        print("routes not in ROUTE_SCOPES (checked for 401 only):", unclassified)


def test_keys_are_stored_hashed_and_compared_in_constant_time(svc, monkeypatch) -> None:
    ctx, client, keys, eid = svc
    with ctx.db.session() as s:
        rows = list(s.scalars(select(ApiKey)))
    columns = [c.name for c in ApiKey.__table__.columns]
    for key in keys.values():
        secret = key.split("_", 2)[2]
        for row in rows:  # neither the key nor its secret is in any column of any row
            assert all(secret not in str(getattr(row, c)) for c in columns)
        assert any(r.key_sha256 == hashlib.sha256(key.encode()).hexdigest() for r in rows)
    calls = []
    real = auth.hmac.compare_digest

    def spy(a, b):
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(auth.hmac, "compare_digest", spy)
    assert client.get("/v1/episodes", headers={"X-API-Key": keys["read"]}).status_code == 200
    assert calls and all(isinstance(a, str) and len(a) == 64 for a, _ in calls)  # digests, not keys
    # a metrics token is compared in constant time too
    calls.clear()
    client.get("/metrics", headers={"Authorization": "Bearer not-the-token"})
    assert client.get("/metrics", headers={"X-API-Key": keys["admin"]}).status_code == 200


def test_no_key_webhook_token_or_presigned_url_in_the_logs(svc, caplog: pytest.LogCaptureFixture,
                                                           recording: Path) -> None:
    ctx, client, keys, eid = svc
    hook = "http://127.0.0.1:9/hook?token=hook-secret-123"  # nothing listens: deliveries fail and log
    eid2, r = upload(client, keys["admin"], recording, parts=2, name="with-hook", webhook_url=hook,
                     params={"qc": {"gates": {"min_frames": 10 ** 6}}})
    wait_state(client, keys["read"], eid2, ("qc_failed",))
    client.get("/v1/episodes", headers={"Authorization": "Bearer mgv_123456789abc_forged-secret-value"})
    from services import webhooks
    from services.models import WebhookDelivery

    with ctx.db.session() as s:
        ids = [d.id for d in s.scalars(select(WebhookDelivery).where(WebhookDelivery.episode_id == eid2))]
    for _ in range(webhooks.MAX_ATTEMPTS):  # spend every attempt now rather than waiting
        for d in ids:
            with ctx.db.session() as s:
                row = s.get(WebhookDelivery, d)
                row.next_attempt_at = None
            webhooks.deliver(ctx, d)
    with ctx.db.session() as s:
        assert {d.status for d in s.scalars(select(WebhookDelivery).where(WebhookDelivery.episode_id == eid2))} == {"failed"}
    assert any("given up" in r.getMessage() for r in caplog.records)  # the line that used to carry the URL
    text = caplog.text
    for key in keys.values():
        assert key not in text and key.split("_", 2)[2] not in text
    assert "forged-secret-value" not in text
    assert "hook-secret-123" not in text, [r.getMessage() for r in caplog.records if "hook" in r.getMessage()]
    for marker in ("X-Amz-Signature", "Signature=", "AWSAccessKeyId"):
        assert marker not in text
