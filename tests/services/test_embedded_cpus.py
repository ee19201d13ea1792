"""Embedded serve within a CPU budget (issue 15): by default as many stage runs at once as the
budget has CPUs, each in a process of its own with its share of the threads; one run at a time
stays in the worker thread."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from megovista_core.errors import InputError
from services.api import create_app
from services.auth import create_api_key
from services.embedded import start_embedded
from services.models import StageRun
from services.settings import ServiceSettings
from services.storage import keys
from tests.services.conftest import embedded_settings
from tests.services.helpers import upload, wait_state


def test_the_stage_runs_follow_the_budget() -> None:
    assert ServiceSettings(cpus=4).embedded_stage_runs() == (4, 1)
    assert ServiceSettings(cpus=4, embedded_workers=2).embedded_stage_runs() == (2, 2)
    assert ServiceSettings(cpus=3, embedded_workers=2).embedded_stage_runs() == (2, 1)
    assert ServiceSettings(cpus=4, embedded_workers=1).embedded_stage_runs() == (1, None)
    assert ServiceSettings.from_env({"MEGOVISTA_CPUS": "2"}).embedded_stage_runs() == (2, 1)
    with pytest.raises(InputError) as e:
        ServiceSettings(cpus=-1)
    assert e.value.field == "cpus"


@pytest.mark.parametrize("workers, cpus_in_manifest", [(0, 1), (1, None)])
def test_each_stage_runs_with_its_share_of_the_budget(work_dir: Path, recording: Path, workers: int,
                                                      cpus_in_manifest: int | None) -> None:
    ctx, runtime = start_embedded(embedded_settings(work_dir, cpus=2, embedded_workers=workers))
    try:
        client = TestClient(create_app(ctx))
        key, _ = create_api_key(ctx.db, "proj", "upload,read")
        eid, r = upload(client, key, recording, parts=2)
        assert r.status_code == 202, r.text
        e = wait_state(client, key, eid, ("published", "failed", "qc_failed"), timeout_s=120)
        assert e["state"] == "published", e.get("last_error")
        with ctx.db.session() as s:
            prefixes = {run.stage: run.artifact_key for run in s.scalars(select(StageRun).where(StageRun.episode_id == eid))}
        manifests = {n: json.loads(ctx.store.get_bytes(keys.manifest_key(p))) for n, p in prefixes.items()}
        assert set(manifests) == {"ingest", "brightness", "imu", "motion", "qc"}
        assert {n: m["cpus"] for n, m in manifests.items()} == {n: cpus_in_manifest for n in manifests}
        assert all(m["cpu_time_s"] >= 0 and "started_at" in m for m in manifests.values())
    finally:
        runtime.stop()
        ctx.close()
