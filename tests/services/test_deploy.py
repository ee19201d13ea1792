"""The deployment files describe the fleet the code expects: a worker per stage queue, the
migrate job, beat, the servers; and they name settings that exist."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

import yaml

from megovista_core.plan import make_plan
from services.dispatch import CONTROL_QUEUE
from services.settings import ServiceSettings

ROOT = Path(__file__).resolve().parents[2]
STAGES = make_plan().stages  # the registered graph, in its order
QUEUES = list(STAGES) + [CONTROL_QUEUE]
SETTINGS = {f"MEGOVISTA_{f.name.upper()}" for f in fields(ServiceSettings)} | {"MEGOVISTA_MIGRATIONS_DIR"}


def _env_names(text: str) -> set[str]:
    return set(re.findall(r"\b(MEGOVISTA_[A-Z0-9_]+)", text))


def test_compose_has_the_whole_stack() -> None:
    text = (ROOT / "docker-compose.yml").read_text()
    svc = yaml.safe_load(text)["services"]
    for s in ("api", "beat", "redis", "postgres", "minio", "migrate"):
        assert s in svc
    workers = {s["command"][2] for n, s in svc.items() if n.startswith("worker-")}
    assert workers == set(QUEUES)
    assert svc["migrate"]["command"] == ["db", "upgrade"]
    assert _env_names(text) <= SETTINGS


def test_kubernetes_manifests() -> None:
    docs = [d for f in sorted((ROOT / "deploy" / "k8s").glob("*.yaml"))
            for d in yaml.safe_load_all(f.read_text()) if d]
    kinds = [(d["kind"], d["metadata"]["name"]) for d in docs if "metadata" in d]
    assert ("Deployment", "megovista-api") in kinds and ("Service", "megovista-api") in kinds
    assert ("Job", "megovista-migrate") in kinds and ("Deployment", "megovista-beat") in kinds
    workers = {d["metadata"]["labels"]["queue"]: d for d in docs
               if d["kind"] == "Deployment" and d["metadata"]["labels"].get("role") == "worker"}
    assert set(workers) == set(QUEUES)
    for q, d in workers.items():
        c = d["spec"]["template"]["spec"]["containers"][0]
        assert c["args"][:3] == ["worker", "-Q", q]
        assert {"cpu", "memory"} <= set(c["resources"]["requests"])
    scaled = {d["spec"]["scaleTargetRef"]["name"]: d for d in docs if d["kind"] == "ScaledObject"}
    assert set(scaled) == {f"megovista-worker-{q}" for q in STAGES}
    for name, d in scaled.items():
        assert d["spec"]["triggers"][0]["metadata"]["listName"] == "megovista:" + name.rsplit("-", 1)[1]
    text = "".join(f.read_text() for f in (ROOT / "deploy").rglob("*") if f.is_file())
    assert _env_names(text) <= SETTINGS
