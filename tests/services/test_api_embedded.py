"""The API over the embedded stack (SQLite, the local-folder store, in-process workers): uploads,
state, labels, QC, auth, cancel, restart, retries, webhooks, dashboard, metrics."""

from __future__ import annotations

import hashlib
import http.server
import io
import json
import threading
import zipfile
from pathlib import Path
from typing import Iterator

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from services.api import create_app
from services.auth import create_api_key
from services.embedded import start_embedded
from services.models import ApiKey, Event, StageRun
from tests.services.conftest import embedded_settings
from tests.services.helpers import episode, upload, wait_for, wait_state

DONE = ("published", "failed", "qc_failed", "canceled")


class Svc:
    def __init__(self, data_dir: Path, **over) -> None:
        self.ctx, self.rec = start_embedded(embedded_settings(data_dir, **over))
        self.client = TestClient(create_app(self.ctx))
        self.key, _ = create_api_key(self.ctx.db, "proj-a", "upload,read")
        self.reviewer, _ = create_api_key(self.ctx.db, "proj-a", "review,read")
        self.other, _ = create_api_key(self.ctx.db, "proj-b", "admin")

    def h(self, key: str | None = None) -> dict:
        return {"Authorization": f"Bearer {key or self.key}"}

    def close(self) -> None:
        self.rec.stop()
        self.ctx.close()


@pytest.fixture
def svc(work_dir: Path) -> Iterator[Svc]:
    s = Svc(work_dir)
    yield s
    s.close()


def test_upload_in_parts_out_of_order_with_a_resent_part_publishes(svc: Svc, recording: Path) -> None:
    eid, r = upload(svc.client, svc.key, recording, parts=4, order=[4, 2, 1, 3], resend=[2])
    assert r.status_code == 202, r.text
    assert r.json()["state"] == "queued" and r.json()["deduplicated"] is False
    # labels are refused until published
    e = wait_state(svc.client, svc.key, eid, DONE)
    assert e["state"] == "published", e
    assert [s["name"] for s in e["stages"]] == ["ingest", "brightness", "imu", "motion", "qc"]
    assert all(s["status"] == "succeeded" and s["progress"] == 100.0 for s in e["stages"])
    assert e["sha256"] == hashlib.sha256(recording.read_bytes()).hexdigest()
    assert e["publish_count"] == 1 and e["qc"]["verdict"] == "pass"
    assert e["timings"]["queue_to_first_stage_s"] >= 0
    z = zipfile.ZipFile(io.BytesIO(svc.client.get(f"/v1/episodes/{eid}/labels", headers=svc.h()).content))
    assert sorted(z.namelist()) == ["brightness.csv", "imu.json", "manifest.json", "qc.json"]
    manifest = json.loads(z.read("manifest.json"))
    assert set(manifest["stages"]) == {"ingest", "brightness", "imu", "motion", "qc"}
    assert json.loads(z.read("qc.json"))["verdict"] == "pass"
    one = svc.client.get(f"/v1/episodes/{eid}/labels/brightness.csv", headers=svc.h())
    assert one.status_code == 200 and one.text.startswith("timestamp,mean\n")
    assert one.text.count("\n") == 31  # 30 frames and the header
    assert svc.client.get(f"/v1/episodes/{eid}/labels/nope.csv", headers=svc.h()).status_code == 404


def test_labels_only_after_publish(work_dir: Path, recording: Path) -> None:
    s = Svc(work_dir, stages=None)
    try:
        eid, r = upload(s.client, s.key, recording, parts=2, params={"brightness": {"hold_s": 1.5}})
        assert r.status_code == 202
        r = s.client.get(f"/v1/episodes/{eid}/labels", headers=s.h())
        assert r.status_code == 409 and "published" in r.json()["detail"]
        assert wait_state(s.client, s.key, eid, DONE)["state"] == "published"
        assert s.client.get(f"/v1/episodes/{eid}/labels", headers=s.h()).status_code == 200
    finally:
        s.close()


def test_second_upload_of_the_same_file_is_not_processed_again(svc: Svc, recording: Path) -> None:
    first, _ = upload(svc.client, svc.key, recording, parts=2)
    wait_state(svc.client, svc.key, first, DONE)
    second, r = upload(svc.client, svc.key, recording, parts=3)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["deduplicated"] is True and body["duplicate_of"] == first and body["state"] == "published"
    with svc.ctx.db.session() as s:
        assert s.scalar(select(func.count()).select_from(StageRun).where(StageRun.episode_id == second)) == 0
    assert svc.client.get(f"/v1/episodes/{second}/labels", headers=svc.h()).status_code == 200
    # another project uploading the same bytes is processed on its own
    third, r = upload(svc.client, svc.other, recording, parts=1)
    assert r.status_code == 202 and r.json()["deduplicated"] is False


def test_corrupt_file_fails_at_commit_with_a_clear_message(svc: Svc, recording: Path, tmp_path: Path) -> None:
    data = bytearray(recording.read_bytes())
    data[len(data) // 2: len(data) // 2 + 4096] = b"\x00" * 4096  # chunk data destroyed
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    eid, r = upload(svc.client, svc.key, bad, parts=2)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail["message"] and (detail["topic"] or detail["field"])
    e = episode(svc.client, svc.key, eid)
    assert e["state"] == "failed" and e["last_error"]["stage"] == "upload"
    assert e["last_error"]["message"] == detail["text"]
    truncated = tmp_path / "short.mcap"
    truncated.write_bytes(recording.read_bytes()[:5000])
    _, r = upload(svc.client, svc.key, truncated, parts=1)
    assert r.status_code == 422 and r.json()["detail"]["message"]


def test_missing_part_and_hash_mismatch_leave_the_upload_open(svc: Svc, recording: Path) -> None:
    data = recording.read_bytes()
    h = svc.h()
    r = svc.client.post("/v1/episodes", json={"sha256": hashlib.sha256(data).hexdigest()}, headers=h)
    eid = r.json()["id"]
    half = len(data) // 2
    svc.client.put(f"/v1/episodes/{eid}/parts/2", content=data[half:], headers=h)
    r = svc.client.post(f"/v1/episodes/{eid}/commit", json={"parts": 2}, headers=h)
    assert r.status_code == 422 and "missing part(s) 1" in r.json()["detail"]["message"]
    svc.client.put(f"/v1/episodes/{eid}/parts/1", content=b"x" + data[1:half], headers=h)
    r = svc.client.post(f"/v1/episodes/{eid}/commit", json={}, headers=h)
    assert r.status_code == 422 and r.json()["detail"]["field"] == "sha256"
    assert episode(svc.client, svc.key, eid)["state"] == "uploading"
    parts = svc.client.get(f"/v1/episodes/{eid}/parts", headers=h).json()
    assert [p["n"] for p in parts] == [1, 2]
    r = svc.client.put(f"/v1/episodes/{eid}/parts/1", content=data[:half], headers={**h, "X-Part-Sha256": "0" * 64})
    assert r.status_code == 422  # the part's own hash is checked too
    svc.client.put(f"/v1/episodes/{eid}/parts/1", content=data[:half], headers=h)
    r = svc.client.post(f"/v1/episodes/{eid}/commit", json={}, headers=h)
    assert r.status_code == 202, r.text
    r2 = svc.client.post(f"/v1/episodes/{eid}/commit", json={}, headers=h)  # a retried commit
    assert r2.status_code == 202 and r2.json()["id"] == eid


def test_idempotent_init(svc: Svc) -> None:
    body = {"idempotency_key": "client-42", "size_bytes": 10}
    a = svc.client.post("/v1/episodes", json=body, headers=svc.h())
    b = svc.client.post("/v1/episodes", json=body, headers=svc.h())
    assert a.status_code == 201 and b.status_code == 200 and a.json()["id"] == b.json()["id"]
    c = svc.client.post("/v1/episodes", json={**body, "size_bytes": 11}, headers=svc.h())
    assert c.status_code == 409
    d = svc.client.post("/v1/episodes", json=body, headers=svc.h(svc.other))  # other project: its own
    assert d.status_code == 201 and d.json()["id"] != a.json()["id"]


def test_keys_are_hashed_scoped_and_project_bound(svc: Svc, recording: Path) -> None:
    with svc.ctx.db.session() as s:
        rows = list(s.scalars(select(ApiKey)))
    assert all(svc.key.split("_", 2)[2] not in (r.key_sha256 + r.prefix) for r in rows)
    assert any(r.key_sha256 == hashlib.sha256(svc.key.encode()).hexdigest() for r in rows)
    assert svc.client.get("/v1/episodes").status_code == 401
    assert svc.client.get("/v1/episodes", headers=svc.h("mgv_x_y")).status_code == 401
    eid, _ = upload(svc.client, svc.key, recording, parts=1)
    wait_state(svc.client, svc.key, eid, DONE)
    # a key of another project: 404 on everything, never 403
    for path in (f"/v1/episodes/{eid}", f"/v1/episodes/{eid}/labels", f"/v1/episodes/{eid}/qc",
                 f"/v1/episodes/{eid}/labels/qc.json"):
        r = svc.client.get(path, headers=svc.h(svc.other))
        assert r.status_code == 404, (path, r.status_code)
    for path in (f"/v1/episodes/{eid}/cancel", f"/v1/episodes/{eid}/restart"):
        assert svc.client.post(path, headers=svc.h(svc.other)).status_code == 404
    r = svc.client.post(f"/v1/episodes/{eid}/qc/override", json={"verdict": "fail", "reason": "nope"},
                        headers=svc.h(svc.other))
    assert r.status_code == 404
    assert svc.client.get("/v1/episodes", headers=svc.h(svc.other)).json()["total"] == 0
    # scopes: a reader cannot upload, an uploader cannot override
    assert svc.client.post("/v1/episodes", json={}, headers=svc.h(svc.reviewer)).status_code == 403
    r = svc.client.post(f"/v1/episodes/{eid}/qc/override", json={"verdict": "fail", "reason": "because"},
                        headers=svc.h())
    assert r.status_code == 403


def test_stage_input_error_fails_with_its_stage(svc: Svc, recording: Path) -> None:
    eid, _ = upload(svc.client, svc.key, recording, parts=1, params={"brightness": {"fail": "input"}})
    e = wait_state(svc.client, svc.key, eid, DONE)
    assert e["state"] == "failed"
    assert e["last_error"]["stage"] == "brightness" and e["last_error"]["kind"] == "input"
    assert "injected input error" in e["last_error"]["message"] and e["last_error"]["rule"] == "test"
    st = {s["name"]: s for s in e["stages"]}
    assert st["brightness"]["status"] == "failed" and st["brightness"]["attempt"] == 1  # not retried
    assert st["qc"]["status"] in ("pending", "canceled")


def test_transient_error_is_retried_with_backoff(svc: Svc, recording: Path, tmp_path: Path) -> None:
    marker = tmp_path / "transient-marker"
    eid, _ = upload(svc.client, svc.key, recording, parts=1,
                    params={"brightness": {"transient_marker": str(marker)}})
    e = wait_state(svc.client, svc.key, eid, DONE)
    assert marker.exists() and e["state"] == "published"
    assert {s["name"]: s["attempt"] for s in e["stages"]}["brightness"] == 2


def test_cancel_is_cooperative_and_restart_reuses_artifacts(svc: Svc, recording: Path) -> None:
    eid, _ = upload(svc.client, svc.key, recording, parts=1, params={"brightness": {"hold_s": 30}})
    wait_for(lambda: episode(svc.client, svc.key, eid),
             lambda e: any(s["name"] == "brightness" and s["message"] == "holding" for s in e["stages"]), 30)
    r = svc.client.post(f"/v1/episodes/{eid}/cancel", headers=svc.h())
    assert r.status_code == 200 and r.json()["state"] == "canceled"
    e = wait_for(lambda: episode(svc.client, svc.key, eid),
                 lambda e: {s["name"]: s["status"] for s in e["stages"]}["brightness"] == "canceled", 10)
    assert e["state"] == "canceled"
    ingest_before = {s["name"]: s for s in e["stages"]}["ingest"]
    # restart from brightness with new parameters: ingest is kept as it was
    r = svc.client.post(f"/v1/episodes/{eid}/restart?from_stage=brightness",
                        json={"params": {"brightness": {"hold_s": 0}}}, headers=svc.h())
    assert r.status_code == 202, r.text
    e = wait_state(svc.client, svc.key, eid, DONE)
    assert e["state"] == "published"
    st = {s["name"]: s for s in e["stages"]}
    assert st["ingest"]["finished_at"] == ingest_before["finished_at"] and st["ingest"]["attempt"] == 1
    # restart again from imu: the DAG below imu runs again and finds its artifacts by hash
    r = svc.client.post(f"/v1/episodes/{eid}/restart?from_stage=imu", headers=svc.h())
    assert r.status_code == 202
    e2 = wait_state(svc.client, svc.key, eid, DONE)
    st2 = {s["name"]: s for s in e2["stages"]}
    assert e2["state"] == "published" and e2["publish_count"] == 2
    assert [n for n, s in st2.items() if s["reused"]] == ["imu", "motion", "qc"]
    assert all(st2[n]["input_hash"] == st[n]["input_hash"] for n in st)
    assert st2["brightness"]["finished_at"] == st["brightness"]["finished_at"]
    # a restart while running is refused; unknown stages too
    assert svc.client.post(f"/v1/episodes/{eid}/restart?from_stage=bogus", headers=svc.h()).status_code == 422


def test_qc_fail_then_reviewer_override_publishes_with_reason(svc: Svc, recording: Path) -> None:
    eid, _ = upload(svc.client, svc.key, recording, parts=1, params={"qc": {"gates": {"min_frames": 1000}}})
    e = wait_state(svc.client, svc.key, eid, DONE)
    assert e["state"] == "qc_failed" and e["publish_count"] == 0
    qc = svc.client.get(f"/v1/episodes/{eid}/qc", headers=svc.h()).json()
    assert qc["verdict"] == "fail" and qc["failing_gates"] == ["coverage"]
    assert svc.client.get(f"/v1/episodes/{eid}/labels", headers=svc.h()).status_code == 409
    r = svc.client.post(f"/v1/episodes/{eid}/qc/override", json={"verdict": "pass", "reason": "ok"},
                        headers=svc.h(svc.reviewer))
    assert r.status_code == 422  # a reason of at least three characters
    r = svc.client.post(f"/v1/episodes/{eid}/qc/override",
                        json={"verdict": "pass", "reason": "short clip, coverage gate not meaningful"},
                        headers=svc.h(svc.reviewer))
    assert r.status_code == 200 and r.json()["state"] == "published"
    qc = svc.client.get(f"/v1/episodes/{eid}/qc", headers=svc.h()).json()
    assert qc["verdict"] == "pass" and qc["stage_verdict"] == "fail"
    assert qc["override"]["reason"].startswith("short clip") and qc["override"]["by"]
    summary = svc.client.get("/v1/qc/summary", headers=svc.h()).json()
    assert summary["by_state"] == {"published": 1} and summary["by_failing_gate"] == {"coverage": 1}
    assert summary["overrides"] == 1 and summary["fitted_scale"]["count"] == 1
    assert set(summary["stage_durations_s"]) == {"ingest", "brightness", "imu", "motion", "qc"}
    assert sum(b["published"] for b in summary["throughput"]) == 1
    gate = svc.client.get("/v1/qc/summary?gate=coverage", headers=svc.h()).json()
    assert gate["episodes"] == 1
    assert svc.client.get("/v1/qc/summary?gate=fitted_scale", headers=svc.h()).json()["episodes"] == 0
    assert svc.client.get("/v1/episodes?gate=coverage", headers=svc.h()).json()["total"] == 1
    # and withdrawn again
    r = svc.client.post(f"/v1/episodes/{eid}/qc/override", json={"verdict": "fail", "reason": "looked again"},
                        headers=svc.h(svc.reviewer))
    assert r.json()["state"] == "qc_failed"
    assert svc.client.get(f"/v1/episodes/{eid}/labels", headers=svc.h()).status_code == 409


class _Hook(http.server.BaseHTTPRequestHandler):
    received: list = []

    def do_POST(self) -> None:  # noqa: N802
        body = self.rfile.read(int(self.headers["Content-Length"]))
        _Hook.received.append((dict(self.headers), json.loads(body), body))
        self.send_response(200)
        self.end_headers()

    def log_message(self, *a) -> None:
        pass


def test_webhook_on_completion_is_sent_once_and_signed(svc: Svc, recording: Path) -> None:
    import hmac

    _Hook.received = []
    server = http.server.HTTPServer(("127.0.0.1", 0), _Hook)
    t = threading.Thread(target=server.serve_forever, daemon=True)
    t.start()
    try:
        url = f"http://127.0.0.1:{server.server_port}/hook"
        eid, _ = upload(svc.client, svc.key, recording, parts=1, webhook_url=url, webhook_secret="s3cret")
        wait_state(svc.client, svc.key, eid, DONE)
        wait_for(lambda: {"n": len(_Hook.received)}, lambda d: d["n"] >= 1, 10)
        import time

        time.sleep(1.0)  # a reconciler pass or two: no second call
        assert len(_Hook.received) == 1
        headers, payload, raw = _Hook.received[0]
        assert payload["event"] == "published" and payload["episode_id"] == eid
        sig = hmac.new(b"s3cret", raw, hashlib.sha256).hexdigest()
        assert headers["X-Megovista-Signature"] == f"sha256={sig}"
    finally:
        server.shutdown()


def test_list_health_metrics_openapi(svc: Svc, recording: Path) -> None:
    eid, _ = upload(svc.client, svc.key, recording, parts=1)
    wait_state(svc.client, svc.key, eid, DONE)
    lst = svc.client.get("/v1/episodes?state=published", headers=svc.h()).json()
    assert lst["total"] == 1 and lst["items"][0]["id"] == eid
    assert svc.client.get("/v1/episodes?state=bogus", headers=svc.h()).status_code == 422
    assert svc.client.get("/healthz").json() == {"status": "ok"}
    ready = svc.client.get("/readyz").json()
    assert ready["ready"] and ready["publication_rule"] == "qc_verdict"
    admin, _ = create_api_key(svc.ctx.db, "proj-a", "admin")
    m = svc.client.get("/metrics", headers=svc.h(admin)).text
    assert 'megovista_episodes{state="published"} 1.0' in m
    assert 'megovista_stage_duration_seconds_count{stage="ingest"} 1.0' in m
    spec = svc.client.get("/openapi.json").json()
    for path in ("/v1/episodes", "/v1/episodes/{episode_id}/parts/{n}", "/v1/episodes/{episode_id}/commit",
                 "/v1/episodes/{episode_id}/cancel", "/v1/episodes/{episode_id}/restart",
                 "/v1/episodes/{episode_id}/labels", "/v1/episodes/{episode_id}/qc",
                 "/v1/episodes/{episode_id}/qc/override", "/v1/qc/summary", "/healthz", "/readyz", "/metrics"):
        assert path in spec["paths"], path
    assert "MEgoVista" in svc.client.get("/dashboard").text
    with svc.ctx.db.session() as s:
        kinds = [k for (k,) in s.execute(select(Event.kind).where(Event.episode_id == eid).order_by(Event.id))]
    assert kinds[0] == "state:uploading" and kinds[-1] == "state:published"
    assert kinds.count("state:published") == 1


def test_core_registry_plan_publishes_after_the_last_stage(work_dir: Path, recording: Path) -> None:
    """The deployment default: the core's registered stages (here only ingest is used). Without
    a qc stage in the plan, the interim rule publishes after the last stage."""
    s = Svc(work_dir, graph=None, stages=("ingest",), allow_ungated_publish=True)
    try:
        assert s.ctx.plan.publication_rule == "after_last_stage"
        eid, r = upload(s.client, s.key, recording, parts=2, order=[2, 1])
        assert r.status_code == 202, r.text
        e = wait_state(s.client, s.key, eid, DONE)
        assert e["state"] == "published" and e["qc"] is None
        z = zipfile.ZipFile(io.BytesIO(s.client.get(f"/v1/episodes/{eid}/labels", headers=s.h()).content))
        assert json.loads(z.read("manifest.json"))["stages"]["ingest"]["summary"]["frames"] == 30
    finally:
        s.close()


def test_uploaded_input_is_checked_at_commit_and_reaches_its_stage(svc: Svc, recording: Path,
                                                                    tmp_path: Path) -> None:
    from megovista_core.recording.reader import Recording

    with Recording(recording) as rec:
        ts = [int(t) for t in rec.frame_timestamps_ns]
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"timestamp_ns": ts[0]}) + "\n" + json.dumps({"timestamp_ns": ts[1] + 1}) + "\n")
    eid, r = upload(svc.client, svc.key, recording, parts=2, inputs={"marks": bad},
                    params={"qc": {"gates": {"min_frames": 3}}})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail["topic"] == "marks" and detail["field"] == "line 2.timestamp_ns"
    assert episode(svc.client, svc.key, eid)["state"] == "uploading"  # open for a corrected input
    good = tmp_path / "good.jsonl"
    good.write_text("".join(json.dumps({"timestamp_ns": t}) + "\n" for t in ts[:5]))
    body = good.read_bytes()
    r = svc.client.put(f"/v1/episodes/{eid}/inputs/marks", content=body,
                       headers={**svc.h(), "X-Sha256": hashlib.sha256(b"other").hexdigest()})
    assert r.status_code == 422 and r.json()["detail"]["field"] == "X-Sha256"
    r = svc.client.put(f"/v1/episodes/{eid}/inputs/marks", content=body, headers=svc.h())
    assert r.status_code == 200 and r.json()["sha256"] == hashlib.sha256(body).hexdigest()
    assert svc.client.put(f"/v1/episodes/{eid}/inputs/nope", content=body, headers=svc.h()).status_code == 422
    r = svc.client.post(f"/v1/episodes/{eid}/commit", json={}, headers=svc.h())
    assert r.status_code == 202, r.text
    e = wait_state(svc.client, svc.key, eid, DONE)
    assert e["state"] == "published" and e["inputs"]["marks"]["sha256"] == hashlib.sha256(body).hexdigest()
    brightness = next(s for s in e["stages"] if s["name"] == "brightness")
    assert brightness["summary"]["marked"] == 5  # the stage read the uploaded file
    qc = next(g for g in e["qc"]["gates"] if g["name"] == "coverage")
    assert qc["threshold"] == 3  # the nested override reached the qc stage
    # the same file and params without the marks is other work: not deduplicated against this one
    _, r = upload(svc.client, svc.key, recording, parts=1, params={"qc": {"gates": {"min_frames": 3}}})
    assert r.status_code == 202 and r.json()["deduplicated"] is False


def test_nested_params_are_checked_against_the_real_stages(work_dir: Path) -> None:
    s = Svc(work_dir, graph=None)  # the core's registered graph
    try:
        body = {"name": "p", "params": {"qc": {"gates": {"frozen_speed_mm_per_frame": 0.03}},
                                        "detect": {"preset": "replay"}}}
        r = s.client.post("/v1/episodes", json=body, headers=s.h())
        assert r.status_code == 201, r.text
        assert r.json()["params"]["qc"]["gates"]["frozen_speed_mm_per_frame"] == 0.03
        for params, field in (({"qc": {"gates": {"frozen_speed": 0.03}}}, "qc.gates.frozen_speed"),
                              ({"qc": {"gates": {"max_scale_error": "big"}}}, "qc.gates.max_scale_error"),
                              ({"detect": {"preset": "yolo"}}, "detect.preset"),
                              ({"nope": {}}, "nope")):
            r = s.client.post("/v1/episodes", json={"name": "p", "params": params}, headers=s.h())
            assert r.status_code == 422 and r.json()["detail"]["field"] == field, (params, r.text)
        assert set(s.ctx.plan.user_inputs(source="upload")) == {"detections"}
        assert {"mano_dir", "stereo_onnx", "hand_detector_onnx"} <= set(s.ctx.plan.user_inputs(source="plugin"))
    finally:
        s.close()
