"""The service is the product: what ``megovista process`` makes, an upload makes too.

One short simulated episode with its stand-in detections and a nested parameter override goes
through ``megovista process``, through embedded serve (SQLite, folder store, in-process
workers) and through the fleet (real PostgreSQL, Redis, SeaweedFS and ``megovista worker``
processes), all on the core's registered stage graph: the label files are byte-identical. The
same episode uploaded without detections (the MediaPipe path) ends in a QC verdict, and hand
tracks of one and two frames go through every stage. A few minutes: marked slow.
"""

from __future__ import annotations

import io
import json
import uuid
import zipfile
from pathlib import Path
from typing import Iterator

import pytest
from fastapi.testclient import TestClient

from benchmarks.localfleet import LocalFleet
from megovista_core.cli import main
from megovista_core.sim.episode import SimConfig, simulate_episode
from services.api import create_app
from services.auth import create_api_key
from services.broker import CeleryDispatcher
from services.context import ServiceContext, build_context
from services.embedded import start_embedded
from services.settings import ServiceSettings
from tests.services.helpers import upload, wait_state

pytestmark = pytest.mark.slow  # (the server-backed tests are marked servers by tests/conftest.py)

EPISODE = SimConfig(seed=1, day=0, seconds=3.0, fps=30.0, width=256, height=256, bystanders=1, workers=1)
# A nested override that must reach the qc stage (its threshold shows in qc.json) on every path.
PARAMS = {"qc": {"gates": {"max_seed_sigma": 0.0123}}}
FINISHED = ("published", "qc_failed", "failed", "canceled")


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("identity_episode")
    simulate_episode(EPISODE, out)
    return out


@pytest.fixture(scope="module")
def cli_labels(episode: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "labels"
    code = main(["process", str(episode / "recording.mcap"), str(out), "--detections",
                 str(episode / "detections.jsonl"), "--params", json.dumps(PARAMS)])
    assert code == 0
    return out


def label_files(folder: Path) -> dict[str, bytes]:
    """Every label file but the manifest (it holds wall times and paths), by relative path."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != "manifest.json" and "work" not in p.relative_to(folder).parts}


def zip_files(data: bytes) -> dict[str, bytes]:
    z = zipfile.ZipFile(io.BytesIO(data))
    return {n: z.read(n) for n in sorted(z.namelist()) if not n.endswith("/") and n != "manifest.json"}


def published_labels(client: TestClient, ctx: ServiceContext, episode: Path, with_detections: bool = True
                     ) -> tuple[dict, dict[str, bytes] | None]:
    """Upload the episode (its detections, the nested params), wait; a QC fail is overridden by a
    reviewer so the labels can be compared. Returns (the finished episode, its label files)."""
    key, _ = create_api_key(ctx.db, "identity", "upload,read,review")
    h = {"Authorization": f"Bearer {key}"}
    inputs = {"detections": episode / "detections.jsonl"} if with_detections else None
    eid, r = upload(client, key, episode / "recording.mcap", parts=3, order=[3, 1, 2], inputs=inputs,
                    params=PARAMS, name=f"identity-{with_detections}")
    assert r.status_code == 202, r.text
    e = wait_state(client, key, eid, FINISHED, timeout_s=900)
    assert e["state"] in ("published", "qc_failed"), e.get("last_error")
    if not with_detections:
        return e, None
    if e["state"] == "qc_failed":
        r = client.post(f"/v1/episodes/{eid}/qc/override", json={"verdict": "pass", "reason": "identity test"},
                        headers=h)
        assert r.status_code == 200, r.text
    r = client.get(f"/v1/episodes/{eid}/labels", headers=h)
    assert r.status_code == 200, r.text
    return e, zip_files(r.content)


def test_the_override_reached_the_qc_stage(cli_labels: Path) -> None:
    gate = next(g for g in json.loads((cli_labels / "qc.json").read_text())["gates"] if g["name"] == "fitted_scale")
    assert "0.0123" in json.dumps(gate["detail"]) or gate["detail"]["routes"]["stereo_seed"]["conclusive"]
    manifest = json.loads((cli_labels / "manifest.json").read_text())
    assert manifest["stages"]["qc"]["params"]["gates"]["max_seed_sigma"] == 0.0123


def test_embedded_serve_gives_the_cli_labels_and_mediapipe_ends_in_a_verdict(
        episode: Path, cli_labels: Path, tmp_path: Path) -> None:
    settings = ServiceSettings.embedded(tmp_path / "embedded", embedded_workers=1, heartbeat_s=1.0,
                                        lease_ttl_s=600.0, reconcile_interval_s=5.0)
    ctx, runtime = start_embedded(settings)
    try:
        client = TestClient(create_app(ctx))
        e, files = published_labels(client, ctx, episode)
        assert e["inputs"]["detections"]["sha256"]
        assert files == label_files(cli_labels)
        # the MediaPipe path: no detections uploaded -> a QC verdict, never an internal error
        e, _ = published_labels(client, ctx, episode, with_detections=False)
        detect = next(s for s in e["stages"] if s["name"] == "detect")
        assert detect["summary"]["backend"] == "mediapipe" and e["qc"]["verdict"] in ("pass", "fail")
    finally:
        runtime.stop()
        ctx.close()


@pytest.fixture
def fleet(pg_url: str, redis_broker: tuple[str, str], s3_endpoint: str, tmp_path: Path
          ) -> Iterator[tuple[TestClient, ServiceContext]]:
    from benchmarks import devservers as dv

    broker, prefix = redis_broker
    bucket = f"megovista-identity-{uuid.uuid4().hex[:8]}"
    settings = ServiceSettings(
        database_url=pg_url, store_url=f"s3://{bucket}/svc", s3_endpoint_url=s3_endpoint,
        s3_access_key="megovista", s3_secret_key="megovista", broker_url=broker,
        redis_key_prefix=prefix + "identity:", heartbeat_s=1.0, lease_ttl_s=600.0, reconcile_interval_s=5.0,
        visibility_timeout_s=3600, work_dir=tmp_path / "api")  # graph None: the core's registry
    ctx = build_context(settings, CeleryDispatcher.for_settings, create_bucket=True)
    local = LocalFleet(settings.with_(work_dir=tmp_path / "workers"), tmp_path / "logs")
    try:
        local.wait_ready(local.start_beat(), marker="beat: Starting")
        local.wait_ready(local.start_worker("identity"), timeout_s=120)
        yield TestClient(create_app(ctx)), ctx
    finally:
        local.stop_all()
        ctx.close()
        dv.delete_bucket(s3_endpoint, bucket)


def test_the_fleet_gives_the_cli_labels(fleet, episode: Path, cli_labels: Path) -> None:
    client, ctx = fleet
    e, files = published_labels(client, ctx, episode)
    assert [s["status"] for s in e["stages"]] == ["succeeded"] * len(ctx.plan.stages)
    assert files == label_files(cli_labels)


def test_hand_tracks_of_one_and_two_frames_go_through_every_stage(episode: Path, cli_labels: Path,
                                                                   tmp_path: Path) -> None:
    """The right hand seen in one frame only, the left in two: no stage may crash on it."""
    lines = [json.loads(x) for x in (episode / "detections.jsonl").read_text().splitlines()]
    seen = {"left": 0, "right": 0}
    keep = {"left": 2, "right": 1}
    for fr in lines:
        hands = []
        for h in fr["hands"]:
            side = h["handedness"]
            if seen[side] < keep[side] and fr is not lines[0]:
                hands.append(h)
                seen[side] += 1
        fr["hands"] = hands
    short = tmp_path / "short.jsonl"
    short.write_text("".join(json.dumps(fr) + "\n" for fr in lines))
    out = tmp_path / "labels"
    assert main(["process", str(episode / "recording.mcap"), str(out), "--detections", str(short)]) == 0
    qc = json.loads((out / "qc.json").read_text())
    assert qc["verdict"] in ("pass", "fail") and (out / "hands_mano.npz").is_file()
